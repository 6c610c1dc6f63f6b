"""ManiSkill2 environments for the service: factory, observation processing, the CPU path."""

from common.envs.errors import EnvError
from common.envs.factory import (
    CANARY_TASK,
    SOFT_BODY_TASKS,
    TASKS,
    EnvConfig,
    ProcessedEnv,
    make_env,
    make_raw_env,
)
from common.envs.observation import ObservationProcessor

__all__ = [
    "CANARY_TASK",
    "SOFT_BODY_TASKS",
    "TASKS",
    "EnvConfig",
    "EnvError",
    "ObservationProcessor",
    "ProcessedEnv",
    "make_env",
    "make_raw_env",
]

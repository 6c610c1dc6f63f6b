"""Scripted experts that generate demos in the official ManiSkill2 format (see ``docs/experts.md``)."""

from __future__ import annotations

import importlib

from common.config import ConfigError

_EXPERTS = {
    "PickCube-v0": "actors.experts.pick_cube:PickCubeExpert",
    "Fill-v0": "actors.experts.fill:FillExpert",
    "Hang-v0": "actors.experts.hang:HangExpert",
    "Excavate-v0": "actors.experts.excavate:ExcavateExpert",
    "Pour-v0": "actors.experts.pour:PourExpert",
}
EXPERT_TASKS = tuple(_EXPERTS)


def check_expert_run(task: str, episodes: int, workers: int, seed: int, max_steps: int | None,
                     success_hold: int) -> None:
    """ConfigError, naming the flag, unless these settings of an expert run (``actors.generate``,
    ``actors.record``) are usable."""
    for name, value, least in (("episodes", episodes, 1), ("workers", workers, 1),
                               ("success-hold", success_hold, 1), ("seed", seed, 0)):
        if value < least:
            raise ConfigError(f"--{name} must be at least {least}, got {value}")
    if max_steps is not None and max_steps < 1:
        raise ConfigError(f"--max-steps must be at least 1, got {max_steps}")
    if task not in EXPERT_TASKS:
        raise ConfigError(f"--task {task}: no scripted expert; experts exist for {', '.join(EXPERT_TASKS)}")


def make_expert(task: str):
    """The scripted expert for ``task``; ConfigError naming the tasks that have one."""
    if task not in _EXPERTS:
        raise ConfigError(f"no scripted expert for {task!r}; experts exist for {', '.join(EXPERT_TASKS)}")
    module, name = _EXPERTS[task].split(":")
    return getattr(importlib.import_module(module), name)()

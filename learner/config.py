"""The run configuration of ``python -m learner.main``: one dataclass per TOML table.

Defaults are the CPU quickstart (canary task, scripted demos generated when absent, a budget that
finishes on a 2-core machine in about half an hour); ``configs/`` holds the paper's presets.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from common.config import ConfigError, apply_overrides, from_dict, load_toml
from common.envs import TASKS, EnvConfig
from common.policy import PolicyConfig
from evaluator.service import EvalConfig
from learner.controller import ControllerConfig, scaled
from learner.trainer import TrainerConfig


@dataclass
class RunSection:
    """The ``[run]`` table: where the run lives and how long it may train."""

    name: str = "quickstart"
    out_dir: str = "runs"
    seed: int = 0
    device: str = "auto"
    max_steps: int = 3000
    torch_threads: int = 0
    max_pending_evals: int = 2
    # false: a version due while max_pending_evals wait is skipped (and counted); true: training pauses
    # until the evaluator has room, so every eval.eval_every rounds is evaluated and the controller sees
    # the cadence its rule was chosen for (slower where actors and learner share a few cores).
    wait_for_evaluator: bool = False

    def __post_init__(self):
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps}")
        if self.max_pending_evals < 1:
            raise ValueError(f"max_pending_evals must be at least 1, got {self.max_pending_evals}")
        if self.seed < 0 or self.torch_threads < 0:
            raise ValueError(f"seed and torch_threads must be >= 0 (0 threads: torch's default), got "
                             f"{self.seed}, {self.torch_threads}")


@dataclass
class DataSection:
    """The ``[data]`` table: shards to train on, and how to make them when they are missing."""

    shards: str = "data/PickCube-v0/shards"
    demos: str = "data/PickCube-v0/demos/trajectory.h5"
    generate_episodes: int = 100
    # Generated demos use seeds generate_seed .. generate_seed + generate_episodes - 1: a task's expert
    # may fail on some seeds, and a run may want demos from seeds other runs did not train on.
    generate_seed: int = 0
    workers: int = 2
    val_fraction: float = 0.1
    # The held-out episodes depend on this alone, never on run.seed: runs over training seeds share a split.
    split_seed: int = 0
    max_resident_transitions: int = 65536
    # Shards made by the learner store this many times env.n_points per cloud; the loader draws a fresh
    # env.n_points subset for every batch.
    stored_points_factor: int = 2
    xyz_jitter: float = 0.0  # m, std of Gaussian noise on the training clouds
    # false: every transition keeps one fixed subset of its stored cloud (the first env.n_points).
    resample_points: bool = True

    def __post_init__(self):
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.stored_points_factor < 1:
            raise ValueError(f"stored_points_factor must be at least 1, got {self.stored_points_factor}")
        if not 0 <= self.xyz_jitter < 0.1:
            raise ValueError(f"xyz_jitter must be in [0, 0.1) m, got {self.xyz_jitter}")
        if self.generate_episodes < 0 or self.workers < 1 or self.generate_seed < 0:
            raise ValueError("generate_episodes and generate_seed must be >= 0 and workers >= 1")
        if self.split_seed < 0:
            raise ValueError(f"split_seed must be >= 0, got {self.split_seed}")
        if self.max_resident_transitions < 1:
            raise ValueError(f"max_resident_transitions must be >= 1, got {self.max_resident_transitions}")


@dataclass
class RaySection:
    """The ``[ray]`` table; RAY_ADDRESS or --address take precedence over ``address``."""

    address: str | None = None
    num_cpus: int | None = None


@dataclass
class MetricsSection:
    """The ``[metrics]`` table: the learner's Prometheus endpoint (a busy port falls back to a free one)."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = 9400

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in 0..65535, got {self.port}")
        if not self.host:
            raise ValueError("host must not be empty (127.0.0.1 keeps the endpoint on this machine)")


@dataclass
class DataParallelSection:
    """The ``[data_parallel]`` table: train on ``workers`` Ray Train workers with DDP instead of in the
    driver (``learner.data_parallel``), for runs that outgrow one GPU. ``trainer.batch_size`` stays the
    global batch, split over the workers, so the batches are those of a one-worker run."""

    workers: int = 1  # 1: the driver process trains
    cpus_per_worker: float = 1.0
    # Ray Train restarts a failed worker group this many times; each restart resumes from latest.pt.
    max_failures: int = 0

    def __post_init__(self):
        if self.workers < 1 or self.max_failures < 0:
            raise ValueError(f"workers must be >= 1 and max_failures >= 0, got {self.workers}, "
                             f"{self.max_failures}")
        if not self.cpus_per_worker > 0 or not math.isfinite(self.cpus_per_worker):
            raise ValueError(f"cpus_per_worker must be positive, got {self.cpus_per_worker}")


def _quickstart_env() -> EnvConfig:
    return EnvConfig(task="PickCube-v0", n_points=256, sim_device="auto", goal_points=50)


def _quickstart_policy() -> PolicyConfig:
    return from_dict(PolicyConfig, {"backbone": "gp2e", "qvel": "drop", "action_chunk": 10})


def _quickstart_trainer() -> TrainerConfig:
    return TrainerConfig(batch_size=64, updates_per_round=100, validation_batch_size=256)


def _quickstart_controller() -> ControllerConfig:
    return ControllerConfig(window=5, min_rise=0.1, min_peak_success=0.3, patience=3, drop_k=2, min_evals=3,
                            stage_one_max_steps=2000, stage_two_max_steps=1000)


def _quickstart_eval() -> EvalConfig:
    return EvalConfig(episodes=10, eval_every=2, num_actors=2, max_episode_steps=200)


@dataclass
class RunConfig:
    run: RunSection = field(default_factory=RunSection)
    env: EnvConfig = field(default_factory=_quickstart_env)
    data: DataSection = field(default_factory=DataSection)
    policy: PolicyConfig = field(default_factory=_quickstart_policy)
    trainer: TrainerConfig = field(default_factory=_quickstart_trainer)
    controller: ControllerConfig = field(default_factory=_quickstart_controller)
    eval: EvalConfig = field(default_factory=_quickstart_eval)
    ray: RaySection = field(default_factory=RaySection)
    metrics: MetricsSection = field(default_factory=MetricsSection)
    data_parallel: DataParallelSection = field(default_factory=DataParallelSection)

    def stage_one_step_limit(self) -> int:
        """The step at which stage one ends at the latest: its budget, capped by ``run.max_steps``."""
        budget = self.controller.stage_one_max_steps
        return self.run.max_steps if budget is None else min(self.run.max_steps, budget)

    def __post_init__(self):
        if self.trainer.batch_size < self.data_parallel.workers:
            raise ConfigError(f"trainer.batch_size: {self.trainer.batch_size} cannot be split over "
                              f"data_parallel.workers = {self.data_parallel.workers}; use at most "
                              f"{self.trainer.batch_size} workers")


def unreachable_decisions(config: RunConfig) -> list[str]:
    """Why the controller could not end a stage by a plateau or drop before its step budget, one line per
    stage (empty: it can), and for stage two also when only an early switch leaves it room before
    ``run.max_steps``. Such a run switches and stops by budget alone, so its "automatic" switch is a
    step count; the lines name the keys to change."""
    controller, every = config.controller, config.eval.eval_every
    ceiling = config.run.max_steps
    stage_one_budget = config.stage_one_step_limit()
    stages = [(1, stage_one_budget, config.trainer.updates_per_round, "controller.stage_one_max_steps")]
    if controller.two_stage:
        stage_two_budget = controller.stage_two_max_steps or max(0, ceiling - stage_one_budget)
        stage_two_updates = scaled(config.trainer.updates_per_round, controller.updates_scale)
        stages.append((2, stage_two_budget, stage_two_updates, "controller.stage_two_max_steps"))
    rule_keys = ("controller.window, controller.min_evals" if controller.rule == "trend"
                 else "controller.patience, controller.drop_k, controller.min_evals")
    lines = []
    for stage, budget, updates, budget_key in stages:
        if stage == 1 and controller.force_switch_at_eval is not None:
            continue
        steps_per_version = every * updates
        before_budget = max(0, math.ceil(budget / steps_per_version) - 1)
        needed = controller.evaluations_to_decide(stage)
        if before_budget < needed:
            lines.append(
                f"no plateau or drop can end stage {stage} before its budget: a version every "
                f"{steps_per_version:,} steps (eval.eval_every {every} x {updates} updates per round) "
                f"gives {before_budget} evaluations before {budget_key} = {budget:,}, and the "
                f"{controller.rule} rule needs {needed} ({rule_keys}); evaluate more often or raise the "
                "budget")
        elif stage == 2 and (latest := ceiling - needed * steps_per_version) < stage_one_budget:
            lines.append(
                f"stage two can end by a plateau or drop only after a switch before step {latest:,}: a later "
                f"switch leaves fewer than the {needed} evaluations the {controller.rule} rule needs "
                f"({rule_keys}) before run.max_steps = {ceiling:,}, and stage two ends there; raise "
                "run.max_steps or evaluate more often")
    return lines


def _merge(defaults: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    merged = dict(defaults)
    for key, value in data.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def load_run_config(paths: list | None = None, overrides: list[str] | None = None) -> RunConfig:
    """Quickstart defaults <- TOML files in order <- ``--set`` overrides, validated; errors name the key."""
    data: dict[str, Any] = {}
    for path in paths or []:
        data = _merge(data, load_toml(path))
    data = apply_overrides(data, overrides or [])
    task = data.get("env", {}).get("task") if isinstance(data.get("env"), dict) else None
    if task is not None and task not in TASKS:
        raise ConfigError(f"env.task: unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    return from_dict(RunConfig, _merge(dataclasses.asdict(RunConfig()), data))


def describe_keys() -> str:
    """Every config key with its default, for ``--help``."""
    lines = []
    for section, value in dataclasses.asdict(RunConfig()).items():
        lines.extend(_describe(section, value))
    return "\n".join(lines)


def _describe(prefix: str, value: Any) -> list[str]:
    if isinstance(value, dict) and value:
        lines = []
        for key, inner in value.items():
            lines.extend(_describe(f"{prefix}.{key}", inner))
        return lines
    return [f"  {prefix} = {value!r}"]

"""``python -m actors.generate``: scripted-expert demos in the official ManiSkill2 format, on Ray workers.

Each worker (a Ray actor) hosts one simulator in ``pd_joint_pos`` (the official demos' control mode) with
no observations, and records every episode through ManiSkill2's own ``RecordEpisode``. Episode k is
reset with seed ``--seed + k``, so the same arguments give the same demos whatever the worker count.
Only successful episodes are kept (``--keep-failed`` keeps all); dropped ones are counted and listed.

Output in DIR: ``trajectory.h5`` + ``trajectory.json`` (episodes renumbered 0.. in seed order, as
ManiSkill2's merge tool does) and ``generation.json`` (every episode's outcome, the success rate, worker
restarts). Finished episodes are kept in ``DIR/.generate-parts`` until the end, so an interrupted run
continues where it stopped when rerun with the same arguments.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py

from actors.experts import EXPERT_TASKS, check_expert_run, make_expert
from actors.experts.base import SOURCE_CONTROL_MODE, SUCCESS_HOLD_STEPS, RecordedEpisode, record_episode
from actors.pool import (
    DEFAULT_TIME_LIMIT_S,
    ActorPool,
    PoolWorker,
    add_episode_time_limit_argument,
    episode_time_limit,
    run_episodes,
)
from actors.ray_work import connect_ray
from common.atomic import write_atomically
from common.cli import run_cli
from common.config import ConfigError
from common.envs import EnvConfig, EnvError, make_raw_env

PARTS_DIR = ".generate-parts"
SETTINGS_FILE = "settings.json"
TRAJECTORY_NAME = "trajectory"
REPORT_FILE = "generation.json"


class ExpertWorker(PoolWorker):
    """One simulator and one expert; ``run(seed)`` records one episode (a Ray actor in ``generate``)."""

    def __init__(self, task: str, sim_device: str, max_steps: int | None, keep_failed: bool,
                 success_hold: int = SUCCESS_HOLD_STEPS):
        self.config = EnvConfig(task=task, control_mode=SOURCE_CONTROL_MODE, sim_device=sim_device)
        self.max_steps = max_steps
        self.keep_failed = keep_failed
        self.success_hold = success_hold
        self.env = None

    def start(self) -> tuple[int, str | None]:
        try:
            self.env = make_raw_env(self.config, obs_mode="none")
        except EnvError as exc:
            return os.getpid(), str(exc)
        self.expert = make_expert(self.config.task)
        return os.getpid(), None

    def run(self, seed: int) -> RecordedEpisode:
        return record_episode(self.env, self.expert, seed, self.max_steps, self.keep_failed,
                              self.success_hold)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m actors.generate",
        description="Generate demos with a scripted expert, in parallel Ray workers, into DIR/trajectory.h5 "
        "+ trajectory.json (the official ManiSkill2 layout, control mode pd_joint_pos). Only successful "
        "episodes are kept; DIR/generation.json lists every episode's outcome. Rerun the same command to "
        "continue an interrupted run.",
        epilog="Ray: joins --address or $RAY_ADDRESS if given, else starts a local Ray (token auth on). "
        "Then convert: python -m actors.convert --demos DIR/trajectory.h5 --out SHARDS --workers N",
    )
    parser.add_argument("--task", required=True, help=f"a task with an expert: {', '.join(EXPERT_TASKS)}")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to run (default 10)")
    parser.add_argument("--workers", type=int, default=2, help="parallel workers, one simulator each")
    parser.add_argument("--out", required=True, help="output folder for trajectory.h5/.json")
    parser.add_argument("--seed", type=int, default=0, help="first episode's seed; episode k uses seed+k")
    parser.add_argument("--sim-device", default="auto", choices=["auto", "cpu", "cuda"],
                        help="simulator device (default auto: cuda if usable, else the CPU path)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="cut episodes after this many steps (default: the task's time limit)")
    parser.add_argument("--keep-failed", action="store_true", help="keep unsuccessful episodes too")
    parser.add_argument("--success-hold", type=int, default=SUCCESS_HOLD_STEPS,
                        help="end an episode once success has held this many steps: the demo then shows "
                        f"the policy how to stay at the goal (default {SUCCESS_HOLD_STEPS})")
    add_episode_time_limit_argument(parser)
    parser.add_argument("--address", default=None, help="Ray cluster (default $RAY_ADDRESS, else local)")
    return parser.parse_args(argv)


class PartStore:
    """Finished episodes of one generation run, one file set per seed, until they are merged."""

    def __init__(self, out_dir: Path, settings: dict[str, Any]):
        self.root = out_dir / PARTS_DIR
        self.root.mkdir(parents=True, exist_ok=True)
        settings_path = self.root / SETTINGS_FILE
        if settings_path.is_file():
            existing = json.loads(settings_path.read_text())
            if existing != settings:
                changed = ", ".join(key for key in settings if existing.get(key) != settings[key])
                raise ConfigError(
                    f"{self.root} holds an unfinished generation with other settings ({changed} differ); "
                    f"rerun it with the same arguments or delete {self.root}"
                )
        else:
            settings_path.write_text(json.dumps(settings, indent=1))

    def _stem(self, seed: int) -> Path:
        return self.root / f"seed-{seed:08d}"

    def outcome(self, seed: int) -> dict[str, Any] | None:
        path = self._stem(seed).with_suffix(".outcome.json")
        return json.loads(path.read_text()) if path.is_file() else None

    def has_trajectory(self, seed: int) -> bool:
        return self._stem(seed).with_suffix(".h5").is_file()

    def trajectory(self, seed: int) -> tuple[Path, dict[str, Any]]:
        stem = self._stem(seed)
        return stem.with_suffix(".h5"), json.loads(stem.with_suffix(".json").read_text())

    def save(self, seed: int, recorded: RecordedEpisode) -> None:
        """Trajectory files first, the outcome last: an outcome on disk means the seed is complete."""
        stem = self._stem(seed)
        if recorded.h5_bytes is not None:
            write_atomically(stem.with_suffix(".h5"), recorded.h5_bytes)
            write_atomically(stem.with_suffix(".json"), json.dumps(recorded.json_document).encode())
        write_atomically(stem.with_suffix(".outcome.json"), json.dumps(recorded.outcome.to_dict()).encode())

    def remove(self) -> None:
        shutil.rmtree(self.root)


def merge_parts(parts: PartStore, seeds: Sequence[int], out_dir: Path) -> int:
    """Write the kept episodes, in seed order, as one trajectory.h5/.json; returns how many."""
    h5_path = out_dir / f"{TRAJECTORY_NAME}.h5"
    json_path = out_dir / f"{TRAJECTORY_NAME}.json"
    h5_temp = h5_path.with_name(f".{h5_path.name}.tmp")
    json_temp = json_path.with_name(f".{json_path.name}.tmp")
    document: dict[str, Any] | None = None
    episodes = []
    with h5py.File(h5_temp, "w") as merged:
        for seed in seeds:
            if not parts.has_trajectory(seed):
                continue
            part_h5, part_json = parts.trajectory(seed)
            if document is None:
                document = {key: value for key, value in part_json.items() if key != "episodes"}
            elif part_json["env_info"] != document["env_info"]:
                raise ConfigError(f"{part_h5}: recorded with other env settings than the first episode")
            [record] = part_json["episodes"]
            episode_id = len(episodes)
            with h5py.File(part_h5, "r") as part:
                part.copy(part[f"traj_{record['episode_id']}"], merged, f"traj_{episode_id}")
            episodes.append({**record, "episode_id": episode_id})
    if document is None:
        h5_temp.unlink()
        return 0
    json_temp.write_text(json.dumps({**document, "episodes": episodes}, indent=2))
    # The json first: trajectory.h5 is what marks the folder finished, so a crash between the two
    # renames leaves the parts and a rerun merges them again.
    os.replace(json_temp, json_path)
    os.replace(h5_temp, h5_path)
    return len(episodes)


def generate(task: str, episodes: int, out_dir: str | Path, *, seed: int = 0, workers: int = 2,
             sim_device: str = "auto", max_steps: int | None = None, keep_failed: bool = False,
             success_hold: int = SUCCESS_HOLD_STEPS, address: str | None = None,
             time_limit: float | None = DEFAULT_TIME_LIMIT_S) -> dict[str, Any]:
    """Run the expert on seeds ``seed .. seed + episodes - 1`` into ``out_dir``; see the module docstring.
    An episode still running after ``time_limit`` seconds has its worker killed and runs again.

    Returns the generation report (what ``generation.json`` holds, plus ``gave_up``: seeds whose workers
    kept dying, for which nothing was written). Raises ConfigError for bad settings before writing
    anything.
    """
    check_expert_run(task, episodes, workers, seed, max_steps, success_hold)
    out_dir = Path(out_dir)
    if (out_dir / f"{TRAJECTORY_NAME}.h5").exists():
        raise ConfigError(
            f"--out {out_dir} already holds {TRAJECTORY_NAME}.h5; choose another folder or delete it"
        )
    seeds = [seed + k for k in range(episodes)]
    settings = {"task": task, "seeds": seeds, "max_steps": max_steps, "keep_failed": keep_failed,
                "success_hold": success_hold}
    parts = PartStore(out_dir, settings)
    todo = [s for s in seeds if parts.outcome(s) is None]
    started = time.perf_counter()
    report = None
    if todo:
        worker = (task, sim_device, max_steps, keep_failed, success_hold)
        report = _run_workers(worker, workers, address, parts, todo, len(seeds), time_limit)
        if report.gave_up:
            return {"task": task, "gave_up": report.gave_up, "worker_restarts": report.restarts,
                    "last_crash": report.crashes[-1]}
    outcomes = [parts.outcome(s) for s in seeds]
    n_kept = merge_parts(parts, seeds, out_dir)
    summary = _summary(task, sim_device, outcomes, n_kept, report, time.perf_counter() - started)
    write_atomically(out_dir / REPORT_FILE, json.dumps(summary, indent=1))
    parts.remove()
    return {**summary, "gave_up": []}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    out_dir = Path(args.out)
    summary = generate(args.task, args.episodes, out_dir, seed=args.seed, workers=args.workers,
                       sim_device=args.sim_device, max_steps=args.max_steps, keep_failed=args.keep_failed,
                       success_hold=args.success_hold, address=args.address,
                       time_limit=episode_time_limit(args.episode_time_limit))
    if summary["gave_up"]:
        print(f"error: {len(summary['gave_up'])} episodes lost their worker {summary['worker_restarts']} "
              f"times (seeds {summary['gave_up']}; last: {summary['last_crash']}); rerun the same command "
              "to retry them", file=sys.stderr)
        return 1
    n_kept = summary["n_kept"]
    print(f"{args.task}: expert success {summary['n_success']}/{summary['n_episodes']} "
          f"({summary['success_rate']:.0%}), kept {n_kept}, dropped {summary['n_dropped']}, worker restarts "
          f"{summary['worker_restarts']}, {summary['wall_seconds']:.0f} s", flush=True)
    for outcome in summary["episodes"]:
        if not outcome["success"]:
            print(f"  seed {outcome['seed']}: {outcome['reason']}", flush=True)
    if n_kept == 0:
        print(f"error: no episode was kept, {out_dir}/{TRAJECTORY_NAME}.h5 not written", file=sys.stderr)
        return 1
    print(f"wrote {out_dir / (TRAJECTORY_NAME + '.h5')} and .json; outcomes in {out_dir / REPORT_FILE}")
    return 0


def _run_workers(worker: tuple, workers: int, address: str | None, parts: PartStore, todo: list[int],
                 total: int, time_limit: float | None):
    import ray
    from tqdm import tqdm

    task = worker[0]
    connect_ray(address, num_cpus=workers)
    worker_class = ray.remote(num_cpus=1)(ExpertWorker)
    pool = ActorPool(lambda: worker_class.remote(*worker), "run", item_time_limit=time_limit)
    progress = tqdm(total=total, initial=total - len(todo), unit="episode", desc=f"{task} expert")
    counts = {"ok": 0, "dropped": 0}

    def on_result(seed: int, recorded: RecordedEpisode) -> None:
        parts.save(seed, recorded)
        counts["ok" if recorded.outcome.success else "dropped"] += 1
        progress.set_postfix(  # drawn by update(), so the counts never run ahead of the bar's own
            success=counts["ok"], failed=counts["dropped"], restarts=pool.report.restarts, refresh=False
        )
        progress.update()

    try:
        return run_episodes(pool, workers, todo, on_result)
    finally:
        progress.close()
        pool.shutdown()


def _summary(task: str, sim_device: str, outcomes: list[dict[str, Any]], n_kept: int, report,
             wall_seconds: float) -> dict[str, Any]:
    n_success = sum(1 for outcome in outcomes if outcome["success"])
    return {
        "task": task,
        "control_mode": SOURCE_CONTROL_MODE,
        "sim_device": sim_device,
        "n_episodes": len(outcomes),
        "n_success": n_success,
        "success_rate": n_success / len(outcomes),
        "n_kept": n_kept,
        "n_dropped": len(outcomes) - n_kept,
        "worker_restarts": report.restarts if report else 0,
        "worker_crashes": report.crashes if report else [],
        "wall_seconds": wall_seconds,
        "episodes": outcomes,
    }


if __name__ == "__main__":
    sys.exit(run_cli(main))

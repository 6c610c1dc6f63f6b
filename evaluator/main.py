"""``python -m evaluator.main``: evaluate checkpoints on a task and print the paper's Table I form.

Each checkpoint is evaluated on ``--seeds`` disjoint lists of ``--episodes`` episode seeds (the same
lists for every checkpoint, so checkpoints compare pair by pair) with the deterministic policy mean,
by a pool of env actors on Ray. Success is ManiSkill2's ``info["success"]`` at the episode's last step
(episodes end on success or at the time limit). The result is ``mean ± std`` over every
(checkpoint, seed list) pair: pass the checkpoints of three training seeds to get the paper's protocol.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

from actors.pool import add_episode_time_limit_argument, episode_time_limit
from common.atomic import write_atomically
from common.cli import run_cli
from common.config import ConfigError, from_dict, to_dict
from common.envs import TASKS, EnvConfig
from common.jsonl import JsonlAppender, read_jsonl


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m evaluator.main", description=__doc__.split("\n\n")[0]
                                     .split(": ", 1)[1], epilog=__doc__.split("\n\n")[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", required=True, metavar="CKPT",
                        help="checkpoint (.pt from a run, e.g. RUN_DIR/best.pt); repeat for several")
    parser.add_argument("--task", help="task to evaluate on (default: the checkpoint's); one of "
                        + ", ".join(TASKS))
    parser.add_argument("--episodes", type=int, default=100, help="episodes per seed list (default 100)")
    parser.add_argument("--seeds", type=int, default=3, help="number of disjoint seed lists (default 3)")
    parser.add_argument("--seed-base", type=int, default=200_000, help="first episode seed (default 200000)")
    parser.add_argument("--workers", type=int, default=2, help="env actors (default 2)")
    parser.add_argument("--max-episode-steps", type=int, default=None, help="cap episode length")
    add_episode_time_limit_argument(parser)
    parser.add_argument("--sim-device", choices=["auto", "cpu", "cuda"], default=None,
                        help="simulator device (default: the checkpoint's env setting)")
    parser.add_argument("--level-dir", help="Pinch/Write level files")
    parser.add_argument("--address", help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray)")
    parser.add_argument("--json", dest="json_out",
                        help="also write every episode's result to this file; while the evaluation runs, "
                        "finished episodes are kept beside it (FILE.episodes.jsonl), so the same command "
                        "run again after an interruption plays only the episodes still missing")
    parser.add_argument("--label", default=None, help="row name in the table (default: the backbone)")
    parser.add_argument("--record-video", type=int, default=0, metavar="N",
                        help="also replay the first N episodes of the first seed list of each checkpoint "
                        "from the render camera and save them as GIFs (default 0: none)")
    parser.add_argument("--video-dir", metavar="DIR",
                        help="where the GIFs go (default: video/ beside each checkpoint)")
    return parser.parse_args(argv)


def env_for(payload: dict, path: str, task: str | None, sim_device: str | None,
            level_dir: str | None) -> EnvConfig:
    """The env the checkpoint was trained for (frame, points, control mode), on the requested task."""
    from common.checkpoint import trained_env

    trained = trained_env(payload, path)
    if trained is None:
        if task is None:
            raise ConfigError("the checkpoint does not record its env; pass --task "
                              "(and check n_points and the frame)")
        trained = {"task": task}
    env = from_dict(EnvConfig, trained)
    if task is not None and task != env.task:
        raise ConfigError(f"--task {task} differs from the task the checkpoint was trained on ({env.task})")
    if sim_device is not None:
        env.sim_device = sim_device
    if level_dir is not None:
        env.level_dir = level_dir
    return env


def episodes_log(json_out: str) -> Path:
    """Where the finished episodes of an evaluation writing ``json_out`` are kept until it completes."""
    return Path(json_out + ".episodes.jsonl")


def evaluation_key(checkpoint: str, env: EnvConfig, max_episode_steps: int | None) -> dict:
    """What an episode's result depends on besides its seed: a kept episode is reused only when these
    match (the checkpoint's bytes, the env, the step cap)."""
    digest = hashlib.sha256(Path(checkpoint).read_bytes()).hexdigest()
    key = {"checkpoint_sha256": digest, "env": to_dict(env), "max_episode_steps": max_episode_steps}
    return json.loads(json.dumps(key))  # as it reads back from the log (tuples become lists)


def kept_episodes(log: Path, key: dict) -> dict[int, dict]:
    """The results an interrupted run of the same evaluation kept in ``log``, by seed."""
    return {record["seed"]: record["result"] for record in read_jsonl(log) if record["key"] == key}


def finish_episodes_log(log: Path, keys: list[dict]) -> int:
    """Drop this evaluation's kept episodes from ``log`` once its JSON is written, keeping those of any
    other evaluation an interrupted run left in the same file; returns how many were kept."""
    others = [record for record in read_jsonl(log) if record["key"] not in keys] if log.is_file() else []
    if others:
        write_atomically(log, "".join(json.dumps(record) + "\n" for record in others))
    else:
        log.unlink(missing_ok=True)
    return len(others)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.task is not None and args.task not in TASKS:
        raise ConfigError(f"--task: unknown task {args.task!r}; valid tasks: {', '.join(TASKS)}")
    if args.episodes < 1 or args.seeds < 1 or args.workers < 1:
        raise ConfigError("--episodes, --seeds and --workers must be at least 1")
    if not 0 <= args.record_video <= args.episodes:
        raise ConfigError(f"--record-video must lie in 0..--episodes ({args.episodes})")
    episode_time_limit(args.episode_time_limit)  # refused here, before Ray starts
    from actors.ray_work import connect_ray
    from common.checkpoint import load_checkpoint, policy_from_payload, state_dict_to_numpy
    from common.contracts import PolicySpec, WeightsVersion
    from common.progress import CountProgress
    from common.stats import format_mean_std, format_table
    from evaluator.config import EvalConfig
    from evaluator.service import Evaluator

    payloads = []
    for path in args.checkpoint:
        if not Path(path).is_file():
            raise FileNotFoundError(f"checkpoint {path} does not exist")
        payloads.append(load_checkpoint(path))
        policy_from_payload(payloads[-1], "cpu", path)  # refused here, before any actor starts
    env = env_for(payloads[0], args.checkpoint[0], args.task, args.sim_device, args.level_dir)
    log = episodes_log(args.json_out) if args.json_out else None
    keys = [evaluation_key(path, env, args.max_episode_steps) for path in args.checkpoint] if log else []
    kept = [kept_episodes(log, key) for key in keys] if log else [{} for _ in args.checkpoint]
    connect_ray(args.address, dashboard=True, log_to_driver=True)
    spec = PolicySpec.from_dict(payloads[0])
    config = EvalConfig(episodes=args.episodes, num_actors=args.workers,
                        max_episode_steps=args.max_episode_steps,
                        episode_time_limit_s=args.episode_time_limit)
    seed_lists = [[args.seed_base + k * args.episodes + i for i in range(args.episodes)]
                  for k in range(args.seeds)]
    reused = sum(len(set(seeds) & set(episodes)) for episodes in kept for seeds in seed_lists)
    if reused:
        total = len(payloads) * args.seeds * args.episodes
        print(f"resuming: {reused} of {total} episodes were played by an interrupted run of this evaluation "
              f"({log})", flush=True)
    appender = JsonlAppender(log) if log is not None else None

    def keep(job: int, seed: int, result: dict) -> None:
        appender.append({"key": keys[(job - 1) // args.seeds], "seed": seed, "result": result})

    evaluator = Evaluator(config, to_dict(env), spec, on_episode=keep if appender is not None else None)
    try:
        job = 0
        for index, payload in enumerate(payloads):
            for seeds in seed_lists:
                job += 1
                weights = state_dict_to_numpy(payload["model"])
                evaluator.submit(WeightsVersion(job, payload["step"], payload["stage"]), weights, seeds=seeds,
                                 finished=kept[index])
        progress = CountProgress(job * args.episodes, f"[evaluator] {env.task}", "episode", initial=reused)

        def show(done: int) -> None:
            progress.update(done, f"{evaluator.successes_finished} succeeded")

        try:
            finished = evaluator.wait(on_progress=show)
            show(evaluator.episodes_finished)
        finally:
            progress.close()
    finally:
        evaluator.close()
    summaries = sorted(finished, key=lambda summary: summary.version)
    rates = [summary.success_rate for summary in summaries]
    label = args.label or payloads[0]["policy_config"]["backbone"]
    for index, summary in enumerate(summaries):
        checkpoint = args.checkpoint[index // args.seeds]
        print(f"{checkpoint} seeds[{index % args.seeds}]: {summary.successes}/{summary.episodes} = "
              f"{summary.success_rate:.2f} [{summary.ci_low:.2f}, {summary.ci_high:.2f}]")
    print(f"\n{env.task} {label}: {format_mean_std(rates)} "
          f"({len(payloads)} checkpoint(s) x {args.seeds} seed list(s) x {args.episodes} episodes)\n")
    print(format_table({label: {env.task: rates}}))
    if args.json_out:
        write_atomically(args.json_out, json.dumps([summary.to_dict() for summary in summaries], indent=1))
        others = finish_episodes_log(log, keys)  # this evaluation's episodes are in the JSON now
        if others:
            print(f"{log} still keeps {others} episodes of another evaluation an interrupted run wrote to "
                  f"{args.json_out}; they are reused when that command runs again", flush=True)
    if args.record_video:
        from evaluator.video import record_episodes

        for index, checkpoint in enumerate(args.checkpoint):
            out = Path(args.video_dir) if args.video_dir else Path(checkpoint).parent / "video"
            if args.video_dir and len(args.checkpoint) > 1:
                out = out / f"checkpoint{index}"
            gifs = record_episodes(checkpoint, env.task, seed_lists[0][:args.record_video], out,
                                   env_config=env, max_steps=args.max_episode_steps or 10_000)
            print(f"{checkpoint}: {len(gifs)} episode GIF(s) in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""``python -m learner.main``: train a GP2E / PointNet BC policy, evaluate as it trains, switch stages.

The driver: it loads and validates the config, connects to Ray (or starts a local one), prepares the
shards, and runs the training loop (``learner.run``) with the evaluator's env actor pool. Every
``eval.eval_every`` rounds it hands a weights version to the evaluator and carries on training; the
controller reads finished evaluations and decides when stage two starts (reload the best checkpoint,
batch x 0.8, updates per round x 0.9) and when the run stops. The run ends with the best checkpoint
over both stages (``best.pt``) and ``summary.json`` in the run directory. Ctrl-C or SIGTERM stops it
after the current round with the same artifacts; ``--resume`` continues it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shutil
import signal
import sys
import time
from pathlib import Path

from common.atomic import write_atomically
from common.cli import USER_ERRORS, run_cli
from common.config import ConfigError, apply_overrides, from_dict
from common.run_files import RunFiles
from learner.config import RunConfig, cluster_misfits, load_run_config, unreachable_decisions
from learner.config_reference import describe_keys

RESUMABLE_KEYS = ("run.max_steps", "controller.stage_one_max_steps", "controller.stage_two_max_steps",
                  "eval.num_actors", "eval.max_actors", "eval.episode_time_limit_s", "data_parallel.workers")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m learner.main",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n\n")[0].split(": ", 1)[1] + "\n\n" + __doc__.split("\n\n")[1],
        epilog="With no arguments it runs the CPU quickstart: PickCube-v0 (the canary task) with 100\n"
        "scripted demos generated if absent, GP2E with two-stage fine-tuning, about half an hour on 2\n"
        "quiet cores.\n"
        "Presets for the paper's methods and tasks are in configs/.\n\n"
        "Config keys (TOML tables; set any of them with --set section.key=value), with their defaults;\n"
        "docs/config.md says what each does in full:\n" + describe_keys(),
    )
    parser.add_argument("--config", action="append", default=[], metavar="FILE.toml",
                        help="TOML config; repeat to layer files, e.g. a task preset then a method preset "
                        "(later files win; unset keys keep the quickstart defaults)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, e.g. --set trainer.batch_size=64 (repeatable)")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue a crashed, interrupted or finished run from its last checkpoint and "
                        "history; --set may raise its budgets (a run the controller stopped at a step budget "
                        "trains on once that budget is raised): " + ", ".join(RESUMABLE_KEYS))
    parser.add_argument("--address", help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray)")
    parser.add_argument("--run-dir", help="exact run directory (default: run.out_dir/run.name-TIMESTAMP)")
    return parser.parse_args(argv)


def resumed_config(run_dir: Path, files: list[str], overrides: list[str]) -> RunConfig:
    """The run's own config; ``--set`` may change only its budgets and actor counts, which is what a
    longer or wider continuation needs (anything else would make the checkpoint mean something else)."""
    if files:
        raise ConfigError("--config cannot be combined with --resume; the run keeps its own config")
    for override in overrides:
        key = override.split("=", 1)[0].strip()
        if key not in RESUMABLE_KEYS:
            raise ConfigError(f"--resume: {key} cannot change in a resumed run; "
                              f"only {', '.join(RESUMABLE_KEYS)} can")
    files = RunFiles(run_dir)
    config = from_dict(RunConfig, apply_overrides(files.read_config(), overrides))
    if overrides:
        write_atomically(files.config, json.dumps(dataclasses.asdict(config), indent=1))
    return config


def refuse_what_the_cluster_cannot_hold(config: RunConfig, fixed: bool) -> None:
    """On the local Ray this process started (``fixed``), a request no node can hold is refused before
    the run directory exists; on a cluster it joined, which may autoscale, it is a warning."""
    import ray

    misfits = cluster_misfits(config, [node["Resources"] for node in ray.nodes() if node["Alive"]])
    if misfits and fixed:
        raise ConfigError(f"{misfits[0]}; the local Ray will not grow: lower it, or join a larger cluster "
                          "with --address")
    for line in misfits:
        print(f"[learner] warning: {line}; the run waits until the cluster can hold it", file=sys.stderr,
              flush=True)


def new_run_dir(config: RunConfig, explicit: str | None) -> Path:
    if explicit:
        path = Path(explicit)
        if path.exists() and any(path.iterdir()):
            raise ConfigError(f"--run-dir {path} already holds a run; use --resume {path} to continue it")
        return path
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(config.run.out_dir) / f"{config.run.name}-{stamp}"


def train_here(config: RunConfig, run_dir: Path, resume: bool, created: bool) -> dict:
    """The training loop in this process; returns the run's summary."""
    from learner.run import Run

    try:
        run = Run(config, run_dir, resume=resume)
    except USER_ERRORS:
        if created:
            shutil.rmtree(run_dir, ignore_errors=True)
        raise
    if config.metrics.enabled:
        from common import metrics

        run.metrics_endpoint = metrics.start_endpoint(config.metrics.host, config.metrics.port)
    print(f"[learner] run directory: {run_dir}", flush=True)
    print(f"[learner] training on {run.trainer.device} in {run.trainer.precision} "
          f"(trainer.amp = {config.trainer.amp!r})", flush=True)
    for stop_signal in (signal.SIGINT, signal.SIGTERM):
        signal.signal(stop_signal, run.request_stop)
    return run.execute(resume)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.resume:
        run_dir = Path(args.resume)
        if not RunFiles(run_dir).is_run():
            raise ConfigError(f"--resume {run_dir}: no {RunFiles(run_dir).config.name} there; is this a run "
                              "directory?")
        config = resumed_config(run_dir, args.config, args.overrides)
    else:
        config = load_run_config(args.config, args.overrides)
        run_dir = new_run_dir(config, args.run_dir)
    if config.metrics.enabled:
        from common import metrics

        metrics.check_host(config.metrics.host)
    for line in unreachable_decisions(config):
        print(f"[learner] warning: {line}", file=sys.stderr, flush=True)
    address = args.address or os.environ.get("RAY_ADDRESS") or config.ray.address
    if config.run.torch_threads > 0:
        import torch

        torch.set_num_threads(config.run.torch_threads)
    from actors.ray_work import connect_ray
    from learner.data import check_training_shards, make_shards, missing_shards

    data = config.data
    recipe = missing_shards(config.env, data.shards, data.demos, data.generate_episodes,
                            data.stored_points_factor, data.generate_seed,
                            config.eval.seed_range(config.controller.confirm_episodes))
    if recipe is None:  # shards to train on exist: refuse damaged ones before anything starts
        check_training_shards(config.env, Path(data.shards), verify=True)
    connect_ray(address, config.ray.num_cpus, dashboard=True, log_to_driver=True)
    refuse_what_the_cluster_cannot_hold(config, fixed=not address)
    if recipe is not None:
        make_shards(recipe, data.workers, address)
        check_training_shards(config.env, Path(data.shards), verify=True)
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    if not args.resume:
        write_atomically(RunFiles(run_dir).config, json.dumps(dataclasses.asdict(config), indent=1))
    if config.data_parallel.workers > 1:
        from learner.data_parallel import train_data_parallel

        summary = train_data_parallel(config, run_dir, bool(args.resume), created)
    else:
        summary = train_here(config, run_dir, bool(args.resume), created)
    from evaluator.report import write_report

    report = write_report(run_dir)
    print(f"[learner] report: {report['png']} and {report['markdown']}", flush=True)
    best = summary["best_success_rate"]
    best_text = "n/a" if best is None else f"{best:.2f}"
    print(f"[learner] done in {summary['wall_seconds']:.0f} s: best success {best_text} "
          f"({summary['best_checkpoint']}); {run_dir}/summary.json", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

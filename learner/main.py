"""``python -m learner.main``: train a GP2E / PointNet BC policy, evaluate as it trains, switch stages.

The driver: it loads and validates the config, connects to Ray (or starts a local one), prepares the
shards, starts the evaluator with its env actor pool, and runs the training loop. Every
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
from typing import Any

from common.atomic import sweep_temp_files, write_atomically
from common.cli import USER_ERRORS, run_cli
from common.config import ConfigError, apply_overrides, from_dict
from common.jsonl import JsonlAppender, read_jsonl
from learner.config import RunConfig, describe_keys, load_run_config

logger = logging.getLogger("learner")
CONFIG_FILE = "config.json"
RESUMABLE_KEYS = ("run.max_steps", "controller.stage_one_max_steps", "controller.stage_two_max_steps",
                  "eval.num_actors", "eval.max_actors")
TRIGGER_WORDS = (("forced", "forced"), ("step budget", "step_budget"),
                 ("drop past the peak", "drop_past_peak"), ("plateau", "plateau"),
                 ("late stage-one", "late_result"))


def trigger_label(reason: str) -> str:
    """Short, low-cardinality label of a controller decision's reason (for the metrics counter)."""
    return next((label for words, label in TRIGGER_WORDS if words in reason), "none")


def start_metrics_endpoint(host: str, port: int) -> str:
    """Serve /metrics; if ``port`` is taken (another run), use a free one and say so."""
    from common import metrics

    try:
        bound = metrics.serve(host, port)
    except OSError:
        bound = metrics.serve(host, 0)
        logger.warning("metrics port %d is busy; serving on %d instead", port, bound)
    return f"http://{host}:{bound}/metrics"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m learner.main",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n\n")[0].split(": ", 1)[1] + "\n\n" + __doc__.split("\n\n")[1],
        epilog="With no arguments it runs the CPU quickstart: PickCube-v0 (the canary task) with 100\n"
        "scripted demos generated if absent, GP2E with two-stage fine-tuning, about half an hour on 2\n"
        "quiet cores.\n"
        "Presets for the paper's methods and tasks are in configs/.\n\n"
        "Config keys (TOML tables; set any of them with --set section.key=value):\n" + describe_keys(),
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


def _torch_device(requested: str) -> str:
    import torch

    if requested == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if requested == "cuda" and not torch.cuda.is_available():
        raise ConfigError("run.device: 'cuda' was asked for but torch sees no GPU; use cpu or auto")
    return requested


class Run:
    """One training run: its directory, trainer, evaluator and controller, and the loop tying them."""

    def __init__(self, config: RunConfig, run_dir: Path, resume: bool):
        from actors.env_actor import state_dict_to_numpy
        from common.config import to_dict
        from evaluator.service import Evaluator
        from learner.controller import Controller
        from learner.data import open_training_source
        from learner.trainer import Trainer

        self.started = time.perf_counter()
        self.config = config
        self.run_dir = run_dir
        self.checkpoints = run_dir / "checkpoints"
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        for folder in (run_dir, self.checkpoints):
            for stale in sweep_temp_files(folder):
                logger.warning("removed %s, left by a write that a kill interrupted", stale)
        self._to_numpy = state_dict_to_numpy
        device = _torch_device(config.run.device)
        self.source = open_training_source(config.env, Path(config.data.shards), config.run.seed,
                                           config.data)
        latest = self.checkpoints / "latest.pt"
        if resume and latest.is_file():
            self.trainer = Trainer.load(latest, self.source, device)
        else:
            self.trainer = Trainer(config.trainer, config.policy, self.source, device, config.run.seed)
        self.trainer.metadata = {"env": to_dict(config.env)}
        log_path = run_dir / "controller.jsonl"
        self.controller = Controller.resume(config.controller, config.trainer.batch_size,
                                            config.trainer.updates_per_round, log_path)
        if self.controller.stopped:
            outcome = self.controller.reopen_if_budget_raised()
            print(f"[learner] the controller had stopped this run; {outcome}", flush=True)
        # The trainer's policy config, not the run config's: a checkpoint from before the state encoder
        # loads with the raw-state settings it was trained with.
        policy_spec = {"policy_config": to_dict(self.trainer.policy_config),
                       "state_dim": self.source.state_dim,
                       "action_low": [float(x) for x in self.source.action_low],
                       "action_high": [float(x) for x in self.source.action_high]}
        self.evaluator = Evaluator(config.eval, to_dict(config.env), policy_spec,
                                   history_path=run_dir / "eval.jsonl")
        self.state_path = run_dir / "state.json"
        self.rounds_log = JsonlAppender(run_dir / "train.jsonl")
        self.state = self._load_state() if resume else {"version": 0, "submitted": [], "skipped_evals": 0}
        self._held: dict[int, Any] = {}
        self._loader_wait_exported = 0.0
        self.eval_wait_seconds = 0.0
        self.training_seconds = 0.0
        self.metrics_endpoint: str | None = None
        self.stop_signal: str | None = None
        self.earlier_timing: dict[str, float] = self.state.get("timing", {})
        self.state["sessions"] = self.state.get("sessions", 0) + 1
        if resume:
            self.finish_interrupted_switch()

    def finish_interrupted_switch(self) -> None:
        """Redo a switch to stage two that the controller logged but the run did not live to carry out.

        The decision is logged before the learner acts on it, so a kill in between leaves a log in stage
        two and ``latest.pt`` in stage one; the log is the record of what was decided.
        """
        from learner.controller import Decision

        if self.controller.stage != 2 or self.trainer.stage != 1:
            return
        record = next(r for r in reversed(self.controller.history)
                      if r["decision"]["action"] == "switch_to_stage_two")
        decision = Decision(**record["decision"])
        if not self.version_path(decision.reload_version).is_file():
            raise ConfigError(f"--resume {self.run_dir}: the controller switched to stage two from version "
                              f"{decision.reload_version}, whose checkpoint is gone; the run cannot continue")
        logger.warning("the run stopped between the switch decision and stage two; switching now")
        self.switch_to_stage_two(decision)

    def request_stop(self, signum: int, _frame) -> None:
        """First Ctrl-C / SIGTERM: stop after the current round; a second one interrupts at once."""
        self.stop_signal = signal.Signals(signum).name
        print(f"[learner] {self.stop_signal}: stopping after this round (again to interrupt now)", flush=True)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def _load_state(self) -> dict[str, Any]:
        if self.state_path.is_file():
            return json.loads(self.state_path.read_text())
        return {"version": 0, "submitted": [], "skipped_evals": 0}

    def _save_state(self) -> None:
        self.state["timing"] = self.timing()
        write_atomically(self.state_path, json.dumps(self.state, indent=1))

    def timing(self) -> dict[str, float]:
        """Time counters over every process that worked on this run: state.json carries them across
        --resume, so a resumed run's summary counts its earlier sessions too."""
        now = {"training_seconds": self.training_seconds, "eval_handoff_seconds": self.eval_wait_seconds,
               "loader_wait_seconds": getattr(self.source, "wait_seconds", 0.0),
               "wall_seconds": time.perf_counter() - self.started}
        return {key: self.earlier_timing.get(key, 0.0) + value for key, value in now.items()}

    def version_path(self, version: int) -> Path:
        return self.checkpoints / f"v{version:04d}.pt"

    def drop_rounds_after_checkpoint(self) -> None:
        """Rounds logged after the last checkpoint are trained again on resume: drop their records."""
        path = self.run_dir / "train.jsonl"
        kept = [record for record in read_jsonl(path) if record["step"] <= self.trainer.step]
        write_atomically(path, "".join(json.dumps(record) + "\n" for record in kept))

    def resubmit_unfinished(self) -> None:
        """After a crash: feed evaluations that finished but were not yet observed, rerun lost ones."""
        finished = {record["version"]: record for record in read_jsonl(self.run_dir / "eval.jsonl")}
        observed = {record["result"]["version"] for record in self.controller.history}
        for version in sorted(self.state["submitted"]):
            if version in observed:
                continue
            if version in finished:
                self._held[version] = finished[version]
            elif self.version_path(version).is_file():
                from common.checkpoint import load_checkpoint

                payload = load_checkpoint(self.version_path(version))
                self.evaluator.submit(version, payload["step"], payload["stage"],
                                      self._to_numpy(payload["model"]))
                logger.info("resubmitted version %d for evaluation", version)

    def submit_evaluation(self, force: bool = False) -> None:
        """Hand the current weights to the evaluator; skipped (and counted) while it is backed up."""
        if not force and self.evaluator.outstanding() >= self.config.run.max_pending_evals:
            self.state["skipped_evals"] += 1
            logger.info("evaluator busy (%d pending): skipping this version", self.evaluator.outstanding())
            return
        self.state["version"] += 1
        version = self.state["version"]
        self.trainer.save(self.version_path(version))
        self.state["submitted"].append(version)
        self.state["last_submitted_step"] = self.trainer.step
        self._save_state()
        handed = time.perf_counter()
        self.evaluator.submit(version, self.trainer.step, self.trainer.stage,
                              self._to_numpy(self.trainer.policy.state_dict()))
        self._count_eval_wait(time.perf_counter() - handed)
        from common import metrics

        metrics.WEIGHTS_VERSION.set(version)

    def _count_eval_wait(self, seconds: float) -> None:
        from common import metrics

        self.eval_wait_seconds += seconds
        metrics.EVAL_WAIT_SECONDS.inc(seconds)

    def observe_finished(self) -> None:
        """Feed finished evaluations to the controller in version order and act on its decisions."""
        from learner.controller import EvalResult

        for summary in self.evaluator.poll():
            self._held[summary.version] = summary.to_dict()
        observed = {record["result"]["version"] for record in self.controller.history}
        for version in sorted(self._held):
            earlier = [v for v in self.state["submitted"] if v < version]
            if any(v not in observed and v not in self._held for v in earlier):
                break
            record = self._held.pop(version)
            returns = [episode["episode_return"] for episode in record.get("results", [])]
            result = EvalResult(version=version, step=record["step"], stage=record["stage"],
                                successes=record["successes"], episodes=record["episodes"],
                                mean_return=sum(returns) / len(returns) if returns else None)
            decision = self.controller.observe(result)
            observed.add(version)
            self.export_evaluation(record, decision)
            print(f"[learner] eval v{version} step {record['step']} stage {record['stage']}: success "
                  f"{record['success_rate']:.2f} [{record['ci_low']:.2f}, {record['ci_high']:.2f}] -> "
                  f"{decision.action}: {decision.reason}", flush=True)
            if decision.action == "switch_to_stage_two":
                self.switch_to_stage_two(decision)
        self.prune_checkpoints()

    def export_evaluation(self, record: dict[str, Any], decision) -> None:
        from common import metrics

        metrics.EVAL_VERSION.set(record["version"])
        metrics.EVAL_SUCCESS_RATE.set(record["success_rate"])
        metrics.EVAL_SUCCESS_CI_LOW.set(record["ci_low"])
        metrics.EVAL_SUCCESS_CI_HIGH.set(record["ci_high"])
        metrics.EVAL_EPISODES_PER_SECOND.set(record["episodes_per_second"])
        if self.controller.best is not None:
            metrics.EVAL_SUCCESS_PEAK.set(self.controller.best.success_rate)
        metrics.CONTROLLER_DECISIONS.labels(decision.action, trigger_label(decision.reason)).inc()

    def switch_to_stage_two(self, decision) -> None:
        best = self.version_path(decision.reload_version)
        self.trainer.load_weights(best, optimizer=not decision.reset_optimizer)
        self.trainer.set_stage(2, decision.batch_size, decision.updates_per_round, decision.reset_optimizer)
        self.state["stage_two_start"] = self.trainer.step
        self.controller.stage_two_started(self.trainer.step)
        from common import metrics

        metrics.STAGE.set(2)
        metrics.BATCH_SIZE.set(decision.batch_size)
        metrics.UPDATES_PER_ROUND.set(decision.updates_per_round)
        self.trainer.save(self.checkpoints / "latest.pt")
        self._save_state()
        print(f"[learner] stage two from v{decision.reload_version}: batch {decision.batch_size}, "
              f"updates/round {decision.updates_per_round}", flush=True)

    def prune_checkpoints(self) -> None:
        """Keep the best version, the versions still to be observed, and nothing else."""
        best = self.controller.best.version if self.controller.best else None
        observed = {record["result"]["version"] for record in self.controller.history}
        for version in self.state["submitted"]:
            if version != best and version in observed:
                self.version_path(version).unlink(missing_ok=True)

    def export_round(self, stats) -> None:
        from common import metrics

        metrics.TRAIN_LOSS.set(stats.train_loss)
        if stats.validation_loss is not None:
            metrics.VALIDATION_LOSS.set(stats.validation_loss)
        metrics.SAMPLES_PER_SECOND.set(stats.samples_per_second)
        metrics.GRADIENT_STEPS.set(stats.step)
        metrics.STAGE.set(stats.stage)
        metrics.BATCH_SIZE.set(stats.batch_size)
        metrics.UPDATES_PER_ROUND.set(stats.updates)
        wait = getattr(self.source, "wait_seconds", 0.0)
        metrics.LOADER_WAIT_SECONDS.inc(max(0.0, wait - self._loader_wait_exported))
        self._loader_wait_exported = wait
        metrics.PENDING_EVALUATIONS.set(self.evaluator.outstanding())

    def append_round(self, stats) -> None:
        self.rounds_log.append(dataclasses.asdict(stats))

    def budget_reached(self) -> bool:
        """The current stage has used its steps (run.max_steps caps both stages together)."""
        step, limits = self.trainer.step, self.config.controller
        if step >= self.config.run.max_steps:
            return True
        if self.trainer.stage == 1:
            return limits.stage_one_max_steps is not None and step >= limits.stage_one_max_steps
        start = self.state.get("stage_two_start", step)
        return limits.stage_two_max_steps is not None and step >= start + limits.stage_two_max_steps

    def train(self) -> None:
        """Train until the controller stops the run or the budget is used and every evaluation is in.

        At a stage's budget the learner waits for the outstanding evaluations: the controller may
        still switch to stage two on them, and then training goes on.
        """
        while not self.controller.stopped and self.stop_signal is None:
            if self.budget_reached():
                if self.state.get("last_submitted_step") != self.trainer.step:
                    self.submit_evaluation(force=True)
                if not self.evaluator.outstanding():
                    break
                time.sleep(0.5)
                self.observe_finished()
                continue
            iteration_started = time.perf_counter()
            stats = self.trainer.train_round()
            self.append_round(stats)
            self.export_round(stats)
            val = f"{stats.validation_loss:.4f}" if stats.validation_loss is not None else "n/a"
            print(f"[learner] step {stats.step} stage {stats.stage}: train loss {stats.train_loss:.4f}, "
                  f"val loss {val}, {stats.samples_per_second:.0f} samples/s", flush=True)
            self.state["rounds"] = self.state.get("rounds", 0) + 1
            if self.state["rounds"] % self.config.eval.eval_every == 0:
                self.submit_evaluation()
            self.trainer.save(self.checkpoints / "latest.pt")
            self._save_state()
            self.evaluator.grow_to_fit()
            observing = time.perf_counter()
            self.observe_finished()
            self._count_eval_wait(time.perf_counter() - observing)
            self.training_seconds += time.perf_counter() - iteration_started
        self.observe_finished()

    @staticmethod
    def stall_fraction(timing: dict[str, float]) -> float | None:
        """Share of the training loop's wall time spent waiting for batches or on evaluation hand-off."""
        if timing["training_seconds"] <= 0:
            return None
        return (timing["loader_wait_seconds"] + timing["eval_handoff_seconds"]) / timing["training_seconds"]

    def finish(self) -> dict[str, Any]:
        best = self.controller.best
        best_path = None
        if best is not None and self.version_path(best.version).is_file():
            best_path = self.run_dir / "best.pt"
            write_atomically(best_path, self.version_path(best.version).read_bytes())
        history = self.controller.history
        switch = next((r for r in history if r["decision"]["action"] == "switch_to_stage_two"), None)
        self._save_state()
        timing = self.timing()
        summary = {
            "task": self.config.env.task,
            "backbone": self.config.policy.backbone,
            "steps": self.trainer.step,
            "final_stage": self.trainer.stage,
            "stopped_by_controller": self.controller.stopped,
            "stopped_by_signal": self.stop_signal,
            "best": dataclasses.asdict(best) if best else None,
            "best_success_rate": best.success_rate if best else None,
            "best_checkpoint": str(best_path.relative_to(self.run_dir)) if best_path else None,
            "stage_switch": {"at_version": switch["result"]["version"], "at_step": switch["result"]["step"],
                             "reason": switch["decision"]["reason"]} if switch else None,
            "evaluations": len(history),
            "skipped_evaluations": self.state["skipped_evals"],
            "actor_deaths": self.evaluator.total_deaths,
            "loader_wait_seconds": timing["loader_wait_seconds"],
            "eval_handoff_seconds": timing["eval_handoff_seconds"],
            "training_seconds": timing["training_seconds"],
            "learner_stall_fraction": self.stall_fraction(timing),
            "metrics_endpoint": self.metrics_endpoint,
            "wall_seconds": timing["wall_seconds"],
            "sessions": self.state["sessions"],
        }
        write_atomically(self.run_dir / "summary.json", json.dumps(summary, indent=1))
        return summary

    def close(self) -> None:
        self.evaluator.close()
        close = getattr(self.source, "close", None)
        if close:
            close()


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
    saved = json.loads((run_dir / CONFIG_FILE).read_text())
    config = from_dict(RunConfig, apply_overrides(saved, overrides))
    if overrides:
        write_atomically(run_dir / CONFIG_FILE, json.dumps(dataclasses.asdict(config), indent=1))
    return config


def new_run_dir(config: RunConfig, explicit: str | None) -> Path:
    if explicit:
        path = Path(explicit)
        if path.exists() and any(path.iterdir()):
            raise ConfigError(f"--run-dir {path} already holds a run; use --resume {path} to continue it")
        return path
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path(config.run.out_dir) / f"{config.run.name}-{stamp}"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if args.resume:
        run_dir = Path(args.resume)
        if not (run_dir / CONFIG_FILE).is_file():
            raise ConfigError(f"--resume {run_dir}: no {CONFIG_FILE} there; is this a run directory?")
        config = resumed_config(run_dir, args.config, args.overrides)
    else:
        config = load_run_config(args.config, args.overrides)
        run_dir = new_run_dir(config, args.run_dir)
    address = args.address or os.environ.get("RAY_ADDRESS") or config.ray.address
    if config.run.torch_threads > 0:
        import torch

        torch.set_num_threads(config.run.torch_threads)
    from learner.data import check_training_shards, ensure_shards

    data = config.data
    shard_dir = ensure_shards(config.env, data.shards, data.demos, data.generate_episodes, data.workers,
                              address, data.stored_points_factor)
    check_training_shards(config.env, shard_dir, verify=True)
    from actors.ray_work import connect_ray

    connect_ray(address, config.ray.num_cpus, dashboard=True, log_to_driver=True)
    created = not run_dir.exists()
    run_dir.mkdir(parents=True, exist_ok=True)
    try:
        if not args.resume:
            write_atomically(run_dir / CONFIG_FILE, json.dumps(dataclasses.asdict(config), indent=1))
        run = Run(config, run_dir, resume=bool(args.resume))
    except USER_ERRORS:
        if created:
            shutil.rmtree(run_dir, ignore_errors=True)
        raise
    if config.metrics.enabled:
        run.metrics_endpoint = start_metrics_endpoint(config.metrics.host, config.metrics.port)
        print(f"[learner] metrics: {run.metrics_endpoint}", flush=True)
    print(f"[learner] run directory: {run_dir}", flush=True)
    for stop_signal in (signal.SIGINT, signal.SIGTERM):
        signal.signal(stop_signal, run.request_stop)
    try:
        if args.resume:
            run.drop_rounds_after_checkpoint()
            run.resubmit_unfinished()
        run.train()
        summary = run.finish()
    finally:
        run.close()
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

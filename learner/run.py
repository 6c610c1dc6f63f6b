"""The training loop of one run: train rounds, hand weights versions to the evaluator, act on decisions.

Read top to bottom, ``Run.train`` is the whole protocol between the three components:

1. the trainer trains a round; every ``eval.eval_every`` rounds the weights become a new
   ``WeightsVersion`` (checkpoint ``vNNNN.pt`` first, then the evaluator gets them, unless it is backed up:
   then the version is skipped and counted);
2. finished ``Evaluation``s reach the controller in version order, never out of it: a version waits
   until every earlier one is observed; with ``controller.confirm_episodes``, a version on which a
   plateau or drop would end the stage is first topped up with that many episodes, and the controller
   observes the pooled evaluation;
3. the controller's ``Decision`` may switch to stage two (reload the chosen version, scale batch and
   updates) or stop the run; at a stage's step budget the loop waits for the outstanding evaluations,
   since the controller may still switch on them.

Everything the loop needs to continue lives in the run directory (``common.run_files``): ``latest.pt``,
``state.json`` and the three logs, so ``--resume`` drops rounds past the checkpoint, feeds finished but
unobserved evaluations, resubmits lost ones and redoes a switch that a kill interrupted.

The evaluator and the batch source can be passed in, so the loop's ordering, budget and resume rules are
tested in process against a scripted evaluator; ``learner.main`` builds the real ones.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import time
from pathlib import Path
from typing import Any, Protocol

from common import metrics
from common.atomic import sweep_temp_files, write_atomically
from common.checkpoint import load_checkpoint, state_dict_to_numpy
from common.config import ConfigError, to_dict
from common.contracts import Evaluation, PolicySpec, WeightsVersion
from common.jsonl import JsonlAppender, read_jsonl, rewrite_jsonl
from common.run_files import RunFiles, RunState
from evaluator.history import evaluations_by_version, with_top_up
from learner.config import RunConfig
from learner.controller import DECIDING_TRIGGERS, Controller, Decision
from learner.progress import RoundProgress

logger = logging.getLogger("learner")


class EvaluationService(Protocol):
    """What the loop needs of an evaluator (``evaluator.service.Evaluator`` is the real one)."""

    total_deaths: int

    def submit(self, version: WeightsVersion, weights: dict[str, Any],
               finished: dict[int, dict[str, Any]] | None = None, top_up: int = 0) -> None: ...

    def poll(self) -> list[Evaluation]: ...

    def outstanding(self) -> int: ...

    def grow_to_fit(self) -> int: ...

    def close(self) -> None: ...


def torch_device(requested: str) -> str:
    import torch

    if requested == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if requested == "cuda" and not torch.cuda.is_available():
        raise ConfigError("run.device: 'cuda' was asked for but torch sees no GPU; use cpu or auto")
    return requested


def new_or_resumed_trainer(config: RunConfig, source, device: str, latest: Path | None, trainer_type=None):
    """A fresh trainer for the run, or the one ``latest`` saved (``trainer_type``: a Trainer subclass)."""
    from learner.trainer import Trainer

    trainer_type = trainer_type or Trainer
    if latest is not None:
        return trainer_type.load(latest, source, device)
    return trainer_type(config.trainer, config.policy, source, device, config.run.seed)


def ray_evaluator(config: RunConfig, files: RunFiles, spec: PolicySpec) -> EvaluationService:
    """The evaluator on the Ray cluster, with its env actor pool, ``eval.jsonl`` and each finished
    episode in ``eval_episodes.jsonl``."""
    from evaluator.service import Evaluator

    episodes = JsonlAppender(files.eval_episodes_log)

    def keep(version: int, seed: int, result: dict[str, Any]) -> None:
        episodes.append({"version": version, "seed": seed, "result": result})

    return Evaluator(config.eval, to_dict(config.env), spec, history_path=files.eval_log, on_episode=keep)


class Run:
    """One training run: its directory, trainer, evaluator and controller, and the loop tying them."""

    def __init__(self, config: RunConfig, run_dir: Path, resume: bool, *, source=None,
                 evaluator_factory=ray_evaluator, trainer_factory=None, device: str | None = None):
        from learner.data import open_training_source

        self.started = time.perf_counter()
        self.config = config
        self.files = RunFiles(run_dir)
        self.files.checkpoints.mkdir(parents=True, exist_ok=True)
        for folder in (self.files.root, self.files.checkpoints):
            for stale in sweep_temp_files(folder):
                logger.warning("removed %s, left by a write that a kill interrupted", stale)
        self._to_numpy = state_dict_to_numpy
        device = device or torch_device(config.run.device)
        self.source = source if source is not None else open_training_source(
            config.env, Path(config.data.shards), config.run.seed, config.data, config.policy.action_chunk)
        latest = self.files.latest if resume and self.files.latest.is_file() else None
        self.trainer = (trainer_factory or new_or_resumed_trainer)(config, self.source, device, latest)
        self.trainer.metadata = {"env": to_dict(config.env)}
        self.controller = Controller.resume(config.controller, config.trainer.batch_size,
                                            config.trainer.updates_per_round, self.files.controller_log)
        if self.controller.stopped:
            outcome = self.controller.reopen_if_budget_raised()
            print(f"[learner] the controller had stopped this run; {outcome}", flush=True)
        self.evaluator: EvaluationService = evaluator_factory(config, self.files, self.trainer.policy_spec)
        self.rounds_log = JsonlAppender(self.files.train_log)
        self.state = RunState.load(self.files.state) if resume else RunState()
        self._held: dict[int, Evaluation] = {}
        self._confirming: set[int] = set()
        """Versions whose top-up the evaluator is playing; each holds back every later version."""
        self._top_up_played: dict[int, dict[int, dict[str, Any]]] = {}
        """Per version, the top-up episodes an interrupted session had played."""
        self._loader_wait_exported = 0.0
        self.eval_wait_seconds = 0.0
        self.training_seconds = 0.0
        self.metrics_endpoint: str | None = None
        self.stop_signal: str | None = None
        self.progress = RoundProgress()
        self.earlier_timing: dict[str, float] = dict(self.state.timing)
        self.state.sessions += 1
        if resume:
            self.restore_stage_two_origin()
            self.finish_interrupted_switch()

    def restore_stage_two_origin(self) -> None:
        """Give the resumed controller the step where stage two's training began, from ``state.json``:
        its log holds the origin only as of the last decision, which may predate
        ``stage_two_started``."""
        if self.controller.stage == 2 and self.state.stage_two_start is not None:
            self.controller.stage_two_started(self.state.stage_two_start)

    def finish_interrupted_switch(self) -> None:
        """Redo a switch to stage two that the controller logged but the run did not live to carry out.

        The decision is logged before the learner acts on it, so a kill in between leaves a log in stage
        two and ``latest.pt`` in stage one; the log is the record of what was decided.
        """
        if self.controller.stage != 2 or self.trainer.stage != 1:
            return
        record = next(r for r in reversed(self.controller.history)
                      if r["decision"]["action"] == "switch_to_stage_two")
        decision = Decision.from_dict(record["decision"])
        if not self.files.version(decision.reload_version).is_file():
            raise ConfigError(f"--resume {self.files.root}: the controller switched to stage two from "
                              f"version {decision.reload_version}, whose checkpoint is gone; the run cannot "
                              "continue")
        logger.warning("the run stopped between the switch decision and stage two; switching now")
        self.switch_to_stage_two(decision)

    def request_stop(self, signum: int, _frame) -> None:
        """First Ctrl-C / SIGTERM: stop after the current round; a second one interrupts at once."""
        self.stop_after_round(signal.Signals(signum).name)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    def stop_after_round(self, signal_name: str) -> None:
        self.stop_signal = signal_name
        self.progress.message(f"[learner] {signal_name}: stopping after this round (again to interrupt now)")

    def save_state(self) -> None:
        self.state.timing = self.timing()
        self.state.save(self.files.state)

    def timing(self) -> dict[str, float]:
        """Time counters over every process that worked on this run (earlier sessions included)."""
        now = {"training_seconds": self.training_seconds, "eval_handoff_seconds": self.eval_wait_seconds,
               "loader_wait_seconds": getattr(self.source, "wait_seconds", 0.0),
               "wall_seconds": time.perf_counter() - self.started}
        return {key: self.earlier_timing.get(key, 0.0) + value for key, value in now.items()}

    def observed_versions(self) -> set[int]:
        return {record["result"]["version"] for record in self.controller.history}

    def drop_rounds_after_checkpoint(self) -> None:
        """Rounds logged after the last checkpoint are trained again on resume: drop their records."""
        kept = [record for record in read_jsonl(self.files.train_log) if record["step"] <= self.trainer.step]
        rewrite_jsonl(self.files.train_log, kept)

    def resubmit_unfinished(self) -> None:
        """After a crash: feed evaluations that finished but were not yet observed, rerun lost ones
        (only the episodes of theirs that had not finished). The episode log keeps only the episodes of
        unfinished evaluations (a finished one has them in ``eval.jsonl``), so it does not grow per run."""
        finished = evaluations_by_version(read_jsonl(self.files.eval_log))
        logged = {version: {result["seed"] for result in evaluation.results}
                  for version, evaluation in finished.items()}
        unfinished = [record for record in read_jsonl(self.files.eval_episodes_log)
                      if record["seed"] not in logged.get(record["version"], ())]
        rewrite_jsonl(self.files.eval_episodes_log, unfinished)
        episodes: dict[int, dict[int, dict[str, Any]]] = {}
        for record in unfinished:
            episodes.setdefault(record["version"], {})[record["seed"]] = record["result"]
        observed = self.observed_versions()
        for version in sorted(self.state.submitted):
            if version in observed:
                continue
            if version in finished:  # its episodes still in the log belong to a top-up under way
                self._held[version] = finished[version]
                self._top_up_played[version] = episodes.get(version, {})
            elif self.files.version(version).is_file():
                kept = episodes.get(version, {})
                self.submit_saved_version(version, kept)
                logger.info("resubmitted version %d for evaluation (%d of its episodes had finished)",
                            version, len(kept))

    def submit_saved_version(self, version: int, finished: dict[int, dict[str, Any]],
                             top_up: int = 0) -> None:
        """Hand the evaluator a version from its checkpoint file (a rerun after a crash, or a top-up)."""
        payload = load_checkpoint(self.files.version(version))
        self.evaluator.submit(WeightsVersion(version, payload["step"], payload["stage"]),
                              self._to_numpy(payload["model"]), finished=finished, top_up=top_up)

    def submit_evaluation(self, force: bool = False) -> None:
        """Hand the current weights to the evaluator; while it is backed up, skip the version (and count
        it) or, with ``run.wait_for_evaluator``, wait for room first."""
        if not force and self.evaluator.outstanding() >= self.config.run.max_pending_evals:
            if not self.config.run.wait_for_evaluator:
                self.state.skipped_evals += 1
                logger.info("evaluator busy (%d pending): skipping this version",
                            self.evaluator.outstanding())
                return
            if not self.wait_for_evaluator_room():
                return
        self.state.version += 1
        weights = WeightsVersion(self.state.version, self.trainer.step, self.trainer.stage)
        self.trainer.save(self.files.version(weights.version))
        self.state.submitted.append(weights.version)
        self.state.last_submitted_step = self.trainer.step
        self.save_state()
        handed = time.perf_counter()
        self.evaluator.submit(weights, self._to_numpy(self.trainer.deployed_policy.state_dict()))
        self._count_eval_wait(time.perf_counter() - handed)

        metrics.WEIGHTS_VERSION.set(weights.version)

    def wait_for_evaluator_room(self) -> bool:
        """Observe finished evaluations until fewer than ``run.max_pending_evals`` wait. False when a
        decision made meanwhile switched or stopped the run, or a signal came: then the weights in hand
        are no longer the next version of the stage."""
        stage, waited = self.trainer.stage, time.perf_counter()
        while self.evaluator.outstanding() >= self.config.run.max_pending_evals:
            time.sleep(0.5)
            self.observe_finished()
            if self.controller.stopped or self.trainer.stage != stage or self.stop_signal is not None:
                break
        self._count_eval_wait(time.perf_counter() - waited)
        return not self.controller.stopped and self.trainer.stage == stage and self.stop_signal is None

    def _count_eval_wait(self, seconds: float) -> None:

        self.eval_wait_seconds += seconds
        metrics.EVAL_WAIT_SECONDS.inc(seconds)

    def observe_finished(self) -> None:
        """Feed finished evaluations to the controller in version order and act on its decisions."""
        for evaluation in self.evaluator.poll():
            if evaluation.is_top_up:
                self._confirming.discard(evaluation.version)
                evaluation = with_top_up(self._held[evaluation.version], evaluation)
            self._held[evaluation.version] = evaluation
        observed = self.observed_versions()
        for version in sorted(self._held):
            earlier = [v for v in self.state.submitted if v < version]
            if any(v not in observed and v not in self._held for v in earlier):
                break
            if self.awaiting_confirmation(self._held[version]):
                break
            evaluation = self._held.pop(version)
            decision = self.controller.observe(evaluation.result())
            observed.add(version)
            self.export_evaluation(evaluation, decision)
            top_up = evaluation.top_up_episodes
            pooled = f" on {evaluation.episodes - top_up} + {top_up} episodes" if top_up else ""
            self.progress.message(
                f"[learner] eval v{version} step {evaluation.step} stage {evaluation.stage}: success "
                f"{evaluation.success_rate:.2f} [{evaluation.ci_low:.2f}, {evaluation.ci_high:.2f}]{pooled} "
                f"-> {decision.action}: {decision.reason}")
            if decision.action == "switch_to_stage_two":
                self.switch_to_stage_two(decision)
        self.prune_checkpoints()

    def awaiting_confirmation(self, evaluation: Evaluation) -> bool:
        """True while ``evaluation`` waits for its top-up; asks the evaluator for it when a plateau or
        drop would end the stage on this evaluation and ``controller.confirm_episodes`` is set."""
        version = evaluation.version
        if version in self._confirming:
            return True
        if evaluation.top_up_episodes or not self.controller.needs_confirmation(evaluation.result()):
            return False
        count = self.config.controller.confirm_episodes
        self.submit_saved_version(version, self._top_up_played.pop(version, {}), top_up=count)
        self._confirming.add(version)

        metrics.EVAL_CONFIRMATIONS.inc()
        self.progress.message(f"[learner] eval v{version} step {evaluation.step} stage {evaluation.stage}: "
                              f"success {evaluation.success_rate:.2f} would end the stage; confirming it on "
                              f"{count} more episodes first")
        return True

    def confirmations(self) -> dict[str, int]:
        """Versions topped up before the controller observed them, and how many of those the pooled
        evaluation still ended the stage on."""
        topped_up = {version for version, evaluation in evaluations_by_version(
            read_jsonl(self.files.eval_log)).items() if evaluation.top_up_episodes}
        observed = {record["result"]["version"]: record["decision"]["trigger"]
                    for record in self.controller.history}
        asked = topped_up & observed.keys()
        return {"asked": len(asked), "upheld": sum(observed[v] in DECIDING_TRIGGERS for v in asked)}

    def export_evaluation(self, evaluation: Evaluation, decision: Decision) -> None:

        metrics.EVAL_VERSION.set(evaluation.version)
        metrics.EVAL_SUCCESS_RATE.set(evaluation.success_rate)
        metrics.EVAL_SUCCESS_CI_LOW.set(evaluation.ci_low)
        metrics.EVAL_SUCCESS_CI_HIGH.set(evaluation.ci_high)
        metrics.EVAL_EPISODES_PER_SECOND.set(evaluation.episodes_per_second)
        if self.controller.best is not None:
            metrics.EVAL_SUCCESS_PEAK.set(self.controller.best.success_rate)
        metrics.CONTROLLER_DECISIONS.labels(decision.action, decision.trigger.value).inc()

    def switch_to_stage_two(self, decision: Decision) -> None:
        self.trainer.load_weights(self.files.version(decision.reload_version),
                                  optimizer=not decision.reset_optimizer)
        self.trainer.set_stage(2, decision.batch_size, decision.updates_per_round, decision.reset_optimizer)
        self.state.stage_two_start = self.trainer.step
        self.controller.stage_two_started(self.trainer.step)

        metrics.STAGE.set(2)
        metrics.BATCH_SIZE.set(decision.batch_size)
        metrics.UPDATES_PER_ROUND.set(decision.updates_per_round)
        # state.json first: it holds where stage two began, which neither the decision log (it has the
        # decision's step) nor latest.pt says. A kill before latest.pt is saved redoes the switch.
        self.save_state()
        self.trainer.save(self.files.latest)
        self.progress.message(f"[learner] stage two from v{decision.reload_version}: batch "
                              f"{decision.batch_size}, updates/round {decision.updates_per_round}")

    def prune_checkpoints(self) -> None:
        """Keep the best version, the versions still to be observed, and nothing else."""
        best = self.controller.best.version if self.controller.best else None
        observed = self.observed_versions()
        for version in self.state.submitted:
            if version != best and version in observed:
                self.files.version(version).unlink(missing_ok=True)

    def export_round(self, stats) -> None:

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

    def stage_step_limit(self) -> int:
        """The step at which the current stage ends at the latest (run.max_steps caps both stages)."""
        start = self.state.stage_two_start if self.state.stage_two_start is not None else self.trainer.step
        return self.config.stage_step_limit(self.trainer.stage, start)

    def budget_reached(self) -> bool:
        """The current stage has used its steps."""
        return self.trainer.step >= self.stage_step_limit()

    def train(self) -> None:
        """Train until the controller stops the run or the budget is used and every evaluation is in.

        At a stage's budget the learner waits for the outstanding evaluations: the controller may
        still switch to stage two on them, and then training goes on.
        """
        while not self.controller.stopped and self.stop_signal is None:
            if self.budget_reached():
                if self.state.last_submitted_step != self.trainer.step:
                    self.submit_evaluation(force=True)
                if not self.evaluator.outstanding():
                    break
                time.sleep(0.5)
                self.observe_finished()
                continue
            iteration_started = time.perf_counter()
            stats = self.trainer.train_round()
            self.rounds_log.append(dataclasses.asdict(stats))
            self.export_round(stats)
            self.progress.round(stats, self.stage_step_limit())
            self.state.rounds += 1
            if self.state.rounds % self.config.eval.eval_every == 0:
                self.submit_evaluation()
            self.trainer.save(self.files.latest)
            self.save_state()
            self.evaluator.grow_to_fit()
            observing = time.perf_counter()
            self.observe_finished()
            self._count_eval_wait(time.perf_counter() - observing)
            self.training_seconds += time.perf_counter() - iteration_started
        self.observe_finished()
        self.progress.close()

    @staticmethod
    def stall_fraction(timing: dict[str, float]) -> float | None:
        """Share of the training loop's wall time spent waiting for batches or on evaluation hand-off."""
        if timing["training_seconds"] <= 0:
            return None
        return (timing["loader_wait_seconds"] + timing["eval_handoff_seconds"]) / timing["training_seconds"]

    def finish(self) -> dict[str, Any]:
        best = self.controller.best
        best_path = None
        if best is not None and self.files.version(best.version).is_file():
            best_path = self.files.best
            write_atomically(best_path, self.files.version(best.version).read_bytes())
        history = self.controller.history
        switch = next((r for r in history if r["decision"]["action"] == "switch_to_stage_two"), None)
        self.save_state()
        timing = self.timing()
        summary = {
            "task": self.config.env.task,
            "backbone": self.config.policy.backbone,
            "device": str(self.trainer.device),
            "precision": self.trainer.precision,
            "steps": self.trainer.step,
            "final_stage": self.trainer.stage,
            "stopped_by_controller": self.controller.stopped,
            "stopped_by_signal": self.stop_signal,
            "best": dataclasses.asdict(best) if best else None,
            "best_success_rate": best.success_rate if best else None,
            "best_checkpoint": str(best_path.relative_to(self.files.root)) if best_path else None,
            "stage_switch": {"at_version": switch["result"]["version"], "at_step": switch["result"]["step"],
                             "reason": switch["decision"]["reason"]} if switch else None,
            "evaluations": len(history),
            "skipped_evaluations": self.state.skipped_evals,
            "confirmations": self.confirmations(),
            "actor_deaths": self.evaluator.total_deaths,
            "loader_wait_seconds": timing["loader_wait_seconds"],
            "eval_handoff_seconds": timing["eval_handoff_seconds"],
            "training_seconds": timing["training_seconds"],
            "learner_stall_fraction": self.stall_fraction(timing),
            "metrics_endpoint": self.metrics_endpoint,
            "wall_seconds": timing["wall_seconds"],
            "sessions": self.state.sessions,
        }
        write_atomically(self.files.summary, json.dumps(summary, indent=1))
        return summary

    def execute(self, resume: bool) -> dict[str, Any]:
        """The whole run from here: pick up after a crash, train, write the summary, release the actors."""
        try:
            if resume:
                self.drop_rounds_after_checkpoint()
                self.resubmit_unfinished()
            self.train()
            return self.finish()
        finally:
            self.close()

    def close(self) -> None:
        self.evaluator.close()
        close = getattr(self.source, "close", None)
        if close:
            close()

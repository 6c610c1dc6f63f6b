"""The two-stage fine-tuning switch, decided from the evaluation curve.

GP2E's second stage (paper section IV-D) reloads the best stage-one checkpoint and continues with the
batch size × 0.8 and the updates per round × 0.9. The paper picks the moment by hand from curves such
as its Fig. 5; this controller picks it from the success rates the evaluator reports. It is pure logic
(no Ray, no torch): the learner feeds it one ``EvalResult`` per evaluated version and acts on the
``Decision`` it returns.

Two rule sets decide when a stage has stopped improving (``rule``); the step budgets end a stage under
either. ``trend`` (the default) judges the curve's recent slope; ``peak`` compares each estimate with the
stage's peak, pair by pair. ``python -m learner.controller_study`` measures both on simulated curves:
a curve that rises by less than one estimate's noise band per evaluation looks flat to the pairwise
rule, which then switches most still-rising curves (86-100 % at 20 episodes per version, 62 % at 100);
the trend rule pools a window's episodes and sees the rise.

Trend rule, per stage:

* Over the last ``window`` evaluations of the stage, a least-squares line of success rate against
  gradient step, each evaluation weighted by its episodes, and its slope's standard error from the
  window's pooled rate (Agresti-Caffo adjusted, so 0/n and n/n do not collapse it). Pooling the window's
  episodes is what makes a slow change visible that no single pair of estimates shows.
* The window's rise is the slope times the window's span in steps; its upper bound uses the slope plus
  ``trend_z`` standard errors. A threshold on the rise over the window, not on the slope per step,
  carries over between budgets: a run evaluated at the same number of versions per stage, ten times
  longer, has the same window in versions and the same ``min_rise``.
* Drop past the peak: the upper bound is below zero (the curve is falling).
* Plateau: the upper bound of the rise is below ``min_rise`` (the curve no longer rises by that much
  across the window).
* The same ``min_evals`` and ``min_peak_success`` gates as below.

Peak rule (``rule = "peak"``), per stage:

* New peak: a rate above the current peak by more than ``margin`` *and* by more than the noise band.
  The peak is a reference that only moves on a new peak, so a slow rise accumulates until it counts,
  and an estimate a little above the peak by luck does not reset the patience count.
* Plateau: ``patience`` evaluations in a row without a new peak.
* Drop past the peak: ``drop_k`` evaluations in a row below the best rate by more than the noise band.
* The noise band between two estimates is ``noise_z`` times their combined standard error,
  sqrt(se_a² + se_b²), each error taken after adding one success and one failure (Agresti-Caffo), so
  it never collapses to zero at 0/n or n/n or for a handful of episodes.
* No plateau or drop decision before ``min_evals`` evaluations in the stage (counting still runs), nor
  while the best success rate is not above ``min_peak_success``: a curve flat at zero is a policy
  that has not started to learn, not one past its peak (budgets still end the stage).

Stage two starts with its peak at the reloaded stage-one best, not empty: the stage begins from those
weights, so its question is whether it beats them. An empty peak would make the first, possibly
noisier, stage-two estimate the reference, and a stage two that never reaches the stage-one best
would then look like a healthy plateau instead of a stage that did not help. The best over both
stages is tracked throughout; it is the run's final artifact.

Contract with the learner: versions arrive once each, in increasing order within a stage; ``step`` counts
every update of the run and is not rewound by the reload. Results of stage-one versions that arrive
after the switch (the evaluator is asynchronous) only count for the best checkpoint. Every decision
is appended to a JSON-lines log with its reason, the numbers behind it and the controller's state, so
``Controller.resume`` continues a crashed run with the same history.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from common.contracts import EvalResult, Trigger
from common.jsonl import JsonlAppender, read_jsonl
from common.stats import Trend, adjusted_standard_error, success_trend

logger = logging.getLogger(__name__)

Action = Literal["continue", "switch_to_stage_two", "stop"]
RULES = ("trend", "peak")
STATE_FORMAT = 1
BUDGET_STOP_WORDS = "step budget reached"
DECIDING_TRIGGERS = (Trigger.PLATEAU, Trigger.DROP_PAST_PEAK)
"""The triggers the evaluation curve decides (the others are budgets, forced switches and late results)."""


def stop_was_a_budget(history: list[dict[str, Any]]) -> bool:
    """For decision logs written before ``stopped_by_budget`` was recorded: read it off the stop's reason."""
    stops = [record for record in history if record["decision"]["action"] == "stop"]
    return bool(stops) and BUDGET_STOP_WORDS in stops[0]["decision"]["reason"]


@dataclass
class ControllerConfig:
    """When to switch to stage two and when to stop; the ``[controller]`` table of a run config."""

    rule: str = "trend"
    """How a plateau or drop is recognised: "trend" (slope over the last ``window`` evaluations) or
    "peak" (each evaluation against the stage's peak: ``margin``, ``patience``, ``drop_k``, ``noise_z``)."""
    window: int = 8
    """Trend rule: the last evaluations of the stage whose pooled slope is judged."""
    min_rise: float = 0.14
    """Trend rule: a stage whose rise across the window (its upper bound) is below this has plateaued."""
    trend_z: float = 1.0
    """Trend rule: the slope's upper bound is the slope plus this many standard errors."""
    margin: float = 0.02
    """Smallest rise over the peak that counts as a new peak (it must also clear the noise band)."""
    patience: int = 5
    """Evaluations in a row without a new peak that make a plateau."""
    drop_k: int = 3
    """Evaluations in a row below the best by more than the noise band that make a drop past the peak."""
    noise_z: float = 1.0
    """Width of the noise band in combined standard errors."""
    min_evals: int = 3
    """Evaluations in a stage before a plateau or drop may end it."""
    min_peak_success: float = 0.0
    """A plateau or drop may end a stage only once the best success rate is above this."""
    batch_scale: float = 0.8
    """Stage-two batch size = stage-one batch size × this (paper: 0.8)."""
    updates_scale: float = 0.9
    """Stage-two updates per round = stage-one updates per round × this (paper: 0.9)."""
    reset_optimizer: bool = False
    """True: stage two starts with fresh optimizer state; False: keep the state saved with the checkpoint."""
    stage_one_max_steps: int | None = None
    """Switch at this run step even without a plateau or drop."""
    stage_two_max_steps: int | None = None
    """Stop after this many steps of stage two, counted from the step of the switching evaluation."""
    force_switch_at_eval: int | None = None
    """Switch at this stage-one evaluation at the latest (end-to-end tests)."""
    two_stage: bool = True
    """False: a stage-one plateau, drop or budget stops the run (the paper's ablations without #F)."""
    confirm_episodes: int = 0
    """When a plateau or drop would end a stage, first evaluate that version on this many more episodes
    (the evaluator's top-up seeds) and decide on the pooled episodes; 0: decide at once."""

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"rule must be one of {', '.join(RULES)}, got {self.rule!r}")
        if self.window < 2:
            raise ValueError(f"window must be at least 2 (a slope needs two evaluations), got {self.window}")
        if not math.isfinite(self.min_rise) or not math.isfinite(self.trend_z) or self.trend_z < 0.0:
            raise ValueError(f"min_rise must be finite and trend_z finite and >= 0, got {self.min_rise}, "
                             f"{self.trend_z}")
        at_least_one = {"patience": self.patience, "drop_k": self.drop_k, "min_evals": self.min_evals}
        for name, value in at_least_one.items():
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        optional_positive = {
            "stage_one_max_steps": self.stage_one_max_steps,
            "stage_two_max_steps": self.stage_two_max_steps,
            "force_switch_at_eval": self.force_switch_at_eval,
        }
        for name, value in optional_positive.items():
            if value is not None and value < 1:
                raise ValueError(f"{name} must be at least 1 when given, got {value}")
        if not 0.0 <= self.min_peak_success < 1.0:
            raise ValueError(f"min_peak_success must lie in [0, 1), got {self.min_peak_success}")
        if not 0.0 <= self.margin < 1.0:
            raise ValueError(f"margin must lie in [0, 1), got {self.margin}")
        if self.noise_z < 0.0:
            raise ValueError(f"noise_z must not be negative, got {self.noise_z}")
        for name, value in {"batch_scale": self.batch_scale, "updates_scale": self.updates_scale}.items():
            if value <= 0.0:
                raise ValueError(f"{name} must be positive, got {value}")
        if self.confirm_episodes < 0:
            raise ValueError(f"confirm_episodes must be >= 0 (0: decide at once), got "
                             f"{self.confirm_episodes}")

    def stage_end_step(self, stage: int, stage_two_origin: int | None) -> int | None:
        """The run step at which a stage's step budget ends it (None: no budget). Stage two's counts from
        ``stage_two_origin``, the step where its training began. ``RunConfig.stage_step_limit`` caps it
        by ``run.max_steps``; this is the one place the budgets become steps."""
        if stage == 1:
            return self.stage_one_max_steps
        if self.stage_two_max_steps is None or stage_two_origin is None:
            return None
        return stage_two_origin + self.stage_two_max_steps

    def evaluations_to_decide(self, stage: int) -> int:
        """The fewest evaluations of a stage after which a plateau or drop can end it. Stage two's peak
        starts at the reloaded best, so under the peak rule its first evaluation can already count."""
        if self.rule == "trend":
            return max(self.min_evals, self.window)
        return max(self.min_evals, min(self.patience, self.drop_k) + (1 if stage == 1 else 0))


@dataclass(frozen=True)
class Decision:
    """What the learner does next. The reload and stage-two settings are set only for a switch."""

    action: Action
    reason: str
    reload_version: int | None = None
    reload_step: int | None = None
    batch_size: int | None = None
    updates_per_round: int | None = None
    reset_optimizer: bool | None = None
    trigger: Trigger = Trigger.NONE
    """What ended the stage, for a switch or a stop (``NONE`` otherwise); the reason says it in words."""

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Decision:
        """From a decision log record; logs from before ``trigger`` was recorded read as ``NONE``."""
        return cls(**{**data, "trigger": Trigger(data.get("trigger", Trigger.NONE))})


def scaled(value: int, scale: float) -> int:
    """``value × scale`` rounded to the nearest integer (halves up), at least 1."""
    return max(1, math.floor(value * scale + 0.5))


class Controller:
    """Turns the sequence of evaluation results into continue / switch / stop decisions."""

    def __init__(
        self,
        config: ControllerConfig,
        batch_size: int,
        updates_per_round: int,
        log_path: str | Path | None = None,
    ) -> None:
        """``batch_size`` and ``updates_per_round`` are stage one's; the switch scales them."""
        if batch_size < 1 or updates_per_round < 1:
            raise ValueError(
                f"batch_size and updates_per_round must be at least 1, got {batch_size}, {updates_per_round}"
            )
        self.config = config
        self._log_path = Path(log_path) if log_path is not None else None
        self._log = JsonlAppender(self._log_path) if self._log_path is not None else None
        if self._log_path is not None and read_jsonl(self._log_path):
            raise ValueError(f"{self._log_path} already holds decisions; use Controller.resume to continue")
        self._batch_size = batch_size
        self._updates_per_round = updates_per_round
        self._stage = 1
        self._stopped = False
        self._stopped_by_budget = False
        self._peak: EvalResult | None = None
        self._best: EvalResult | None = None
        self._evals_in_stage = 0
        self._evals_since_peak = 0
        self._consecutive_drops = 0
        self._last_by_stage: dict[int, EvalResult] = {}
        self._stage_results: list[EvalResult] = []
        self._stage_two_origin_step: int | None = None
        self._history: list[dict[str, Any]] = []
        self._previewing = False

    @classmethod
    def resume(
        cls, config: ControllerConfig, batch_size: int, updates_per_round: int, log_path: str | Path
    ) -> Controller:
        """Rebuild the controller from its decision log (empty or missing: a fresh one) and keep appending.

        The state comes from the last committed record, not from replaying the results, so the decisions
        the learner already acted on stand even if the config changed between the runs.
        """
        log_path = Path(log_path)
        appender = JsonlAppender(log_path)
        records = read_jsonl(log_path)
        controller = cls(config, batch_size, updates_per_round)
        if records:
            controller.load_state_dict({**records[-1]["state"], "history": records})
        controller._log_path = log_path
        controller._log = appender
        return controller

    @property
    def stage(self) -> int:
        return self._stage

    @property
    def stopped(self) -> bool:
        return self._stopped

    @property
    def best(self) -> EvalResult | None:
        """Highest success rate seen over both stages: the run's final artifact. Ties go to the higher
        mean return, so a run whose success stays flat (at zero, early on) still ends with its most
        advanced policy; without returns, to the earliest."""
        return self._best

    @property
    def peak(self) -> EvalResult | None:
        """The current stage's reference for new peaks and plateaus."""
        return self._peak

    @property
    def batch_size(self) -> int:
        return self._batch_size

    @property
    def updates_per_round(self) -> int:
        return self._updates_per_round

    @property
    def history(self) -> list[dict[str, Any]]:
        """Every record written so far (the lines of the decision log), oldest first."""
        return copy.deepcopy(self._history)

    def stage_two_started(self, step: int) -> None:
        """Count the stage-two budget from ``step``, where stage-two training really began.

        The switch is decided on an evaluation that ran behind training; without this, the time the
        learner spent finishing stage-one rounds would come out of stage two's budget.
        """
        if self._stage != 2 or self._stage_two_origin_step is None:
            raise ValueError("stage_two_started is only meaningful right after a switch to stage two")
        self._stage_two_origin_step = max(self._stage_two_origin_step, step)

    def preview(self, result: EvalResult) -> Decision:
        """What ``observe(result)`` would decide, leaving this controller as it is and logging nothing."""
        trial = Controller(self.config, self._batch_size, self._updates_per_round)
        trial.load_state_dict({**self._snapshot(), "history": []})
        trial._previewing = True
        return trial.observe(result)

    def needs_confirmation(self, result: EvalResult) -> bool:
        """A plateau or drop would end the stage at ``result`` and ``confirm_episodes`` asks that it be
        confirmed: the learner tops the version's evaluation up first, and observes the pooled result.

        A false plateau on a still-rising curve is one noisy window; the top-up re-tests exactly that
        window at the moment it matters, which the study finds cheaper than more episodes per version.
        """
        return self.config.confirm_episodes > 0 and self.preview(result).trigger in DECIDING_TRIGGERS

    def observe(self, result: EvalResult) -> Decision:
        """Take one evaluation result and decide; the decision is logged before it is returned."""
        self._check_order(result)
        self._last_by_stage[result.stage] = result
        if self._stopped or result.stage < self._stage:
            decision, numbers = self._observe_outside_stage(result), {}
        else:
            decision, numbers = self._observe_in_stage(result)
        self._record(result, decision, numbers)
        return decision

    def _check_order(self, result: EvalResult) -> None:
        if result.stage > self._stage:
            raise ValueError(
                f"version {result.version} is reported as stage {result.stage}, but the controller "
                f"is in stage {self._stage}"
            )
        last = self._last_by_stage.get(result.stage)
        if last is not None and result.version <= last.version:
            raise ValueError(
                f"version {result.version} arrived after version {last.version} of stage {result.stage}; "
                "each version must be observed once, in increasing order"
            )
        if last is not None and result.step < last.step:
            raise ValueError(f"step {result.step} of version {result.version} is before step {last.step}")
        origin = self._stage_two_origin_step
        if result.stage == 2 and origin is not None and result.step < origin:
            raise ValueError(
                f"stage-two step {result.step} is before the switch at step {origin}; "
                "steps must count every update of the run and not rewind at the reload"
            )

    def _observe_outside_stage(self, result: EvalResult) -> Decision:
        """A late stage-one result or any result after the stop: it can only change the best."""
        became_best = self._update_best(result)
        note = " and is the new best" if became_best else ""
        if self._stopped:
            return Decision("stop", f"run already stopped; {result.describe()} was recorded{note}")
        return Decision(
            "continue",
            f"late stage-one result {result.describe()} counts only for the best checkpoint{note}",
            trigger=Trigger.LATE_RESULT,
        )

    def _observe_in_stage(self, result: EvalResult) -> tuple[Decision, dict[str, Any]]:
        config = self.config
        rate = result.success_rate
        previous_peak = self._peak
        self._evals_in_stage += 1
        self._stage_results.append(result)
        numbers: dict[str, Any] = {"success_rate": rate}
        if previous_peak is None:
            new_peak = True
        else:
            peak_band = self._noise_band(previous_peak, result)
            new_peak_above = previous_peak.success_rate + max(config.margin, peak_band)
            drop_band = self._noise_band(self._best, result)
            drop_below = self._best.success_rate - drop_band
            new_peak = rate > new_peak_above
            self._consecutive_drops = self._consecutive_drops + 1 if rate < drop_below else 0
            numbers |= {"new_peak_above": new_peak_above, "drop_below": drop_below, "drop_band": drop_band}
        if new_peak:
            self._peak = result
            self._evals_since_peak = 0
        else:
            self._evals_since_peak += 1
        trend = self._window_trend()
        if trend is not None:
            rise, rise_upper = self._window_rise(trend)
            numbers |= {"slope": trend.slope, "slope_standard_error": trend.standard_error,
                        "slope_upper": trend.upper, "rise": rise, "rise_upper": rise_upper,
                        "window_versions": [r.version for r in self._window()]}
        progress = (self._describe_progress(result, previous_peak, numbers) if config.rule == "peak"
                    else self._describe_trend(result, trend))
        self._update_best(result)
        numbers |= {
            "evals_in_stage": self._evals_in_stage,
            "evals_since_peak": self._evals_since_peak,
            "consecutive_drops": self._consecutive_drops,
        }
        ending = self._trigger(result, numbers, trend)
        if ending is None:
            if self._evals_in_stage < config.min_evals:
                progress += f"; decisions wait for {config.min_evals} evaluations in this stage"
            elif not self._learning_started():
                progress += (f"; no plateau or drop while the best success is not above "
                             f"min_peak_success {config.min_peak_success:.2f}")
            return Decision("continue", f"stage {self._stage}: {progress}"), numbers
        if self._stage == 1 and config.two_stage:
            return self._switch(result, *ending), numbers
        self._stopped_by_budget = ending[0] is Trigger.STEP_BUDGET
        return self._stop(*ending), numbers

    def _describe_progress(
        self, result: EvalResult, previous_peak: EvalResult | None, numbers: dict[str, Any]
    ) -> str:
        """One sentence on where ``result`` stands, with the thresholds it was held against."""
        if previous_peak is None:
            return f"first evaluation: {result.describe()} is the peak"
        needed = numbers["new_peak_above"]
        if self._peak is result:
            gain = result.success_rate - previous_peak.success_rate
            text = (
                f"new peak {result.describe()}, {gain:+.2f} over {previous_peak.describe()} "
                f"(needed > {needed:.3f})"
            )
        else:
            text = (
                f"{result.describe()}: no new peak for {self._evals_since_peak} of {self.config.patience} "
                f"evaluations (peak {previous_peak.describe()}; a new peak needs > {needed:.3f}"
                f"{', out of reach with this many episodes per evaluation' if needed >= 1 else ''})"
            )
        if self._consecutive_drops:
            shortfall = self._best.success_rate - result.success_rate
            text += (
                f"; below the best {self._best.describe()} by {shortfall:.2f}, more than the noise "
                f"{numbers['drop_band']:.3f}, for {self._consecutive_drops} of {self.config.drop_k} "
                "evaluations"
            )
        return text

    def _window(self) -> list[EvalResult]:
        return self._stage_results[-self.config.window:]

    def _window_trend(self) -> Trend | None:
        """The trend over the last ``window`` evaluations of the stage, once there are that many."""
        if self.config.rule != "trend" or len(self._stage_results) < self.config.window:
            return None
        return success_trend([(r.step, r.successes, r.episodes) for r in self._window()], self.config.trend_z)

    def _window_rise(self, trend: Trend) -> tuple[float, float]:
        """The window's rise and its upper bound: the slope (per 1,000 steps) times the window's span."""
        window = self._window()
        span = (window[-1].step - window[0].step) / 1000.0
        if span == 0.0:
            return 0.0, math.inf
        return trend.slope * span, trend.upper * span

    def _describe_rise(self, trend: Trend) -> str:
        window = self._window()
        rise, upper = self._window_rise(trend)
        return (f"a rise of {rise:+.3f} over versions {window[0].version}-{window[-1].version} (steps "
                f"{window[0].step}-{window[-1].step}, {sum(r.episodes for r in window)} episodes), at most "
                f"{upper:+.3f}")

    def _describe_trend(self, result: EvalResult, trend: Trend | None) -> str:
        """One sentence on the stage's rise across its window, with the bounds it is held against."""
        if trend is None:
            return (f"{result.describe()}: {len(self._stage_results)} of the {self.config.window} "
                    f"evaluations a trend needs")
        return (f"{result.describe()}: {self._describe_rise(trend)} (a plateau below "
                f"{self.config.min_rise:+.3f}, a drop below 0)")

    def _budget_trigger(self, result: EvalResult) -> str | None:
        """Why the current stage's step budget ends it at this result, or None."""
        origin = self._stage_two_origin_step
        end = self.config.stage_end_step(self._stage, origin)
        if end is None or result.step < end:
            return None
        if self._stage == 1:
            return f"stage-one step budget reached: step {result.step} >= {end}"
        return (f"stage-two step budget reached: {result.step - origin} steps since the switch at step "
                f"{origin} (budget {self.config.stage_two_max_steps})")

    def _trigger(self, result: EvalResult, numbers: dict[str, Any],
                 trend: Trend | None) -> tuple[Trigger, str] | None:
        """What ends the current stage at this result and why, in words; None if nothing does."""
        config = self.config
        forced_at = config.force_switch_at_eval
        if self._stage == 1 and forced_at is not None and self._evals_in_stage >= forced_at:
            return Trigger.FORCED, (f"forced by force_switch_at_eval={forced_at} at evaluation "
                                    f"{self._evals_in_stage}")
        budget = self._budget_trigger(result)
        if budget is not None:
            return Trigger.STEP_BUDGET, budget
        if self._evals_in_stage < config.min_evals or not self._learning_started():
            return None
        if config.rule == "trend":
            return self._trend_trigger(trend)
        if self._consecutive_drops >= config.drop_k:
            shortfall = self._best.success_rate - result.success_rate
            return Trigger.DROP_PAST_PEAK, (
                f"drop past the peak: {self._consecutive_drops} evaluations in a row below the best "
                f"{self._best.describe()} by more than the noise band (latest {result.describe()}, "
                f"{shortfall:.2f} below, noise {numbers['drop_band']:.3f})"
            )
        if self._evals_since_peak >= config.patience:
            return Trigger.PLATEAU, (
                f"plateau: no new peak for {self._evals_since_peak} evaluations "
                f"(peak {self._peak.describe()} of stage {self._peak.stage}; latest {result.describe()}, "
                f"a new peak needed > {numbers['new_peak_above']:.3f})"
            )
        return None

    def _trend_trigger(self, trend: Trend | None) -> tuple[Trigger, str] | None:
        if trend is None:
            return None
        _, upper = self._window_rise(trend)
        if upper < 0.0:
            return Trigger.DROP_PAST_PEAK, (f"drop past the peak: success is falling, "
                                            f"{self._describe_rise(trend)} < 0")
        if upper < self.config.min_rise:
            return Trigger.PLATEAU, (f"plateau: success no longer rises, {self._describe_rise(trend)} < "
                                     f"min_rise {self.config.min_rise:.3f}")
        return None

    def reopen_if_budget_raised(self) -> str:
        """Undo a stop that only a step budget caused, once this controller's config (a resumed run's,
        with raised budgets) lets the stage go on; plateau and drop stops stand. Says what it did."""
        if not self._stopped:
            return "not stopped"
        last = self._last_by_stage.get(self._stage)
        if not self._stopped_by_budget or last is None:
            return "stopped by a plateau, a drop or a forced switch; that decision stands"
        still = self._budget_trigger(last)
        if still is not None:
            key = "stage_one_max_steps" if self._stage == 1 else "stage_two_max_steps"
            return f"still stopped: {still}; raise controller.{key} to train on"
        self._stopped = self._stopped_by_budget = False
        return f"reopened: stage {self._stage} continues past step {last.step} under the raised budget"

    def _learning_started(self) -> bool:
        return self._best is not None and self._best.success_rate > self.config.min_peak_success

    def _switch(self, result: EvalResult, trigger: Trigger, why: str) -> Decision:
        reload = self._best
        batch_size = scaled(self._batch_size, self.config.batch_scale)
        updates = scaled(self._updates_per_round, self.config.updates_scale)
        optimizer = "fresh optimizer state" if self.config.reset_optimizer else "optimizer state kept"
        reason = (
            f"switch to stage two, {why}: reload version {reload.version} (step {reload.step}, "
            f"{reload.success_rate:.2f}), batch size {self._batch_size} -> {batch_size}, updates per round "
            f"{self._updates_per_round} -> {updates}, {optimizer}"
        )
        self._stage = 2
        self._batch_size, self._updates_per_round = batch_size, updates
        self._peak = reload
        self._evals_in_stage = self._evals_since_peak = self._consecutive_drops = 0
        self._stage_results = []
        self._stage_two_origin_step = result.step
        return Decision(
            "switch_to_stage_two",
            reason,
            reload_version=reload.version,
            reload_step=reload.step,
            batch_size=batch_size,
            updates_per_round=updates,
            reset_optimizer=self.config.reset_optimizer,
            trigger=trigger,
        )

    def _stop(self, trigger: Trigger, why: str) -> Decision:
        self._stopped = True
        best = self._best
        return Decision(
            "stop",
            f"stop in stage {self._stage}, {why}; final artifact: version {best.version} "
            f"(step {best.step}, stage {best.stage}, {best.success_rate:.2f})",
            trigger=trigger,
        )

    def _noise_band(self, reference: EvalResult, result: EvalResult) -> float:
        combined = math.hypot(
            adjusted_standard_error(reference.successes, reference.episodes),
            adjusted_standard_error(result.successes, result.episodes),
        )
        return self.config.noise_z * combined

    def _update_best(self, result: EvalResult) -> bool:
        best = self._best
        better = best is None or result.success_rate > best.success_rate or (
            result.success_rate == best.success_rate and result.mean_return is not None
            and best.mean_return is not None and result.mean_return > best.mean_return)
        if better:
            self._best = result
        return better

    def _record(self, result: EvalResult, decision: Decision, numbers: dict[str, Any]) -> None:
        if self._previewing:
            return
        record = {
            "time": time.time(),
            "result": dataclasses.asdict(result),
            "decision": dataclasses.asdict(decision),
            "numbers": numbers,
            "state": self._snapshot(),
        }
        if self._log is not None:
            self._log.append(record)
        self._history.append(record)
        logger.info("controller: %s (%s)", decision.action, decision.reason)

    def _snapshot(self) -> dict[str, Any]:
        def plain(result: EvalResult | None) -> dict[str, int] | None:
            return dataclasses.asdict(result) if result is not None else None

        return {
            "format": STATE_FORMAT,
            "stage": self._stage,
            "stopped": self._stopped,
            "stopped_by_budget": self._stopped_by_budget,
            "batch_size": self._batch_size,
            "updates_per_round": self._updates_per_round,
            "peak": plain(self._peak),
            "best": plain(self._best),
            "evals_in_stage": self._evals_in_stage,
            "evals_since_peak": self._evals_since_peak,
            "consecutive_drops": self._consecutive_drops,
            "last_by_stage": {str(stage): plain(last) for stage, last in self._last_by_stage.items()},
            "stage_results": [plain(result) for result in self._stage_results],
            "stage_two_origin_step": self._stage_two_origin_step,
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue, as JSON-compatible plain data (for checkpoints)."""
        return {**self._snapshot(), "history": copy.deepcopy(self._history)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from ``state_dict()`` output; the config stays the one this controller was built with."""
        if state.get("format") != STATE_FORMAT:
            raise ValueError(f"controller state has format {state.get('format')!r}, expected {STATE_FORMAT}")

        def result(data: dict[str, int] | None) -> EvalResult | None:
            return EvalResult(**data) if data is not None else None

        self._stage = state["stage"]
        self._stopped = state["stopped"]
        self._stopped_by_budget = state.get("stopped_by_budget",
                                            self._stopped and stop_was_a_budget(state["history"]))
        self._batch_size = state["batch_size"]
        self._updates_per_round = state["updates_per_round"]
        self._peak = result(state["peak"])
        self._best = result(state["best"])
        self._evals_in_stage = state["evals_in_stage"]
        self._evals_since_peak = state["evals_since_peak"]
        self._consecutive_drops = state["consecutive_drops"]
        self._last_by_stage = {int(stage): result(last) for stage, last in state["last_by_stage"].items()}
        self._stage_two_origin_step = state["stage_two_origin_step"]
        self._history = copy.deepcopy(state["history"])
        if "stage_results" in state:
            self._stage_results = [EvalResult(**data) for data in state["stage_results"]]
        else:  # logs from before the trend rule: the stage's own observations, none after a stop
            self._stage_results = [EvalResult(**record["result"]) for record in self._history
                                   if record["result"]["stage"] == self._stage
                                   and record["decision"].get("trigger") != Trigger.LATE_RESULT
                                   and not record["decision"]["reason"].startswith("run already stopped")]

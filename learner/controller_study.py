"""``python -m learner.controller_study``: the stage-switch rules on success curves whose truth is known.

A run's controller sees a success curve only through a few episodes per weights version. This study
draws synthetic stage-one curves of the shapes real runs show, draws each version's successes from a
binomial at the episodes per version a run evaluates, feeds them to the real ``Controller`` and scores
what it decided against the truth it could not see:

- ``plateau``: a saturating rise that comes within 0.02 of its final level at a known step;
- ``peak``: the same rise up to a peak, then a linear decline (overfitting);
- ``flat``: a noisy curve that never moves (its plateau is at the first evaluation);
- ``rising``: a straight rise over the whole budget (+0.3 to +0.55): a switch before the budget is false;
- ``late``: flat near zero (0-0.2) until a take-off at 0.15-0.6 of the budget (the quickstarts take off
  at about half of theirs), then a saturating rise to its plateau 0.2-0.35 of the budget later: a switch
  before that plateau came too early.

Per rule set and family it reports how often the stage ends by a plateau or drop before the step
budget, the detection delay after the true plateau or peak (versions and steps), the regret of
the checkpoint the stage hands on (the best version by the controller's estimates): the best true
success over the budget's versions minus the chosen version's true success, and the evaluation
episodes the stage cost. A rule set with ``confirm_episodes`` tops up a version on which it would
decide, as the learner does, from draws every rule set shares. Every rule set sees the
same curves and the same draws, so their differences are not sampling noise between them.

The cadence comes from a run config (``--config``, layered like ``learner.main``'s): steps per version =
``eval.eval_every`` x ``trainer.updates_per_round``, ``eval.episodes`` per version, the stage-one budget
``controller.stage_one_max_steps``. ``--episodes`` and ``--steps-per-version`` override it, to study
another evaluation budget. ``--replay RUN_DIR`` instead feeds a finished run's own stage-one
evaluations to each rule set and says what it would have decided.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import random
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

from common.atomic import write_atomically
from common.cli import run_cli
from common.config import ConfigError
from common.contracts import EvalResult, Trigger
from common.progress import CountProgress
from learner.controller import DECIDING_TRIGGERS, Controller, ControllerConfig

FAMILIES = ("plateau", "peak", "flat", "rising", "late")
PLATEAU_TOLERANCE = 0.02
"""A saturating curve has reached its plateau once it is within this of its final level."""


@dataclass(frozen=True)
class Curve:
    """One true stage-one curve at the evaluated steps, and where it stopped improving (None: never)."""

    family: str
    steps: tuple[int, ...]
    rates: tuple[float, ...]
    change_step: int | None


@dataclass(frozen=True)
class Cadence:
    """When a stage is evaluated and on how many episodes."""

    episodes: int
    steps_per_version: int
    budget: int

    def steps(self) -> tuple[int, ...]:
        """The evaluated steps of stage one: every ``steps_per_version``, and the budget itself (the run
        loop evaluates the last weights of a stage)."""
        regular = range(self.steps_per_version, self.budget, self.steps_per_version)
        return (*regular, self.budget)


def saturating(step: float, start: float, final: float, plateau_step: float) -> float:
    """A rise from ``start`` that is within ``PLATEAU_TOLERANCE`` of ``final`` at ``plateau_step``."""
    gap = final - start
    if gap <= PLATEAU_TOLERANCE or plateau_step <= 0:
        return final
    scale = plateau_step / math.log(gap / PLATEAU_TOLERANCE)
    return final - gap * math.exp(-step / scale)


def draw_curve(family: str, cadence: Cadence, rng: random.Random) -> Curve:
    steps = cadence.steps()
    budget = cadence.budget
    if family == "flat":
        level = rng.uniform(0.2, 0.95)
        return Curve(family, steps, tuple(level for _ in steps), steps[0])
    if family == "rising":
        start = rng.uniform(0.05, 0.4)
        rise = rng.uniform(0.3, 0.55)
        return Curve(family, steps, tuple(start + rise * step / budget for step in steps), None)
    start, final = rng.uniform(0.0, 0.3), rng.uniform(0.5, 0.95)
    if family == "plateau":
        plateau_step = rng.uniform(0.1, 0.6) * budget
        rates = tuple(saturating(step, start, final, plateau_step) for step in steps)
        return Curve(family, steps, rates, round(plateau_step))
    if family == "peak":
        peak_step = rng.uniform(0.2, 0.6) * budget
        decline = rng.uniform(0.15, 0.5)  # success lost over one budget's worth of steps past the peak
        top = saturating(peak_step, start, final, peak_step)
        rates = tuple(saturating(step, start, final, peak_step) if step <= peak_step
                      else max(0.0, top - decline * (step - peak_step) / budget) for step in steps)
        return Curve(family, steps, rates, round(peak_step))
    if family == "late":
        floor, final = rng.uniform(0.0, 0.2), rng.uniform(0.5, 0.95)
        take_off = rng.uniform(0.15, 0.6) * budget
        rise_steps = rng.uniform(0.2, 0.35) * budget
        rates = tuple(floor if step <= take_off else saturating(step - take_off, floor, final, rise_steps)
                      for step in steps)
        return Curve(family, steps, rates, round(take_off + rise_steps))
    raise ValueError(f"unknown curve family {family!r}; families: {', '.join(FAMILIES)}")


def draw_successes(curve: Curve, episodes: int, rng: random.Random) -> tuple[int, ...]:
    return tuple(sum(rng.random() < rate for _ in range(episodes)) for rate in curve.rates)


def draw_top_ups(curve: Curve, episodes: int, rng: random.Random) -> tuple[tuple[int, ...], ...]:
    """Per version, the running success count of up to ``episodes`` confirmation episodes: a rule set
    confirming with n episodes takes the n-th count, so every rule set sees the same draws."""
    counts = []
    for rate in curve.rates:
        running, total = [0], 0
        for _ in range(episodes):
            total += rng.random() < rate
            running.append(total)
        counts.append(tuple(running))
    return tuple(counts)


@dataclass(frozen=True)
class Outcome:
    """What one rule set decided on one curve."""

    decided: bool
    """The stage ended by a plateau or drop before its budget."""
    delay_versions: int | None
    delay_steps: int | None
    regret: float
    episodes: int
    """Evaluation episodes the stage played, confirmations included."""


def run_stage_one(config: ControllerConfig, curve: Curve, successes: tuple[int, ...], episodes: int,
                  top_ups: tuple[tuple[int, ...], ...] = ()) -> Outcome:
    """Feed one curve's draws to a fresh controller until stage one ends; score its decision. With
    ``confirm_episodes``, a result that would end the stage is first pooled with that many of
    ``top_ups``' draws, as the learner does."""
    controller = Controller(config, batch_size=64, updates_per_round=100)
    trigger, end_index, played = Trigger.NONE, len(curve.steps) - 1, 0
    confirm = config.confirm_episodes
    for index, (step, count) in enumerate(zip(curve.steps, successes, strict=True)):
        result = EvalResult(version=index + 1, step=step, stage=1, successes=count, episodes=episodes)
        played += episodes
        if controller.needs_confirmation(result):
            result = dataclasses.replace(result, successes=count + top_ups[index][confirm],
                                         episodes=episodes + confirm)
            played += confirm
        decision = controller.observe(result)
        if decision.action != "continue":
            trigger, end_index = decision.trigger, index
            break
    chosen = controller.best.version - 1
    regret = max(curve.rates) - curve.rates[chosen]
    decided = trigger in DECIDING_TRIGGERS
    delay_versions = delay_steps = None
    if decided and curve.change_step is not None:
        change_index = next(i for i, step in enumerate(curve.steps) if step >= curve.change_step)
        delay_versions = end_index - change_index
        delay_steps = curve.steps[end_index] - curve.change_step
    return Outcome(decided, delay_versions, delay_steps, regret, played)


@dataclass(frozen=True)
class FamilySummary:
    family: str
    curves: int
    decided_fraction: float
    early_fraction: float
    """Ended by a plateau or drop before the curve's true plateau or peak."""
    median_delay_versions: float | None
    median_delay_steps: float | None
    median_regret: float
    p90_regret: float
    mean_episodes: float
    """Evaluation episodes per stage, confirmations included: what the rule set costs."""


def summarise(family: str, outcomes: list[Outcome]) -> FamilySummary:
    delays = [o for o in outcomes if o.delay_versions is not None]
    regrets = sorted(o.regret for o in outcomes)
    return FamilySummary(
        family=family, curves=len(outcomes),
        decided_fraction=sum(o.decided for o in outcomes) / len(outcomes),
        early_fraction=sum(o.delay_steps is not None and o.delay_steps < 0 for o in outcomes) / len(outcomes),
        median_delay_versions=statistics.median(o.delay_versions for o in delays) if delays else None,
        median_delay_steps=statistics.median(o.delay_steps for o in delays) if delays else None,
        median_regret=statistics.median(regrets),
        p90_regret=regrets[min(len(regrets) - 1, math.ceil(0.9 * len(regrets)) - 1)],
        mean_episodes=statistics.fmean(o.episodes for o in outcomes))


def study(rule_sets: dict[str, ControllerConfig], cadence: Cadence, curves_per_family: int,
          seed: int, show_progress: bool = False) -> dict[str, list[FamilySummary]]:
    """Every rule set on the same curves and draws: per rule set, one summary per family."""
    rng = random.Random(seed)
    drawn = [(curve, draw_successes(curve, cadence.episodes, rng))
             for family in FAMILIES for curve in (draw_curve(family, cadence, rng)
                                                  for _ in range(curves_per_family))]
    curves = [curve for curve, _ in drawn]
    most_confirming = max(config.confirm_episodes for config in rule_sets.values())
    top_up_rng = random.Random(seed + 1)  # apart, so that the draws above do not depend on the rule sets
    top_ups = [draw_top_ups(curve, most_confirming, top_up_rng) if most_confirming else ()
               for curve in curves]
    results = {}
    total = len(rule_sets) * len(drawn)
    progress = CountProgress(total, "controller study", "curve") if show_progress else None
    for name, config in rule_sets.items():
        config = dataclasses.replace(config, stage_one_max_steps=cadence.budget, two_stage=True)
        outcomes = {family: [] for family in FAMILIES}
        for (curve, successes), curve_top_ups in zip(drawn, top_ups, strict=True):
            outcomes[curve.family].append(run_stage_one(config, curve, successes, cadence.episodes,
                                                        curve_top_ups))
        results[name] = [summarise(family, outcomes[family]) for family in FAMILIES]
        if progress is not None:
            progress.update(len(results) * len(drawn), name)
    if progress is not None:
        progress.close()
    return results


def alternative_rule_sets(config: ControllerConfig, episodes: int) -> dict[str, ControllerConfig]:
    """The config's own rules and the alternatives the study compares them with: the peak rule, trend
    windows and thresholds, and confirmations of one and two versions' worth of ``episodes``."""
    peak = dataclasses.replace(config, rule="peak", confirm_episodes=0)
    sets = {
        "this config": config,
        "this config, deciding at once": dataclasses.replace(config, confirm_episodes=0),
        f"this config, confirming on {episodes}": dataclasses.replace(config, confirm_episodes=episodes),
        f"this config, confirming on {2 * episodes}": dataclasses.replace(config,
                                                                            confirm_episodes=2 * episodes),
        "peak, patience 3, drop_k 2": dataclasses.replace(peak, patience=3, drop_k=2),
        "peak, patience 5, drop_k 3": dataclasses.replace(peak, patience=5, drop_k=3),
    }
    for window in (4, 5, 6, 8):
        for trend_z in (1.0, 1.5):
            for min_rise in (0.05, 0.1, 0.14, 0.2):
                sets[f"trend, window {window}, z {trend_z}, min_rise {min_rise}"] = dataclasses.replace(
                    config, rule="trend", window=window, trend_z=trend_z, min_rise=min_rise,
                    confirm_episodes=0)
    for trend_z in (0.5, 1.0):
        for min_rise in (0.1, 0.14):
            for confirm in (episodes, 2 * episodes):
                sets[f"trend, window 8, z {trend_z}, min_rise {min_rise}, confirming on {confirm}"] = (
                    dataclasses.replace(config, rule="trend", window=8, trend_z=trend_z, min_rise=min_rise,
                                        confirm_episodes=confirm))
    distinct: dict[str, ControllerConfig] = {}
    for name, rules in sets.items():
        if rules not in distinct.values():
            distinct[name] = rules
    return distinct


def format_study(results: dict[str, list[FamilySummary]], cadence: Cadence) -> str:
    """Markdown: one row per rule set, the targets' columns first."""
    def cell(value: float | None, digits: int = 1) -> str:
        return "n/a" if value is None else f"{value:,.{digits}f}"

    lines = [f"Cadence: {cadence.episodes} episodes per version, a version every "
             f"{cadence.steps_per_version:,} steps, stage-one budget {cadence.budget:,} steps "
             f"({len(cadence.steps())} versions).", "",
             "| rules | plateau: decided | peak: decided | rising: false switches | flat: decided "
             "| median delay, plateau / peak (versions; steps) | median regret plateau / peak / rising "
             "| p90 regret plateau / peak | late rise: switched before its plateau; median regret "
             "| episodes per stage, plateau / rising |",
             "|---" * 10 + "|"]
    for name, summaries in results.items():
        by = {s.family: s for s in summaries}
        plateau, peak, flat, rising, late = by["plateau"], by["peak"], by["flat"], by["rising"], by["late"]
        lines.append(
            f"| {name} | {plateau.decided_fraction:.0%} | {peak.decided_fraction:.0%} "
            f"| {rising.decided_fraction:.0%} | {flat.decided_fraction:.0%} "
            f"| {cell(plateau.median_delay_versions)} / {cell(peak.median_delay_versions)}; "
            f"{cell(plateau.median_delay_steps, 0)} / {cell(peak.median_delay_steps, 0)} "
            f"| {plateau.median_regret:.3f} / {peak.median_regret:.3f} / {rising.median_regret:.3f} "
            f"| {plateau.p90_regret:.3f} / {peak.p90_regret:.3f} "
            f"| {late.early_fraction:.0%}; {late.median_regret:.3f} "
            f"| {plateau.mean_episodes:.0f} / {rising.mean_episodes:.0f} |")
    return "\n".join(lines)


def replay(run_dir: Path, rule_sets: dict[str, ControllerConfig]) -> list[str]:
    """What each rule set would have decided on a finished run's own stage-one evaluations."""
    from evaluator.report import RunRecords

    run = RunRecords.load(run_dir)
    stage_one = [e for e in run.evaluations if e["stage"] == 1]
    if not stage_one:
        raise ConfigError(f"{run_dir}: no stage-one evaluation in its eval.jsonl; nothing to replay")
    budget = run.config["controller"].get("stage_one_max_steps") or run.config["run"]["max_steps"]
    curve = ", ".join(f"{e['successes']}/{e['episodes']}@{e['step']:,}" for e in stage_one)
    lines = [f"{run_dir}: {curve} (stage-one budget {budget:,})"]
    for name, config in rule_sets.items():
        controller = Controller(dataclasses.replace(config, stage_one_max_steps=budget), 64, 100)
        decision = None
        for evaluation in sorted(stage_one, key=lambda e: e["version"]):
            decision = controller.observe(EvalResult(version=evaluation["version"], step=evaluation["step"],
                                                     stage=1, successes=evaluation["successes"],
                                                     episodes=evaluation["episodes"]))
            if decision.action != "continue":
                break
        lines.append(f"  {name}: {decision.action} ({decision.trigger.value}): {decision.reason}")
    return lines


def cadence_of(config, episodes: int | None, steps_per_version: int | None) -> Cadence:
    every = config.eval.eval_every * config.trainer.updates_per_round
    return Cadence(episodes=episodes or config.eval.episodes, steps_per_version=steps_per_version or every,
                   budget=config.stage_one_step_limit())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m learner.controller_study",
                                     description=__doc__.split("\n\n")[0].split(": ", 1)[1],
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", action="append", default=[], metavar="FILE.toml",
                        help="run config whose [controller] rules and evaluation cadence are studied "
                        "(repeat to layer; default: the quickstart)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override one config key, as in learner.main")
    parser.add_argument("--episodes", type=int, help="episodes per version (default: eval.episodes)")
    parser.add_argument("--steps-per-version", type=int,
                        help="gradient steps between versions "
                        "(default: eval.eval_every x trainer.updates_per_round)")
    parser.add_argument("--curves", type=int, default=200, help="curves per family (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the curves and draws (default 0)")
    parser.add_argument("--compare", action="store_true",
                        help="also run the alternative rule sets (peak rule, trend windows and thresholds)")
    parser.add_argument("--replay", nargs="+", metavar="RUN_DIR", default=[],
                        help="instead of simulating, replay these finished runs' stage-one evaluations")
    parser.add_argument("--json", metavar="OUT", help="also write the summaries as JSON")
    parser.add_argument("--markdown", metavar="OUT", help="also write the table to this Markdown file")
    args = parser.parse_args(argv)
    from learner.config import load_run_config

    config = load_run_config(args.config, args.overrides)
    for name in ("episodes", "steps_per_version", "curves"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be at least 1, got {value}")
    own = {"this config": config.controller}
    cadence = cadence_of(config, args.episodes, args.steps_per_version)
    rule_sets = alternative_rule_sets(config.controller, cadence.episodes) if args.compare else own
    if args.replay:
        text = "\n".join(line for run_dir in args.replay for line in replay(Path(run_dir), rule_sets)) + "\n"
        print(text, end="")
        if args.markdown:
            write_atomically(args.markdown, text)
        return 0
    results = study(rule_sets, cadence, args.curves, args.seed, show_progress=True)
    text = format_study(results, cadence) + "\n"
    print(text, end="")
    if args.markdown:
        write_atomically(args.markdown, text)
    if args.json:
        payload = {"cadence": dataclasses.asdict(cadence), "curves_per_family": args.curves,
                   "seed": args.seed,
                   "rule_sets": {name: {"config": dataclasses.asdict(rule_sets[name]),
                                        "families": [dataclasses.asdict(s) for s in summaries]}
                                 for name, summaries in results.items()}}
        write_atomically(args.json, json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""``python -m evaluator.table RUN_DIR...``: the paper's Table I over training seeds, from finished runs.

Each RUN_DIR is a finished ``python -m learner.main`` run whose chosen checkpoint was then evaluated
with ``python -m evaluator.main --checkpoint RUN_DIR/best.pt --json RUN_DIR/eval_best.json``. Runs are
grouped by method (backbone and two-stage flag, named after the paper's ablation) and task. The first
table gives success mean ± std over each group's training seeds; the second one row per run: its
success with the 95% Wilson interval, the checkpoint the controller chose, the stage switch and the
stop with what triggered each (plateau, drop past the peak, step budget), the last validation loss and
the wall times. With more than one method, a third table compares each method with
the first (I: PointNet where present) over the training seeds both ran. Nothing is re-evaluated, so
the tables are exactly the numbers the runs wrote.

``--ablation`` instead makes one row per run, named by its directory, against the first RUN_DIR as the
reference: success with its 95% Wilson interval, the difference to the reference with its 95%
interval (Newcombe), and, where both were evaluated on the same seeds, McNemar's exact p-value over
the seeds on which exactly one of the two succeeded.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from common.atomic import write_atomically
from common.cli import run_cli
from common.config import ConfigError
from common.run_files import RunFiles
from common.stats import (
    difference_interval,
    format_mean_std,
    format_p_value,
    format_table,
    paired_comparison,
    wilson_interval,
)
from evaluator.report import RunRecords, distinct_names, trigger_of

DEFAULT_EVAL_FILE = RunFiles(Path()).best_evaluation.name
METHOD_NAMES = {
    ("pointnet", False): "I: PointNet",
    ("pointnet", True): "II: PointNet + two-stage",
    ("gp2e", False): "III: GP2E",
    ("gp2e", True): "IV: GP2E + two-stage",
}


@dataclass(frozen=True)
class SeedRun:
    """One training seed of one method: what its run wrote and what evaluator.main measured."""

    run_dir: Path
    task: str
    method: str
    rule: str
    seed: int
    successes: int
    episodes: int
    chosen: dict
    steps: int
    switch_step: int | None
    switch_trigger: str | None
    stop: str
    """What ended the run: the controller's trigger, else the run's step ceiling or a signal."""
    training_seconds: float
    wall_seconds: float
    last_validation_loss: float | None
    episode_successes: dict[int, bool]  # seed -> success, over every evaluated episode

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes


def method_name(config: dict) -> str:
    backbone = config["policy"]["backbone"]
    return METHOD_NAMES.get((backbone, bool(config["controller"]["two_stage"])), backbone)


def controller_rule(config: dict) -> str:
    """The controller's plateau rule; runs from before the trend rule used the peak rule."""
    return config["controller"].get("rule", "peak")


def name_by_rule_where_it_differs(runs: list[SeedRun]) -> list[SeedRun]:
    """A method whose runs used different controller rules becomes one method per rule, named so, for a
    table that compares the rules (the earlier runs keep their plain name otherwise)."""
    rules: dict[str, set[str]] = {}
    for run in runs:
        rules.setdefault(run.method, set()).add(run.rule)
    return [dataclasses.replace(run, method=f"{run.method}, {run.rule} rule") if len(rules[run.method]) > 1
            else run for run in runs]


def load_seed_run(run_dir: str | Path, eval_file: str = DEFAULT_EVAL_FILE) -> SeedRun:
    run = RunRecords.load(run_dir)
    run_dir, summary = run.run_dir, run.summary
    if summary is None:
        raise FileNotFoundError(f"{RunFiles(run_dir).summary} does not exist: the run has not finished; "
                                f"finish it with python -m learner.main --resume {run_dir}")
    eval_path = run_dir / eval_file
    if not eval_path.is_file():
        raise FileNotFoundError(f"{eval_path} does not exist: evaluate it first: python -m evaluator.main "
                                f"--checkpoint {RunFiles(run_dir).best} --json {eval_path}")
    evaluations = json.loads(eval_path.read_text())
    if not evaluations:
        raise ConfigError(f"{eval_path} holds no evaluation; rerun python -m evaluator.main")
    switch = summary.get("stage_switch") or {}
    losses = [record["validation_loss"] for record in run.rounds if record.get("validation_loss") is not None]
    stop = trigger_of(run.stop_decision())
    if stop is None:
        signal_name = summary.get("stopped_by_signal")
        stop = f"signal {signal_name}" if signal_name else "run.max_steps"
    return SeedRun(run_dir=run_dir, task=run.task, method=method_name(run.config),
                   rule=controller_rule(run.config), seed=int(run.config["run"]["seed"]),
                   successes=sum(record["successes"] for record in evaluations),
                   episodes=sum(record["episodes"] for record in evaluations),
                   chosen=summary.get("best") or {}, steps=int(summary["steps"]),
                   switch_step=switch.get("at_step"), switch_trigger=trigger_of(run.switch_decision()),
                   stop=stop, training_seconds=float(summary["training_seconds"]),
                   wall_seconds=float(summary["wall_seconds"]),
                   last_validation_loss=losses[-1] if losses else None,
                   episode_successes={int(episode["seed"]): bool(episode["success"])
                                      for record in evaluations for episode in record.get("results", [])})


def group_runs(runs: list[SeedRun]) -> dict[str, dict[str, list[SeedRun]]]:
    """``groups[method][task]``: that method's runs on that task in seed order; a seed twice is an error."""
    groups: dict[str, dict[str, list[SeedRun]]] = {}
    for run in sorted(runs, key=lambda run: (run.method, run.task, run.seed)):
        same = groups.setdefault(run.method, {}).setdefault(run.task, [])
        if any(other.seed == run.seed for other in same):
            raise ConfigError(f"two runs of {run.method} on {run.task} with training seed {run.seed}: "
                              f"{same[0].run_dir} and {run.run_dir}; pass one of them")
        same.append(run)
    return groups


def success_table(runs: list[SeedRun]) -> str:
    """Table I form: success mean ± std over training seeds per method and task."""
    groups = group_runs(runs)
    tasks = sorted({run.task for run in runs})
    for method, per_task in groups.items():
        if sorted(per_task) != tasks:
            raise ConfigError(f"{method} has runs on {', '.join(sorted(per_task))} but the table has "
                              f"{', '.join(tasks)}; pass every method's runs on the same tasks")
    return format_table({method: {task: [run.success_rate for run in per_task[task]] for task in tasks}
                         for method, per_task in groups.items()})


def describe_checkpoint(chosen: dict) -> str:
    if not chosen:
        return "none evaluated"
    return f"v{chosen['version']}, step {chosen['step']:,}, stage {chosen['stage']}"


def runs_table(runs: list[SeedRun]) -> str:
    """One row per run, then the mean over seeds for each method and task."""
    lines = ["| method | task | training seed | success (95% CI) | chosen checkpoint | steps | stage switch "
             "| stop | last validation loss | training / whole run |", "|---" * 10 + "|"]
    for method, per_task in group_runs(runs).items():
        for task, seeds in per_task.items():
            for run in seeds:
                low, high = wilson_interval(run.successes, run.episodes)
                switch = "none" if run.switch_step is None else f"step {run.switch_step:,}"
                if run.switch_trigger is not None:
                    switch += f" ({run.switch_trigger})"
                success = f"{run.successes}/{run.episodes} = {run.success_rate:.2f} ({low:.2f}–{high:.2f})"
                checkpoint = describe_checkpoint(run.chosen)
                loss = "n/a" if run.last_validation_loss is None else f"{run.last_validation_loss:.4f}"
                times = f"{run.training_seconds:,.0f} s / {run.wall_seconds:,.0f} s"
                lines.append(f"| {method} | {task} | {run.seed} | {success} | {checkpoint} | {run.steps:,} "
                             f"| {switch} | {run.stop} | {loss} | {times} |")
            rates = [run.success_rate for run in seeds]
            training = format_mean_std([run.training_seconds for run in seeds], digits=0)
            wall = format_mean_std([run.wall_seconds for run in seeds], digits=0)
            known = [run.last_validation_loss for run in seeds if run.last_validation_loss is not None]
            loss = format_mean_std(known, digits=4) if known else "n/a"
            lines.append(f"| **{method}** | {task} | mean of {len(seeds)} | **{format_mean_std(rates)}** "
                         f"| | | | | {loss} | {training} s / {wall} s |")
    return "\n".join(lines)


def difference_cell(successes: int, episodes: int, reference_successes: int, reference_episodes: int) -> str:
    """``+0.09 (+0.02 to +0.15)``: the first rate minus the reference, with Newcombe's 95% interval."""
    low, high = difference_interval(successes, episodes, reference_successes, reference_episodes)
    difference = successes / episodes - reference_successes / reference_episodes
    return f"{difference:+.2f} ({low:+.2f} to {high:+.2f})"


def same_episode_seeds(run: SeedRun, reference: SeedRun) -> bool:
    """Both runs were evaluated episode by episode on one seed list, so they can be paired."""
    return bool(run.episode_successes) and run.episode_successes.keys() == reference.episode_successes.keys()


def comparison_table(runs: list[SeedRun], against: str | None = None) -> str:
    """Each method against the first (or ``against``), per task, over the training seeds both ran ("" for
    one method).

    The difference of success is pooled over those seeds' episodes, with Newcombe's 95% interval (which
    treats the two as independent, so it is wider than the pairing warrants). Where each seed's two runs
    were evaluated on the same episode seeds, McNemar's exact p-value is taken over the (training seed,
    episode seed) pairs, with the counts of pairs that succeed with both, only the method, only the
    reference. The interval holds these training seeds fixed; the per-seed differences show how much
    the training seed moves it.
    """
    groups = group_runs(runs)
    methods = list(groups)
    if against is not None and against not in groups:
        raise ConfigError(f"--against {against!r} names no method of these runs; methods: "
                          f"{', '.join(methods)}")
    if len(methods) < 2:
        return ""
    reference_method = against or methods[0]
    lines = [f"| method | against | task | training seeds | difference (95% CI) | paired p (McNemar) "
             f"| both / only the method / only {reference_method} | per training seed |", "|---" * 8 + "|"]
    for method in (method for method in methods if method != reference_method):
        for task, seeds in groups[method].items():
            references = {run.seed: run for run in groups[reference_method].get(task, [])}
            pairs = [(run, references[run.seed]) for run in seeds if run.seed in references]
            if not pairs:
                continue
            successes = sum(run.successes for run, _ in pairs)
            episodes = sum(run.episodes for run, _ in pairs)
            reference_successes = sum(reference.successes for _, reference in pairs)
            reference_episodes = sum(reference.episodes for _, reference in pairs)
            paired, counts = "other seeds", ""
            if all(same_episode_seeds(run, reference) for run, reference in pairs):
                comparison = paired_comparison(
                    {(run.seed, seed): ok for run, _ in pairs for seed, ok in run.episode_successes.items()},
                    {(ref.seed, seed): ok for _, ref in pairs for seed, ok in ref.episode_successes.items()})
                paired = format_p_value(comparison.p_value)
                counts = f"{comparison.both} / {comparison.only_first} / {comparison.only_second}"
            per_seed = ", ".join(f"{run.seed}: {run.success_rate - reference.success_rate:+.2f}"
                                 for run, reference in pairs)
            interval = difference_cell(successes, episodes, reference_successes, reference_episodes)
            lines.append(f"| {method} | {reference_method} | {task} | {len(pairs)} | {interval} | {paired} "
                         f"| {counts} | {per_seed} |")
    return "\n".join(lines)


def ablation_table(runs: list[SeedRun]) -> str:
    """One row per run against the first: success, difference with its interval, paired p-value."""
    reference = runs[0]
    names = distinct_names([run.run_dir for run in runs])
    lines = ["| run | method | success (95% CI) | difference to " + names[0] + " (95% CI) "
             "| paired p (McNemar) | steps | last validation loss |", "|---" * 7 + "|"]
    for run, name in zip(runs, names, strict=True):
        low, high = wilson_interval(run.successes, run.episodes)
        success = f"{run.successes}/{run.episodes} = {run.success_rate:.2f} ({low:.2f}–{high:.2f})"
        if run is reference:
            difference, paired = "reference", ""
        else:
            difference = difference_cell(run.successes, run.episodes, reference.successes, reference.episodes)
            paired = (format_p_value(paired_comparison(run.episode_successes, reference.episode_successes)
                                     .p_value) if same_episode_seeds(run, reference) else "other seeds")
        loss = "n/a" if run.last_validation_loss is None else f"{run.last_validation_loss:.4f}"
        lines.append(f"| {name} | {run.method} | {success} | {difference} | {paired} "
                     f"| {run.steps:,} | {loss} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluator.table", description=__doc__.split("\n\n")[0]
                                     .split(": ", 1)[1], epilog=__doc__.split("\n\n")[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="finished, evaluated run directories")
    parser.add_argument("--eval-file", default=DEFAULT_EVAL_FILE,
                        help="the evaluator.main --json file inside each run directory "
                        f"(default {DEFAULT_EVAL_FILE})")
    parser.add_argument("--markdown", metavar="OUT", help="also write the tables to this Markdown file")
    parser.add_argument("--against", metavar="METHOD",
                        help="compare every method with this one (a name from the first table) instead of "
                        "with the first")
    parser.add_argument("--ablation", action="store_true",
                        help="one row per run against the first RUN_DIR (an ablation from one reference)")
    args = parser.parse_args(argv)
    runs = name_by_rule_where_it_differs([load_seed_run(run_dir, args.eval_file)
                                          for run_dir in args.run_dirs])
    if args.ablation:
        text = ablation_table(runs) + "\n"
    else:
        tables = [success_table(runs), runs_table(runs), comparison_table(runs, args.against)]
        text = "\n\n".join(table for table in tables if table) + "\n"
    print(text, end="")
    if args.markdown:
        write_atomically(args.markdown, text)
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

"""``python -m evaluator.curves RUN_DIR... --out curves.png``: several runs' loss curves side by side.

For runs that differ in one setting, such as ``trainer.amp``: is the difference larger than between runs
that differ only by chance? Each run is labelled by its directory name and the precision its summary
records. The plot has the training and validation loss of every run over all its rounds, the stage
switch marked. The printed table holds the validation loss at the stage-one steps every run logged
(after a switch the runs' batches and reloaded weights differ), then, for each pair of runs, the mean
and largest absolute log ratio of their validation losses over those steps: 0.10 means about 10 % apart.
"""

from __future__ import annotations

import argparse
import io
import itertools
import math
import sys
from pathlib import Path
from typing import Any

from common.atomic import write_atomically
from common.cli import run_cli
from common.config import ConfigError
from evaluator.report import RunRecords, distinct_names

FIGURE_SIZE_INCHES = (10.0, 7.0)
FIGURE_DPI = 110


def load_runs(run_dirs: list[str]) -> list[RunRecords]:
    runs = []
    for run_dir in run_dirs:
        if not (Path(run_dir) / "train.jsonl").is_file():
            raise ConfigError(f"{run_dir} has no train.jsonl: pass directories that python -m learner.main "
                              "wrote")
        runs.append(RunRecords.load(run_dir))
    return runs


def labels(runs: list[RunRecords]) -> list[str]:
    """Each run's distinct name and recorded precision: no run's column or curve replaces another's."""
    labelled = []
    for run, name in zip(runs, distinct_names([run.run_dir for run in runs]), strict=True):
        precision = (run.summary or {}).get("precision")
        labelled.append(f"{name} ({precision})" if precision else name)
    if len(set(labelled)) < len(labelled):
        raise ConfigError("a run directory is given twice: give each run once")
    return labelled


def stage_one_validation(run: RunRecords) -> dict[int, float]:
    return {r["step"]: r["validation_loss"] for r in run.rounds
            if r["stage"] == 1 and r.get("validation_loss") is not None}


def common_steps(losses: list[dict[int, float]]) -> list[int]:
    steps = set.intersection(*(set(run_losses) for run_losses in losses))
    if not steps:
        raise ConfigError("the runs share no stage-one step with a validation loss: compare runs that log "
                          "the same steps (the same trainer.updates_per_round)")
    return sorted(steps)


def comparison(runs: list[RunRecords]) -> dict[str, Any]:
    """The validation losses at the shared stage-one steps and the pairwise log-ratio spread."""
    validation = {name: stage_one_validation(run) for name, run in zip(labels(runs), runs, strict=True)}
    steps = common_steps(list(validation.values()))
    pairs = []
    for (first_name, first), (second_name, second) in itertools.combinations(validation.items(), 2):
        ratios = [abs(math.log(first[step] / second[step])) for step in steps]
        pairs.append({"runs": (first_name, second_name), "mean_abs_log_ratio": sum(ratios) / len(ratios),
                      "max_abs_log_ratio": max(ratios)})
    return {"steps": steps, "validation": validation, "pairs": pairs}


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    return "\n".join([*lines, *("| " + " | ".join(row) + " |" for row in rows)])


def format_comparison(result: dict[str, Any]) -> str:
    names = list(result["validation"])
    rows = [[f"{step:,}", *(f"{result['validation'][name][step]:.5f}" for name in names)]
            for step in result["steps"]]
    pair_rows = [[a, b, f"{pair['mean_abs_log_ratio']:.3f}", f"{pair['max_abs_log_ratio']:.3f}"]
                 for pair in result["pairs"] for a, b in [pair["runs"]]]
    return "\n\n".join([
        "validation loss at the stage-one steps all runs logged:",
        markdown_table(["step", *names], rows),
        "how far apart, over those steps:",
        markdown_table(["run", "against", "mean abs log ratio", "max abs log ratio"], pair_rows),
    ])


def build_figure(runs: list[RunRecords]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=FIGURE_SIZE_INCHES, dpi=FIGURE_DPI)
    FigureCanvasAgg(figure)
    train_axes, validation_axes = figure.subplots(2, 1, sharex=True)
    for index, (run, name) in enumerate(zip(runs, labels(runs), strict=True)):
        colour = f"C{index}"
        steps = [r["step"] for r in run.rounds]
        train_axes.plot(steps, [r["train_loss"] for r in run.rounds], color=colour, label=name)
        validated = [r for r in run.rounds if r.get("validation_loss") is not None]
        validation_axes.plot([r["step"] for r in validated], [r["validation_loss"] for r in validated],
                             color=colour, label=name)
        switch = run.stage_two_start()
        if switch is not None:
            for axes in (train_axes, validation_axes):
                axes.axvline(switch, color=colour, linestyle="--", linewidth=1)
    for axes, name in ((train_axes, "training loss"), (validation_axes, "validation loss")):
        axes.set_yscale("log")
        axes.set_ylabel(name)
        axes.grid(alpha=0.3, which="both")
        axes.legend(loc="best", fontsize=8)
    validation_axes.set_xlabel("step (dashed: that run's stage switch)")
    figure.suptitle("loss curves side by side")
    figure.tight_layout()
    return figure


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories of learner.main")
    parser.add_argument("--out", default="curves.png", help="the plot (PNG); default: curves.png")
    args = parser.parse_args(argv)
    if len(args.run_dirs) < 2:
        raise ConfigError("give at least two run directories to compare")
    runs = load_runs(args.run_dirs)
    print(format_comparison(comparison(runs)))
    figure = build_figure(runs)
    out = Path(args.out)
    picture = io.BytesIO()
    figure.savefig(picture, format="png")
    write_atomically(out, picture.getvalue())
    print(f"plot: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

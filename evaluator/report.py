"""``python -m evaluator.report RUN_DIR``: a picture and a Markdown summary of one training run.

``report.png`` is the paper's Fig. 5 for one run: evaluation success against gradient steps with
95% Wilson bands, the peak, the two-stage switch and the chosen checkpoint marked, the evaluations on
which the controller switched and stopped labelled with what triggered them (plateau, drop, step
budget), and below it the training and validation loss. ``report.md`` has the success of the chosen
checkpoint in the paper's Table I form, every evaluation with its interval (the numbers of
``eval.jsonl``, a confirmation's top-up pooled into its version) and the controller's decisions with
their triggers. Everything is read from the run
directory's files, so a crashed or still running run can be reported too.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.cli import run_cli
from common.jsonl import read_jsonl
from common.run_files import RunFiles
from common.stats import format_table
from evaluator.history import evaluations_by_version

FIGURE_SIZE_INCHES = (10.0, 8.0)
FIGURE_DPI = 100
STAGE_COLOURS = {1: "tab:blue", 2: "tab:green"}
PEAK_LABEL = "peak"
BEST_LABEL = "chosen checkpoint"
SWITCH_LABEL = "stage switch"
DECISION_LABEL = "decided"
TRIGGER_WORDS = {"plateau": "plateau", "drop_past_peak": "drop past the peak", "step_budget": "step budget",
                 "forced": "forced", "none": "no trigger recorded"}


@dataclass
class RunRecords:
    """What a run directory holds, as learner.main writes it."""

    run_dir: Path
    config: dict[str, Any]
    rounds: list[dict[str, Any]]
    evaluations: list[dict[str, Any]]
    decisions: list[dict[str, Any]]
    summary: dict[str, Any] | None

    @classmethod
    def load(cls, run_dir: str | Path) -> RunRecords:
        files = RunFiles(run_dir)
        return cls(run_dir=files.root, config=files.read_config(), rounds=read_jsonl(files.train_log),
                   evaluations=[evaluation.to_dict() for _, evaluation in sorted(
                       evaluations_by_version(read_jsonl(files.eval_log)).items())],
                   decisions=read_jsonl(files.controller_log), summary=files.read_summary())

    @property
    def task(self) -> str:
        return self.config["env"]["task"]

    @property
    def method(self) -> str:
        return self.config["policy"]["backbone"]

    def peak(self) -> dict[str, Any] | None:
        """The first evaluation with the highest success rate."""
        if not self.evaluations:
            return None
        return max(self.evaluations, key=lambda record: (record["success_rate"], -record["version"]))

    def best(self) -> dict[str, Any] | None:
        """The evaluation of the checkpoint the controller chose (best.pt), else the peak."""
        chosen = self.summary.get("best") if self.summary else None
        if chosen is None and self.decisions:
            chosen = self.decisions[-1].get("state", {}).get("best")
        if chosen is not None:
            match = [record for record in self.evaluations if record["version"] == chosen["version"]]
            if match:
                return match[0]
        return self.peak()

    def stage_two_start(self) -> int | None:
        """Gradient step where stage-two training began (from the first stage-two round)."""
        for record in self.rounds:
            if record["stage"] == 2:
                return record["step"] - record["updates"]
        return None

    def switch_decision(self) -> dict[str, Any] | None:
        return next((record for record in self.decisions
                     if record["decision"]["action"] == "switch_to_stage_two"), None)

    def stop_decision(self) -> dict[str, Any] | None:
        """The decision that stopped the run (later results of a stopped run repeat "stop")."""
        return next((record for record in self.decisions if record["decision"]["action"] == "stop"), None)


def trigger_of(record: dict[str, Any] | None) -> str | None:
    """What triggered a decision, in words; decision logs from before triggers were recorded say so."""
    if record is None:
        return None
    trigger = record["decision"].get("trigger", "none")
    return TRIGGER_WORDS.get(trigger, trigger)


def distinct_names(run_dirs: list[Path]) -> list[str]:
    """Each run's directory name, or the path as given where two names are alike (one run name in two
    sessions' folders), so that tables and plots over several runs tell them apart."""
    names = [run_dir.name for run_dir in run_dirs]
    return [str(run_dir) if names.count(run_dir.name) > 1 else run_dir.name for run_dir in run_dirs]


def build_figure(run: RunRecords):
    """The report figure (matplotlib ``Figure`` on the Agg canvas, no pyplot state): success panel on
    top, loss panel below; markers carry the labels PEAK_LABEL, BEST_LABEL and SWITCH_LABEL."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=FIGURE_SIZE_INCHES, dpi=FIGURE_DPI)
    FigureCanvasAgg(figure)
    success_axes, loss_axes = figure.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    draw_success(success_axes, run)
    draw_losses(loss_axes, run)
    switch_step = run.stage_two_start()
    if switch_step is not None:
        label = f"{SWITCH_LABEL}: stage two from step {switch_step}"
        decision = run.switch_decision()
        if decision is not None:
            label += (f" (decided on v{decision['result']['version']} at step {decision['result']['step']} "
                      f"by {trigger_of(decision)}, reloaded v{decision['decision']['reload_version']})")
        for axes in (success_axes, loss_axes):
            axes.axvline(switch_step, color="tab:orange", linestyle="--", linewidth=1.5, label=label)
    for axes in (success_axes, loss_axes):
        if axes.get_legend_handles_labels()[0]:  # a run stopped before its first evaluation has none
            axes.legend(loc="best", fontsize=8)
    figure.suptitle(f"{run.method} on {run.task}: {run.run_dir.name}")
    figure.tight_layout()
    return figure


def draw_success(axes, run: RunRecords) -> None:
    axes.set_ylabel("evaluation success rate")
    axes.set_ylim(-0.02, 1.02)
    axes.grid(alpha=0.3)
    if not run.evaluations:
        axes.text(0.5, 0.5, "no evaluations yet", ha="center", va="center", transform=axes.transAxes)
        return
    for stage in sorted({record["stage"] for record in run.evaluations}):
        records = [record for record in run.evaluations if record["stage"] == stage]
        steps = [record["step"] for record in records]
        colour = STAGE_COLOURS.get(stage, "tab:gray")
        axes.fill_between(steps, [record["ci_low"] for record in records],
                          [record["ci_high"] for record in records], color=colour, alpha=0.2, step=None,
                          label=f"stage {stage}: 95% Wilson interval")
        axes.plot(steps, [record["success_rate"] for record in records], marker="o", color=colour,
                  label=f"stage {stage}: success rate")
    peak, best = run.peak(), run.best()
    axes.plot([peak["step"]], [peak["success_rate"]], linestyle="none", marker="^", markersize=13,
              markerfacecolor="none", markeredgecolor="tab:red", markeredgewidth=2,
              label=f"{PEAK_LABEL}: {peak['success_rate']:.2f} at step {peak['step']} (v{peak['version']})")
    axes.plot([best["step"]], [best["success_rate"]], linestyle="none", marker="*", markersize=16,
              color="gold", markeredgecolor="black",
              label=f"{BEST_LABEL}: v{best['version']}, step {best['step']}, {best['success_rate']:.2f}")
    draw_decisions(axes, run)


def draw_decisions(axes, run: RunRecords) -> None:
    """A square on the evaluation each stage-ending decision was made on, labelled with its trigger."""
    for action, record in (("switch", run.switch_decision()), ("stop", run.stop_decision())):
        if record is None:
            continue
        result = record["result"]
        rate = result["successes"] / result["episodes"]
        text = f"{action}: {trigger_of(record)}"
        axes.plot([result["step"]], [rate], linestyle="none", marker="s", markersize=11,
                  markerfacecolor="none", markeredgecolor="black", markeredgewidth=1.5,
                  label=f"{DECISION_LABEL} {text} (v{result['version']}, step {result['step']})")
        axes.annotate(text, (result["step"], rate), textcoords="offset points", xytext=(0, -18),
                      ha="center", fontsize=8)


def draw_losses(axes, run: RunRecords) -> None:
    axes.set_xlabel("gradient steps")
    axes.set_ylabel("BC loss (MSE)")
    axes.grid(alpha=0.3)
    if not run.rounds:
        axes.text(0.5, 0.5, "no training rounds yet", ha="center", va="center", transform=axes.transAxes)
        return
    axes.plot([record["step"] for record in run.rounds], [record["train_loss"] for record in run.rounds],
              color="tab:blue", label="training loss")
    validated = [record for record in run.rounds if record.get("validation_loss") is not None]
    if validated:
        validation_losses = [record["validation_loss"] for record in validated]
        axes.plot([record["step"] for record in validated], validation_losses, color="tab:purple",
                  label="validation loss")


def table_one(run: RunRecords) -> str:
    """The chosen checkpoint's success in the paper's Table I shape (one seed: no spread)."""
    best = run.best()
    if best is None:
        return "No evaluation has finished yet."
    return format_table({f"{run.method} (v{best['version']}, step {best['step']})":
                         {run.task: [best["success_rate"]]}})


def evaluations_table(run: RunRecords) -> str:
    lines = ["| version | step | stage | successes | success rate | 95% CI | episodes/s | actor deaths |",
             "|---|---|---|---|---|---|---|---|"]
    for record in run.evaluations:
        top_up = record.get("top_up_episodes", 0)
        confirmed = f" ({record['episodes'] - top_up} + {top_up} to confirm)" if top_up else ""
        lines.append(f"| {record['version']} | {record['step']} | {record['stage']} | "
                     f"{record['successes']}/{record['episodes']}{confirmed} | "
                     f"{record['success_rate']:.3f} | "
                     f"[{record['ci_low']:.3f}, {record['ci_high']:.3f}] | "
                     f"{record['episodes_per_second']:.3f} | {record['actor_deaths']} |")
    return "\n".join(lines)


def decisions_table(run: RunRecords) -> str:
    lines = ["| version | step | stage | successes | action | trigger | reason |", "|---" * 7 + "|"]
    for record in run.decisions:
        result, decision = record["result"], record["decision"]
        reason = decision["reason"].replace("|", "\\|")
        trigger = trigger_of(record) if decision["action"] != "continue" else ""
        lines.append(f"| {result['version']} | {result['step']} | {result['stage']} | "
                     f"{result['successes']}/{result['episodes']} | {decision['action']} | {trigger} "
                     f"| {reason} |")
    return "\n".join(lines)


def markdown(run: RunRecords, picture_name: str) -> str:
    summary = run.summary or {}
    best, peak = run.best(), run.peak()
    switch = run.stage_two_start()
    switch_trigger, stop_trigger = trigger_of(run.switch_decision()), trigger_of(run.stop_decision())
    facts = [f"- task: {run.task}; method: {run.method}",
             f"- gradient steps: {summary.get('steps', run.rounds[-1]['step'] if run.rounds else 0)}; "
             f"final stage: {summary.get('final_stage', run.rounds[-1]['stage'] if run.rounds else 1)}",
             f"- evaluations: {len(run.evaluations)}; stage switch: "
             + (f"at step {switch}" if switch is not None else "none")
             + (f" (by {switch_trigger})" if switch_trigger else "")
             + f"; stop: {f'by {stop_trigger}' if stop_trigger else 'not by the controller'}"]
    if peak is not None:
        facts.append(f"- peak: {peak['success_rate']:.3f} at step {peak['step']} (v{peak['version']}); "
                     f"chosen checkpoint: v{best['version']} at step {best['step']}"
                     + (f" ({summary['best_checkpoint']})" if summary.get("best_checkpoint") else ""))
    if not run.summary:
        facts.append("- no summary.json: the run has not finished (or crashed); numbers so far")
    sections = [f"# Run report: {run.run_dir.name}", "\n".join(facts),
                f"![evaluation and loss]({picture_name})",
                "## Success of the chosen checkpoint (Table I form)", table_one(run),
                "## Evaluations (eval.jsonl)", evaluations_table(run),
                "## Controller decisions (controller.jsonl)", decisions_table(run)]
    return "\n\n".join(sections) + "\n"


def write_report(run_dir: str | Path, out_dir: str | Path | None = None) -> dict[str, Path]:
    """Write report.png and report.md (into the run directory unless ``out_dir``); returns their paths."""
    run = RunRecords.load(run_dir)
    files = RunFiles(out_dir if out_dir is not None else run.run_dir)
    files.root.mkdir(parents=True, exist_ok=True)
    paths = {"png": files.report_png, "markdown": files.report_md}
    build_figure(run).savefig(paths["png"], dpi=FIGURE_DPI)
    paths["markdown"].write_text(markdown(run, paths["png"].name))
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluator.report", description=__doc__.split("\n\n")[1])
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run directory of python -m learner.main")
    parser.add_argument("--output-dir", help="write the report here instead of into RUN_DIR")
    args = parser.parse_args(argv)
    for kind, path in write_report(args.run_dir, args.output_dir).items():
        print(f"{kind}: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))

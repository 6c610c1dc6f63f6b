"""evaluator.table: grouping runs by method and task, mean ± std over training seeds, clear errors.

These fast tests write run directories in learner.main's and evaluator.main's formats; the slow test
in test_report.py builds the table from a real run and a real evaluator.main --json file.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import ConfigError
from common.run_files import RunFiles
from common.stats import format_p_value
from evaluator import table

REPO = Path(__file__).resolve().parents[1]


def write_run(root: Path, backbone: str, two_stage: bool, seed: int, successes: list[int],
              task: str = "PickCube-v0", episodes: int = 50, evaluated: bool = True) -> Path:
    """A finished run; ``successes`` has one count per seed list of its evaluator.main --json file."""
    run_dir = root / f"{backbone}-{two_stage}-{task}-seed{seed}"
    run_dir.mkdir(parents=True)
    config = {"env": {"task": task}, "run": {"seed": seed}, "policy": {"backbone": backbone},
              "controller": {"two_stage": two_stage}}
    (RunFiles(run_dir).config).write_text(json.dumps(config))
    summary = {"steps": 2030 if two_stage else 2000, "training_seconds": 300.0 + seed,
               "wall_seconds": 600.0 + 10 * seed,
               "best": {"version": 2, "step": 1400, "stage": 1, "successes": 0, "episodes": 10},
               "stage_switch": {"at_version": 2, "at_step": 1400} if two_stage else None}
    (RunFiles(run_dir).summary).write_text(json.dumps(summary))
    rounds = [{"step": 100, "validation_loss": 0.05}, {"step": 200, "validation_loss": 0.01 + seed / 1000},
              {"step": 300, "validation_loss": None}]
    (RunFiles(run_dir).train_log).write_text("".join(json.dumps(record) + "\n" for record in rounds))
    if evaluated:
        records = [{"version": index + 1, "successes": count, "episodes": episodes}
                   for index, count in enumerate(successes)]
        (run_dir / table.DEFAULT_EVAL_FILE).write_text(json.dumps(records))
    return run_dir


def test_mean_and_std_over_training_seeds_per_method(tmp_path):
    runs = [table.load_seed_run(write_run(tmp_path, "gp2e", True, seed, [count]))
            for seed, count in [(2, 10), (0, 5), (1, 0)]]
    runs += [table.load_seed_run(write_run(tmp_path, "pointnet", False, seed, [0])) for seed in range(3)]
    lines = table.success_table(runs).splitlines()
    assert lines[0] == "| method | PickCube-v0 | Average |"
    assert lines[2] == "| I: PointNet | 0.00 ± 0.00 | 0.00 ± 0.00 |"
    assert lines[3] == "| IV: GP2E + two-stage | 0.10 ± 0.10 | 0.10 ± 0.10 |"

    rows = table.runs_table(runs).splitlines()[2:]
    gp2e_rows = [row for row in rows if row.startswith("| IV")]
    assert [row.split(" | ")[2] for row in gp2e_rows] == ["0", "1", "2"]
    assert "5/50 = 0.10 (0.04–0.21)" in gp2e_rows[0]
    assert ("v2, step 1,400, stage 1 | 2,030 | step 1,400 | run.max_steps | 0.0100 | 300 s / 600 s"
            in gp2e_rows[0])
    assert "| none |" in rows[0]
    assert "**0.10 ± 0.10**" in rows[-1] and "mean of 3" in rows[-1]
    assert "| 0.0110 ± 0.0010 | 301 ± 1 s / 610 ± 10 s |" in rows[-1]


def test_each_run_shows_what_triggered_its_switch_and_its_stop(tmp_path):
    run_dir = write_run(tmp_path, "gp2e", True, 0, [40])
    decisions = [("continue", "none"), ("switch_to_stage_two", "plateau"), ("continue", "none"),
                 ("stop", "drop_past_peak"), ("stop", "none")]
    records = [{"result": {"version": version, "step": 700 * version, "stage": 1 if version < 3 else 2,
                           "successes": 5, "episodes": 10},
                "decision": {"action": action, "reason": "...", "trigger": trigger}}
               for version, (action, trigger) in enumerate(decisions, start=1)]
    (RunFiles(run_dir).controller_log).write_text("".join(json.dumps(record) + "\n" for record in records))
    row = table.runs_table([table.load_seed_run(run_dir)]).splitlines()[2]
    assert "| step 1,400 (plateau) | drop past the peak |" in row


def test_several_seed_lists_of_one_checkpoint_are_pooled(tmp_path):
    run = table.load_seed_run(write_run(tmp_path, "gp2e", False, 0, [3, 5], episodes=20))
    assert (run.successes, run.episodes, run.method) == (8, 40, "III: GP2E")


def test_the_same_training_seed_twice_is_refused(tmp_path):
    runs = [table.load_seed_run(write_run(tmp_path / name, "gp2e", True, 0, [1])) for name in ("a", "b")]
    with pytest.raises(ConfigError, match="training seed 0"):
        table.success_table(runs)


def test_a_method_missing_a_task_is_refused(tmp_path):
    runs = [table.load_seed_run(write_run(tmp_path, "gp2e", True, 0, [1], task=task))
            for task in ("PickCube-v0", "Fill-v0")]
    runs.append(table.load_seed_run(write_run(tmp_path, "pointnet", False, 0, [1])))
    with pytest.raises(ConfigError, match="same tasks"):
        table.success_table(runs)


def test_unevaluated_run_is_one_line_naming_the_command_and_exit_2(tmp_path):
    run_dir = write_run(tmp_path, "gp2e", True, 0, [1], evaluated=False)
    out = tmp_path / "table.md"
    result = subprocess.run([sys.executable, "-m", "evaluator.table", str(run_dir), "--markdown", str(out)],
                            cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    message = result.stderr.strip()
    assert len(message.splitlines()) == 1 and message.startswith("error: ")
    assert f"python -m evaluator.main --checkpoint {run_dir / 'best.pt'}" in message
    assert not out.exists()


def test_ablation_rows_against_the_first_run_with_paired_seeds(tmp_path):
    def evaluated(name: str, backbone: str, outcomes: list[bool]) -> Path:
        run_dir = write_run(tmp_path / name, backbone, False, 0, [sum(outcomes)], episodes=len(outcomes))
        records = [{"version": 1, "successes": sum(outcomes), "episodes": len(outcomes),
                    "results": [{"seed": 200_000 + i, "success": s} for i, s in enumerate(outcomes)]}]
        (run_dir / table.DEFAULT_EVAL_FILE).write_text(json.dumps(records))
        return run_dir

    reference = evaluated("full", "pointnet", [True] * 6 + [False] * 4)
    worse = evaluated("raw", "pointnet", [True] * 2 + [False] * 8)
    other = evaluated("gp2e", "gp2e", [True] * 6 + [False] * 4)
    runs = [table.load_seed_run(path) for path in (reference, worse, other)]
    rows = table.ablation_table(runs).splitlines()
    assert rows[0].startswith("| run | method | success (95% CI) | difference to ")
    assert "| 6/10 = 0.60 (0.31–0.83) | reference |" in rows[2]
    # 4 seeds where only the reference succeeds, none the other way: McNemar 2 * 0.5^4.
    assert "| -0.40 (" in rows[3] and "| 0.12 |" in rows[3]
    assert "| +0.00 (" in rows[4] and "| 1.00 |" in rows[4] and "III: GP2E" in rows[4]
    # The two PointNet runs have one directory name (in other folders): their rows give the paths.
    assert rows[2].startswith(f"| {reference} |") and rows[3].startswith(f"| {worse} |")
    assert rows[4].startswith(f"| {other.name} |") and f"difference to {reference} " in rows[0]


def test_methods_compared_over_the_training_seeds_both_ran(tmp_path):
    def evaluated(backbone: str, two_stage: bool, seed: int, outcomes: list[bool]) -> table.SeedRun:
        run_dir = write_run(tmp_path, backbone, two_stage, seed, [sum(outcomes)], episodes=len(outcomes))
        records = [{"version": 1, "successes": sum(outcomes), "episodes": len(outcomes),
                    "results": [{"seed": 200_000 + i, "success": s} for i, s in enumerate(outcomes)]}]
        (run_dir / table.DEFAULT_EVAL_FILE).write_text(json.dumps(records))
        return table.load_seed_run(run_dir)

    runs = [evaluated("pointnet", False, 0, [True] * 5 + [False] * 5),
            evaluated("pointnet", False, 1, [True] * 5 + [False] * 5),
            evaluated("gp2e", True, 0, [True] * 9 + [False]),
            evaluated("gp2e", True, 1, [True] * 3 + [False] * 7),
            evaluated("gp2e", True, 2, [True] * 10)]
    rows = table.comparison_table(runs).splitlines()
    assert len(rows) == 3 and "only I: PointNet" in rows[0]
    # Seed 2 has no PointNet run and is left out: 12/20 against 10/20. Pairs: seed 0 gives 4 only-GP2E
    # pairs, seed 1 gives 2 only-PointNet pairs, so McNemar is over 6 discordant pairs.
    assert rows[2].startswith("| IV: GP2E + two-stage | I: PointNet | PickCube-v0 | 2 | +0.10 (")
    assert "| 0.69 | 8 / 4 / 2 | 0: +0.40, 1: -0.20 |" in rows[2]
    assert table.comparison_table(runs[:2]) == ""


def test_runs_of_one_method_under_two_controller_rules_are_two_methods(tmp_path, capsys):
    """The committed canary runs predate the trend rule (their configs name no rule: the peak rule)."""
    outcomes = {"peak": [True] * 7 + [False] * 3, "trend": [True] * 9 + [False]}
    for rule, successes in outcomes.items():
        for seed in (0, 1):
            run_dir = write_run(tmp_path / rule, "gp2e", True, seed, [sum(successes)], episodes=10)
            config = json.loads(RunFiles(run_dir).config.read_text())
            if rule == "trend":
                config["controller"]["rule"] = "trend"
            RunFiles(run_dir).config.write_text(json.dumps(config))
            records = [{"version": 1, "successes": sum(successes), "episodes": 10,
                        "results": [{"seed": 200_000 + i, "success": ok} for i, ok in enumerate(successes)]}]
            (run_dir / table.DEFAULT_EVAL_FILE).write_text(json.dumps(records))
    run_dirs = [str(path) for path in sorted(tmp_path.glob("*/*seed*"))]
    assert table.main([*run_dirs, "--against", "IV: GP2E + two-stage, peak rule"]) == 0
    text = capsys.readouterr().out
    assert "| IV: GP2E + two-stage, peak rule | 0.70 ± 0.00 |" in text
    row = next(line for line in text.splitlines()
               if line.startswith("| IV: GP2E + two-stage, trend rule | IV"))
    assert "| 2 | +0.20 (" in row and "| 0.12 | 14 / 4 / 0 |" in row  # McNemar: 2 x 0.5^4
    with pytest.raises(ConfigError, match="--against 'V' names no method"):
        table.main([*run_dirs, "--against", "V"])


def test_a_tiny_p_value_is_not_printed_as_zero():
    assert format_p_value(0.0046) == "4.6e-03" and format_p_value(0.25) == "0.25"

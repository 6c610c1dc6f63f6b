"""evaluator.curves: several runs' validation losses compared at the stage-one steps they share."""

import json
import math
from pathlib import Path

import pytest
from PIL import Image

from common.run_files import RunFiles
from evaluator import curves


def write_run(root: Path, name: str, losses: dict[int, float], precision: str | None,
              stage_two_from: int | None = None) -> Path:
    directory = root / name
    directory.mkdir()
    files = RunFiles(directory)
    files.config.write_text(json.dumps({"env": {"task": "PickCube-v0"}, "policy": {"backbone": "gp2e"}}))
    rounds = [{"step": step, "stage": 2 if stage_two_from and step >= stage_two_from else 1, "batch_size": 64,
               "updates": 100, "train_loss": 2 * loss, "validation_loss": loss, "samples_per_second": 1.0,
               "seconds": 1.0} for step, loss in losses.items()]
    files.train_log.write_text("".join(json.dumps(record) + "\n" for record in rounds))
    if precision:
        files.summary.write_text(json.dumps({"precision": precision}))
    return directory


def test_the_comparison_uses_shared_stage_one_steps_and_log_ratios(tmp_path, capsys):
    first = write_run(tmp_path, "a", {100: 0.02, 200: 0.01, 300: 0.008, 400: 0.5}, "bf16", stage_two_from=400)
    second = write_run(tmp_path, "b", {100: 0.01, 200: 0.01, 300: 0.004, 400: 0.004, 500: 0.003}, "fp32")
    out = tmp_path / "curves.png"
    assert curves.main([str(first), str(second), "--out", str(out)]) == 0
    result = curves.comparison(curves.load_runs([str(first), str(second)]))
    assert result["steps"] == [100, 200, 300]  # 400 is stage two in the first run, 500 only in the second
    (pair,) = result["pairs"]
    assert pair["runs"] == ("a (bf16)", "b (fp32)")
    assert pair["mean_abs_log_ratio"] == pytest.approx(2 * math.log(2) / 3)
    assert pair["max_abs_log_ratio"] == pytest.approx(math.log(2))
    printed = capsys.readouterr().out
    assert "| 300 | 0.00800 | 0.00400 |" in printed and f"plot: {out}" in printed
    assert Image.open(out).size[0] > 500


def test_bad_run_lists_are_one_line_errors(tmp_path, capsys):
    run = write_run(tmp_path, "a", {100: 0.02}, None)
    assert curves.run_cli(curves.main, [str(run)]) == 2
    assert curves.run_cli(curves.main, [str(run), str(tmp_path / "missing")]) == 2
    late = write_run(tmp_path, "late", {200: 0.02}, None)
    assert curves.run_cli(curves.main, [str(run), str(late), "--out", str(tmp_path / "x.png")]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert [line.split(":")[0] for line in errors] == ["error"] * 3
    assert "at least two" in errors[0] and "train.jsonl" in errors[1] and "no stage-one step" in errors[2]
    assert not (tmp_path / "x.png").exists()


def test_runs_of_one_name_from_two_places_keep_a_column_each(tmp_path, capsys):
    """Runs named alike (one run name in two sessions' folders) are labelled by their paths, so neither
    replaces the other; the same directory twice is a one-line error."""
    (tmp_path / "old").mkdir()
    (tmp_path / "new").mkdir()
    old = write_run(tmp_path / "old", "quickstart", {100: 0.02, 200: 0.01}, "bf16")
    new = write_run(tmp_path / "new", "quickstart", {100: 0.01, 200: 0.01}, "bf16")
    result = curves.comparison(curves.load_runs([str(old), str(new)]))
    assert list(result["validation"]) == [f"{old} (bf16)", f"{new} (bf16)"]
    (pair,) = result["pairs"]
    assert pair["mean_abs_log_ratio"] == pytest.approx(math.log(2) / 2)
    assert curves.run_cli(curves.main, [str(old), str(old), "--out", str(tmp_path / "x.png")]) == 2
    assert "given twice" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()

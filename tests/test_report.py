"""The run report: picture with its markers, Table I and per-evaluation numbers equal to eval.jsonl.

The fast tests use a run directory written here in learner.main's format (a two-stage run whose
peak, chosen checkpoint and switch are known); the slow one reports a real learner run and records
episode GIFs of its best checkpoint on PickCube-v0.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from common.jsonl import read_jsonl
from common.run_files import RunFiles
from common.stats import wilson_interval
from evaluator import report

REPO = Path(__file__).resolve().parents[1]
EPISODES = 10
SUCCESSES = [(1, 10, 2), (1, 20, 5), (1, 30, 7), (1, 40, 6), (1, 50, 4), (2, 60, 6), (2, 70, 8), (2, 80, 7)]
SWITCH_VERSION, RELOAD_VERSION, STAGE_TWO_START = 5, 3, 50
BEST_VERSION = 7
EXPECTED_PIXELS = (1000, 800)
EVALUATION_ROWS = "| version | step | stage | successes | success rate"


def write_jsonl(path: Path, records: list[dict]) -> None:
    path.write_text("".join(json.dumps(record) + "\n" for record in records))


def eval_record(version: int, stage: int, step: int, successes: int) -> dict:
    low, high = wilson_interval(successes, EPISODES)
    return {"version": version, "step": step, "stage": stage, "successes": successes, "episodes": EPISODES,
            "success_rate": successes / EPISODES, "ci_low": low, "ci_high": high, "wall_seconds": 12.5,
            "episodes_per_second": 0.8 + version / 100, "actor_deaths": version % 2,
            "results": [{"seed": 100_000 + i, "success": i < successes, "steps": 50, "episode_return": 1.0,
                         "wall_seconds": 1.2, "version": version} for i in range(EPISODES)]}


@pytest.fixture
def run_dir(tmp_path) -> Path:
    """A finished two-stage run: switch decided on v5 (reloading v3, 0.7), peak and best.pt v7 (0.8)."""
    directory = tmp_path / "run-two-stage"
    directory.mkdir()
    config = {"env": {"task": "Fill-v0"}, "policy": {"backbone": "gp2e"}}
    (RunFiles(directory).config).write_text(json.dumps(config))
    rounds = []
    for step in range(10, 81, 10):
        stage = 1 if step <= STAGE_TWO_START else 2
        rounds.append({"step": step, "stage": stage, "batch_size": 32 if stage == 1 else 25,
                       "updates": 10, "train_loss": 1.0 / step, "validation_loss": 0.5 / step + 0.01,
                       "samples_per_second": 500.0, "seconds": 0.6})
    write_jsonl(RunFiles(directory).train_log, rounds)
    evaluations = [eval_record(version, stage, step, successes)
                   for version, (stage, step, successes) in enumerate(SUCCESSES, start=1)]
    write_jsonl(RunFiles(directory).eval_log, evaluations)
    decisions = []
    for record in evaluations:
        action = "switch_to_stage_two" if record["version"] == SWITCH_VERSION else "continue"
        decisions.append({"result": {key: record[key] for key in ("version", "step", "stage", "successes",
                                                                   "episodes")},
                          "decision": {"action": action, "reason": f"because | of v{record['version']}",
                                       "reload_version": RELOAD_VERSION if action != "continue" else None}})
    decisions[SWITCH_VERSION - 1]["decision"]["trigger"] = "plateau"
    decisions[-1]["decision"] |= {"action": "stop", "trigger": "step_budget"}
    write_jsonl(RunFiles(directory).controller_log, decisions)
    best = {key: evaluations[BEST_VERSION - 1][key] for key in ("version", "step", "stage", "successes",
                                                                 "episodes")}
    (RunFiles(directory).summary).write_text(json.dumps({"steps": 80, "final_stage": 2, "best": best,
                                                        "best_checkpoint": "best.pt"}))
    return directory


def markdown_rows(text: str, header_start: str) -> list[list[str]]:
    lines = text.splitlines()
    start = next(index for index, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in re.split(r"(?<!\\)\|", line.strip())[1:-1]])
    return rows


def test_picture_marks_peak_switch_and_chosen_checkpoint(run_dir):
    figure = report.build_figure(report.RunRecords.load(run_dir))
    success_axes, loss_axes = figure.axes
    lines = {line.get_label(): line for line in success_axes.get_lines()}

    peak = next(line for label, line in lines.items() if label.startswith(report.PEAK_LABEL))
    assert (list(peak.get_xdata()), list(peak.get_ydata())) == ([70], [0.8])
    best = next(line for label, line in lines.items() if label.startswith(report.BEST_LABEL))
    assert (list(best.get_xdata()), list(best.get_ydata())) == ([70], [0.8])
    for axes in (success_axes, loss_axes):
        switch = [line for line in axes.get_lines() if line.get_label().startswith(report.SWITCH_LABEL)]
        assert len(switch) == 1 and list(switch[0].get_xdata()) == [STAGE_TWO_START, STAGE_TWO_START]
        assert f"decided on v{SWITCH_VERSION}" in switch[0].get_label()
        assert f"reloaded v{RELOAD_VERSION}" in switch[0].get_label()
        assert "by plateau" in switch[0].get_label()
    decided = {label: line for label, line in lines.items() if label.startswith(report.DECISION_LABEL)}
    switch_step, stop_step = SUCCESSES[SWITCH_VERSION - 1][1], SUCCESSES[-1][1]
    assert sorted(decided) == [f"decided stop: step budget (v{len(SUCCESSES)}, step {stop_step})",
                               f"decided switch: plateau (v{SWITCH_VERSION}, step {switch_step})"]
    assert "switch: plateau" in [text.get_text() for text in success_axes.texts]

    stage_lines = [line for label, line in lines.items() if label.endswith("success rate")]
    assert [list(line.get_ydata()) for line in stage_lines] == [[0.2, 0.5, 0.7, 0.6, 0.4], [0.6, 0.8, 0.7]]
    bands = [collection for collection in success_axes.collections if "Wilson" in collection.get_label()]
    assert len(bands) == 2
    assert {line.get_label() for line in loss_axes.get_lines()} >= {"training loss", "validation loss"}
    legend_texts = [text.get_text() for text in success_axes.get_legend().get_texts()]
    assert any(text.startswith(report.PEAK_LABEL) for text in legend_texts)


def test_chosen_checkpoint_is_the_one_in_summary_not_the_peak(run_dir):
    summary = json.loads((RunFiles(run_dir).summary).read_text())
    summary["best"] = {"version": 3, "step": 30, "stage": 1, "successes": 7, "episodes": EPISODES}
    (RunFiles(run_dir).summary).write_text(json.dumps(summary))
    figure = report.build_figure(report.RunRecords.load(run_dir))
    best = next(line for line in figure.axes[0].get_lines() if line.get_label().startswith(report.BEST_LABEL))
    assert (list(best.get_xdata()), list(best.get_ydata())) == ([30], [0.7])


def test_report_files_have_the_expected_size_and_eval_numbers(run_dir, tmp_path):
    paths = report.write_report(run_dir, tmp_path / "out")
    with Image.open(paths["png"]) as picture:
        assert picture.size == EXPECTED_PIXELS
    text = paths["markdown"].read_text()
    evaluations = report.read_jsonl(RunFiles(run_dir).eval_log)

    table = markdown_rows(text, "| method |")
    best = evaluations[BEST_VERSION - 1]
    assert table == [[f"gp2e (v{BEST_VERSION}, step {best['step']})", f"{best['success_rate']:.2f}",
                      f"{best['success_rate']:.2f}"]]
    assert "| method | Fill-v0 | Average |" in text

    rows = markdown_rows(text, EVALUATION_ROWS)
    assert len(rows) == len(evaluations)
    for row, record in zip(rows, evaluations, strict=True):
        version, step, stage, successes, rate, interval, per_second, deaths = row
        assert (int(version), int(step), int(stage)) == (record["version"], record["step"], record["stage"])
        assert successes == f"{record['successes']}/{record['episodes']}"
        assert float(rate) == pytest.approx(record["success_rate"], abs=5e-4)
        low, high = (float(value) for value in interval.strip("[]").split(","))
        assert low == pytest.approx(record["ci_low"], abs=5e-4)
        assert high == pytest.approx(record["ci_high"], abs=5e-4)
        assert float(per_second) == pytest.approx(record["episodes_per_second"], abs=5e-4)
        assert int(deaths) == record["actor_deaths"]

    decisions = markdown_rows(text, "| version | step | stage | successes | action |")
    assert [row[4] for row in decisions] == ["continue"] * 4 + ["switch_to_stage_two", "continue", "continue",
                                                                 "stop"]
    assert decisions[0][5:] == ["", "because \\| of v1"]
    assert (decisions[SWITCH_VERSION - 1][5], decisions[-1][5]) == ("plateau", "step budget")
    assert f"stage switch: at step {STAGE_TWO_START} (by plateau); stop: by step budget" in text


def test_a_confirmed_version_is_one_evaluation_of_its_pooled_episodes(run_dir, tmp_path):
    """The switching version was topped up with 10 more episodes (8 successes) before the decision."""
    top_up = eval_record(SWITCH_VERSION, 1, SUCCESSES[SWITCH_VERSION - 1][1], 8)
    top_up["top_up_episodes"] = EPISODES
    for offset, result in enumerate(top_up["results"]):
        result["seed"] = 100_000 + EPISODES + offset
    with open(RunFiles(run_dir).eval_log, "a") as handle:
        handle.write(json.dumps(top_up) + "\n")
    run = report.RunRecords.load(run_dir)
    assert [record["version"] for record in run.evaluations] == list(range(1, len(SUCCESSES) + 1))
    pooled = run.evaluations[SWITCH_VERSION - 1]
    assert (pooled["successes"], pooled["episodes"], pooled["top_up_episodes"]) == (12, 20, 10)
    assert (pooled["ci_low"], pooled["ci_high"]) == pytest.approx(wilson_interval(12, 20))
    rows = markdown_rows(report.write_report(run_dir, tmp_path / "out")["markdown"].read_text(),
                         EVALUATION_ROWS)
    assert rows[SWITCH_VERSION - 1][3] == "12/20 (10 + 10 to confirm)"


def test_unfinished_run_is_reported_from_its_logs(run_dir, tmp_path):
    (RunFiles(run_dir).summary).unlink()
    with open(RunFiles(run_dir).eval_log, "a") as handle:
        handle.write('{"version": 9, "torn')
    paths = report.write_report(run_dir, tmp_path / "out")
    text = paths["markdown"].read_text()
    assert "has not finished" in text
    assert len(markdown_rows(text, EVALUATION_ROWS)) == len(SUCCESSES)


def test_a_run_stopped_before_its_first_evaluation_is_reported_without_warnings(run_dir, tmp_path, recwarn):
    for path in (RunFiles(run_dir).eval_log, RunFiles(run_dir).controller_log, RunFiles(run_dir).summary):
        path.unlink()
    stage_one = [record for record in read_jsonl(RunFiles(run_dir).train_log) if record["stage"] == 1]
    write_jsonl(RunFiles(run_dir).train_log, stage_one)
    paths = report.write_report(run_dir, tmp_path / "out")
    assert paths["png"].is_file() and "has not finished" in paths["markdown"].read_text()
    assert not [str(warning.message) for warning in recwarn if "legend" in str(warning.message)]


def test_not_a_run_dir_is_one_line_and_exit_2(tmp_path):
    result = subprocess.run([sys.executable, "-m", "evaluator.report", str(tmp_path)], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    message = result.stderr.strip()
    assert len(message.splitlines()) == 1 and message.startswith("error: ")
    assert "not a run directory" in message


@pytest.mark.slow
def test_report_and_episode_gifs_of_a_real_run(canary_shards, tmp_path):
    run = tmp_path / "run"
    overrides = [f"data.shards={canary_shards}", "run.torch_threads=1", "trainer.updates_per_round=10",
                 "trainer.batch_size=16", "eval.episodes=3", "eval.max_episode_steps=8", "eval.eval_every=1",
                 "env.sim_device=cpu", "controller.force_switch_at_eval=2",
                 "controller.stage_two_max_steps=20", "run.max_steps=60", "metrics.enabled=false"]
    command = [sys.executable, "-m", "learner.main", "--run-dir", str(run)]
    for override in overrides:
        command += ["--set", override]
    learner = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert learner.returncode == 0, learner.stderr[-3000:]
    result = subprocess.run([sys.executable, "-m", "evaluator.report", str(run)], cwd=REPO,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    with Image.open(run / "report.png") as picture:
        assert picture.size == EXPECTED_PIXELS
    evaluations = report.read_jsonl(RunFiles(run).eval_log)
    rows = markdown_rows((run / "report.md").read_text(), EVALUATION_ROWS)
    assert [int(row[0]) for row in rows] == [record["version"] for record in evaluations]
    assert [row[3] for row in rows] == [f"{r['successes']}/{r['episodes']}" for r in evaluations]

    video = tmp_path / "video"
    command = [sys.executable, "-m", "evaluator.main", "--checkpoint", str(RunFiles(run).best),
               "--episodes", "2", "--seeds", "1", "--seed-base", "100000", "--workers", "1",
               "--max-episode-steps", "5", "--record-video", "2", "--video-dir", str(video),
               "--json", str(RunFiles(run).best_evaluation)]
    evaluation = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert evaluation.returncode == 0, evaluation.stderr[-3000:]
    [measured] = json.loads((RunFiles(run).best_evaluation).read_text())
    seeds_table = subprocess.run([sys.executable, "-m", "evaluator.table", str(run)], cwd=REPO,
                                 capture_output=True, text=True, timeout=120)
    assert seeds_table.returncode == 0, seeds_table.stderr[-3000:]
    summary = json.loads((RunFiles(run).summary).read_text())
    assert (f"| IV: GP2E + two-stage | PickCube-v0 | 0 | {measured['successes']}/2 = "
            f"{measured['success_rate']:.2f}") in seeds_table.stdout
    assert f"step {summary['best']['step']:,}, stage {summary['best']['stage']}" in seeds_table.stdout
    gifs = sorted(video.iterdir())
    assert [path.name for path in gifs] == ["PickCube-v0-seed100000.gif", "PickCube-v0-seed100001.gif"]
    for path in gifs:
        with Image.open(path) as animation:
            assert animation.n_frames == 6 and max(animation.size) == 256
            first = animation.convert("RGB").getextrema()
            assert any(high - low > 30 for low, high in first), "the rendered frame is blank"

"""``python -m learner.main`` as a user runs it: real Ray, real env actors, real shards, real checkpoints."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from common.jsonl import read_jsonl
from common.run_files import RunFiles

REPO = Path(__file__).resolve().parents[1]
SMALL_RUN = [
    "--set", "run.torch_threads=1", "--set", "trainer.updates_per_round=10", "--set", "trainer.batch_size=16",
    "--set", "eval.episodes=3", "--set", "eval.max_episode_steps=8", "--set", "eval.eval_every=1",
    "--set", "eval.num_actors=2", "--set", "env.sim_device=cpu",
]


def learner(*args, timeout=900, **kwargs):
    return subprocess.run([sys.executable, "-m", "learner.main", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, **kwargs)


def ctrl_c_once(args, log_path, ready, never_ready: str, wait_seconds: float = 600) -> tuple[int, str]:
    """Start ``learner.main args``, press Ctrl-C once ``ready()`` holds, and return its exit code and
    output after it has stopped by itself."""
    with open(log_path, "w") as log:
        process = subprocess.Popen([sys.executable, "-m", "learner.main", *args], cwd=REPO, stdout=log,
                                   stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + wait_seconds
        while not ready():
            assert time.monotonic() < deadline, never_ready
            assert process.poll() is None, log_path.read_text()[-3000:]
            time.sleep(0.5)
        os.killpg(process.pid, signal.SIGINT)  # what Ctrl-C in a terminal sends: the whole group
        process.wait(timeout=600)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    return process.returncode, log_path.read_text()


@pytest.mark.parametrize("override, key", [
    ("trainer.bogus=1", "trainer.bogus"),
    ("env.task=Fly-v0", "env.task"),
    ("trainer.batch_size=many", "trainer.batch_size"),
    ("eval.episodes=0", "episodes"),
    ("trainer.lr=1e300", "lr must be in (0, 1]"),
    ("metrics.host=no-such-host.invalid", "metrics.host"),
])
def test_bad_config_is_one_line_exit_2_and_leaves_no_run_dir(tmp_path, override, key):
    result = learner("--set", f"run.out_dir={tmp_path / 'runs'}", "--set", override, timeout=120)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    message = result.stderr.strip()
    assert len(message.splitlines()) == 1 and message.startswith("error: ") and key in message
    assert not (tmp_path / "runs").exists()


def test_demo_seeds_overlapping_the_evaluation_seeds_are_refused_before_anything_starts(tmp_path):
    result = learner("--set", f"run.out_dir={tmp_path / 'runs'}",
                     "--set", f"data.shards={tmp_path / 'shards'}",
                     "--set", f"data.demos={tmp_path / 'demos' / 'trajectory.h5'}",
                     "--set", "data.generate_seed=99995", timeout=120)
    assert result.returncode == 2
    message = result.stderr.strip()
    assert message == ("error: data.generate_seed: demo seeds 99995-100094 overlap the evaluation seeds "
                       "100000-100009 (eval.seed_base); move one of them")
    assert not (tmp_path / "runs").exists() and not (tmp_path / "demos").exists()


def test_an_env_actor_the_local_ray_cannot_hold_is_refused_before_anything_is_made(tmp_path):
    """Before, this trained to its budget and then waited for ever for an evaluation."""
    settings = ["eval.actor_num_cpus=3", "ray.num_cpus=2", "metrics.enabled=false",
                f"data.shards={tmp_path / 'shards'}", f"data.demos={tmp_path / 'd' / 'trajectory.h5'}"]
    overrides = [arg for item in settings for arg in ("--set", item)]
    result = learner(*overrides, "--run-dir", str(tmp_path / "run"), timeout=300)
    assert result.returncode == 2, result.stderr[-2000:]
    message = result.stderr.strip().splitlines()[-1]
    assert message.startswith("error: no node can hold an env actor: eval.actor_num_cpus = 3")
    assert "--address" in message and "Traceback" not in result.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "d").exists()


def test_a_cadence_that_cannot_decide_is_warned_about_naming_the_keys(tmp_path):
    """The warning comes before anything starts; here the missing demos then refuse the run."""
    result = learner("--set", "eval.eval_every=100", "--set", "data.generate_episodes=0",
                     "--set", f"data.shards={tmp_path / 'shards'}",
                     "--set", f"data.demos={tmp_path / 'd.h5'}", "--run-dir", str(tmp_path / "run"))
    assert result.returncode == 2 and not (tmp_path / "run").exists()
    warnings = [line for line in result.stderr.splitlines() if line.startswith("[learner] warning: ")]
    assert len(warnings) == 2
    assert "no plateau or drop can end stage 1 before its budget" in warnings[0]
    assert "eval.eval_every 100" in warnings[0] and "controller.stage_one_max_steps = 2,000" in warnings[0]
    assert "controller.stage_two_max_steps = 1,000" in warnings[1]


def test_help_explains_every_config_key():
    result = learner("--help", timeout=120)
    assert result.returncode == 0
    for key in ("run.max_steps", "trainer.batch_size", "controller.patience", "eval.num_actors",
                "env.task", "data.shards", "policy.backbone", "--resume", "--set", "--address"):
        assert key in result.stdout
    assert "docs/config.md" in result.stdout
    assert "  trainer.batch_size = 64: Training samples per gradient step in stage one" in result.stdout


@pytest.mark.slow
def test_end_to_end_from_scripted_demos_with_a_forced_stage_switch(tmp_path):
    """Scripted demos -> conversion -> training -> evaluations -> stage two -> best checkpoint."""
    run_dir = tmp_path / "run"
    data = [f"data.shards={tmp_path / 'shards'}", f"data.demos={tmp_path / 'demos' / 'trajectory.h5'}",
            "data.generate_episodes=3", "data.generate_seed=1000"]
    data_args = [arg for item in data for arg in ("--set", item)]
    result = learner("--run-dir", str(run_dir), *data_args, *SMALL_RUN,
                     "--set", "controller.force_switch_at_eval=2",
                     "--set", "controller.stage_one_max_steps=30",
                     "--set", "controller.stage_two_max_steps=20", "--set", "run.max_steps=200")
    assert result.returncode == 0, result.stderr[-3000:]
    manifest = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    assert manifest["n_episodes"] == 3 and manifest["meta"]["control_mode"] == "pd_joint_delta_pos"
    generation = json.loads((tmp_path / "demos" / "generation.json").read_text())
    assert [episode["seed"] for episode in generation["episodes"]] == [1000, 1001, 1002]
    summary = json.loads((RunFiles(run_dir).summary).read_text())
    assert summary["final_stage"] == 2 and summary["stage_switch"]["at_version"] == 2
    assert summary["stopped_by_controller"]
    evaluations = read_jsonl(RunFiles(run_dir).eval_log)
    assert {record["stage"] for record in evaluations} == {1, 2}
    for record in evaluations:
        assert sorted(r["seed"] for r in record["results"]) == [100_000, 100_001, 100_002]
    decisions = [record["decision"]["action"] for record in read_jsonl(RunFiles(run_dir).controller_log)]
    assert decisions.count("switch_to_stage_two") == 1 and decisions[-1] == "stop"
    best = torch.load(run_dir / summary["best_checkpoint"], weights_only=True)
    assert best["step"] == summary["best"]["step"]
    steps = [record["step"] for record in read_jsonl(RunFiles(run_dir).train_log)]
    assert steps == sorted(steps) and max(steps) >= 30
    # What the user watches (not a terminal here): one plain line per round with the stage's step budget
    # and an ETA, nothing twice, and none of SAPIEN's headless display warnings from the env actors.
    round_lines = [line for line in result.stdout.splitlines() if line.startswith("[learner] step ")]
    assert len(round_lines) == len(steps) and all(" ETA " in line for line in round_lines)
    assert round_lines[0].startswith(f"[learner] step {steps[0]}/30 stage 1: train loss ")
    assert "RoundStats" not in result.stdout + result.stderr
    assert "GLFW" not in result.stdout + result.stderr
    assert best["metadata"]["env"]["n_points"] == 256
    # The quickstart's data and state encoding: 2 x 256 points stored, 50 goal points, qvel hidden, and
    # the encoder's statistics fitted from the training split and saved with the weights.
    assert (manifest["meta"]["n_points"], manifest["meta"]["goal_points"]) == (512, 50)
    assert best["policy_config"]["qvel"] == "drop" and best["metadata"]["env"]["goal_points"] == 50
    assert best["model"]["state_encoder.qvel_mask"].sum().item() == 9
    assert not torch.all(best["model"]["state_encoder.std"] == 1)
    # Every in-run episode is also kept on its own, for a resume to replay only the lost ones.
    evaluated = sorted((record["version"], result["seed"])
                       for record in read_jsonl(RunFiles(run_dir).eval_log) for result in record["results"])
    kept = sorted((record["version"], record["seed"])
                  for record in read_jsonl(RunFiles(run_dir).eval_episodes_log))
    assert evaluated and kept == evaluated

    evaluation = subprocess.run(
        [sys.executable, "-m", "evaluator.main", "--checkpoint", str(RunFiles(run_dir).best),
         "--episodes", "2", "--seeds", "2", "--max-episode-steps", "4", "--json",
         str(tmp_path / "standalone.json")],
        cwd=REPO, capture_output=True, text=True, timeout=600)
    assert evaluation.returncode == 0, evaluation.stderr[-3000:]
    assert "PickCube-v0 gp2e: " in evaluation.stdout and " ± " in evaluation.stdout
    standalone = json.loads((tmp_path / "standalone.json").read_text())
    assert [sorted(r["seed"] for r in record["results"]) for record in standalone] == [
        [200_000, 200_001], [200_002, 200_003]]
    # An evaluation interrupted after two episodes (its kept episodes, marked by an impossible step
    # count): the same command plays only the other two, and the JSON holds all four.
    from common.checkpoint import load_checkpoint
    from common.jsonl import JsonlAppender
    from evaluator.main import env_for, episodes_log, evaluation_key

    best_path = str(RunFiles(run_dir).best)
    key = evaluation_key(best_path, env_for(load_checkpoint(best_path), best_path, None, None, None), 4)
    resumed_json = tmp_path / "resumed.json"
    kept = JsonlAppender(episodes_log(str(resumed_json)))
    for result in standalone[0]["results"]:
        kept.append({"key": key, "seed": result["seed"], "result": {**result, "steps": 999}})
    resumed = subprocess.run(
        [sys.executable, "-m", "evaluator.main", "--checkpoint", best_path, "--episodes", "2", "--seeds", "2",
         "--max-episode-steps", "4", "--json", str(resumed_json)],
        cwd=REPO, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "resuming: 2 of 4 episodes were played by an interrupted run" in resumed.stdout
    assert [[r["steps"] for r in record["results"]] for record in json.loads(resumed_json.read_text())] == [
        [999, 999], [r["steps"] for r in standalone[1]["results"]]]
    assert not episodes_log(str(resumed_json)).exists()

    stopped_at = summary["steps"]
    extended = learner("--resume", str(run_dir), "--set", "controller.stage_two_max_steps=40")
    assert extended.returncode == 0, extended.stderr[-3000:]
    assert "reopened: stage 2 continues" in extended.stdout
    summary = json.loads((RunFiles(run_dir).summary).read_text())
    assert summary["steps"] > stopped_at and summary["final_stage"] == 2 and summary["sessions"] == 2
    assert summary["stopped_by_controller"]
    assert "budget 40" in read_jsonl(RunFiles(run_dir).controller_log)[-1]["decision"]["reason"]


@pytest.mark.slow
def test_killed_driver_resumes_without_gaps(canary_shards, tmp_path):
    run_dir = tmp_path / "run"
    args = ["--run-dir", str(run_dir), "--set", f"data.shards={canary_shards}", *SMALL_RUN,
            "--set", "run.max_steps=80", "--set", "controller.patience=100",
            "--set", "controller.min_evals=100"]
    process = subprocess.Popen([sys.executable, "-m", "learner.main", *args], cwd=REPO,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            log = RunFiles(run_dir).train_log
            if log.is_file() and len(log.read_text().splitlines()) >= 3:
                break
            time.sleep(0.5)
        else:
            pytest.fail("the run never logged three rounds")
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    steps_before = [record["step"] for record in read_jsonl(RunFiles(run_dir).train_log)]
    assert max(steps_before) < 80

    result = learner("--resume", str(run_dir))
    assert result.returncode == 0, result.stderr[-3000:]
    steps = [record["step"] for record in read_jsonl(RunFiles(run_dir).train_log)]
    assert steps == list(range(10, 81, 10))
    versions = [record["result"]["version"] for record in read_jsonl(RunFiles(run_dir).controller_log)]
    assert versions == sorted(set(versions)) and versions[0] == 1
    assert json.loads((RunFiles(run_dir).summary).read_text())["steps"] == 80


@pytest.mark.slow
def test_ctrl_c_stops_after_the_round_and_the_run_resumes(canary_shards, tmp_path):
    run_dir = tmp_path / "run"
    args = ["--run-dir", str(run_dir), "--set", f"data.shards={canary_shards}", *SMALL_RUN,
            "--set", "run.max_steps=100000", "--set", "controller.patience=100",
            "--set", "controller.min_evals=100", "--set", "controller.stage_one_max_steps=100000"]
    returncode, output = ctrl_c_once(args, tmp_path / "learner.log",
                                     lambda: bool(read_jsonl(RunFiles(run_dir).controller_log)),
                                     "the run never finished an evaluation")
    assert returncode == 0, output[-3000:]
    assert "SIGINT: stopping after this round" in output
    summary = json.loads((RunFiles(run_dir).summary).read_text())
    assert summary["stopped_by_signal"] == "SIGINT" and summary["best_checkpoint"] == "best.pt"
    assert (RunFiles(run_dir).best).is_file()
    decided = read_jsonl(RunFiles(run_dir).controller_log)
    assert all(isinstance(record["result"]["mean_return"], float) for record in decided)
    stopped_at = summary["steps"]
    first_session = summary

    refused = learner("--resume", str(run_dir), "--set", "trainer.batch_size=8")
    assert refused.returncode == 2 and "trainer.batch_size cannot change in a resumed run" in refused.stderr

    resumed = learner("--resume", str(run_dir), "--set", f"run.max_steps={stopped_at + 20}", timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    steps = [record["step"] for record in read_jsonl(RunFiles(run_dir).train_log)]
    assert steps == list(range(10, stopped_at + 21, 10))
    summary = json.loads((RunFiles(run_dir).summary).read_text())
    assert summary["steps"] == stopped_at + 20 and summary["stopped_by_signal"] is None
    assert summary["sessions"] == 2 and first_session["sessions"] == 1
    for counter in ("training_seconds", "wall_seconds"):
        assert summary[counter] > first_session[counter], f"{counter} restarted from zero on --resume"


@pytest.mark.slow
def test_damaged_shard_is_refused_before_the_run_dir_is_made(canary_shards, tmp_path):
    shards = tmp_path / "shards"
    shutil.copytree(canary_shards, shards)
    victim = sorted(shards.glob("shard-*.msgpack"))[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    result = learner("--run-dir", str(tmp_path / "run"), "--set", f"data.shards={shards}", *SMALL_RUN,
                     timeout=300)
    message = result.stderr.strip()
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert len(message.splitlines()) == 1 and str(victim) in message and "sha256" in message
    assert not (tmp_path / "run").exists()

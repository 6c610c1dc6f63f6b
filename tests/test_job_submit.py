"""``ray job submit -- python -m learner.main`` against a Ray head started here with token auth."""

import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import pytest
from private_ray import RAY, free_port, head_command, stop_group, token_auth_env

from common.run_files import RunFiles

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def token_auth_head():
    """A separate Ray head with its own token and ports, stopped by this fixture."""
    root = Path(tempfile.mkdtemp(prefix="gp2e-ray-"))  # short: Ray's socket paths must fit in 107 bytes
    env = token_auth_env(root)
    dashboard_port = free_port()
    log = open(root / "head.log", "w")
    head = subprocess.Popen(head_command(root / "ray", 3, free_port(), dashboard_port), env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    address = f"http://127.0.0.1:{dashboard_port}"
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            assert head.poll() is None, (root / "head.log").read_text()[-3000:]
            probe = subprocess.run([RAY, "job", "list", "--address", address], env=env, capture_output=True)
            if probe.returncode == 0:
                break
            time.sleep(1)
        else:
            pytest.fail("the token-auth Ray head did not come up")
        yield address, env
    finally:
        stop_group(head)
        log.close()
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
def test_job_submit_runs_the_learner_against_a_token_auth_head(token_auth_head, canary_shards, tmp_path):
    address, env = token_auth_head
    wrong = tmp_path / "wrong_token"
    wrong.write_text("not-the-token")
    refused = subprocess.run([RAY, "job", "list", "--address", address], capture_output=True, text=True,
                             env={**env, "RAY_AUTH_TOKEN_PATH": str(wrong)})
    assert refused.returncode != 0

    run_dir = tmp_path / "job-run"
    for _attempt in range(24):  # the head's job agent can start well after its API answers (load)
        submit = submit_learner_job(address, env, run_dir, canary_shards)
        if submit.returncode == 0 or "submitted successfully" in submit.stdout:
            break  # a job that was accepted is never resubmitted: its result is the test's
        time.sleep(5)
    assert submit.returncode == 0, submit.stdout[-3000:] + submit.stderr[-3000:]
    assert "succeeded" in submit.stdout
    summary = json.loads((RunFiles(run_dir).summary).read_text())
    assert summary["steps"] == 20 and summary["evaluations"] >= 1


def submit_learner_job(address, env, run_dir, canary_shards):
    return subprocess.run(
        [RAY, "job", "submit", "--address", address, "--working-dir", ".", "--runtime-env",
         "configs/ray_runtime_env.yaml", "--", "python", "-m", "learner.main", "--run-dir", str(run_dir),
         "--set", f"data.shards={canary_shards}", "--set", "run.max_steps=20",
         "--set", "trainer.updates_per_round=10", "--set", "trainer.batch_size=16",
         "--set", "eval.episodes=2", "--set", "eval.max_episode_steps=5", "--set", "env.sim_device=cpu",
         "--set", "metrics.enabled=false"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=900)

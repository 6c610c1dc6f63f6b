"""Each soft-body task with an expert, through ``learner.main`` as a user runs it, on the CPU path: one
scripted demo generated and converted, a few training steps, one evaluation episode.

The demo's seed (``data.generate_seed``) is one the expert succeeds on: the test is about the task's
path through the service, the expert's success rate is measured in docs/experts.md.

The Hang-v0 demo is about 200 simulator steps of about 2.5 s each here, and its conversion replays them
all again, so these tests run on the second pytest worker, beside the rest of the suite
(``ALONGSIDE_FILES`` in conftest.py).
"""

from __future__ import annotations

import json
import re

import pytest
import torch
from test_learner_main import learner

from common.jsonl import read_jsonl
from common.run_files import RunFiles

SMALL_SOFT_BODY_RUN = [
    "--set", "run.torch_threads=1", "--set", "run.max_steps=20", "--set", "trainer.updates_per_round=10",
    "--set", "trainer.batch_size=8", "--set", "trainer.validation_batch_size=8",
    "--set", "controller.stage_one_max_steps=20", "--set", "data.generate_episodes=1",
    "--set", "eval.episodes=1", "--set", "eval.eval_every=2", "--set", "eval.max_episode_steps=3",
    "--set", "eval.num_actors=1", "--set", "env.sim_device=cpu", "--set", "env.n_points=256",
    "--set", "metrics.enabled=false",
]


# A seed each expert succeeds on (an unseen seed of the measurement in docs/experts.md).
DEMO_SEEDS = {"Hang-v0": 3000}


@pytest.mark.slow
@pytest.mark.parametrize("task", sorted(DEMO_SEEDS))
def test_a_soft_body_task_trains_from_its_own_expert_demo(task, tmp_path):
    """Expert demo (a success) -> exact conversion -> GP2E training -> one evaluation episode."""
    run_dir = tmp_path / "run"
    result = learner("--run-dir", str(run_dir), "--set", f"env.task={task}",
                     "--set", f"data.shards={tmp_path / 'shards'}",
                     "--set", f"data.demos={tmp_path / 'demos' / 'trajectory.h5'}",
                     "--set", f"data.generate_seed={DEMO_SEEDS[task]}", *SMALL_SOFT_BODY_RUN, timeout=3600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "expert success 1/1" in result.stdout
    generation = json.loads((tmp_path / "demos" / "generation.json").read_text())
    assert [(episode["seed"], episode["success"]) for episode in generation["episodes"]] == [
        (DEMO_SEEDS[task], True)], generation
    converted = re.search(r"converted (\d+) episodes .* excluded (\d+), .* clipped steps (\d+);",
                          result.stdout)
    assert converted and converted.groups() == ("1", "0", "0"), result.stdout[-3000:]
    manifest = json.loads((tmp_path / "shards" / "manifest.json").read_text())
    assert manifest["meta"]["task"] == task and manifest["meta"]["control_mode"] == "pd_joint_delta_pos"
    steps = [record["step"] for record in read_jsonl(RunFiles(run_dir).train_log)]
    assert steps and max(steps) == 20
    evaluations = read_jsonl(RunFiles(run_dir).eval_log)
    assert evaluations and all([r["seed"] for r in e["results"]] == [100_000] for e in evaluations)
    summary = json.loads(RunFiles(run_dir).summary.read_text())
    best = torch.load(run_dir / summary["best_checkpoint"], weights_only=True)
    assert best["metadata"]["env"]["task"] == task

"""Fraction of the learner's training-loop wall time spent waiting for data or for evaluation.

Runs ``python -m learner.main`` on random-action PickCube-v0 shards with evaluation every round, so the
evaluator works the whole time beside the trainer, and reads ``learner_stall_fraction`` from the
run's summary (loader wait + weights hand-off + polling, over the loop's time). Target: <= 2 %.

    .venv/bin/python -m benchmarks.learner_stall [--steps 200]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from common.data.smoke import write_random_action_shards
from common.run_files import RunFiles
from learner.config import RunConfig

TARGET = 0.02


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="gradient steps of the run")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        shards = write_random_action_shards(Path(scratch) / "shards",
                                            dataclasses.replace(RunConfig().env, sim_device="cpu"))
        run_dir = Path(scratch) / "run"
        subprocess.run([sys.executable, "-m", "learner.main", "--run-dir", str(run_dir),
                        "--set", f"data.shards={shards}", "--set", f"run.max_steps={args.steps}",
                        "--set", "trainer.updates_per_round=20", "--set", "eval.eval_every=1",
                        "--set", "eval.episodes=4", "--set", "eval.max_episode_steps=20",
                        "--set", "env.sim_device=cpu", "--set", "metrics.enabled=false",
                        "--set", "controller.min_evals=1000"], check=True, capture_output=True)
        summary = json.loads((RunFiles(run_dir).summary).read_text())
    fraction = summary["learner_stall_fraction"]
    print(f"training loop {summary['training_seconds']:.1f} s: "
          f"loader wait {summary['loader_wait_seconds']:.3f} s, "
          f"evaluation hand-off {summary['eval_handoff_seconds']:.3f} s, "
          f"{summary['evaluations']} evaluations")
    print(f"stall fraction: {fraction:.4f} (target <= {TARGET}) {'PASS' if fraction <= TARGET else 'MISS'}")


if __name__ == "__main__":
    main()

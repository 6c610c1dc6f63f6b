"""Data-parallel training: two gloo ranks train the batches of one trainer, in process and on Ray Train."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing
from test_learner_main import SMALL_RUN, ctrl_c_once, learner
from test_trainer import SMALL_GP2E, synthetic_arrays

from common.checkpoint import policy_from_checkpoint
from common.data.source import InMemoryBatchSource
from common.jsonl import read_jsonl
from common.run_files import RunFiles
from learner.trainer import Trainer, TrainerConfig

# Two rounds in stage one, then stage two with an odd batch (parts of 6 and 7) and a fresh optimizer;
# with a weight average, which rank 0 alone keeps.
CONFIG = TrainerConfig(batch_size=16, updates_per_round=6, amp=False, ema_decay=0.9)
STAGE_TWO = {"stage": 2, "batch_size": 13, "updates_per_round": 5, "reset_optimizer": True}


def train_rounds(trainer: Trainer) -> list[float]:
    losses = [trainer.train_round().train_loss for _ in range(2)]
    trainer.set_stage(**STAGE_TWO)
    losses.append(trainer.train_round().train_loss)
    return losses


def source() -> InMemoryBatchSource:
    arrays, episodes = synthetic_arrays()
    return InMemoryBatchSource(arrays, episodes, seed=3, val_fraction=0.1)


def record_every_update(trainer: Trainer) -> list[dict]:
    """From here on, each update's step, the weights it starts from and the gradient it applies."""
    records, update = [], trainer.update

    def recorded_update(batch, loss_scale=1.0):
        weights = {name: p.detach().clone() for name, p in trainer.policy.named_parameters()}
        loss = update(batch, loss_scale)
        gradients = {name: p.grad.clone() for name, p in trainer.policy.named_parameters()}
        records.append({"step": trainer.step, "weights": weights, "gradients": gradients})
        return loss

    trainer.update = recorded_update
    return records


def data_parallel_rank(rank: int, port: int, results: str) -> None:
    from learner.data_parallel import CommandChannel, DataParallelTrainer

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=2)
    channel = CommandChannel()
    trainer = DataParallelTrainer(CONFIG, SMALL_GP2E, source(), seed=5, fit_state=rank == 0).join(channel)
    if rank == 0:
        updates = record_every_update(trainer)
        losses = train_rounds(trainer)
        channel.send("stop")
        torch.save({"losses": torch.tensor(losses, dtype=torch.float64), "updates": updates,
                    "weights": trainer.policy.state_dict(), "average": trainer.averaged.state_dict(),
                    "step": trainer.step}, results)
    else:
        trainer.follow()
        with open(f"{results}.follower", "w") as file:
            json.dump({"keeps_an_average": trainer.averaged is not None}, file)
    dist.destroy_process_group()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_two_ranks_train_exactly_the_batches_of_one_trainer(tmp_path, single_thread):
    """Every update of the two ranks (stage one, then stage two's odd batch of 6 + 7 with a fresh
    optimizer) applies the gradient that one trainer computes on the whole batch from the same weights,
    and reaches the weights (and in the end the average) that one trainer's update reaches from there.

    Each update starts from the ranks' weights, not from one trainer's own run: the two sum in a
    different order, and over many Adam steps rounding differences of 1e-7 grow to 1e-3 in the weights
    (Adam's step is about lr wherever the gradient is small, and a max over points can switch points),
    which would hide a real mistake of the same size or force a loose tolerance."""
    results = tmp_path / "rank0.pt"
    torch.multiprocessing.start_processes(data_parallel_rank, args=(free_port(), str(results)), nprocs=2,
                                          start_method="spawn")
    parallel = torch.load(results, weights_only=True)
    alone = Trainer(CONFIG, SMALL_GP2E, source(), seed=5)
    forced, update = iter(parallel["updates"]), alone.update
    gradient_errors, step_errors = {}, {}  # step_errors: the weights each update reaches, ranks and one

    def update_from_the_ranks_weights(batch, loss_scale=1.0):
        ranks = next(forced)
        assert ranks["step"] == alone.step
        with torch.no_grad():
            for name, p in alone.policy.named_parameters():
                error = float((p - ranks["weights"][name]).abs().max())
                step_errors[name] = max(error, step_errors.get(name, 0.0))
                p.copy_(ranks["weights"][name])
        loss = update(batch, loss_scale)
        for name, p in alone.policy.named_parameters():
            error = float((p.grad - ranks["gradients"][name]).norm() / p.grad.norm().clamp_min(1e-30))
            gradient_errors[name] = max(error, gradient_errors.get(name, 0.0))
        return loss

    alone.update = update_from_the_ranks_weights
    alone_losses = train_rounds(alone)
    assert parallel["step"] == alone.step == len(parallel["updates"]) == 17
    assert max(gradient_errors.values()) < 1e-5, gradient_errors
    assert max(step_errors.values()) < 1e-5, step_errors  # Adam moves a weight by up to lr = 3e-4 a step
    np.testing.assert_allclose(parallel["losses"].numpy(), alone_losses, rtol=1e-5)
    for ranks, one in ((parallel["weights"], alone.policy), (parallel["average"], alone.averaged)):
        for name, value in one.state_dict().items():
            torch.testing.assert_close(ranks[name], value, rtol=1e-5, atol=1e-7, msg=name)
    assert json.loads((tmp_path / "rank0.pt.follower").read_text()) == {"keeps_an_average": False}


def test_a_stage_batch_smaller_than_the_group_is_refused(single_thread):
    from learner.data_parallel import DataParallelTrainer

    trainer = DataParallelTrainer(CONFIG, SMALL_GP2E, source(), seed=5)
    trainer.rank, trainer.world = 0, 4
    with pytest.raises(ValueError, match="cannot be split over 4"):
        trainer.set_stage(2, 3, 5, reset_optimizer=True)


DATA_PARALLEL_RUN = [*SMALL_RUN, "--set", "eval.num_actors=1", "--set", "ray.num_cpus=4",
                     "--set", "trainer.amp=false", "--set", "controller.patience=100",
                     "--set", "controller.min_evals=100", "--set", "metrics.enabled=false"]


def train_losses(run_dir) -> list[tuple[int, float]]:
    return [(record["step"], record["train_loss"]) for record in read_jsonl(RunFiles(run_dir).train_log)]


@pytest.mark.slow
def test_learner_main_on_two_ray_train_workers_stops_resumes_and_matches_one_worker(canary_shards, tmp_path):
    """Ctrl-C, resume, checkpoints and the controller as in a one-process run, and within float rounding
    the loss curve of one worker at the same global batch."""
    shards = ["--set", f"data.shards={canary_shards}"]
    parallel_dir, alone_dir = tmp_path / "parallel", tmp_path / "alone"
    args = ["--run-dir", str(parallel_dir), *shards, *DATA_PARALLEL_RUN, "--set", "run.max_steps=100000",
            "--set", "controller.stage_one_max_steps=100000", "--set", "data_parallel.workers=2"]
    returncode, output = ctrl_c_once(args, tmp_path / "parallel.log",
                                     lambda: len(read_jsonl(RunFiles(parallel_dir).train_log)) >= 2,
                                     "the data-parallel run never logged two rounds", wait_seconds=900)
    assert returncode == 0, output[-3000:]
    assert "data-parallel training on 2 Ray Train workers (CPUs, gloo)" in output
    assert "SIGINT: stopping after this round" in output
    stopped = json.loads(RunFiles(parallel_dir).summary.read_text())
    assert stopped["stopped_by_signal"] == "SIGINT"
    budget = stopped["steps"] + 20
    resumed = learner("--resume", str(parallel_dir), "--set", f"run.max_steps={budget}")
    assert resumed.returncode == 0, (resumed.stdout + resumed.stderr)[-3000:]
    alone = learner("--run-dir", str(alone_dir), *shards, *DATA_PARALLEL_RUN,
                    "--set", f"run.max_steps={budget}")
    assert alone.returncode == 0, alone.stderr[-3000:]

    expected, got = train_losses(alone_dir), train_losses(parallel_dir)
    assert [step for step, _ in got] == [step for step, _ in expected] == list(range(10, budget + 1, 10))
    np.testing.assert_allclose([loss for _, loss in got], [loss for _, loss in expected], rtol=1e-3)
    summary = json.loads(RunFiles(parallel_dir).summary.read_text())
    assert summary["steps"] == budget and summary["sessions"] == 2 and summary["stopped_by_signal"] is None
    assert summary["evaluations"] >= 1 and summary["actor_deaths"] == 0
    versions = [record["result"]["version"] for record in read_jsonl(RunFiles(parallel_dir).controller_log)]
    assert versions == sorted(set(versions))
    reference = torch.load(RunFiles(alone_dir).latest, weights_only=True)
    best = torch.load(parallel_dir / summary["best_checkpoint"], weights_only=True)
    assert best.keys() == reference.keys() and best["policy_config"] == reference["policy_config"]
    policy = policy_from_checkpoint(parallel_dir / summary["best_checkpoint"])
    assert policy.state_dict().keys() == reference["model"].keys()

"""Batches/s of ShardBatchSource (batch 256, N = 1200) vs the training steps/s the trainer consumes.

The dataset is the synthetic soft-body-like scene of ``benchmarks.shard_size``, written as shards of
``--shard-transitions`` and read with a memory budget that holds only a few shards, so the loader keeps
streaming: the rate includes reading, sha256 checks, decompression and window switches, not just
gathering from memory. The trainer's rate is one PointNet training step (forward, MSE, backward, Adam)
at batch 256 measured in this process with ``learner.trainer.Trainer``, unless ``--trainer-steps-per-s``
gives it. Also shown: the time the learner waited per step in a short run where it really trains on
the loader's batches (prefetch on). The shards store ``--stored-factor`` times N points per cloud, as
the learner's shards do (``data.stored_points_factor``), so every batch also draws its N-point subsets.

Run: ``python -m benchmarks.loader_throughput`` (prints the ratio and PASS/MISS; target >= 10).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.shard_size import ACTION_DIM, STATE_DIM, synthetic_scene_episode
from common.data.loader import LoaderConfig, ShardBatchSource
from common.data.shards import DatasetMeta, DatasetWriter

TARGET_RATIO = 10.0
BATCH = 256


def write_dataset(root: Path, episodes: int, steps: int, points: int, shard_transitions: int) -> None:
    meta = DatasetMeta(
        task="Fill-v0",
        control_mode="pd_joint_delta_pos",
        obs_frame="base",
        n_points=points,
        state_dim=STATE_DIM,
        action_dim=ACTION_DIM,
        action_low=[-1.0] * ACTION_DIM,
        action_high=[1.0] * ACTION_DIM,
        source="synthetic",
    )
    rng = np.random.default_rng(0)
    with DatasetWriter(root, meta, transitions_per_shard=shard_transitions) as writer:
        for episode_id in range(episodes):
            writer.add_episode(episode_id, *synthetic_scene_episode(rng, steps, points))


def loader_batches_per_second(
    source: ShardBatchSource, n_batches: int
) -> tuple[float, dict[str, np.ndarray]]:
    """Rate over steps 1..n_batches (step 0 pays the first, unhidden load), and the last batch."""
    source.train_batch(BATCH, 0)
    started = time.perf_counter()
    for step in range(1, n_batches + 1):
        batch = source.train_batch(BATCH, step)
    return n_batches / (time.perf_counter() - started), batch


def make_trainer(source: ShardBatchSource, device: str):
    from common.policy import PolicyConfig
    from learner.trainer import Trainer, TrainerConfig

    return Trainer(TrainerConfig(batch_size=BATCH), PolicyConfig(backbone="pointnet"), source, device=device)


def to_tensors(batch: dict[str, np.ndarray], device: str):
    import torch

    return {key: torch.from_numpy(value).to(device) for key, value in batch.items()}


def trainer_steps_per_second(trainer, batch: dict[str, np.ndarray], device: str, n_steps: int) -> float:
    """Steps/s of the training step alone, on one batch prepared beforehand."""
    import torch

    batch = to_tensors(batch, device)
    trainer.update(batch)  # warm-up: allocator, kernels
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    started = time.perf_counter()
    for _ in range(n_steps):
        loss = trainer.update(batch)
    loss.item()
    return n_steps / (time.perf_counter() - started)


def learner_wait_per_step(trainer, source: ShardBatchSource, device: str, n_steps: int, first: int) -> float:
    """Seconds per step the learner is blocked on the loader while training on its batches."""
    waited = source.wait_seconds
    for step in range(first, first + n_steps):
        trainer.update(to_tensors(source.train_batch(BATCH, step), device)).item()
    return (source.wait_seconds - waited) / n_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trainer-steps-per-s", type=float, default=None)
    parser.add_argument("--device", default="cpu", help="device of the measured training step")
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--points", type=int, default=1200, help="points per cloud the policy sees")
    parser.add_argument("--stored-factor", type=int, default=2,
                        help="points stored per cloud, as a multiple of --points (default 2, the learner's)")
    parser.add_argument("--shard-transitions", type=int, default=600)
    parser.add_argument("--budget", type=int, default=2400, help="max_resident_transitions")
    parser.add_argument("--batches", type=int, default=200)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch) / "shards"
        stored = args.points * args.stored_factor
        write_dataset(root, args.episodes, args.steps, stored, args.shard_transitions)
        config = LoaderConfig(max_resident_transitions=args.budget, schedule_batch_size=BATCH,
                              points=args.points)
        with ShardBatchSource(root, seed=0, config=config) as source:
            loader_rate, last_batch = loader_batches_per_second(source, args.batches)
            print(
                f"data: {args.episodes} synthetic soft-body-like episodes x {args.steps} steps, "
                f"{stored} points stored, {args.points} drawn per batch, "
                f"{len(source.datasets[0].shards)} shards of "
                f"~{args.shard_transitions} transitions; "
                f"budget {args.budget} resident transitions (peak {source.peak_resident_transitions}), "
                f"{source.shards_loaded} shard loads in {args.batches} batches"
            )
            print(f"loader: {loader_rate:.1f} batches/s at batch {BATCH} (prefetch on)")

            trainer = None
            if args.trainer_steps_per_s is not None:
                trainer_rate = args.trainer_steps_per_s
                print(f"trainer: {trainer_rate:.2f} steps/s (given)")
            else:
                try:
                    trainer = make_trainer(source, args.device)
                except ImportError as exc:
                    trainer_rate = 10.0
                    print(f"trainer: cannot measure ({exc}); assuming {trainer_rate} steps/s")
                else:
                    trainer_rate = trainer_steps_per_second(trainer, last_batch, args.device, n_steps=2)
                    print(f"trainer: {trainer_rate:.2f} PointNet steps/s at batch {BATCH} on {args.device}")
            if trainer is not None:
                wait = learner_wait_per_step(trainer, source, args.device, n_steps=4, first=args.batches + 1)
                print(f"learner waited {1e3 * wait:.1f} ms per step on the loader while training")

    ratio = loader_rate / trainer_rate
    verdict = "PASS" if ratio >= TARGET_RATIO else "MISS"
    print(f"ratio loader / trainer: {ratio:.1f} (target >= {TARGET_RATIO:.0f}) {verdict}")


if __name__ == "__main__":
    main()

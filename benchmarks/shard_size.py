"""Bytes per transition: our shards vs the same transitions stored the way ManiSkill2-Learn stores them.

ManiSkill2-Learn's converted demos (tools/convert_state.py -> ReplayMemory.to_hdf5 -> dump_hdf5) keep
one h5 group per trajectory with float32 ``obs/xyz``, ``obs/rgb``, ``obs/state`` and ``actions``,
``rewards``, ``dones``, ``episode_dones`` (plus ``worker_indices``, ``is_truncated``), every dataset
gzip-compressed at level 5. The reference file here is written the same way with h5py.

Compression depends on the data, so the clouds are not noise: a synthetic scene modelled on a soft-body
task after ground removal (grey robot links and a tool that move smoothly, a pale beaker, a shaded heap
of soft material, a low platform), sampled as a random 1200-point subset per step like the real
downsampler, with 1 mm sensor noise and colours quantised to 8 bits (rgb/255).

Run: ``python -m benchmarks.shard_size`` (prints the ratio and PASS/MISS; target <= 0.5).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from common.data.shards import DatasetMeta, DatasetWriter, open_dataset

TARGET_RATIO = 0.5
STATE_DIM, ACTION_DIM = 25, 7  # Fill-v0-like: qpos, qvel, base and TCP positions, beaker target


def _shell_points(rng: np.random.Generator, count: int, kind: str, center, size) -> np.ndarray:
    """Points on the surface of a simple solid (box, cylinder or dome) around ``center``."""
    center, size = np.asarray(center, np.float32), np.asarray(size, np.float32)
    u = rng.uniform(0, 1, (count, 3)).astype(np.float32)
    if kind == "box":
        points = u - 0.5
        face = rng.integers(0, 3, count)
        points[np.arange(count), face] = np.where(rng.uniform(size=count) < 0.5, -0.5, 0.5)
        return center + points * size
    if kind == "cylinder":
        angle = 2 * np.pi * u[:, 0]
        ring = np.stack([np.cos(angle), np.sin(angle), u[:, 1] - 0.5], axis=1)
        return center + ring * size
    angle, height = 2 * np.pi * u[:, 0], np.sqrt(u[:, 1])
    radius = np.sqrt(1 - height**2)
    dome = np.stack([radius * np.cos(angle), radius * np.sin(angle), height], axis=1)
    return center + dome * size


def _shaded(rng: np.random.Generator, points: np.ndarray, base_rgb, center) -> np.ndarray:
    """Smooth colour: the object's colour, lit by height and distance from its centre, 8-bit levels."""
    offset = points - np.asarray(center, np.float32)
    light = (
        0.75 + 0.25 * np.tanh(4 * offset[:, 2:3]) - 0.3 * np.linalg.norm(offset[:, :2], axis=1, keepdims=True)
    )
    rgb = np.clip(np.asarray(base_rgb, np.float32) * light + rng.normal(0, 0.01, points.shape), 0, 1)
    return (np.round(rgb * 255) / 255).astype(np.float32)


def synthetic_scene_episode(rng: np.random.Generator, n_steps: int, n_points: int = 1200):
    """One episode of processed observations (base frame), actions and success flags."""
    phase = rng.uniform(0, 2 * np.pi)
    beaker = np.array([0.45 + rng.uniform(-0.05, 0.05), rng.uniform(-0.1, 0.1), 0.06], np.float32)
    xyz = np.empty((n_steps, n_points, 3), np.float32)
    rgb = np.empty_like(xyz)
    for t in range(n_steps):
        s = t / max(n_steps - 1, 1)
        tool = np.array([0.3 + 0.15 * s, 0.1 * np.sin(phase + 3 * s), 0.35 - 0.15 * np.sin(np.pi * s)])
        parts = [  # (share of points, shape, centre, size, colour)
            (0.30, "dome", [0.35, -0.15 + 0.05 * s, 0.01], [0.08, 0.08, 0.04 + 0.01 * s], [0.55, 0.35, 0.2]),
            (0.15, "cylinder", beaker, [0.05, 0.05, 0.12], [0.7, 0.8, 0.9]),
            (0.20, "box", tool, [0.08, 0.06, 0.05], [0.95, 0.55, 0.1]),
            (0.15, "cylinder", tool * [0.6, 0.6, 1.3] + [0, 0, 0.1], [0.04, 0.04, 0.25], [0.85, 0.85, 0.87]),
            (0.10, "cylinder", [0.05, 0.0, 0.3], [0.06, 0.06, 0.5], [0.9, 0.9, 0.92]),
            (0.10, "box", [0.45, 0.0, 0.005], [0.5, 0.6, 0.01], [0.45, 0.3, 0.2]),
        ]
        counts = rng.multinomial(n_points, [share for share, *_ in parts])
        clouds, colours = [], []
        for count, (_, kind, center, size, colour) in zip(counts, parts, strict=True):
            points = _shell_points(rng, count, kind, center, size)
            clouds.append(points)
            colours.append(_shaded(rng, points, colour, center))
        order = rng.permutation(n_points)  # the downsampler's random subset has no spatial order
        xyz[t] = (np.concatenate(clouds) + rng.normal(0, 0.001, (n_points, 3)))[order]
        rgb[t] = np.concatenate(colours)[order]
    time_axis = np.linspace(0, 1, n_steps, dtype=np.float32)[:, None]
    state = np.sin(phase + time_axis * rng.uniform(1, 4, STATE_DIM)) + rng.normal(
        0, 0.01, (n_steps, STATE_DIM)
    )
    actions = np.clip(np.cos(phase + time_axis * rng.uniform(1, 6, ACTION_DIM)), -1, 1)
    success = time_axis[:, 0] > 0.9
    obs = {"xyz": xyz, "rgb": rgb, "state": state.astype(np.float32)}
    return obs, actions.astype(np.float32), success


def write_maniskill2_learn_h5(path: Path, episodes, compression: str | None = "gzip") -> None:
    """The reference layout: one group per trajectory, float32 datasets, gzip level 5 (as dump_hdf5)."""
    options = {"compression": compression, "compression_opts": 5} if compression else {}
    with h5py.File(path, "w") as h5:
        for index, (obs, actions, success) in enumerate(episodes):
            n_steps = len(actions)
            episode_done = np.zeros(n_steps, bool)
            episode_done[-1] = True
            columns = {
                "obs/xyz": obs["xyz"].astype(np.float32),
                "obs/rgb": obs["rgb"].astype(np.float32),
                "obs/state": obs["state"].astype(np.float32),
                "actions": actions.astype(np.float32),
                "rewards": np.zeros(n_steps, np.float32),
                "dones": success,
                "episode_dones": episode_done,
                "worker_indices": np.zeros((n_steps, 1), np.int32),
                "is_truncated": np.zeros((n_steps, 1), bool),
            }
            for name, data in columns.items():
                h5.create_dataset(f"traj_{index}/{name}", data=data, **options)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--points", type=int, default=1200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    episodes = [synthetic_scene_episode(rng, args.steps, args.points) for _ in range(args.episodes)]
    n_transitions = args.episodes * args.steps
    meta = DatasetMeta(
        task="Fill-v0",
        control_mode="pd_joint_delta_pos",
        obs_frame="base",
        n_points=args.points,
        state_dim=STATE_DIM,
        action_dim=ACTION_DIM,
        action_low=[-1.0] * ACTION_DIM,
        action_high=[1.0] * ACTION_DIM,
        source="synthetic",
    )
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch)
        started = time.perf_counter()
        with DatasetWriter(root / "shards", meta) as writer:
            for episode_id, episode in enumerate(episodes):
                writer.add_episode(episode_id, *episode)
        write_seconds = time.perf_counter() - started
        ours = sum(p.stat().st_size for p in (root / "shards").iterdir())
        dataset = open_dataset(root / "shards")
        started = time.perf_counter()
        dataset.verify()
        read_seconds = time.perf_counter() - started
        write_maniskill2_learn_h5(root / "ms2learn.h5", episodes)
        reference = (root / "ms2learn.h5").stat().st_size
        write_maniskill2_learn_h5(root / "raw.h5", episodes, compression=None)
        uncompressed = (root / "raw.h5").stat().st_size
    dtypes = dataset.shards[0].dtypes
    ratio = ours / reference
    print(
        f"data: synthetic soft-body-like scenes (robot links, tool, beaker, material heap, platform; "
        f"random {args.points}-point subsets, 1 mm noise, 8-bit colours), {args.episodes} episodes x "
        f"{args.steps} steps, state {STATE_DIM}, action {ACTION_DIM}"
    )
    print(
        f"ours: msgpack + zstd, xyz {dtypes['xyz']}, rgb {dtypes['rgb']}, incl. manifest: "
        f"{ours / n_transitions:,.0f} bytes/transition (write {n_transitions / write_seconds:,.0f}, "
        f"verified read {n_transitions / read_seconds:,.0f} transitions/s)"
    )
    print(
        f"ManiSkill2-Learn-style h5 (float32, gzip-5 per dataset): {reference / n_transitions:,.0f} "
        f"bytes/transition; uncompressed float32 h5: {uncompressed / n_transitions:,.0f}"
    )
    verdict = "PASS" if ratio <= TARGET_RATIO else "MISS"
    print(f"ratio ours / ManiSkill2-Learn: {ratio:.3f} (target <= {TARGET_RATIO}) {verdict}")


if __name__ == "__main__":
    main()

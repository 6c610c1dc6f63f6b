"""Synthetic Pinch-v0 / Write-v0 level files, for tests on machines without the official assets.

The files have the official h5 layout, so the real envs load them through their own code. Their
contents are made up: Pinch's goal is the initial clay block squashed and widened, Write's goal is a
ring of points. Rewards and success on them mean nothing; they exist so the simulator, rendering,
observation processing and goal clouds can be exercised end to end.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import h5py
import numpy as np
from transforms3d.quaternions import mat2quat

from common.envs import sim_device

PINCH_CAMERA_SIZE = 128
PINCH_CAMERAS = 4
PINCH_GOAL_SCALE = np.array([1.3, 1.3, 0.6])


def _write_h5(path: Path, content: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, partial = tempfile.mkstemp(dir=path.parent, suffix=".h5.partial")
    os.close(handle)
    with h5py.File(partial, "w") as out:
        _write_group(out, content)
    os.replace(partial, path)


def _write_group(group: h5py.Group, content: dict) -> None:
    for key, value in content.items():
        if isinstance(value, dict):
            _write_group(group.create_group(key), value)
        else:
            group.create_dataset(key, data=np.asarray(value))


def write_synthetic_write_levels(out_dir: str | Path, count: int = 2, seed: int = 0) -> Path:
    """Write ``count`` Write-v0 levels whose goal is a ring of points of random radius."""
    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)
    for index in range(count):
        radius = rng.uniform(0.03, 0.07)
        angles = np.linspace(0, 2 * np.pi, 400, endpoint=False)
        goal = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.full_like(angles, 0.01)], 1)
        _write_h5(out_dir / f"synthetic_{index:03d}.h5", {"goal": goal.astype(np.float32)})
    return out_dir


def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation (columns forward, left, up) of a SAPIEN camera at ``position`` facing ``target``."""
    forward = (target - position) / np.linalg.norm(target - position)
    left = np.cross([0.0, 0.0, 1.0], forward)
    left /= np.linalg.norm(left)
    return np.stack([forward, left, np.cross(forward, left)], axis=1)


def render_depth(points: np.ndarray, position: np.ndarray, rotation: np.ndarray, intrinsic: np.ndarray,
                 size: int) -> np.ndarray:
    """Nearest-point depth image of a cloud, in the convention Pinch's get_goal_points inverts."""
    in_camera = (points - position) @ rotation
    forward, left, up = in_camera[:, 0], in_camera[:, 1], in_camera[:, 2]
    visible = forward > 1e-3
    u = intrinsic[0, 0] * (-left[visible]) / forward[visible] + intrinsic[0, 2]
    v = intrinsic[1, 1] * (-up[visible]) / forward[visible] + intrinsic[1, 2]
    depth_values = forward[visible]
    columns, rows = np.floor(u).astype(int), np.floor(v).astype(int)
    inside = (columns >= 0) & (columns < size) & (rows >= 0) & (rows < size)
    depth = np.full((size, size), np.inf, dtype=np.float32)
    np.minimum.at(depth, (rows[inside], columns[inside]), depth_values[inside].astype(np.float32))
    depth[np.isinf(depth)] = 0.0
    return depth


def _chamfer4(first: np.ndarray, second: np.ndarray) -> tuple[float, float]:
    from scipy.spatial import cKDTree

    d12, _ = cKDTree(second).query(first)
    d21, _ = cKDTree(first).query(second)
    return float(((d12**2) ** 2).mean() ** 0.25), float(((d21**2) ** 2).mean() ** 0.25)


def write_synthetic_pinch_levels(out_dir: str | Path, count: int = 2, seed: int = 0) -> Path:
    """Write ``count`` Pinch-v0 levels, starting from ManiSkill2's default clay block on the CPU path."""
    out_dir = Path(out_dir)
    sim_device.activate("cpu")
    import mani_skill2.envs  # noqa: F401
    from mani_skill2.envs.mpm.base_env import MPMBaseEnv
    from mani_skill2.envs.mpm.pinch_env import PinchEnv

    class BlockPinchEnv(PinchEnv):
        """Pinch with ManiSkill2's default clay block instead of a level file."""

        def __init__(self, **kwargs):
            self.level_dir = out_dir
            self.all_filepaths = [None]
            MPMBaseEnv.__init__(self, **kwargs)

        def _initialize_mpm(self):
            MPMBaseEnv._initialize_mpm(self)
            self.goal_depths = np.zeros((PINCH_CAMERAS, PINCH_CAMERA_SIZE, PINCH_CAMERA_SIZE))
            self.goal_rgbs = np.zeros((PINCH_CAMERAS, PINCH_CAMERA_SIZE, PINCH_CAMERA_SIZE, 3))
            self.goal_points = np.zeros((PINCH_CAMERAS * PINCH_CAMERA_SIZE**2, 4))

    env = BlockPinchEnv(obs_mode="none", control_mode="pd_joint_delta_pos")
    focal = PINCH_CAMERA_SIZE / 2
    intrinsic = np.array([[focal, 0, focal], [0, focal, focal], [0, 0, 1]])
    clay_colour = np.array([0.65237011, 0.14198029, 0.02201299])
    try:
        for index in range(count):
            env.reset(seed=seed + index)
            state = env.get_sim_state()
            n = env.n_particles
            start = state["mpm"]["x"]
            centre = np.array([*start[:, :2].mean(0), start[:, 2].min()])
            end = centre + (start - centre) * PINCH_GOAL_SCALE
            positions, rotations, depths = [], [], []
            for camera in range(PINCH_CAMERAS):
                angle = 2 * np.pi * camera / PINCH_CAMERAS + np.pi / 4
                position = centre + np.array([0.25 * np.cos(angle), 0.25 * np.sin(angle), 0.2])
                rotation = _look_at(position, centre)
                positions.append(position)
                rotations.append(mat2quat(rotation))
                depths.append(render_depth(end, position, rotation, intrinsic, PINCH_CAMERA_SIZE))
            depth = np.stack(depths)
            rgbs = np.where(depth[..., None] > 0, clay_colour, 0.0)
            model = env.mpm_model.struct
            level = {
                "init_state": {"sapien": state["sapien"], "mpm": state["mpm"]},
                "end_state": {"mpm": {**state["mpm"], "x": end.astype(np.float32)}},
                "deformed_distance": np.array(_chamfer4(start, end)),
                "model": {
                    "particle_mass": model.particle_mass.numpy()[:n],
                    "particle_vol": model.particle_vol.numpy()[:n],
                    "particle_mu_lam_ys": model.particle_mu_lam_ys.numpy()[:n],
                },
                "goal_depths": depth.astype(np.float32),
                "goal_rgbs": rgbs.astype(np.float32),
                "goal_cam_pos": np.stack(positions),
                "goal_cam_rot": np.stack(rotations),
                "goal_cam_intrinsic": intrinsic,
            }
            _write_h5(out_dir / f"synthetic_{index:03d}.h5", level)
    finally:
        env.close()
    return out_dir


def synthetic_level_dir(task: str, out_dir: str | Path) -> str | None:
    """One synthetic level for Pinch-v0 or Write-v0 (benchmarks and tests, where no assets are
    downloaded) written under ``out_dir``; None for the tasks that need no level."""
    writers = {"Pinch-v0": write_synthetic_pinch_levels, "Write-v0": write_synthetic_write_levels}
    return str(writers[task](out_dir, count=1)) if task in writers else None


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m common.envs.levels",
        description="Write synthetic Pinch-v0/Write-v0 level files (test data; success on them is "
        "meaningless). Official levels: python -m mani_skill2.utils.download_asset pinch|write",
    )
    parser.add_argument("task", choices=["Pinch-v0", "Write-v0"])
    parser.add_argument("--out", required=True, help="directory to write the .h5 level files into")
    parser.add_argument("--count", type=int, default=2, help="number of levels (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    writer = write_synthetic_pinch_levels if args.task == "Pinch-v0" else write_synthetic_write_levels
    print(writer(args.out, args.count, args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

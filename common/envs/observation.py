"""Observation processing with ManiSkill2-Learn semantics (spec section 4).

A raw ManiSkill2 point-cloud observation (every camera fused into one world-frame cloud of 32768
points, plus agent and task extras) becomes three float32 arrays:

* ``xyz`` (N, 3) in the chosen frame (``ee``: TCP frame, ``base``: robot base, ``world``),
* ``rgb`` (N, 3) in [0, 1]; goal points appended after the scene carry rgb = -1,
* ``state`` (S,): qpos, qvel, base and TCP positions in the frame, then the task extras in
  ManiSkill2's order (goal images and goal clouds excluded).

One addition to ManiSkill2-Learn: a ``goal_pos`` extra (the rigid canary PickCube-v0 has one and no
other way to show the goal, which is hidden from the cameras) enters the state as a position in the
observation frame instead of being dropped. With ``goal_points > 0`` it is also shown as that many points
drawn uniformly in a cube of GOAL_POINT_HALF_WIDTH around the goal, appended after everything else
with rgb = -1 like Pinch's goal cloud (ManiSkill2-Learn does this for goal-conditioned rigid tasks), so
an attention over points can relate the object to the goal.

Steps, in order: keep w > 0.5, drop the ground (world z <= 1e-4), downsample to N (random subset
without replacement, or tiled indices when fewer points are left), transform, rgb / 255. Randomness
comes only from the generator passed in, so a seeded episode always yields the same observations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

ObsFrame = Literal["ee", "base", "world"]
GROUND_Z = 1e-4
GOAL_RGB = -1.0
GOAL_POINT_HALF_WIDTH = 0.01  # m

# Extras that never go into the state vector: poses handled by the frame, goal encodings that are
# either leaked privileged information or given to the policy as a goal cloud / goal image instead.
EXCLUDED_EXTRAS = ("tcp_pose", "goal_pos", "goal_pose", "joint_axis", "link_pos", "target_points",
                   "target_rgb", "target_depth", "goal")
EXCLUDED_EXTRA_PREFIXES = ("tcp_to_goal",)


def quat_to_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix of a SAPIEN quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(quat_wxyz, dtype=np.float64) / np.linalg.norm(quat_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def pose_inverse_transform(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) mapping world points into the frame of ``pose`` = [x, y, z, qw, qx, qy, qz]."""
    rotation = quat_to_matrix(pose[3:7])
    return rotation.T, -rotation.T @ np.asarray(pose[:3], dtype=np.float64)


def sample_indices(count: int, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n_points`` out of ``count``: a random subset, or every index tiled when short."""
    if count >= n_points:
        return rng.choice(count, size=n_points, replace=False)
    if count == 0:
        return np.zeros(0, dtype=np.int64)
    order = rng.permutation(count)
    repeats = -(-n_points // count)
    return np.tile(order, repeats)[:n_points]


def select_points(xyzw: np.ndarray, rgb: np.ndarray | None, n_points: int, rng: np.random.Generator,
                  remove_ground: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Mask, remove the ground and resample a world-frame cloud to exactly ``n_points`` points.

    An empty cloud (camera blocked, everything masked) comes back as zeros rather than an error.
    """
    keep = xyzw[:, 3] > 0.5
    if remove_ground:
        keep &= xyzw[:, 2] > GROUND_Z
    xyz = xyzw[keep, :3]
    colours = rgb[keep] if rgb is not None else np.zeros((len(xyz), 3), dtype=np.float32)
    if len(xyz) == 0:
        return np.zeros((n_points, 3), dtype=np.float32), np.zeros((n_points, 3), dtype=np.float32)
    index = sample_indices(len(xyz), n_points, rng)
    return xyz[index].astype(np.float32), colours[index].astype(np.float32)


def transform_points(xyz: np.ndarray, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    return (xyz @ rotation.T + translation).astype(np.float32)


@dataclass(frozen=True)
class ObservationProcessor:
    """Turns raw ManiSkill2 point-cloud observations into the (xyz, rgb, state) contract."""

    n_points: int = 1200
    frame: ObsFrame = "ee"
    include_goal_image: bool = False
    goal_points: int = 0

    def __post_init__(self):
        if self.n_points < 1:
            raise ValueError(f"n_points must be at least 1, got {self.n_points}")
        if self.goal_points < 0:
            raise ValueError(f"goal_points must not be negative, got {self.goal_points}")
        if self.frame not in ("ee", "base", "world"):
            raise ValueError(f"frame must be 'ee', 'base' or 'world', got {self.frame!r}")

    def frame_transform(self, obs: dict) -> tuple[np.ndarray, np.ndarray]:
        if self.frame == "ee":
            return pose_inverse_transform(obs["extra"]["tcp_pose"])
        if self.frame == "base":
            return pose_inverse_transform(obs["agent"]["base_pose"])
        return np.eye(3), np.zeros(3)

    def __call__(self, obs: dict, rng: np.random.Generator) -> dict[str, np.ndarray]:
        rotation, translation = self.frame_transform(obs)
        cloud = obs["pointcloud"]
        xyz, rgb = select_points(cloud["xyzw"], cloud["rgb"], self.n_points, rng)
        xyz = transform_points(xyz, rotation, translation)
        rgb = rgb / np.float32(255.0)
        extra = obs.get("extra", {})
        if "target_points" in extra:
            goal_xyz, _ = select_points(np.asarray(extra["target_points"], dtype=np.float32), None,
                                        self.n_points, rng, remove_ground=False)
            xyz = np.concatenate([xyz, transform_points(goal_xyz, rotation, translation)])
            rgb = np.concatenate([rgb, np.full((self.n_points, 3), GOAL_RGB, dtype=np.float32)])
        if self.goal_points and "goal_pos" in extra:
            offsets = rng.uniform(-GOAL_POINT_HALF_WIDTH, GOAL_POINT_HALF_WIDTH, (self.goal_points, 3))
            goal_xyz = np.asarray(extra["goal_pos"], dtype=np.float64) + offsets
            xyz = np.concatenate([xyz, transform_points(goal_xyz, rotation, translation)])
            rgb = np.concatenate([rgb, np.full((self.goal_points, 3), GOAL_RGB, dtype=np.float32)])
        return {"xyz": xyz, "rgb": rgb.astype(np.float32), "state": self.state_vector(obs, rotation,
                                                                                    translation)}

    def state_parts(self, obs: dict, rotation: np.ndarray, translation: np.ndarray
                    ) -> list[tuple[str, np.ndarray]]:
        """The state vector's pieces, named, in order (``state_layout`` reports their sizes)."""
        agent, extra = obs["agent"], obs.get("extra", {})
        parts = [("qpos", np.ravel(agent["qpos"])), ("qvel", np.ravel(agent["qvel"]))]
        parts.append(("base_pos", rotation @ np.asarray(agent["base_pose"][:3], dtype=np.float64)
                      + translation))
        if "tcp_pose" in extra:
            parts.append(("tcp_pos", rotation @ np.asarray(extra["tcp_pose"][:3], dtype=np.float64)
                          + translation))
        if "goal_pos" in extra:
            parts.append(("goal_pos", rotation @ np.asarray(extra["goal_pos"], dtype=np.float64)
                          + translation))
        for key in extra:
            if key in EXCLUDED_EXTRAS or key.startswith(EXCLUDED_EXTRA_PREFIXES):
                continue
            parts.append((key, np.ravel(extra[key])))
        if self.include_goal_image and "goal" in extra:
            parts.append(("goal_image", np.ravel(extra["goal"]).astype(np.float64) / 255.0))
        return parts

    def state_vector(self, obs: dict, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        parts = self.state_parts(obs, rotation, translation)
        return np.concatenate([np.asarray(p, dtype=np.float64) for _, p in parts]).astype(np.float32)

    def state_layout(self, obs: dict) -> list[tuple[str, int]]:
        """(name, size) of each piece of the state vector, e.g. to find the qvel dimensions."""
        rotation, translation = self.frame_transform(obs)
        return [(name, int(np.size(part))) for name, part in self.state_parts(obs, rotation, translation)]

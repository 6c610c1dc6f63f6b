"""Scripted expert for PickCube-v0 (the rigid canary): top-down grasp, carry to the goal, hold still.

The grasp closes across the pair of cube faces nearest to the gripper's current closing direction (the
cube is symmetric under quarter turns), so the wrist turns at most 45 degrees. With the cube held, its
centre sits at the TCP, so the TCP is carried to the goal position; success needs the arm to be still
there, which the episode loop waits for.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import sapien.core as sapien
from transforms3d.quaternions import axangle2quat, qmult

from actors.experts.motion import GRIPPER_CLOSED, GRIPPER_OPEN, ArmIK, IKError, interpolate

PITCH_CANDIDATES = (0.0, 0.3, -0.3, 0.6, -0.6, 0.9, -0.9)  # rad, tried in order for the goal pose


@dataclass
class PickCubeExpert:
    """Picks the cube and carries it to the goal; distances in m."""

    task: str = "PickCube-v0"
    approach_height: float = 0.06
    move_step: float = 0.01
    descend_step: float = 0.006
    grip_steps: int = 6

    def actions(self, env) -> Iterator[np.ndarray]:
        base = env.unwrapped
        ik = ArmIK(env, base.tcp.name)
        start = ik.link_pose()
        grasp = base.agent.build_grasp_pose(
            np.array([0.0, 0.0, -1.0]), self._closing_direction(base, start), base.obj.pose.p
        )
        above = sapien.Pose(grasp.p + [0.0, 0.0, self.approach_height], grasp.q)
        for q in ik.follow(interpolate(start, above, self.move_step)):
            yield np.r_[q, GRIPPER_OPEN]
        for q in ik.follow(interpolate(above, grasp, self.descend_step)):
            yield np.r_[q, GRIPPER_OPEN]
        for _ in range(self.grip_steps):
            yield np.r_[ik.command, GRIPPER_CLOSED]
        lifted = sapien.Pose(grasp.p + [0.0, 0.0, self.approach_height / 2], grasp.q)
        for q in ik.follow(interpolate(grasp, lifted, self.descend_step)):
            yield np.r_[q, GRIPPER_CLOSED]
        goal = self._reachable_goal_pose(ik, np.asarray(base.goal_pos, dtype=np.float64), grasp)
        for q in ik.follow(interpolate(lifted, goal, self.move_step)):
            yield np.r_[q, GRIPPER_CLOSED]

    @staticmethod
    def _reachable_goal_pose(ik: ArmIK, goal: np.ndarray, grasp: sapien.Pose) -> sapien.Pose:
        """The TCP pose at the goal: top-down if reachable, else pitched towards or away from the robot.

        Any orientation will do there (the cube's centre stays at the TCP); far, high goals are out of
        the top-down workspace.
        """
        radial = goal[:2] - ik.robot.pose.p[:2]
        pitch_axis = np.array([-radial[1], radial[0], 0.0]) / max(np.linalg.norm(radial), 1e-6)
        for angle in PITCH_CANDIDATES:
            pose = sapien.Pose(goal, qmult(axangle2quat(pitch_axis, angle), grasp.q))
            if ik.reachable(pose):
                return pose
        raise IKError(f"the goal {np.round(goal, 3).tolist()} is out of reach at every tried pitch")

    @staticmethod
    def _closing_direction(base, tcp_pose: sapien.Pose) -> np.ndarray:
        """The horizontal cube axis (of +-x, +-y) closest to the gripper's current closing direction."""
        current = tcp_pose.to_transformation_matrix()[:3, 1]
        cube_axes = base.obj.pose.to_transformation_matrix()[:3, :2].T
        candidates = np.concatenate([cube_axes, -cube_axes])
        best = candidates[np.argmax(candidates @ current)].astype(np.float64)
        best[2] = 0.0
        return best / np.linalg.norm(best)

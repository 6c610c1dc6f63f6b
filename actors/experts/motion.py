"""Motion primitives shared by the scripted experts: end-effector poses to absolute joint targets.

The experts plan in Cartesian space (where the tasks are easy to describe) and act in ``pd_joint_pos``,
the control mode of the official demos, so every action is an absolute arm joint target found with the
robot's own pinocchio model. Targets move by small Cartesian steps: the converter later turns each target
into a ``pd_joint_delta_pos`` action relative to the lagging measured joints, and a step that needs more
than the delta controller's 0.1 rad would be clipped and split.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import sapien.core as sapien
from transforms3d.quaternions import axangle2quat, qinverse, qmult, quat2axangle

# At 20 Hz the PD joints lag their target by about twice the per-step motion, so a delta action is about
# 3x the step; 0.025 rad keeps converted pd_joint_delta_pos actions inside the 0.1 rad limit, unclipped.
MAX_JOINT_STEP = 0.025
GRIPPER_OPEN, GRIPPER_CLOSED = 1.0, -1.0  # normalised pd_joint_pos gripper targets


class ExpertGaveUp(RuntimeError):
    """The expert cannot finish this episode; the message says why (the episode ends as a failure)."""


class IKError(ExpertGaveUp):
    """No joint configuration reaches the asked end-effector pose (the expert gives the episode up)."""


class ArmIK:
    """Inverse kinematics of one link of the agent's arm, in world coordinates.

    ``solve`` starts from the previous solution, so a sequence of nearby poses gives a smooth, unwrapped
    joint path instead of jumping between IK branches.
    """

    def __init__(self, env, link_name: str):
        agent = env.unwrapped.agent
        self.robot = agent.robot
        self.model = self.robot.create_pinocchio_model()
        link_names = [link.name for link in self.robot.get_links()]
        self.link = self.robot.get_links()[link_names.index(link_name)]
        self.link_index = link_names.index(link_name)
        self.arm_joints = np.asarray(agent.controller.controllers["arm"].joint_indices)
        self.mask = np.zeros(self.robot.dof, dtype=np.int32)
        self.mask[self.arm_joints] = 1
        self.full_qpos = self.robot.get_qpos().astype(np.float64)
        self.command = self.arm_qpos
        self.arm_limits = self.robot.get_qlimits()[self.arm_joints]

    @property
    def arm_qpos(self) -> np.ndarray:
        """The arm part of the last solution (the current joints before the first solve)."""
        return self.full_qpos[self.arm_joints].copy()

    def within_limits(self) -> bool:
        """Whether the last solution respects the arm's joint limits (pinocchio's IK ignores them, and
        the simulator would stop a joint at its limit short of the target)."""
        qpos = self.arm_qpos
        return bool(np.all((qpos >= self.arm_limits[:, 0]) & (qpos <= self.arm_limits[:, 1])))

    def link_pose(self) -> sapien.Pose:
        """The link's current world pose in the simulator."""
        return self.link.pose

    def solve(self, world_pose: sapien.Pose, max_joint_step: float = 0.3) -> np.ndarray:
        """Arm joint targets that put the link at ``world_pose``; IKError when unreachable or a jump."""
        target = self.robot.pose.inv() * world_pose
        qpos, converged, _ = self.model.compute_inverse_kinematics(
            self.link_index, target, initial_qpos=self.full_qpos, active_qmask=self.mask, max_iterations=200
        )
        if not converged:
            raise IKError(f"no IK solution for {self.link.name} at {world_pose}")
        jump = np.abs(qpos[self.arm_joints] - self.full_qpos[self.arm_joints]).max()
        if jump > max_joint_step:
            raise IKError(f"IK for {self.link.name} jumps {jump:.2f} rad between neighbouring poses")
        self.full_qpos = np.asarray(qpos, dtype=np.float64)
        return self.arm_qpos

    def reachable(self, world_pose: sapien.Pose) -> bool:
        """Whether IK converges for ``world_pose`` (from the last solution), without committing to it."""
        target = self.robot.pose.inv() * world_pose
        _, converged, _ = self.model.compute_inverse_kinematics(
            self.link_index, target, initial_qpos=self.full_qpos, active_qmask=self.mask, max_iterations=1000
        )
        return bool(converged)

    def ramp(self, arm_target: np.ndarray, max_step: float = MAX_JOINT_STEP) -> Iterator[np.ndarray]:
        """Joint targets from the last command to ``arm_target``, no joint moving more than max_step."""
        distance = float(np.abs(arm_target - self.command).max())
        n_steps = max(1, int(np.ceil(distance / max_step - 1e-9)))
        start = self.command
        for i in range(1, n_steps + 1):
            self.command = start + (arm_target - start) * (i / n_steps)
            yield self.command.copy()

    def follow(self, poses: Iterator[sapien.Pose], max_step: float = MAX_JOINT_STEP) -> Iterator[np.ndarray]:
        """Arm joint targets along a sequence of nearby world poses of the link."""
        for pose in poses:
            yield from self.ramp(self.solve(pose), max_step)


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """The 3x3 rotation matrix of a (w, x, y, z) quaternion, as SAPIEN computes it."""
    return sapien.Pose([0, 0, 0], q).to_transformation_matrix()[:3, :3]


def turned_about(pose: sapien.Pose, pivot: np.ndarray, axis: np.ndarray, angle: float) -> sapien.Pose:
    """``pose`` turned by ``angle`` about the world ``axis`` through the point ``pivot``: the experts tip
    buckets about their lip, which stays put."""
    turn = axangle2quat(axis, angle)
    return sapien.Pose(pivot + rotation_matrix(turn) @ (pose.p - pivot), qmult(turn, pose.q))


def turns_about(pose: sapien.Pose, pivot: np.ndarray, axis: np.ndarray, angle: float,
                step: float) -> Iterator[sapien.Pose]:
    """Poses turning ``pose`` by ``angle`` about ``axis`` through ``pivot``, at most ``step`` apart."""
    n_steps = max(1, int(np.ceil(abs(angle) / step)))
    for i in range(1, n_steps + 1):
        yield turned_about(pose, pivot, axis, angle * i / n_steps)


def rotation_angle(a: sapien.Pose, b: sapien.Pose) -> float:
    """Angle in rad of the rotation between two poses' orientations."""
    _, angle = quat2axangle(qmult(qinverse(a.q), b.q))
    return float(abs((angle + np.pi) % (2 * np.pi) - np.pi))


def interpolate(
    start: sapien.Pose, goal: sapien.Pose, max_distance: float, max_angle: float = 0.05
) -> Iterator[sapien.Pose]:
    """Poses from ``start`` (excluded) to ``goal`` (included) moving at most the given amounts per step."""
    distance = float(np.linalg.norm(goal.p - start.p))
    n_steps = max(1, int(np.ceil(max(distance / max_distance, rotation_angle(start, goal) / max_angle))))
    for i in range(1, n_steps + 1):
        fraction = i / n_steps
        yield sapien.Pose(start.p + fraction * (goal.p - start.p), slerp(start.q, goal.q, fraction))


def slerp(q0: np.ndarray, q1: np.ndarray, fraction: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (shortest way round)."""
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    dot = float(q0 @ q1)
    if dot < 0:
        q1, dot = -q1, -dot
    if dot > 0.9995:
        q = q0 + fraction * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - fraction) * theta) * q0 + np.sin(fraction * theta) * q1) / np.sin(theta)

"""Scripted expert for Excavate-v0: dig at the floor, curl, lift, tip any surplus back, hold still.

Success needs between ``target_num - 100`` and ``target_num + 150`` particles above 0.2 m (the episode's
target, 250-1,150), fewer than 20 particles outside the 24 cm box and 99 % of the particle velocities
below 5 cm/s, within 250 steps. The bucket is a V-shaped trough, open at both ends, whose mouth faces
the robot (-x) at reset; its lip is the mouth's far edge. About 800 particles fill the V level. So
the expert
1. turns the mouth square onto -x, tilts it ``dig_tilt`` down, lowers the lip to just above the floor
   at the box's far side, in the lane with the most clay ahead, and drags it towards the robot until the
   bucket holds ``fill_surplus`` more particles than the target (some fall off as it comes up) or it has
   gone ``drag``: the clay pours into the V. A bucket filled far past the target cannot be emptied in
   time (the cohesive clay holds until the mouth tips steeply), and a full drag pushes the heap in
   front of the bucket over the near wall, where it counts as spilled;
2. curls the bucket about its flange until the mouth faces almost straight up (the lip sweeps on
   through the clay), comes up out of the clay slowly and carries the lip 0.26 m over the box;
3. reads the particle count above 0.2 m (privileged state): gives the episode up when it is too few
   for success, and while it is above ``target + aim`` tips the mouth back towards -x a little at a
   time, so that the surplus falls back into the box;
4. turns level again; the episode loop holds the last target until the clay is still.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import sapien.core as sapien
from transforms3d.quaternions import axangle2quat, qmult

from actors.experts.motion import (
    ArmIK,
    ExpertGaveUp,
    interpolate,
    rotation_angle,
    rotation_matrix,
    turned_about,
    turns_about,
)

LIP_IN_BUCKET_FRAME = np.array([0.0, 0.02, 0.08])  # the far edge of the bucket's opening
TURN_AXIS = np.array([0.0, 1.0, 0.0])  # +angle turns the mouth from -x towards +z
VERTICAL = np.array([0.0, 0.0, 1.0])
BOX_INNER_HALF_WIDTH = 0.08  # the walls' inner faces
LIFT_HEIGHT = 0.2  # Excavate-v0's target_height
BOX_HALF_WIDTH = 0.12  # the success check counts particles outside it as spilled
STILL_SPEED = 0.05  # m/s per velocity component


@dataclass
class ExcavateExpert:
    """Scoops Excavate-v0's target amount of clay; distances in m, angles in rad."""

    task: str = "Excavate-v0"
    dig_tilt: float = 0.3  # turn of the opening downwards before digging
    drag: float = 0.05  # at most; capped where the bucket would reach the near wall
    fill_surplus: float = 75.0  # the drag stops once the bucket holds this many more than the target
    max_lane_offset: float = 0.03  # the drag's lane: the y (within +-this) with the most clay ahead
    dig_height: float = 0.008  # the lip's height while dragging: just above the box's floor
    wall_margin: float = 0.01
    curl: float = 1.3  # turn about the flange after the drag, opening up
    clear_height: float = 0.04  # straight up out of the clay before carrying sideways
    clear_step: float = 0.004
    lip_lift_height: float = 0.26
    lip_carry_x: float = -0.03  # the lip's x over the box: over the centre some wrists are out of reach
    move_step: float = 0.01
    dig_step: float = 0.006
    turn_step: float = 0.05
    pour_step: float = 0.02
    max_pour: float = 1.2
    aim: float = 25.0  # particles above the target the pour-back stops at (the window is -100..+150)

    def actions(self, env) -> Iterator[np.ndarray]:
        ik = ArmIK(env, "bucket")
        pose = yield from self.scoop(env, ik, ik.link_pose())
        pose = yield from self.lift(ik, pose)
        yield from self.pour_back(env, ik, pose)

    def describe_check(self, env) -> str:
        """Excavate-v0's success check, part by part, for the outcome of an episode that ran out of time."""
        base = env.unwrapped
        state = base.get_mpm_state()
        inside = (np.abs(state["x"][:, 0]) < BOX_HALF_WIDTH) & (np.abs(state["x"][:, 1]) < BOX_HALF_WIDTH)
        still = float((np.abs(state["v"]) < STILL_SPEED).mean())
        return (f"lifted {_lifted(base)} (success needs {base.target_num - 99}-{base.target_num + 149}), "
                f"{int((~inside).sum())} spilled (fewer than 20), {100 * still:.1f} % of the velocities "
                f"still (more than 99 %)")

    def scoop(self, env, ik: ArmIK, start: sapien.Pose) -> Iterator[np.ndarray]:
        """Steps 1 and 2 up to the curl; returns the commanded pose at its end."""
        q_dig = qmult(axangle2quat(TURN_AXIS, -self.dig_tilt), _mouth_towards_the_robot(start.q))
        corners = _mesh_offsets_from_lip(env.unwrapped, q_dig)
        start_x = BOX_INNER_HALF_WIDTH - self.wall_margin - corners[:, 0].max()
        end_x = max(start_x - self.drag, -BOX_INNER_HALF_WIDTH + self.wall_margin - corners[:, 0].min())
        particles = env.unwrapped.get_mpm_state()["x"]
        half_width = (corners[:, 1].max() - corners[:, 1].min()) / 2
        lane = _fullest_lane(particles, end_x, start_x, half_width, self.max_lane_offset)
        surface = _surface_height(particles, end_x, start_x, lane)
        above = _pose_with_lip_at(np.array([start_x, lane, surface + 0.01]), q_dig)
        dug = _pose_with_lip_at(np.array([start_x, lane, self.dig_height]), q_dig)
        dragged = _pose_with_lip_at(np.array([end_x, lane, self.dig_height]), q_dig)
        yield from ik.follow(interpolate(start, above, self.move_step))
        yield from ik.follow(interpolate(above, dug, self.dig_step))
        base, reached = env.unwrapped, dug
        for pose in interpolate(dug, dragged, self.dig_step):
            if len(base.particles_inside_bucket()) >= base.target_num + self.fill_surplus:
                break
            yield from ik.ramp(ik.solve(pose))
            reached = pose
        yield from ik.follow(turns_about(reached, reached.p, TURN_AXIS, self.curl, self.turn_step))
        return turned_about(reached, reached.p, TURN_AXIS, self.curl)

    def lift(self, ik: ArmIK, pose: sapien.Pose) -> Iterator[np.ndarray]:
        """Come up out of the clay, then carry the lip up over the box, orientation kept; slow at first:
        a fast start tears the clay above the mouth off the bucket."""
        clear = sapien.Pose(pose.p + np.array([0.0, 0.0, self.clear_height]), pose.q)
        lip = _lip(clear)
        carry = np.array([self.lip_carry_x, 0.0, self.lip_lift_height]) - lip
        over = sapien.Pose(clear.p + carry, clear.q)
        yield from ik.follow(interpolate(pose, clear, self.clear_step, self.turn_step))
        yield from ik.follow(interpolate(clear, over, self.move_step))
        return over

    def pour_back(self, env, ik: ArmIK, level: sapien.Pose) -> Iterator[np.ndarray]:
        """Steps 3 and 4: give up, or tip the surplus out while the count is above the aim, turn back."""
        base = env.unwrapped
        lifted, least = _lifted(base), base.target_num - 100
        if lifted <= least:
            raise ExpertGaveUp(f"lifted {lifted} particles, fewer than the {least} that success needs")
        limit = base.target_num + self.aim
        pose = level
        while _lifted(base) > limit and rotation_angle(level, pose) < self.max_pour:
            pose = turned_about(pose, _lip(pose), TURN_AXIS, -self.pour_step)
            yield from ik.ramp(ik.solve(pose))
        yield from ik.follow(interpolate(pose, level, 1.0, self.turn_step))


def _mouth_towards_the_robot(q: np.ndarray) -> np.ndarray:
    """``q`` turned about the vertical so that the mouth's heading is -x: the episode's random wrist
    angle turns it up to about 25 degrees off, and the drag and the curl assume it is square."""
    mouth = rotation_matrix(q)[:, 1]
    off_axis = (np.arctan2(mouth[1], mouth[0]) % (2 * np.pi)) - np.pi
    return qmult(axangle2quat(VERTICAL, -off_axis), q)


def _lifted(base) -> int:
    """The particles above the success check's height, wherever they are."""
    return int((base.get_mpm_state()["x"][:, 2] > LIFT_HEIGHT).sum())


def _lip(pose: sapien.Pose) -> np.ndarray:
    """The lip's world position for a bucket link pose."""
    return (pose.to_transformation_matrix() @ np.r_[LIP_IN_BUCKET_FRAME, 1.0])[:3]


def _pose_with_lip_at(lip: np.ndarray, q: np.ndarray) -> sapien.Pose:
    """The bucket link pose at orientation ``q`` whose lip is at ``lip``: the plan is made by the lip."""
    return sapien.Pose(lip - rotation_matrix(q) @ LIP_IN_BUCKET_FRAME, q)


def _mesh_offsets_from_lip(base, q: np.ndarray) -> np.ndarray:
    """The bucket mesh's vertices relative to its lip, in world axes, at orientation ``q``."""
    return (base.vertices_mat[:, :3] - LIP_IN_BUCKET_FRAME) @ rotation_matrix(q).T


def _surface_height(particles: np.ndarray, x_low: float, x_high: float, lane: float) -> float:
    """The 95th percentile of the clay's height in the strip the lip is dragged through."""
    x, y = particles[:, 0], particles[:, 1]
    strip = particles[(x >= x_low) & (x <= x_high) & (np.abs(y - lane) < 0.03)]
    return float(np.percentile(strip[:, 2], 95))


def _fullest_lane(particles: np.ndarray, x_low: float, x_high: float, half_width: float,
                  max_offset: float) -> float:
    """The y, within +-``max_offset`` (in 1 cm steps), of the drag lane ``half_width`` either side that
    holds the most clay between ``x_low`` and ``x_high``: the clay's height varies across the box, and
    the bucket gathers what is in front of it."""
    x, y = particles[:, 0], particles[:, 1]
    ahead = (x >= x_low) & (x <= x_high)
    lanes = np.linspace(-max_offset, max_offset, 2 * int(round(max_offset / 0.01)) + 1)
    counts = [int((ahead & (np.abs(y - lane) < half_width)).sum()) for lane in lanes]
    return float(lanes[int(np.argmax(counts))])

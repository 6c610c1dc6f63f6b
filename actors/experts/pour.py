"""Scripted expert for Pour-v0: grasp the bottle, tilt it over the beaker, stop at the line, set it upright.

Every episode starts with the open hand around the bottle, 4-6 cm above its base, approaching
horizontally. Success needs more than 100 particles in the beaker above the red line ``h1`` (1-2 cm) and
fewer than 10 above ``h1`` + 4 mm, fewer than 100 spilled onto the floor, the bottle within 30 degrees of
upright and every robot joint slower than 0.05 rad/s, within 350 steps. The liquid's viscosity and
density are drawn per episode.

The bottle is tilted only about the hand's approach axis. Tilted about the line between the fingertips
instead, it is held by nothing but the pads' torsional friction and turns in the grasp (0.23 rad on
seed 0 in the first version); about the approach axis the pads' normal forces hold it. So the pour
direction is along the fingers' closing line, and the expert
1. closes the gripper on the bottle and lifts it upright until its base clears the beaker's rim;
2. carries it beside the beaker, on the side where that direction points into it, tilting it on the way
   to ``carry_tilt`` (short of any flow), towards the pose whose mouth rim is above a point
   ``pour_inset`` inside the beaker's near wall;
3. tilts it further about that mouth rim, lowering it as the tilt lets the bottle's base clear the
   beaker. While the liquid flows it holds the tilt (a liquid pours until its surface falls to the lip,
   so a deeper tilt would pour more than asked); it stops once the particles in the beaker (privileged
   state), with the recent flow continued for ``flow_lag`` steps, reach the count that puts the surface
   ``level_aim`` above the line;
4. tilts it back upright about the same rim (drips still land in the beaker) and holds still while the
   liquid settles.
The count for a level is the beaker's particles per mm of level, the same for every episode: the liquid
keeps the lattice spacing its particles start on, whatever its density.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import sapien.core as sapien

from actors.experts.motion import GRIPPER_CLOSED, ArmIK, ExpertGaveUp, IKError, interpolate, turned_about

VERTICAL = np.array([0.0, 0.0, 1.0])
BOTTLE_MOUTH_HEIGHT = 0.1467  # the mouth's height in the bottle's frame (its base at 0)
BOTTLE_MOUTH_RADIUS = 0.0163  # the mouth rim's outer radius
BOTTLE_RADIUS = 0.03
BOTTLE_SHOULDER = 0.10  # where the body narrows towards the neck
BEAKER_RIM = 0.08  # the beaker's height; Pour-v0 counts particles below it as in the beaker
BEAKER_INNER_RADIUS = 0.035
BEAKER_COUNT_RADIUS = 0.04  # the success check's radius around the beaker's axis
# The liquid's particles start on a 2.5 mm lattice whatever its density, and keep that spacing: in the
# beaker the surface, read as the 10th-highest particle, sits at its inner floor (4.2 mm) plus 1 mm per
# 250: seeds 0 and 1 settled with 2,773 and 3,108 particles at 15.4 and 16.6 mm.
BEAKER_PARTICLES_PER_M = 250_000.0
BEAKER_EMPTY_LEVEL = 0.0042


@dataclass
class PourExpert:
    """Pours Pour-v0's liquid into the beaker up to its line; distances in m, angles in rad."""

    task: str = "Pour-v0"
    grasp_steps: int = 10
    clearance: float = 0.015  # the bottle's lowest point above the beaker's rim, carried and tilted
    pour_inset: float = 0.012  # how far inside the beaker's near wall the mouth rim pours from
    move_step: float = 0.01
    tilt_step: float = 0.02
    carry_tilt: float = 1.2  # the liquid reached the mouth at 1.8 rad on seed 0
    max_tilt: float = 2.0
    flow_window: int = 4  # steps over which the flow rate is measured
    flowing: float = 3.0  # particles per step into the beaker above which the tilt holds
    flow_lag: float = 10.0  # steps of the current flow still to come once the tilt back starts
    upright_step: float = 0.05
    # The check wants over 100 particles above h1 (the 100th-highest sits about 0.5 mm below the surface)
    # and under 10 above h1 + 4 mm: the surface between h1 + 0.5 mm and h1 + 4 mm.
    level_aim: float = 0.0023

    def actions(self, env) -> Iterator[np.ndarray]:
        base = env.unwrapped
        ik = ArmIK(env, "panda_hand_tcp")
        stop = self.stop_count(base)
        for _ in range(self.grasp_steps):
            yield np.r_[ik.command, GRIPPER_CLOSED]
        hand_in_bottle = base.source_container.pose.inv() * ik.link_pose()
        direction = self.pour_direction(base, ik, hand_in_bottle)
        beside = self.beside(base, direction)
        yield from self._move(ik, hand_in_bottle, self.carry_path(base, beside, direction))
        tilt = yield from self.pour(base, ik, hand_in_bottle, beside, direction, stop)
        yield from self._move(ik, hand_in_bottle, self.tilts(beside, direction, tilt, 0.0, self.upright_step))

    def stop_count(self, base) -> float:
        """Particles in the beaker that put its surface ``level_aim`` above the line ``h1``."""
        return (base.h1 + self.level_aim - BEAKER_EMPTY_LEVEL) * BEAKER_PARTICLES_PER_M

    def pour_direction(self, base, ik: ArmIK, hand_in_bottle: sapien.Pose) -> np.ndarray:
        """The horizontal pour direction along the fingers' closing line whose whole plan (carry and
        the deepest tilt) the arm reaches, the one pointing more towards the beaker first."""
        closing = (ik.link_pose().to_transformation_matrix()[:3, 1]) * np.array([1.0, 1.0, 0.0])
        closing /= np.linalg.norm(closing)
        towards = _towards_the_beaker(base)
        candidates = sorted((closing, -closing), key=lambda d: -float(d @ towards))
        for direction in candidates:
            if self._reaches(base, ik, hand_in_bottle, direction):
                return direction
        raise ExpertGaveUp("the arm reaches the full tilt in neither pour direction")

    def beside(self, base, direction: np.ndarray) -> sapien.Pose:
        """The upright bottle beside the beaker with its mouth's rim on the ``direction`` side above a point
        ``pour_inset`` inside the beaker's near wall, its base clear of the rim: the pose it tilts from.
        Read while the bottle still stands upright (its orientation is the bottle's own)."""
        start = base.source_container.pose
        rim = _beaker_point(base, direction, self.pour_inset)
        return _clearing_the_rim(sapien.Pose([*(rim - direction * BOTTLE_MOUTH_RADIUS)[:2], 0.0], start.q),
                                 self.clearance)

    def carry_path(self, base, beside: sapien.Pose, direction: np.ndarray) -> Iterator[sapien.Pose]:
        """Bottle poses: lifted upright clear of the rim, then carried to ``beside`` the beaker while it
        tilts to ``carry_tilt`` (short of where the liquid reaches the mouth), its lowest point kept clear."""
        start = base.source_container.pose
        lifted = _clearing_the_rim(start, self.clearance)
        yield from interpolate(start, lifted, self.move_step)
        carried = self.tilted(beside, direction, self.carry_tilt)
        for pose in interpolate(lifted, carried, self.move_step, self.tilt_step):
            yield _clearing_the_rim(pose, self.clearance)

    def tilted(self, beside: sapien.Pose, direction: np.ndarray, tilt: float) -> sapien.Pose:
        """The upright bottle ``beside`` tilted by ``tilt`` towards ``direction`` about its mouth's rim on
        that side, its lowest point kept ``clearance`` above the beaker's rim."""
        rim = beside.p + VERTICAL * BOTTLE_MOUTH_HEIGHT + direction * BOTTLE_MOUTH_RADIUS
        turned = turned_about(beside, rim, np.cross(VERTICAL, direction), tilt)
        return _clearing_the_rim(turned, self.clearance)

    def tilts(self, beside: sapien.Pose, direction: np.ndarray, start: float, end: float,
              step: float) -> Iterator[sapien.Pose]:
        """Poses tilting from ``start`` to ``end`` about the mouth's rim, at most ``step`` apart."""
        n_steps = max(1, int(np.ceil(abs(end - start) / step)))
        for i in range(1, n_steps + 1):
            yield self.tilted(beside, direction, start + (end - start) * i / n_steps)

    def pour(self, base, ik: ArmIK, hand_in_bottle: sapien.Pose, beside: sapien.Pose,
             direction: np.ndarray, stop: float) -> Iterator[np.ndarray]:
        """Step 3: from ``carry_tilt``, tilt further only while nothing flows, until the beaker holds
        ``stop`` particles with the current flow's remainder; returns the tilt reached."""
        tilt, counts = self.carry_tilt, [_in_beaker(base)]
        while True:
            recent = counts[-1 - self.flow_window:]
            rate = (recent[-1] - recent[0]) / max(1, len(recent) - 1)
            if counts[-1] + max(rate, 0.0) * self.flow_lag >= stop:
                return tilt
            if rate > self.flowing or tilt >= self.max_tilt:
                yield np.r_[ik.command, GRIPPER_CLOSED]
            else:
                tilt = min(tilt + self.tilt_step, self.max_tilt)
                for target in ik.ramp(ik.solve(self.tilted(beside, direction, tilt) * hand_in_bottle)):
                    yield np.r_[target, GRIPPER_CLOSED]
            counts.append(_in_beaker(base))

    def describe_check(self, env) -> str:
        base = env.unwrapped
        above_h1, above_h2 = base.in_beaker_num()
        spilled = int((base.get_mpm_state()["x"][:, 2] < 0.001).sum())
        upright = float(base.source_container.pose.to_transformation_matrix()[2, 2])
        speed = float(np.abs(base.agent.robot.get_qvel()).max())
        return (f"{_in_beaker(base)} in the beaker (aim {self.stop_count(base):.0f}), "
                f"{above_h1} above the line (more than 100), {above_h2} above line + 4 mm (fewer than 10), "
                f"{spilled} spilled (fewer than 100), bottle axis z {upright:.2f} (at least 0.87), "
                f"fastest joint {speed:.3f} rad/s (below 0.05)")

    def _move(self, ik: ArmIK, hand_in_bottle: sapien.Pose,
              poses: Iterator[sapien.Pose]) -> Iterator[np.ndarray]:
        """Joint targets carrying the held bottle through ``poses``; returns the last pose."""
        pose = None
        for pose in poses:
            for target in ik.ramp(ik.solve(pose * hand_in_bottle)):
                yield np.r_[target, GRIPPER_CLOSED]
        return pose

    def _reaches(self, base, ik: ArmIK, hand_in_bottle: sapien.Pose, direction: np.ndarray) -> bool:
        """Whether IK follows the carry and the tilt to ``max_tilt`` in ``direction`` within the joint
        limits (nothing is moved)."""
        probe = copy.copy(ik)
        beside = self.beside(base, direction)
        deepest = self.tilts(beside, direction, self.carry_tilt, self.max_tilt, self.tilt_step)
        try:
            for pose in itertools.chain(self.carry_path(base, beside, direction), deepest):
                probe.solve(pose * hand_in_bottle)
                if not probe.within_limits():
                    return False
        except IKError:
            return False
        return True


def _towards_the_beaker(base) -> np.ndarray:
    """The horizontal unit vector from the bottle's axis to the beaker's."""
    offset = (base.target_beaker.pose.p - base.source_container.pose.p) * np.array([1.0, 1.0, 0.0])
    return offset / np.linalg.norm(offset)


def _beaker_point(base, direction: np.ndarray, inset: float) -> np.ndarray:
    """The point ``inset`` inside the beaker's inner wall on the side facing ``-direction``, at rim height."""
    centre = base.target_beaker.pose.p
    point = centre - direction * (BEAKER_INNER_RADIUS - inset)
    return np.array([point[0], point[1], BEAKER_RIM])


def _clearing_the_rim(bottle: sapien.Pose, clearance: float) -> sapien.Pose:
    """``bottle`` moved up or down until its lowest point is ``clearance`` above the beaker's rim: a tilted
    bottle can come lower, so the liquid falls less far."""
    return sapien.Pose(bottle.p + VERTICAL * (BEAKER_RIM + clearance - _lowest(bottle)), bottle.q)


def _lowest(bottle: sapien.Pose) -> float:
    """The height of the bottle's lowest point at this pose (its outline: base, shoulder, mouth)."""
    angles = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    outline = np.concatenate([ring * BOTTLE_RADIUS, ring * BOTTLE_RADIUS + [0, 0, BOTTLE_SHOULDER],
                              ring * BOTTLE_MOUTH_RADIUS + [0, 0, BOTTLE_MOUTH_HEIGHT]])
    return float((outline @ bottle.to_transformation_matrix()[:3, :3].T + bottle.p)[:, 2].min())


def _in_beaker(base) -> int:
    """The particles the success check counts as in the beaker: inside its radius, below its rim."""
    x = base.get_mpm_state()["x"]
    centre = base.target_beaker.pose.p
    inside = np.linalg.norm(x[:, :2] - centre[:2], axis=1) < BEAKER_COUNT_RADIUS
    return int((inside & (x[:, 2] < BEAKER_RIM)).sum())

"""Scripted expert for Fill-v0: carry the clay in the bucket over the beaker and tip it in.

The bucket's opening is the 45-degree face of its mesh; when the bucket tips about the world y axis
(opening towards the robot) the clay leaves over the far end of that face, the lip. So the expert
1. moves the bucket, orientation unchanged, until the lip is ``lip_height`` above the beaker's rim,
   centred on the beaker,
2. tips the bucket about the horizontal world y axis through the lip, which stays put, so the clay
   drops from just above the middle of the beaker,
3. holds still while the clay settles (success also needs 99 % of the particle velocities below 5 cm/s).
Every pose becomes joint targets through the arm's IK, rate-limited (see ``motion``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import sapien.core as sapien

from actors.experts.motion import ArmIK, interpolate, turns_about

LIP_IN_BUCKET_FRAME = np.array([0.0, 0.019, 0.076])  # far end of the bucket mesh's slanted opening
TIP_AXIS = np.array([0.0, 1.0, 0.0])


@dataclass
class FillExpert:
    """Pours Fill-v0's clay into the beaker; the tunables are distances in m and angles in rad."""

    task: str = "Fill-v0"
    lip_height: float = 0.02
    carry_step: float = 0.008
    tip_angle: float = 1.7
    tip_step: float = 0.04

    def actions(self, env) -> Iterator[np.ndarray]:
        base = env.unwrapped
        ik = ArmIK(env, "bucket")
        start = ik.link_pose()
        lip = (start.to_transformation_matrix() @ np.r_[LIP_IN_BUCKET_FRAME, 1.0])[:3]
        pivot = np.array([base.beaker_x, base.beaker_y, base._target_height + self.lip_height])
        above = sapien.Pose(start.p + pivot - lip, start.q)
        yield from ik.follow(interpolate(start, above, self.carry_step))
        for pose in turns_about(above, pivot, TIP_AXIS, -self.tip_angle, self.tip_step):
            yield from ik.ramp(ik.solve(pose))

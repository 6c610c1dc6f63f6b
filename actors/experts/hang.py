"""Scripted expert for Hang-v0: drag the held rope over the rod, lay it down past the rod, let go.

Every episode starts with the rope already grasped at about 30 % of its length. Success needs the two
ends on opposite sides of the rod (along the rod's horizontal normal), the rope's top less than 5 cm
above the rod, both ends below it and off the table, open fingers and a still rope. The rope is plastic:
it keeps the bends it is given. Lifted, its long end (30-100 %) hangs straight down while the short end
(0-30 %) keeps pointing sideways, about 5 cm out. So the expert
1. lifts the held point ``clearance`` above the rod while turning the hand so that the short end points
   along the rod (then it stays on the held point's side of it);
2. carries the held point over the rod to ``far_offset`` past it: the hanging long end catches on the
   rod and is dragged over it, while the short end passes above;
3. lowers the held point on the far side and opens the gripper, and the rope settles on the rod, long
   end on the near side, short end on the far side;
4. once the rope has let go of the fingers, moves the open hand ``finger_clearance`` straight away from
   the rod. The finger on the rod's side opens into the rope that rises from the held point over the
   rod, and it stops short of the 7 cm between the fingers that success needs (6.8-7.0 cm measured);
   moved away, the fingers open fully (8 cm). Lifting the hand instead (tried) drags the sticky rope
   and makes the far side fall and swing under the rod, across the sign that success reads.
The rod's pose and the rope's particles are privileged state; the demos record only actions and states.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import sapien.core as sapien
from transforms3d.quaternions import axangle2quat, qmult

from actors.experts.motion import GRIPPER_CLOSED, GRIPPER_OPEN, ArmIK, interpolate

VERTICAL = np.array([0.0, 0.0, 1.0])


@dataclass
class HangExpert:
    """Hangs Hang-v0's rope over the rod; distances in m."""

    task: str = "Hang-v0"
    clearance: float = 0.09  # TCP height above the rod while carrying: the long end catches, the short clears
    far_offset: float = 0.06  # how far past the rod (along its normal) the held point is carried
    # TCP height relative to the rod's centre where the rope is let go: low enough that the opening
    # fingers pass under the rod instead of butting against it.
    release_height: float = -0.075
    move_step: float = 0.008
    lower_step: float = 0.006
    release_wait: int = 10  # steps the opened hand stays put while the rope settles off the fingers
    finger_clearance: float = 0.02
    clear_step: float = 0.002

    def actions(self, env) -> Iterator[np.ndarray]:
        base = env.unwrapped
        ik = ArmIK(env, "panda_hand_tcp")
        start = ik.link_pose()
        rod = base.rod.pose
        normal = rod.to_transformation_matrix()[:3, 1].astype(np.float64)
        # Turn the rope's axis from the long end's direction onto the rod's axis: either quarter turn past
        # the normal will do, so the shorter one (at most 90 degrees, far from the wrist's limits).
        to_normal = _signed_angle(self._long_end_direction(base), normal[:2])
        turn = axangle2quat(VERTICAL, min(to_normal + np.pi / 2, to_normal - np.pi / 2, key=abs))
        q = qmult(turn, start.q)
        lifted = sapien.Pose([start.p[0], start.p[1], rod.p[2] + self.clearance], q)
        past = rod.p + self.far_offset * normal
        carried = sapien.Pose([past[0], past[1], lifted.p[2]], q)
        laid = sapien.Pose([past[0], past[1], rod.p[2] + self.release_height], q)
        for path, step in (((start, lifted), self.move_step), ((lifted, carried), self.move_step),
                           ((carried, laid), self.lower_step)):
            for target in ik.follow(interpolate(*path, step)):
                yield np.r_[target, GRIPPER_CLOSED]
        for _ in range(self.release_wait):
            yield np.r_[ik.command, GRIPPER_OPEN]
        cleared = sapien.Pose(laid.p + self.finger_clearance * normal, q)
        for target in ik.follow(interpolate(laid, cleared, self.clear_step)):
            yield np.r_[target, GRIPPER_OPEN]

    @staticmethod
    def _long_end_direction(base) -> np.ndarray:
        """Unit xy direction from the held point (30 % of the rope) to the far end (90 %)."""
        particles = base.get_mpm_state()["x"]
        held, far = particles[base.selected_indices[1]], particles[base.selected_indices[4]]
        direction = (far - held)[:2].astype(np.float64)
        return direction / np.linalg.norm(direction)


def _signed_angle(a: np.ndarray, b: np.ndarray) -> float:
    """The rotation about +z in rad that turns the xy vector ``a`` onto ``b``."""
    return float(np.arctan2(a[0] * b[1] - a[1] * b[0], a @ b))

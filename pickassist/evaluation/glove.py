"""How close the robot came to the person's hand, measured in the world's truth.

The world draws the person's hand as a glove (palm, fingers, thumb: boxes,
:data:`~pickassist.world_core.scene.GLOVE_BOXES`) at the ``sim/truth`` hand position, and
simulates nothing of it: a gripper that goes into it shows in no check and no camera.  This
module poses the executor's arm model at each ``robot/state`` (joints and gripper opening)
and the glove at the hand of the latest ``sim/truth`` before it, and measures the least
distance between them (pybullet ``getClosestPoints``; negative: inside).  What the gripper
holds is not measured: a hand-over ends with the object in the hand.

Measured so on the 40 runs of a live series (bc63e09), the fingers went 9-40 mm into the
glove in every hand-over and every fetch, for 0.2-2.7 s; the arm's other links kept 13 cm
or more from it.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from pickassist.robot.arm import UR5eArm
from pickassist.world_core.scene import GLOVE_BOXES, HAND_YAW

__all__ = ["GloveClearance", "robot_to_glove"]

LOOK_M = 0.3
"""Distances beyond this are not measured (reported as this)."""


@dataclass(frozen=True)
class GloveClearance:
    """The robot's least distance to the glove over a run, and how long it was inside."""

    least_m: float
    link: str | None
    """The robot link at the least distance (None if nothing came within ``LOOK_M``)."""
    at_ns: int | None
    inside_s: float
    """Time (s) with some link inside the glove (between consecutive states)."""

    def as_dict(self) -> dict:
        return {"least_m": self.least_m, "link": self.link, "at_ns": self.at_ns, "inside_s": self.inside_s}


class _Glove:
    """The glove's boxes as collision bodies in the arm's client."""

    def __init__(self, cid: int):
        self.cid = cid
        self.yaw = np.array(pb.getQuaternionFromEuler((0.0, 0.0, HAND_YAW)))
        rot = np.array(pb.getMatrixFromQuaternion(self.yaw)).reshape(3, 3)
        self.parts = []
        for _, half, at, yaw in GLOVE_BOXES:
            shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half), physicsClientId=cid)
            body = pb.createMultiBody(0.0, shape, -1, [0.0, 0.0, -10.0], physicsClientId=cid)
            orn = pb.multiplyTransforms([0, 0, 0], self.yaw.tolist(), [0, 0, 0],
                                        pb.getQuaternionFromEuler((0.0, 0.0, yaw)))[1]
            # one body per box: a multi-link body's links keep stale bounds when its base is
            # reset, and getClosestPoints then misses them
            self.parts.append((body, rot @ np.asarray(at, float), orn))

    def place(self, hand) -> None:
        hand = np.asarray(hand, float)
        for body, offset, orn in self.parts:
            pb.resetBasePositionAndOrientation(body, (hand + offset).tolist(), orn, physicsClientId=self.cid)


def robot_to_glove(states: list[dict], truths: list[dict], arm: UR5eArm | None = None) -> GloveClearance | None:
    """The robot's :class:`GloveClearance` over ``robot/state`` messages ``states`` and
    ``sim/truth`` messages ``truths`` (each in stamp order); None if either is empty or no
    truth has a hand."""
    hands = [(int(t["stamp_ns"]), t["hand"]) for t in truths if t.get("hand") is not None]
    if not states or not hands:
        return None
    own = arm is None
    arm = UR5eArm() if own else arm
    try:
        glove = _Glove(arm.cid)
        stamps = [h[0] for h in hands]
        names = arm._link_names
        least, link, at, inside = LOOK_M, None, None, 0.0
        prev_ns, prev_in = None, False
        for s in states:
            stamp = int(s["stamp_ns"])
            i = bisect.bisect_right(stamps, stamp) - 1
            if i < 0:
                continue
            arm.set_joints(s["joints"]["positions"][:6])
            gripper = s.get("gripper") or {}
            if gripper.get("width") is not None:
                arm.set_gripper(float(gripper["width"]))
            glove.place(hands[i][1])
            d, n = LOOK_M, None
            for body, _, _ in glove.parts:
                for p in pb.getClosestPoints(arm.body, body, LOOK_M, physicsClientId=arm.cid):
                    if p[8] < d:
                        d, n = float(p[8]), names.get(p[3])
            if d < least:
                least, link, at = d, n, stamp
            if prev_ns is not None and prev_in:
                inside += (stamp - prev_ns) * 1e-9
            prev_ns, prev_in = stamp, d < 0.0
        return GloveClearance(least, link, at, inside)
    finally:
        if own:
            arm.close()

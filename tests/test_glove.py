"""The robot against the person's glove, as the world draws it (pickassist.evaluation.glove)."""

import numpy as np
import pybullet as pb
import pytest

from pickassist.evaluation.glove import LOOK_M, robot_to_glove
from pickassist.robot import down_quat
from pickassist.world_core.scene import GLOVE_BOXES, HAND_YAW, WorldScene

T0 = 1_000_000_000_000
HAND = np.array([0.30, 0.02, 0.98])


def _state(arm, tcp, width, t):
    r = arm.ik(np.asarray(tcp, float), down_quat(), seed=arm.q)
    assert r.ok
    return {"stamp_ns": int(t), "joints": {"positions": [float(v) for v in r.q]}, "gripper": {"width": width}}


def test_the_measured_glove_is_the_one_the_world_draws():
    """Each of GLOVE_BOXES is a visual shape of the world's hand, where the module puts it."""
    w = WorldScene()
    try:
        w.set_hand(HAND)
        shapes = pb.getVisualShapeData(w.hand_body, physicsClientId=w.cid)
        assert len(shapes) == len(GLOVE_BOXES)
        yaw = np.array(pb.getQuaternionFromEuler((0.0, 0.0, HAND_YAW)))
        rot = np.array(pb.getMatrixFromQuaternion(yaw)).reshape(3, 3)
        for (_, half, at, _), shape in zip(GLOVE_BOXES, sorted(shapes, key=lambda s: s[1])):
            assert np.allclose(np.asarray(shape[3]) / 2.0, half)
            link = shape[1]
            pos = (w.hand_position if link == -1 else
                   np.array(pb.getLinkState(w.hand_body, link, computeForwardKinematics=True,
                                            physicsClientId=w.cid)[4]))
            assert np.allclose(pos, HAND + rot @ np.asarray(at), atol=1e-9)
    finally:
        w.close()


def test_fingers_at_the_palm_are_inside_the_glove_and_over_it_clear(arm):
    """The TCP at the palm's centre puts the pads in the glove; 5.5 cm over it (the
    hand-over's point) they keep 1.9 cm over the 3 cm palm; far off, nothing is measured."""
    truths = [{"stamp_ns": T0, "hand": HAND.tolist()}]
    at_palm = robot_to_glove([_state(arm, HAND, 0.03, T0 + 1)], truths, arm=arm)
    assert at_palm.least_m < -0.01 and at_palm.link.startswith("gripper")
    over = robot_to_glove([_state(arm, HAND + [0, 0, 0.055], 0.03, T0 + 1)], truths, arm=arm)
    assert over.least_m == pytest.approx(0.019, abs=0.002) and over.inside_s == 0.0
    far = robot_to_glove([_state(arm, HAND, 0.085, T0 + 1)], [{"stamp_ns": T0, "hand": (HAND - [0, 0, 0.5]).tolist()}],
                         arm=arm)
    assert far.least_m == LOOK_M and far.link is None


def test_time_inside_counts_between_states_and_each_state_takes_the_hand_before_it(arm):
    """Inside for the two 10 ms steps from the first state at the palm; a state is posed
    against the latest hand up to its stamp (the hand moved away at +25 ms)."""
    truths = [{"stamp_ns": T0, "hand": HAND.tolist()},
              {"stamp_ns": T0 + 25_000_000, "hand": (HAND + [0.0, 0.0, -0.3]).tolist()}]
    states = [_state(arm, HAND, 0.03, T0 + k * 10_000_000) for k in range(5)]
    g = robot_to_glove(states, truths, arm=arm)
    assert g.inside_s == pytest.approx(0.03, abs=1e-9)  # states at 0, 10, 20 ms inside: to 30 ms
    assert g.at_ns < T0 + 25_000_000
    assert robot_to_glove([], truths, arm=arm) is None
    assert robot_to_glove(states, [{"stamp_ns": T0, "hand": None}], arm=arm) is None

"""The self-collision check's pair list (an allowed-collision matrix) and its distance query."""

import numpy as np
import pybullet as pb
import pytest

from pickassist.robot import self_collision
from pickassist.robot.self_collision import ALWAYS, NEVER, classify_pairs


@pytest.mark.slow
def test_the_pairs_not_checked_are_those_sampling_the_joint_range_finds_apart(arm):
    """Sampling the joint range and the stroke again (seed 0, ~20 s) finds the pairs of
    :data:`NEVER` apart, at their least distances, none always in contact, and every other
    pair in contact somewhere."""
    classes = classify_pairs(arm)
    never = {p: d for p, (c, d, _) in classes.items() if c == "never"}
    assert set(never) == set(NEVER)
    assert all(abs(never[p] - NEVER[p]) < 5e-4 for p in NEVER), never
    assert not {p for p, (c, _, _) in classes.items() if c == "always"} and not ALWAYS
    assert all(f > 0.0 for c, _, f in classes.values() if c == "checked")


def test_adjacent_rigid_and_finger_pairs_are_not_checked(arm):
    pairs = set(arm.self_collision_pairs())
    assert len(pairs) == 57
    fingers = [n for n in arm.link_index if n.startswith("gripper_")]
    assert not {p for p in pairs if p[0] in fingers and p[1] in fingers}
    assert not {p for p in pairs if "wrist_3_link" in p and (set(p) & set(fingers))}
    for adjacent in [("base_link_inertia", "shoulder_link"), ("upper_arm_link", "forearm_link"),
                     ("wrist_2_link", "wrist_3_link")]:
        assert adjacent not in pairs
    assert not pairs & set(NEVER)
    assert ("upper_arm_link", "gripper_left_inner_knuckle") in pairs


def test_a_pair_moves_no_more_than_the_arm_reach_bound(arm):
    """Each pair's bound per joint is at most the joint's reach over the arm (so the sweep's
    bound covers the pairs' relative motion), and zero for joints that move both links."""
    s = arm._self_setup()
    reach = arm.joint_reach()
    assert np.all(s["rho"] <= reach + 1e-3)
    k = s["pairs"].index((arm.link_index["forearm_link"], arm.link_index["wrist_3_link"]))
    assert np.all(s["rho"][k, :3] == 0.0) and np.all(s["rho"][k, 3:] > 0.0)


def test_self_clearance_is_measuring_every_pair_below_its_threshold(arm):
    """On random walks through the joint range at three openings: the least distance under
    the threshold, and its pair, are those of measuring every pair; above it, a lower bound."""
    s = arm._self_setup()
    names = {v: k for k, v in arm.link_index.items()}
    rng = np.random.default_rng(5)
    q_was, w_was = arm.q, arm.gripper_width

    def every(look):
        return min((min((p[8] for p in pb.getClosestPoints(arm.body, arm.body, look, linkIndexA=a, linkIndexB=b,
                                                          physicsClientId=arm.cid)), default=look), (names[a], names[b]))
                   for a, b in s["pairs"])
    try:
        near = 0
        for walk in range(20):
            q = rng.uniform(arm.limits.lower, arm.limits.upper)
            arm.set_gripper(float(rng.choice([0.0, 0.04, arm.model.max_opening])))
            for _ in range(20):
                q = q + rng.normal(scale=0.03, size=6)
                arm.set_joints(q)
                d, pair = arm.self_clearance(0.08, exact_below=0.03)
                ref, ref_pair = every(0.08)
                assert d <= ref + 1e-12
                if ref < 0.03:
                    near += 1
                    assert (d, pair) == (ref, ref_pair)
        assert near > 20
    finally:
        arm.set_gripper(w_was)
        arm.set_joints(q_was)


def test_the_structure_names_every_link_with_geometry(arm):
    s = self_collision.structure(arm)
    assert len(s["links"]) == 18 and -1 not in s["links"]
    assert s["geo_parent"][arm.link_index["gripper_base_link_inertia"]] == arm.link_index["wrist_3_link"]

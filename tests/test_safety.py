"""Safety checks before any motion (issue 4, item 4): each crafted bad plan is rejected."""

import numpy as np
import pytest

from pickassist.geometry import CELL, Box, obstacle_box
from pickassist.executor_core.plans import plan_message, segment
from pickassist.executor_core.safety import (
    HeldObject,
    PersonHand,
    ProtectiveStop,
    SafetyConfig,
    SafetyScene,
    Watchdog,
    check_plan,
    dynamics_check,
    dynamics_stretch,
    pose_clearance,
    sweep_clearance,
    sweep_samples,
    sweep_steps,
)
from pickassist.robot import HOME_Q, UR5eArm, down_quat

NOW = 1_700_000_000_000_000_000
TOP = CELL.table_top_z


@pytest.fixture(scope="module")
def scene():
    arm = UR5eArm()
    s = SafetyScene(arm, obstacle_box(0.14, 0.185))
    yield s
    arm.close()


def _plan(p0, p1, duration=2.0, stamp=NOW, t0=NOW, **kw):
    t, p, o, _ = segment(p0, p1, down_quat(), down_quat(), t0, duration)
    return plan_message(t, p, o, stamp_ns=stamp, seq=1, task="OHTH_screwdriver", **kw)


def _home_tcp(scene):
    return scene.arm.fk(HOME_Q)[0]


def test_good_plan_accepted(scene):
    start = _home_tcp(scene)
    goal = np.array([-0.12, 0.32, TOP + 0.15])  # above the screwdriver's place
    v = check_plan(_plan(start, goal), HOME_Q, scene, NOW)
    assert v.ok, v.describe()
    assert v.joints.shape == (len(v.times_ns), 6)
    # the joint solution reproduces the plan within 5 mm
    for q, p in zip(v.joints[::8], np.asarray(_plan(start, goal)["positions"])[::8]):
        assert np.linalg.norm(scene.arm.fk(q)[0] - p) < 5e-3


def test_through_the_box_rejected(scene):
    box = scene.obstacle
    y0, y1 = -0.35, 0.35
    z = box.top_z - 0.03  # TCP below the box top, sweeping across it along y
    x = box.center[0]
    v = check_plan(_plan([x, y0, z], [x, y1, z], duration=4.0), HOME_Q, scene, NOW)
    assert not v.ok and v.reason in ("clearance", "unreachable"), v.describe()
    # the same sweep 15 cm higher is fine
    z_hi = box.top_z + 0.15
    v2 = check_plan(_plan([x, y0, z_hi], [x, y1, z_hi], duration=4.0), HOME_Q, scene, NOW)
    assert v2.ok, v2.describe()
    # start the IK from a solution at the sweep's first point so reach is not the issue
    r = scene.arm.ik([x, y0, z], down_quat(), seed=HOME_Q)
    assert r.ok
    v3 = check_plan(_plan([x, y0, z], [x, y1, z], duration=4.0), r.q, scene, NOW)
    assert not v3.ok and v3.reason == "clearance" and v3.details["against"] == "obstacle"


def test_into_the_table_rejected(scene):
    p = np.array([-0.12, -0.32, TOP + 0.15])
    v = check_plan(_plan(p, p - [0, 0, 0.14]), HOME_Q, scene, NOW)
    # fingertips reach ~2 cm beyond the TCP: 1 cm above the table is too close
    assert not v.ok and v.reason == "clearance" and v.details["against"] == "table", v.describe()


def test_out_of_reach_rejected(scene):
    v = check_plan(_plan(_home_tcp(scene), [0.45, 0.55, TOP + 0.2]), HOME_Q, scene, NOW)
    assert not v.ok and v.reason == "unreachable", v.describe()


def test_too_fast_rejected(scene):
    start = _home_tcp(scene)
    goal = np.array([-0.12, 0.32, TOP + 0.15])
    v = check_plan(_plan(start, goal, duration=0.25), HOME_Q, scene, NOW)
    assert not v.ok and v.reason in ("velocity", "acceleration"), v.describe()
    # slower than the acceleration limit permits but within speed: acceleration
    v2 = check_plan(_plan(start, goal, duration=0.9), HOME_Q, scene, NOW)
    assert not v2.ok and v2.reason == "acceleration", v2.describe()


def test_stale_and_future_rejected(scene):
    start = _home_tcp(scene)
    goal = start + [0.05, 0, 0]
    old = _plan(start, goal, stamp=NOW - 2_000_000_000, t0=NOW)
    v = check_plan(old, HOME_Q, scene, NOW)
    assert not v.ok and v.reason == "stale"
    past = _plan(start, goal, t0=NOW - 5_000_000_000, stamp=NOW)
    v = check_plan(past, HOME_Q, scene, NOW)
    assert not v.ok and v.reason == "stale" and "past" in v.details["error"]
    future = _plan(start, goal, stamp=NOW + 1_000_000_000)
    assert check_plan(future, HOME_Q, scene, NOW).reason == "stale"


def test_nan_rejected(scene):
    plan = _plan(_home_tcp(scene), [0.1, 0.0, TOP + 0.3])
    plan["positions"][5][1] = float("nan")
    v = check_plan(plan, HOME_Q, scene, NOW)
    assert not v.ok and v.reason == "nan" and v.details["index"] == 5


def test_schema_workspace_and_malformed_rejected(scene):
    plan = _plan(_home_tcp(scene), [0.1, 0.0, TOP + 0.3])
    del plan["task"]
    assert check_plan(plan, HOME_Q, scene, NOW).reason == "schema"
    plan = _plan(_home_tcp(scene), [0.1, 0.0, TOP + 0.3])
    plan["times_ns"][3] = plan["times_ns"][2]
    assert check_plan(plan, HOME_Q, scene, NOW).reason == "malformed"
    low = _plan(_home_tcp(scene), [0.1, 0.0, TOP - 0.05])
    v = check_plan(low, HOME_Q, scene, NOW)
    assert v.reason == "workspace", v.describe()
    plan = _plan(_home_tcp(scene), [0.1, 0.0, TOP + 0.3])
    plan["orientations"][0] = [0.0, 0.0, 0.0, 2.0]
    # quaternion components are bounded by the schema; a non-unit one inside the bounds:
    plan["orientations"][0] = [0.5, 0.5, 0.5, 0.0]
    assert check_plan(plan, HOME_Q, scene, NOW).reason == "malformed"


def test_sweep_sampling_dense(scene):
    cfg = SafetyConfig()
    qs = np.array([HOME_Q, HOME_Q + [0.5, 0, 0, 0, 0, 0]])
    s = sweep_samples(scene.arm, qs, cfg)
    assert np.max(np.abs(np.diff(s, axis=0))) <= cfg.sweep_joint_step + 1e-12
    tcp = np.array([scene.arm.fk(q)[0] for q in s])
    assert np.max(np.linalg.norm(np.diff(tcp, axis=0), axis=1)) <= cfg.sweep_tcp_step * 1.05


def test_a_sweep_from_the_end_gives_the_same_verdict_and_names_the_last_sample_too_close(scene):
    """Across the box below its top and back above it: the forward sweep names the first
    sample within the margin, the sweep from the end the last one; a clear path passes both
    ways, and the waypoints' TCP positions given by the caller sample the path as the arm's
    own forward kinematics does."""
    box, cfg = scene.obstacle, SafetyConfig()
    x = box.center[0]
    r = scene.arm.ik([x, -0.35, box.top_z - 0.03], down_quat(), seed=HOME_Q)
    assert r.ok
    ys = np.linspace(-0.35, 0.35, 36)
    zs = np.where(np.abs(ys) < 0.25, box.top_z - 0.03, box.top_z + 0.15)
    qs, q = [], r.q
    for y, z in zip(ys, zs):
        q = scene.arm.ik([x, y, z], down_quat(), seed=q).q
        qs.append(q)
    qs = np.array(qs)
    first, last = sweep_clearance(scene, qs, cfg), sweep_clearance(scene, qs, cfg, from_end=True)
    assert first is not None and last is not None
    assert first.details["against"] == last.details["against"] == "obstacle"
    assert first.details["sample"] < last.details["sample"] < first.details["samples"] - 1
    samples = sweep_samples(scene.arm, qs, cfg)
    assert pose_clearance(scene, samples[first.details["sample"]], cfg) is not None
    assert pose_clearance(scene, samples[first.details["sample"] - 1], cfg) is None
    assert pose_clearance(scene, samples[last.details["sample"] + 1], cfg) is None
    assert np.array_equal(sweep_samples(scene.arm, qs, cfg, tcp=scene.arm.tcp_positions(qs)), samples)
    high = qs[zs > box.top_z]
    assert sweep_clearance(scene, high[len(high) // 2:], cfg) is None
    assert sweep_clearance(scene, high[len(high) // 2:], cfg, from_end=True) is None


def _sweep_measured(scene, samples, cfg, order):
    """(verdict, samples measured) of the sweep with conservative advancement."""
    work, measured = sweep_steps(scene, samples, cfg, order), 0
    while True:
        try:
            next(work)
            measured += 1
        except StopIteration as done:
            return done.value, measured + (done.value is not None)


def test_the_sweep_measures_a_part_of_the_samples_and_gives_the_verdict_of_measuring_each(scene):
    """Paths across the box at heights from inside it to well above, both ways: the sweep
    that lets each measured clearance vouch for the samples near it names the same sample,
    link and distance as measuring every sample does, and measures fewer."""
    box, cfg = scene.obstacle, SafetyConfig()
    x = box.center[0]
    ys = np.linspace(-0.35, 0.35, 36)
    fewer = []
    for dz in (-0.03, 0.0, 0.012, 0.02, 0.03, 0.06, 0.15):
        q = scene.arm.ik([x, ys[0], box.top_z + 0.15], down_quat(), seed=HOME_Q).q
        qs = []
        for y in ys:
            z = box.top_z + (dz if abs(y) < 0.25 else 0.15)
            q = scene.arm.ik([x, y, z], down_quat(), seed=q).q
            qs.append(q)
        samples = sweep_samples(scene.arm, np.array(qs), cfg)
        for order in (range(len(samples)), range(len(samples) - 1, -1, -1)):
            every = next(((k, v) for k in order if (v := pose_clearance(scene, samples[k], cfg)) is not None), None)
            scene.memory.clear()  # (the path's own vouching; the memory's is the test below)
            verdict, measured = _sweep_measured(scene, samples, cfg, order)
            if every is None:
                assert verdict is None, (dz, verdict)
            else:
                k, v = every
                assert verdict is not None and verdict.details["sample"] == k, (dz, k, verdict)
                assert {f: verdict.details[f] for f in ("against", "link", "distance_mm")} == v.details
            assert measured <= len(samples)
            fewer.append((dz, every is None, round(measured / len(samples), 2)))
    clear = [f for dz, ok, f in fewer if ok]
    # 0.59-0.73: the self distance (base to upper arm, 47 mm in these postures) vouches
    # for less than the box's alone did (0.44-0.64)
    assert len(clear) >= 4 and max(clear) < 0.8 and min(clear) < 0.7, fewer


def _over_the_base(scene, z):
    """The joint path of a plan from the home pose back over the base, down to ``z`` over
    the table, and its sweep samples."""
    start = _home_tcp(scene)
    plan = _plan(start, [-0.3, 0.1, TOP + z])
    v = check_plan(plan, HOME_Q, scene, NOW, config=SafetyConfig(min_self_clearance=-1.0))
    assert v.ok, v.describe()  # (every other check passes)
    return plan, sweep_samples(scene.arm, v.joints, SafetyConfig())


def test_a_plan_that_puts_the_knuckle_into_the_upper_arm_is_rejected_naming_both_links(scene):
    """Back over the base from home and down to 10 cm over the table: the gripper's knuckle
    ends 8 mm inside the upper arm; passing every other check, it is refused for the self
    distance, naming the two links.  Stopping 30 cm over the table is accepted."""
    plan, _ = _over_the_base(scene, 0.10)
    v = check_plan(plan, HOME_Q, scene, NOW)
    assert not v.ok and v.reason == "clearance", v.describe()
    assert v.details["against"] == "self"
    assert (v.details["other_link"], v.details["link"]) == ("upper_arm_link", "gripper_left_inner_knuckle")
    assert v.details["distance_mm"] < SafetyConfig().min_self_clearance * 1e3
    assert check_plan(_over_the_base(scene, 0.30)[0], HOME_Q, scene, NOW).ok


def test_the_sweep_gives_the_self_verdict_of_measuring_each_sample(scene):
    """Paths over the base that do (10, 20 cm over the table) and do not (30 cm) come within
    the self margin, both ways, with and without distances remembered: the sweep names the
    sample, links and distance that measuring every sample does."""
    cfg = SafetyConfig()
    for z in (0.10, 0.20, 0.30):
        samples = _over_the_base(scene, z)[1]
        for order in (range(len(samples)), range(len(samples) - 1, -1, -1)):
            every = next(((k, v) for k in order if (v := pose_clearance(scene, samples[k], cfg)) is not None), None)
            for forget in (True, False):
                if forget:
                    scene.memory.clear()
                verdict, measured = _sweep_measured(scene, samples, cfg, order)
                if every is None:
                    assert verdict is None and z == 0.30, (z, verdict)
                else:
                    k, v = every
                    assert z < 0.30 and verdict is not None and verdict.details["sample"] == k, (z, k, verdict)
                    assert v.details["against"] == "self"
                    fields = ("against", "link", "other_link", "distance_mm")
                    assert {f: verdict.details[f] for f in fields} == v.details
                assert measured < len(samples)


def _across_the_box(scene, dz, dx=0.0):
    """Sweep samples of a path across the box, ``dz`` over its top in the middle."""
    box = scene.obstacle
    ys = np.linspace(-0.35, 0.35, 36)
    x = box.center[0] + dx
    q = scene.arm.ik([x, ys[0], box.top_z + 0.15], down_quat(), seed=HOME_Q).q
    qs = []
    for y in ys:
        q = scene.arm.ik([x, y, box.top_z + (dz if abs(y) < 0.25 else 0.15)], down_quat(), seed=q).q
        qs.append(q)
    return sweep_samples(scene.arm, np.array(qs), SafetyConfig())


def _verdict_of_each(scene, samples, cfg):
    return next((v for k in range(len(samples)) if (v := pose_clearance(scene, samples[k], cfg)) is not None), None)


def test_clearances_remembered_vouch_for_a_nearby_path_and_go_when_the_box_changes(scene):
    """The plans of a motion come every 60-110 ms, each going much where the one before
    went: a sweep after another nearby measures fewer samples, with the verdict of
    measuring each; a path into the box still fails where it fails; and a new box
    forgets what was measured against the old one."""
    cfg, box = SafetyConfig(), scene.obstacle
    scene.memory.clear()
    first = _across_the_box(scene, 0.04)
    assert _sweep_measured(scene, first, cfg, range(len(first)))[0] is None
    near = _across_the_box(scene, 0.045, dx=0.004)
    vouched = scene.memory.vouched
    remembered = _sweep_measured(scene, near, cfg, range(len(near)))
    assert scene.memory.vouched > vouched
    scene.memory.clear()
    fresh = _sweep_measured(scene, near, cfg, range(len(near)))
    assert remembered[0] is None and fresh[0] is None and _verdict_of_each(scene, near, cfg) is None
    assert remembered[1] < 0.7 * fresh[1], (remembered[1], fresh[1], len(near))  # 42 of 72

    # into the box after a clear pass over it: the failing sample is measured all the same
    _sweep_measured(scene, first, cfg, range(len(first)))
    low = _across_the_box(scene, 0.012, dx=0.002)
    verdict = _sweep_measured(scene, low, cfg, range(len(low)))[0]
    every = _verdict_of_each(scene, low, cfg)
    assert every is not None and verdict is not None
    assert {f: verdict.details[f] for f in ("against", "link", "distance_mm")} == every.details

    # the box grows up into the clear path: nothing measured against the old box vouches
    _sweep_measured(scene, first, cfg, range(len(first)))
    taller = obstacle_box(0.14, 0.185 + 0.04)
    try:
        scene.set_obstacle(taller)
        assert _verdict_of_each(scene, first, cfg) is not None
        verdict = _sweep_measured(scene, first, cfg, range(len(first)))[0]
        assert verdict is not None and verdict.details["distance_mm"] == _verdict_of_each(scene, first, cfg).details["distance_mm"]
    finally:
        scene.set_obstacle(box)


def test_the_scene_version_counts_the_boxes_the_checks_see(arm):
    """A new number whenever the box is replaced (by any change, its yaw alone too); the
    box in use put back with its number is that scene again."""
    box = obstacle_box(0.14, 0.185)
    scene = SafetyScene(arm, box)
    v0 = scene.version
    turned = Box(box.center, box.size, np.pi / 2)
    try:
        scene.set_obstacle(turned)
        v1 = scene.version
        assert v1 != v0
        scene.set_obstacle(box)
        assert scene.version not in (v0, v1)  # the same box measured again: a new scene all the same
        v2 = scene.version
        scene.set_obstacle(turned)
        scene.set_obstacle(box, v2)  # a measured box not taken: the one in use put back
        assert scene.version == v2
    finally:
        scene.set_obstacle(None)


def _screw_box_held(scene, q):
    """The 12 x 6 x 6 cm screw box held under the TCP at joints ``q`` (its top 1 cm above
    the TCP, its long side along the jaws)."""
    p, o = scene.arm.fk(q)
    ext = Box(p + np.array([0.0, 0.0, -0.02]), np.array([0.06, 0.12, 0.06]), np.pi / 2)
    return HeldObject.seen("screw_box", ext, p, o)


def test_a_held_object_is_checked_against_the_box_with_the_arm(arm):
    """A path 6 cm over the box passes with nothing held, and is refused with the screw
    box held under the TCP (its bottom 5 cm under the TCP, 1 cm over the box),
    naming it; the sweep's verdict is that of measuring every sample (the held object's
    reach counts in the bound); letting go checks the arm alone again."""
    scene = SafetyScene(arm, obstacle_box(0.14, 0.185))
    cfg = SafetyConfig()
    try:
        samples = _across_the_box(scene, 0.06)
        assert _verdict_of_each(scene, samples, cfg) is None
        assert _sweep_measured(scene, samples, cfg, range(len(samples)))[0] is None
        reach = scene.joint_reach()
        scene.hold(_screw_box_held(scene, samples[0]))
        assert np.all(scene.joint_reach() >= reach + scene.held.radius - 1e-12)
        every = _verdict_of_each(scene, samples, cfg)
        assert every is not None and every.details["link"] == "held screw_box", every
        for order in (range(len(samples)), range(len(samples) - 1, -1, -1)):
            verdict = _sweep_measured(scene, samples, cfg, order)[0]
            assert verdict is not None and verdict.details["link"] == "held screw_box"
            first = next(v for k in order if (v := pose_clearance(scene, samples[k], cfg)) is not None)
            assert {f: verdict.details[f] for f in ("against", "link", "distance_mm")} == first.details
        # higher up it clears the box (the held box's bottom 6 cm over it), and the table
        # is not checked against it: it was taken from there
        high = _across_the_box(scene, 0.11)
        assert _verdict_of_each(scene, high, cfg) is None
        scene.hold(None)
        assert scene.held is None and _verdict_of_each(scene, samples, cfg) is None
    finally:
        scene.hold(None)
        scene.set_obstacle(None)


def test_a_held_object_is_kept_off_the_arms_own_links(arm):
    """A rod held along the tool axis, reaching 40 cm up from the TCP, runs into the wrist:
    refused as ``self``, naming it and the link, with the self margin; the screw box under
    the TCP passes, and the gripper's links and those fixed to the TCP are not counted.
    A bar across the fingers that the wrist turns into the arm: the sweep's verdict,
    either way along the path, is that of measuring every sample."""
    scene = SafetyScene(arm, None)
    cfg = SafetyConfig()
    try:
        q = arm.ik(np.array([0.30, 0.02, 1.00]), down_quat(), seed=HOME_Q).q
        up = np.array([0.0, 0.0, 0.0, 1.0])
        scene.hold(HeldObject("screw_box", np.array([0.12, 0.06, 0.06]), np.array([0.0, 0.0, 0.0]), up))
        assert pose_clearance(scene, q, cfg) is None
        d, link = scene.held_self_clearance(0.5)
        assert link is not None and not link.startswith("gripper") and link not in scene.HELD_SELF_SKIPPED
        assert d > cfg.min_self_clearance
        scene.hold(HeldObject("rod", np.array([0.02, 0.02, 0.40]), np.array([0.0, 0.0, -0.22]), up))
        v = pose_clearance(scene, q, cfg)
        assert v is not None and v.details["against"] == "self" and v.details["link"] == "held rod", v
        assert v.details["other_link"].startswith("wrist"), v
        # a 60 cm bar held across the fingers, the first wrist joint turning it into the forearm
        scene.hold(HeldObject("bar", np.array([0.02, 0.60, 0.02]), np.array([0.0, 0.0, 0.02]), up))
        path = np.array([q + [0.0, 0.0, 0.0, a, 0.0, 0.0] for a in np.linspace(0.0, 1.2, 13)])
        samples = sweep_samples(arm, path, cfg)
        assert pose_clearance(scene, samples[0], cfg) is None
        every = _verdict_of_each(scene, samples, cfg)
        assert every is not None and every.details["other_link"] in ("forearm_link", "upper_arm_link"), every
        for order in (range(len(samples)), range(len(samples) - 1, -1, -1)):
            verdict = _sweep_measured(scene, samples, cfg, order)[0]
            first = next(v for k in order if (v := pose_clearance(scene, samples[k], cfg)) is not None)
            assert verdict is not None and verdict.details["link"] == "held bar"
            assert {f: verdict.details[f] for f in ("against", "link", "other_link", "distance_mm")} == first.details
    finally:
        scene.hold(None)


def test_the_persons_hand_is_checked_inside_its_block_only_and_not_against_the_held_object(arm):
    """Fingers 5 mm over the hand's disc are refused against it with its own 1 cm margin
    (naming the link), 1.5 cm over it pass; outside ``person_hand`` the hand is not there
    (the live check and the plans' checks do not model it).  A held object down in the
    palm is not checked against it (the person takes it).  The sweep's verdict is that of
    measuring every sample, and what was remembered with the hand is not used without it."""
    scene = SafetyScene(arm, None)
    cfg = SafetyConfig()
    try:
        tcp = np.array([0.30, 0.02, 1.00])
        q = arm.ik(tcp, down_quat(), seed=HOME_Q).q
        arm.set_gripper(0.03)
        pads = tcp[2] - 0.0197  # (the pads' lowest point 19.7 mm under the TCP at 3 cm)
        hand = lambda gap: PersonHand(np.array([0.30, 0.02, pads - gap - 0.015]), 0.13, 0.015)  # noqa: E731
        with scene.person_hand(hand(0.005)):
            v = pose_clearance(scene, q, cfg)
            assert v is not None and v.details["against"] == "hand" and v.details["link"].startswith("gripper")
            assert v.details["distance_mm"] == pytest.approx(5.0, abs=1.0)
        assert scene.hand is None and pose_clearance(scene, q, cfg) is None
        with scene.person_hand(hand(0.015)):
            assert pose_clearance(scene, q, cfg) is None
        # the screw box held down into the palm: not the hand's concern
        scene.hold(HeldObject("screw_box", np.array([0.12, 0.06, 0.06]), np.array([0.0, 0.0, 0.03]),
                              np.array([0.0, 0.0, 0.0, 1.0])))
        with scene.person_hand(hand(0.015)):
            assert pose_clearance(scene, q, cfg) is None
        scene.hold(None)
        # a path down onto the hand: the sweep's verdict with and without it
        path = np.array([arm.ik(tcp + [0.0, 0.0, dz], down_quat(), seed=q).q for dz in np.linspace(0.08, 0.0, 17)])
        samples = sweep_samples(arm, path, cfg)
        assert _sweep_measured(scene, samples, cfg, range(len(samples)))[0] is None
        with scene.person_hand(hand(0.005)):
            every = _verdict_of_each(scene, samples, cfg)
            verdict = _sweep_measured(scene, samples, cfg, range(len(samples)))[0]
            assert every is not None and verdict is not None
            assert {f: verdict.details[f] for f in ("against", "link", "distance_mm")} == every.details
        assert _sweep_measured(scene, samples, cfg, range(len(samples)))[0] is None
    finally:
        scene.hold(None)


def test_a_held_object_seen_is_fixed_to_the_tcp_where_it_was_grasped(arm):
    """The box seen in the world, expressed in the TCP frame, is back where it was seen
    with the TCP where it was, and moves with the TCP."""
    q = arm.ik([0.1, 0.2, TOP + 0.2], down_quat(0.3), seed=HOME_Q).q
    p, o = arm.fk(q)
    ext = Box(p + np.array([0.01, -0.02, -0.03]), np.array([0.06, 0.12, 0.06]), 0.7)
    held = HeldObject.seen("screw_box", ext, p, o)
    import pybullet as pb
    back = pb.multiplyTransforms(p.tolist(), o.tolist(), held.position.tolist(), held.orientation.tolist())
    assert np.allclose(back[0], ext.center, atol=1e-9)
    assert abs(pb.getEulerFromQuaternion(back[1])[2] - 0.7) < 1e-6
    assert held.radius == pytest.approx(np.linalg.norm([0.01, -0.02, -0.03]) + 0.5 * np.linalg.norm([0.06, 0.12, 0.06]))


def test_watchdog():
    w = Watchdog({"plan": 300_000_000, "hand": 200_000_000})
    assert w.stale(0, ["plan"]) == ["plan"]  # never seen
    w.feed("plan", 1_000_000_000)
    w.feed("hand", 1_000_000_000)
    assert w.stale(1_200_000_000, ["plan", "hand"]) == []
    assert w.stale(1_250_000_000, ["plan", "hand"]) == ["hand"]
    assert w.stale(1_400_000_000, ["plan"]) == ["plan"]
    w.feed("plan", 900_000_000)  # an older stamp does not refresh
    assert w.age_ns("plan", 1_400_000_000) == 400_000_000


def test_protective_stop_never_resumes_by_itself():
    s = ProtectiveStop()
    assert not s.active
    assert s.trigger("clearance", 10)
    assert not s.trigger("again", 11)  # latched; the first reason stays
    assert s.reason == "clearance"
    assert not s.reset(at_rest=True)  # still stopping
    for _ in range(100):
        s.update(at_rest=False)
    assert s.state == "stopping"
    s.update(at_rest=True)
    assert s.state == "stopped"
    for _ in range(100):
        s.update(at_rest=True)
    assert s.state == "stopped" and s.active
    assert s.reset(at_rest=True) and not s.active


@pytest.mark.parametrize("dq, duration", [(1.2, 0.5), (0.3, 0.2), (0.05, 1.0)])
def test_the_dynamics_stretch_is_the_smallest_that_fits_the_limits(scene, dq, duration):
    """A minimum-jerk joint move over the limits (or within them: 1) stretched by
    ``dynamics_stretch`` passes checks 8 and 9, and 1 % less does not."""
    lim, cfg = scene.arm.limits, SafetyConfig()
    s = np.linspace(0.0, 1.0, 51)
    t = NOW + np.round(s * duration * 1e9).astype(np.int64)
    shape = 10 * s**3 - 15 * s**4 + 6 * s**5
    qs = HOME_Q + np.outer(shape, np.full(6, dq))
    k = dynamics_stretch(t, qs, lim, cfg)
    stretched = lambda f: NOW + np.round((t - NOW) * f).astype(np.int64)  # noqa: E731
    assert dynamics_check(stretched(k * 1.0001), qs, lim, cfg) is None
    if dynamics_check(t, qs, lim, cfg) is None:
        assert k == 1.0
    else:
        assert k > 1.0 and dynamics_check(stretched(k * 0.99), qs, lim, cfg) is not None

"""Bad messages on the services' bus inputs: dropped and reported, the service's state kept.

The project's standard: bad input gets a clear error naming what was wrong and where, and
the process keeps its data and keeps running.  These tests drive the bus layer's receive
path (:meth:`pickassist.bus.runtime.Service._dispatch`, what the service thread runs for
every sample Zenoh hands over) and the services' cores directly, without a router: the
payload goes into the subscription's buffer exactly as the Zenoh callback puts it there.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from pickassist.bus import keys
from pickassist.bus.examples import example
from pickassist.bus.runtime import MAX_FUTURE_S, Service

HOUR_NS = 3600 * 10**9


def _capture_reports(svc: Service) -> list[dict]:
    """What ``svc`` reports on diag/<service> (no session here: collected instead)."""
    got: list[dict] = []

    def report(level, code, message, key=None, count=None, stamp_ns=None):
        got.append({"level": level, "code": code, "message": message, "key": key, "count": count})
        return True

    svc.report = report
    return got


def feed(svc: Service, key: str, msg, recv_ns: int | None = None) -> bool:
    """Hand one sample received on ``key`` to ``svc`` as its Zenoh callback and service
    thread would; False if none of its subscriptions matches the key (Zenoh would not
    deliver it)."""
    payload = msg if isinstance(msg, (bytes, bytearray)) else msgpack.packb(msg, use_bin_type=True)
    for sub in svc._subs:
        if keys.key_matches(sub.key_expr, key):
            sub.buffer.append((time.time_ns() if recv_ns is None else recv_ns, key, bytes(payload)))
            svc._dispatch(sub)
            return True
    return False


def _hand(stamp_ns: int, seq: int = 0, position=(0.1, 0.2, 0.9), **kw) -> dict:
    m = example("hand_observation", seq=seq, stamp_ns=stamp_ns)
    m.update(detected=True, position=[float(v) for v in position], confidence=0.9, **kw)
    return m


# ----------------------------------------------------------------- the bus layer
def test_a_message_stamped_far_in_the_future_is_dropped_and_reported():
    """One hand sample stamped an hour ahead of its arrival is bad input: counted as
    rejected, reported once naming the key and the stamp, never handed to the callback;
    the correctly stamped samples before and after it are."""
    svc = Service("victim")
    diags = _capture_reports(svc)
    got: list = []
    svc.subscribe("hand_observation", lambda m, k: got.append(m["seq"]))
    now = time.time_ns()
    assert feed(svc, "hands/right", _hand(now, seq=1), recv_ns=now)
    assert feed(svc, "hands/right", _hand(now + HOUR_NS, seq=2), recv_ns=now + 10**6)
    assert feed(svc, "hands/right", _hand(now + 2 * 10**6, seq=3), recv_ns=now + 3 * 10**6)
    assert got == [1, 3]
    c = svc.counters.per_key["hands/right"]
    assert (c.received, c.accepted, c.rejected) == (3, 2, 1)
    assert len(diags) == 1
    d = diags[0]
    assert d["code"] == "bad_input" and d["key"] == "hands/right" and d["level"] == "warning"
    assert "seq 2" in d["message"] and "3599.999 s after" in d["message"] and "stamp_ns" in d["message"]


def test_stamps_within_the_clock_skew_allowance_and_past_stamps_are_taken():
    svc = Service("victim")
    diags = _capture_reports(svc)
    got: list = []
    svc.subscribe("hand_observation", lambda m, k: got.append(m["seq"]))
    now = time.time_ns()
    skew = int(MAX_FUTURE_S * 1e9) - 10**6
    for seq, stamp in enumerate((now + skew, now - HOUR_NS, 0, now)):  # ahead by less; old; epoch 0
        assert feed(svc, "hands/right", _hand(stamp, seq=seq), recv_ns=now)
    assert got == [0, 1, 2, 3] and not diags
    off = Service("victim2", max_future_s=None)  # the check can be turned off
    seen: list = []
    off.subscribe("hand_observation", lambda m, k: seen.append(m["seq"]))
    assert feed(off, "hands/right", _hand(now + HOUR_NS, seq=7), recv_ns=now) and seen == [7]


# ----------------------------------------------------------------- predictor
class _Outputs:
    """Stands in for a publisher: keeps what would have been published."""

    def __init__(self):
        self.sent: list[dict] = []

    def publish(self, msg: dict) -> bool:
        self.sent.append(dict(msg))
        return True


@pytest.fixture(scope="module")
def covering():
    from pickassist.demos.synth import synth_ocwc
    from pickassist.models import train

    models = train({"ocwc": synth_ocwc(seed=8, n_per_env=3)})
    demo = synth_ocwc(seed=9, n_per_env=1).demos[4]
    t0 = time.time_ns() - 60 * 10**9  # a minute ago: each sample arrives 5 ms after its stamp
    rate = 30.0
    samples = [(t0 + int(i / rate * 1e9), demo.human[0]) for i in range(15)]
    start = samples[-1][0] + int(1e9 / rate)
    samples += [(start + int(t * 1e9), h) for t, h in zip(demo.t - demo.t[0], demo.human)]
    hands = [_hand(s, seq=k, position=p) for k, (s, p) in enumerate(samples)]
    obstacle = example("obstacle", stamp_ns=t0)
    obstacle.update(detected=True, center=[0.1, 0.0, 0.8], size=[0.3, float(demo.env[0]), float(demo.env[1])])
    return models, hands, obstacle


def _predictor(models):
    from services.predictor.service import PredictorService

    p = PredictorService(models)
    p.pubs = {t: _Outputs() for t in p.pubs}
    return p, _capture_reports(p.service)


def _plans(p) -> list[dict]:
    return [{k: v for k, v in m.items() if k not in ("seq", "schema_version")} for m in p.pubs["robot_plan"].sent]


def _beside(covering, extra):
    """Two predictors fed the covering motion, the second one also ``extra(k, sample)``, a
    list of hand samples, after the k-th sample (each arriving 6 ms after that sample's
    stamp): (the reference, the second one, its diagnostics)."""
    models, hands, obstacle = covering
    ref, _ = _predictor(models)
    other, diags = _predictor(models)
    for p in (ref, other):
        feed(p.service, "env/obstacle", obstacle, recv_ns=obstacle["stamp_ns"] + 5_000_000)
    for k, m in enumerate(hands):
        for p in (ref, other):
            feed(p.service, "hands/right", m, recv_ns=m["stamp_ns"] + 5_000_000)
        for x in extra(k, m):
            feed(other.service, "hands/right", x, recv_ns=m["stamp_ns"] + 6_000_000)
    return ref, other, diags


def test_predictor_mid_motion_keeps_its_observation_through_a_far_future_hand_sample(covering):
    """A hand sample stamped an hour ahead, halfway through a covering motion: dropped at
    the bus, and the predictor goes on publishing exactly the plans it publishes without
    it (the core took it as the newest sample before, and every later sample as stale:
    no plan after it)."""
    half = len(covering[1]) // 2
    ref, bad, diags = _beside(covering, lambda k, m: [dict(m, seq=10_000, stamp_ns=m["stamp_ns"] + HOUR_NS,
                                                           position=[0.9, 0.9, 1.5])] if k == half else [])
    assert bad.core.moving == ref.core.moving
    assert len(_plans(ref)) > 10 and _plans(bad) == _plans(ref)
    assert [d["code"] for d in diags] == ["bad_input"] and "seq 10000" in diags[0]["message"]
    assert bad.service.counters.per_key["hands/right"].rejected == 1


# ----------------------------------------------------------------- executor
@pytest.fixture
def executor():
    from services.executor.service import ExecutorService

    ex = ExecutorService()
    return ex, _capture_reports(ex.service)


def test_executor_does_not_take_a_far_future_hand_sample_for_the_fresh_hand(executor):
    """The executor kept a hand sample stamped an hour ahead as its hand, fresh for that
    hour (the watchdog fed), and dropped every real sample after it as older."""
    ex, diags = executor
    now = time.time_ns()
    feed(ex.service, "hands/right", _hand(now, seq=1, position=(0.1, 0.2, 0.9)), recv_ns=now)
    feed(ex.service, "hands/right", _hand(now + HOUR_NS, seq=2, position=(0.3, 0.3, 0.9)), recv_ns=now + 10**6)
    feed(ex.service, "hands/right", _hand(now + 10**7, seq=3, position=(0.2, 0.1, 0.95)), recv_ns=now + 10**7)
    assert ex.core.hand.tolist() == [0.2, 0.1, 0.95] and ex.core.hand_stamp == now + 10**7
    assert ex.core.fresh_hand(now + 60 * 10**9) is None  # a minute later the hand is stale
    assert [d["code"] for d in diags] == ["bad_input"]


def test_executor_hand_is_never_nan_from_a_detected_hand_without_a_position(executor):
    """``detected: true`` with ``position: null`` passed the schema, and the executor's
    ``np.asarray(None, float)`` made its hand NaN.  The schema now requires a position of
    a detected hand: the sample is rejected at the bus, naming the field."""
    ex, diags = executor
    now = time.time_ns()
    feed(ex.service, "hands/right", _hand(now, seq=1, position=(0.1, 0.2, 0.9)), recv_ns=now)
    feed(ex.service, "hands/right", dict(_hand(now + 10**7, seq=2), position=None), recv_ns=now + 10**7)
    assert ex.core.hand.tolist() == [0.1, 0.2, 0.9] and ex.core.hand_stamp == now
    assert [d["code"] for d in diags] == ["bad_input"] and "position must be array (got None)" in diags[0]["message"]
    undetected = dict(_hand(now + 2 * 10**7, seq=3), detected=False, position=None, confidence=0.0)
    feed(ex.service, "hands/right", undetected, recv_ns=now + 2 * 10**7)  # a lost hand: fine
    assert ex.service.counters.per_key["hands/right"].rejected == 1


def _grasps(orientation) -> dict:
    from pickassist.geometry import CELL

    m = example("grasp_set", stamp_ns=time.time_ns())
    m["objects"] = [{"object": "screwdriver", "candidates": [
        {"pose": {"position": [float(v) for v in CELL.on_table(CELL.screwdriver_xy, 0.055)],
                  "orientation": [float(v) for v in orientation]}, "width": 0.03, "score": 0.9}]}]
    return m


def test_executor_pick_up_survives_a_grasp_with_a_zero_quaternion(executor):
    """A grasp/pose candidate whose orientation is (0, 0, 0, 0) passed the schema (each
    component in [-1, 1]); the executor latched it for the pick-up and every control tick
    raised in scipy ("zero norm quaternions"): no robot/state, a traceback 100 times a
    second.  The schema's quaternions are now checked to be unit: the message is rejected
    at the bus and the executor picks up with the grasp it had."""
    from pickassist.geometry import obstacle_box
    from pickassist.robot import down_quat

    ex, diags = executor
    feed(ex.service, "grasp/pose", _grasps(down_quat()))
    feed(ex.service, "grasp/pose", _grasps([0.0, 0.0, 0.0, 0.0]))
    assert [d["code"] for d in diags] == ["bad_input"] and "unit quaternion" in diags[0]["message"]
    assert "pose.orientation" in diags[0]["message"] and diags[0]["key"] == "grasp/pose"
    assert np.allclose(ex.core.grasps["screwdriver"]["pose"]["orientation"], down_quat())
    box = obstacle_box(0.14, 0.185)
    obstacle = example("obstacle", stamp_ns=time.time_ns())
    obstacle.update(detected=True, center=[float(v) for v in box.center], size=[float(v) for v in box.size])
    feed(ex.service, "env/obstacle", obstacle)
    intent = example("task_intent", stamp_ns=time.time_ns())
    intent.update(probabilities={"OHTH_screwdriver": 0.95}, decided="OHTH_screwdriver")
    feed(ex.service, "task/intent", intent)
    for _ in range(20):
        ex.tick()
    assert ex.core.task == "OHTH_screwdriver" and ex.core.subtask == "PUO"
    assert ex.service.counters.callback_errors == 0 and ex.ticks == 20


# ----------------------------------------------------------------- world and obstacle (robot/state in)
def _robot_state(stamp_ns: int, seq: int, n_joints: int = 6) -> dict:
    m = example("robot_state", seq=seq, stamp_ns=stamp_ns)
    m["joints"] = {"positions": [0.0, -1.57, 1.57, -1.57, -1.57, 0.0][:n_joints] + [0.0] * max(n_joints - 6, 0)}
    return m


def test_world_keeps_running_on_a_robot_state_with_too_few_joints():
    """robot/state allowed 1 joint position; the world posed its UR5e with the message's
    first six (``reshape(6, 1)``) and raised on every step after a 3-joint state: no
    camera frame, no truth, a traceback every 2 ms (its poll timer) until a good state
    came.  The schema now asks for the six arm joints: rejected at the bus, the world
    keeps the last good state."""
    from services.world.service import WorldService

    world = WorldService(renderer="tiny", workers=False)
    diags = _capture_reports(world.service)
    try:
        now = time.time_ns()
        good = _robot_state(now, seq=1)
        feed(world.service, "robot/state", good, recv_ns=now)
        feed(world.service, "robot/state", _robot_state(now + 10**7, seq=2, n_joints=3), recv_ns=now + 10**7)
        assert world._state["seq"] == 1
        assert [d["code"] for d in diags] == ["bad_input"] and "joints.positions" in diags[0]["message"]
        world.tick(now + 2 * 10**7, [])  # steps the simulation with the state it has
        assert world.sim.now_ns == now + 2 * 10**7
    finally:
        world.close()


def test_obstacle_robot_history_keeps_its_states_through_bad_ones():
    """The self filter's robot-state history: a state with 3 joints (it raised in the
    filter's forward kinematics on every frame) and one stamped an hour ahead (every real
    state was then cut as older than the history's 2 s horizon, and each frame naming one
    went unmeasured) are both rejected at the bus; the real states stay."""
    from services.obstacle.service import ObstacleService

    obstacle = ObstacleService(period_s=0.0)
    diags = _capture_reports(obstacle.service)
    now = time.time_ns()
    for k in range(5):
        feed(obstacle.service, "robot/state", _robot_state(now + k * 10**7, seq=k), recv_ns=now + k * 10**7)
    feed(obstacle.service, "robot/state", _robot_state(now + 6 * 10**7, seq=6, n_joints=3), recv_ns=now + 6 * 10**7)
    feed(obstacle.service, "robot/state", _robot_state(now + HOUR_NS, seq=7), recv_ns=now + 7 * 10**7)
    feed(obstacle.service, "robot/state", _robot_state(now + 8 * 10**7, seq=8), recv_ns=now + 8 * 10**7)
    assert [p.seq for p in obstacle.robots._poses] == [0, 1, 2, 3, 4, 8]
    assert obstacle.robots.for_frame({"stamp_ns": now, "inputs": [{"key": "robot/state", "seq": 3}]}).seq == 3
    assert [d["code"] for d in diags] == ["bad_input"]  # (once per key and interval)
    assert obstacle.service.counters.per_key["robot/state"].rejected == 2


# ----------------------------------------------------------------- the other hand
def test_predictor_and_executor_follow_one_hand_not_every_hands_key(covering, executor):
    """Both subscribed ``hands/*``: a second tracker's left hand, resting 40 cm away,
    interleaved with the right hand's covering motion went into the predictor's one
    observation (and the executor's one hand), a hand jumping between the two.  They
    subscribe ``hands/right`` now; a ``hands/left`` sample never reaches them."""
    models, hands, obstacle = covering
    ref, _ = _predictor(models)
    two, _ = _predictor(models)
    assert [s.key_expr for s in two.service._subs if s.msg_type == "hand_observation"] == ["hands/right"]
    for p in (ref, two):
        feed(p.service, "env/obstacle", obstacle, recv_ns=obstacle["stamp_ns"] + 5_000_000)
    for m in hands:
        for p in (ref, two):
            feed(p.service, "hands/right", m, recv_ns=m["stamp_ns"] + 5_000_000)
        left = dict(m, side="left", stamp_ns=m["stamp_ns"] + 1_000_000,
                    position=[m["position"][0], m["position"][1] + 0.4, m["position"][2]])
        assert not feed(two.service, "hands/left", left, recv_ns=left["stamp_ns"] + 5_000_000)
    assert len(_plans(ref)) > 10 and _plans(two) == _plans(ref)
    ex, _ = executor
    assert [s.key_expr for s in ex.service._subs if s.msg_type == "hand_observation"] == ["hands/right"]
    now = time.time_ns()
    feed(ex.service, "hands/right", _hand(now, seq=1, position=(0.1, 0.2, 0.9)), recv_ns=now)
    assert not feed(ex.service, "hands/left", _hand(now + 10**6, seq=1, position=(0.1, 0.6, 0.9), side="left"))
    assert ex.core.hand.tolist() == [0.1, 0.2, 0.9]


def test_a_replay_feeds_a_core_what_the_live_service_took_in():
    """The replays (regress check, regress executor) go through the cores, not the bus:
    they drop what the runtime drops (a stamp too far ahead of its arrival) and the hands
    the services do not follow, or a recording holding such a message would replay to
    other outputs than the run had."""
    from pickassist.bus.runtime import as_received, stamped_too_far_ahead
    from pickassist.recording.reader import RecordedMessage

    def rec(key, msg_type, stamp_ns, log_ns):
        msg = dict(example(msg_type), stamp_ns=stamp_ns)
        return RecordedMessage(key, msg_type, log_ns, stamp_ns, 0, b"", msg)

    t = 10**18
    right, left = keys.key_for("hand_observation", side="right"), keys.key_for("hand_observation", side="left")
    kept = [rec(right, "hand_observation", t - 10**6, t),  # an ordinary one
            rec("c1/" + right, "hand_observation", t, t),  # in a namespace
            rec(keys.key_for("obstacle"), "obstacle", t + int(MAX_FUTURE_S * 1e9), t)]  # at the allowance
    dropped = [rec(left, "hand_observation", t, t),  # the other hand
               rec(right, "hand_observation", t + HOUR_NS, t),  # an hour ahead
               rec(keys.key_for("obstacle"), "obstacle", t + int(MAX_FUTURE_S * 1e9) + 1, t)]
    assert as_received(kept + dropped) == kept
    assert not stamped_too_far_ahead(t + HOUR_NS, t, None)  # a service built to take every stamp


# ----------------------------------------------------------------- obstacle size
def _box(size, seq: int, detected: bool = True) -> dict:
    from pickassist.geometry import obstacle_box

    m = example("obstacle", seq=seq, stamp_ns=time.time_ns())
    m.update(detected=detected, center=[float(v) for v in obstacle_box(0.14, 0.185).center],
             size=[float(v) for v in size])
    return m


@pytest.mark.parametrize("size, field, value", [([0.3, 0.0, 0.185], "size[1]", "0.0"),
                                                ([0.0, 0.0, 0.0], "size[0]", "0.0"),
                                                ([0.3, 0.14, -0.185], "size[2]", "-0.185"),
                                                ([0.3, 50.0, 0.185], "size[1]", "50.0")])
def test_executor_keeps_its_box_through_a_detected_box_of_no_size(executor, size, field, value):
    """A detected env/obstacle with a size of 0 in some axis passed the schema (each size
    only had to be >= 0) and the executor's safety scene took it for the box: a box 0 m
    wide stood where the 0.14 m box is, and the clearance checks saw a plane.  A detected
    box now needs a size over 0 (and at most 10 m) in every axis: rejected at the bus,
    naming the field and the value, and the box in use stays."""
    ex, diags = executor
    good = _box([0.3, 0.14, 0.185], seq=1)
    feed(ex.service, "env/obstacle", good)
    version = ex.core.scene.version
    feed(ex.service, "env/obstacle", _box(size, seq=2))
    assert ex.core.scene.obstacle.size.tolist() == good["size"] and ex.core.scene.version == version
    assert [d["code"] for d in diags] == ["bad_input"] and diags[0]["key"] == "env/obstacle"
    assert f"size{field[4:]}" in diags[0]["message"] and f"(got {value})" in diags[0]["message"]
    assert ex.service.counters.per_key["env/obstacle"].rejected == 1
    for _ in range(3):
        ex.tick()
    assert ex.service.counters.callback_errors == 0 and ex.ticks == 3


def test_an_undetected_obstacle_still_has_no_size():
    """What the obstacle service publishes when it sees no box: detected false, size 0 in
    every axis.  That stays valid (the rule is for detected boxes), and the executor and
    the predictor keep the box they had."""
    from pickassist.bus.codec import check
    from pickassist.perception.obstacle import ObstacleEstimator, ObstacleMeasurement
    from types import SimpleNamespace

    none = ObstacleMeasurement(False, np.zeros(3), np.zeros(3), 0.0, 0.0)
    msg = ObstacleEstimator.message(none, SimpleNamespace(seq=3, stamp_ns=time.time_ns()), "camera/scene/rgbd")
    assert msg["size"] == [0.0, 0.0, 0.0] and not msg["detected"]
    check("obstacle", dict(msg, schema_version=1, seq=0))


def test_predictor_keeps_its_environment_through_a_detected_box_of_no_size(covering, executor):
    models, _, obstacle = covering
    p, diags = _predictor(models)
    feed(p.service, "env/obstacle", obstacle, recv_ns=obstacle["stamp_ns"] + 5_000_000)
    flat = dict(obstacle, seq=obstacle["seq"] + 1, size=[0.3, 0.0, obstacle["size"][2]])
    feed(p.service, "env/obstacle", flat, recv_ns=obstacle["stamp_ns"] + 6_000_000)
    lost = dict(obstacle, seq=obstacle["seq"] + 2, detected=False, size=[0.0, 0.0, 0.0], confidence=0.0)
    feed(p.service, "env/obstacle", lost, recv_ns=obstacle["stamp_ns"] + 7_000_000)
    assert p.core.obstacle["seq"] == obstacle["seq"] and p.core.obstacle["size"] == obstacle["size"]
    assert [d["code"] for d in diags] == ["bad_input"] and "size[1]" in diags[0]["message"]
    assert p.service.counters.per_key["env/obstacle"].rejected == 1
    ex, ex_diags = executor
    feed(ex.service, "env/obstacle", _box([0.3, 0.14, 0.185], seq=1))
    feed(ex.service, "env/obstacle", _box([0.0, 0.0, 0.0], seq=2, detected=False))
    assert ex.core.scene.obstacle.size.tolist() == [0.3, 0.14, 0.185] and not ex_diags


def test_predictor_flags_an_environment_far_outside_its_demonstrations(covering):
    """EIProMP takes the obstacle's width and height as e* and extrapolates linearly: a
    0.5 x 0.5 m box (the demonstrations: 0.07-0.21 m wide, 0.117-0.259 m high) moved the
    covering's plans 4.6 cm and up to 1.29 m above the floor, a 5 m box to 6 m, silently.
    Such a plan is still published (a real box may be bigger than any demonstrated one),
    flagged ``env_extrapolated``, and the predictor says so once on diag/predictor; a box
    inside the demonstrations' range is not flagged."""
    models, hands, obstacle = covering
    big = dict(obstacle, size=[0.3, 0.5, 0.5])
    plans = {}
    for name, ob in (("in", obstacle), ("out", big)):
        p, diags = _predictor(models)
        feed(p.service, "env/obstacle", ob, recv_ns=ob["stamp_ns"] + 5_000_000)
        feed(p.service, "env/obstacle", dict(ob, seq=ob["seq"] + 1), recv_ns=ob["stamp_ns"] + 6_000_000)
        for m in hands:
            feed(p.service, "hands/right", m, recv_ns=m["stamp_ns"] + 5_000_000)
        plans[name] = (_plans(p), list(p.pubs["human_prediction"].sent), diags)
    inside, preds, diags = plans["in"]
    assert len(inside) > 10 and not diags
    assert not any("env_extrapolated" in m for m in inside + preds)
    outside, preds, diags = plans["out"]
    assert len(outside) == len(inside) and all(m["model"] == "eipromp" for m in outside)
    assert all(m.get("env_extrapolated") is True for m in outside + preds)
    assert [d["code"] for d in diags] == ["env_extrapolated"] and diags[0]["key"] == "env/obstacle"
    assert "width 0.500 m" in diags[0]["message"] and "OCWC" in diags[0]["message"]


# ----------------------------------------------------------------- stale hand samples
def test_predictor_reports_the_stale_hand_samples_it_drops(covering):
    """The predictor's core takes hand samples in stamp order and dropped one older than
    (or as old as) the newest it had without a word: a second tracker on hands/right, or
    one restarted with its clock behind, lost every sample and nothing said why.  They
    are still dropped (the plans are those without them), now counted per key
    (``discarded``) and reported like bad input: once on diag/predictor
    (``stale_input``, naming the seq and how much older), then at most once per interval
    with the running count."""
    hands = covering[1]
    half = len(hands) // 2

    def burst(k, m):  # four samples each two samples late, then one stamped as the newest
        if half <= k < half + 4:
            return [dict(hands[k - 2], seq=20_000 + k, position=[0.9, 0.9, 1.5])]
        return [dict(m, seq=30_000)] if k == half + 4 else []

    ref, late, diags = _beside(covering, burst)
    assert late.core.moving == ref.core.moving and _plans(late) == _plans(ref)
    c = late.service.counters.per_key["hands/right"]
    assert (c.discarded, c.rejected, c.accepted) == (5, 0, len(hands) + 5)
    assert late.service.status()["discarded"] == 5
    assert [(d["code"], d["level"], d["key"], d["count"]) for d in diags] == [("stale_input", "warning", "hands/right", 1)]
    assert f"seq {20_000 + half}" in diags[0]["message"] and "ms older than" in diags[0]["message"]
    late.service.diag_interval_s = 0.0  # the next burst, an interval later: reported again, with the count
    feed(late.service, "hands/right", dict(hands[0], seq=40_000), recv_ns=hands[-1]["stamp_ns"] + 6_000_000)
    assert [d["count"] for d in diags] == [1, 6]


def test_executor_reports_the_stale_hand_samples_it_drops(executor):
    """The executor's core keeps the newest hand and dropped an older sample silently; now
    counted and reported once (``stale_input`` on diag/executor), and robot/state's
    ``inputs`` keep naming the hand sample in use, not the dropped one."""
    ex, diags = executor
    now = time.time_ns()
    feed(ex.service, "hands/right", _hand(now, seq=1, position=(0.1, 0.2, 0.9)), recv_ns=now)
    for k in range(3):
        feed(ex.service, "hands/right", _hand(now - 10**7 * (k + 1), seq=2 + k, position=(0.3, 0.3, 0.9)),
             recv_ns=now + 10**6)
    feed(ex.service, "hands/right", dict(_hand(now - 10**7, seq=9), detected=False, position=None, confidence=0.0),
         recv_ns=now + 10**6)  # (an older "no hand": the core takes no undetected sample either way)
    assert ex.core.hand.tolist() == [0.1, 0.2, 0.9] and ex.core.hand_stamp == now
    assert ex.service.counters.per_key["hands/right"].discarded == 3
    assert ex._inputs["hand_observation"]["seq"] == 9  # (the undetected one is named, as before)
    assert [(d["code"], d["count"]) for d in diags] == [("stale_input", 1)] and "seq 2" in diags[0]["message"]
    feed(ex.service, "hands/right", _hand(now, seq=10, position=(0.2, 0.2, 0.9)), recv_ns=now + 2 * 10**6)
    assert ex.core.hand.tolist() == [0.2, 0.2, 0.9]  # as old as the newest: taken (the core's rule)
    ex.tick()
    assert ex.service.counters.per_key["hands/right"].discarded == 3

"""The predictor service against a real Zenoh router on 127.0.0.1 (started by the fixture)."""

from __future__ import annotations

import time

import pytest

from pickassist.bus.runtime import Service
from pickassist.bus.testing import wait_until
from pickassist.demos.synth import synth_ocwc
from pickassist.models import train
from pickassist.predictor_core import PredictorCore
from services.predictor.service import PredictorService

pytestmark = pytest.mark.router


@pytest.fixture(scope="module")
def models():
    return train({"ocwc": synth_ocwc(seed=8, n_per_env=3)})


def _hand_messages(demo, t0=2_000_000_000_000, rate=30.0):
    samples = [(t0 + int(i / rate * 1e9), demo.human[0]) for i in range(15)]
    start = samples[-1][0] + int(1e9 / rate)
    samples += [(start + int(t * 1e9), h) for t, h in zip(demo.t - demo.t[0], demo.human)]
    return [{"schema_version": 1, "stamp_ns": s, "seq": k, "inputs": [{"key": "camera/hand/rgbd", "seq": k}],
             "side": "right", "detected": True, "position": [float(v) for v in p], "confidence": 0.9}
            for k, (s, p) in enumerate(samples)]


def test_predictor_publishes_what_its_core_computes(zenoh_router, models):
    cfg = zenoh_router.client_config()
    demo = synth_ocwc(seed=9, n_per_env=1).demos[4]
    predictor = PredictorService(models, cfg, namespace="cellP")
    got: dict[str, list] = {"task_intent": [], "human_prediction": [], "robot_plan": []}
    listener = Service("listener", cfg, namespace="cellP")
    for t in got:
        listener.subscribe(t, (lambda t: lambda msg, key: got[t].append(msg))(t), latest=False)
    source = Service("source", cfg, namespace="cellP")
    hand_pub = source.publisher("hand_observation", side="right")
    obstacle_pub = source.publisher("obstacle")
    try:
        for s in (predictor.service, listener, source):
            s.start()
        obstacle = {"stamp_ns": 1, "inputs": [{"key": "camera/scene/rgbd", "seq": 0}], "detected": True,
                    "center": [0.1, 0.0, 0.8], "size": [0.3, float(demo.env[0]), float(demo.env[1])],
                    "confidence": 0.9}
        # Zenoh needs a moment to propagate new subscriptions: resend until one arrives.
        assert wait_until(lambda: obstacle_pub.publish(dict(obstacle)) and predictor.core.obstacle is not None,
                          timeout_s=10.0, interval_s=0.05)
        msgs = _hand_messages(demo)
        for m in msgs:
            hand_pub.publish(dict(m))
            time.sleep(0.002)
        hands_in = lambda: predictor.service.status()["per_key"].get(  # noqa: E731
            "cellP/hands/right", {}).get("accepted", 0)
        assert wait_until(lambda: hands_in() >= len(msgs), timeout_s=15.0), hands_in()
        time.sleep(0.3)
    finally:
        for s in (source, listener, predictor.service):
            s.stop()
    # The same inputs through the pure core give the same messages (seq aside).
    core = PredictorCore(models)
    core.on_obstacle(dict(obstacle, seq=predictor.core.obstacle["seq"]), "env/obstacle")
    expected = [o for m in msgs for o in core.on_hand(dict(m), "hands/right")]
    plans = [o for t, o in expected if t == "robot_plan"]
    assert len(got["robot_plan"]) == len(plans) > 10
    strip = lambda m: {k: v for k, v in m.items() if k not in ("seq", "schema_version")}  # noqa: E731
    assert [strip(m) for m in got["robot_plan"]] == [strip(m) for m in plans]
    assert got["human_prediction"][-1]["model"] == "eipromp"
    assert got["task_intent"][-1]["decided"] == "OCWC"


def test_a_motion_where_no_task_starts_is_reported_not_published(zenoh_router, models):
    """The start gate on the bus: a hand that rests far from every task's start and moves
    5 cm gives no task/intent and one diag/predictor ``motion_not_a_task``."""
    cfg = zenoh_router.client_config()
    predictor = PredictorService(models, cfg, namespace="cellQ")
    diags, intents = [], []
    listener = Service("listener", cfg, namespace="cellQ")
    listener.subscribe("diagnostic", lambda msg, key: diags.append(msg), latest=False, service="predictor")
    listener.subscribe("task_intent", lambda msg, key: intents.append(msg), latest=False)
    source = Service("source", cfg, namespace="cellQ")
    hand_pub = source.publisher("hand_observation", side="right")
    far = [0.45, 0.30, 1.05]  # 60 cm and more from where the covering demonstrations start
    assert PredictorCore(models).start_candidates(far) == ()
    t0 = 3_000_000_000_000
    msgs = [{"schema_version": 1, "stamp_ns": t0 + k * 33_000_000, "seq": k,
             "inputs": [{"key": "camera/hand/rgbd", "seq": k}], "side": "right", "detected": True,
             "position": [far[0] - (0.05 * min(max(k - 15, 0), 5) / 5), far[1], far[2]], "confidence": 0.9}
            for k in range(40)]
    try:
        for s in (predictor.service, listener, source):
            s.start()
        hands_in = lambda: predictor.service.status()["per_key"].get(  # noqa: E731
            "cellQ/hands/right", {}).get("accepted", 0)
        # Zenoh needs a moment to propagate new subscriptions: resend the first rest sample.
        assert wait_until(lambda: hand_pub.publish(dict(msgs[0])) and hands_in() > 0, timeout_s=10.0,
                          interval_s=0.05)
        for m in msgs[1:]:
            hand_pub.publish(dict(m))
            time.sleep(0.002)
        assert wait_until(lambda: any(d["code"] == "motion_not_a_task" for d in diags), timeout_s=10.0), diags
        time.sleep(0.3)
    finally:
        for s in (source, listener, predictor.service):
            s.stop()
    assert intents == []
    assert [d["code"] for d in diags].count("motion_not_a_task") == 1

"""services/executor on a real router: robot/state rate, rejected plans on diag/executor."""

import threading
import time

import numpy as np
import pytest

from pickassist.bus.runtime import Service
from pickassist.bus.testing import wait_until
from pickassist.executor_core.plans import plan_message, segment
from pickassist.robot import down_quat
from services.executor.service import ExecutorService

pytestmark = pytest.mark.router


def test_state_rate_and_rejected_plan(zenoh_router):
    ex = ExecutorService(zenoh_router.client_config(), namespace="t_ex")
    tester = Service("tester", zenoh_router.client_config(), namespace="t_ex")
    states, diags, lock = [], [], threading.Lock()

    def on_state(msg, key):
        with lock:
            states.append((time.monotonic(), msg))

    def on_diag(msg, key):
        with lock:
            diags.append(msg)

    tester.subscribe("robot_state", on_state, latest=False)
    tester.subscribe("diagnostic", on_diag, service="executor")
    plan_pub = tester.publisher("robot_plan")
    intent_pub = tester.publisher("task_intent")
    try:
        ex.service.start()
        tester.start()
        assert wait_until(lambda: len(states) > 20, 10.0)
        n0 = len(states)
        assert wait_until(lambda: len(states) >= n0 + 100, 10.0)
        with lock:
            window = [m for _, m in states[n0:n0 + 100]]
        # One robot/state per control tick, stamped with the tick's time: the stamps' spacing
        # per seq (a state dropped on the way skips a seq) is the control period, 10 ms.  The
        # median is the timer's schedule; a tick delayed by this loaded machine moves one
        # stamp, not it (the receive times here would count the test's own delays too).
        stamps = np.array([m["stamp_ns"] for m in window])
        seqs = np.array([m["seq"] for m in window])
        assert np.all(np.diff(seqs) > 0) and np.all(np.diff(stamps) > 0), (seqs, stamps)
        period_ms = float(np.median(np.diff(stamps) / np.diff(seqs))) / 1e6
        assert 5.0 <= period_ms <= 20.0, period_ms
        # start the fetch task; wait for FO (it follows plans)
        now = time.time_ns()
        intent_pub.publish({"stamp_ns": now, "inputs": [{"key": "hands/right", "seq": 0}],
                            "probabilities": {"OHTR_screwdriver": 0.9}, "decided": "OHTR_screwdriver"})
        assert wait_until(lambda: states and states[-1][1]["subtask"] == "FO", 10.0)
        q_before = states[-1][1]["joints"]["positions"]
        # a plan through the obstacle... no obstacle known yet: use one out of reach instead
        now = time.time_ns()
        start = states[-1][1]["ee_pose"]["position"]
        t, p, o, _ = segment(start, [0.9, 0.6, 1.0], down_quat(), down_quat(), now, 2.0)
        plan_pub.publish(plan_message(t, p, o, stamp_ns=now, seq=0, task="OHTR_screwdriver",
                                      inputs=[{"key": "predict/human", "seq": 0}]))
        assert wait_until(lambda: any(d["code"] == "plan_rejected" for d in diags), 10.0)
        d = next(d for d in diags if d["code"] == "plan_rejected")
        assert "workspace" in d["message"] or "unreachable" in d["message"]
        time.sleep(0.3)
        np.testing.assert_allclose(states[-1][1]["joints"]["positions"], q_before, atol=1e-9)
    finally:
        tester.stop()
        ex.service.stop()


def test_the_core_predicts_the_arm_at_the_services_control_period(zenoh_router):
    """The blend check steps its copy of the follower at the control loop's period."""
    ex = ExecutorService(zenoh_router.client_config(), namespace="t_ex_rate", rate_hz=50.0)
    try:
        assert ex.core.cfg.control_step_ns == 20_000_000
    finally:
        ex.service.stop()

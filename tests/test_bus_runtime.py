"""Service runtime against a real Zenoh router on 127.0.0.1 (started and stopped by the test)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import msgpack
import pytest
import zenoh

from pickassist.bus import keys
from pickassist.bus.examples import example
from pickassist.bus.runtime import Service
from pickassist.bus.session import load_config, open_session
from pickassist.bus.testing import REPO, wait_until

pytestmark = pytest.mark.router


def _hand(seq, stamp_ns=None):
    m = example("hand_observation", seq=seq)
    if stamp_ns is not None:
        m["stamp_ns"] = stamp_ns
    return m


@pytest.fixture
def services():
    made: list[Service] = []
    yield made
    for s in made:
        s.stop()


def _pair(cfg, services, latest=False, callback=None, namespace=None):
    got: list = []
    sub = Service("sub", cfg, namespace=namespace)
    sub.subscribe("hand_observation", callback or (lambda msg, key: got.append((key, msg))), latest=latest)
    pub_svc = Service("pub", cfg, namespace=namespace)
    pub = pub_svc.publisher("hand_observation", side="right")
    services += [sub, pub_svc]
    sub.start()
    pub_svc.start()
    return got, sub, pub_svc, pub


def _publish_until(pub, got, n_min=1, timeout_s=10.0, start_seq=0):
    """Publish (Zenoh needs a moment to propagate a new subscription) until ``got`` has n_min."""
    seq = start_seq
    deadline = time.monotonic() + timeout_s
    while len(got) < n_min and time.monotonic() < deadline:
        pub.publish(_hand(seq))
        seq += 1
        time.sleep(0.02)
    return seq


def test_pub_sub_round_trip_through_router(zenoh_router, services):
    got, sub, _, pub = _pair(zenoh_router.client_config(), services, namespace="cellA")
    _publish_until(pub, got)
    assert got, "no message came through the router"
    key, msg = got[0]
    assert key == "cellA/hands/right"
    assert msg["side"] == "right" and msg["schema_version"] == 1
    assert sub.counters.per_key[key].accepted >= 1


def test_services_on_two_linked_routers_see_each_others_keys_and_liveliness(router_process_factory, services):
    """The cell across hosts: each host's services on its own router, the routers linked
    (``python -m pickassist.bus.router --connect``, as zenohd's ``-e``).  A hand sample
    published on one side reaches a subscriber on the other, both ways, and each side's
    services are discovered from the other by their liveliness tokens."""
    from pickassist.bus.session import client_config, free_port

    host_a = router_process_factory(free_port()).start()
    host_b = router_process_factory(free_port(), connect=(host_a.endpoint,)).start()
    unlinked = router_process_factory(free_port()).start()  # a third host's, not linked
    got_c: list = []
    on_c = Service("host-c", client_config(unlinked.port))
    on_c.subscribe("hand_observation", lambda m, k: got_c.append(k))
    services.append(on_c)
    on_c.start()
    got_b: list = []
    on_b = Service("host-b", client_config(host_b.port))
    on_b.subscribe("hand_observation", lambda m, k: k == "hands/right" and got_b.append(k))
    to_a = on_b.publisher("hand_observation", side="left")
    got_a: list = []
    on_a = Service("host-a", client_config(host_a.port))
    on_a.subscribe("hand_observation", lambda m, k: k == "hands/left" and got_a.append(k))
    to_b = on_a.publisher("hand_observation", side="right")
    services += [on_a, on_b]
    on_a.start()
    on_b.start()
    _publish_until(to_b, got_b, timeout_s=15.0)
    _publish_until(to_a, got_a, timeout_s=15.0)
    assert got_b and got_a, "no hand sample crossed the link between the routers"
    _publish_until(to_b, [], timeout_s=1.0)  # a second more of samples on both linked sides
    _publish_until(to_a, [], timeout_s=1.0)
    assert not got_c, "a sample reached a router nothing links to"
    for seen_from, other in ((host_b, "host-a"), (host_a, "host-b")):
        session = open_session(client_config(seen_from.port), wait_s=10.0)
        try:
            tokens = {str(r.ok.key_expr) for r in session.liveliness().get("**", timeout=3.0) if r.ok}
        finally:
            session.close()
        assert keys.alive_key(other) in tokens, (seen_from.port, sorted(tokens))


def test_client_started_before_router_connects_when_it_comes_up(zenoh_port, router_process_factory, services):
    from pickassist.bus.session import client_config
    cfg = client_config(zenoh_port)
    assert cfg["connect"]["timeout_ms"] == -1 and cfg["connect"]["exit_on_failure"] is False
    got: list = []
    sub = Service("early", cfg)
    sub.subscribe("hand_observation", lambda m, k: got.append(m))
    services.append(sub)
    sub.start(wait_ready_s=None)
    time.sleep(1.0)
    assert not sub.running, "client must wait for its router, not run without it"
    router = router_process_factory(zenoh_port).start()
    assert sub.wait_ready(15), "client did not connect once the router came up"
    pub_svc = Service("late_pub", router.client_config())
    pub = pub_svc.publisher("hand_observation", side="left")
    services.append(pub_svc)
    pub_svc.start()
    _publish_until(pub, got)
    assert got


def test_router_restart_publishers_and_subscribers_resume(zenoh_router, services):
    got, sub, pub_svc, pub = _pair(zenoh_router.client_config(), services)
    seq = _publish_until(pub, got)
    assert got
    zenoh_router.restart()
    n_before = len(got)
    seq = _publish_until(pub, got, n_min=n_before + 3, timeout_s=20, start_seq=seq + 1000)
    assert len(got) >= n_before + 3, "messages did not resume after the router restart"
    assert sub.running and pub_svc.running


def test_bad_input_dropped_counted_reported_never_crashes(zenoh_router, services):
    cfg = zenoh_router.client_config()
    got: list = []
    diags: list = []
    svc = Service("victim", cfg)
    svc.subscribe("hand_observation", lambda m, k: got.append(m))
    watcher = Service("watcher", cfg)
    watcher.subscribe("diagnostic", lambda m, k: diags.append(m), service="victim")
    services += [svc, watcher]
    svc.start()
    watcher.start()
    s = open_session(cfg, wait_s=5)
    try:
        bad = [b"\xc1garbage", msgpack.packb({"schema_version": 2}),
               msgpack.packb({**_hand(0), "confidence": float("nan")})]
        assert wait_until(lambda: [s.put("hands/right", b) for b in bad] and
                          svc.counters.per_key["hands/right"].rejected >= 3, 10)
        assert wait_until(lambda: diags, 5), "rejection was not reported on diag/victim"
        d = diags[0]
        assert d["code"] == "bad_input" and d["key"] == "hands/right" and d["service"] == "victim"
        assert d["message"]
        n_diag = len(diags)
        for _ in range(50):  # a flood of bad input is reported at most once per interval
            s.put("hands/right", b"\xc1")
        assert wait_until(lambda: svc.counters.per_key["hands/right"].rejected >= 53, 5)
        time.sleep(0.3)
        assert len(diags) <= n_diag + 1
        assert wait_until(lambda: s.put("hands/right", msgpack.packb(_hand(1), use_bin_type=True)) or got, 5)
        assert svc.running and got[0]["seq"] == 1
    finally:
        s.close()


def test_callback_exception_counted_and_service_keeps_running(zenoh_router, services):
    calls: list = []

    def flaky(msg, key):
        calls.append(msg["seq"])
        if len(calls) == 1:
            raise RuntimeError("boom")

    got, sub, _, pub = _pair(zenoh_router.client_config(), services, callback=flaky)
    _publish_until(pub, calls, n_min=3)
    assert len(calls) >= 3 and sub.counters.callback_errors == 1 and sub.running


def test_latest_ring_slow_consumer_sees_newest_and_never_blocks(zenoh_router, services):
    """A latest-value stream whose callback is held blocked: every publish returns while it
    is still blocked in its first message (the ring drops the older ones, counted), and
    once released it gets the newest."""
    seen: list = []
    returned: list = []  # the callback calls that have returned
    release = threading.Event()

    def slow(msg, key):
        seen.append(msg["seq"])
        release.wait(30)  # (set at the end, also on failure: this only bounds a hang)
        returned.append(msg["seq"])

    got, sub, _, pub = _pair(zenoh_router.client_config(), services, latest=True, callback=slow)
    try:
        _publish_until(pub, seen)  # first message blocks the consumer
        for seq in range(10_000, 10_200):
            pub.publish(_hand(seq))
            # Paced so that Zenoh's own congestion control (DROP, for express publishers) does
            # not drop them on a loaded machine: the drops counted must be the ring's.
            time.sleep(0.002)
        # never blocks: all 200 publishes are done, the callback still held in its first call
        assert len(seen) == 1 and not returned, (seen, returned)
        assert wait_until(lambda: sub.counters.total("dropped") > 100, 5), sub.counters.as_dict()
        assert len(seen) == 1 and not returned
    finally:
        release.set()
    assert wait_until(lambda: seen and seen[-1] == 10_199, 5), seen[-5:]
    # Every arrival was either overwritten in the ring (counted) or handed to the callback.
    assert sub.counters.total("received") == len(seen)
    assert len(seen) + sub.counters.total("dropped") >= 200


def test_status_queryable_and_liveliness_tokens(zenoh_router, services):
    got, sub, pub_svc, pub = _pair(zenoh_router.client_config(), services, namespace="c1")
    _publish_until(pub, got, n_min=2)
    s = open_session(zenoh_router.client_config(), wait_s=5)
    try:
        replies = list(s.get(keys.status_key("sub", "c1"), timeout=5))
        assert replies
        status = json.loads(replies[0].ok.payload.to_bytes())
        assert status["service"] == "sub" and status["in"] >= 2 and status["rejected"] == 0
        assert status["uptime_s"] > 0
        tokens = {str(r.ok.key_expr) for r in s.liveliness().get("c1/pickassist/**", timeout=5)}
        assert "c1/pickassist/alive/sub" in tokens and "c1/pickassist/alive/pub" in tokens
        assert "c1/pickassist/pub/pub/hands/right" in tokens
        pub_svc.stop()
        assert wait_until(lambda: "c1/pickassist/alive/pub" not in {
            str(r.ok.key_expr) for r in s.liveliness().get("c1/pickassist/alive/*", timeout=2)}, 5)
    finally:
        s.close()


SERVICE_SCRIPT = textwrap.dedent("""
    import sys
    from pickassist.bus.runtime import Service
    from pickassist.bus.session import client_config
    svc = Service("sigsvc", client_config(int(sys.argv[1])))
    svc.every(0.05, lambda: None)
    print("starting", flush=True)
    sys.exit(svc.run())
""")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_clean_stop_on_signal(zenoh_router, sig):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", SERVICE_SCRIPT, str(zenoh_router.port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    s = None
    try:
        s = open_session(zenoh_router.client_config(), wait_s=5)
        alive = lambda: "pickassist/alive/sigsvc" in {  # noqa: E731
            str(r.ok.key_expr) for r in s.liveliness().get("pickassist/alive/*", timeout=2)}
        assert wait_until(alive, 15)
        os.kill(proc.pid, sig)
        rc = proc.wait(10)
        err = proc.stderr.read()
        assert rc == 0, err
        assert "stopped" in err and "[sigsvc]" in err
        assert wait_until(lambda: not alive(), 5)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
        if s is not None:
            s.close()


HANGING_STOP_SCRIPT = textwrap.dedent("""
    import sys, time
    from pickassist.bus.runtime import Service
    from pickassist.bus.session import client_config
    svc = Service("hangsvc", client_config(int(sys.argv[1])))

    def hang_in_stop():
        time.sleep(60)

    svc.on_close(hang_in_stop)
    sys.exit(svc.run())
""")


@contextlib.contextmanager
def _alive_service_process(script: str, router, name: str, stdout=subprocess.PIPE, args: tuple = ()):
    """``python -c script <router port> [args]`` once its service ``name`` is alive; killed
    (by its PID) on the way out if the test left it running."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", script, str(router.port), *args], env=env,
                            stdout=stdout, stderr=subprocess.PIPE, text=True)
    s = None
    try:
        s = open_session(router.client_config(), wait_s=5)
        assert wait_until(lambda: f"pickassist/alive/{name}" in {
            str(r.ok.key_expr) for r in s.liveliness().get("pickassist/alive/*", timeout=2)}, 15)
        yield proc
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
        if s is not None:
            s.close()


def test_a_stop_that_hangs_ends_the_process_and_says_where(zenoh_router):
    """Whatever holds a service process after SIGTERM (here a close hook), the process
    prints its threads' tracebacks and exits by STOP_DEADLINE_S, before the launcher
    would kill it without a word."""
    from pickassist.bus.runtime import STOP_DEADLINE_S

    with _alive_service_process(HANGING_STOP_SCRIPT, zenoh_router, "hangsvc", stdout=subprocess.DEVNULL) as proc:
        os.kill(proc.pid, signal.SIGTERM)
        rc = proc.wait(STOP_DEADLINE_S + 20)  # (not the hook's 60 s)
        err = proc.stderr.read()
        assert rc == 1, err  # faulthandler's exit
        assert "Timeout" in err and "in hang_in_stop" in err, err[-2000:]


RESET_SIGNAL_SCRIPT = textwrap.dedent("""
    import signal, sys
    from pickassist.bus.runtime import Service
    from pickassist.bus.session import client_config
    svc = Service("resetsvc", client_config(int(sys.argv[1])))
    # as the executor does: SIGUSR1 is the operator's protective-stop reset
    signal.signal(signal.SIGUSR1, lambda s, f: print("reset requested", flush=True))
    sys.exit(svc.run())
""")


def test_the_traceback_signal_leaves_a_services_own_signal_handlers_alone(zenoh_router):
    from pickassist.bus.runtime import TRACEBACK_SIGNAL

    with _alive_service_process(RESET_SIGNAL_SCRIPT, zenoh_router, "resetsvc") as proc:
        os.kill(proc.pid, signal.SIGUSR1)
        time.sleep(0.5)
        os.kill(proc.pid, TRACEBACK_SIGNAL)
        time.sleep(0.5)
        assert proc.poll() is None, "the traceback signal must not end the service"
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err[-2000:]
        assert "reset requested" in out, (out, err[-2000:])
        assert "most recent call first" in err, err[-2000:]


def test_a_stop_signal_landing_inside_the_loops_wait_takes_no_lock(zenoh_port):
    """A signal handler runs on the main thread between two bytecodes, also where
    ``Event.wait()`` holds the event's lock: the handler must not wait for it (a world
    hung at stop until its stop deadline ended it, its traceback in the handler's
    ``_wake.set()``)."""
    import faulthandler

    from pickassist.bus.session import client_config

    svc = Service("sigsvc", client_config(zenoh_port))
    done = threading.Event()

    def interrupted_inside_wait():
        with svc._wake._cond:  # what the main thread holds inside _wake.wait()
            svc._stop_on_signal()
        done.set()

    threading.Thread(target=interrupted_inside_wait, daemon=True).start()
    try:
        assert done.wait(3.0), "the signal handler blocked on a lock its own thread holds"
        assert svc._stop.is_set()
    finally:
        faulthandler.cancel_dump_traceback_later()  # the handler armed the stop deadline


def test_client_waiting_for_absent_router_stops_on_signal(zenoh_port):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", SERVICE_SCRIPT, str(zenoh_port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "starting"
        time.sleep(0.5)
        assert proc.poll() is None, "a client must wait for its router"
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)


def test_client_waiting_for_absent_router_says_so_and_keeps_waiting(zenoh_port, monkeypatch, caplog):
    """Its log said only "opening Zenoh session", the same as a hang; it still waits (a
    cell's services may start before its router), but says for which router."""
    from pickassist.bus import session

    monkeypatch.setattr(session, "WAIT_NOTICE_S", 0.3)
    monkeypatch.setattr(session, "WAIT_REPEAT_S", 0.5)
    svc = Service("waiter", session.client_config(zenoh_port)).start(wait_ready_s=None)
    try:
        notices = lambda: [r.getMessage() for r in caplog.records if "still waiting" in r.getMessage()]  # noqa: E731
        assert wait_until(lambda: len(notices()) >= 2, timeout_s=10.0), caplog.text
        assert notices()[0].startswith(f"no Zenoh router at tcp/127.0.0.1:{zenoh_port} after 0 s")
        assert not svc.wait_ready(0.0), "a client must go on waiting for its router"
    finally:
        svc.stop()


def test_configs_are_local_and_never_scout():
    import json5

    from pickassist.bus.session import CONFIG_DIR

    names = sorted(p.stem for p in CONFIG_DIR.glob("*.json5"))
    assert {"client", "router", "compose", "compose-router", "compose-router-access"} <= set(names)
    for name in names:  # every file in config/, so a new one cannot forget
        # the file itself, as zenohd (compose) reads it: load_config turns multicast off
        # whatever the file says, so its result alone would not show the file's own setting
        raw = json5.loads((CONFIG_DIR / f"{name}.json5").read_text())
        assert raw["scouting"]["multicast"]["enabled"] is False, name
        gossip = raw["scouting"]["gossip"]
        if raw["mode"] == "router":  # routers learn of the routers they connect to, one hop
            # (and connect to none they learn of)
            assert gossip == {"enabled": True, "multihop": False,
                              "autoconnect": {"router": [], "peer": []}}, (name, gossip)
        else:
            assert raw["mode"] == "client" and gossip == {"enabled": False}, (name, raw["mode"], gossip)
        if name.startswith("compose-router"):  # in its container; compose publishes it on 127.0.0.1 only
            assert raw["listen"]["endpoints"] == ["tcp/[::]:7447"], (name, raw["listen"])
        cfg = load_config(name)
        assert cfg["scouting"]["multicast"]["enabled"] is False
        # on by default: a session's first messages over ~3 KB came 8-16 ms late
        # (config/*.json5 comment; benchmarks/bench_shared_memory.py)
        assert cfg["transport"]["shared_memory"]["enabled"] is False
        if name in ("client", "router"):
            eps = cfg.get("connect", {}).get("endpoints", []) + cfg.get("listen", {}).get("endpoints", [])
            assert eps and all(e.startswith("tcp/127.0.0.1:") for e in eps)
        if cfg["mode"] == "client":
            assert cfg["connect"]["timeout_ms"] == -1 and cfg["connect"]["exit_on_failure"] is False
        zenoh.Config.from_json5(json.dumps(cfg))  # zenoh accepts every file


def test_slow_callback_on_a_busy_stream_does_not_starve_timers(zenoh_router, services):
    """A callback slower than its stream (the executor's plan checks under load) must leave
    room for the control tick: timers run between the messages queued at each wake-up.

    The callback (30 ms) outlasts the timer's period (10 ms), so after each message the
    timer is due and runs before the next one: in the service thread's own order of calls
    no two messages follow each other without a tick between them, whatever the machine's
    load.  Messages do queue up (the stream is three times faster than the callback), so
    a loop that drained the queue first would put them back to back."""
    events: list = []  # ("msg", seq, messages still queued) or ("tick",), in the order run
    holder: list = []

    got: list = []

    def slow(msg, key):
        got.append(msg["seq"])
        events.append(("msg", msg["seq"], len(holder[0].buffer)))
        time.sleep(0.03)

    _, sub, _, pub = _pair(zenoh_router.client_config(), services, callback=slow)
    holder.append(sub._subs[0])
    sub.every(0.01, lambda: events.append(("tick",)))
    seq = _publish_until(pub, got)
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end:  # three times faster than the callback keeps up with
        pub.publish(_hand(seq))
        seq += 1
        time.sleep(0.01)
    run = list(events)
    msgs = [e for e in run if e[0] == "msg"]
    assert len(msgs) > 10, len(msgs)
    assert max(e[2] for e in msgs) >= 2, msgs  # a backlog: several messages at one wake-up
    kinds = [e[0] for e in run]
    back_to_back = [k for k in range(1, len(kinds)) if kinds[k] == kinds[k - 1] == "msg"]
    assert not back_to_back, [run[k - 1:k + 1] for k in back_to_back[:5]]


def test_stop_ends_the_pump_threads_of_channel_subscriptions(zenoh_router, services):
    """A pump thread still inside Zenoh's ``recv`` when the interpreter finalises is ended by
    pthread_exit in Rust frames, and the process aborts (exit -6: the recorder did, on SIGTERM).
    So a stopped service must leave no pump thread behind."""
    got: list = []
    sub = Service("sub", zenoh_router.client_config())
    subscription = sub.subscribe("hand_observation", lambda msg, key: got.append(msg["seq"]), channel=64)
    fast = subscription._on_sample
    armed, in_pump = threading.Event(), threading.Event()

    def slow_on_sample(sample):  # the pump busy with a sample when the service stops
        fast(sample)
        if armed.is_set():
            in_pump.set()
            time.sleep(0.5)

    subscription._on_sample = slow_on_sample
    pub_svc = Service("pub", zenoh_router.client_config())
    pub = pub_svc.publisher("hand_observation", side="right")
    services += [sub, pub_svc]
    sub.start()
    pub_svc.start()
    _publish_until(pub, got)
    armed.set()
    pub.publish(_hand(10_000))
    assert in_pump.wait(5.0)
    pumps = [t for t in threading.enumerate() if t.name.startswith("pump-")]
    assert pumps and all(t.is_alive() for t in pumps)
    sub.stop()
    assert not any(t.is_alive() for t in pumps)


class _FakeSample:  # what Subscription._on_sample reads of a zenoh.Sample
    def __init__(self, key, payload):
        self.key_expr = key
        self.payload = type("P", (), {"to_bytes": lambda _self: payload})()


def test_a_timer_or_callback_raising_on_every_call_logs_one_traceback_then_counts(caplog):
    """A world timer raising on every 2 ms call logged a full traceback each time: the
    first is logged with its traceback, the next ones as one line with a count, at most
    once per diag interval.  (No session: nothing is sent.)"""
    svc = Service("flaky", namespace="t_flaky", diag_interval_s=0.2)

    def broken_timer():
        raise ValueError("timer always fails")

    def broken_callback(payload, key, recv_ns):
        raise KeyError("callback always fails")

    svc.every(0.002, broken_timer)
    sub = svc.subscribe("hands/right", broken_callback, raw=True)
    with caplog.at_level("ERROR", logger="pickassist.service.flaky"):
        t_end = time.monotonic() + 0.9
        while time.monotonic() < t_end:
            sub._on_sample(_FakeSample("t_flaky/hands/right", b"x"))
            svc._dispatch(sub)
            time.sleep(svc._run_timers())
    for what, exc_type in ((f"timer {broken_timer!r}", "ValueError"), ("callback for t_flaky/hands/right", "KeyError")):
        lines = [r for r in caplog.records if r.getMessage().startswith(what)]
        assert lines and lines[0].exc_info and lines[0].exc_info[0].__name__ == exc_type, what
        assert not any(r.exc_info for r in lines[1:]), what
        assert 2 <= len(lines) - 1 <= 6, (what, [r.getMessage() for r in lines])  # one per 0.2 s
        assert all(exc_type in r.getMessage() and "time(s) since" in r.getMessage() for r in lines[1:])
    assert svc.counters.callback_errors > 100


def test_a_diagnostic_from_a_close_hook_goes_out_without_a_traceback(zenoh_router, services, caplog):
    """The recorder's close hook hands its last samples to its callback; one failing there
    is reported on diag/<service>.  The publishers were undeclared before the hooks ran:
    the put raised zenoh.ZError ("Undeclared publisher") and "could not report" logged a
    traceback.  Now the publishers are undeclared after the hooks and the report goes out."""
    cfg = zenoh_router.client_config()
    diags: list = []
    watcher = Service("watcher", cfg, namespace="t_hook")
    watcher.subscribe("diagnostic", lambda msg, key: diags.append(msg), service="closer")
    svc = Service("closer", cfg, namespace="t_hook")
    services += [watcher, svc]

    def failing(payload, key, recv_ns):
        raise RuntimeError("cannot write this one")

    sub = svc.subscribe("hands/right", failing, raw=True)

    def drain():  # like the recorder's _finish: a sample still queued at the stop
        sub._on_sample(_FakeSample("t_hook/hands/right", b"x"))
        svc.dispatch_pending(sub)

    svc.on_close(drain)
    watcher.start()
    svc.start()
    time.sleep(0.5)  # (the watcher's subscription reaches the router)
    with caplog.at_level("ERROR", logger="pickassist.service.closer"):
        svc.stop()
    assert not [r.getMessage() for r in caplog.records if "could not report" in r.getMessage()
                or "close hook" in r.getMessage()]
    assert svc.counters.per_key[svc._diag_pub.key].published == 1
    assert wait_until(lambda: diags, 5.0)
    assert diags[0]["code"] == "callback_error" and "cannot write this one" in diags[0]["message"]


def test_a_publish_racing_the_close_is_a_counted_drop():
    """A publish on another thread whose put comes just after the close undeclared the
    publisher (Zenoh raises ZError "Undeclared publisher") is dropped and counted."""
    svc = Service("racer", namespace="t_race")
    pub = svc.publisher("hand_observation", side="right")

    class ClosedMeanwhile:
        def put(self, payload):
            pub._zpub = None  # the close, between the publish's read and its put
            raise zenoh.ZError("Undeclared publisher")

    pub._zpub = ClosedMeanwhile()
    assert pub.publish(_hand(1)) is False
    assert svc.counters.per_key[pub.key].dropped == 1 and svc.counters.per_key[pub.key].published == 0
    pub._zpub = type("Broken", (), {"put": lambda self, payload: (_ for _ in ()).throw(zenoh.ZError("other"))})()
    with pytest.raises(zenoh.ZError):  # a declared publisher's error is not hidden
        pub.publish(_hand(2))


HANG_AFTER_RUN_SCRIPT = textwrap.dedent("""
    import atexit, sys, time
    from pickassist.bus.runtime import Service
    from pickassist.bus.session import client_config
    svc = Service("aftersvc", client_config(int(sys.argv[1])))

    def hang_after_the_service():  # the world closing its render workers, an exit handler
        print("hanging", flush=True)
        time.sleep(2.5)

    if sys.argv[2] == "atexit":
        atexit.register(hang_after_the_service)
    rc = svc.run()
    if sys.argv[2] == "after-run":
        hang_after_the_service()
    sys.exit(rc)
""")


@pytest.mark.parametrize("where", ["after-run", "atexit"])
def test_the_traceback_signal_still_dumps_after_run_returns(zenoh_router, where):
    """run()'s finally unregistered TRACEBACK_SIGNAL: the launcher's SIGUSR2 at the end of
    its grace then ended a process hanging after run() (or in the interpreter's exit)
    without a traceback.  It stays registered until the process exits."""
    from pickassist.bus.runtime import TRACEBACK_SIGNAL

    with _alive_service_process(HANG_AFTER_RUN_SCRIPT, zenoh_router, "aftersvc", args=(where,)) as proc:
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.stdout.readline().strip() == "hanging"
        time.sleep(0.3)
        os.kill(proc.pid, TRACEBACK_SIGNAL)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, (proc.returncode, err[-2000:])
        assert "most recent call first" in err and "in hang_after_the_service" in err, err[-2000:]


def test_a_ring_counts_each_drop_on_the_key_of_the_message_it_evicted():
    """A ring on a wildcard subscription (the latest of several keys) evicts its oldest
    message, maybe of another key: the drop was counted on the incoming message's key.
    Per key, messages handed on plus drops counted equal messages received, also with the
    service thread taking messages while they come in."""
    svc = Service("ringsvc", namespace="")
    got: list = []
    sub = svc.subscribe("**", lambda payload, key, recv_ns: got.append(key), raw=True, depth=1)
    sub._on_sample(_FakeSample("a/x", b"1"))
    sub._on_sample(_FakeSample("b/y", b"2"))  # evicts a/x's
    assert svc.counters.per_key["a/x"].dropped == 1 and svc.counters.per_key["b/y"].dropped == 0
    svc._dispatch(sub)
    assert got == ["b/y"]

    got.clear()
    svc.counters.per_key.clear()
    n = 40_000
    done = threading.Event()

    def consume():
        while not done.is_set() or sub.buffer:
            if sub.buffer:
                svc._dispatch(sub)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # (switch threads often: the race shows in a short run)
    consumer = threading.Thread(target=consume)
    try:
        consumer.start()
        for i in range(n):
            sub._on_sample(_FakeSample("a/x" if i % 2 else "b/y", b"p"))
    finally:
        done.set()
        consumer.join(30.0)
        sys.setswitchinterval(interval)
    for key in ("a/x", "b/y"):
        assert got.count(key) + svc.counters.per_key[key].dropped == n // 2, key

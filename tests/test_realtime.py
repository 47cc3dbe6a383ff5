"""SCHED_FIFO for the hand path (pickassist.realtime)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from pickassist import realtime as rt

# A child with two named threads: "rx-7" (a Zenoh-like name) and "render", then it sleeps.
_NAMED_THREADS = r"""
import ctypes, threading, time
libc = ctypes.CDLL(None)
def named(name):
    libc.prctl(15, name.encode(), 0, 0, 0)  # PR_SET_NAME
    time.sleep(60)
for n in ("rx-7", "render"):
    threading.Thread(target=named, args=(n,), daemon=True).start()
print("ready", flush=True)
time.sleep(60)
"""


@pytest.fixture
def named_child():
    proc = subprocess.Popen([sys.executable, "-c", _NAMED_THREADS], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            names = {rt.thread_name(t, proc.pid) for t in rt.thread_ids(proc.pid)}
            if {"rx-7", "render"} <= names:
                break
            time.sleep(0.02)
        yield proc
    finally:
        proc.kill()
        proc.wait()


def test_priorities_are_checked_with_where_they_came_from():
    assert rt.check_priority(20, "x") == 20
    assert rt.check_priority(" 7 ", "x") == 7
    for bad in (0, 100, -3, 2.5, True, "high", "", None):
        with pytest.raises(ValueError, match=r"somewhere: .* not a real-time priority \(an integer 1..99\)"):
            rt.check_priority(bad, "somewhere")
    assert rt.priority_from_env({}) is None
    assert rt.priority_from_env({rt.PRIORITY_ENV: ""}) is None
    assert rt.priority_from_env({rt.PRIORITY_ENV: "15"}) == 15
    with pytest.raises(ValueError, match=rt.PRIORITY_ENV):
        rt.priority_from_env({rt.PRIORITY_ENV: "fast"})


@pytest.mark.skipif(not rt.fifo_permitted(), reason="SCHED_FIFO not permitted here (no CAP_SYS_NICE)")
def test_only_the_named_threads_are_raised_and_once(named_child):
    pid = named_child.pid
    by_name = {rt.thread_name(t, pid): t for t in rt.thread_ids(pid)}
    changed = rt.raise_threads(5, pid=pid, name_prefixes=rt.ZENOH_THREAD_PREFIXES)
    assert changed == [by_name["rx-7"]]
    assert rt.thread_policy(by_name["rx-7"]) == (os.SCHED_FIFO, 5)
    assert rt.thread_policy(by_name["render"])[0] == os.SCHED_OTHER
    assert rt.thread_policy(pid)[0] == os.SCHED_OTHER
    # Already there: nothing to change; every thread when no names are given.
    assert rt.raise_threads(5, pid=pid, name_prefixes=rt.ZENOH_THREAD_PREFIXES) == []
    assert sorted(rt.raise_threads(6, pid=pid)) == sorted(by_name.values())
    assert {rt.thread_policy(t) for t in by_name.values()} == {(os.SCHED_FIFO, 6)}


def test_the_probe_agrees_with_the_kernel_and_leaves_this_process_alone():
    code = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))"
    child_could = subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0
    before = {t: os.sched_getscheduler(t) for t in rt.thread_ids()}
    assert rt.fifo_permitted() == child_could
    assert {t: os.sched_getscheduler(t) for t in rt.thread_ids() if t in before} == before


def test_a_refusal_is_one_clear_error(named_child, monkeypatch):
    def refuse(tid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(rt.RealtimeNotPermitted, match="SCHED_FIFO 20 not permitted .*CAP_SYS_NICE"):
        rt.raise_threads(20, pid=named_child.pid)


def test_a_thread_that_ends_meanwhile_is_skipped(named_child, monkeypatch):
    def gone(tid, policy, param):
        raise ProcessLookupError(3, "No such process")

    monkeypatch.setattr(os, "sched_setscheduler", gone)
    assert rt.raise_threads(20, pid=named_child.pid) == []
    assert rt.thread_ids(2 ** 22 + 12345) == [] and rt.thread_name(1, 2 ** 22 + 12345) is None


@pytest.mark.parametrize("asked", ["15", "fast"])
def test_a_service_raises_itself_once_its_session_is_open(zenoh_router, asked):
    """Asked through the environment (what the launcher and compose.yaml set): every
    thread at SCHED_FIFO and the status says so; a misspelt value, or a kernel that
    refuses, is one warning and the service runs on at its normal priority."""
    import json

    from pickassist.bus import keys
    from pickassist.bus.session import open_session
    from pickassist.bus.testing import wait_until
    from test_bus_runtime import REPO, SERVICE_SCRIPT

    env = dict(os.environ, PYTHONPATH=str(REPO), **{rt.PRIORITY_ENV: asked})
    proc = subprocess.Popen([sys.executable, "-c", SERVICE_SCRIPT, str(zenoh_router.port)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    s = None
    try:
        s = open_session(zenoh_router.client_config(), wait_s=5)

        def status():
            replies = [r for r in s.get(keys.status_key("sigsvc"), timeout=2) if r.ok]
            return json.loads(replies[0].ok.payload.to_bytes()) if replies else None

        assert wait_until(lambda: status() is not None, 15)
        fifo = asked.isdigit() and rt.fifo_permitted()
        policies = {os.sched_getscheduler(t) for t in rt.thread_ids(proc.pid)}
        if fifo:
            assert status()["scheduling"] == "SCHED_FIFO 15"
            assert policies == {os.SCHED_FIFO}
            assert {os.sched_getparam(t).sched_priority for t in rt.thread_ids(proc.pid)} == {15}
        else:
            assert status()["scheduling"] == "normal"
            # (Zenoh's own "Watchdog" thread runs at SCHED_FIFO 1 by itself, whatever we ask.)
            ours = [t for t in rt.thread_ids(proc.pid) if rt.thread_name(t, proc.pid) != "Watchdog"]
            assert {os.sched_getscheduler(t) for t in ours} == {os.SCHED_OTHER}
    finally:
        proc.terminate()
        try:
            _, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()  # (by its PID: the Popen object's own process)
            _, err = proc.communicate(timeout=5)
        if s is not None:
            s.close()
    if asked == "fast":
        assert f"{rt.PRIORITY_ENV}: 'fast' is not a real-time priority (an integer 1..99); " \
               "running at normal priority" in err
    assert "Traceback" not in err


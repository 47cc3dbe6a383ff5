"""The recorder and replay against a real Zenoh router on 127.0.0.1."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from pickassist.bus import keys
from pickassist.bus.codec import encode
from pickassist.bus.examples import example
from pickassist.bus.runtime import Service
from pickassist.bus.session import open_session
from pickassist.bus.testing import REPO, wait_until
from pickassist.recording import iter_messages, summary
from pickassist.recording.reader import run_config, scan
from pickassist.recording.recover import recover
from pickassist.recording.replay import replay
from pickassist.recording.writer import RecordingWriter
from services.recorder.recorder import Recorder

pytestmark = pytest.mark.router


def _wait_subscribed(pub, probe_key_counter, timeout_s=10.0):
    """Publish probes until the recorder has seen one (subscriptions take a moment to propagate)."""
    seq = 0
    deadline = time.monotonic() + timeout_s
    while probe_key_counter() == 0 and time.monotonic() < deadline:
        pub.publish({"stamp_ns": time.time_ns(), "service": "probe", "level": "info", "code": "probe",
                     "message": "probe", "seq": seq})
        seq += 1
        time.sleep(0.02)
    assert probe_key_counter() > 0, "recorder never saw the probe"


def test_recorder_records_every_message_with_times_and_metadata(zenoh_router, tmp_path):
    cfg = zenoh_router.client_config()
    rec = Recorder(tmp_path / "run.mcap", cfg, metadata={"seeds": {"world": 1}})
    pub_svc = Service("src", cfg, namespace="cellA")
    hands = pub_svc.publisher("hand_observation", side="right")
    plan = pub_svc.publisher("robot_plan")
    probe = pub_svc.publisher("diagnostic", service="probe")
    try:
        rec.start()
        pub_svc.start()
        _wait_subscribed(probe, lambda: rec.writer.counts.get("cellA/diag/probe", 0))
        stamps = []
        for i in range(200):
            m = example("hand_observation", seq=i, stamp_ns=1_000 + i)
            stamps.append(m["stamp_ns"])
            assert hands.publish(m)
            if i % 20 == 0:
                assert plan.publish(example("robot_plan", seq=i // 20))
        # both keys: under load the last plans may come after the last hand sample
        assert wait_until(lambda: rec.writer.counts.get("cellA/hands/right", 0) == 200
                          and rec.writer.counts.get("cellA/plan/robot", 0) == 10, 10)
    finally:
        pub_svc.stop()
        rec.stop()
    s = summary(rec.path)
    assert s["complete"]
    got = list(iter_messages(rec.path, keys=["cellA/hands/right"]))
    assert [m.message["seq"] for m in got] == list(range(200))
    assert [m.publish_time_ns for m in got] == stamps  # publish time = stamp_ns
    assert all(abs(m.log_time_ns - time.time_ns()) < 120e9 for m in got)  # log time = receive (wall) time
    assert len(list(iter_messages(rec.path, keys=["cellA/plan/robot"]))) == 10
    meta = run_config(rec.path)
    assert meta["seeds"] == {"world": 1} and meta["zenoh_config"]["mode"] == "client"


def test_the_recording_is_complete_before_the_session_closes(zenoh_router, tmp_path):
    """A stop whose Zenoh session close hangs (until the launcher's SIGKILL, in a cell run)
    costs the recording nothing: what came in before the stop is written and the file
    closed, footer and all, before the session is closed."""
    import threading

    cfg = zenoh_router.client_config()
    rec = Recorder(tmp_path / "run.mcap", cfg)
    pub_svc = Service("src", cfg)
    hands = pub_svc.publisher("hand_observation", side="right")
    probe = pub_svc.publisher("diagnostic", service="probe")
    release = threading.Event()
    try:
        rec.start()
        pub_svc.start()
        _wait_subscribed(probe, lambda: rec.writer.counts.get("diag/probe", 0))
        for i in range(300):
            assert hands.publish(example("hand_observation", seq=i))
        assert wait_until(lambda: rec.writer.counts.get("hands/right", 0) == 300, 10)
        class HangingClose:  # the session, but its close waits for `release`
            def __init__(self, session):
                self._session = session

            def __getattr__(self, name):
                return getattr(self._session, name)

            def close(self):
                release.wait(30)
                self._session.close()

        rec.service.session = HangingClose(rec.service.session)
        stopper = threading.Thread(target=rec.stop, kwargs={"join_s": 30.0})
        stopper.start()
        assert wait_until(lambda: rec.writer.closed, 10), "the file waited for the session to close"
        assert stopper.is_alive()  # the session's close is still hanging
        s = summary(rec.path)
        assert s["complete"]
        assert [m.message["seq"] for m in iter_messages(rec.path, keys=["hands/right"])] == list(range(300))
        assert not rec._sub.buffer  # nothing taken in before the stop was left unwritten
    finally:
        release.set()
        pub_svc.stop()
        rec.stop()


def test_a_stop_over_a_large_backlog_closes_a_complete_file_within_the_deadline(zenoh_router, tmp_path):
    """The stop's drain wrote every queued message (up to QUEUE_DEPTH, a million): a slow
    writer or a large backlog took it past STOP_DEADLINE_S, whose exit cut the file before
    its summary and footer.  It writes until STOP_DRAIN_S after the stop, closes the file
    and counts the rest as unwritten (run-end metadata, diag/recorder)."""
    from pickassist.bus.runtime import STOP_DEADLINE_S
    from services.recorder.recorder import STOP_DRAIN_S

    rec = Recorder(tmp_path / "run.mcap", zenoh_router.client_config())
    payload = encode("hand_observation", example("hand_observation", seq=0))
    write = rec.writer.write

    def slow_write(*args, **kwargs):  # ~1 ms a message: 6000 would take over 6 s
        time.sleep(0.001)
        write(*args, **kwargs)

    n = 6000
    try:
        rec.start()
        rec.writer.write = slow_write
        for _ in range(n):  # queued, as the pump thread queues what Zenoh received
            rec._sub.buffer.append((time.time_ns(), "hands/right", payload))
        t0 = time.monotonic()
        rec.stop(join_s=20.0)
        took = time.monotonic() - t0
    finally:
        rec.stop()
    assert STOP_DRAIN_S <= took < STOP_DEADLINE_S - 0.5, took
    s = summary(rec.path)
    assert s["complete"], s["problem"]
    unwritten = int(s["metadata"]["pickassist.run_end"]["unwritten"])
    assert unwritten > 0 and s["messages"] == rec.writer.message_count
    assert rec.writer.message_count + unwritten == n
    assert rec.service.counters.per_key[rec.service._diag_pub.key].published == 1  # reported


RECORDER_CMD = [sys.executable, "-m", "services.recorder", "--flush-interval", "0.5", "--seed", "world=7"]


def test_recorder_sigkill_loses_at_most_the_last_flush(zenoh_router, tmp_path):
    """Messages flow at ~300/s; we ask the recorder how many it has received (R), keep
    publishing for 1.5 s (three flush intervals), then SIGKILL it.  The first R messages
    were received well before the last flush, so all of them must read back."""
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cfg = zenoh_router.client_config()
    pub_svc = Service("src", cfg)
    hands = pub_svc.publisher("hand_observation", side="right")
    probe = pub_svc.publisher("hand_observation", side="left")
    s = None

    def status():
        replies = list(s.get(keys.status_key("recorder"), timeout=2))
        return json.loads(replies[0].ok.payload.to_bytes()) if replies and replies[0].ok else {}

    def publish_for(seconds, start):
        i, end = start, time.monotonic() + seconds
        while time.monotonic() < end:
            hands.publish(example("hand_observation", seq=i))
            i += 1
            time.sleep(0.003)
        return i

    proc = subprocess.Popen(RECORDER_CMD + ["--connect", zenoh_router.endpoint, "-o", str(path)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        pub_svc.start()
        s = open_session(cfg, wait_s=5)
        assert json.loads(proc.stdout.readline())["recording"] == str(path)
        assert wait_until(lambda: probe.publish(example("hand_observation")) and status().get("in", 0) > 0, 15, 0.1)
        i = publish_for(1.0, 0)
        received = status()["per_key"].get("hands/right", {}).get("received", 0)
        assert received > 50
        publish_for(1.5, i)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
        pub_svc.stop()
        if s is not None:
            s.close()
    res = scan(path)
    assert not res.complete, "a killed recorder leaves no footer"
    got = {m.message["seq"] for m in iter_messages(path, keys=["hands/right"]) if m.message}
    missing = [k for k in range(received) if k not in got]
    assert not missing, f"{len(missing)} of {received} messages received before the last flush are missing"
    assert run_config(path)["seeds"] == {"world": 7}
    info = recover(path)
    assert summary(path)["complete"] and info["messages"] == len(res.messages)
    assert {m.message["seq"] for m in iter_messages(path, keys=["hands/right"])} == got


def test_replay_through_router_keeps_order_and_spacing(zenoh_router, tmp_path):
    path = tmp_path / "src.mcap"
    w = RecordingWriter(path)
    t0 = time.time_ns()
    for i in range(20):
        w.write("cellB/hands/right", encode("hand_observation", example("hand_observation", seq=i)),
                t0 + i * 20_000_000)
    w.close()
    cfg = zenoh_router.client_config()
    got = []
    sub = Service("sink", cfg, namespace="cellB")
    sub.subscribe("hand_observation", lambda m, k: got.append((m["seq"], time.monotonic())), latest=False)
    sub.start()
    s = open_session(cfg, wait_s=5)
    try:
        pub = s.declare_publisher("cellB/hands/right")
        assert wait_until(lambda: pub.put(b"\xc1") or sub.counters.per_key["cellB/hands/right"].rejected > 0, 10)
        start: list[float] = []  # the replay's own clock: its first reading is its start
        put_at: list[float] = []

        def clock():
            now = time.monotonic()
            if not start:
                start.append(now)
            return now

        def put(key, payload):
            put_at.append(time.monotonic())
            s.put(key, payload)

        stats = replay(path, put, rate=1.0, clock=clock)
        assert stats["messages"] == 20
        assert wait_until(lambda: len(got) == 20, 5)
    finally:
        sub.stop()
        s.close()
    assert [g[0] for g in got] == list(range(20))
    # The recorded spacing is kept: no message is put before its offset from the replay's
    # start (20 ms apart), so the last arrives 0.38 s after it at the earliest.  How much
    # later is this machine's load (the schedule itself, late or not, is checked on a
    # stand-in clock in test_recording_files.py).
    offsets = [i * 0.020 for i in range(20)]
    assert all(t - start[0] >= off - 1e-6 for t, off in zip(put_at, offsets)), [t - start[0] for t in put_at]
    assert got[-1][1] - start[0] >= offsets[-1] - 1e-6


def test_an_existing_out_file_is_refused_unless_forced_and_default_names_never_collide(tmp_path, monkeypatch):
    """``record --out`` on a file that exists (a run recorded before) is refused, naming
    it, without connecting; ``--force`` takes it.  Default names get ``-2``, ``-3``
    within one second (a recorder restarted at once), so no run overwrites another."""
    import argparse

    from pickassist.errors import UserError
    from services.recorder.recorder import add_arguments, default_path, from_args

    old = tmp_path / "run.mcap"
    old.write_bytes(b"a run recorded before")
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    with pytest.raises(UserError, match="run.mcap exists: give another file, or --force"):
        from_args(ap.parse_args(["--out", str(old), "--connect", "tcp/127.0.0.1:9"]))
    assert old.read_bytes() == b"a run recorded before"
    import datetime
    import types

    import services.recorder.recorder as recorder_module

    class Frozen(datetime.datetime):  # both names in the same second
        @classmethod
        def now(cls, tz=None):
            return datetime.datetime(2026, 12, 23, 12, 0, 0, tzinfo=tz)

    monkeypatch.setattr(recorder_module, "_dt", types.SimpleNamespace(datetime=Frozen, timezone=datetime.timezone))
    first = default_path(tmp_path)
    first.write_bytes(b"")
    second = default_path(tmp_path)
    assert first.name == "all-20261223-120000.mcap" and second.name == "all-20261223-120000-2.mcap"
    from pickassist.cell import CellOptions, service_args

    assert service_args("recorder", CellOptions(record_file=str(old)))[:3] == ["--out", str(old), "--next-free"]


def test_next_free_goes_on_beside_an_existing_out_file_and_the_parts_are_found_in_order(tmp_path):
    """``--next-free`` (the launcher's restarted recorder) writes ``run-2.mcap``, then
    ``run-3.mcap``, and never touches ``run.mcap``; ``recording_parts`` lists them in the
    order written, and only those (not another run's ``runs-2.mcap``, nor a part after a gap)."""
    import argparse

    from pickassist.errors import UserError
    from pickassist.recording.reader import recording_parts
    from services.recorder.recorder import add_arguments, from_args

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    run = tmp_path / "run.mcap"
    assert recording_parts(run) == [run]
    run.write_bytes(b"the first part")
    argv = ["--out", str(run), "--next-free", "--connect", "tcp/127.0.0.1:9"]
    assert from_args(ap.parse_args(argv)).path == tmp_path / "run-2.mcap"  # the recorder opens its file
    assert from_args(ap.parse_args(argv)).path == tmp_path / "run-3.mcap"
    assert run.read_bytes() == b"the first part"
    (tmp_path / "runs-2.mcap").write_bytes(b"")
    (tmp_path / "run-5.mcap").write_bytes(b"")  # after a gap: not a part of this run
    assert recording_parts(run) == [run, tmp_path / "run-2.mcap", tmp_path / "run-3.mcap"]
    with pytest.raises(SystemExit):  # both at once make no sense
        ap.parse_args(["--out", str(run), "--next-free", "--force"])
    with pytest.raises(UserError, match="run.mcap exists"):
        from_args(ap.parse_args(["--out", str(run), "--connect", "tcp/127.0.0.1:9"]))


def test_an_unwritable_out_or_dir_is_an_error_naming_the_file(tmp_path, lock_folder, capsys):
    """A PermissionError traceback before, from the recorder and from ``pickassist record``."""
    import argparse

    from pickassist.cli import main as cli_main
    from pickassist.errors import UserError
    from services.recorder.recorder import add_arguments, from_args
    from services.recorder.recorder import main as recorder_main

    ro = lock_folder(tmp_path)
    ap = argparse.ArgumentParser()
    add_arguments(ap)
    for argv in (["--out", str(ro / "x.mcap")], ["--dir", str(ro)]):
        with pytest.raises(UserError, match=rf"{ro}(/\S+\.mcap)?: cannot write in {ro} \("):
            from_args(ap.parse_args(argv + ["--connect", "tcp/127.0.0.1:9"]))
        assert recorder_main(argv + ["--connect", "tcp/127.0.0.1:9"]) == 2
        assert "recorder: error: " in capsys.readouterr().err
    assert cli_main(["record", "-o", str(ro / "x.mcap"), "--connect", "tcp/127.0.0.1:9"]) == 2
    assert f"pickassist record: error: --out {ro / 'x.mcap'}: cannot write in {ro} (" in capsys.readouterr().err
    assert list(ro.iterdir()) == []


def test_a_recorder_that_never_connects_leaves_no_file_to_block_the_retry(tmp_path, zenoh_port):
    """``record -o X`` with a bad configuration, or stopped while no router answered, left
    an empty X behind; the retry was then refused ("X exists")."""
    from pickassist.bus.session import client_config
    from pickassist.errors import UserError

    out = tmp_path / "run.mcap"
    with pytest.raises(UserError, match="unknown variant `bogus`"):
        Recorder(out, dict(client_config(zenoh_port), mode="bogus")).run(install_signals=False)
    assert not out.exists()
    rec = Recorder(out, client_config(zenoh_port)).start(wait_ready_s=None)  # no router on that port
    time.sleep(0.3)
    assert out.exists()  # opened before connecting: a bad path is refused at once
    rec.stop()
    assert not out.exists()


def test_the_recorder_refuses_a_binary_run_config_and_a_session_zenoh_refuses_in_one_line(tmp_path, capfd):
    """A UnicodeDecodeError traceback for the first; for the second a UserError traceback
    from run(), outside the recorder main's handling (a listening port in use)."""
    import socket

    from services.recorder.recorder import main as recorder_main

    binary = tmp_path / "run.json5"
    binary.write_bytes(b"\x89MCAP0\r\n\x00\xff")
    assert recorder_main(["--out", str(tmp_path / "a.mcap"), "--run-config", str(binary),
                          "--connect", "tcp/127.0.0.1:9"]) == 2
    assert f"recorder: error: --run-config {binary}: not UTF-8 text" in capfd.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = tmp_path / "peer.json5"
        cfg.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:%d"]}, '
                       'scouting: {multicast: {enabled: false}}}' % taken.getsockname()[1])
        assert recorder_main(["--out", str(tmp_path / "b.mcap"), "--config", str(cfg)]) == 2
    err = capfd.readouterr().err
    assert "recorder: error: cannot open Zenoh session" in err and "Traceback" not in err
    assert not (tmp_path / "b.mcap").exists()


@pytest.mark.parametrize("argv, expected", [
    # json5's own words were "<string>:1 Unexpected "h" at column 1"
    (["--run-config", "{text}"], "--run-config {text}: line 1, column 1: not valid JSON5 (Unexpected \"h\")"),
    (["--run-config", "{bad}"], "--run-config {bad}: line 3, column 14: not valid JSON5 (Unexpected \",\")"),
    # the last one was kept without a word
    (["--seed", "cell=1", "--seed", "world=2", "--seed", "cell=2"],
     "--seed 'cell' given twice ('cell=1' and 'cell=2'): give each name once"),
    (["--meta", "site=a", "--meta", "site=b"], "--meta 'site' given twice ('site=a' and 'site=b'): give each name once"),
])
def test_a_bad_run_config_or_a_repeated_seed_is_refused_naming_where(tmp_path, capsys, argv, expected):
    from services.recorder.recorder import main as recorder_main

    (tmp_path / "text.txt").write_text("hello\n")
    (tmp_path / "bad.json5").write_text("{\n  seeds: {world: 3},\n  bad: [1, 2,, 3]\n}\n")
    fill = {"text": str(tmp_path / "text.txt"), "bad": str(tmp_path / "bad.json5")}
    assert recorder_main(["--out", str(tmp_path / "a.mcap"), "--connect", "tcp/127.0.0.1:9"]
                         + [a.format(**fill) for a in argv]) == 2
    assert f"recorder: error: {expected.format(**fill)}" in capsys.readouterr().err
    assert not (tmp_path / "a.mcap").exists()

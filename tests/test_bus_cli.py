"""``pickassist record/replay/topics/echo/hz/info/export`` (live ones against a real router)."""

from __future__ import annotations

import json
import shutil
import threading
import time

import pytest

from pickassist.bus.codec import encode
from pickassist.bus.examples import example
from pickassist.bus.runtime import Service
from pickassist.cli import main
from pickassist.cli.bus_cmds import parse_token
from pickassist.recording import iter_messages, summary
from pickassist.recording.writer import RecordingWriter


def _file(path, n=10):
    w = RecordingWriter(path, {"seeds": {"world": 5}})
    for i in range(n):
        w.write("hands/right", encode("hand_observation", example("hand_observation", seq=i)), 1_000 + i * 10_000_000)
        if i == n // 2:
            w.flush()
    return w


def test_info_export_and_recover(tmp_path, capsys):
    w = _file(tmp_path / "a.mcap")
    w._file.flush()
    shutil.copy(tmp_path / "a.mcap", tmp_path / "cut.mcap")
    w.close()
    assert main(["info", str(tmp_path / "a.mcap"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["messages"] == 10 and info["channels"][0]["key"] == "hands/right" and info["complete"]
    assert main(["info", str(tmp_path / "a.mcap")]) == 0
    out = capsys.readouterr().out
    assert "hands/right" in out and "pickassist.hand_observation" in out and "seeds" in out
    assert main(["info", str(tmp_path / "cut.mcap")]) == 0
    assert "record recover" in capsys.readouterr().out
    assert main(["record", "recover", str(tmp_path / "cut.mcap")]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["messages"] == 6 and summary(tmp_path / "cut.mcap")["complete"]
    assert main(["export", str(tmp_path / "a.mcap"), str(tmp_path / "a.json.mcap")]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == 10
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "a.mcap"), "--rate", "0"]) == 2


def test_token_parsing():
    assert parse_token("pickassist/alive/tracker") == ("alive", "", "tracker", None)
    assert parse_token("c1/pickassist/pub/tracker/hands/right") == ("pub", "c1", "tracker", "hands/right")
    assert parse_token("hands/right") is None


def _publishing(cfg, key_side="right", period=0.01, namespace=None):
    svc = Service("talker", cfg, namespace=namespace)
    pub = svc.publisher("hand_observation", side=key_side)
    seq = iter(range(10**9))
    svc.every(period, lambda: pub.publish(example("hand_observation", seq=next(seq))))
    svc.start()
    return svc


@pytest.mark.router
def test_echo_hz_topics_live(zenoh_router, capsys):
    svc = _publishing(zenoh_router.client_config(), namespace="c1")
    try:
        ep = ["--connect", zenoh_router.endpoint]
        assert main(["echo", "c1/hands/right", "--count", "3", "--duration", "10", "--json"] + ep) == 0
        lines = capsys.readouterr().out.strip().splitlines()
        assert len(lines) == 3
        first = json.loads(lines[0])
        assert first["key"] == "c1/hands/right" and first["msg"]["side"] == "right"
        assert main(["echo", "c1/hands/*", "--count", "1", "--duration", "10"] + ep) == 0
        assert capsys.readouterr().out.startswith("c1/hands/right: {")
        assert main(["hz", "c1/hands/right", "--count", "2", "--json"] + ep) == 0
        reports = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
        assert len(reports) == 2 and 40 < reports[-1]["rate_hz"] < 130  # timer at 100 Hz
        assert main(["topics", "--json", "--duration", "1"] + ep) == 0
        res = json.loads(capsys.readouterr().out)
        row = [r for r in res["topics"] if r["key"] == "c1/hands/right"][0]
        assert row["publishers"] == ["talker"] and row["msg_type"] == "hand_observation" and row["rate_hz"] > 20
        assert "c1/talker" in res["services"]
        assert main(["topics", "--duration", "0.5"] + ep) == 0
        assert "c1/hands/right" in capsys.readouterr().out
    finally:
        svc.stop()


@pytest.mark.router
def test_record_and_replay_commands(zenoh_router, tmp_path, capsys):
    src = tmp_path / "src.mcap"
    _file(src, n=20).close()
    out = tmp_path / "rec.mcap"
    ep = ["--connect", zenoh_router.endpoint]
    rc: list = []
    t = threading.Thread(target=lambda: rc.append(main(["record", "-o", str(out), "--namespace", "ns2"] + ep[:2])))
    # The record command runs the recorder in the foreground; stop it through its service.
    import services.recorder.recorder as recmod
    made: list = []
    orig = recmod.Recorder.__init__

    def spy(self, *a, **k):
        orig(self, *a, **k)
        made.append(self)

    recmod.Recorder.__init__ = spy
    try:
        t.start()
        assert _until(lambda: made and made[0].service.running, 10)
        time.sleep(0.5)
        assert main(["replay", str(src), "--rate", "max", "--namespace", "ns2"] + ep) == 0
        assert _until(lambda: made[0].writer.counts.get("ns2/hands/right", 0) == 20, 10)
        made[0].service.stop()
        t.join(10)
    finally:
        recmod.Recorder.__init__ = orig
    assert rc == [0]
    got = [m.message["seq"] for m in iter_messages(out)]
    assert got == list(range(20))


def _until(pred, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return bool(pred())


def test_replay_refuses_a_missing_or_non_mcap_file_before_connecting(tmp_path, capsys):
    """No router runs here: the file is checked first, so the error names the file."""
    assert main(["replay", str(tmp_path / "missing.mcap"), "--wait", "0.1"]) == 2
    assert "missing.mcap not found" in capsys.readouterr().err
    (tmp_path / "notes.mcap").write_text("not a recording\n")
    assert main(["replay", str(tmp_path / "notes.mcap"), "--wait", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "notes.mcap: not an MCAP recording" in err and "router" not in err


@pytest.mark.parametrize("argv, expected", [
    (["echo", "a//b"], "argument key: 'a//b' is not a key expression: Invalid Key Expr `a//b`: empty chunks"),
    (["echo", ""], "argument key: '' is not a key expression"),
    (["hz", "hands/right?x"], "argument key: 'hands/right?x' is not a key expression"),
    (["replay", "run.mcap", "--keys", "hands/*", "a#b"], "argument --keys: 'a#b' is not a key expression"),
    (["hz", "hands/right", "--window", "0"], "argument --window: must be over 0, got '0'"),
    (["hz", "hands/right", "--duration", "-1"], "argument --duration: must be over 0, got '-1'"),
    (["echo", "hands/right", "--count", "x"], "argument --count: expected a whole number, got 'x'"),
    (["topics", "--wait", "0"], "argument --wait: must be over 0, got '0'"),
])
def test_bad_keys_and_numbers_are_usage_errors_before_connecting(capsys, argv, expected):
    """Zenoh refused these key expressions with a ZError traceback at subscription, and
    ``hz --window 0`` failed formatting its first report; nothing connects now."""
    with pytest.raises(SystemExit) as e:
        main(argv + ["--connect", "tcp/127.0.0.1:9", "--wait", "0.1"] if argv[0] != "topics" else argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert f"pickassist {argv[0]}: error: {expected}" in err and "Traceback" not in err


def test_a_rate_of_one_message_so_far_has_no_interval():
    """``hz`` on a key that has sent one message: no interval yet, reported as none (it
    printed min/max of None and failed)."""
    from pickassist.cli.bus_cmds import _rate_stats

    assert _rate_stats([])["window"] == 0 and _rate_stats([1.0])["window"] == 0
    st = _rate_stats([1.0, 1.5, 2.5])
    assert st["window"] == 2 and st["rate_hz"] == pytest.approx(1 / 0.75, abs=1e-3) and st["min_s"] == 0.5

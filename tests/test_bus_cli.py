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
    out, err = capsys.readouterr()
    # (the size varies with the git revision stored in the file: "+dirty" or not)
    assert f"damaged:   cut off at byte {(tmp_path / 'cut.mcap').stat().st_size}, before its footer" in out
    assert f"warning: {tmp_path / 'cut.mcap'} is damaged" in err and "record recover" in err
    cut = (tmp_path / "cut.mcap").read_bytes()
    assert main(["record", "recover", str(tmp_path / "cut.mcap")]) == 0
    out, err = capsys.readouterr()
    rec = json.loads(out)
    assert rec["messages"] == 6 and summary(tmp_path / "cut.mcap")["complete"]
    # as the help says, also for a cut-off file (it was kept only when a chunk failed its CRC)
    assert f"the damaged original is kept as {tmp_path / 'cut.mcap.damaged'}" in err
    assert (tmp_path / "cut.mcap.damaged").read_bytes() == cut
    whole = (tmp_path / "a.mcap").read_bytes()
    assert main(["record", "recover", str(tmp_path / "a.mcap")]) == 0  # was rewritten
    out, err = capsys.readouterr()
    assert json.loads(out)["rewritten"] is False and (tmp_path / "a.mcap").read_bytes() == whole
    assert (f"pickassist record: warning: {tmp_path / 'a.mcap'} is complete and undamaged: nothing to recover; "
            "it is left as it is") in err
    assert main(["export", str(tmp_path / "a.mcap"), str(tmp_path / "a.json.mcap")]) == 0
    assert json.loads(capsys.readouterr().out)["messages"] == 10
    assert main(["info", str(tmp_path / "missing.mcap")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "a.mcap"), "--rate", "0"]) == 2


def test_token_parsing():
    assert parse_token("pickassist/alive/tracker") == ("alive", "", "tracker", None)
    assert parse_token("c1/pickassist/pub/tracker/hands/right") == ("pub", "c1", "tracker", "hands/right")
    assert parse_token("hands/right") is None


def _publishing(cfg, key_side="right", period=0.01, namespace=None, sent=None):
    """A talker publishing on a timer; ``sent`` gets each publish's ``time.monotonic()``."""
    svc = Service("talker", cfg, namespace=namespace)
    pub = svc.publisher("hand_observation", side=key_side)
    seq = iter(range(10**9))

    def tick():
        pub.publish(example("hand_observation", seq=next(seq)))
        if sent is not None:
            sent.append(time.monotonic())
    svc.every(period, tick)
    svc.start()
    return svc


def _sent_between(sent, t0, t1):
    """(count, rate in Hz) of the talker's publishes between t0 and t1."""
    ts = [t for t in list(sent) if t0 <= t <= t1]
    return len(ts), (len(ts) - 1) / (ts[-1] - ts[0]) if len(ts) > 1 else 0.0


@pytest.mark.router
def test_echo_hz_topics_live(zenoh_router, capsys):
    sent: list[float] = []
    svc = _publishing(zenoh_router.client_config(), namespace="c1", sent=sent)
    try:
        ep = ["--connect", zenoh_router.endpoint]
        assert main(["echo", "c1/hands/right", "--count", "3", "--duration", "10", "--json"] + ep) == 0
        lines = capsys.readouterr().out.strip().splitlines()
        assert len(lines) == 3
        first = json.loads(lines[0])
        assert first["key"] == "c1/hands/right" and first["msg"]["side"] == "right"
        assert main(["echo", "c1/hands/*", "--count", "1", "--duration", "10"] + ep) == 0
        assert capsys.readouterr().out.startswith("c1/hands/right: {")
        # The rates reported are checked against what the talker really sent meanwhile
        # (its timer runs at 100 Hz on an idle machine, slower on a loaded one), so they
        # hold at any load: hz's is the receive rate of the messages it got, all of them
        # in its 1000-interval window.
        t0 = time.monotonic()
        assert main(["hz", "c1/hands/right", "--count", "2", "--json"] + ep) == 0
        t1 = time.monotonic()
        n_sent, talker_hz = _sent_between(sent, t0, t1)
        reports = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
        assert len(reports) == 2, reports
        last = reports[-1]
        assert 10 < last["window"] + 1 <= n_sent, (last, n_sent)
        assert abs(last["rate_hz"] / talker_hz - 1) < 0.25, (last, talker_hz)
        # min_s and max_s are receive intervals in seconds: the talker's own mean send
        # interval lies between them, and no interval is longer than hz ran
        assert last["min_s"] <= 1 / talker_hz <= last["max_s"], (last, talker_hz)
        assert last["max_s"] < t1 - t0, (last, t1 - t0)
        # topics counts what it got over --duration (and while it asked for the tokens)
        t0 = time.monotonic()
        assert main(["topics", "--json", "--duration", "1"] + ep) == 0
        n_sent, talker_hz = _sent_between(sent, t0, time.monotonic())
        res = json.loads(capsys.readouterr().out)
        row = [r for r in res["topics"] if r["key"] == "c1/hands/right"][0]
        assert row["publishers"] == ["talker"] and row["msg_type"] == "hand_observation"
        assert 0.5 * talker_hz <= row["rate_hz"] <= n_sent, (row, talker_hz, n_sent)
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
    prober = Service("probe", zenoh_router.client_config(), namespace="ns2")
    probe = prober.publisher("diagnostic", service="probe")
    prober.start()
    try:
        t.start()
        assert _until(lambda: made and made[0].service.running, 10)
        # the recorder's subscription has reached the router once it records a probe
        seq = 0
        while made[0].writer.counts.get("ns2/diag/probe", 0) == 0 and seq < 500:
            probe.publish({"stamp_ns": time.time_ns(), "service": "probe", "level": "info", "code": "probe",
                           "message": "probe", "seq": seq})
            seq += 1
            time.sleep(0.02)
        assert made[0].writer.counts.get("ns2/diag/probe", 0) > 0, "the recorder never saw a probe"
        assert main(["replay", str(src), "--rate", "max", "--namespace", "ns2"] + ep) == 0
        assert _until(lambda: made[0].writer.counts.get("ns2/hands/right", 0) == 20, 10)
    finally:
        recmod.Recorder.__init__ = orig
        prober.stop()
        if t.is_alive():  # (a recorder made late, after the wait above gave up, is stopped too)
            _until(lambda: made, 10)
            for r in made:
                r.service.stop()
        t.join(10)
    assert not t.is_alive() and rc == [0]
    got = [m.message["seq"] for m in iter_messages(out, keys=["ns2/hands/right"])]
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
    nowhere = ["--connect", "tcp/127.0.0.1:9", "--wait", "0.1"]  # (never the default 7447)
    assert main(["replay", str(tmp_path / "missing.mcap")] + nowhere) == 2
    assert "missing.mcap not found" in capsys.readouterr().err
    (tmp_path / "notes.mcap").write_text("not a recording\n")
    assert main(["replay", str(tmp_path / "notes.mcap")] + nowhere) == 2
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


@pytest.mark.parametrize("rate", ["1e-300", "0", "-1", "5000", "inf", "nan", "fast"])
def test_replay_refuses_a_rate_outside_its_range_before_connecting(tmp_path, capsys, rate):
    """``--rate 1e-300`` was an OverflowError traceback (the wait before the second
    message did not fit a sleep); a rate is now 0.001 to 1000, or max."""
    _file(tmp_path / "a.mcap").close()
    assert main(["replay", str(tmp_path / "a.mcap"), "--rate", rate, "--wait", "0.1",
                 "--connect", "tcp/127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert (f"pickassist replay: error: --rate {rate!r}: give a speed from 0.001 to 1000 (1 = real time), "
            "or 'max' for no waiting") in err and "Traceback" not in err and "router" not in err


def test_a_rate_of_one_message_so_far_has_no_interval():
    """``hz`` on a key that has sent one message: no interval yet, reported as none (it
    printed min/max of None and failed)."""
    from pickassist.cli.bus_cmds import _rate_stats

    assert _rate_stats([])["window"] == 0 and _rate_stats([1.0])["window"] == 0
    st = _rate_stats([1.0, 1.5, 2.5])
    assert st["window"] == 2 and st["rate_hz"] == pytest.approx(1 / 0.75, abs=1e-3) and st["min_s"] == 0.5


def _damage_chunk(path, k):
    """Overwrite 20 bytes in the middle of chunk ``k`` of ``path`` (its CRC then fails);
    returns the chunk's byte offset."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        ci = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[k]
    with open(path, "r+b") as f:
        f.seek(ci.chunk_start_offset + ci.chunk_length // 2)
        f.write(b"\xa5" * 20)
    return ci.chunk_start_offset


def _damaged(tmp_path):
    """``multi.mcap`` (6 chunks) and ``bad.mcap``: the same with its third chunk failing its CRC."""
    w = RecordingWriter(tmp_path / "multi.mcap")
    for i in range(30):
        w.write("hands/right", encode("hand_observation", example("hand_observation", seq=i)), 1_000 + i * 10_000_000)
        if i % 5 == 4:
            w.flush()
    w.close()
    shutil.copy(tmp_path / "multi.mcap", tmp_path / "bad.mcap")
    return tmp_path / "bad.mcap", _damage_chunk(tmp_path / "bad.mcap", 2)


def test_info_and_export_of_a_damaged_recording_warn_and_say_where(tmp_path, capsys):
    """info said nothing of a chunk failing its CRC in a closed file, export wrote the
    damaged chunk's messages and said nothing; both now warn, naming the file, the chunk's
    byte offset and record recover, and go on with the readable messages."""
    bad, offset = _damaged(tmp_path)
    assert main(["info", str(bad), "--json"]) == 0
    out, err = capsys.readouterr()
    info = json.loads(out)
    assert info["messages"] == 25 and info["bad_chunks"] == [{"offset": offset, "reason": "fails its CRC check",
                                                              "messages": 5}]
    warning = (f"warning: {bad} is damaged: the chunk at byte {offset} fails its CRC check (5 messages lost); "
               f"25 messages are readable (pickassist record recover {bad} rewrites it with those)")
    assert warning in err
    assert main(["export", str(bad), str(tmp_path / "x.mcap")]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["messages"] == 25 and "pickassist export: " + warning in err
    assert main(["export", str(bad), str(tmp_path / "x.mcap")]) == 2
    assert "x.mcap exists: give another file, or --force to overwrite it" in capsys.readouterr().err
    assert main(["export", str(bad), str(tmp_path / "x.mcap"), "--force"]) == 0


@pytest.mark.parametrize("content, reason", [
    (b"", "the file is empty (0 bytes): there is no recording in it"),
    ("head20", "no readable message: cut off at byte 20, inside the record that starts at byte 8: "
               "not a complete recording"),
    ("one_bad", "no readable message: the chunk at byte"),
])
def test_a_recording_with_no_readable_message_is_an_error_for_info_replay_export_and_recover(
        tmp_path, capsys, content, reason):
    """info said "unpack requires a buffer of 4 bytes" of a 20-byte file, and exit 0 for an
    empty one; replay published nothing and exit 0, export wrote an empty export, recover
    replaced the file with an empty recording.  Now: exit 2, the file named, nothing written,
    replay before connecting."""
    src = tmp_path / "src.mcap"
    _file(src, n=1).close()  # one chunk
    if content == "head20":
        content = src.read_bytes()[:20]
    elif content == "one_bad":
        shutil.copy(src, tmp_path / "one_bad.mcap")
        _damage_chunk(tmp_path / "one_bad.mcap", 0)
        content = (tmp_path / "one_bad.mcap").read_bytes()
        (tmp_path / "one_bad.mcap").unlink()
    rec = tmp_path / "rec.mcap"
    rec.write_bytes(content)
    for argv in (["info", str(rec)], ["info", str(rec), "--json"], ["export", str(rec), str(tmp_path / "x.mcap")],
                 ["replay", str(rec), "--wait", "0.1", "--connect", "tcp/127.0.0.1:9"]):
        assert main(argv) == 2, argv
        out, err = capsys.readouterr()
        assert f"pickassist {argv[0]}: error: {rec}: {reason}" in err and out == "", argv
    assert main(["record", "recover", str(rec)]) == 2
    assert f"{rec}: nothing to recover: " in capsys.readouterr().err
    assert rec.read_bytes() == content and sorted(p.name for p in tmp_path.iterdir()) == ["rec.mcap", "src.mcap"]


def test_record_recover_onto_an_existing_file_needs_force(tmp_path, capsys):
    """``record recover -o OLD`` replaced OLD (a good recording) silently."""
    bad, offset = _damaged(tmp_path)
    old = tmp_path / "multi.mcap"
    before = old.read_bytes()
    assert main(["record", "recover", str(bad), "-o", str(old)]) == 2
    assert f"-o {old} exists: give another file, or --force to overwrite it" in capsys.readouterr().err
    assert old.read_bytes() == before
    assert main(["record", "recover", str(bad), "-o", str(old), "--force"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["messages"] == 25
    assert f"{bad}: left out the chunk at byte {offset}: it fails its CRC check (5 messages lost)" in err
    assert main(["record", "recover", str(bad)]) == 0  # in place: the original kept beside it
    assert f"the damaged original is kept as {bad}.damaged" in capsys.readouterr().err
    assert summary(bad)["messages"] == 25 and summary(bad)["problem"] is None


def test_a_whole_recording_of_no_messages_is_shown_by_info_but_not_replayed_or_exported(tmp_path, capsys):
    RecordingWriter(tmp_path / "none.mcap").close()  # a recorder that heard nothing
    assert main(["info", str(tmp_path / "none.mcap")]) == 0
    out, err = capsys.readouterr()
    assert "messages:  0" in out and "complete:  yes" in out and err == ""
    for argv in (["export", str(tmp_path / "none.mcap"), str(tmp_path / "x.mcap")],
                 ["replay", str(tmp_path / "none.mcap"), "--wait", "0.1", "--connect", "tcp/127.0.0.1:9"]):
        assert main(argv) == 2
        assert "none.mcap: the recording holds no messages (nothing was recorded)" in capsys.readouterr().err


def _foreign(path, good=False):
    """A recording not made by PickAssist: a ROS-style topic ``/chatter`` (msgpack, so only
    its key is wrong), ``chatter`` in ``cdr``, and with ``good`` a PickAssist hands/right."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="elsewhere")
        ros = w.register_channel("/chatter", "msgpack", 0)
        cdr = w.register_channel("chatter", "cdr", 0)
        hands = w.register_channel("hands/right", "msgpack", 0, {"msg_type": "hand_observation"}) if good else None
        for i in range(5):
            w.add_message(ros, log_time=i * 1000, publish_time=i * 1000, data=b"\x91\x01")
            w.add_message(cdr, log_time=i * 1000 + 1, publish_time=i * 1000, data=b"\x00\x01\x00\x00")
            if good:
                w.add_message(hands, log_time=i * 1000 + 2, publish_time=i * 1000,
                              data=encode("hand_observation", example("hand_observation", seq=i)))
        w.finish()
    return path


def test_a_recording_with_nothing_of_pickassist_in_it_is_refused_not_taken_silently(tmp_path, capsys):
    """A json copy made by export, or a ROS-style recording: export wrote an empty export
    ("messages": 0), replay published every payload (each consumer rejected them) or was a
    ZError traceback at ``/chatter``, regress executor said "subtasks done: none"; all
    exit 0.  Now each is refused, naming the file, the channels and why; nothing written."""
    _file(tmp_path / "a.mcap").close()
    assert main(["export", str(tmp_path / "a.mcap"), str(tmp_path / "copy.mcap")]) == 0
    capsys.readouterr()
    json_copy = "json-encoded, not msgpack (a copy made by `pickassist export`? use the recording it was made from)"
    foreign = _foreign(tmp_path / "ros.mcap")
    no_bus = "no channel holds PickAssist bus messages"
    for argv, expected in [
        (["export", "{copy}", "{x}"], f"{{copy}}: nothing to export: none of its 10 messages is a PickAssist "
                                      f"message: {json_copy}: 'hands/right' (10 messages)"),
        (["export", "{ros}", "{x}"], "'cdr'-encoded, not msgpack: 'chatter' (5 messages)"),
        (["replay", "{copy}"], f"{{copy}}: nothing to replay: {no_bus}: {json_copy}: 'hands/right' (10 messages)"),
        (["replay", "{ros}"], f"{{ros}}: nothing to replay: {no_bus}: not a bus key (Invalid Key Expr `/chatter`"),
        (["replay", "{ros}"], "'cdr'-encoded, not msgpack: 'chatter' (5 messages)"),
        (["regress", "executor", "{copy}"], f"{{copy}}: no executor input in it: none of its task/intent, "
                                            f"plan/robot, grasp/pose, env/obstacle or hands messages is a "
                                            f"PickAssist message: {json_copy}: 'hands/right' (10 messages)"),
        (["regress", "executor", "{ros}"], "{ros}: no executor input in it (no task/intent, plan/robot, "
                                           "grasp/pose, env/obstacle or hands message): not a recording of a cell run"),
    ]:
        fill = {"copy": str(tmp_path / "copy.mcap"), "ros": str(foreign), "x": str(tmp_path / "x.mcap")}
        argv = [a.format(**fill) for a in argv]
        if argv[0] == "replay":
            argv += ["--wait", "0.1", "--connect", "tcp/127.0.0.1:9"]
        assert main(argv) == 2, argv
        out, err = capsys.readouterr()
        assert f"pickassist {argv[0]}: error: " in err and expected.format(**fill) in err, (argv, err)
        assert "Traceback" not in err and "router" not in err and "subtasks done" not in out
    assert not (tmp_path / "x.mcap").exists() and not list(tmp_path.glob("*.exporting"))


def test_replay_keys_that_match_no_channel_are_an_error_or_a_warning(tmp_path, capsys):
    """``--keys nothing/here`` replayed 0 messages, exit 0."""
    _file(tmp_path / "a.mcap").close()
    argv = ["replay", str(tmp_path / "a.mcap"), "--wait", "0.1", "--connect", "tcp/127.0.0.1:9", "--keys"]
    assert main(argv + ["nothing/here"]) == 2
    assert (f"pickassist replay: error: --keys nothing/here: matches no channel of {tmp_path / 'a.mcap'} "
            "(it has 'hands/right')") in capsys.readouterr().err
    assert main(argv + ["nothing/here", "hands/*"]) == 2  # on to connecting (no router here)
    err = capsys.readouterr().err
    assert f"warning: --keys nothing/here: matches no channel of {tmp_path / 'a.mcap'}" in err
    assert "no Zenoh router reachable" in err


@pytest.mark.router
def test_replay_leaves_out_the_channels_that_are_not_bus_messages_and_says_so(zenoh_router, tmp_path, capsys):
    """A recording with PickAssist channels and foreign ones (``/chatter``, which was a
    ZError traceback, and a cdr one): the PickAssist ones are replayed, the others named."""
    src = _foreign(tmp_path / "mixed.mcap", good=True)
    assert main(["replay", str(src), "--rate", "max", "--connect", zenoh_router.endpoint]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["messages"] == 5
    assert (f"pickassist replay: warning: {src}: left out 2 channels that hold no PickAssist bus messages: "
            "not a bus key (Invalid Key Expr `/chatter`") in err
    assert "): '/chatter' (5 messages); 'cdr'-encoded, not msgpack: 'chatter' (5 messages)\n" in err


def test_export_names_the_channels_it_left_out(tmp_path, capsys):
    """Messages left out were only counted ("skipped": 10), without which or why."""
    src = _foreign(tmp_path / "mixed.mcap", good=True)
    assert main(["export", str(src), str(tmp_path / "x.mcap")]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["messages"] == 5 and json.loads(out)["skipped"] == 10
    assert (f"pickassist export: warning: {src}: left out 10 messages that are not PickAssist messages: "
            "no message type for this key: '/chatter' (5 messages); 'cdr'-encoded, not msgpack: 'chatter' "
            "(5 messages)") in err

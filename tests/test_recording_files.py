"""Recording files without Zenoh: writer, reader (Python replay API), recover, replay timing, export."""

from __future__ import annotations

import json
import shutil

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader

from pickassist.bus.codec import encode
from pickassist.bus.examples import example
from pickassist.bus.schemas import schema_bytes
from pickassist.recording import iter_messages, summary
from pickassist.recording.export import export_json
from pickassist.recording.reader import metadata, run_config, scan
from pickassist.recording.recover import recover
from pickassist.recording.replay import remap_namespace, replay
from pickassist.recording.writer import RecordingWriter

T0 = 1_700_000_000_000_000_000


def _write(path, n=30, flush_every=None, close=True):
    """n hand observations + camera frames + one unknown key + one undecodable payload."""
    w = RecordingWriter(path, {"seeds": {"world": 3}, "scenario": "ocwc"})
    sent = []
    for i in range(n):
        stamp = T0 + i * 10_000_000
        hand = example("hand_observation", seq=i, stamp_ns=stamp)
        w.write("cell1/hands/right", encode("hand_observation", hand), log_time_ns=stamp + 1_000_000)
        sent.append(("cell1/hands/right", i, stamp + 1_000_000))
        if i % 10 == 0:
            cam = example("camera_frame", seq=i // 10, stamp_ns=stamp, images=True)
            w.write("cell1/camera/hand/rgbd", encode("camera_frame", cam), log_time_ns=stamp + 500_000)
            sent.append(("cell1/camera/hand/rgbd", i // 10, stamp + 500_000))
        if flush_every and i % flush_every == flush_every - 1:
            w.flush()
    w.write("some/other/key", b"\x93\x01\x02\x03", log_time_ns=T0 + 5)
    w.write("cell1/hands/left", b"\xc1not msgpack", log_time_ns=T0 + 7)
    if close:
        w.close()
    return w, sent


def test_writer_layout_metadata_and_reader_order(tmp_path):
    path = tmp_path / "run.mcap"
    w, sent = _write(path)
    s = summary(path)
    assert s["complete"] and s["messages"] == len(sent) + 2
    ch = {c["key"]: c for c in s["channels"]}
    assert ch["cell1/hands/right"]["count"] == 30 and ch["cell1/camera/hand/rgbd"]["count"] == 3
    assert ch["cell1/hands/right"]["schema"] == "pickassist.hand_observation"
    assert ch["some/other/key"]["schema"] is None and ch["some/other/key"]["msg_type"] is None
    assert all(c["encoding"] == "msgpack" for c in s["channels"])
    with open(path, "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        schemas = {sc.name: sc for sc in summ.schemas.values()}
        assert schemas["pickassist.hand_observation"].encoding == "jsonschema"
        assert schemas["pickassist.hand_observation"].data == schema_bytes("hand_observation")
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
        assert chunks and all(c.compression == "zstd" for c in chunks)
    meta = run_config(path)
    assert meta["seeds"] == {"world": 3} and meta["scenario"] == "ocwc"
    assert meta["git_revision"] and meta["git_revision"] != ""
    assert json.loads(metadata(path)["pickassist.run_end"]["counts"])["cell1/hands/right"] == 30

    msgs = list(iter_messages(path))
    logs = [m.log_time_ns for m in msgs]
    assert logs == sorted(logs)
    hands = [m for m in msgs if m.key == "cell1/hands/right"]
    assert [m.message["seq"] for m in hands] == list(range(30))
    assert all(m.publish_time_ns == m.message["stamp_ns"] for m in hands)
    assert all(m.sequence == m.message["seq"] for m in hands)
    bad = [m for m in msgs if m.key == "cell1/hands/left"][0]
    assert bad.message is None and "msgpack" in bad.error
    assert [m.key for m in iter_messages(path, keys=["*/camera/*/rgbd"])] == ["cell1/camera/hand/rgbd"] * 3
    assert all(m.message for m in iter_messages(path, keys=["cell1/**"], skip_invalid=True))


def test_cut_off_file_reads_back_everything_flushed_and_recovers(tmp_path):
    path = tmp_path / "cut.mcap"
    w, sent = _write(path, n=40, flush_every=10, close=False)
    w._file.flush()
    flushed = 40  # all four flushes happened; the last two writes sit in an open chunk
    # Simulate SIGKILL: the file as it is on disk now, never closed.
    cut = tmp_path / "cut-copy.mcap"
    shutil.copy(path, cut)
    res = scan(cut)
    assert not res.complete and res.problem
    got = [m for m in iter_messages(cut) if m.key == "cell1/hands/right"]
    assert [m.message["seq"] for m in got] == list(range(flushed))
    info = recover(cut)
    assert info["was_complete"] is False and info["messages"] == len(res.messages)
    s = summary(cut)
    assert s["complete"] and s["metadata"]["pickassist.run"]["seeds"] == json.dumps({"world": 3})
    assert [m.message["seq"] for m in iter_messages(cut) if m.key == "cell1/hands/right"] == list(range(flushed))
    w.close()


@settings(max_examples=40, deadline=None)
@given(frac=st.floats(min_value=0.0, max_value=1.0))
def test_truncated_anywhere_never_crashes_and_keeps_whole_chunks(tmp_path_factory, frac):
    d = tmp_path_factory.mktemp("trunc")
    path = d / "full.mcap"
    _write(path, n=30, flush_every=5)
    data = path.read_bytes()
    cut = d / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * frac)])
    try:
        res = scan(cut)
    except Exception as exc:  # only "not an MCAP at all" (cut inside the magic) may raise
        assert len(data) * frac < 16, exc
        return
    seqs = [msgpack.unpackb(m.data)["seq"] for m in res.messages if res.channels[m.channel_id].topic == "cell1/hands/right"]
    assert seqs == list(range(len(seqs))), "messages from whole chunks, in order, none invented"
    out = d / "rec.mcap"
    recover(cut, out)
    assert summary(out)["complete"]


def test_a_file_that_is_no_recording_is_refused_and_left_as_it_is(tmp_path):
    """Recover rewrites a recording in place: handed another file (a log, a rosbag), it
    must refuse it rather than replace it with an empty recording; export must not leave
    a file behind, nor overwrite the recording it reads."""
    from pickassist.errors import UserError

    notes = tmp_path / "notes.mcap"
    notes.write_bytes(b"garbage, not a recording\n")
    for fn in (lambda: recover(notes), lambda: scan(notes), lambda: summary(notes), lambda: list(iter_messages(notes)),
               lambda: export_json(notes, tmp_path / "out.json")):
        with pytest.raises(UserError, match="notes.mcap: not an MCAP recording"):
            fn()
    assert notes.read_bytes() == b"garbage, not a recording\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.mcap"]
    real = tmp_path / "real.mcap"
    _write(real, n=3)
    before = real.read_bytes()
    with pytest.raises(UserError, match="the recording being exported"):
        export_json(real, real)
    assert real.read_bytes() == before
    head = tmp_path / "head.mcap"  # cut off inside the magic: still a (cut-off) recording
    head.write_bytes(before[:4])
    assert not scan(head).complete


def test_replay_spacing_rate_keys_and_namespace(tmp_path):
    path = tmp_path / "r.mcap"
    _write(path, n=10)
    clock = [0.0]
    sleeps: list[float] = []

    def sleep(dt):
        sleeps.append(dt)
        clock[0] += dt

    out: list = []
    stats = replay(path, lambda k, p: out.append((k, p, clock[0])), rate=1.0, sleep=sleep, clock=lambda: clock[0],
                   keys=["cell1/hands/*"])
    hands = [o for o in out if o[0] == "cell1/hands/right"]
    assert len(hands) == 10 and stats["messages"] == 11  # + the undecodable one on hands/left
    times = [t for k, p, t in out]
    logs = [m.log_time_ns for m in iter_messages(path, keys=["cell1/hands/*"], decode=False)]
    assert np.allclose(np.array(times) - times[0], (np.array(logs) - logs[0]) / 1e9)
    assert hands[0][1] == encode("hand_observation", example("hand_observation", 0, T0))  # byte for byte
    out.clear()
    clock[0] = 0.0
    replay(path, lambda k, p: out.append((k, clock[0])), rate=2.0, sleep=sleep, clock=lambda: clock[0])
    assert out[-1][1] == pytest.approx((logs[-1] - min(m.log_time_ns for m in iter_messages(path, decode=False))) / 2e9)
    n_sleeps = len(sleeps)
    replay(path, lambda k, p: None, rate=None, sleep=sleep, clock=lambda: clock[0])
    assert len(sleeps) == n_sleeps, "rate max never sleeps"
    assert remap_namespace("cell1/hands/right", "cell9") == "cell9/hands/right"
    assert remap_namespace("hands/right", "x/y") == "x/y/hands/right"
    assert remap_namespace("cell1/hands/right", "") == "hands/right"


def test_export_json_copy_for_foxglove(tmp_path):
    src = tmp_path / "r.mcap"
    _write(src, n=10)
    msg = example("robot_plan", seq=0, stamp_ns=T0)
    w = RecordingWriter(tmp_path / "plan.mcap")
    w.write("plan/robot", encode("robot_plan", msg), T0)
    w.close()
    dst = tmp_path / "out" / "r.json.mcap"
    stats = export_json(src, dst)
    assert stats["messages"] == 11 and stats["skipped"] == 2  # unknown key and bad payload left out
    with open(dst, "rb") as f:
        reader = make_reader(f)
        topics = set()
        for schema, channel, m in reader.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            doc = json.loads(m.data)
            topics.add(channel.topic)
            if channel.topic == "cell1/hands/right":
                assert doc["side"] == "right" and m.publish_time == doc["stamp_ns"]
            if channel.topic.endswith("/color"):
                assert schema.name == "foxglove.CompressedImage" and doc["format"] == "jpeg"
    assert {"cell1/hands/right", "cell1/camera/hand/rgbd", "cell1/camera/hand/rgbd/color",
            "cell1/camera/hand/rgbd/depth"} <= topics
    export_json(tmp_path / "plan.mcap", tmp_path / "plan.json.mcap")
    with open(tmp_path / "plan.json.mcap", "rb") as f:
        (_, _, m), = list(make_reader(f).iter_messages())
        doc = json.loads(m.data)
        assert np.allclose(doc["positions"], np.frombuffer(msg["positions"]["data"]).reshape(5, 3))

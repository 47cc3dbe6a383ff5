"""Recording files without Zenoh: writer, reader (Python replay API), recover, replay timing, export."""

from __future__ import annotations

import json
import re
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
from pickassist.errors import UserError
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
    if not res.messages:  # nothing to recover: refused, the file left as it is, nothing written
        with pytest.raises(UserError, match="cut.mcap: nothing to recover: .*; the file is left as it is"):
            recover(cut, out)
        assert cut.read_bytes() == data[: int(len(data) * frac)] and not out.exists()
        return
    if not recover(cut, out)["rewritten"]:  # the whole file: nothing to recover, nothing written
        assert not res.damaged and not out.exists()
        return
    assert summary(out)["complete"]


def test_a_file_that_is_no_recording_is_refused_and_left_as_it_is(tmp_path):
    """Recover rewrites a recording in place: handed another file (a log, a rosbag), it
    must refuse it rather than replace it with an empty recording; export must not leave
    a file behind, nor overwrite the recording it reads."""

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
    assert [(c["key"], c["messages"]) for c in stats["left_out"]] == [("some/other/key", 1), ("cell1/hands/left", 1)]
    assert stats["left_out"][0]["reason"] == "no message type for this key"
    # the copy is no PickAssist recording: exported again, nothing of it decodes (it was an
    # export of 0 messages)
    with pytest.raises(UserError, match=r"r.json.mcap: nothing to export: none of its 13 messages is a PickAssist "
                                        r"message: json-encoded, not msgpack \(a copy made by `pickassist export`"):
        export_json(dst, tmp_path / "again.mcap")
    assert not (tmp_path / "again.mcap").exists()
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


def _damage_chunk(path, k):
    """Overwrite 40 bytes in the middle of chunk ``k`` (its CRC then fails); returns the
    chunk's byte offset."""
    with open(path, "rb") as f:
        summ = make_reader(f).get_summary()
    ci = sorted(summ.chunk_indexes, key=lambda c: c.chunk_start_offset)[k]
    with open(path, "r+b") as f:
        f.seek(ci.chunk_start_offset + ci.chunk_length // 2)
        f.write(b"\xa5" * 40)
    return ci.chunk_start_offset


def test_a_chunk_that_fails_its_crc_is_left_out_and_the_chunks_after_it_are_read(tmp_path):
    """The scan stopped at the first chunk failing its CRC (recover then rewrote a 22-chunk
    recording with the 7 chunks before it), and the indexed read used the damaged chunk's
    bytes unchecked; both now leave out that chunk alone and say where it is."""
    path = tmp_path / "run.mcap"
    _write(path, n=40, flush_every=5)
    whole = scan(path)
    assert whole.chunks >= 8 and not whole.damaged
    offset = _damage_chunk(path, 3)
    res = scan(path)
    (bad,) = res.bad_chunks
    assert bad.offset == offset and bad.reason == "fails its CRC check" and bad.messages > 0
    assert res.chunks == whole.chunks - 1 and len(res.messages) == len(whole.messages) - bad.messages
    assert res.problem == f"the chunk at byte {offset} fails its CRC check ({bad.messages} messages lost)"
    assert f"{path} is damaged: the chunk at byte {offset}" in res.warning() and "record recover" in res.warning()
    seqs = [m.message["seq"] for m in iter_messages(path) if m.key == "cell1/hands/right"]
    assert len(seqs) == 40 - 5 and seqs == sorted(seqs) and 39 in seqs, "the chunks after the bad one are read"
    assert replay(path, lambda k, p: None, rate=None)["messages"] == len(res.messages)
    s = summary(path)
    assert s["messages"] == len(res.messages) and s["bad_chunks"] == [{"offset": offset, "reason": bad.reason,
                                                                      "messages": bad.messages}]


def test_recover_keeps_every_readable_message_and_the_damaged_original(tmp_path):
    path = tmp_path / "run.mcap"
    _write(path, n=40, flush_every=5)
    offset = _damage_chunk(path, 3)
    damaged = path.read_bytes()
    readable = len(scan(path).messages)
    info = recover(path)
    assert info["messages"] == readable and info["bad_chunks"][0]["offset"] == offset
    assert info["kept_original"] == str(tmp_path / "run.mcap.damaged")
    assert (tmp_path / "run.mcap.damaged").read_bytes() == damaged, "the original's bytes are kept"
    assert not scan(path).damaged and len(scan(path).messages) == readable
    path.write_bytes(damaged)  # a second recovery would have to overwrite the kept original
    with pytest.raises(UserError, match=r"run.mcap.damaged exists .*give -o OUT"):
        recover(path)
    assert path.read_bytes() == damaged
    assert recover(path, tmp_path / "again.mcap")["kept_original"] is None and path.read_bytes() == damaged


def test_nothing_readable_is_an_error_naming_the_file_and_nothing_is_written(tmp_path):
    """An empty file, one cut off in its header or first chunk, one whose only chunk fails
    its CRC: recover replaced such a file with an empty recording and said exit 0, export
    wrote an empty export; both now refuse, naming the file and what is wrong with it."""
    full = tmp_path / "full.mcap"
    _write(full, n=10)
    data = full.read_bytes()
    one_bad = tmp_path / "one_bad.mcap"
    one_bad.write_bytes(data)
    offset = _damage_chunk(one_bad, 0)
    cases = {"empty.mcap": (b"", "the file is empty (0 bytes)"),
             "head.mcap": (data[:20], "cut off at byte 20, inside the record that starts at byte 8"),
             "one_bad.mcap": (one_bad.read_bytes(), f"the chunk at byte {offset} fails its CRC check")}
    for name, (content, reason) in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(UserError, match=f"{name}: nothing to recover: {re.escape(reason)}"):
            recover(p)
        with pytest.raises(UserError, match=f"{name}: .*{re.escape(reason)}"):
            export_json(p, tmp_path / "out.mcap")
        assert p.read_bytes() == content and not (tmp_path / "out.mcap").exists()
        assert not (tmp_path / f"{name}.recovering").exists()


def test_export_refuses_an_existing_file_unless_forced(tmp_path):
    src = tmp_path / "r.mcap"
    _write(src, n=3)
    old = tmp_path / "old.mcap"
    old.write_bytes(b"an export made before")
    with pytest.raises(UserError, match="old.mcap exists: give another file, or --force to overwrite it"):
        export_json(src, old)
    assert old.read_bytes() == b"an export made before"
    assert export_json(src, old, force=True)["messages"] == 4


def test_an_unwritable_output_is_an_error_naming_it(tmp_path, lock_folder):
    """PermissionError tracebacks before: export (on ``x.mcap.exporting``), recover -o and in
    place, the recording writer."""
    unwritable_dir = tmp_path / "ro"
    unwritable_dir.mkdir()
    _write(unwritable_dir / "cut.mcap", n=3, flush_every=1, close=False)[0]._file.flush()  # to recover in place
    lock_folder(unwritable_dir)
    src = tmp_path / "r.mcap"
    _write(src, n=3)
    with pytest.raises(UserError, match=r"ro/x.mcap: cannot write in \S+/ro \((permission denied|operation not permitted)\)$"):
        export_json(src, unwritable_dir / "x.mcap")
    with pytest.raises(UserError, match=r"ro/x.mcap: cannot write (in \S+ )?\("):
        recover(unwritable_dir / "cut.mcap", unwritable_dir / "x.mcap")  # (a whole src: nothing to write)
    cut = unwritable_dir / "cut.mcap"
    before = cut.read_bytes()
    with pytest.raises(UserError, match=r"ro/cut.mcap: cannot write (in \S+ )?\(.*\); give -o OUT in a folder you can write"):
        recover(cut)
    with pytest.raises(UserError, match=r"ro/w.mcap: cannot write (in \S+ )?\("):
        RecordingWriter(unwritable_dir / "w.mcap")
    assert [p.name for p in unwritable_dir.iterdir()] == ["cut.mcap"] and cut.read_bytes() == before


def _ros_recording(path, n=20):
    """A recording made elsewhere: a ROS profile, an attachment, ``cdr`` messages in two chunks."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=200)
        w.start(profile="ros2", library="elsewhere")
        w.add_attachment(create_time=1, log_time=1, name="calibration.yaml", media_type="text/yaml", data=b"fx: 1\n")
        cid = w.register_channel("chatter", "cdr", w.register_schema("std_msgs/String", "ros2msg", b"string data"))
        for i in range(n):
            w.add_message(cid, log_time=i * 1000, publish_time=i * 1000, data=b"\x00\x01\x00\x00hi" + bytes([i]))
        w.finish()
    return path


def test_recover_in_place_always_keeps_the_original_and_leaves_a_whole_file_alone(tmp_path):
    """The help promised "the damaged original is kept as FILE.damaged", but only a chunk
    failing its CRC kept it: a cut-off file was rewritten with ``kept_original: null``, and a
    complete ROS recording was rewritten, losing its profile and its attachment."""
    run = tmp_path / "run.mcap"
    _write(run, n=40, flush_every=5)
    whole = run.read_bytes()
    info = recover(run)  # complete and undamaged: nothing to recover
    assert info["rewritten"] is False and info["out"] is None and info["kept_original"] is None
    assert run.read_bytes() == whole and sorted(p.name for p in tmp_path.iterdir()) == ["run.mcap"]
    assert recover(run, tmp_path / "copy.mcap")["rewritten"] is False and not (tmp_path / "copy.mcap").exists()

    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole[: len(whole) * 2 // 3])
    info = recover(cut)
    assert info["rewritten"] and info["kept_original"] == str(tmp_path / "cut.mcap.damaged")
    assert (tmp_path / "cut.mcap.damaged").read_bytes() == whole[: len(whole) * 2 // 3]
    assert summary(cut)["complete"]

    ros = _ros_recording(tmp_path / "ros.mcap")
    before = ros.read_bytes()
    assert recover(ros)["rewritten"] is False and ros.read_bytes() == before
    ros.write_bytes(before[:-60])  # its footer and part of its summary lost
    info = recover(ros)
    assert info["rewritten"] and info["messages"] == 20 and info["kept_original"] == str(ros) + ".damaged"
    with open(ros, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        (att,) = list(reader.iter_attachments())
        assert (att.name, att.media_type, att.data) == ("calibration.yaml", "text/yaml", b"fx: 1\n")
        assert len(list(reader.iter_messages())) == 20


def test_the_recorders_stamp_reading_keeps_the_bus_limits():
    """The recorder unpacks whatever anyone puts on ``**`` for its stamp: within the bus
    codec's limits (it had none), and a payload over them is recorded without a stamp."""
    from pickassist.recording.writer import stamp_and_seq

    assert stamp_and_seq(msgpack.packb({"stamp_ns": 5, "seq": 2})) == (5, 2)
    huge_map = msgpack.packb({"stamp_ns": 5, "seq": 2, **{f"k{i}": i for i in range(5000)}})
    assert stamp_and_seq(huge_map) == (None, None)
    with_ext = msgpack.packb({"stamp_ns": 5, "seq": 2, "x": msgpack.ExtType(7, b"\x00")})
    assert stamp_and_seq(with_ext) == (None, None)
    assert stamp_and_seq(b"\xc1") == (None, None)  # not msgpack

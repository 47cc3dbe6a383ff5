"""Replay regression: kept recordings of real scenario runs, replayed through the predictor's core.

The recordings in tests/recordings/ were made by `pickassist regress regenerate` (the
whole cell, `pickassist scenario`); camera frames are left out but for the hand camera's
first 12 and the scene frames of 6 obstacle measurements.  Fed the recorded hand and
obstacle messages, the predictor's core must reproduce every task/intent, predict/human
and plan/robot the predictor published, field for field; fed those frames, the tracker's
core its first 12 hands/right messages and the obstacle's core those 6 env/obstacle ones.
"""

from pathlib import Path

import pytest

from pickassist.cli import main
from pickassist.regression import KEEP_FRAMES, KEEP_OBSTACLE_FRAMES, replay_obstacle, replay_predictor, replay_tracker

RECORDINGS = Path(__file__).parent / "recordings"
FILES = sorted(RECORDINGS.glob("*.mcap"))


@pytest.mark.parametrize("recording", FILES, ids=[f.stem for f in FILES])
def test_recording_replays_exactly(recording):
    r = replay_predictor(recording, RECORDINGS / "model.msgpack")
    assert r.recorded["robot_plan"] > 0, "the recording holds no predictor output"
    assert r.ok, (r.recorded, r.produced, r.mismatches)


def test_a_changed_output_is_caught(tmp_path):
    """Tamper with one recorded plan: the replay must say which one differs."""
    changed = []

    def nudge_first_plan(msg):
        if not changed:
            msg["positions"][-1][2] += 0.01
            changed.append(msg["seq"])

    dst = tmp_path / "tampered.mcap"
    _rewrite(FILES[0], dst, "plan/robot", nudge_first_plan)
    r = replay_predictor(dst, RECORDINGS / "model.msgpack")
    assert not r.ok and any(f"plan/robot seq {changed[0]}" in x and "positions" in x for x in r.mismatches)


@pytest.mark.parametrize("recording", FILES, ids=[f.stem for f in FILES])
def test_tracker_replays_its_first_frames_exactly(recording):
    r = replay_tracker(recording)
    assert r.recorded["hand_observation"] == KEEP_FRAMES, "the recording keeps no hand-camera frames"
    assert r.ok, (r.recorded, r.produced, r.mismatches)


def test_a_changed_frame_is_caught(tmp_path):
    """The hand camera put 1 cm higher in one early frame: that hand sample (and, through
    the tracker's filter, the ones after it) comes out different."""
    def raise_camera(msg):
        if msg["seq"] == 3:
            msg["pose"]["position"][2] += 0.01

    dst = tmp_path / "moved_camera.mcap"
    _rewrite(FILES[0], dst, "camera/hand/rgbd", raise_camera)
    r = replay_tracker(dst)
    assert not r.ok and r.mismatches[0].startswith("hands/right seq 3: fields") and "position" in r.mismatches[0]


@pytest.mark.parametrize("recording", FILES, ids=[f.stem for f in FILES])
def test_obstacle_measures_its_kept_frames_exactly(recording):
    r = replay_obstacle(recording)
    assert r.recorded["obstacle"] == sum(KEEP_OBSTACLE_FRAMES), "the recording keeps no scene frames"
    assert r.ok, (r.recorded, r.produced, r.mismatches)


def test_obstacle_replay_uses_the_named_robot_state(tmp_path):
    """The arm's joints of the robot/state an obstacle message names go into its self
    filter: with them changed the last (arm beside the box) measurements differ."""
    from pickassist.recording.reader import iter_messages

    src = RECORDINGS / "OCWC.mcap"
    obs = sorted((m.message for m in iter_messages(src, keys=("env/obstacle",))), key=lambda o: o["seq"])
    named = {o["inputs"][1]["seq"] for o in obs[-KEEP_OBSTACLE_FRAMES[1]:] if len(o["inputs"]) > 1}
    assert named, "the covering's last obstacle messages name no robot state"

    def swing_base(msg):
        if msg["seq"] in named:
            msg["joints"]["positions"][0] += 1.0

    dst = tmp_path / "swung.mcap"
    _rewrite(src, dst, "robot/state", swing_base)
    r = replay_obstacle(dst, max_mismatches=100)
    assert not r.ok and any(x.startswith("env/obstacle seq") for x in r.mismatches), r.mismatches


def test_regress_check_command(capsys):
    assert main(["regress", "check"]) == 0
    assert "ok" in capsys.readouterr().out


def test_regress_check_fails_on_a_cut_off_an_empty_or_an_outputless_recording(tmp_path, capsys):
    # each of these replayed "ok" before: nothing recorded, nothing replayed, equal
    import shutil

    shutil.copy(RECORDINGS / "model.msgpack", tmp_path / "model.msgpack")
    (tmp_path / "empty.mcap").write_bytes(b"")
    whole = (RECORDINGS / "OCWC.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(whole[:len(whole) // 2])
    _rewrite(RECORDINGS / "OCWC.mcap", tmp_path / "inputs_only.mcap", "camera/*/rgbd", lambda msg: None,
             keep=lambda key: key.startswith("hands/") or key == "env/obstacle")
    assert main(["regress", "check", "--dir", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "empty.mcap: DAMAGED recording" in out and "cut.mcap: DAMAGED recording" in out
    # the predictor's inputs without its outputs: it makes plans the recording lacks; the
    # tracker had no frames kept, so it has nothing to compare
    assert "inputs_only.mcap predictor: DIFFERS" in out and "inputs_only.mcap tracker: NOTHING RECORDED" in out
    assert " ok " not in out


def _rewrite(src, dst, key, change, keep=lambda key: True):
    from pickassist.bus.codec import decode, encode
    from pickassist.recording.reader import iter_messages
    from pickassist.recording.writer import RecordingWriter

    w = RecordingWriter(dst)
    for m in iter_messages(src, decode=False):
        if not keep(m.key):
            continue
        payload = m.payload
        if m.key == key:
            msg = decode(m.msg_type, payload)
            change(msg)
            payload = encode(m.msg_type, msg)
        w.write(m.key, payload, m.log_time_ns, m.publish_time_ns, m.sequence)
    w.close()


def test_the_covering_recording_holds_environment_conditioned_plans(tmp_path):
    """OCWC's outputs are EIProMP (conditioned on the measured box), so the regression
    covers the environment path: a box measured 5 cm taller gives other plans."""
    from pickassist.recording.reader import iter_messages

    src = RECORDINGS / "OCWC.mcap"
    humans = [m.message for m in iter_messages(src, skip_invalid=True) if m.msg_type == "human_prediction"]
    assert humans and all(h["model"] == "eipromp" for h in humans)
    assert all(any(i["key"].endswith("env/obstacle") for i in h["inputs"]) for h in humans)

    def taller(msg):
        msg["size"][2] += 0.05

    dst = tmp_path / "taller_box.mcap"
    _rewrite(src, dst, "env/obstacle", taller)
    r = replay_predictor(dst, RECORDINGS / "model.msgpack", max_mismatches=10_000)
    assert not r.ok and any(x.startswith("plan/robot") and "positions" in x for x in r.mismatches), r.mismatches


def test_regenerate_keeps_no_recording_of_a_run_in_which_a_service_died(tmp_path, monkeypatch, capsys):
    """A run whose recorder (or any service) died has a gap: ``regenerate`` leaves the kept
    recording as it was, says which service died, and exits 1.  (The cell run itself is
    replaced here by its report: what is tested is what regenerate does with it.)"""
    import pickassist.cli.scenario_cmd as scenario_cmd

    kept = tmp_path / "OCWC.mcap"
    kept.write_bytes(FILES[0].read_bytes())
    before = kept.read_bytes()
    monkeypatch.setattr(scenario_cmd, "run_once", lambda task, seed, args, out: {
        "task": task, "service_exits": {"recorder": 1}, "recording": str(out / "run.mcap")})
    rc = main(["regress", "regenerate", "--tasks", "OCWC", "--dir", str(tmp_path),
               "--model", str(RECORDINGS / "model.msgpack")])
    assert rc == 1 and kept.read_bytes() == before
    assert "OCWC: a service died during the run (recorder x1)" in capsys.readouterr().out


def test_regress_names_a_folder_or_a_missing_dir_and_warns_of_a_task_the_model_lacks(tmp_path, capsys):
    """A folder was "no such recording", a missing --dir "no recordings"; repredicting with a
    model without the run's task exited 0 without a word."""
    import msgpack

    assert main(["regress", "executor", str(tmp_path)]) == 2
    assert f"{tmp_path}: is a folder, not a recording" in capsys.readouterr().err
    assert main(["regress", "check", "--dir", str(tmp_path / "nope")]) == 2
    assert f"--dir {tmp_path / 'nope'}: no such folder" in capsys.readouterr().err
    doc = msgpack.unpackb((RECORDINGS / "model.msgpack").read_bytes(), raw=False)
    doc["tasks"] = {k: v for k, v in doc["tasks"].items() if k != "OCWC"}
    lacking = tmp_path / "no_ocwc.msgpack"
    lacking.write_bytes(msgpack.packb(doc, use_bin_type=True))
    assert main(["regress", "executor", str(RECORDINGS / "OCWC.mcap"), "--repredict", str(lacking)]) == 0
    assert f"decided OCWC, which {lacking} has no model of" in capsys.readouterr().err


def test_regenerate_with_the_model_already_in_dir_copies_nothing(tmp_path, monkeypatch, capsys):
    """``--dir D --model D/model.msgpack`` (tests/recordings' own model) was a
    ``shutil.SameFileError`` traceback: the model is there already, nothing to copy."""
    import pickassist.cli.scenario_cmd as scenario_cmd

    model = tmp_path / "model.msgpack"
    model.write_bytes((RECORDINGS / "model.msgpack").read_bytes())
    before = model.read_bytes()
    monkeypatch.setattr(scenario_cmd, "run_once", lambda task, seed, args, out: {
        "task": task, "service_exits": {"world": 1}, "recording": str(out / "run.mcap")})
    rc = main(["regress", "regenerate", "--tasks", "OCWC", "--dir", str(tmp_path), "--model", str(model)])
    out, err = capsys.readouterr()
    assert rc == 1 and "OCWC: a service died during the run (world x1)" in out and "Traceback" not in err
    assert model.read_bytes() == before

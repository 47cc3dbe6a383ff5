"""pickassist/executor_replay.py: a kept cell run's inputs through a fresh executor core."""

from pathlib import Path

import pytest

from pickassist.cli import main
from pickassist.executor_replay import replay_executor

RECORDINGS = Path(__file__).parent / "recordings"


@pytest.mark.slow
def test_the_kept_covering_run_is_done_again_by_the_executor_core():
    """The OCWC recording's intents, plans, boxes, grasps and hands, at their log times:
    the core prepares the cloth, covers, releases, and keeps 2 cm from the true box."""
    r = replay_executor(RECORDINGS / "OCWC.mcap")
    assert r.done() == ["prepare_cloth/PUO", "OCWC/PUO", "OCWC/OC", "OCWC/CO-R"], r.done()
    assert r.min_box_distance is not None and r.min_box_distance >= 0.02
    assert not any(d["code"] in ("protective_stop", "subtask_failed") for d in r.diagnostics)


@pytest.mark.slow
def test_the_motion_into_a_plan_is_checked_until_the_lagging_arm_settles():
    """A covering cell run (OCWC seed 3, 2026-12-17; its executor inputs kept): the arm
    followed its first plan 1.5 times slower, the blend into each newer plan came within
    15 mm of the box and was refused, until one that ended 0.13 s later was taken with the
    arm far behind it.  The simulated motion into it stopped with the blend, 0.7 rad short of
    the plan's end, and the unchecked rest of the way there came 8 mm from the box: a
    protective stop, in the cell and in this replay (before the check went on until the arm
    settles: OC aborted at 8 mm).  Checked until the arm settles, the motion into that plan
    is refused like the ones before it, a later one is taken, and the covering is done."""
    rec = RECORDINGS / "executor_cases" / "OCWC-s3-lagging.mcap"
    r = replay_executor(rec)
    assert r.done() == ["prepare_cloth/PUO", "OCWC/PUO", "OCWC/OC", "OCWC/CO-R"], r.done()
    assert not any(d["code"] in ("protective_stop", "subtask_failed") for d in r.diagnostics)
    assert r.min_box_distance is not None and r.min_box_distance >= 0.02


def test_the_command_reports_and_refuses_a_missing_file(tmp_path, capsys):
    assert main(["regress", "executor", str(tmp_path / "none.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert main(["regress", "executor", str(bad)]) == 2
    assert "bad.mcap" in capsys.readouterr().err


@pytest.mark.slow
def test_repredicted_inputs_of_the_run_s_own_predictor_are_the_recorded_ones():
    """The kept covering run's hands through a fresh predictor core with the run's model give
    its intents and plans field for field, each within a few ms of when the executor got
    it; replayed on them, the executor does the same subtasks."""
    from pickassist.executor_replay import repredicted_inputs
    from pickassist.models import load_model
    from pickassist.predictor_core import PredictorCore
    from pickassist.recording.reader import iter_messages

    rec = RECORDINGS / "OCWC.mcap"
    models, _ = load_model(RECORDINGS / "model.msgpack")
    made = repredicted_inputs(rec, PredictorCore(models))
    for kind, key in (("task_intent", "task/intent"), ("robot_plan", "plan/robot")):
        recorded = [m for m in iter_messages(rec, keys=(key,), skip_invalid=True)]
        again = [m for m in made if m.msg_type == kind]
        assert len(again) == len(recorded) > 10
        for a, b in zip(recorded, again):
            assert b.message == a.message, kind
            assert abs(b.log_time_ns - a.log_time_ns) < 20_000_000, kind
    r = replay_executor(rec, predictor=PredictorCore(models))
    assert r.done() == ["prepare_cloth/PUO", "OCWC/PUO", "OCWC/OC", "OCWC/CO-R"], r.done()
    assert r.min_box_distance is not None and r.min_box_distance >= 0.02


@pytest.mark.slow
def test_the_command_repredicts_with_a_model_and_refuses_a_bad_one(tmp_path, capsys):
    rec = str(RECORDINGS / "OCWC.mcap")
    assert main(["regress", "executor", rec, "--repredict", str(RECORDINGS / "model.msgpack")]) == 0
    assert "subtasks done: prepare_cloth/PUO, OCWC/PUO, OCWC/OC, OCWC/CO-R" in capsys.readouterr().out
    bad = tmp_path / "model.msgpack"
    bad.write_bytes(b"\x93not a model")
    assert main(["regress", "executor", rec, "--repredict", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err

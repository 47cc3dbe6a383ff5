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


def test_the_command_reports_and_refuses_a_missing_file(tmp_path, capsys):
    assert main(["regress", "executor", str(tmp_path / "none.mcap")]) == 2
    assert "no such recording" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert main(["regress", "executor", str(bad)]) == 2
    assert "bad.mcap" in capsys.readouterr().err

"""benchmarks/bench_executor_steps.py on the kept screwdriver hand-over recording."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RECORDING = ROOT / "tests" / "recordings" / "OHTH_screwdriver.mcap"


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("bench_executor_steps")


def test_every_call_is_timed_and_the_own_moves_each_step_planned_are_named(bench, capsys):
    from pickassist.executor_core.core import ExecutorCore

    real_step = ExecutorCore.step
    assert bench.main([str(RECORDING), "--slowest", "3"]) == 0
    assert ExecutorCore.step is real_step  # the timers are taken off again
    out = json.loads(capsys.readouterr().out)
    (run,) = out["runs"]
    assert run["subtasks_done"] == ["OHTH_screwdriver/PUO", "OHTH_screwdriver/HO", "OHTH_screwdriver/CO-R"]
    assert run["calls"] == out["all"]["calls"] > 1000  # a 10 ms tick over ~20 s, and the inputs
    assert 0 < run["p50_ms"] <= run["p99_ms"] <= run["max_ms"]
    assert run["over_45_ms"] <= run["over_20_ms"]
    assert 1000 < run["ticks"] < run["calls"] and run["max_ms"] <= run["tick_max_ms"]  # a tick holds its step
    assert run["ticks_over_35_ms"] >= sum(1 for s in run["slowest"] if s["ms"] >= 35)
    ms = [s["ms"] for s in run["slowest"]]
    assert len(ms) == 3 and ms == sorted(ms, reverse=True) and ms[0] == run["max_ms"]
    assert [s["ms"] for s in out["slowest"]] == ms and {s["recording"] for s in out["slowest"]} == {str(RECORDING)}
    planned = {label for s in run["slowest"] for label in s["planned"]}
    assert planned and planned <= {"approach", "approach (dry)", "descend", "lift", "meet_hand", "retreat",
                                   "home", "carry", "place"}, planned
    # the pick-up, the hand-over's meeting and the release each plan one move a step
    assert run["most_moves_in_a_step"] == 1


def test_bad_arguments_are_usage_errors(bench, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        bench.main([str(tmp_path / "none.mcap")])
    assert e.value.code == 2 and "no such recording" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench.main([str(RECORDING), "--slowest", "-1"])
    assert e.value.code == 2 and "--slowest -1" in capsys.readouterr().err

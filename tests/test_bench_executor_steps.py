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


def test_every_call_is_recorded_with_the_own_moves_it_planned(bench, capsys, monkeypatch):
    """Every call into the core is counted, and the own moves it planned are named with
    it.  A log taken beneath the benchmark's timers (what the core was really called with
    and planned) is the reference, and a stand-in clock makes each call take 1 ms per own
    move it plans: the slowest calls are then those that planned most, whatever the
    machine's load, and each must list the moves it planned."""
    from collections import Counter
    from types import SimpleNamespace

    from pickassist.executor_core import own_moves
    from pickassist.executor_core.core import ExecutorCore

    log: list[tuple[str, list[str]]] = []  # (entry point, own moves planned), as each call ends
    calling: list[tuple[str, list[str]]] = []
    clock = [0.0]

    def entry(name, real):
        def call(core, *args, **kwargs):
            calling.append((name, []))
            try:
                return real(core, *args, **kwargs)
            finally:
                log.append(calling.pop())
        return call

    real_checked = own_moves.OwnMoves._checked_move

    def checked_move(core, points, quat, now, label, safety, dry, *args, **kwargs):
        calling[-1][1].append(label + (" (dry)" if dry else ""))
        clock[0] += 1e-3
        return real_checked(core, points, quat, now, label, safety, dry, *args, **kwargs)

    for name in bench.CALLS:
        monkeypatch.setattr(ExecutorCore, name, entry(name, getattr(ExecutorCore, name)))
    monkeypatch.setattr(own_moves.OwnMoves, "_checked_move", checked_move)
    monkeypatch.setattr(bench, "time", SimpleNamespace(perf_counter=lambda: clock[0]))
    beneath = {name: getattr(ExecutorCore, name) for name in bench.CALLS}

    assert bench.main([str(RECORDING), "--slowest", "3"]) == 0
    # the timers are taken off again
    assert {name: getattr(ExecutorCore, name) for name in bench.CALLS} == beneath
    assert own_moves.OwnMoves._checked_move is checked_move
    out = json.loads(capsys.readouterr().out)
    (run,) = out["runs"]
    assert run["subtasks_done"] == ["OHTH_screwdriver/PUO", "OHTH_screwdriver/HO", "OHTH_screwdriver/CO-R"]
    steps = [planned for name, planned in log if name == "step"]
    assert run["calls"] == out["all"]["calls"] == len(log) > 1000  # a 10 ms tick over ~20 s, and the inputs
    assert run["ticks"] == len(steps) and 1000 < run["ticks"] < run["calls"]
    assert {name for name, _ in log} == set(bench.CALLS), {name for name, _ in log}
    # the pick-up, the hand-over's meeting and the release each plan one move a step
    assert run["most_moves_in_a_step"] == max(len(p) for p in steps) == 1
    most = max(len(p) for _, p in log)
    assert run["max_ms"] == most and run["tick_max_ms"] >= most
    # the slowest calls, ties in the order the calls ended: what each called and planned
    expect = [{"ms": float(len(p)), "call": name, "planned": dict(Counter(p))}
              for name, p in sorted(log, key=lambda c: -len(c[1]))[:3]]
    assert run["slowest"] == expect, (run["slowest"], expect)
    assert out["slowest"] == [{**e, "recording": str(RECORDING)} for e in expect]
    assert all(e["planned"] for e in expect)  # (the replay plans moves: the check names some)


def test_bad_arguments_are_usage_errors(bench, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        bench.main([str(tmp_path / "none.mcap")])
    assert e.value.code == 2 and "no such recording" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench.main([str(RECORDING), "--slowest", "-1"])
    assert e.value.code == 2 and "--slowest -1" in capsys.readouterr().err

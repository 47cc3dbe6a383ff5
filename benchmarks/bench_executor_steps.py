"""How long the executor's control steps take: recorded runs replayed through a fresh core.

The executor plans its own moves on its control thread (README, "The executor"), so a
step that plans holds the 100 Hz loop, and ``robot/state`` with it, for as long as the
planning takes; the step after a long one makes the time up in sub-steps.  This replays
each recording's executor inputs (:func:`~pickassist.executor_replay.replay_executor`, a
10 ms tick) and times every call into the core (``step`` and the ``on_*`` handlers),
counting the own moves each ``step`` planned (``_checked_move``, dry ones included) and
their labels.

    python benchmarks/bench_executor_steps.py [RUN.mcap ...] [--slowest N]

Without recordings it replays the kept regression recordings (``tests/recordings``).
Prints one JSON object: over all calls and per recording, the calls' p50 / p99 / largest
time (ms) and how many took 20 ms or more and 45 ms or more; the same for the ticks (a
``step`` and the input handlers run before it, what the service's loop does between two
``robot/state`` messages: a tick of 35 ms or more makes the scenario report's long gap of
45 ms with the 10 ms period); the most own moves one step planned; and the slowest calls
with what they planned.  The figures are this machine's at the time, alone
(live, the executor shares the cores with the cameras and perception: about twice these).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RECORDINGS = Path(__file__).resolve().parents[1] / "tests" / "recordings"
CALLS = ("step", "on_intent", "on_plan", "on_obstacle", "on_grasp", "on_hand")


class _Timer:
    """Wraps the core's entry points and its own-move planner while a replay runs."""

    def __init__(self):
        from pickassist.executor_core import own_moves
        from pickassist.executor_core.core import ExecutorCore

        self.calls: list[tuple[float, str, list[str]]] = []  # (ms, entry point, own moves planned)
        self._planned: list[str] = []
        self._saved = [(ExecutorCore, n, getattr(ExecutorCore, n)) for n in CALLS]
        self._saved.append((own_moves.OwnMoves, "_checked_move", own_moves.OwnMoves._checked_move))
        for cls, name, real in self._saved:
            setattr(cls, name, self._timed(name, real) if name in CALLS else self._counted(real))

    def _timed(self, name, real):
        def call(core, *args, **kwargs):
            outer, self._planned = self._planned, []
            t = time.perf_counter()
            try:
                return real(core, *args, **kwargs)
            finally:
                self.calls.append(((time.perf_counter() - t) * 1e3, name, self._planned))
                self._planned = outer
        return call

    def _counted(self, real):
        def checked_move(core, points, quat, now, label, safety, dry, *args, **kwargs):
            self._planned.append(label + (" (dry)" if dry else ""))
            return real(core, points, quat, now, label, safety, dry, *args, **kwargs)
        return checked_move

    def close(self) -> None:
        for cls, name, real in self._saved:
            setattr(cls, name, real)


def ticks(calls) -> np.ndarray:
    """Each ``step``'s time with the handler calls made since the step before (ms)."""
    out, pending = [], 0.0
    for ms, name, *_ in calls:
        pending += ms
        if name == "step":
            out.append(pending)
            pending = 0.0
    return np.array(out) if out else np.zeros(1)


def figures(calls) -> dict:
    ms = np.array([c[0] for c in calls]) if calls else np.zeros(1)
    tick = ticks(calls)
    steps = [c for c in calls if c[1] == "step"]
    return {"calls": len(calls), "p50_ms": round(float(np.percentile(ms, 50)), 3),
            "p99_ms": round(float(np.percentile(ms, 99)), 2), "max_ms": round(float(ms.max()), 1),
            "over_20_ms": int((ms >= 20).sum()), "over_45_ms": int((ms >= 45).sum()),
            "ticks": len(steps), "tick_p99_ms": round(float(np.percentile(tick, 99)), 2),
            "tick_max_ms": round(float(tick.max()), 1), "ticks_over_35_ms": int((tick >= 35).sum()),
            "most_moves_in_a_step": max((len(c[2]) for c in steps), default=0)}


def slowest(calls, n: int) -> list[dict]:
    """The ``n`` slowest calls, each with what it planned (and the recording it came from,
    for calls that carry one); calls as slow to the 0.1 ms printed in the order they
    ended (sorted on the unrounded times, the clock's float error ordered them)."""
    return [{"ms": round(c[0], 1), "call": c[1], "planned": dict(Counter(c[2])),
             **({"recording": c[3]} if len(c) > 3 else {})}
            for c in sorted(calls, key=lambda c: -round(c[0], 1))[:n]]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("recordings", nargs="*",
                    default=[str(p) for p in sorted(RECORDINGS.glob("*.mcap"))])
    ap.add_argument("--slowest", type=int, default=5, help="how many of the slowest calls to list (default 5)")
    args = ap.parse_args(argv)
    missing = [p for p in args.recordings if not Path(p).is_file()]
    if missing:
        ap.error(f"no such recording: {', '.join(missing)}")
    if args.slowest < 0:
        ap.error(f"--slowest {args.slowest}: must be 0 or more")
    from pickassist.executor_replay import replay_executor

    runs, every = [], []
    for path in args.recordings:
        timer = _Timer()
        try:
            replay = replay_executor(path)
        finally:
            timer.close()
        every += [(*c, path) for c in timer.calls]
        runs.append({"recording": path, "subtasks_done": replay.done(), **figures(timer.calls),
                     "slowest": slowest(timer.calls, args.slowest)})
    print(json.dumps({"benchmark": "executor_steps", "period_ms": 10.0, "all": figures(every),
                      "slowest": slowest(every, args.slowest), "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

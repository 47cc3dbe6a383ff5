"""benchmarks/bench_cell_latency.py: pairing, statistics and breakdown on a kept recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pickassist.bus.codec import encode
from pickassist.recording.reader import iter_messages

ROOT = Path(__file__).resolve().parent.parent
RECORDING = ROOT / "tests" / "recordings" / "OHTH_screwdriver.mcap"
MODEL = ROOT / "tests" / "recordings" / "model.msgpack"


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("bench_cell_latency")


def _recorded(key_glob):
    return [m for m in iter_messages(RECORDING, keys=[key_glob], skip_invalid=True)]


def test_stats_percentiles(bench):
    s = bench.stats([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s["n"] == 5 and s["p50_ms"] == 3.0 and s["max_ms"] == 100.0
    assert s["p99_ms"] == pytest.approx(np.percentile([1, 2, 3, 4, 100], 99))
    assert bench.stats([]) == {"n": 0}


def test_plans_are_paired_with_the_hand_sample_they_name(bench):
    hands = _recorded("hands/*")
    plans = _recorded("plan/robot")
    plan = plans[0]
    named = plan.message["inputs"][0]["seq"]
    assert any(h.message["seq"] == named for h in hands)
    samples = [(1_000_000 * h.message["seq"], h.key, h.payload) for h in hands]
    # The plan arrives 3.5 ms after its hand sample; an unpaired plan (its hand sample
    # never seen) is left out.
    samples.append((1_000_000 * named + 3_500_000, "plan/robot", plan.payload))
    stray = dict(plan.message, inputs=[{"key": "hands/right", "seq": 10_000}], seq=99)
    samples.append((0, "plan/robot", encode("robot_plan", stray)))
    assert bench.match_latencies(samples) == {("hands/right", named): pytest.approx(3.5)}


def test_recorder_latencies_cover_every_plan(bench):
    lat = bench.recorder_latencies(str(RECORDING))
    plans = _recorded("plan/robot")
    assert set(lat) == {(p.message["inputs"][0]["key"], p.message["inputs"][0]["seq"]) for p in plans}
    assert all(v > 0 for v in lat.values())


def test_compute_times_time_exactly_the_samples_that_produced_plans(bench):
    comp = bench.compute_times(str(RECORDING), str(MODEL), replays=2)
    plans = _recorded("plan/robot")
    assert set(comp) == {(p.message["inputs"][0]["key"], p.message["inputs"][0]["seq"]) for p in plans}
    assert all(0 < c["compute_ms"] < 1000 and 0 < c["codec_ms"] < 1000 for c in comp.values())


def test_cpu_seconds_counts_descendants(bench):
    import os
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "import subprocess, sys; subprocess.run([sys.executable, '-c', "
                              "'import time; t = time.process_time()\\nwhile time.process_time() - t < 0.3: pass\\n"
                              "print(1, flush=True)\\nimport sys; sys.stdin.read()'], stdin=sys.stdin)"],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "1"  # the grandchild has burnt 0.3 s
        cpu = bench.cpu_seconds([child.pid, os.getpid()])
        assert cpu[child.pid] >= 0.25
    finally:
        child.stdin.close()
        child.wait(timeout=10)

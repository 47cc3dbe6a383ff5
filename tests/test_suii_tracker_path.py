"""SUIITracker's incremental backtracking: the same path and distance as the full one."""

from __future__ import annotations

import numpy as np
import pytest

from pickassist.demos.synth import synth_ocwc
from pickassist.phase.suii import SUII, SUIITracker, _asymmetric_rows, _backtrack, _predecessors


@pytest.fixture(scope="module")
def suii():
    ds = synth_ocwc(seed=3, n_per_env=2)
    axis = ds.phase_axis_index
    return SUII(axis=axis, n_points=100, tolerance=0.01).fit([(d.t, d.human, d.robot) for d in ds.demos]), ds


def test_predecessors_follow_the_backtracking_rule():
    rng = np.random.default_rng(0)
    for _ in range(300):
        n = int(rng.integers(1, 8))
        prev = np.full(n + 2, np.inf)
        # Small integers make ties (diagonal before stay before double step); inf cells too.
        prev[2:] = rng.integers(0, 4, n).astype(float)
        prev[2:][rng.random(n) < 0.2] = np.inf
        pred = _predecessors(prev)
        for j in range(n):
            cands = [(prev[j + 1], j - 1)] if j >= 1 else [(np.inf, 0)]
            cands.append((prev[j + 2], j))
            if j >= 2:
                cands.append((prev[j], j - 2))
            best = cands[0]
            for c in cands[1:]:
                if c[0] < best[0]:
                    best = c
            assert pred[j] == best[1], (prev, j, pred)


@pytest.mark.parametrize("seed", range(6))
def test_incremental_backtrack_equals_full_on_random_costs(suii, seed):
    rng = np.random.default_rng(seed)
    tracker = SUIITracker(suii[0])
    n = int(rng.integers(3, 30))
    for _ in range(25):
        # 0-3 new rows per update (a sample may add no grid point or several); integer
        # costs give many equal-cost paths, where the tie rules decide.
        k = int(rng.integers(0, 4)) if tracker._rows else 1
        if k:
            _asymmetric_rows(rng.integers(0, 3, (k, n)).astype(float), tracker._rows)
        path, dist = tracker._backtrack()
        ref_path, ref_dist = _backtrack(tracker._rows)
        np.testing.assert_array_equal(path, ref_path)
        assert dist == ref_dist


def test_tracker_on_noisy_growing_observations_equals_estimate(suii):
    fitted, ds = suii
    rng = np.random.default_rng(11)
    for demo in ds.demos[:4]:
        t, h = demo.t, demo.human + rng.normal(0.0, 0.002, demo.human.shape)
        tracker = SUIITracker(fitted)
        cut = 2
        while cut <= len(t):
            try:
                b = fitted.estimate(t[:cut], h[:cut])
            except ValueError:  # noise reversed the axis by more than the tolerance
                break
            a = tracker.update(t[:cut], h[:cut])
            np.testing.assert_array_equal(a.indices, b.indices)
            assert a.index_last == b.index_last and a.distance == b.distance
            cut += int(rng.integers(1, 4))

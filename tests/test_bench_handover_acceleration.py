"""benchmarks/bench_handover_acceleration.py on the kept screwdriver hand-over recording."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
RECORDING = ROOT / "tests" / "recordings" / "OHTH_screwdriver.mcap"


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("bench_handover_acceleration")


def test_faster_joints_end_the_hand_over_sooner_and_the_summary_counts_them(bench, capsys):
    assert bench.main([str(RECORDING), "--scales", "2,4"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["by_scale"]["4"]["acceleration_rad_s2"] == 10.0
    slow, fast = out["by_scale"]["2"]["OHTH_screwdriver"], out["by_scale"]["4"]["OHTH_screwdriver"]
    assert slow["runs"] == fast["runs"] == 1
    assert fast["median_s"] < slow["median_s"] - 0.2
    for row in out["runs"]:
        assert row["task"] == "OHTH_screwdriver" and row["failed"] == [] and row["min_box_distance_m"] > 0.02
    assert slow["within_0_5_s"] == (1 if slow["median_s"] <= 0.5 else 0)


def test_bad_arguments_are_usage_errors(bench, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        bench.main([str(tmp_path / "none.mcap")])
    assert e.value.code == 2 and "no such recording" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(["--scales", "fast"])
    assert "--scales 'fast'" in capsys.readouterr().err

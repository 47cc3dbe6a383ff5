"""The per-camera frame schedule of the simulated world."""

import pytest

from pickassist.world_core.frame_clock import FrameClock

MS = 1_000_000


def run(clock, until_ms, step_ms=2, idle=lambda name: True):
    taken = {name: [] for name in clock.period_ns}
    for t in range(0, until_ms * MS, step_ms * MS):
        for name in clock.due(t, idle):
            taken[name].append(t // MS)
    return taken


def test_each_camera_keeps_its_own_rate_without_drift():
    taken = run(FrameClock({"hand": 25.0, "scene": 10.0}), 1000)
    assert taken["hand"] == list(range(0, 1000, 40))
    assert taken["scene"] == list(range(0, 1000, 100))


def test_a_busy_camera_takes_its_frame_once_free_and_does_not_hold_the_other():
    busy_until = {"scene": 0}
    clock = FrameClock({"hand": 25.0, "scene": 25.0})
    taken = {"hand": [], "scene": []}
    for t in range(0, 400, 2):
        for name in clock.due(t * MS, lambda n: n != "scene" or t >= busy_until["scene"]):
            taken[name].append(t)
            if name == "scene":
                busy_until["scene"] = t + 70  # a scene frame takes 70 ms to render
    assert taken["hand"] == list(range(0, 400, 40))
    # due at 0, 40 (busy until 70), 80 (busy until 140), ...: taken as soon as it is free;
    # once a whole period behind, the next is a quarter period later rather than at once
    assert taken["scene"][:3] == [0, 70, 140]
    assert all(b - a >= 70 for a, b in zip(taken["scene"], taken["scene"][1:]))


def test_a_late_call_is_made_up_by_the_next_frame_not_by_a_burst():
    clock = FrameClock({"hand": 10.0})
    assert clock.due(0) == ["hand"]
    assert clock.due(150 * MS) == ["hand"]  # 50 ms late for its 100 ms frame
    assert clock.due(190 * MS) == []
    assert clock.due(200 * MS) == ["hand"]  # back on the 100 ms grid
    assert clock.due(530 * MS) == ["hand"]  # over a period behind: no catch-up burst
    assert clock.due(540 * MS) == []
    assert clock.due(555 * MS) == ["hand"]  # a quarter period later


def test_no_cameras_is_an_error():
    with pytest.raises(ValueError):
        FrameClock({})

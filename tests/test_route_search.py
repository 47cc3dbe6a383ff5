"""A meeting's routes tried one per control step (``stages._RouteSearch``), cut off partway.

A stand-in for the executor core gives the stages just what they read: a resting (or not)
hand, an arm at rest, and a meeting planner that refuses every route and records it.  The
whole-core cases (a real arm, box and hand-over) are in ``test_subtasks.py``.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from pickassist.executor_core.config import ExecutorConfig
from pickassist.executor_core.stages import _FollowPlans, _WaitHand

DT = 10_000_000
ROUTES = [f"r{k}" for k in range(5)]


class _Core:
    """The parts of ``ExecutorCore`` a meeting stage uses; every route is refused."""

    def __init__(self, hand):
        self.cfg = ExecutorConfig()
        self.hand = np.asarray(hand, float)
        self.resting = True
        self.seen = True
        self.tcp_position = np.zeros(3)
        self._tcp = self.tcp_position
        self.follower = SimpleNamespace(done=lambda now: True, at_rest=True, traj=None,
                                        reached=lambda now: True)
        self.paused = False
        self.step_ns = None
        self.tried: list[tuple[str, tuple]] = []  # (route, the hand it was planned to)
        self._meeting_from_lift = None
        self._pending_plan = None

    def fresh_hand(self, now):
        return self.hand.copy() if self.seen else None

    def hand_resting(self, now):
        return self.resting

    def person_done(self, now):
        return self.resting

    def plans_stopped(self, now):
        return True

    def _meet_routes(self, hand, rise=0.0, course=None):
        return [(r, tuple(np.round(hand, 3))) for r in ROUTES]

    def _meet_at_routes(self, target, course=None):
        return self._meet_routes(target)

    def _meet_by(self, routes, now, dry=False, start_speed=0.0, hand=None):
        self.tried += routes
        return None  # refused

    def meeting_point(self, hand):
        return np.asarray(hand, float)  # (nothing presented: a hand-over holding nothing)

    def release_distance(self):
        return self.cfg.release_distance

    def _event(self, *args):
        pass


def _steps(stage, core, t0, n):
    for k in range(n):
        core.step_ns = t0 + k * DT
        stage.update(core, core.step_ns)
    return t0 + n * DT


def _co_r_after_two_refused_routes():
    """CO-R meeting a hand resting 10 cm from the tool, two of its routes refused:
    (core, stage, the next step's stamp)."""
    core = _Core([0.10, 0.0, 0.0])
    stage = _WaitHand("wait_hand", lambda c: c.tcp_position, meet=True)
    stage.start(core, 0)
    return core, stage, _steps(stage, core, 0, 2)


def test_co_r_meets_again_a_hand_whose_search_was_cut_off():
    """The hand stopped resting after two routes: once it rests there again, the search
    starts over (it was marked met, and never met, before)."""
    core, stage, t = _co_r_after_two_refused_routes()
    assert [r for r, _ in core.tried] == ["r0", "r1"]
    core.resting = False
    t = _steps(stage, core, t, 3)
    core.resting = True
    _steps(stage, core, t, 3)
    assert [r for r, _ in core.tried] == ["r0", "r1", "r0", "r1", "r2"]


def test_co_r_starts_over_to_a_hand_that_went_out_of_sight_and_rests_elsewhere():
    """The hand went out of sight mid-search (the search is dropped: it is not seen) and
    came back to rest elsewhere: the routes tried then are to where it rests now."""
    core, stage, t = _co_r_after_two_refused_routes()
    core.seen = False
    t = _steps(stage, core, t, 2)
    core.seen, core.hand = True, np.array([0.0, 0.12, 0.0])
    _steps(stage, core, t, 2)
    assert [to for _, to in core.tried[2:]] == [(0.0, 0.12, 0.0)] * 2, core.tried


def test_co_r_does_not_go_on_to_where_the_hand_used_to_be():
    """The hand, seen and resting at every step, rests 2 cm further on after two routes
    (it moved between two steps, each judged at rest): the search starts over, its routes
    to where the hand rests now, not on through the old search's routes to where it was."""
    core, stage, t = _co_r_after_two_refused_routes()
    core.hand = np.array([0.10, 0.02, 0.0])
    _steps(stage, core, t, 2)
    assert core.tried[2:] == [("r0", (0.10, 0.02, 0.0)), ("r1", (0.10, 0.02, 0.0))], core.tried


def test_co_r_goes_on_with_its_search_for_a_hand_that_rests_within_meet_rest():
    """A resting hand seen 5 mm off (under ``meet_rest``) is the same hand: the search goes
    on with its next routes to where it was found."""
    core, stage, t = _co_r_after_two_refused_routes()
    assert 0.005 < core.cfg.meet_rest
    core.hand = np.array([0.10, 0.005, 0.0])
    _steps(stage, core, t, 2)
    assert core.tried[2:] == [("r2", (0.1, 0.0, 0.0)), ("r3", (0.1, 0.0, 0.0))], core.tried


def _late_step(stage, core, prev, now, sub_steps=3):
    """One late control step: ``ExecutorCore.step(now)``'s catch-up sub-steps from ``prev``,
    all under the step's own stamp (``core.step_ns``), as the core makes them."""
    core.step_ns = now
    for k in range(1, sub_steps + 1):
        stage.update(core, prev + (now - prev) * k // sub_steps)


def test_co_r_tries_one_route_per_step_in_a_late_steps_catch_up_sub_steps():
    """A late step made up in three sub-steps (one ``step_ns``) tries one route, not three;
    the next step the next one."""
    core, stage, t = _co_r_after_two_refused_routes()
    _late_step(stage, core, t - DT, t + 2 * DT)
    assert [r for r, _ in core.tried] == ["r0", "r1", "r2"], core.tried
    _late_step(stage, core, t + 2 * DT, t + 5 * DT)
    assert [r for r, _ in core.tried] == ["r0", "r1", "r2", "r3"], core.tried


def test_ho_tries_one_route_per_step_in_a_late_steps_catch_up_sub_steps():
    """HO's meeting search, likewise: one route per control step however many sub-steps."""
    core = _Core([0.30, 0.0, 0.0])
    stage = _FollowPlans("follow", meet_resting_hand=True)
    stage.start(core, 0)
    _late_step(stage, core, 0, 3 * DT)
    assert [r for r, _ in core.tried] == ["r0"], core.tried
    _late_step(stage, core, 3 * DT, 6 * DT)
    assert [r for r, _ in core.tried] == ["r0", "r1"], core.tried


def test_ho_meets_at_once_again_after_a_search_cut_off_by_the_hand():
    """HO with no plan: the search began as soon as the person was done; cut off by the
    hand moving, it begins again as soon as the hand rests, not meet_after_ns later."""
    core = _Core([0.30, 0.0, 0.0])
    stage = _FollowPlans("follow", meet_resting_hand=True)
    stage.start(core, 0)
    t = _steps(stage, core, 0, 2)
    assert [r for r, _ in core.tried] == ["r0", "r1"]
    core.resting = False
    t = _steps(stage, core, t, 5)
    core.resting = True
    _steps(stage, core, t, 2)
    # at once: the first step the hand rests again tries r0 (these 90 ms are far short of
    # meet_after_ns; a cut-off search that counted as a meeting tried waits that long)
    assert [r for r, _ in core.tried] == ["r0", "r1", "r0", "r1"]

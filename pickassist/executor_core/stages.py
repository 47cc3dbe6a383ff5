"""The stages a subtask is carried out in, each a small state machine stepped by time.

:meth:`ExecutorCore._stages_for <pickassist.executor_core.core.ExecutorCore>` lists a
subtask's stages (DESIGN section 5: PUO is approach and descent, close, lift; HO follows
the plans; CO-R waits for the hand, releases, retreats); the core starts each in turn and
calls its ``update`` at every control step until it says it is finished.  A stage drives
the arm only through the core (its own checked moves, the follower, the gripper target),
so every motion still passes the core's safety checks.  Internal to the executor core.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from pickassist.robot.arm import quat_angle

if TYPE_CHECKING:
    from pickassist.executor_core.core import ExecutorCore


class _Failed(Exception):
    """A stage could not be carried out (the reason goes to task/status and diag)."""


class _RouteSearch:
    """A move from rest to a resting hand, its routes (``ExecutorCore._meet_routes`` or
    ``_meet_at_routes``, fixed when the search starts) tried one per control step, a late
    step's catch-up sub-steps counting as one (``ExecutorCore.step_ns``): trying them all in
    one step held the control loop for 66-175 ms in replayed screw-box hand-overs (225 ms
    live), whose lift met a hand beside the box on the 6th-8th route, and the move was then
    timed from that step's stamp as if planning took no time.  The arm rests meanwhile.
    """

    EXHAUSTED = "exhausted"

    def __init__(self, routes: list, hand=None):
        self.routes = routes
        self.hand = hand  # the resting hand the routes go to (checked against in a hand-over)
        self.next_route = 0
        self.tried_in: int | None = None

    def planned_this_step(self, core) -> bool:
        return self.tried_in == core.step_ns

    def next(self, core, now):
        """Try the next route (at most one per control step): its trajectory if it
        started; None if refused or tried already this step; ``EXHAUSTED`` at the step
        after the last was refused (nothing tried in it: the caller's own fallback)."""
        if self.planned_this_step(core):
            return None
        if self.next_route >= len(self.routes):
            return self.EXHAUSTED
        self.tried_in = core.step_ns
        route = self.routes[self.next_route]
        self.next_route += 1
        return core._meet_by([route], now, hand=self.hand)


# ----------------------------------------------------------------------------- stages
class _Stage:
    label = "stage"
    needs_plans = False

    def start(self, core: "ExecutorCore", now: int) -> None:
        self.t0 = now

    def update(self, core: "ExecutorCore", now: int) -> bool:
        """True when finished; raises _Failed."""
        raise NotImplementedError

    def resume(self, core: "ExecutorCore", now: int) -> None:
        """The arm was stopped on this stage's move for a new obstacle box
        (:meth:`ExecutorCore._recheck_motion`) and is at rest: move on from here on a move
        checked against it; raises _Failed if there is none."""
        raise _Failed(f"{self.label}: stopped for a new obstacle box")


class _JointMove(_Stage):
    """A checked rest-to-rest move along the straight joint-space line to the joints
    ``target(core)`` (:meth:`ExecutorCore._move_joints`); done once it has settled."""

    def __init__(self, label: str, target):
        self.label = label
        self.target = target  # callable(core) -> joints (6,)

    def start(self, core, now):
        super().start(core, now)
        core._move_joints(self.target(core), now, self.label)

    def update(self, core, now):
        return core.follower.done(now)

    def resume(self, core, now):
        core._move_joints(self.target(core), now, self.label)  # stopped on the way: again from there


class _Move(_Stage):
    """Time-optimal straight-line move of the TCP to a target pose computed at start."""

    def __init__(self, label: str, target, wait_ns: int = 0, after_gripper: bool = False,
                 on_start=None, leaving: bool = False, settle: bool = True, rises: tuple = ()):
        self.label = label
        self.rises = tuple(rises)
        """Heights (m): if the straight move is refused, up this far first, then there
        (each tried in turn)."""
        self.settle = settle
        """Done once the arm has settled at rest on the target; False: once it is within
        the follower's ``settle_tol`` of it (the arm ends a time-optimal move 5-7 mrad
        behind it, and creeping the rest of the way took 150-280 ms), where what comes next
        starts from there anyway: another own move, the gripper, or the hand-over after
        the pick-up's lift."""
        self.leaving = leaving  # a move away: checked at "never closer than now" (see _move_to)
        self.on_start = on_start  # callable(core) once the move has started (e.g. open)
        self.target = target  # callable(core) -> (pos, quat) or None (not yet known)
        self.wait_ns = wait_ns
        self.after_gripper = after_gripper  # start only once the gripper reached its target
        self.started = False

    def start(self, core, now):
        super().start(core, now)
        self.started = False

    def update(self, core, now):
        if not self.started:
            if self.after_gripper and abs(core.gripper_width - core.gripper_target) > 1e-4:
                return False
            tgt = self.target(core)
            if tgt is None:
                if now - self.t0 > self.wait_ns:
                    raise _Failed(f"{self.label}: target not known after {self.wait_ns / 1e9:.1f} s")
                return False
            self._move(core, tgt, now)
            self.started, self.goal = True, tgt
            if self.on_start is not None:
                self.on_start(core)
            return False
        return core.follower.done(now) if self.settle else core.follower.reached(now)

    def _move(self, core, tgt, now) -> None:
        for k, via in enumerate([()] + [(core._tcp + np.array([0.0, 0.0, h]),) for h in self.rises]):
            try:
                core._move_to(tgt[0], tgt[1], now, self.label, via=via, leaving=self.leaving)
                return
            except _Failed:
                if k == len(self.rises):
                    raise

    def resume(self, core, now):
        self._move(core, self.goal, now)


class _ApproachDescend(_Stage):
    """PUO's approach above the grasp and descent onto it.

    One move, its corner above the grasp rounded (``corner_radius``), when the gripper is
    already as wide as the grasp needs: it only closes toward that width on the way, so it
    is never narrower than that on the descent.  Otherwise (it must open first) the
    approach, the wait for the gripper, and the descent, each from rest to rest.  A 5 cm
    rounding at the 10 cm approach height keeps the path within 1 cm of the vertical below
    8.5 cm above the grasp: the fingers come down onto the object, not across it.  The
    first move is the one planned while the executor was idle if nothing it depends on
    has changed since (:meth:`ExecutorCore._prepare_first_moves`).
    """

    label = "approach"

    def __init__(self, obj: str, above, grasp, wait_ns: int, on_start):
        self.obj = obj
        self.above = above  # callable(core) -> (pos, quat) or None (no grasp yet)
        self.grasp = grasp  # callable(core) -> (pos, quat), once ``above`` is known
        self.wait_ns = wait_ns
        self.on_start = on_start  # callable(core): the gripper's width for the grasp

    def start(self, core, now):
        super().start(core, now)
        self.step = "waiting"

    def update(self, core, now):
        if self.step == "waiting":
            if self.above(core) is None:
                if now - self.t0 > self.wait_ns:
                    raise _Failed(f"approach: target not known after {self.wait_ns / 1e9:.1f} s")
                return False
            if core.follower.stopping and not core.follower.at_rest:
                return False  # stopping, to start from rest (ExecutorCore._first_move)
            if self._turn_first(core, now):
                return False
            merged = core._start_first_move(self.obj, now)
            if merged is None:
                return False
            self.on_start(core)
            self.step = "descending" if merged else "approaching"
            return False
        if self.step == "turning":
            if not core.follower.reached(now):
                return False
            self.step = "waiting"  # turned: on from rest, as from the start
            return False
        if self.step == "approaching":
            if not core.follower.reached(now) or abs(core.gripper_width - core.gripper_target) > 1e-4:
                return False
            g = self.grasp(core)
            core._event("descend", "the gripper is open: descending onto the grasp", now)
            with core.scene.person_hand(core._fetch_hand()):  # (a fetch's: the hand beside it)
                core._move_to(g[0], g[1], now, "descend")
            self.step = "descending"
            return False
        return core.follower.reached(now)

    def _turn_first(self, core, now) -> bool:
        """A fetch's take starts from rest (the arm stopped smoothly if it moves): it turns
        to the grasp about the gripper's approach axis on its own way down
        (``ExecutorCore._turning_take``).  A grasp that is not such a turn of the TCP's
        orientation is turned to in place first, from rest, and then gone over and down
        onto: turned on the way as the route's orientation, the route's short first stretch
        carried the whole turn (TOPP-RA timed a 1.3 rad turn over 16 cm of route at 2.0 s,
        the check stretched it to 3.6 s; replayed cell run).  True while the arm stops or
        turns."""
        if core.subtask != "FO" or self.step != "waiting":
            return False
        above = self.above(core)
        if quat_angle(core._tcp_o, above[1]) <= 1e-3:
            return False
        if not core.follower.at_rest:
            core.follower.stop()
            return True
        if core._tool_axis_turn(above[1]) is not None:
            return False  # (turned on the way down)
        with core.scene.person_hand(core._fetch_hand()):
            core._move_to(core.tcp_position, above[1], now, "turn")
        core._event("turn", f"turning {np.degrees(quat_angle(core._tcp_o, above[1])):.0f} degrees "
                            f"to the grasp first", now)
        self.step = "turning"
        return True

    def resume(self, core, now):
        if self.step == "waiting":
            return
        above = self.above(core)  # back above the grasp first, then down as from the approach
        with core.scene.person_hand(core._fetch_hand()):
            core._move_to(above[0], above[1], now, "approach")
        self.step = "approaching"


class _Lift(_Stage):
    """PUO's lift of the grasped object.

    Before a hand-over (HO next) whose person is done (:meth:`ExecutorCore.person_done`:
    the hand rests, and the newest plan has ended or the plans have stopped) the lift goes
    on to the hand in one move, its corner at the lift height
    rounded (:meth:`ExecutorCore._meet` with ``rise``); PUO ends once the object is lifted
    into that corner and HO ends when the move does.  Its routes are tried one per
    control step, the arm holding the object where it grasped it.  Otherwise, or if no
    such move passes the checks, a straight lift of ``height``; HO then follows the
    plans.  A person
    found done while the straight lift is under way is met on from the lift's course at
    its speed, up to the lift's top and on to the hand in one move (tried once): in a
    replayed screwdriver hand-over (seed 0 of a 40-run series) the hand had rested 20 ms
    too short at the lift's start, and HO, on the caught-up plan after the whole lift,
    ended 0.17 s later.
    """

    label = "lift"
    meets_on_course = True
    """Whether a person found done during the straight lift is met on from its course
    (tests of HO's own ways to the hand turn it off)."""

    def __init__(self, height: float, on_to_hand: bool):
        self.height = height
        self.on_to_hand = on_to_hand

    def start(self, core, now):
        super().start(core, now)
        self.started = False
        self.lifted_z: float | None = None  # the meeting move: PUO is done above this height
        self.met_on_course = False  # the lift's course was tried for a meeting move
        self.search: _RouteSearch | None = None  # the lift on to the hand, from rest

    def update(self, core, now):
        if not self.started:
            self.started = True
            self.top = core._tcp + self.height * np.array([0.0, 0.0, 1.0])
            if self.on_to_hand and core.person_done(now):
                hand = core.fresh_hand(now)
                self.search = _RouteSearch(core._meet_routes(hand, rise=self.height), hand)
                self.lifted_z = float(core._tcp[2]) + self.height - core.cfg.corner_radius
            else:
                core._move_to(self.top, core._tcp_o, now, "lift", leaving=True)
                return False
        if self.search is not None:
            if self.search.planned_this_step(core):
                return False
            traj = self.search.next(core, now) if core.person_done(now) else _RouteSearch.EXHAUSTED
            if traj is None:
                return False  # refused: the next route at the next step
            self.search = None
            if traj is _RouteSearch.EXHAUSTED:  # none passed, or the person moved on
                self.lifted_z = None
                core._move_to(self.top, core._tcp_o, now, "lift", leaving=True)
                return False
            core._meeting_from_lift = core.follower.traj
            core._event("meet_hand", f"the person is done: lifting and meeting the resting hand "
                                     f"{np.linalg.norm(core.fresh_hand(now) - core._tcp) * 100:.0f} cm "
                                     f"away in one move", now)
            return False
        if self.lifted_z is not None:
            return core._tcp[2] >= self.lifted_z or core.follower.reached(now)
        course = None
        if self.on_to_hand and self.meets_on_course and not self.met_on_course and core.person_done(now):
            course = core._course()  # None until the lift is under way
        if course is not None:
            self.met_on_course = True
            hand = core.fresh_hand(now)
            rise = float(self.top[2] - core._tcp[2])
            # on up the lift to its top, its corner rounded as from the lift's start: the held
            # object clears the table as it would have
            if course[0][2] < self.top[2] - 1e-3 and core._meet(hand, now, rise=rise, course=course) is not None:
                core._meeting_from_lift = core.follower.traj
                self.lifted_z = float(self.top[2]) - core.cfg.corner_radius
                core._event("meet_hand", f"the person is done: meeting the resting hand "
                                         f"{np.linalg.norm(hand - core._tcp) * 100:.0f} cm away on "
                                         f"from the lift at {course[1]:.2f} m/s", now)
                return False
        return core.follower.reached(now)

    def resume(self, core, now):
        # on up as far as the lift goes (HO then meets the hand, if it was on its way there)
        self.lifted_z, core._meeting_from_lift, self.search = None, None, None
        core._move_to(self.top, core._tcp_o, now, "lift", leaving=True)


class _Gripper(_Stage):
    def __init__(self, label: str, width, attach: str | None = None, release: bool = False,
                 clear_of_hand: bool = False):
        self.label = label
        self.width = width  # callable(core) -> float
        self.attach = attach
        self.release = release
        self.clear_of_hand = clear_of_hand
        """Hold the gripper where it is while the person's hand is near the TCP
        (``close_hand_clearance``): the pick-up's close."""
        self._target = None
        self._held_for_hand = False

    def start(self, core, now):
        super().start(core, now)
        self._target = float(np.clip(self.width(core), 0.0, core.arm.model.max_opening))
        self._held_for_hand = False
        core.gripper_target = self._target
        self._hold_for_hand(core, now)

    def _hold_for_hand(self, core, now) -> bool:
        """Whether the close waits for the hand (and the gripper is held where it is)."""
        if not self.clear_of_hand:
            return False
        hand = core.fresh_hand(now)
        gap = None if hand is None else float(np.linalg.norm(hand - core.tcp_position))
        if gap is not None and gap < core.cfg.close_hand_clearance:
            core.gripper_target = core.gripper_width
            if not self._held_for_hand:
                self._held_for_hand = True
                core._diag("warning", "close_held_for_hand",
                           f"{self.label}: the person's hand is {gap * 100:.0f} cm from the gripper: "
                           f"not closing until it is {core.cfg.close_hand_clearance * 100:.0f} cm away", now)
            return True
        if self._held_for_hand:
            self._held_for_hand = False
            core.gripper_target = self._target
            core._event("close_resumed", f"{self.label}: the hand is clear, closing", now)
        return False

    def update(self, core, now):
        if self._hold_for_hand(core, now):
            return False
        if abs(core.gripper_width - core.gripper_target) > 1e-4:
            return False
        if self.attach:
            core._grasped(self.attach, now)
        if self.release and core.held_object is not None:
            core._let_go(now)
        return True


class _FollowPlans(_Stage):
    """Follow plan/robot messages of the current task until the last one has ended."""

    needs_plans = True

    def __init__(self, label: str, meet_resting_hand: bool = False, partner_offset=None, until=None):
        self.label = label
        self.until = until
        """callable(core, now) -> bool: the stage ends as soon as it is true, the arm moving
        or not (FO: the tool's grasp is known and the person is done; the take goes on from
        the arm's course)."""
        self.meet_resting_hand = meet_resting_hand
        """With no plan being followed for ``meet_after_ns`` (none acceptable, or stopped by
        the watchdog and none since), a resting hand is met on the executor's own checked
        move (the person is done; no newer plan is coming)."""
        self.partner_offset = partner_offset
        """Covering: the tool goes to the hand shifted by this (the cloth's far edge), not
        to the hand itself."""

    def start(self, core, now):
        super().start(core, now)
        self.accepted = 0
        self.unmet_since: int | None = None  # (until) the arm at rest by a resting hand, until false
        self.meeting = False
        self.meet_tried = False  # a failed meeting move is tried again after meet_after_ns
        self.stalled_since: int | None = None
        self.search: _RouteSearch | None = None  # the meeting move from rest, under way
        from_lift, core._meeting_from_lift = core._meeting_from_lift, None
        if from_lift is not None and from_lift is core.follower.traj:
            self.meeting = True  # PUO's lift is on its way to the resting hand (_Lift)
            return
        if core._pending_plan is not None and core._plan_fits(core._pending_plan):
            arrived = core.follower.reached(now)  # the pick-up's lift, before a plan replaces it
            core._try_plan(core._pending_plan, now)
            self._meet_if_quicker(core, now, arrived)

    def _meet_hand(self, core, hand, now, dry=False, course=None):
        """The executor's own checked move to a resting hand (covering: to the hand shifted
        by ``partner_offset``), started or only planned (``dry``); None if none passes.
        ``course``: on from the moving arm's course (``ExecutorCore._course``)."""
        if self.partner_offset is not None:
            return core._meet_at(hand + np.asarray(self.partner_offset, float), now, dry=dry, course=course)
        return core._meet(hand, now, dry=dry, course=course)

    def _meeting_routes(self, core, hand) -> list:
        """:meth:`_meet_hand`'s routes from rest."""
        if self.partner_offset is not None:
            return core._meet_at_routes(hand + np.asarray(self.partner_offset, float))
        return core._meet_routes(hand)

    def meet_on_course(self, core, now) -> bool:
        """The plans went stale while the arm follows the last one, and the hand rests: the
        person is done, the predictor is not lost.  It publishes nothing once it has seen
        the motion end (a hand at rest for ``stop_rest_s`` short of its phase's end),
        though that last plan's own timing runs on.  Meet the resting hand on from the
        arm's course at its speed, instead of the watchdog's stop and a meeting move from
        rest (cell run OHTH_screw seed 1: HO stopped 0.37 s after it took the last plan
        and met the hand from rest 0.36 s later).  True if the meeting move started."""
        if self.meeting or not self.meet_resting_hand or not core.hand_resting(now):
            return False
        hand = core.fresh_hand(now)
        at_hand = float(np.linalg.norm(core.meeting_point(hand) - core.tcp_position)) <= core.cfg.meet_gap
        if self.partner_offset is None and at_hand:
            return False  # at the hand already: stopping there is all that is left
        course = core._course()
        if course is None:
            return False  # (nearly) at rest: the stop is over at once
        if self._meet_hand(core, hand, now, course=course) is None:
            return False
        self.meeting, self.meet_tried = True, True
        core._event("meet_hand", "the plans stopped with the hand at rest: meeting it on from the "
                                 f"arm's course at {course[1]:.2f} m/s", now)
        return True

    def _meet_if_quicker(self, core, now, arrived: bool):
        """The newest plan was caught up (it had ended: the person was faster than the
        pick-up), no plan is coming and the hand rests: meet the hand directly instead if
        that is done sooner.  The caught-up plan is re-timed up to 2.8 times slower (cell run
        OHTH_screw seed 1: HO took 5.9 s on it).  Replayed over 32 recorded hand-overs, HO
        ended 0.1-3.7 s sooner in 10 of them and later in none."""
        caught = core.follower.traj
        if (caught is None or core._live_plan or self.accepted != 1 or not self.meet_resting_hand
                or not core.person_done(now) or not arrived):
            return
        meet = self._meet_hand(core, core.fresh_hand(now), now, dry=True)
        # a followed plan ends at its goal (at_plan_goal), often well before its slow last
        # stretch; the meeting move once it has settled on its end
        caught_ns = core.goal_reached_ns(caught)
        if meet is None or meet.end_ns >= caught_ns:
            return
        core.follower.hold()  # (nearly) at rest, and the caught-up plan has not moved it yet
        core.follower.follow(meet, now, from_rest=True)
        self.meeting = True
        core._event("meet_hand", f"meeting the resting hand: done {(meet.end_ns - now) / 1e9:.1f} s from now, "
                                 f"the outdated plan caught up {(caught_ns - now) / 1e9:.1f} s", now)

    def update(self, core, now):
        if self.until is not None and not core.paused:
            if self.until(core, now):
                return True
            idle = core.follower.done(now) and core.hand_resting(now)
            self.unmet_since = (self.unmet_since or now) if idle else None
            if idle and now - self.unmet_since > core.cfg.grasp_timeout_ns:
                raise _Failed(f"{self.label}: the hand rested {core.cfg.grasp_timeout_ns / 1e9:.0f} s and "
                              f"no grasp of what it holds came (grasp/pose kept clear of the hand)")
        if self.meeting:
            if not core.paused:  # CO-R's release waits for the hand to be near anyway
                # (FO: over the hand, waiting there for the tool's grasp, ``until``)
                return core.follower.reached(now) and self.until is None
            # stopped on the way (the watchdog: the hand samples went stale): the arm is not
            # at the hand, so the subtask is not done (cell run OCWC seed 0: the covering
            # counted as laid 57 cm short, and CO-R waited for good); the hand is met again
            # once it is seen resting
            if not core.follower.at_rest:
                return False
            self.meeting, self.meet_tried, self.t0 = False, False, now
            core._event("meet_interrupted", "the move to the hand was stopped on the way: "
                                            "meeting it again when it is seen resting", now)
        stalled = self.accepted == 0 or (core.paused and core.follower.at_rest)
        self.stalled_since = (self.stalled_since or now) if stalled else None
        # The first meeting is tried as soon as no plan is coming (plans_stopped) or the
        # person is done (person_done: the newest plan ended, and the hand rests)
        waited = stalled and (now - max(self.t0, self.stalled_since) > core.cfg.meet_after_ns
                              or (not self.meet_tried and (core.plans_stopped(now) or core.person_done(now))))
        ready = (self.meet_resting_hand and (core.follower.done(now) or core.paused)
                 and core.hand_resting(now))
        if self.search is not None and not (stalled and ready):
            # a plan was taken, or the hand moved on: not a meeting tried, so the next one
            # may come as soon as the person is done again, not meet_after_ns later
            self.search, self.meet_tried = None, False
        if self.search is None and waited and ready:
            self.meet_tried = True
            hand = core.fresh_hand(now)
            away = float(np.linalg.norm(core.meeting_point(hand) - core.tcp_position)) > core.cfg.meet_gap
            if self.partner_offset is not None or away:
                self.search = _RouteSearch(self._meeting_routes(core, hand), hand)
            else:
                self.t0 = now  # at the hand already: wait for plans again
        if self.search is not None:
            traj = self.search.next(core, now)
            if traj is None:
                return False  # refused (on diag/executor): the next route at the next step
            self.search = None
            if traj is _RouteSearch.EXHAUSTED:
                self.t0 = now  # none passed: wait for plans again
            else:
                core.paused = False
                dist = float(np.linalg.norm(core.fresh_hand(now) - core.tcp_position))
                core._event("meet_hand", f"no acceptable plan: meeting the resting hand "
                                         f"{dist * 100:.0f} cm away", now)
                self.meeting = True
                return False
        if self.accepted == 0:
            if now - self.t0 > core.cfg.plan_wait_timeout_ns:
                raise _Failed(f"{self.label}: no acceptable plan within "
                              f"{core.cfg.plan_wait_timeout_ns / 1e9:.0f} s")
            return False
        if self.until is None and not core.paused and core.at_plan_goal(now):
            return True  # (FO ends on its own rule, not at the plan's goal)
        return self.until is None and not core.paused and core.follower.done(now)


class _Holding(_Stage):
    """PUO of an object already held (prepared): done at once."""

    label = "holding"

    def update(self, core, now):
        core._event("holding", f"already holding {core.held_object}", now)
        return True


class _WaitHand(_Stage):
    """CO-R rule: the hand within 5 cm of a partner point for 0.3 s.

    With ``meet`` (a hand-over): the hand-over plan ends where the predictor expected the
    hand; a hand that rests (moved under ``meet_rest`` in ``release_hold_ns``) within
    ``meet_distance`` of the TCP but not within the release distance is met - the TCP
    moves, on a checked move like any other, to ``meet_gap`` short of it.  A rejected
    meeting move is reported and the rule waits as before.
    """

    def __init__(self, label: str, partner, meet: bool = False):
        self.label = label
        self.partner = partner  # callable(core) -> point
        self.meet = meet

    def start(self, core, now):
        super().start(core, now)
        self.near_since: int | None = None
        self.met_at: np.ndarray | None = None
        self.search: _RouteSearch | None = None  # the meeting move from rest, under way

    def _drop_search(self) -> None:
        """A search cut off before it ended: that hand was not met, so it may be again."""
        if self.search is not None:
            self.search = self.met_at = None

    def _meet(self, core, now, hand) -> None:
        cfg = core.cfg
        if not core.follower.done(now) or not core.hand_resting(now):
            self._drop_search()  # (the hand moved on: met once it rests again)
            return
        if self.search is not None and np.linalg.norm(hand - self.met_at) >= cfg.meet_rest:
            self._drop_search()  # it rests somewhere else now: routes to there instead
        if self.search is None:
            if self.met_at is not None and np.linalg.norm(hand - self.met_at) < cfg.meet_rest:
                return  # met this hand already (or tried to)
            dist = float(np.linalg.norm(core.meeting_point(hand) - core.tcp_position))
            if not core.release_distance() <= dist <= cfg.meet_distance:
                return
            self.met_at = hand.copy()
            self.search = _RouteSearch(core._meet_routes(hand), hand)
        traj = self.search.next(core, now)
        if traj is None:
            return  # refused (on diag/executor): the next route at the next step
        self.search = None
        if traj is not _RouteSearch.EXHAUSTED:
            dist = float(np.linalg.norm(hand - core.tcp_position))
            core._event("meet_hand", f"hand rests {dist * 100:.1f} cm from the tool: meeting it", now)
        # none passed: wait as before

    def resume(self, core, now):
        self.met_at, self.search = None, None  # the meeting move was stopped: the resting hand is met again

    def update(self, core, now):
        if now - self.t0 > core.cfg.release_timeout_ns:
            raise _Failed(f"{self.label}: the hand did not come within "
                          f"{core.cfg.release_distance * 100:.0f} cm")
        hand = core.fresh_hand(now)
        near = hand is not None and np.linalg.norm(hand - self.partner(core)) < core.release_distance()
        if not near:
            self.near_since = None
            if self.meet and hand is not None:
                self._meet(core, now, hand)
            else:
                self._drop_search()  # (the hand is not seen)
            return False
        self._drop_search()  # (it came near by itself)
        if self.near_since is None:
            self.near_since = now
        return now - self.near_since >= core.cfg.release_hold_ns

"""The executor's own moves: straight TCP routes to a pose or to the person's hand,
the move onto a plan's start, and the pick-up's first move prepared while the arm waits.

:class:`OwnMoves` is the part of :class:`~pickassist.executor_core.core.ExecutorCore` that
plans the executor's own motions (the predictor's plans are taken, checked and blended in
by the core itself): every route is timed by TOPP-RA
(:mod:`~pickassist.executor_core.timing`) and passes
:func:`~pickassist.executor_core.safety.check_plan` before any of it runs.  It is a mixin:
its methods work on the core's arm, follower, scene, configuration and outbox.
"""

from __future__ import annotations

import contextlib
from dataclasses import replace

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from pickassist.executor_core.follower import JointTrajectory
from pickassist.executor_core.plans import plan_message, segment
from pickassist.executor_core.safety import (PersonHand, Verdict, check_plan, dynamics_check, dynamics_stretch,
                                             pose_clearance, sweep_clearance)
from pickassist.executor_core.stages import _Failed
# at load, not in the control loop: importing toppra takes 1.2-1.5 s (it loads matplotlib),
# and a cell run's first move, importing it there, stopped robot/state for 1.7 s
from pickassist.executor_core.tcp_path import TcpPath
from pickassist.executor_core.timing import joint_segment, path_joints, path_tail_joints, straight_leg, time_path
from pickassist.robot.arm import half_turned, nearer_twin

__all__ = ["OwnMoves", "READY_Q_TOL"]

READY_Q_TOL = 1e-3
"""Largest joint difference (rad) from where a prepared first move was planned at which it
is still made, from where the arm is (a TCP offset of under 1 mm, against the plan checks'
2 cm margin).  An arm come to rest after a task creeps on by 1-3e-4 rad over the next
second: at 1e-4 the moves were planned again, 80-100 ms each, as it crept (40 replayed
cell runs: 269 of 456 idle plans; none at 1e-3, and every run's subtask ends, warnings and
least box distance the same)."""


class OwnMoves:
    """The executor's own moves (module docstring); mixed into ``ExecutorCore``."""

    def _meet_at(self, target: np.ndarray, now: int, dry: bool = False,
                 course: tuple[np.ndarray, float] | None = None) -> JointTrajectory | None:
        """A checked move to ``target``, straight or over the top (``meet_lift``): started
        (or only returned, ``dry``), None if none passes.  ``course``: the arm is moving
        (:meth:`_course`), and each route goes on from its course at its speed."""
        return self._meet_by(self._meet_at_routes(target, course), now, dry,
                             0.0 if course is None else course[1])

    def _meet_at_routes(self, target: np.ndarray, course: tuple[np.ndarray, float] | None = None
                        ) -> list[tuple[np.ndarray, list, bool]]:
        """:meth:`_meet_at`'s routes, in the order tried (as :meth:`_meet_routes` gives
        them; none counts as over the top)."""
        lead = () if course is None else (course[0],)
        a = self._tcp if course is None else course[0]  # where the route leaves for the target
        z = max(a[2], target[2]) + self.cfg.meet_lift
        routes = [(), (np.array([a[0], a[1], z]),)]
        box = self.scene.obstacle
        if box is not None:  # up, across above the box, down: the cloth's edge laid beyond it
            z = max(z, box.top_z + self.cfg.meet_lift + 0.05)
            routes.append((np.array([a[0], a[1], z]), np.array([target[0], target[1], z])))
        return [(target, [*lead, *via], False) for via in routes]

    def _meet(self, hand: np.ndarray, now: int, dry: bool = False, rise: float = 0.0,
              course: tuple[np.ndarray, float] | None = None) -> JointTrajectory | None:
        """Start a checked move that brings the tool to a resting hand (or only return it,
        ``dry``); None if none passes.

        Tried in turn (:meth:`_meet_routes`): ``meet_gap`` short of the hand on the line
        from the tool; then ``meet_side`` from the hand on its side away from the obstacle
        box, diagonally away and up, and straight above it; then points around it
        (:meth:`_meeting_ring`); the first four whose end pose is clear
        (:meth:`_clear_meeting_points`), each straight there, then over the top, then over
        the top and down onto it.  A hand resting beside the box (hand-overs of the screw
        box: 5-6 cm from its corner) is reached only from there: the direct approach
        brings the gripper's fingers within the 2 cm margin (17.9 mm in a cell run), and
        the held screw box into the box.  Any point within
        ``release_distance`` of the hand serves CO-R's release rule.  ``rise``: the move
        first lifts the tool this far straight up (PUO's lift going on to the hand,
        :class:`_Lift`).  From rest the stages try the routes one per control step instead
        (``stages._RouteSearch``).  ``course``: the arm
        is moving (:meth:`_course`), and each route goes on from its course at its speed
        (with ``rise``: the course is the lift's, on up to its top); all in this control
        step, so a hand-over tries only its first ``ON_COURSE_PRESENT_ROUTES`` there.
        """
        routes = self._meet_routes(hand, rise, course)
        if course is not None and self.presentation().any():
            routes = routes[:self.ON_COURSE_PRESENT_ROUTES]
        return self._meet_by(routes, now, dry, 0.0 if course is None else course[1], hand=hand)

    ON_COURSE_PRESENT_ROUTES = 2
    """A hand-over's meeting on from the arm's course tries this many routes, in one control
    step (each is planned, timed and checked: ~25-30 ms).  Of the on-course meetings in
    40 replayed hand-overs (two live series on 9541df4), two took the second route (up to
    the point's height first) and one tried all 12 and none passed: 295 ms in one step
    (347 ms live, OHTH_screw seed 13).  Refused, the arm stops smoothly and meets the hand
    from rest, a route a step."""

    def _person_hand(self, hand) -> PersonHand | None:
        """The resting ``hand`` as the meeting checks of a hand-over model it (the arm kept
        ``min_hand_clearance`` from the palm, :meth:`SafetyScene.person_hand`); None when
        not presenting (a fetch closes on the tool in the hand; a covering meets the hand's
        partner point 26 cm off) or with no hand."""
        if hand is None or not self.presentation().any():
            return None
        return PersonHand(np.asarray(hand, float).copy(), self.cfg.hand_model_radius,
                          self.cfg.hand_model_half_thickness)

    def _clear_turn(self, pos, quat):
        """``quat`` or ``quat`` turned half about the TCP's z, whichever is nearer the TCP's
        orientation, unless its pose at ``pos`` is refused (no IK from the arm's joints, or
        not clear) and the other's is not: the gripper is the same either way.  After a
        fetch's grasp across the hand (a quarter turn from both), the nearer one's IK put
        the upper arm 11 mm into the table at the put-down's carry (cell run OHTR seed 3)."""
        near = nearer_twin(quat, self._tcp_o)
        other = half_turned(near)
        try:
            for q in (near, other):
                r = self.arm.ik(np.asarray(pos, float), q, seed=self.follower.q)
                if r.ok and pose_clearance(self.scene, r.q, self.cfg.safety) is None:
                    return q
        finally:
            self.arm.set_joints(self.follower.q)
        return near

    def _fetch_hand(self) -> PersonHand | None:
        """The person's hand as a fetch's take of the tool from it is checked against
        (:meth:`SafetyScene.person_hand`): a hand-over's disc at the resting hand, narrowed
        to leave the tool's grasp free, ``fetch_hand_room`` inside the grasp's horizontal
        distance from the palm's centre (8.5 cm for the handle's 11.5; the pads reach 1.1 cm
        either side of the TCP across the closing).  The grasp service has checked the
        gripper at the grasp, and on its way down, against the glove's points; this keeps the
        way there (from the arm's course, or over the palm) off the palm.  None out of a
        fetch's take."""
        if self.subtask != "FO" or self.held_object is not None or self.hand is None or self._pick is None:
            return None
        hand = np.asarray(self.hand, float)
        reach = float(np.hypot(*(np.asarray(self._pick["pose"]["position"], float) - hand)[:2]))
        radius = min(self.cfg.hand_model_radius, reach - self.cfg.fetch_hand_room)
        if radius <= 0.0:
            return None
        return PersonHand(hand.copy(), radius, self.cfg.hand_model_half_thickness)

    def _meet_by(self, routes, now: int, dry: bool = False, start_speed: float = 0.0, hand=None
                 ) -> JointTrajectory | None:
        """The first of ``routes`` (:meth:`_meet_routes`) that passes the checks, started
        (or only returned, ``dry``); None if none does.  ``hand``: the resting hand they go
        to, checked against in a hand-over (:meth:`_person_hand`)."""
        with self.scene.person_hand(self._person_hand(hand)):
            return self._first_route(routes, now, dry, start_speed)

    def _first_route(self, routes, now: int, dry: bool, start_speed: float) -> JointTrajectory | None:
        for route in routes:
            target, via, over = route[:3]
            quat = route[3] if len(route) > 3 else self._tcp_o  # (a meeting point turned about the vertical)
            turn_at = route[4] if len(route) > 4 else None
            try:
                traj = self._move_to(target, quat, now, "meet_hand", via=via, dry=dry,
                                     start_speed=start_speed, turn_at=turn_at)
            except _Failed:
                continue  # each rejection is on diag/executor
            if over and not dry:
                self._event("meet_over", f"meeting the hand over the top, "
                                         f"{self.cfg.meet_lift * 100:.0f} cm above", now)
            return traj
        return None

    def _meet_routes(self, hand: np.ndarray, rise: float = 0.0,
                     course: tuple[np.ndarray, float] | None = None) -> list[tuple[np.ndarray, list, bool]]:
        """:meth:`_meet`'s routes to ``hand`` from where the arm is, in the order tried:
        (target, via points, whether it goes over the top).

        A hand-over (:meth:`presentation`) goes to the point over the palm or within 2 cm
        of it (``PRESENT_POINTS``: the world hands an object over within 8 cm of the palm;
        4 cm above the point, the screw box was 8.8 cm from it), with the resting hand in the checks
        (:meth:`_person_hand`), straight, up to its height first, over the top, over and
        down (the straight way from the lift, below the hand, went through the glove's
        fingers), then the same with the held object turned."""
        cfg = self.cfg
        person = self._person_hand(hand)
        hand = self.meeting_point(hand)  # (a hand-over's object over the palm)
        up = np.array([0.0, 0.0, 1.0])
        on_course = course is not None and rise <= 0.0
        # where the move leaves the vertical, or the arm's course
        top = np.asarray(course[0], float) if on_course else self._tcp + rise * up
        lead = () if course is None else (np.asarray(course[0], float),)
        away = self._off_the_box(hand)
        away = None if away is None or np.linalg.norm(away) <= 1e-6 else away / np.linalg.norm(away)
        if person is not None:
            # the point, and a little above it or away from the box (as far as CO-R's
            # release allows): turned as a last resort, as below
            away_xy = np.zeros(3) if away is None else np.array([away[0], away[1], 0.0])
            if np.linalg.norm(away_xy) > 1e-6:
                away_xy /= np.linalg.norm(away_xy)
            targets = ring = [hand + dz * up + dxy * away_xy for dz, dxy in self.PRESENT_POINTS
                              if dxy == 0.0 or away is not None]
        else:
            d = hand - top
            targets = [hand - cfg.meet_gap * d / max(float(np.linalg.norm(d)), 1e-9)]
            if away is not None:
                targets.append(hand + cfg.meet_side * away)
                diagonal = away + up
                targets.append(hand + cfg.meet_side * diagonal / np.linalg.norm(diagonal))
            targets.append(hand + cfg.meet_side * up)
            ring = self._meeting_ring(hand)
        with self.scene.person_hand(person):
            points = self._clear_meeting_points([(t, self._tcp_o) for t in targets + ring])
            if not points and self.scene.held is not None:
                # the held object turned a quarter about the vertical: a screw box long along
                # the box's face the hand rests at lies across it then
                points = self._clear_meeting_points([(t, q) for q in self._turned(self._tcp_o) for t in ring])
        if not points:
            self._no_meeting_point(hand)
        # straight there, else over the top: the straight line from the object's place to a
        # hand beside the box passes low over the box's corner (fingers 17-20 mm from it)
        base_z = top[2] if on_course else self._tcp[2]
        over = np.array([top[0], top[1], max(top[2], max(base_z, hand[2]) + cfg.meet_lift)])
        lifted = [((top,) if rise > 0.0 else ()), (over,)]
        # over the top and down onto the point from above it, turned by the time it is
        # above it: the slanting last leg of the route over the top brings what the gripper
        # holds across the box's corner, and so does turning it on the way down
        def down(t, q):
            return (t, [*lead, over, np.array([t[0], t[1], over[2]])], True, q, len(lead) + 1)

        if person is None:
            routes = [(t, [*lead, *via], k == 1, q) for k, via in enumerate(lifted) for t, q in points]
            return routes + [down(t, q) for t, q in points]
        # out of the hand's reach first, then up and over to the point: a gripper that
        # came to rest beside the hand at its height (its fingers under the palm's) passes
        # the hand's disc every other way
        side = top[:2] - hand[:2]
        out = None
        if np.linalg.norm(side) < person.radius + 0.03:
            side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([-1.0, 0.0])
            out = np.array([*(hand[:2] + (person.radius + 0.03) * side), top[2]])
        routes = []
        for t, q in points:
            level = [np.array([top[0], top[1], t[2]])] if t[2] > top[2] + 0.01 else []
            routes += [(t, [*lead, *lifted[0]], False, q)]
            if level:
                routes += [(t, [*lead, *lifted[0], *level], False, q)]
            routes += [(t, [*lead, *lifted[1]], True, q), down(t, q)]
            if out is not None:
                routes += [(t, [*lead, *lifted[0], out, np.array([out[0], out[1], over[2]])], True, q)]
        return routes

    PRESENT_POINTS = ((0.0, 0.0), (0.0, 0.02), (0.01, 0.0), (0.01, 0.015), (0.02, 0.0))
    """A hand-over's meeting points: (up, away from the box) from the point over the palm
    (m), each within 2 cm of it (``present_release_distance`` less 5 mm).  By a hand that
    rests 1.7 cm under the box's top at its corner (cell run OHTH_screw seed 3), the held
    screw box keeps 2 cm over the box only 1.9 cm above the point."""

    @staticmethod
    def _turned(quat) -> list[np.ndarray]:
        """``quat`` turned +90 and -90 degrees about the world's vertical."""
        return [np.array(pb.multiplyTransforms([0, 0, 0], pb.getQuaternionFromEuler((0.0, 0.0, a)),
                                               [0, 0, 0], list(map(float, quat)))[1])
                for a in (np.pi / 2.0, -np.pi / 2.0)]

    def _off_the_box(self, point: np.ndarray) -> np.ndarray | None:
        """``point`` less its nearest point of the obstacle box's axis-aligned bounds (zero
        inside them); None without a box."""
        box = self.scene.obstacle
        if box is None:
            return None
        lo, hi = box.center - box.size / 2.0, box.center + box.size / 2.0
        return point - np.clip(point, lo, hi)

    RING_AZIMUTHS = (22.5, -22.5, 45.0, -45.0, 67.5, -67.5, 90.0, -90.0, 135.0, -135.0, 180.0)
    RING_ELEVATIONS = (0.0, 30.0, 60.0)

    def _meeting_ring(self, hand: np.ndarray) -> list[np.ndarray]:
        """More meeting points, after :meth:`_meet_routes`' own: ``meet_side`` from the
        hand and 5 mm inside ``release_distance``, around it at ``RING_AZIMUTHS`` (degrees
        from its side away from the box, or from the robot when there is no box) and
        ``RING_ELEVATIONS``, and straight above it.  What the gripper
        holds hangs under it and reaches along the jaws (a screw box 4.5 cm under the TCP,
        12 cm long): by a hand that rests at the box's corner, the few points beside and
        above it left it within the margin of the box, or in it."""
        off = self._off_the_box(hand)
        away = (hand - self._tcp if off is None else off)[:2]
        if np.linalg.norm(away) < 1e-6:
            away = np.array([1.0, 0.0])
        a0 = float(np.arctan2(away[1], away[0]))
        out = []
        # at meet_side, then as far as CO-R's release allows (5 mm inside it)
        for r in (self.cfg.meet_side, self.cfg.release_distance - 0.005):
            for el in np.radians(self.RING_ELEVATIONS):
                for az in a0 + np.radians(self.RING_AZIMUTHS):
                    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
                    out.append(hand + r * d)
            out.append(hand + r * np.array([0.0, 0.0, 1.0]))
        return out

    MEETING_POINTS = 4
    """How many meeting points :meth:`_clear_meeting_points` gives at most."""

    def _clear_meeting_points(self, poses: list) -> list:
        """The first ``MEETING_POINTS`` of the (target, orientation) ``poses`` whose end
        pose (solved from where the arm is) keeps the plan checks' margin, in their order:
        a refused end costs its route a control step of planning, and by a hand at the
        box's corner most points end in the margin (the route's own check still decides).
        Points the arm cannot reach stay (its check says why).  Checking all 72 took 26 ms
        (median; 47 at most) of a control step in replayed runs; the first few clear ones
        are found after a handful."""
        safety = self.cfg.safety
        q0 = self.follower.q
        keep = []
        try:
            for t, q in poses:
                if len(keep) >= self.MEETING_POINTS:
                    break
                r = self.arm.ik(t, q, seed=q0, pos_tol=safety.reach_tol, rot_tol=safety.rot_tol)
                if not r.ok or pose_clearance(self.scene, r.q, safety) is None:
                    keep.append((t, q))
        finally:
            self.arm.set_joints(q0)
        return keep

    _unmet_hand: np.ndarray | None = None  # the hand last reported with no meeting point

    def _no_meeting_point(self, hand: np.ndarray) -> None:
        """Say that no point near ``hand`` keeps the margin, once for a hand that stays
        (within 2 cm) where it was: the arm waits, holding what it holds."""
        if self._unmet_hand is not None and np.linalg.norm(hand - self._unmet_hand) < 0.02:
            return
        self._unmet_hand = np.asarray(hand, float).copy()
        what = f"the held {self.scene.held.name}" if self.scene.held is not None else "the gripper"
        where = (f"within {max(np.hypot(*p) for p in self.PRESENT_POINTS) * 100:.0f} cm of the point over "
                 f"the resting hand's palm" if self.presentation().any() else
                 f"within {(self.cfg.release_distance - 0.005) * 100:.1f} cm of the resting hand")
        self._diag("warning", "no_meeting_point",
                   f"no point {where} keeps {what} "
                   f"{self.cfg.safety.min_clearance * 100:.0f} cm from the box and the table: "
                   f"waiting for the hand to move", self._now)

    def _connected(self, traj: JointTrajectory, now: int) -> tuple[JointTrajectory | None, dict]:
        """Prefix ``traj`` with a move from the current joints to its first point.

        The move is one or two straight joint-space segments, q(s) = q0 + s (q1 - q0), each
        from rest to rest and time-optimal within ``limit_fraction`` of the joint limits
        (:func:`~pickassist.executor_core.timing.joint_segment`; they were minimum-jerk,
        T = max(0.3 s, 1.875 |dq| / (0.8 v_max), sqrt(5.77 |dq| / (0.8 a_max))), and a
        covering's first plan, 0.6-0.7 rad from the arm, started to move it only 0.006 rad
        in 120 ms), each straight joint path swept against the table and the box like any
        plan.  The
        direct segment is tried first; if it is not clear, the TCP goes up first (by
        ``connect_lifts``, as a pick-and-place cell leaves a surface), then to the plan's
        start: a covering robot that holds the cloth beside the box and starts late would
        otherwise cut the box's corner on its way onto the plan (a covering run: every plan
        rejected, 10-20 mm from the box).  The plan is delayed by whatever the move needs
        beyond the plan's own start time.  Returns (None, details) when no move is clear.
        """
        from pickassist.executor_core.safety import sweep_clearance

        q0, q1 = self.follower.q, traj.q[0]
        if float(np.max(np.abs(q1 - q0))) < 0.02:
            return traj, {}
        vmax, amax = self._limits()
        f = self.cfg.limit_fraction

        routes = [[q0, q1]]
        for lift in self.cfg.connect_lifts:
            r = self.arm.ik(self._tcp + [0.0, 0.0, lift], self._tcp_o, seed=q0)
            if r.ok:
                routes.append([q0, r.q, q1])
        bad = None
        for route in routes:
            bad = None
            for a, b in zip(route[:-1], route[1:]):
                bad = sweep_clearance(self.scene, np.array([a, b]), self.cfg.safety)
                if bad is not None:
                    break
            if bad is None:
                break
        self.arm.set_joints(self.follower.q)
        if bad is not None:
            return None, dict(bad.details, segment="move to the plan's start")
        t_prev = now + 20_000_000
        t_parts, q_parts = [], []
        for i, (a, b) in enumerate(zip(route[:-1], route[1:])):
            t_c, q_c = joint_segment(a, b, t_prev, f * vmax, f * amax)
            if i:  # the via point is the previous segment's last sample
                t_c, q_c = t_c[1:], q_c[1:]
            t_parts.append(t_c)
            q_parts.append(q_c)
            t_prev = int(t_c[-1])
        t_c, q_c = np.concatenate(t_parts), np.vstack(q_parts)
        n = len(t_c)
        shift = max(0, int(t_c[-1]) - int(traj.times_ns[0]))
        t_p = traj.times_ns[1:] + shift
        times = np.concatenate([t_c, t_p])  # t_p[0] > t_c[-1]: plan times strictly increase
        g = None if traj.gripper is None else np.concatenate([np.full(n, traj.gripper[0]), traj.gripper[1:]])
        if len(routes[0]) != len(route):
            self._diag("info", "connect_lifted", "the direct move to the plan's start was not clear: "
                       f"lifted {float(self.arm.fk(route[1])[0][2] - self._tcp[2]) * 100:.0f} cm first", now)
        return JointTrajectory(times, np.vstack([q_c, traj.q[1:]]), g), {}

    def _limits(self) -> tuple[float, float]:
        """The smallest joint velocity and acceleration limits the plan checks allow
        (URDF limits times the safety margins: ``--acceleration-scale`` on the service)."""
        lim, sc = self.arm.limits, self.cfg.safety
        return (float(lim.velocity.min()) * sc.velocity_margin,
                float(lim.acceleration.min()) * sc.acceleration_margin)

    def _move_to(self, pos, quat, now: int, label: str, via=(), leaving: bool = False,
                 dry: bool = False, turn_first: bool = False, report: bool = True,
                 turn_at: int | None = None, start_speed: float = 0.0) -> JointTrajectory:
        """Plan, check and start one of the executor's own moves (``dry``: only plan and
        check it); returns its joint trajectory, _Failed if rejected (on diag/executor
        unless not ``report``).

        Straight legs of the TCP from where it is through the points ``via`` to ``pos``,
        the orientation turning on the last leg (``turn_first``: on the first).  With
        ``corner_radius`` the corners are rounded and the whole route is one move, timed
        for the shortest time (:func:`~pickassist.executor_core.timing.path_leg`, TOPP-RA)
        within ``limit_fraction`` of the joint limits and ``tcp_speed``; with
        ``corner_radius`` 0 each leg goes from rest to rest, timed the same way
        (:func:`~pickassist.executor_core.timing.straight_leg`).  A rounded route's joint
        path is swept for clearance before it is timed; the whole is then checked as one
        plan.  A plan over the speed or acceleration limits all the same is
        re-timed slower by the smallest stretch that fits them (:func:`dynamics_stretch`),
        twice at most.  A move ``leaving`` a place (the retreat
        after a release) is checked against the smaller of the 2 cm clearance and the one
        the arm has now, but never below the live check's 1 cm: a hand-over at the box's
        corner leaves the fingers 19.7 mm from it, and a retreat that must start at 2 cm
        could never start.

        ``turn_at``: the orientation turns until the TCP reaches ``via[turn_at]`` (overrides
        ``turn_first``, which is ``turn_at`` 0).  ``start_speed``: the TCP is moving at this
        speed (m/s) along the route's first leg (the route must start on its course); the
        rounded route is timed from it, and a route it cannot be timed from is refused.
        """
        safety = self.cfg.safety
        if leaving:
            now_clear = min((d for d, _ in self.scene.clearances(
                self.follower.q, safety, max_distance=safety.min_clearance + 0.01).values()),
                default=np.inf)
            self.arm.set_joints(self.follower.q)
            if now_clear < safety.min_clearance:
                safety = replace(safety, min_clearance=max(self.cfg.live_min_clearance + 0.002,
                                                           now_clear - 0.001))

        if self.scene.hand is not None:
            # an arm already inside the hand's margin, or its model (a hand that came to rest
            # beside the gripper: the disc reaches round it) may move on, no deeper than it is
            c = self.scene.clearances(self.follower.q, safety, max_distance=safety.min_hand_clearance + 0.01)
            self.arm.set_joints(self.follower.q)
            if c["hand"][0] < safety.min_hand_clearance:
                safety = replace(safety, min_hand_clearance=c["hand"][0] - 0.001)

        points = [np.asarray(v, float) for v in via] + [np.asarray(pos, float)]
        turn_at = (0 if turn_first else len(points) - 1) if turn_at is None else int(turn_at)
        return self._checked_move(points, quat, now, label, safety, dry, turn_at, report, start_speed)

    def _checked_move(self, points, quat, now: int, label: str, safety, dry: bool, turn_at: int,
                      report: bool = True, start_speed: float = 0.0) -> JointTrajectory:
        """:meth:`_move_to`'s move through ``points``: rounded corners (``corner_radius``:
        one path, timed as one move) or sharp ones (a straight leg from rest to rest
        between each two)."""
        from pickassist.executor_core.plans import concat_segments

        vmax, amax = self._limits()
        f = self.cfg.limit_fraction
        # a control step ahead from rest; on from the arm's course at once, where it is now
        # (a step ahead, the reference waited there while the arm went on: 0.045 rad behind
        # at 0.73 m/s, replayed OHTH_screw seed 1)
        start = now + (0 if start_speed > 0.0 else 20_000_000)
        q = self.follower.q
        legs = None
        if self.cfg.corner_radius > 0.0:  # (a move without via points is one straight line either way)
            turns = [self._tcp_o] * turn_at + [quat] * (len(points) - turn_at)
            path = TcpPath([self._tcp] + points, [self._tcp_o] + turns, self.cfg.corner_radius)
            # the end pose, then the path's sweep, before the timing: a route refused for
            # clearance (most refusals: a hand beside the box) costs its IK and part of a
            # sweep instead of TOPP-RA and the full check as well (~107 -> ~25 ms a route)
            end = self.arm.ik(path.position(1.0), path.orientation(1.0), seed=q)
            bad = pose_clearance(self.scene, end.q, safety) if end.ok else None
            if bad is not None:
                bad.details["at"] = "the move's end"
            elif end.ok and self.cfg.tail_check > 0.0:
                tail = path_tail_joints(self.arm, path, end.q, self.cfg.tail_check)
                if tail is not None:
                    bad = sweep_clearance(self.scene, tail[1], safety, tcp=tail[0])
                    if bad is not None:
                        bad.details["at"] = (f"the move's last {self.cfg.tail_check * 100:.0f} cm, "
                                             "samples from its end")
            joints = path_joints(self.arm, q, path) if bad is None else None
            if joints is not None:
                bad = sweep_clearance(self.scene, joints[1], safety, from_end=True,
                                      tcp=path.position(joints[0]))
            self.arm.set_joints(self.follower.q)
            if bad is not None:
                return self._refused(bad, label, now, report)
            leg = None if joints is None else time_path(path, *joints, start, f * vmax, f * amax,
                                                         self.cfg.tcp_speed, start_speed=start_speed)
            # None: no IK somewhere on the path; the legs below find which and the check says
            # where (on the same route: a fallback must not cut the route's corners)
            legs = None if leg is None else [(*leg, None)]
            if legs is None and start_speed > 0.0:  # (legs from rest would not start on the way)
                raise _Failed(f"{label}: no timing of the route from the arm's speed {start_speed:.2f} m/s")
        elif start_speed > 0.0:
            raise ValueError("a moving start needs rounded corners (corner_radius > 0)")
        if legs is None:
            legs, t0, a, oa = [], start, self._tcp, self._tcp_o
            for k, pt in enumerate(points):
                ob = quat if k >= turn_at else oa  # the legs the TCP turns on
                leg = straight_leg(self.arm, q, a, pt, oa, ob, t0, f * vmax, f * amax, self.cfg.tcp_speed)
                if leg is None:  # no IK on the way: the check below says where
                    leg = segment(a, pt, oa, ob, t0, max(0.5, 1.875 * float(np.linalg.norm(pt - a))
                                                         / self.cfg.tcp_speed))[:3]
                legs.append((*leg, None))
                t0, a, oa, q = int(leg[0][-1]), pt, ob, self.arm.q
        self.arm.set_joints(self.follower.q)
        t, p, o, _ = concat_segments(*legs)
        return self._checked_start(t, p, o, start, now, label, safety, dry, report, start_speed)

    def _checked_start(self, t, p, o, start: int, now: int, label: str, safety, dry: bool, report: bool,
                       start_speed: float = 0.0) -> JointTrajectory:
        """Check the own move ``(t, p, o)`` (TCP poses from ``start``) as a plan, slowed to
        the limits if need be, and start it (``dry``: only check it); _Failed if refused."""
        self._internal_seq += 1
        msg = plan_message(t, p, o, stamp_ns=now, seq=self._internal_seq, task=self.task or "none",
                           subtask=self.subtask)
        v = check_plan(msg, self.follower.q, self.scene, now, safety, validate_schema=False)
        for attempt in range(2):
            if v.reason not in ("velocity", "acceleration") or v.joints is None:
                break
            # the same path slower: its joint solution is the same, so only the dynamics and
            # then the sweep are checked again (as ExecutorCore._slowed does for plans).  By
            # the stretch that fits, not a fixed 1.25: TOPP-RA's samples of a moving start
            # came out 0.4 % over an acceleration limit, and 1.25 made a 1.76 s meeting
            # move 2.2 s, slower than stopping first
            k = 1.001 * dynamics_stretch(v.times_ns, v.joints, self.arm.limits, safety)
            t = start + np.round((v.times_ns - start) * k).astype(np.int64)
            bad = dynamics_check(t, v.joints, self.arm.limits, safety)
            if bad is None:
                bad = sweep_clearance(self.scene, v.joints, safety)
                self.arm.set_joints(self.follower.q)
            v = Verdict(bad is None, "ok" if bad is None else bad.reason,
                        {"waypoints": len(t)} if bad is None else bad.details, times_ns=t, joints=v.joints)
        if report:  # (a move prepared while idle is not the verdict anyone asked for)
            self.last_verdict = v
        if v.ok:
            # start from the current joints exactly (the first waypoint is the current pose)
            qs = v.joints.copy()
            qs[0] = self.follower.q
            traj = JointTrajectory(v.times_ns, qs)
            if not dry:  # dry: checked and returned, not started
                if start_speed > 0.0:  # timed from the arm's speed: taken over without a blend
                    self.follower.follow_on(traj, now)
                else:
                    self.follower.follow(traj, now, from_rest=True)
                # the executor's own move: no plan is coming for it, so the watchdog
                # watches the hand only (it stopped a meeting move every step because
                # the plan before it was live, replayed OHTH_screw seed 6)
                self._live_plan = False
            return traj
        return self._refused(v, label, now, report)

    def _tool_axis_turn(self, quat) -> float | None:
        """The turn (rad) about the TCP's approach axis (its z) that takes its orientation
        to ``quat``; None if ``quat`` is not such a turn of it (0.02 rad of tilt or more)."""
        rel = (Rotation.from_quat(self._tcp_o).inv() * Rotation.from_quat(quat)).as_rotvec()
        return None if float(np.hypot(rel[0], rel[1])) >= 0.02 else float(rel[2])

    def _turning_take(self, pos, turn: float, now: int, dry: bool, report: bool) -> JointTrajectory:
        """FO's take from rest: over to ``fetch_approach_height`` above the grasp and down
        onto it, the gripper turning ``turn`` about its approach axis meanwhile.

        The turn is wrist 3 alone (the approach axis is its axis, the TCP on it), so it is
        timed on its own, rest to rest within the limits (:func:`joint_segment`), and the
        way down at the TCP's orientation of now (TOPP-RA, :func:`time_path`); the way down
        waits at the start for as long as it takes for the turn to be done by the time the
        TCP is ``fetch_turn_until`` above the grasp:

            delay = max(0, T_turn - t(z - z_grasp <= fetch_turn_until)),
            o(t) = o_0 R_z(turn(t)).

        Turned as the route's orientation instead, coupled to the route's progress, the
        turn set the pace of the way down: a test's 0.77 rad take took 24 s from the latch
        to the close turned by the point above the grasp, 2.0 s turned by 4 cm above it,
        and 1.57 s this way.  A take that also turns the base (the arm behind the grasp)
        adds the base's turn to wrist 3's, and the check stretches it to the limits.
        """
        vmax, amax = self._limits()
        f = self.cfg.limit_fraction
        start = now + 20_000_000  # (a control step ahead, from rest, as any own move)
        # over to the point above the grasp, then straight down; from less than 3 cm beside
        # it straight to the turn's end and down (through it from 1.4 cm away, the corner's
        # 7 mm rounding put the elbow at 14.7 rad/s^2 in the check, and the whole move was
        # stretched 1.7 times; replayed cell run)
        pos = np.asarray(pos, float)
        above = pos + np.array([0.0, 0.0, self.cfg.fetch_approach_height])
        low = pos + np.array([0.0, 0.0, min(self.cfg.fetch_turn_until, self.cfg.fetch_approach_height)])
        via = [above] if float(np.hypot(*(self._tcp - above)[:2])) > 0.03 else []
        path = TcpPath([self._tcp, *via, low, pos], [self._tcp_o] * (len(via) + 3), self.cfg.corner_radius)
        joints = path_joints(self.arm, self.follower.q, path)
        self.arm.set_joints(self.follower.q)
        leg = None if joints is None else time_path(path, *joints, start, f * vmax, f * amax, self.cfg.tcp_speed)
        if leg is None:
            raise _Failed("approach: no IK or no timing of the way down onto the grasp")
        times, p, _ = leg
        # (sampled every ms: interpolated from its 20 ms samples onto the way down's times,
        # the turn's switch from speeding up to slowing down showed 5.96 rad/s^2 in the check)
        tt, spin = joint_segment(np.zeros(1), np.array([turn]), start, f * vmax, f * amax, dt_s=0.001)
        dt = int(times[1] - times[0]) if len(times) > 1 else 20_000_000
        under = np.flatnonzero(p[:, 2] - pos[2] <= self.cfg.fetch_turn_until)
        reach = int(times[under[0]] - start) if len(under) else int(times[-1] - start)
        n_wait = int(np.ceil(max(0, int(tt[-1] - start) - reach) / dt))
        times = np.concatenate([start + dt * np.arange(n_wait), times + n_wait * dt])
        p = np.vstack([np.repeat(p[:1], n_wait, axis=0), p])
        if times[-1] < tt[-1]:  # (the turn outlasts the way down: the TCP waits at the grasp)
            extra = int(np.ceil((tt[-1] - times[-1]) / dt))
            times = np.concatenate([times, times[-1] + dt * np.arange(1, extra + 1)])
            p = np.vstack([p, np.repeat(p[-1:], extra, axis=0)])
        angle = np.interp(times, tt, spin[:, 0])
        o = (Rotation.from_quat(self._tcp_o) * Rotation.from_rotvec(np.outer(angle, [0.0, 0.0, 1.0]))).as_quat()
        return self._checked_start(times, p, o, start, now, "approach", self.cfg.safety, dry, report)

    def _move_joints(self, q1, now: int, label: str) -> JointTrajectory:
        """Start a checked rest-to-rest move along the straight joint-space line from the
        arm's joints to ``q1``, time-optimal within ``limit_fraction`` of the joint limits
        (:func:`~pickassist.executor_core.timing.joint_segment`) and swept for clearance like
        any move; _Failed if refused (on diag/executor)."""
        q0 = self.follower.q.copy()
        vmax, amax = self._limits()
        f = self.cfg.limit_fraction
        t, q = joint_segment(q0, np.asarray(q1, float), now + 20_000_000, f * vmax, f * amax)
        bad = sweep_clearance(self.scene, q, self.cfg.safety)
        self.arm.set_joints(self.follower.q)
        if bad is not None:
            self._refused(bad, label, now, True)
        q = q.copy()
        q[0] = q0
        traj = JointTrajectory(t, q)
        self.follower.follow(traj, now, from_rest=True)
        self._live_plan = False  # (an own move: no plan is coming for it)
        return traj

    def _refused(self, v: Verdict, label: str, now: int, report: bool):
        """Raise _Failed for an own move refused by ``v`` (on diag/executor if ``report``)."""
        if report:
            self.last_verdict = v
            self._diag("warning", "plan_rejected", f"{label}: {v.describe()}", now)
        raise _Failed(f"{label}: {v.describe()}")

    # --------------------------------------------------------------- sequences
    def _grasp(self, obj: str):
        """The grasp PUO uses: latched when the approach starts, so a later grasp/pose
        computed while the arm itself occludes the object does not move the target."""
        g = self._pick if self._pick is not None else self.grasps.get(obj)
        if g is None:
            return None
        return np.asarray(g["pose"]["position"], float), np.asarray(g["pose"]["orientation"], float)

    def _pick_width(self, grasp: dict) -> float:
        """The gripper's width on the approach to ``grasp``: its object's width + 2 cm."""
        return float(np.clip(grasp["width"] + 0.02, 0.0, self.arm.model.max_opening))

    def _first_move(self, grasp: dict, now: int, dry: bool, report: bool = True):
        """PUO's first move to ``grasp`` (see :class:`_ApproachDescend`): (trajectory,
        whether it goes on down onto the grasp); _Failed if refused; None if the arm,
        moving, had to be stopped first (started only, not ``dry``)."""
        pos = np.asarray(grasp["pose"]["position"], float)
        quat = np.asarray(grasp["pose"]["orientation"], float)
        # (a fetch's from its own height: FO's plans end there, over the person's hand)
        h = self.cfg.fetch_approach_height if self.subtask == "FO" else self.cfg.approach_height
        above = pos + np.array([0.0, 0.0, h])
        # out of a replaced pick-up's descent straight up first (_replace_task)
        up = [] if self._withdraw_z is None or self._tcp[2] >= self._withdraw_z - 1e-3 \
            else [np.array([self._tcp[0], self._tcp[1], self._withdraw_z])]
        merged = self.gripper_width >= self._pick_width(grasp) - 1e-4 and self.cfg.corner_radius > 0.0

        if self.subtask == "FO" and merged and not up:
            turn = self._tool_axis_turn(quat)
            if turn is not None and abs(turn) > 1e-3:
                return self._turning_take(pos, turn, now, dry, report), True

        def approach(lead, turn_at: int, report: bool, start_speed: float = 0.0):
            """Through ``lead`` on down onto the grasp (turned by ``lead[turn_at]``), or only
            to above it when the gripper must open first."""
            if merged:
                return self._move_to(pos, quat, now, "approach", via=[*lead, above], turn_at=turn_at, dry=dry,
                                     report=report, start_speed=start_speed), True
            return self._move_to(above, quat, now, "approach", via=lead, dry=dry, report=report,
                                 start_speed=start_speed), False

        course = self._course() if not up else None
        if course is not None:  # under way (a hedge): on from the way it goes, at its speed
            with contextlib.suppress(_Failed):
                return approach([course[0]], 1, False, course[1])
            if not dry:
                # No route on from the arm's speed (the tool behind its course): stop, and
                # start from rest.  Started as from rest while the arm still moved, the
                # time-optimal move ran away from it (cell run OHTH_screw seed 7: 0.39 rad
                # behind its reference, the TCP 8 cm off the checked path, stopped by the
                # live check 9 mm from the table).
                self.follower.stop()
                self._diag("info", "stop_to_turn", f"approach: no route on from the arm's course at "
                           f"{course[1]:.2f} m/s; stopping to start from rest", now)
                return None
        return approach(up, 0, report)

    def _course(self) -> tuple[np.ndarray, float] | None:
        """While the arm moves: a point ahead on the TCP's present course and its speed there
        (m/s), for a move that goes on from it; None at rest, below ``course_min_ahead``, or
        without ``corner_radius`` (a moving start needs the rounded route).  The point is as
        far ahead as the TCP goes in ``course_ahead_s`` at that speed."""
        if self.follower.at_rest or self.cfg.corner_radius <= 0.0:
            return None
        h = 1e-3  # the TCP's velocity by a forward difference over 1 ms of the joints' speeds
        q, qd = self.follower.q, self.follower.qd
        p0, p1 = self.arm.tcp_positions(np.vstack([q, q + h * qd]))
        v = (p1 - p0) / h
        speed = float(np.linalg.norm(v))
        ahead = speed * self.cfg.course_ahead_s
        if ahead < self.cfg.course_min_ahead:
            return None  # barely under way: from rest is as good, and no detour
        return p0 + v / speed * ahead, speed

    def _first_move_key(self, grasp: dict) -> tuple:
        """What PUO's first move depends on, besides the joints: the grasp, the gripper,
        the scene as its checks saw it (:attr:`SafetyScene.version`: any box replaced, by
        its centre, size or yaw; keyed on the centre and size alone, a prepared move ran
        10 mm into a box turned 90 degrees about its centre)."""
        p = grasp["pose"]
        return (tuple(p["position"]), tuple(p["orientation"]), grasp["width"], self.gripper_width,
                self.scene.version, self.scene.held_key)

    def _ready_move_holds(self, ready, grasp: dict) -> bool:
        """A prepared first move (:meth:`_prepare_first_moves`) is still the one to make:
        same grasp, gripper and box, and the arm within ``READY_Q_TOL`` of where it was
        planned from (an arm "at rest" still creeps while it settles: keyed on its exact
        joints, the move was planned again at every control step)."""
        return (ready is not None and ready[0] == self._first_move_key(grasp)
                and float(np.max(np.abs(ready[4] - self.follower.q))) <= READY_Q_TOL)

    def _prepare_first_moves(self, now: int) -> None:
        """While idle and at rest, plan and check PUO's first move to each object a task
        may pick up that rests on the table (``ready_move_max_height``), one object per
        control step, again whenever its grasp, the box or the arm changes.  When the intent
        comes, that move starts at once (a cell run: planning it then kept robot/state from
        going out for 100-220 ms at the start of every pick-up).  A move that fails is
        planned again, and reported, when it is needed."""
        for obj in self._pickable:
            g = self.grasps.get(obj)
            if g is None or obj == self.held_object or \
                    g["pose"]["position"][2] - self.cell.table_top_z > self.cfg.ready_move_max_height:
                continue  # none, held, or held up by someone (ready_move_max_height)
            if self._ready_move_holds(self._ready_moves.get(obj), g):
                continue
            try:
                traj, merged = self._first_move(g, now, dry=True, report=False)
            except _Failed:
                traj, merged = None, False
            self._ready_moves[obj] = (self._first_move_key(g), traj, merged, int(now), self.follower.q.copy())
            return  # one plan per step: the loop keeps its rate

    def _start_first_move(self, obj: str, now: int) -> bool:
        """Start PUO's first move to the latched grasp: the one prepared while idle if it
        still holds (shifted to start now), else planned now.  True if it goes on down;
        None if the arm is stopping first (:meth:`_first_move`)."""
        ready = self._ready_moves.pop(obj, None)
        hand = self._fetch_hand()
        if hand is not None:
            ready = None  # (planned without the hand)
        try:
            if self._ready_move_holds(ready, self._pick) and ready[1] is not None:
                _, traj, merged, planned_at, _ = ready
                qs = traj.q.copy()
                qs[0] = self.follower.q  # from where the arm is exactly (at most READY_Q_TOL off)
                moved = JointTrajectory(traj.times_ns + (now - planned_at), qs)
                self.follower.follow(moved, now, from_rest=True)
                self._live_plan = False
                self.first_moves_prepared += 1
                return merged
            with self.scene.person_hand(hand):
                move = self._first_move(self._pick, now, dry=False)
            return None if move is None else move[1]
        finally:
            self._withdraw_z = None  # a replaced pick-up's withdrawal is made once

    def _latch_grasp(self, obj: str):
        if self._pick is None and obj in self.grasps:
            self._pick = self.grasps[obj]
        return self._pick

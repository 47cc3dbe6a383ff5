"""The executor's core: subtask sequences, plan following and safety, stepped by time.

``ExecutorCore`` is what ``services/executor`` runs at its control rate; it knows
nothing of Zenoh.  Inputs arrive through ``on_intent`` (task/intent), ``on_plan``
(plan/robot), ``on_grasp`` (grasp/pose), ``on_obstacle`` (env/obstacle) and ``on_hand``
(hands/*); :meth:`ExecutorCore.step` advances the controller to a given time and
:meth:`ExecutorCore.state_message` reports ``robot/state``.  Status events
(``task/status``) and diagnostics (``diag/executor``) collect in :attr:`ExecutorCore.outbox`.
Its figures are :class:`~pickassist.executor_core.config.ExecutorConfig`; the stages a
subtask is carried out in are :mod:`~pickassist.executor_core.stages`.

Sequences (DESIGN section 5, the paper's Tables 3-4):

* before the decision (``ExecutorConfig.hedge_mass``) - an intent sure of a hand-over but
  not of which tool sends the idle arm toward the tools' approach points, weighted by the
  intent's probabilities (:mod:`~pickassist.executor_core.hedge`); the decided pick-up
  goes on from the arm's course at its speed;
* PUO - move above the grasp (``grasp/pose``; the candidate is latched when the
  approach starts) while opening to the grasp width + 2 cm, descend (once open), close,
  lift;
* HO / OC - follow ``plan/robot`` (the EIProMP robot trajectory), blending into each newer
  plan, until the last plan has been followed to its end; if the person was faster than
  the pick-up and the newest plan's time is already past when the subtask starts, its
  path is followed re-timed from now, as fast as the limits allow (catching up);
* FO - open, follow ``plan/robot`` towards the person's hand until the hand has been
  within 5 cm of the TCP for 0.3 s (or the plan ended there), close on the object;
* PD - move above the tool return place, descend;
* preparation (``ExecutorConfig.prepare``, e.g. the cloth for covering) - before any task,
  as soon as grasp/pose shows the object: PUO, lifted only ``prepare_lift``; the task's
  own PUO of a held object is then done at once.  An intent that comes meanwhile starts
  when the preparation is over;
* CO-R - for a hand-over: meet the hand if it rests within 15 cm but not 5 cm (the
  predicted end was off), wait until the hand has been within 5 cm of the held object
  for 0.3 s, release; for covering: until the hand is within 5 cm of its edge of the
  cloth (the TCP shifted by minus the covering offset); for a put-down release at once;
  then retreat (lift, back to home).

Every motion, the executor's own as well as the predictor's, passes
:func:`~pickassist.executor_core.safety.check_plan` before any of it is executed; a
rejected plan is reported on ``diag/executor`` with its reason and nothing moves for it.
While a plan is being followed (before its last waypoint's time) the watchdog requires
fresh plans and hand observations; if either goes stale the arm stops smoothly (mode
``paused``) and resumes with the next accepted plan.  A plan whose only fault is a joint
speed or acceleration over the limits is followed on its path, slowed down by the
smallest factor that passes every check (``slow_scales``).  A plan rejected as unsafe
also stops the plan being followed; one rejected only as stale, or as too fast even
slowed down, is dropped.  A live clearance below ``live_min_clearance`` latches a
protective stop (mode ``stopped``) that only :meth:`ExecutorCore.reset` clears.
"""

from __future__ import annotations

import collections
import contextlib
from dataclasses import dataclass, replace

import numpy as np

from pickassist.bus.arrays import as_array
from pickassist.bus.codec import DecodeError
from pickassist.executor_core.blend_check import BlendCheck, motion_clearance
from pickassist.executor_core.config import DEFAULT_ACCELERATION_SCALE, ExecutorConfig, cell_config
from pickassist.executor_core.follower import JointFollower, JointTrajectory
from pickassist.executor_core.hedge import hedge_target
from pickassist.executor_core.plans import plan_message, segment
from pickassist.executor_core.safety import (SafetyScene, Verdict, Watchdog, check_plan, dynamics_check,
                                             dynamics_stretch, plan_arrays, pose_clearance, sweep_clearance)
from pickassist.executor_core.safety import ProtectiveStop
from pickassist.executor_core.stages import (_ApproachDescend, _Failed, _FollowPlans, _Gripper,
                                             _Holding, _Lift, _Move, _Stage, _WaitHand)
from pickassist.executor_core.tasks import TASK_OBJECT, TASKS
# at load, not in the control loop: importing toppra takes 1.2-1.5 s (it loads matplotlib),
# and a cell run's first move, importing it there, stopped robot/state for 1.7 s
from pickassist.executor_core.tcp_path import TcpPath
from pickassist.executor_core.timing import joint_segment, path_joints, path_tail_joints, straight_leg, time_path
from pickassist.geometry import CELL, Box
from pickassist.robot.arm import HOME_Q, UR5eArm, down_quat
from pickassist.robot.model import ARM_JOINT_NAMES

__all__ = ["DEFAULT_ACCELERATION_SCALE", "ExecutorConfig", "ExecutorCore", "PREPARE_PREFIX", "cell_config"]

PREPARE_PREFIX = "prepare_"
"""Task name of a preparation (``ExecutorConfig.prepare``) on task/status: ``prepare_cloth``."""


_READY_AFTER_NS = 500_000_000
"""First moves are prepared once the executor has been idle and at rest this long: an arm
just come to rest still creeps onto its goal (1.8e-4 rad, settling over 0.2-0.3 s at
home), and each step of that changed where the move would start from."""

_READY_Q_TOL = 1e-3
"""Largest joint difference (rad) from where a prepared first move was planned at which it
is still made, from where the arm is (a TCP offset of under 1 mm, against the plan checks'
2 cm margin).  An arm come to rest after a task creeps on by 1-3e-4 rad over the next
second: at 1e-4 the moves were planned again, 80-100 ms each, as it crept (40 replayed
cell runs: 269 of 456 idle plans; none at 1e-3, and every run's subtask ends, warnings and
least box distance the same)."""


# ------------------------------------------------------------------------------ core
@dataclass(frozen=True)
class _CheckedPlan:
    """A plan that passed its own check and waits for the check of the blend into it."""

    msg: dict
    verdict: Verdict
    traj: JointTrajectory
    live: bool


class ExecutorCore:
    """The robot controller's logic (see the module docstring).

    Parameters
    ----------
    arm : UR5eArm, optional
        The executor's own kinematic UR5e (a new DIRECT client if omitted).
    config : ExecutorConfig
    obstacle : Box, optional
        Initial obstacle box (normally from env/obstacle).
    q0 : array_like, optional
        Start joints (home).
    """

    def __init__(self, arm: UR5eArm | None = None, config: ExecutorConfig | None = None,
                 obstacle: Box | None = None, q0=None, cell=CELL):
        self.cfg = config or ExecutorConfig()
        self.cell = cell
        self.arm = arm or UR5eArm(cell=cell)
        self.scene = SafetyScene(self.arm, obstacle, cell)
        q0 = HOME_Q if q0 is None else np.asarray(q0, float)
        lim = self.arm.limits
        self.follower = JointFollower(q0, lim.velocity, lim.acceleration, self.cfg.follower)
        self.home_pose = self.arm.fk(q0)
        self.arm.set_joints(q0)
        self.watchdog = Watchdog({"plan": self.cfg.plan_timeout_ns, "hand": self.cfg.hand_timeout_ns})
        self.pstop = ProtectiveStop()
        self._goal_of: JointTrajectory | None = None  # the trajectory whose end _goal is
        self._goal = np.zeros(3)
        self.gripper_width = self.arm.model.max_opening
        self.gripper_target = self.gripper_width
        self.held_object: str | None = None
        self.held_orientation: np.ndarray | None = None  # the TCP's when held_object was grasped
        self.task: str | None = None
        self.subtask: str | None = None
        self.subtask_index = 0
        self.paused = False
        self.outbox: list[tuple[str, dict]] = []
        self.last_verdict: Verdict | None = None
        self.grasps: dict[str, dict] = {}
        self.hand: np.ndarray | None = None
        self.hand_stamp: int | None = None
        self._pending_plan: dict | None = None
        self._blend: tuple[BlendCheck, _CheckedPlan] | None = None
        """A newer plan whose blend is being checked, and that check."""
        self._blend_next: _CheckedPlan | None = None
        """The newest plan waiting for that check to end."""
        self._newest_plan_ns: int | None = None  # stamp of the newest plan/robot of any task
        # and its times and TCP points (None where they do not match the times)
        self._newest_plan_path: tuple[np.ndarray, np.ndarray | None] | None = None
        self._pick: dict | None = None
        self.obstacles_rejected = 0
        self._q_history: collections.deque = collections.deque()
        self._hand_history: collections.deque = collections.deque()
        self._live_plan = True
        self._live_plan_until = 0
        self._released_ns = -(1 << 62)
        self._last_decided: str | None = None
        self._stages: list[_Stage] = []
        self._stage_i = 0
        self._internal_seq = 0
        self._tcp = self.home_pose[0].copy()
        self._tcp_o = self.home_pose[1].copy()
        self._now: int | None = None
        self.completed: list[str] = []
        self._prepare_started = False
        self._meeting_from_lift: JointTrajectory | None = None  # see _Lift
        self._interrupted: _Stage | None = None  # an own move stopped for a new box (_recheck_motion)
        self._ready_moves: dict = {}  # object -> (key, trajectory, merged, planned at, from joints)
        self.first_moves_prepared = 0  # pick-ups started on a prepared first move
        self._idle_since: int | None = None  # no task, at rest, since
        self._pickable = sorted({TASK_OBJECT[t] for t, subs in TASKS.items() if subs[0] == "PUO"}
                                - {self.cfg.prepare})
        self._queued_intent: str | None = None
        self._withdraw_z: float | None = None  # a replaced pick-up's approach height (_replace_task)
        self._hedge_ns: int | None = None  # when the arm was last sent toward the objects undecided
        self._hedge_moved = False  # (and whether it went: a refused hedge is not tried again)
        self.scene_measured = obstacle is not None  # an env/obstacle message (or a given box) has come

    # ------------------------------------------------------------------ inputs
    def on_intent(self, msg: dict, now_ns: int) -> None:
        """task/intent: start the decided task when the decision changes to it."""
        decided = msg.get("decided")
        prev, self._last_decided = self._last_decided, decided
        if decided is None:
            self._hedge(msg.get("probabilities") or {}, now_ns)
            return
        if decided == prev:
            return
        if decided not in TASKS:
            self._diag("warning", "unknown_task", f"task/intent decided {decided!r}: not a known task", now_ns)
            return
        if self.task is not None and self.task.startswith(PREPARE_PREFIX):
            self._queued_intent = decided
            self._diag("info", "intent_queued", f"intent {decided} starts when {self.task} is done", now_ns)
            return
        if self.task is not None and self._replaceable(now_ns):
            self._replace_task(decided, now_ns)
            return
        if self.task is not None:
            self._diag("info", "intent_ignored",
                       f"intent changed to {decided} while {self.task} runs; ignored", now_ns)
            return
        if self.pstop.active:
            self._diag("warning", "protective_stop", f"intent {decided} ignored: protective stop latched", now_ns)
            return
        if not self._scene_ready():
            self._queued_intent = decided
            self._diag("warning", "intent_waits_for_obstacle",
                       f"intent {decided} waits: no env/obstacle has come yet (the box is not known)", now_ns)
            return
        self._start_task(decided, now_ns)

    def _hedge(self, probabilities: dict, now: int) -> None:
        """An undecided intent sure of a pick-up but not of which (``hedge_mass``): the
        arm, idle at rest and empty-handed, sets off toward the candidates' approach points
        (:func:`~pickassist.executor_core.hedge.hedge_target`), once per reach."""
        if (self.cfg.hedge_mass is None or self._hedge_ns is not None or self.task is not None
                or self.held_object is not None or self._queued_intent is not None
                or not self.follower.at_rest or self.pstop.active or not self._scene_ready()):
            return
        target = hedge_target(probabilities, self.grasps, self._pickable, self.cfg.hedge_mass,
                              self.cfg.approach_height)
        if target is None:
            return
        self._hedge_ns, self._hedge_moved = now, False
        try:
            self._move_to(target.position, self._tcp_o, now, "hedge")
        except _Failed:
            return  # (reported as plan_rejected; the decision's pick-up starts from here)
        self._hedge_moved = True
        weights = ", ".join(f"{o} {w:.2f}" for o, w in sorted(target.weights.items()))
        self._diag("info", "hedge", f"undecided between pick-ups ({weights}): moving toward them", now)

    def _hedge_expired(self, now: int) -> None:
        """No task started within ``hedge_timeout_ns`` of a hedge: back home if it moved."""
        if (self._hedge_ns is None or self.task is not None or not self.follower.at_rest
                or now - self._hedge_ns < self.cfg.hedge_timeout_ns or self.pstop.active):
            return
        moved, self._hedge_ns = self._hedge_moved, None
        if moved:
            self._diag("info", "hedge_expired", "no task decided after the hedge: going home", now)
            with contextlib.suppress(_Failed):  # (a refused move home is reported as plan_rejected)
                self._move_to(*self.home_pose, now, "home")

    def _replaceable(self, now: int) -> bool:
        """A new intent replaces the running task: the person's hand rests (the motion is
        over: a revision made while it moved may be revised back, as the posteriors flipped
        for two samples mid-reach in cell run OHTH_screw seed 1), and the task has done
        nothing the new one would have to undo: it is in the first stage of its first
        subtask (PUO's approach and descent, before the gripper closes), holds nothing,
        and is not a preparation."""
        return (not self.task.startswith(PREPARE_PREFIX) and self.subtask_index == 0
                and self._stage_i == 0 and self.held_object is None and self.hand_resting(now))

    def _replace_task(self, decided: str, now: int) -> None:
        """A revised intent while the running task is :meth:`_replaceable` (the predictor
        saw the hand stop short of the decided task's end, at the end of another): the arm
        stops smoothly and the new task starts from rest, its first move rising straight
        up to the old grasp's approach height first if the fingers had come down to it."""
        old = self.task
        self._diag("info", "intent_replaced", f"intent changed to {decided} while {old} had grasped "
                                              f"nothing: stopping it and starting {decided}", now)
        self._status("aborted", now, event="replaced", detail=f"the intent changed to {decided}")
        if self._pick is not None:
            self._withdraw_z = float(self._pick["pose"]["position"][2]) + self.cfg.approach_height
        self.follower.stop()
        self._end_task()
        self._queued_intent = decided

    def on_plan(self, msg: dict, now_ns: int) -> Verdict | None:
        """plan/robot: follow it if a plan-following subtask of its task is running."""
        stamp = int(msg.get("stamp_ns", 0))
        if self._newest_plan_ns is None or stamp > self._newest_plan_ns:
            self._newest_plan_ns = stamp
            try:
                t = np.asarray(as_array(msg["times_ns"]), dtype=np.int64).reshape(-1)
                p = np.asarray(as_array(msg["positions"]), dtype=float).reshape(-1, 3)
                self._newest_plan_path = (t, p if len(p) == t.size else None) if t.size else None
            except (KeyError, DecodeError, ValueError, TypeError):
                self._newest_plan_path = None  # a bad plan is refused when it is checked
        stage = self._stage()
        if stage is not None and stage.needs_plans and self._plan_fits(msg):
            if getattr(stage, "meeting", False):
                self._pending_plan = msg  # on the move to the resting hand: it finishes first
                return None
            return self._try_plan(msg, now_ns)
        self._pending_plan = msg
        return None

    def _plan_fits(self, msg: dict) -> bool:
        """A plan is for the running task, and for the running subtask if it names one."""
        sub = msg.get("subtask")
        return msg.get("task") == self.task and (sub is None or sub == self.subtask)

    def on_grasp(self, msg: dict, now_ns: int) -> None:
        """grasp/pose: keep the best-scored candidate per object."""
        for obj in msg.get("objects", []):
            cands = obj.get("candidates") or []
            if cands:
                best = max(cands, key=lambda c: c["score"])
                self.grasps[obj["object"]] = best

    def on_obstacle(self, msg: dict, now_ns: int) -> None:
        """env/obstacle: the box for the clearance checks (:meth:`_take_obstacle`); the first
        message, detected or not, also starts an intent that waited for it."""
        self._take_obstacle(msg, now_ns)
        self.scene_measured = True
        if self.task is None and self._queued_intent is not None and not self.pstop.active \
                and self.follower.at_rest:  # (a task just replaced starts once the arm is at rest)
            self._start_queued(now_ns)

    def _scene_ready(self) -> bool:
        """A task may start: the scene has been measured, or the configuration does not wait."""
        return self.scene_measured or not self.cfg.wait_for_obstacle

    def _take_obstacle(self, msg: dict, now_ns: int) -> None:
        """env/obstacle: update the box the clearance checks use.

        A box the arm's links lie inside (at the current joints, or at those when its
        camera frame was taken) that still holds the previous box's centre, or that comes with a
        confidence below ``min_obstacle_confidence``, is the arm measured as part of the
        box; it is not taken (``obstacle_self_overlap`` on diag/executor).
        """
        if not msg.get("detected", False):
            return
        box = Box(np.asarray(msg["center"], float), np.asarray(msg["size"], float),
                  float(msg.get("yaw", 0.0)))
        old = self.scene.obstacle
        if (old is None or np.max(np.abs(old.center - box.center)) > 0.005
                or np.max(np.abs(old.size - box.size)) > 0.005 or abs(old.yaw - box.yaw) > 0.01):
            self.scene.set_obstacle(box)
            # Self-filter: the arm's own links inside the measured box - now, or when the
            # camera frame it came from was taken - and either the box still holds the
            # previous box's centre (the previous box with the camera's points of the arm
            # merged in) or the obstacle service itself gives it a low confidence: the arm
            # measured as an obstacle.  Keep the previous box.
            # A confident box somewhere else and on the arm is an obstacle that came at the
            # arm: it is taken (and the live check stops the arm).
            d, link = np.inf, None
            q_then = self._joints_at(int(msg.get("stamp_ns", now_ns)))
            for q in ([self.follower.q] if q_then is None else [self.follower.q, q_then]):
                c = self.scene.clearances(q, self.cfg.safety, max_distance=0.05)
                dq, lq = c.get("obstacle", (np.inf, None))
                if dq < d:
                    d, link = dq, lq
            self.arm.set_joints(self.follower.q)
            grown = old is not None and float(box.distance(old.center)[0]) == 0.0
            unsure = float(msg.get("confidence", 1.0)) < self.cfg.min_obstacle_confidence
            # The object in the gripper, or just handed to the person at the tool, stands
            # next to the box: a box that grew towards the tool by it (hand-overs at the
            # box's corner: 0.14 -> 0.21-0.22 m wide, the fingers "9 mm from the obstacle",
            # protective stop) is that object, not the box.
            tcp = self._tcp[None]
            at_tool = (old is not None and grown
                       and (self.held_object is not None or now_ns - self._released_ns < 3_000_000_000)
                       and float(box.distance(tcp)[0]) < self.cfg.meet_distance
                       and float(old.distance(tcp)[0]) - float(box.distance(tcp)[0]) > 0.01)
            shrunk = (old is not None and self.task is not None
                      and float(old.distance(box.center[None])[0]) == 0.0
                      and float(np.prod(box.size)) < self.cfg.obstacle_shrink_ratio * float(np.prod(old.size)))
            seq, size = msg.get("seq"), np.round(box.size, 3).tolist()
            if shrunk:
                share = float(np.prod(box.size)) / float(np.prod(old.size))
                self._keep_obstacle(old, "obstacle_shrank", now_ns,
                                    f"env/obstacle seq {seq} (size {size}) lies inside the box in use (size "
                                    f"{np.round(old.size, 3).tolist()}) with {share * 100:.0f} % of its volume "
                                    f"during {self.task}: part of it hidden; kept the box in use")
            elif at_tool:
                self._keep_obstacle(old, "obstacle_grew_at_tool", now_ns,
                                    f"env/obstacle seq {seq} (size {size}) grew towards the tool by the object "
                                    f"it holds or just handed over; kept the previous box")
            elif d < 0.0 and old is not None and (grown or unsure):
                self._keep_obstacle(old, "obstacle_self_overlap", now_ns,
                                    f"env/obstacle seq {seq} (center {np.round(box.center, 3).tolist()}, size "
                                    f"{size}) confidence {float(msg.get('confidence', 1.0)):.2f}, contains the "
                                    f"robot's {link} ({d * 1000:.0f} mm): measured with the arm; kept the "
                                    f"previous box", every=20)
            if old is not None and self.scene.obstacle is box:
                self._recheck_motion(seq, now_ns)

    def _recheck_motion(self, seq, now: int) -> None:
        """The box in use has changed while the arm moves: what it does was checked against
        the old box.  The motion it makes from here on
        (:func:`~pickassist.executor_core.blend_check.motion_clearance`, as the blend check
        simulates it) is checked against the new box at the blend's margin; if it is not
        clear the arm stops smoothly.  Following plans (or meeting a hand in HO/OC), it
        waits for a plan checked against the new box; plans waiting for their blend check
        were checked against the old box: dropped (the next plan comes within ~0.1 s).  On
        one of the executor's own moves (pick-up, put-down, retreat, CO-R's meeting move),
        the stage makes its move again from where the arm came to rest, checked against
        the new box (``_Stage.resume``), and fails if that is refused.

        A covering run (OCWC seed 6, series 10 of issue 6): a box measured 3 cm longer
        towards the robot (the cloth hanging from the gripper at its edge, confidence 0.37)
        came while the arm followed a plan along that edge, checked against the box before;
        270 ms later the live check found a finger pad 10 mm from the new box and latched a
        protective stop, which ended the task.
        """
        stage = self._stage()
        if (stage is None or self.paused or self.follower.traj is None or self.follower.stopping
                or self.follower.at_rest or self.pstop.active):
            return  # (an arm at rest goes nowhere: the live check watches it once it moves)
        follows_plans = isinstance(stage, _FollowPlans)
        if follows_plans:
            self._blend = self._blend_next = None
        bad = motion_clearance(self.follower, self.scene, self.cfg.safety, self.cfg.blend_min_clearance,
                               self.cfg.blend_sim_step_ns, self.cfg.blend_settle_ns)
        self.arm.set_joints(self.follower.q)
        if bad is None:
            return
        self.follower.stop()
        near = (f"would come {bad.details['distance_mm']} mm from the {bad.details['against']} "
                f"({bad.details['link']}) with the new box")
        if follows_plans:
            self.paused = True
            self._diag("warning", "stopped_for_obstacle",
                       f"env/obstacle seq {seq}: the motion being followed {near}: stopping smoothly until "
                       f"a plan clear of it comes", now)
        else:
            self._interrupted = stage
            self._diag("warning", "stopped_for_obstacle",
                       f"env/obstacle seq {seq}: the {stage.label} move {near}: stopping smoothly, then "
                       f"moving on from there on a move checked against it", now)

    def _keep_obstacle(self, old: Box, code: str, now_ns: int, why: str, every: int = 1) -> None:
        """Go back to the box in use; report it (the first time and then every ``every``)."""
        self.scene.set_obstacle(old)
        self.obstacles_rejected += 1
        if self.obstacles_rejected == 1 or self.obstacles_rejected % every == 0:
            self._diag("warning", code, f"{why} ({self.obstacles_rejected} so far)", now_ns)

    def _joints_at(self, stamp_ns: int) -> np.ndarray | None:
        """The arm's joints at ``stamp_ns`` from the last 2 s of control steps (None if older)."""
        hist = self._q_history
        if not hist or stamp_ns < hist[0][0]:
            return None
        k = int(np.searchsorted([h[0] for h in hist], stamp_ns, side="right")) - 1
        return hist[max(k, 0)][1]

    def on_hand(self, msg: dict, now_ns: int) -> None:
        """hands/<side>: the newest detected hand position.

        A sample under ``hand_min_confidence`` (the glove partly hidden, by the gripper at
        a hand-over) says the hand is still there, not where: it keeps the hand fresh at
        the last confident position."""
        if not msg.get("detected", False):
            return
        stamp = int(msg["stamp_ns"])
        if self.hand_stamp is not None and stamp < self.hand_stamp:
            return
        if float(msg.get("confidence", 1.0)) >= self.cfg.hand_min_confidence or self.hand is None:
            self.hand = np.asarray(msg["position"], float)
        self.hand_stamp = stamp
        self._hand_history.append((stamp, self.hand))
        while len(self._hand_history) > 2 and stamp - self._hand_history[1][0] > 2 * self.cfg.release_hold_ns:
            self._hand_history.popleft()
        self.watchdog.feed("hand", stamp)

    def reset(self, now_ns: int) -> bool:
        """Operator reset of a latched protective stop (only with the arm at rest)."""
        ok = self.pstop.reset(self.follower.at_rest)
        if ok:
            self.follower.hold()
            self._diag("info", "protective_stop_reset", "protective stop reset by operator", now_ns)
        return ok

    def protective_stop(self, reason: str, now_ns: int) -> None:
        """Latch a protective stop (also called by the live checks)."""
        if self.pstop.trigger(reason, now_ns):
            self.follower.stop()
            self._diag("error", "protective_stop", f"protective stop: {reason}", now_ns)
            if self.task is not None:
                self._status("aborted", now_ns, event="protective_stop", detail=reason)
                self._end_task()
            self._queued_intent = None

    # ------------------------------------------------------------------ queries
    @property
    def tcp_position(self) -> np.ndarray:
        return self._tcp.copy()

    @property
    def mode(self) -> str:
        if self.pstop.active:
            return "stopped"
        if self.paused:
            return "paused"
        if self.task is not None or not self.follower.at_rest:
            return "following"
        return "idle"

    def at_plan_goal(self, now_ns: int) -> bool:
        """The person's hand rests and the TCP is within ``goal_tolerance`` of the followed
        trajectory's last point."""
        return self.hand_resting(now_ns) and self.goal_distance() < self.cfg.goal_tolerance

    def goal_distance(self) -> float:
        """Distance (m) of the TCP from the followed trajectory's last point (inf: none)."""
        traj = self.follower.traj
        if traj is None:
            return np.inf
        if self._goal_of is not traj:
            self._goal = self.arm.fk(traj.q[-1])[0]
            self.arm.set_joints(self.follower.q)  # fk moved the model arm: back to the real one
            self._goal_of = traj
        return float(np.linalg.norm(self._tcp - self._goal))

    def goal_reached_ns(self, traj: JointTrajectory) -> int:
        """When ``traj``'s reference comes within ``goal_tolerance`` of its last point (the
        TCP at its waypoints), for good: where :meth:`at_plan_goal` would end it."""
        tcp = np.array([self.arm.fk(q)[0] for q in traj.q])
        self.arm.set_joints(self.follower.q)  # fk moved the model arm: back to the real one
        far = np.flatnonzero(np.linalg.norm(tcp - tcp[-1], axis=1) >= self.cfg.goal_tolerance)
        k = int(far[-1]) + 1 if far.size else 0
        return int(traj.times_ns[min(k, len(traj.times_ns) - 1)])

    def plans_stopped(self, now_ns: int) -> bool:
        """Plans came, and the newest is older than ``plans_gone_ns``: the predictor's
        motion is over (unknown before the first plan: False)."""
        return self._newest_plan_ns is not None and now_ns - self._newest_plan_ns > self.cfg.plans_gone_ns

    def person_done(self, now_ns: int) -> bool:
        """The hand rests and no plan is going on: the newest plan has ended (the
        predictor's own prediction of the motion is over), or the plans have stopped, or
        what is left of the newest plan moves the TCP less than ``done_plan_left``."""
        ended = self._newest_plan_path is not None and now_ns > self._newest_plan_path[0][-1]
        return ((ended or self.plans_stopped(now_ns) or self.plan_left(now_ns) < self.cfg.done_plan_left)
                and self.hand_resting(now_ns))

    def plan_left(self, now_ns: int) -> float:
        """How far (m) the newest plan's TCP goes from where it is at ``now_ns``: the
        largest distance to its later waypoints (0 once it has ended, inf with no plan)."""
        if self._newest_plan_path is None:
            return np.inf
        t, p = self._newest_plan_path
        if now_ns >= t[-1]:
            return 0.0
        if p is None:
            return np.inf
        k = int(np.searchsorted(t, now_ns, side="right"))
        here = np.array([np.interp(now_ns, t, p[:, j]) for j in range(3)])
        return float(np.max(np.linalg.norm(p[k:] - here, axis=1)))

    def hand_resting(self, now_ns: int) -> bool:
        """The hand has been observed for ``release_hold_ns`` and moved under ``meet_rest``."""
        hist = self._hand_history
        if self.fresh_hand(now_ns) is None or not hist:
            return False
        since = int(now_ns) - self.cfg.release_hold_ns
        if hist[0][0] > since:
            return False
        pts = np.array([p for t, p in hist if t >= since] + [hist[-1][1]])
        return float(np.max(np.linalg.norm(pts - hist[-1][1], axis=1))) < self.cfg.meet_rest

    def fresh_hand(self, now_ns: int) -> np.ndarray | None:
        if self.hand is None or now_ns - self.hand_stamp > self.cfg.hand_timeout_ns:
            return None
        return self.hand

    def state_message(self, now_ns: int) -> dict:
        """A ``robot/state`` message (without ``seq``; the publisher numbers it)."""
        return {
            "schema_version": 1,
            "stamp_ns": int(now_ns),
            "joints": {"names": list(ARM_JOINT_NAMES),
                       "positions": [float(v) for v in self.follower.q],
                       "velocities": [float(v) for v in self.follower.qd]},
            "ee_pose": {"position": [float(v) for v in self._tcp],
                        "orientation": [float(v) for v in self._tcp_o]},
            "gripper": {"width": float(self.gripper_width),
                        "closed": bool(self.held_object is not None)},
            "held_object": self.held_object,
            "task": self.task,
            "subtask": self.subtask,
            "mode": self.mode,
        }

    def drain(self) -> list[tuple[str, dict]]:
        """Take the queued (msg_type, message) outputs: task_status and diagnostic."""
        out, self.outbox = self.outbox, []
        return out

    # --------------------------------------------------------------------- step
    def step(self, now_ns: int) -> None:
        """Advance the controller to ``now_ns``, in steps of at most ``max_step_ns``.

        A late call (the process was not scheduled, or a plan check held its thread) is
        made up in sub-steps, each with its own live clearance check: the arm's own
        controller runs on regardless of the planning process, as a robot controller
        does, instead of moving the whole gap in one integration step.
        """
        now = int(now_ns)
        prev = self._prev_now
        if prev is not None and now - prev > self.cfg.max_step_ns:
            gap = now - prev
            if gap > self.cfg.late_report_ns:
                self.late_steps += 1
                if self.late_steps == 1 or self.late_steps % 100 == 0:
                    self._diag("warning", "control_late",
                               f"control step {gap / 1e6:.0f} ms after the last ({self.late_steps} so far): "
                               "made up in sub-steps", now)
            n = -(-gap // self.cfg.max_step_ns)
            for k in range(1, n):
                self._step_once(prev + (gap * k) // n)
        self._step_once(now)
        if self._blend is not None:  # this step's share of checking a newer plan
            self._blend[0].advance(now)
            self.arm.set_joints(self.follower.q)

    late_steps: int = 0

    def _step_once(self, now: int) -> None:
        self._now = now
        dt = 0.0 if self._prev_now is None else (now - self._prev_now) * 1e-9
        self._prev_now = now
        if self.pstop.active:
            self.follower.step(now)
            self.pstop.update(self.follower.at_rest)
            self._kinematics()
            return
        if self._blend is not None and now >= self._blend[0].adopt_ns:
            self._take_blended(now)
        obj = self.cfg.prepare
        if (obj is not None and not self._prepare_started and self.task is None
                and self.held_object is None and obj in self.grasps
                and self._scene_ready()):
            self._prepare_started = True
            self._start_task(PREPARE_PREFIX + obj, now)
        if (self.task is None and self._queued_intent is not None and self.follower.at_rest
                and self._scene_ready() and not self.pstop.active):
            self._start_queued(now)  # an intent that replaced a task (_replace_task)
        self._hedge_expired(now)
        stage = self._stage()
        if self._interrupted is not None and self._interrupted is not stage:
            self._interrupted = None  # (the subtask ended meanwhile)
        if stage is not None:
            try:
                if self._interrupted is stage:
                    # stopping for a new box: the stage's move goes on, checked against it,
                    # once the arm is at rest (until then the stage would take the stop
                    # for its arrival)
                    if self.follower.at_rest:
                        self._interrupted = None
                        stage.resume(self, now)
                elif stage.update(self, now):
                    self._advance(now)
            except _Failed as exc:
                self._fail(str(exc), now)
        if stage is None and self.follower.at_rest and self._scene_ready():
            self._idle_since = now if self._idle_since is None else self._idle_since
            if now - self._idle_since >= _READY_AFTER_NS:
                self._prepare_first_moves(now)
        else:
            self._idle_since = None
        # watchdog: stale plans or hands while a plan is being followed
        stage = self._stage()
        if (stage is not None and stage.needs_plans and not self.paused
                and self.follower.traj is not None and now < self.follower.traj.end_ns):
            # only while the reference still runs: converging onto the last point of an ended
            # plan is that plan's own motion, not a stale one
            # a re-timed (caught-up) plan is the executor's own: no newer plan is coming for it
            # and a slowed plan outlasts the person's predicted motion: past its own end no
            # newer plan is coming either (a covering run: stopped mid-cloth 0.5 s after the
            # person's motion ended)
            live = self._live_plan and now < self._live_plan_until
            stale = self.watchdog.stale(now, ("plan", "hand") if live else ("hand",))
            if stale == ["plan"] and isinstance(stage, _FollowPlans) and stage.meet_on_course(self, now):
                stale = []  # the motion is over, and the arm goes on to the resting hand
            if stale:
                self.paused = True
                self.follower.stop()
                self._diag("warning", "watchdog", f"stale input during motion: {', '.join(stale)}; "
                           "stopping smoothly", now)
        self.follower.step(now)
        # gripper moves towards its target at a fixed rate
        d = self.gripper_target - self.gripper_width
        self.gripper_width += float(np.clip(d, -self.cfg.gripper_speed * dt, self.cfg.gripper_speed * dt))
        self._kinematics()
        self._q_history.append((now, self.follower.q.copy()))
        while self._q_history and now - self._q_history[0][0] > 2_000_000_000:
            self._q_history.popleft()
        if not self.follower.at_rest:
            c = self.scene.clearances(self.follower.q, self.cfg.safety, max_distance=0.05)
            for what, (dist, link) in c.items():
                if dist < self.cfg.live_min_clearance:
                    self.protective_stop(f"{link} {dist * 1000:.0f} mm from the {what}", now)
                    break

    _prev_now: int | None = None

    # ---------------------------------------------------------------- internals
    def _kinematics(self) -> None:
        p, o = self.arm.fk(self.follower.q)
        self._tcp, self._tcp_o = p, o

    def _stage(self) -> _Stage | None:
        if self.task is None or self._stage_i >= len(self._stages):
            return None
        return self._stages[self._stage_i]

    def _start_task(self, task: str, now: int) -> None:
        self.task = task
        self._hedge_ns = None  # the hedge, if any, has served: the next reach may hedge again
        self.subtask_index = 0
        self._begin_subtask(now)

    @staticmethod
    def _sequence(task: str) -> tuple[str, ...]:
        """The subtasks of a task; a preparation is one PUO."""
        return ("PUO",) if task.startswith(PREPARE_PREFIX) else TASKS[task]

    def _begin_subtask(self, now: int) -> None:
        self.subtask = self._sequence(self.task)[self.subtask_index]
        self._stages = self._stages_for(self.task, self.subtask)
        self._stage_i = 0
        self._status("running", now, event="started")
        self._stages[0].start(self, now)

    def _advance(self, now: int) -> None:
        self._stage_i += 1
        if self._stage_i < len(self._stages):
            self._status("running", now, event=self._stages[self._stage_i].label)
            self._stages[self._stage_i].start(self, now)
            return
        self._status("done", now, event="done")
        self.subtask_index += 1
        if self.subtask_index < len(self._sequence(self.task)):
            self._begin_subtask(now)
        else:
            if not self.task.startswith(PREPARE_PREFIX):
                self.completed.append(self.task)
            self._end_task()
            self._start_queued(now)

    def _start_queued(self, now: int) -> None:
        """An intent that came while a preparation ran, or before the scene was measured,
        starts once that is over."""
        task, self._queued_intent = self._queued_intent, None
        if task is not None and self.task is None and not self.pstop.active:
            self._start_task(task, now)

    def _end_task(self) -> None:
        self.task, self.subtask, self._stages, self._stage_i = None, None, [], 0
        self._meeting_from_lift = None
        self.paused = False
        self._pending_plan = None

    def _fail(self, reason: str, now: int) -> None:
        self._diag("error", "subtask_failed", f"{self.task}/{self.subtask}: {reason}", now)
        self._status("failed", now, event="failed", detail=reason)
        self.follower.stop()
        self._end_task()
        self._start_queued(now)

    def _status(self, state: str, now: int, event: str | None = None, detail: str | None = None) -> None:
        n = max(1, len(self._stages))
        progress = 1.0 if state == "done" else min(1.0, self._stage_i / n)
        msg = {"schema_version": 1, "stamp_ns": int(now), "task": self.task, "subtask": self.subtask,
               "subtask_index": int(self.subtask_index), "progress": float(progress), "state": state,
               "event": event}
        if detail:
            msg["detail"] = detail[:2000]
        self.outbox.append(("task_status", msg))

    def _event(self, event: str, detail: str, now: int) -> None:
        self._status("running", now, event=event, detail=detail)

    def _diag(self, level: str, code: str, message: str, now: int) -> None:
        self.outbox.append(("diagnostic", {"schema_version": 1, "stamp_ns": int(now), "service": "executor",
                                           "level": level, "code": code, "message": message[:4000]}))

    def _try_plan(self, msg: dict, now: int) -> Verdict:
        """Check a plan; on success follow it (blending), else report and keep still."""
        self.watchdog.feed("plan", int(msg.get("stamp_ns", 0)))
        msg = self._at_held_orientation(msg)
        v = check_plan(msg, self.follower.q, self.scene, now, self.cfg.safety, from_ns=now)
        self.last_verdict = v
        stage = self._stage()
        live = True
        if (not v.ok and v.reason == "stale" and isinstance(stage, _FollowPlans) and stage.accepted == 0
                and now - int(msg["stamp_ns"]) <= self.cfg.catch_up_max_age_ns
                and self.fresh_hand(now) is not None):
            caught = self._catch_up(msg, now)
            if caught is not None:
                v, live = caught, False
        if not v.ok and v.reason in ("velocity", "acceleration") and isinstance(stage, _FollowPlans):
            slowed = self._slowed(msg, now, v)
            if slowed is not None:
                v = slowed
        if not v.ok:
            self._diag("warning", "plan_rejected", f"seq {msg.get('seq')}: {v.describe()}", now)
            if (v.reason not in ("stale", "velocity", "acceleration") and self.follower.traj is not None
                    and not self.paused):
                # nothing moves for a rejected plan: a plan found unsafe also stops the one being
                # followed (smoothly).  A stale one is only outdated, and one too fast for the
                # joint limits even slowed down says nothing about the plan being followed:
                # the last accepted plan, checked when it came, goes on and the watchdog
                # watches its freshness.
                self.follower.stop()
                self.paused = True
            return v
        traj = JointTrajectory(v.times_ns, v.joints, v.gripper)
        blending = not (self.paused or self.follower.traj is None
                        or (isinstance(stage, _FollowPlans) and stage.accepted == 0))
        if blending:
            # taken a few control steps from now, once the motion into it is checked; while
            # another plan's check runs, it waits for it (replaced by any newer plan that
            # comes meanwhile): replacing the plan being checked, plans that come as often
            # as the check takes were never taken
            plan = _CheckedPlan(msg, v, traj, live)
            if self._blend is None:
                self._blend = (self._blend_check(traj, now), plan)
            else:
                self._blend_next = plan
            return v
        # starting to follow (not blending between plans): reach the plan's start on a
        # checked joint path first, so the arm never cuts an unchecked corner to it
        connected, why = self._connected(traj, now)
        if connected is None:
            v = Verdict(False, "clearance", why, v.times_ns, v.joints, v.gripper)
            self.last_verdict = v
            self._diag("warning", "plan_rejected", f"seq {msg.get('seq')}: {v.describe()}", now)
            return v
        self._blend = self._blend_next = None  # (checks made for the motion before this one)
        # (a new trajectory only when the move from the arm at rest was put before the plan)
        self._take_plan(msg, connected, live, now, from_rest=connected is not traj)
        return v

    def _at_held_orientation(self, msg: dict) -> dict:
        """``msg`` with every point at the held object's grasp orientation
        (``hold_grasp_orientation``), or as it is: nothing held, or no positions to count
        (a malformed plan, refused by its check)."""
        if not self.cfg.hold_grasp_orientation or self.held_object is None or self.held_orientation is None:
            return msg
        try:
            n = np.asarray(as_array(msg["positions"]), dtype=float).reshape(-1, 3).shape[0]
        except (KeyError, DecodeError, ValueError, TypeError):
            return msg
        return dict(msg, orientations=[[float(v) for v in self.held_orientation]] * n)

    def _take_plan(self, msg: dict, traj: JointTrajectory, live: bool, now: int,
                   from_rest: bool = False) -> None:
        """Follow ``traj`` (``msg``'s checked joint trajectory) from ``now``.

        ``from_rest``: it starts with the move from the arm to the plan's start, from rest
        (:meth:`_connected`), and is followed from its start without a blend, like the
        executor's own moves, when the arm and its reference rest there
        (:meth:`JointFollower.follow`).  Blended in from the held reference, the arm left
        its rest by 0.01 rad 120-150 ms after a covering's or a fetch's first plan came, and
        90 ms unblended (20 replayed cell runs; the moves' 20 ms delay and the acceleration
        from rest are the 90 ms).
        """
        self._pending_plan = None
        self._live_plan = live
        self._live_plan_until = int(plan_arrays(msg)[0][-1])  # the plan's own end, before any slowing
        self.follower.follow(traj, now, from_rest=from_rest)
        self.paused = False
        stage = self._stage()
        if isinstance(stage, _FollowPlans):
            stage.accepted += 1

    def _blend_check(self, traj: JointTrajectory, now: int) -> BlendCheck:
        """The check of the motion into ``traj`` if it is taken ``blend_check_ns`` from
        now (whole control steps after the follower's last one)."""
        step = self.cfg.control_step_ns
        last = self.follower.last_t_ns if self.follower.last_t_ns is not None else now
        adopt = last + step * max(1, -(-(now - last + self.cfg.blend_check_ns) // step))
        return BlendCheck(self.follower, traj, adopt, self.scene, self.cfg.safety, self.cfg.blend_min_clearance,
                          step, self.cfg.blend_sim_step_ns, self.cfg.blend_settle_ns)

    def _take_blended(self, now: int) -> None:
        """The plan whose blend check is due (:attr:`_blend`): taken, or refused (its
        blend is not clear) or dropped (the arm is not where the check assumed)."""
        check, plan = self._blend
        self._blend = None
        if not self._wants_plan(plan.msg):
            self._blend_next = None
            return
        self._settle_blended(check, plan, now)
        if self._blend is None and self._blend_next is not None:
            plan, self._blend_next = self._blend_next, None
            if self._wants_plan(plan.msg):
                self._blend = (self._blend_check(plan.traj, now), plan)

    def _wants_plan(self, msg: dict) -> bool:
        """A plan whose blend was checked is still for the subtask running, which follows plans."""
        stage = self._stage()
        return (stage is not None and stage.needs_plans and not getattr(stage, "meeting", False)
                and self._plan_fits(msg))

    def _settle_blended(self, check: BlendCheck, plan: _CheckedPlan, now: int) -> None:
        """Take the plan ``check`` is for, or report why not."""
        msg, v = plan.msg, plan.verdict
        check.advance(check.adopt_ns)  # (what a late control step left of the work)
        if self.follower.last_t_ns is not None and self.follower.last_t_ns < check.adopt_ns:
            self.follower.step(check.adopt_ns)
        if check.verdict is not None:
            # the checked plan is fine, the way into it is not: keep following the plan
            # being followed (checked the same way when it came)
            bad = check.verdict
            v = Verdict(False, bad.reason, dict(bad.details, segment="blend into this plan"),
                        v.times_ns, v.joints, v.gripper)
        else:
            why = check.holds(self.follower, self.cfg.blend_drift_tol)
            if why is None:
                self._take_plan(msg, plan.traj, plan.live, check.adopt_ns)
                return
            v = Verdict(False, "outdated", {"why": why}, v.times_ns, v.joints, v.gripper)
        self.last_verdict = v
        self._diag("warning", "plan_rejected", f"seq {msg.get('seq')}: {v.describe()}", now)

    def _meet_at(self, target: np.ndarray, now: int, dry: bool = False,
                 course: tuple[np.ndarray, float] | None = None) -> JointTrajectory | None:
        """A checked move to ``target``, straight or over the top (``meet_lift``): started
        (or only returned, ``dry``), None if none passes.  ``course``: the arm is moving
        (:meth:`_course`), and each route goes on from its course at its speed."""
        lead, speed = ((), 0.0) if course is None else ((course[0],), course[1])
        a = self._tcp if course is None else course[0]  # where the route leaves for the target
        z = max(a[2], target[2]) + self.cfg.meet_lift
        routes = [(), (np.array([a[0], a[1], z]),)]
        box = self.scene.obstacle
        if box is not None:  # up, across above the box, down: the cloth's edge laid beyond it
            z = max(z, box.top_z + self.cfg.meet_lift + 0.05)
            routes.append((np.array([a[0], a[1], z]), np.array([target[0], target[1], z])))
        for via in routes:
            try:
                return self._move_to(target, self._tcp_o, now, "meet_hand", via=[*lead, *via], dry=dry,
                                     start_speed=speed)
            except _Failed:
                continue  # each rejection is on diag/executor
        return None

    def _meet(self, hand: np.ndarray, now: int, dry: bool = False, rise: float = 0.0,
              course: tuple[np.ndarray, float] | None = None) -> JointTrajectory | None:
        """Start a checked move that brings the tool to a resting hand (or only return it,
        ``dry``); None if none passes.

        Tried in turn: ``meet_gap`` short of the hand on the line from the tool; then
        ``meet_side`` from the hand on its side away from the obstacle box, diagonally
        away and up, and straight above it.
        A hand resting beside the box (hand-overs of the screw box: 5-6 cm from its corner)
        is reached only from there: the direct approach brings the gripper's fingers within
        the 2 cm margin (17.9 mm in a cell run).  Any point within ``release_distance`` of
        the hand serves CO-R's release rule.  ``rise``: the move first lifts the tool this
        far straight up (PUO's lift going on to the hand, :class:`_Lift`).  ``course``: the
        arm is moving (:meth:`_course`), and each route goes on from its course at its speed
        (with ``rise``: the course is the lift's, on up to its top).
        """
        cfg = self.cfg
        up = np.array([0.0, 0.0, 1.0])
        on_course = course is not None and rise <= 0.0
        # where the move leaves the vertical, or the arm's course
        top = np.asarray(course[0], float) if on_course else self._tcp + rise * up
        lead, speed = ((), 0.0) if course is None else ((np.asarray(course[0], float),), course[1])
        d = hand - top
        dist = float(np.linalg.norm(d))
        targets = [hand - cfg.meet_gap * d / max(dist, 1e-9)]
        box = self.scene.obstacle
        if box is not None:
            lo, hi = box.center - box.size / 2.0, box.center + box.size / 2.0
            away = hand - np.clip(hand, lo, hi)
            if np.linalg.norm(away) > 1e-6:
                away = away / np.linalg.norm(away)
                targets.append(hand + cfg.meet_side * away)
                diagonal = away + up
                targets.append(hand + cfg.meet_side * diagonal / np.linalg.norm(diagonal))
        targets.append(hand + cfg.meet_side * up)
        # straight there, else over the top: the straight line from the object's place to a
        # hand beside the box passes low over the box's corner (fingers 17-20 mm from it)
        base_z = top[2] if on_course else self._tcp[2]
        over = np.array([top[0], top[1], max(top[2], max(base_z, hand[2]) + cfg.meet_lift)])
        lifted = [((top,) if rise > 0.0 else ()), (over,)]
        for k, via in enumerate(lifted):
            for target in targets:
                try:
                    traj = self._move_to(target, self._tcp_o, now, "meet_hand", via=[*lead, *via], dry=dry,
                                         start_speed=speed)
                    if k == 1 and not dry:
                        self._event("meet_over", f"meeting the hand over the top, "
                                                 f"{cfg.meet_lift * 100:.0f} cm above", now)
                    return traj
                except _Failed:
                    continue  # each rejection is on diag/executor
        return None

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

    def _slowed(self, msg: dict, now: int, first: Verdict) -> Verdict | None:
        """A plan too fast for the joint limits, followed on its path a little slower.

        Time scaling of a trajectory (Hollerbach 1984, "Dynamic scaling of manipulator
        trajectories"): with the times stretched about now,  t'_i = now + c (t_i - now),
        joint speeds scale by 1/c and accelerations by 1/c^2 on the same path.  The first
        factor c of ``slow_scales`` whose plan passes every check (all of them, as for any
        plan) is followed; the arm then lags the person a little, and the next plan,
        checked and slowed the same way, takes over.  None if none passes.
        """
        from pickassist.executor_core.safety import dynamics_check, sweep_clearance

        if first.joints is None or first.times_ns is None:
            return None
        # the path, and with it its joint solution and swept clearance, is the same at every
        # time scale: solved once (check_plan's verdict carries it), only checks 8-9 re-run
        t, qs = first.times_ns, first.joints
        lim = self.arm.limits
        for c in self.cfg.slow_scales:
            times = now + np.round(c * (t - now).astype(float)).astype(np.int64)
            bad = dynamics_check(times, qs, lim, self.cfg.safety)
            if bad is None:
                swept = sweep_clearance(self.scene, qs, self.cfg.safety)
                self.arm.set_joints(self.follower.q)
                if swept is not None:
                    return swept  # slow enough, but not acceptable for another reason: say which
                self._diag("info", "plan_slowed",
                           f"seq {msg.get('seq')}: {first.reason} {first.details.get('value')} over "
                           f"{first.details.get('limit')} on {first.details.get('joint')}: "
                           f"followed {c:g} times slower", now)
                return Verdict(True, "ok", {"waypoints": len(times), "slowed": c},
                               times_ns=times, joints=qs, gripper=first.gripper)
        return None

    def _catch_up(self, msg: dict, now: int) -> Verdict | None:
        """Follow an outdated plan's path from now, as fast as the limits allow.

        The waypoints keep their relative spacing in time, scaled by the first factor c of
        ``catch_up_scales`` for which the re-timed plan  t'_i = now + dt0 + c (t_i - t_0)
        passes every check (it is stamped now: the freshness check then holds by
        construction, all the others are run as for any plan).
        """
        from pickassist.executor_core.safety import plan_arrays

        t, p, o, g = plan_arrays(msg)
        rel = (t - t[0]).astype(float)
        for c in self.cfg.catch_up_scales:
            times = now + 20_000_000 + np.round(c * rel).astype(np.int64)
            self._internal_seq += 1
            m = plan_message(times, p, o, stamp_ns=now, seq=self._internal_seq, task=self.task,
                             subtask=self.subtask, gripper=g)
            v = check_plan(m, self.follower.q, self.scene, now, self.cfg.safety, validate_schema=False)
            if v.ok:
                self._diag("info", "plan_caught_up",
                           f"seq {msg.get('seq')} ended {(now - int(t[-1])) / 1e6:.0f} ms ago: "
                           f"following its path from now, time scale {c:g}", now)
                return v
            if v.reason not in ("velocity", "acceleration"):
                return v
        return None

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
        above = pos + np.array([0.0, 0.0, self.cfg.approach_height])
        # out of a replaced pick-up's descent straight up first (_replace_task)
        up = [] if self._withdraw_z is None or self._tcp[2] >= self._withdraw_z - 1e-3 \
            else [np.array([self._tcp[0], self._tcp[1], self._withdraw_z])]
        merged = self.gripper_width >= self._pick_width(grasp) - 1e-4 and self.cfg.corner_radius > 0.0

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
        the box."""
        box = self.scene.obstacle
        p = grasp["pose"]
        return (tuple(p["position"]), tuple(p["orientation"]), grasp["width"], self.gripper_width,
                None if box is None else (box.center.tobytes(), box.size.tobytes()))

    def _ready_move_holds(self, ready, grasp: dict) -> bool:
        """A prepared first move (:meth:`_prepare_first_moves`) is still the one to make:
        same grasp, gripper and box, and the arm within ``_READY_Q_TOL`` of where it was
        planned from (an arm "at rest" still creeps while it settles: keyed on its exact
        joints, the move was planned again at every control step)."""
        return (ready is not None and ready[0] == self._first_move_key(grasp)
                and float(np.max(np.abs(ready[4] - self.follower.q))) <= _READY_Q_TOL)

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
        try:
            if self._ready_move_holds(ready, self._pick) and ready[1] is not None:
                _, traj, merged, planned_at, _ = ready
                qs = traj.q.copy()
                qs[0] = self.follower.q  # from where the arm is exactly (at most _READY_Q_TOL off)
                moved = JointTrajectory(traj.times_ns + (now - planned_at), qs)
                self.follower.follow(moved, now, from_rest=True)
                self._live_plan = False
                self.first_moves_prepared += 1
                return merged
            move = self._first_move(self._pick, now, dry=False)
            return None if move is None else move[1]
        finally:
            self._withdraw_z = None  # a replaced pick-up's withdrawal is made once

    def _latch_grasp(self, obj: str):
        if self._pick is None and obj in self.grasps:
            self._pick = self.grasps[obj]
        return self._pick

    def _stages_for(self, task: str, subtask: str) -> list[_Stage]:
        cfg = self.cfg
        prepare = task.startswith(PREPARE_PREFIX)
        obj = task[len(PREPARE_PREFIX):] if prepare else TASK_OBJECT[task]
        up = np.array([0.0, 0.0, 1.0])

        def above_grasp(core, h=cfg.approach_height):
            core._latch_grasp(obj)
            g = core._grasp(obj)
            return None if g is None else (g[0] + h * up, g[1])

        def lift(core, h=cfg.lift_height, back=0.0):
            return core._tcp + h * up + np.array([-back, 0.0, 0.0]), core._tcp_o

        def home(core):
            return core.home_pose

        if subtask == "PUO" and self.held_object == obj:
            return [_Holding()]
        if subtask == "PUO":
            self._pick = None
            # the gripper opens while the arm approaches; the descent waits for it
            def open_for_pick(core):
                core.gripper_target = core._pick_width(core._pick)

            return [
                _ApproachDescend(obj, above_grasp, lambda c: above_grasp(c, 0.0), cfg.grasp_timeout_ns,
                                 open_for_pick),
                _Gripper("close", lambda c: c._pick["width"] - cfg.grasp_squeeze, attach=obj),
                _Lift(cfg.prepare_lift if prepare else cfg.lift_height,
                      on_to_hand=not prepare and "HO" in TASKS[task]),
            ]
        if subtask == "HO":
            return [_FollowPlans("follow", meet_resting_hand=True)]
        if subtask == "OC":
            return [_FollowPlans("follow", meet_resting_hand=True, partner_offset=cfg.covering_offset)]
        if subtask == "FO":
            return [
                _Gripper("open", lambda c: c.arm.model.max_opening),
                # meets the resting hand too: plans that stop before the arm is at the hand
                # (cell run OHTR_screwdriver seed 1) would otherwise leave FO waiting for good
                _FollowPlans("follow", finish_on_hand=True, meet_resting_hand=True),
                _Gripper("close", lambda c: cfg.fetch_close_width, attach=obj),
            ]
        if subtask == "PD":
            place = self.cell.on_table(self.cell.tool_return_xy, cfg.put_down_height)
            return [
                _Move("carry", lambda c: (place + cfg.approach_height * up, down_quat()), settle=False),
                _Move("place", lambda c: (place, down_quat())),
            ]
        if subtask == "CO-R":
            release = [_Gripper("release", lambda c: c.arm.model.max_opening, release=True),
                       _Move("retreat", lambda c: lift(c, cfg.lift_height, cfg.retreat_back), leaving=True,
                             settle=False),
                       _Move("home", home)]
            if task.startswith("OHTH"):
                return [_WaitHand("wait_hand", lambda c: c._tcp, meet=True)] + release
            if task == "OCWC":
                off = np.asarray(cfg.covering_offset, float)
                return [_WaitHand("wait_hand", lambda c: c._tcp - off)] + release
            return release
        raise KeyError(f"no stages for {task}/{subtask}")

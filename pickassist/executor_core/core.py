"""The executor's core: subtask sequences, plan following and safety, stepped by time.

``ExecutorCore`` is what ``services/executor`` runs at its control rate; it knows
nothing of Zenoh.  Inputs arrive through ``on_intent`` (task/intent), ``on_plan``
(plan/robot), ``on_grasp`` (grasp/pose), ``on_obstacle`` (env/obstacle) and ``on_hand``
(hands/*); :meth:`ExecutorCore.step` advances the controller to a given time and
:meth:`ExecutorCore.state_message` reports ``robot/state``.  Status events
(``task/status``) and diagnostics (``diag/executor``) collect in :attr:`ExecutorCore.outbox`.
Its figures are :class:`~pickassist.executor_core.config.ExecutorConfig`; the stages a
subtask is carried out in are :mod:`~pickassist.executor_core.stages`; its own moves (the
pick-up's, meeting the hand, the move onto a plan's start) are
:mod:`~pickassist.executor_core.own_moves`.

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
:func:`~pickassist.executor_core.safety.check_plan` before any of it is executed, with the
fingers at the gripper's opening and the held object, as ``grasp/pose`` saw it, in the
checks (:meth:`ExecutorCore._grasped`); a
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
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pickassist.bus.arrays import as_array
from pickassist.bus.codec import DecodeError
from pickassist.executor_core.blend_check import BlendCheck, motion_clearance
from pickassist.executor_core.config import DEFAULT_ACCELERATION_SCALE, ExecutorConfig, cell_config
from pickassist.executor_core.follower import JointFollower, JointTrajectory
from pickassist.executor_core.hedge import hedge_target
from pickassist.executor_core.own_moves import OwnMoves
from pickassist.executor_core.plans import plan_message
from pickassist.executor_core.safety import (HeldObject, ProtectiveStop, SafetyScene, Verdict, Watchdog, check_plan,
                                             plan_arrays)
from pickassist.executor_core.stages import (_ApproachDescend, _Failed, _FollowPlans, _Gripper, _JointMove,
                                             _Holding, _Lift, _Move, _Stage, _WaitHand)
from pickassist.executor_core.tasks import LAID_ON_OBSTACLE, TASK_OBJECT, TASKS
from pickassist.geometry import CELL, Box
from pickassist.robot.arm import HOME_Q, UR5eArm, down_quat, nearer_twin
from pickassist.robot.model import ARM_JOINT_NAMES

__all__ = ["DEFAULT_ACCELERATION_SCALE", "ExecutorConfig", "ExecutorCore", "PREPARE_PREFIX", "cell_config"]

PREPARE_PREFIX = "prepare_"
"""Task name of a preparation (``ExecutorConfig.prepare``) on task/status: ``prepare_cloth``."""


_READY_AFTER_NS = 500_000_000
"""First moves are prepared once the executor has been idle and at rest this long: an arm
just come to rest still creeps onto its goal (1.8e-4 rad, settling over 0.2-0.3 s at
home), and each step of that changed where the move would start from."""

# ------------------------------------------------------------------------------ core
@dataclass(frozen=True)
class _CheckedPlan:
    """A plan that passed its own check and waits for the check of the blend into it."""

    msg: dict
    verdict: Verdict
    traj: JointTrajectory
    live: bool


def _smoothstep(t: np.ndarray, t0: int, span: int) -> np.ndarray:
    """``w(t) = s^2 (3 - 2 s)``, ``s = clip((t - t0) / span, 0, 1)``: a ramp from 0 to 1 with
    no step in its rate at either end."""
    s = np.clip((np.asarray(t, np.int64) - int(t0)) / float(span), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


class ExecutorCore(OwnMoves):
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
        self.home_q = np.array(q0, float)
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
        self.extents: dict[str, Box] = {}  # per object, the box it was last seen to fill (grasp/pose)
        self.extent_stamps: dict[str, int] = {}  # ... and the stamp of the frame it was seen in
        self.hand: np.ndarray | None = None
        self.hand_stamp: int | None = None
        self._pending_plan: dict | None = None
        self._offset_from_ns: int | None = None  # HO's or FO's start (_presented)
        self._fetch_seen: dict[str, tuple[dict, np.ndarray, int]] = {}
        """Per object, the newest grasp of it in the person's hand kept clear of the hand:
        (the candidate, its offset from the hand then, when the first such grasp came)
        (:meth:`_see_fetch_grasp`)."""
        self._blend: tuple[BlendCheck, _CheckedPlan] | None = None
        """A newer plan whose blend is being checked, and that check."""
        self._blend_next: _CheckedPlan | None = None
        """The newest plan waiting for that check to end."""
        self._plan_at_rest: dict | None = None
        """The newest plan that came while the arm was stopping (paused): tried once it is at
        rest (:meth:`_try_plan`)."""
        self._newest_plan_ns: int | None = None  # stamp of the newest plan/robot of any task
        self._newest_plan_task: str | None = None  # ... and the task it was for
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
            self._newest_plan_ns, self._newest_plan_task = stamp, msg.get("task")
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
        """grasp/pose: keep the best-scored candidate per object, and the object's extent
        (what a held object is checked as, :meth:`_grasped`)."""
        for obj in msg.get("objects", []):
            cands = obj.get("candidates") or []
            best = max(cands, key=lambda c: c["score"]) if cands else None
            if best is not None:
                self.grasps[obj["object"]] = best
            self._see_fetch_grasp(msg, obj, best, now_ns)
            ext = obj.get("extent")
            if ext is not None:
                self.extents[obj["object"]] = Box(np.asarray(ext["center"], float), np.asarray(ext["size"], float),
                                                  float(ext["yaw"]))
                self.extent_stamps[obj["object"]] = int(msg["stamp_ns"])

    def _see_fetch_grasp(self, msg: dict, entry: dict, best: dict | None, now: int) -> None:
        """Keep ``best`` (None: the entry had no candidate) as the grasp a fetch takes the
        entry's object by (:meth:`_fetch_grasp`) if the grasp service kept it clear of the
        person's hand (the entry's ``clear_of_hand``: a fetch's, or the object held by the
        person, seen so before the fetch is decided) and it lies within
        ``fetch_grasp_reach`` of the hand at the frame's stamp: held as its offset from
        the hand then, as the tool moves with the hand.  An entry not kept clear of the
        hand (the object seen where the person does not hold it) forgets the object's."""
        obj = entry["object"]
        if entry.get("clear_of_hand") is False:
            self._fetch_seen.pop(obj, None)
            return
        then = self._hand_at(int(msg["stamp_ns"]))
        if best is None or not entry.get("clear_of_hand") or then is None:
            return
        offset = np.asarray(best["pose"]["position"], float) - then
        if float(np.linalg.norm(offset)) <= self.cfg.fetch_grasp_reach:
            turned = nearer_twin(best["pose"]["orientation"], self._tcp_o)
            best = dict(best, pose=dict(best["pose"], orientation=turned))
            prior = self._fetch_seen.get(obj)
            self._fetch_seen[obj] = (best, offset, int(now) if prior is None else prior[2])

    def _hand_at(self, stamp: int) -> np.ndarray | None:
        """The hand at ``stamp``, interpolated between the samples kept either side of it
        (the last one before it if none is after; None if none is before)."""
        hist = self._hand_history
        if not hist or hist[0][0] > stamp:
            return None
        t = np.array([s for s, _ in hist], dtype=np.int64)
        p = np.array([q for _, q in hist], dtype=float)
        k = int(np.searchsorted(t, stamp, side="right"))
        if k >= len(t) or t[k] == t[k - 1]:
            return p[k - 1].copy()
        w = (stamp - t[k - 1]) / float(t[k] - t[k - 1])
        return (1.0 - w) * p[k - 1] + w * p[k]

    def _seen_fetch(self) -> tuple[dict, np.ndarray, int] | None:
        """This fetch's seen grasp of its tool (:attr:`_fetch_seen`) as (the candidate, its
        offset from the hand, from when FO's plans take it in: when the first came, or
        FO's start if that is later); None when not in FO before the tool is held, or none
        seen."""
        if self.subtask != "FO" or self.held_object is not None:
            return None
        seen = self._fetch_seen.get(TASK_OBJECT.get(self.task))
        if seen is None:
            return None
        best, offset, first = seen
        return best, offset, max(first, self._offset_from_ns or first)

    def _fetch_grasp(self, obj: str, now: int) -> dict | None:
        """FO's grasp of ``obj`` in the person's hand, latched once the person is done
        (:meth:`person_done`: the hand rests, holding the tool out, and the plans are over;
        a hand at rest before the reach began is not that): the newest one seen for this
        task (:meth:`_see_fetch_grasp`), moved with the hand since it was seen.  None before."""
        if self._pick is not None:
            return self._pick
        seen = self._seen_fetch()
        if seen is None or TASK_OBJECT.get(self.task) != obj or self.hand is None or not self.person_done(now):
            return None
        g, offset, _ = seen
        pos = self.hand + offset
        self._pick = dict(g, pose=dict(g["pose"], position=[float(v) for v in pos]))
        self._event("fetch_grasp", f"taking {obj} from the hand by its {g.get('part', 'grasp')} part, "
                                   f"{np.linalg.norm(offset[:2]) * 100:.1f} cm from the palm", now)
        return self._pick

    def _grasped(self, obj: str, now: int) -> None:
        """The gripper has closed on ``obj``: it is held, and from now on checked with the
        arm (against the obstacle box) as the box it was last seen to fill, fixed to the
        TCP where it is now (:class:`~pickassist.executor_core.safety.HeldObject`).  An
        object never seen, or seen away from the gripper (its box more than
        ``held_extent_tolerance`` from the TCP), is held unchecked, and said so; one the
        task lays on the box (:data:`~pickassist.executor_core.tasks.LAID_ON_OBSTACLE`) is
        not checked against it."""
        self.held_object = obj
        self.held_orientation = self._tcp_o.copy()
        self._event("grasped", f"holding {obj}", now)
        if obj in LAID_ON_OBSTACLE:
            self.scene.hold(None)
            self._diag("info", "held_laid_on_box", f"holding {obj}: laid on the box by the task, "
                                                   f"not checked against it", now)
            return
        ext, how = self._extent_now(obj, now)
        gap = None if ext is None else float(ext.distance(self._tcp[None])[0])
        if gap is None or gap > self.cfg.held_extent_tolerance:
            self.scene.hold(None)
            why = how if gap is None else f"its last extent ({how}) {gap * 100:.0f} cm from the TCP"
            self._diag("warning", "held_object_unchecked",
                       f"holding {obj}: {why}; the checks model the arm and fingers only", now)
            return
        if how != "seen":
            self._diag("info", "held_extent_moved", f"holding {obj}: its last extent {how}", now)
        self.scene.hold(HeldObject.seen(obj, ext, self._tcp, self._tcp_o))

    def _let_go(self, now: int) -> None:
        """The gripper has opened on the held object."""
        self._event("released", f"released {self.held_object}", now)
        self.held_object = None
        self._released_ns = now
        self.scene.hold(None)

    HAND_HISTORY_NS = 3_000_000_000
    """How long the hand samples are kept: :meth:`hand_resting`'s window
    (``release_hold_ns``) and the hand's move since a held tool was last seen in it
    (:meth:`_extent_now`: a fetched tool's extent was 0.5-1.15 s old at the close)."""

    def _extent_now(self, obj: str, now: int) -> tuple[Box | None, str]:
        """``obj``'s last extent, and where it came from: a tool last seen in the
        person's hand, farther than ``held_extent_tolerance`` from the TCP now, is moved
        with the hand since (by the hand samples' difference; a turn of the hand is not
        seen).  In a live series the fetched tool's extent was 2-12 cm from the TCP at the
        close, 0.5-1.15 s old: seen before the hand carried it to the gripper."""
        ext = self.extents.get(obj)
        if ext is None:
            return None, "never seen"
        if float(ext.distance(self._tcp[None])[0]) <= self.cfg.held_extent_tolerance:
            return ext, "seen"
        stamp = self.extent_stamps.get(obj)
        then = None if stamp is None else self._hand_at(stamp)
        if then is None or self.hand is None:
            return ext, "seen"
        if float(np.linalg.norm(np.asarray(ext.center) - then)) > self.cfg.release_distance + 0.5 * float(
                np.linalg.norm(ext.size)):
            return ext, "seen"  # it was not in the hand then
        return Box(np.asarray(ext.center) + (self.hand - then), ext.size, ext.yaw), "moved with the hand"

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
        old, old_version = self.scene.obstacle, self.scene.version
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
                self._keep_obstacle(old, old_version, "obstacle_shrank", now_ns,
                                    f"env/obstacle seq {seq} (size {size}) lies inside the box in use (size "
                                    f"{np.round(old.size, 3).tolist()}) with {share * 100:.0f} % of its volume "
                                    f"during {self.task}: part of it hidden; kept the box in use")
            elif at_tool:
                self._keep_obstacle(old, old_version, "obstacle_grew_at_tool", now_ns,
                                    f"env/obstacle seq {seq} (size {size}) grew towards the tool by the object "
                                    f"it holds or just handed over; kept the previous box")
            elif d < 0.0 and old is not None and (grown or unsure):
                self._keep_obstacle(old, old_version, "obstacle_self_overlap", now_ns,
                                    f"env/obstacle seq {seq} (center {np.round(box.center, 3).tolist()}, size "
                                    f"{size}) confidence {float(msg.get('confidence', 1.0)):.2f}, contains the "
                                    f"robot's {link} ({d * 1000:.0f} mm): measured with the arm; kept the "
                                    f"previous box", every=20)
            if self.scene.obstacle is box:  # (taken: checked against no box before, or another)
                self._recheck_motion(seq, now_ns)

    def _recheck_motion(self, seq, now: int) -> None:
        """The box in use has changed: what the arm does was checked against the old box.
        Plans waiting for their blend check were checked against the old box: dropped,
        whatever the arm does (the next plan comes within ~0.1 s).  The motion the arm makes
        from here on (:func:`~pickassist.executor_core.blend_check.motion_clearance`, as the
        blend check simulates it) is checked against the new box at the blend's margin,
        whenever the arm moves or its reference still will (:meth:`JointFollower.moves_after`:
        an own move just started, its reference 20 ms ahead, or a plan that holds still and
        then moves, with the arm at rest now), with a task or not (the hedge and the move
        home after it); if it is not clear the arm stops smoothly.  Following plans (or
        meeting a hand in HO/OC), it waits for a plan checked against the new box.  On one
        of the executor's own moves (pick-up, put-down, retreat, CO-R's meeting move), the
        stage makes its move again from where the arm came to rest, checked against the new
        box (``_Stage.resume``), and fails if that is refused.  With no task it stays where
        it came to rest (stopped on a hedge, it goes home at the hedge's timeout, on a move
        checked against the new box).

        A covering run (OCWC seed 6, series 10 of issue 6): a box measured 3 cm longer
        towards the robot (the cloth hanging from the gripper at its edge, confidence 0.37)
        came while the arm followed a plan along that edge, checked against the box before;
        270 ms later the live check found a finger pad 10 mm from the new box and latched a
        protective stop, which ended the task.  With an arm at rest (under 0.01 rad/s) not
        re-checked, an own move that had just started drove 33.5 mm into a box that came in
        its first steps, and a blend check made against the old box let a plan be taken
        into the new one; with no task not re-checked, a hedge ended 30 mm inside a box that
        came on its way.
        """
        self._blend = self._blend_next = None
        follower = self.follower
        if (self.paused or follower.traj is None or follower.stopping or self.pstop.active
                or not follower.moves_after(follower.last_t_ns or now)):
            return  # (an arm its reference keeps at rest goes nowhere)
        bad = motion_clearance(follower, self.scene, self.cfg.safety, self.cfg.blend_min_clearance,
                               self.cfg.blend_sim_step_ns, self.cfg.blend_settle_ns)
        self.arm.set_joints(follower.q)
        if bad is None:
            return
        follower.stop()
        near = (f"would come {bad.details['distance_mm']} mm from the {bad.details['against']} "
                f"({bad.details['link']}) with the new box")
        stage = self._stage()
        if stage is None:
            self._diag("warning", "stopped_for_obstacle",
                       f"env/obstacle seq {seq}: the arm's move with no task (the hedge, or home after "
                       f"it) {near}: stopping smoothly", now)
        elif isinstance(stage, _FollowPlans):
            self.paused = True
            self._diag("warning", "stopped_for_obstacle",
                       f"env/obstacle seq {seq}: the motion being followed {near}: stopping smoothly until "
                       f"a plan clear of it comes", now)
        else:
            self._interrupted = stage
            self._diag("warning", "stopped_for_obstacle",
                       f"env/obstacle seq {seq}: the {stage.label} move {near}: stopping smoothly, then "
                       f"moving on from there on a move checked against it", now)

    def _keep_obstacle(self, old: Box, version: int, code: str, now_ns: int, why: str, every: int = 1) -> None:
        """Go back to the box in use, the scene its checks saw (``version``); report it (the
        first time and then every ``every``)."""
        self.scene.set_obstacle(old, version)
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
        while len(self._hand_history) > 2 and stamp - self._hand_history[1][0] > self.HAND_HISTORY_NS:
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

    def _newest_plan_ours(self) -> bool:
        """The newest plan is for the running task: what is left of another task's (a
        fetch's, ended, when a hand-over starts on the same core) says nothing of this
        person's motion (a scripted hand-over right after a fetch took its pick-up's lift
        on to a hand resting 91 cm away before its own plans came)."""
        return self._newest_plan_ns is not None and self.task is not None and self._newest_plan_task == self.task

    def plans_stopped(self, now_ns: int) -> bool:
        """Plans for the running task came, and the newest plan is theirs and older than
        ``plans_gone_ns``: the predictor's motion is over (unknown before the first: False)."""
        return self._newest_plan_ours() and now_ns - self._newest_plan_ns > self.cfg.plans_gone_ns

    def person_done(self, now_ns: int) -> bool:
        """The hand rests and no plan is going on: the newest plan, the running task's, has
        ended (the predictor's own prediction of the motion is over), or the plans have
        stopped, or what is left of it moves the TCP less than ``done_plan_left``."""
        ended = self._newest_plan_path is not None and self._newest_plan_ours() and \
            now_ns > self._newest_plan_path[0][-1]
        return ((ended or self.plans_stopped(now_ns) or self.plan_left(now_ns) < self.cfg.done_plan_left)
                and self.hand_resting(now_ns))

    def plan_left(self, now_ns: int) -> float:
        """How far (m) the newest plan's TCP goes from where it is at ``now_ns``: the
        largest distance to its later waypoints (0 once it has ended, inf with no plan or
        another task's)."""
        if self._newest_plan_path is None or not self._newest_plan_ours():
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

    def presentation(self) -> np.ndarray:
        """What a hand-over adds to the person's hand for where the held object goes
        (``handover_offset``: over the open palm, the fingers clear of it): while a task
        that hands over (HO) holds its object; zero otherwise (a fetch takes its tool from
        the hand, a covering has its own offset)."""
        if self.held_object is None or self.task is None or "HO" not in TASKS.get(self.task, ()):
            return np.zeros(3)
        return np.asarray(self.cfg.handover_offset, float)

    def release_distance(self) -> float:
        """CO-R's release rule: how near (m) the hand must be to the partner point
        (``release_distance``; a hand-over presenting its object, ``present_release_distance``)."""
        return self.cfg.present_release_distance if self.presentation().any() else self.cfg.release_distance

    def hand_offset(self) -> np.ndarray:
        """What the TCP adds to the person's hand where it goes to meet it: a hand-over's
        :meth:`presentation`; in a fetch (FO, the tool not yet held) ``fetch_approach_height``
        above the grasp of the tool in the hand (:meth:`_see_fetch_grasp`: its offset from
        the hand), or above the palm before one is seen, from where FO takes the tool
        (:meth:`_fetch_grasp`).  The predictor's plans end at the hand, as the demonstrations
        did: a fetch that followed them closed the pads on the palm (28-40 mm into the glove)."""
        if self.subtask == "FO" and self.held_object is None:
            seen = self._seen_fetch()
            at = np.zeros(3) if seen is None else seen[1]  # (its offset)
            return at + np.array([0.0, 0.0, self.cfg.fetch_approach_height])
        return self.presentation()

    def meeting_point(self, hand) -> np.ndarray:
        """Where the TCP meets ``hand``: the hand plus :meth:`hand_offset`."""
        return np.asarray(hand, float) + self.hand_offset()

    def _presented(self, msg: dict) -> dict:
        """``msg`` (HO's or FO's plan) with its points shifted by :meth:`hand_offset`,
        taken in from the subtask's start ``t_0`` over ``T = handover_offset_ramp_ns``:

            p_i' = p_i + w(t_i) offset,   w(t) = s^2 (3 - 2 s),  s = clip((t - t_0) / T, 0, 1)

        The predictor's plans end at the hand, as the demonstrations did.  As it is: not
        HO or FO, nothing to shift, or a malformed plan (its check refuses it)."""
        parts = self._plan_offsets()
        if self.subtask not in ("HO", "FO") or not parts:
            return msg
        try:
            t = np.asarray(as_array(msg["times_ns"]), dtype=np.int64).reshape(-1)
            p = np.asarray(as_array(msg["positions"]), dtype=float).reshape(-1, 3)
        except (KeyError, DecodeError, ValueError, TypeError):
            return msg
        if len(t) != len(p):
            return msg
        shift = sum(_smoothstep(t, t0, span)[:, None] * off[None, :] for off, t0, span in parts)
        out = dict(msg, positions=(p + shift).tolist())
        seen = self._seen_fetch()
        if seen is not None:
            turned = self._fetch_turned(msg, seen[0]["pose"]["orientation"],
                                        _smoothstep(t, seen[2], self.cfg.fetch_turn_ramp_ns))
            if turned is not None:
                out["orientations"] = turned
        return out

    def _plan_offsets(self) -> list[tuple[np.ndarray, int, int]]:
        """What :meth:`_presented` adds to a plan, as (offset, from, over) ramps: HO's
        presentation from HO's start; FO's ``fetch_approach_height`` from FO's start, and
        the seen grasp's offset from the hand (:meth:`_see_fetch_grasp`) from when the first
        came, over ``fetch_offset_ramp_ns`` (11-12 cm sideways: taken in at once, the plans
        jumped).  Together :meth:`hand_offset`."""
        if self._offset_from_ns is None:
            return []
        if self.subtask == "FO" and self.held_object is None:
            parts = [(np.array([0.0, 0.0, self.cfg.fetch_approach_height]), self._offset_from_ns,
                      self.cfg.handover_offset_ramp_ns)]
            seen = self._seen_fetch()
            if seen is not None:
                parts.append((seen[1], seen[2], self.cfg.fetch_offset_ramp_ns))
            return parts
        off = self.presentation()
        return [(off, self._offset_from_ns, self.cfg.handover_offset_ramp_ns)] if off.any() else []

    @staticmethod
    def _fetch_turned(msg: dict, grasp_orientation, w: np.ndarray) -> list | None:
        """FO's plan orientations turned toward the seen grasp's (``o_i' = slerp(o_i,
        q_grasp, w_i)``), so the wrist turns on the way to the hand (turned only at the
        take, the 90-degree turn over 5 mm of path took 1.6 s of a cell run); None with no
        orientations to turn."""
        try:
            o = np.asarray(as_array(msg["orientations"]), dtype=float).reshape(-1, 4)
        except (KeyError, DecodeError, ValueError, TypeError):
            return None
        if len(o) != len(w) or not np.all(np.isfinite(o)) or np.any(np.linalg.norm(o, axis=1) < 1e-9):
            return None
        rel = (Rotation.from_quat(o).inv() * Rotation.from_quat(grasp_orientation)).as_rotvec()
        return (Rotation.from_quat(o) * Rotation.from_rotvec(w[:, None] * rel)).as_quat().tolist()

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
        self.step_ns = now  # the call's own stamp, also during its catch-up sub-steps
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
    step_ns: int | None = None
    """The stamp :meth:`step` was last called with (work spread one share per control step,
    like :class:`~pickassist.executor_core.stages._Lift`'s routes, counts its sub-steps as
    one)."""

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
        if self._plan_at_rest is not None and (self.follower.at_rest or not self.paused):
            msg, self._plan_at_rest = self._plan_at_rest, None
            if self.paused and self._wants_plan(msg):
                self._try_plan(msg, now)  # (checked now, from rest: refused if stale by now)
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
        self._fingers_for_checks()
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

    FINGER_STEP = 0.005
    """The checks' fingers move in steps of this (m): each opening is a key of the
    clearances remembered (:class:`~pickassist.executor_core.safety.ClearanceMemory`)."""

    def _fingers_for_checks(self) -> None:
        """The checks' fingers at the narrower of the gripper's opening and its target,
        rounded down to :attr:`FINGER_STEP`: closed fingers reach lowest (13.5 mm below
        open ones), and a plan checked while the gripper closes runs with it closed."""
        w = min(self.gripper_width, self.gripper_target)
        w = float(np.floor(w / self.FINGER_STEP + 1e-6) * self.FINGER_STEP)
        if abs(self.arm.gripper_width - w) > 1e-9:
            self.arm.set_gripper(w)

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
        if self.subtask in ("HO", "FO"):
            self._offset_from_ns = int(now)  # (the plans' hand offset ramps in from here)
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
        self._fetch_seen.clear()
        self.paused = False
        self._pending_plan = self._plan_at_rest = None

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

    def _try_plan(self, msg: dict, now: int) -> Verdict | None:
        """Check a plan; on success follow it (blending), else report and keep still.

        None: the arm is stopping (paused: the watchdog, a refused plan, a new box) and the
        plan waits until it is at rest, to be checked and started from there (the newest
        such plan, in the first control step at rest).  Started from the moving arm, the
        move onto it (:meth:`_connected`, a joint path from rest) was not what the arm
        did: it ran on, then came back, up to 42 mm from the path checked, and not blended
        either (no blend check: nothing was being followed).
        """
        self.watchdog.feed("plan", int(msg.get("stamp_ns", 0)))
        if self.paused and not self.follower.at_rest:
            self._plan_at_rest = msg
            return None
        msg = self._presented(self._at_held_orientation(msg))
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

        def open_for_pick(core):
            core.gripper_target = core._pick_width(core._pick)

        if subtask == "PUO" and self.held_object == obj:
            return [_Holding()]
        if subtask == "PUO":
            self._pick = None
            # the gripper opens while the arm approaches; the descent waits for it
            return [
                _ApproachDescend(obj, above_grasp, lambda c: above_grasp(c, 0.0), cfg.grasp_timeout_ns,
                                 open_for_pick),
                _Gripper("close", lambda c: c._pick["width"] - cfg.grasp_squeeze, attach=obj, clear_of_hand=True),
                _Lift(cfg.prepare_lift if prepare else cfg.lift_height,
                      on_to_hand=not prepare and "HO" in TASKS[task]),
            ]
        if subtask == "HO":
            return [_FollowPlans("follow", meet_resting_hand=True)]
        if subtask == "OC":
            return [_FollowPlans("follow", meet_resting_hand=True, partner_offset=cfg.covering_offset)]
        if subtask == "FO":
            self._pick = None

            def above_fetch(core, h=cfg.fetch_approach_height):
                g = core._pick
                return None if g is None else (np.asarray(g["pose"]["position"], float) + h * up,
                                               np.asarray(g["pose"]["orientation"], float))

            return [
                _Gripper("open", lambda c: c.arm.model.max_opening),
                # the plans, shifted to above the tool's grasp (hand_offset), until the person
                # is done with the tool's grasp known; they may stop before the arm is there
                # (cell run OHTR_screwdriver seed 1): a resting hand is met there too
                _FollowPlans("follow", meet_resting_hand=True, until=lambda c, t: c._fetch_grasp(obj, t) is not None),
                # then from above the grasp down onto it, as a pick-up from the table
                _ApproachDescend(obj, above_fetch, lambda c: above_fetch(c, 0.0), cfg.grasp_timeout_ns,
                                 open_for_pick),
                _Gripper("close", lambda c: c._pick["width"] - cfg.grasp_squeeze, attach=obj),
            ]
        if subtask == "PD":
            place = self.cell.on_table(self.cell.tool_return_xy, cfg.put_down_height)
            return [
                # from the hand, which may rest beside the box (a fetched tool 17-19 mm from
                # it): a move away, and over the box if the straight one is not clear
                # the tool along its stands, the gripper turned half if that is nearer and
                # clear (a fetch's grasp closes across a handle held out along y, a quarter
                # turn from either: _clear_turn)
                _Move("carry", lambda c: (place + cfg.approach_height * up,
                                          c._clear_turn(place + cfg.approach_height * up, down_quat())),
                      settle=False, leaving=True, rises=cfg.connect_lifts),
                _Move("place", lambda c: (place, c._tcp_o)),
            ]
        if subtask == "CO-R":
            release = [_Gripper("release", lambda c: c.arm.model.max_opening, release=True),
                       _Move("retreat", lambda c: lift(c, cfg.lift_height, cfg.retreat_back), leaving=True,
                             settle=False, rises=cfg.connect_lifts),
                       # home in joint space, to the home joints themselves: a fetch leaves the
                       # wrist a quarter or half turned, and the straight TCP move back brought a
                       # finger 8.6 mm from the forearm; turned to the nearer twin instead, the
                       # wrist stayed at pi, and the next pick-up's approach went into the table
                       _JointMove("home", lambda c: c.home_q)]
            if task.startswith("OHTH"):
                # the hand under the presented object (presentation)
                return [_WaitHand("wait_hand", lambda c: c._tcp - c.presentation(), meet=True)] + release
            if task == "OCWC":
                off = np.asarray(cfg.covering_offset, float)
                return [_WaitHand("wait_hand", lambda c: c._tcp - off)] + release
            return release
        raise KeyError(f"no stages for {task}/{subtask}")

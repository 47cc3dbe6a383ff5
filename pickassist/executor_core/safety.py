"""Safety checks the executor runs before any motion, and its stop logic (issue 4, item 4).

:func:`check_plan` rejects a plan unless every one of these holds, in this order:

1. ``nan``     - no NaN or infinite value in positions, orientations, gripper (checked
   first, so a NaN is named as such);
2. ``schema``  - the message follows ``schemas/robot_plan.json`` (the bus validator);
3. ``malformed`` - consistent lengths, strictly increasing times, unit quaternions;
4. ``stale``   - the plan's ``stamp_ns`` is at most ``max_plan_age_ns`` old (and not from
   the future beyond ``max_clock_skew_ns``), and the plan does not end in the past;
5. ``workspace`` - every waypoint's TCP lies inside the workspace box;
6. ``unreachable`` - inverse kinematics reaches every waypoint within 5 mm
   (and within ``rot_tol`` of its orientation);
7. ``joint_limit`` - every joint solution inside the URDF's position limits;
8. ``velocity`` - finite-difference joint speeds  |q_{i+1} - q_i| / (t_{i+1} - t_i)
   at most the URDF's limit (UR: 3.14 rad/s) on each joint;
9. ``acceleration`` - second differences
   a_i = 2 (v_{i+1/2} - v_{i-1/2}) / (t_{i+1} - t_{i-1}) within the acceleration limits;
10. ``clearance`` - the swept path, the joint-space interpolation the follower executes,
    sampled so that no joint moves more than ``sweep_joint_step`` and the TCP no more than
    ``sweep_tcp_step`` between samples, keeps every robot link at least ``min_clearance``
    (2 cm) from the obstacle box and from the table.  A sample's measured clearance ``d``
    vouches for the samples after it while no point of the arm can have moved more than
    ``d - min_clearance - sweep_tolerance`` (conservative advancement, with the joint reach
    bound of :meth:`UR5eArm.joint_reach`): those are not measured, and the verdict is the
    one measuring every sample would give.  The same check keeps every two links of the
    arm that may collide (:meth:`UR5eArm.self_collision_pairs`: not adjacent, not the
    gripper's links among themselves, not apart over the whole joint range) at least
    ``min_self_clearance`` (1 cm) apart: ``against="self"``, ``link`` and ``other_link``
    the two links.  Their distance changes by no more than the same bound (in one link's
    frame only the joints between them move the other, no farther than any point of the
    arm: :meth:`UR5eArm.pair_reach`), so it vouches too.  The fingers are where the
    gripper is (:attr:`UR5eArm.gripper_width`, set by the executor), and the object the
    gripper holds (:meth:`SafetyScene.hold`) is checked with the arm against the box,
    its radius from the TCP added to the reach bound (:meth:`SafetyScene.joint_reach`).

:class:`Watchdog` and :class:`ProtectiveStop` are pure state machines driven by the times
passed in (DESIGN section 3: logic uses stamps, never the wall clock).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from pickassist.geometry import CELL, Box
from pickassist.robot.arm import UR5eArm, box_body

__all__ = [
    "ClearanceMemory",
    "HeldObject",
    "PersonHand",
    "PlanCheck",
    "dynamics_check",
    "ProtectiveStop",
    "SafetyConfig",
    "SafetyScene",
    "Verdict",
    "Watchdog",
    "check_plan",
    "plan_arrays",
    "pose_clearance",
    "sweep_clearance",
    "sweep_samples",
    "sweep_steps",
    "table_box",
]


def table_box(cell=CELL) -> Box:
    """The table as a box: its top surface at ``cell.table_top_z``."""
    lx, ly, top = cell.table_size
    return Box(center=np.array([0.0, 0.0, top / 2.0]), size=np.array([lx, ly, top]))


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the plan checks (SI units, ns for times).

    Defaults follow issue 4: reach within 5 mm, 2 cm clearance, URDF joint limits.
    """

    max_plan_age_ns: int = 500_000_000
    """A plan older than this (now - stamp_ns) is stale."""
    max_clock_skew_ns: int = 100_000_000
    """A plan stamped further than this in the future is rejected as stale too."""
    reach_tol: float = 5e-3
    rot_tol: float = float(np.radians(3.0))
    min_clearance: float = 0.02
    workspace_lo: tuple[float, float, float] = (-0.45, -0.65, CELL.table_top_z + 0.005)
    workspace_hi: tuple[float, float, float] = (0.50, 0.65, CELL.table_top_z + 0.75)
    velocity_margin: float = 1.0
    """Fraction of the URDF velocity limit a plan may use."""
    acceleration_margin: float = 1.0
    sweep_joint_step: float = 0.02
    sweep_tcp_step: float = 0.01
    sweep_lookahead: float = 0.08
    """How far (m) a swept sample's clearance is measured (pybullet looks no further): the
    more it sees, the more samples after it one measurement vouches for, and the dearer it
    is.  Over the sweeps of two replayed runs (covering, fetching; 5472 and 3797 samples):
    35 % and 43 % of the samples measured at 0.08 m, 148 and 114 us a measurement, against
    every sample at 125 and 103 us with the 3 cm that deciding the margin alone needs; at
    0.1 m, 33 % and 39 %, but 214 and 163 us."""
    sweep_tolerance: float = 1e-3
    """Slack (m) kept off what a measurement vouches for (the distance query's own error)."""
    quat_norm_tol: float = 1e-3
    table_skip_links: tuple[str, ...] = ("base_link", "base_link_inertia", "shoulder_link")
    """Links always next to the table top (the base stands on it)."""
    min_self_clearance: float = 0.01
    """Least distance (m) between two links of the arm that may collide
    (:meth:`UR5eArm.self_collision_pairs`).  Under ``min_clearance``: the joints the
    follower tracks set it, not a box a camera measured.  The plans of the replayed series
    came no nearer than 47 mm (the base and the upper arm, in every elbow-up posture); a
    plan back over the base ends with the knuckle 8 mm inside the upper arm."""
    min_hand_clearance: float = 0.01
    """Least distance (m) of the arm to the person's hand where the checks model it
    (:meth:`SafetyScene.person_hand`: the executor's own moves to a resting hand in a
    hand-over), under ``min_clearance``: the hand-over's point is over the palm, its
    fingers 1.9 cm above it (``CELL.handover_robot_offset``)."""
    self_measured_below: float = 0.05
    """A link pair whose distance remembered bounds it at this (m) or more is not measured
    again (:meth:`UR5eArm.self_clearance`)."""


@dataclass
class Verdict:
    """Outcome of :func:`check_plan`.

    Attributes
    ----------
    ok : bool
    reason : str
        ``"ok"`` or the name of the first failed check (see the module docstring).
    details : dict
        What failed and where (waypoint index, joint, value, limit), JSON-friendly.
    times_ns : ndarray or None
        The plan's times, when it got as far as parsing.
    joints : ndarray or None, shape (N, 6)
        Joint solution per waypoint (set once the reach check passed).
    gripper : ndarray or None
        Gripper opening per waypoint (None if the plan has none).
    """

    ok: bool
    reason: str
    details: dict = field(default_factory=dict)
    times_ns: np.ndarray | None = None
    joints: np.ndarray | None = None
    gripper: np.ndarray | None = None

    def describe(self) -> str:
        """One line for ``diag/executor``."""
        if self.ok:
            return "plan accepted"
        extra = ", ".join(f"{k}={v}" for k, v in self.details.items())
        return f"plan rejected: {self.reason}" + (f" ({extra})" if extra else "")


class ClearanceMemory:
    """Clearances measured in the scene as it is, to vouch for postures near them.

    A posture ``q_m`` measured at clearance ``d_m`` bounds the clearance of any posture
    ``q`` with the same gripper opening from below by ``d_m - r . |q - q_m|`` (``r`` the
    joint reach bound, :meth:`UR5eArm.joint_reach`, as in :func:`sweep_steps`).  The
    plans of a motion come every 60-110 ms and each goes much where the one before went;
    their sweeps (and the blend checks' simulated motions) measure again what the
    previous ones measured.  Entries are kept per gripper opening, per set of table
    links skipped and per shift of the self distance in the least clearance
    (:func:`_pose_check`), the newest ``size``; :meth:`SafetyScene.set_obstacle` forgets
    them all (the arm's self distances would hold on).
    """

    def __init__(self, size: int = 256):
        self.size = int(size)
        self._q: dict[tuple, np.ndarray] = {}
        self._d: dict[tuple, np.ndarray] = {}
        self._n: dict[tuple, int] = {}
        self.vouched = 0  # samples a sweep did not measure thanks to the memory (a statistic)

    def clear(self) -> None:
        self._q.clear()
        self._d.clear()
        self._n.clear()

    KEYS = 8
    """At most this many keys are kept (the newest): the checks' fingers move with the
    gripper (an opening takes ~17 of their 5 mm steps)."""

    def add(self, key: tuple, q: np.ndarray, least: float) -> None:
        """Remember that the arm at ``q`` (opening and skipped links ``key``) keeps ``least``."""
        if key not in self._q:
            while len(self._q) >= self.KEYS:
                oldest = next(iter(self._q))
                del self._q[oldest], self._d[oldest], self._n[oldest]
            self._q[key] = np.zeros((self.size, 6))
            self._d[key] = np.full(self.size, -np.inf)
            self._n[key] = 0
        i = self._n[key] % self.size  # a ring: the newest ``size``
        self._q[key][i] = q
        self._d[key][i] = least
        self._n[key] += 1

    def bounds(self, key: tuple, samples: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """The best lower bound on the clearance at each of ``samples`` (N, 6) the memory
        gives (-inf: none), all at once: one sample at a time cost 33 us each against 512
        entries, a third of the measurement it saves; all at once, ~0.5 ms a sweep against
        256 (replayed covering runs)."""
        qs = self._q.get(key)
        if qs is None:
            return np.full(len(samples), -np.inf)
        n = min(self._n[key], self.size)
        far = np.abs(samples[:, None, :] - qs[None, :n, :]) @ reach  # (N, n)
        return np.max(self._d[key][None, :n] - far, axis=1)


@dataclass(frozen=True)
class HeldObject:
    """The object in the gripper as the checks see it: a box fixed to the TCP.

    Attributes
    ----------
    name : str
    size : ndarray (3,)
        The box's sides (m).
    position, orientation : ndarray (3,), (4,)
        Its centre and turn (quaternion xyzw) in the TCP frame.
    """

    name: str
    size: np.ndarray
    position: np.ndarray
    orientation: np.ndarray

    @staticmethod
    def seen(name: str, extent: Box, tcp_position, tcp_orientation) -> "HeldObject":
        """The object whose extent (world, as ``grasp/pose`` gave it) the gripper holds
        with the TCP at ``tcp_position``, ``tcp_orientation``: fixed to the TCP as it is."""
        inv_p, inv_o = pb.invertTransform(list(map(float, tcp_position)), list(map(float, tcp_orientation)))
        box_o = pb.getQuaternionFromEuler((0.0, 0.0, float(extent.yaw)))
        p, o = pb.multiplyTransforms(inv_p, inv_o, np.asarray(extent.center, float).tolist(), box_o)
        return HeldObject(name, np.asarray(extent.size, float).copy(), np.array(p), np.array(o))

    @property
    def radius(self) -> float:
        """How far (m) from the TCP its farthest point is."""
        return float(np.linalg.norm(self.position) + 0.5 * np.linalg.norm(self.size))


@dataclass(frozen=True)
class PersonHand:
    """The person's hand as the checks see it: an open palm lying flat, a disc (a
    vertical cylinder) at the tracked hand position, the palm's centre.  The tracker
    gives no orientation, so the disc reaches as far as the fingertips every way."""

    position: np.ndarray
    radius: float
    half_thickness: float

    def key(self) -> tuple:
        """What the clearances measured with it depend on (to the 0.1 mm)."""
        return (tuple(np.round(np.asarray(self.position, float), 4)), self.radius, self.half_thickness)


class SafetyScene:
    """What the checks test against: the executor's own pybullet arm, the table, the box.

    Parameters
    ----------
    arm : UR5eArm
        The executor's kinematic robot (its client also holds the obstacle bodies).
    obstacle : Box, optional
        The obstacle box (from ``env/obstacle``); None until one is known.
    """

    def __init__(self, arm: UR5eArm, obstacle: Box | None = None, cell=CELL):
        self.arm = arm
        self.cell = cell
        self.table = table_box(cell)
        self._table_body = box_body(arm.cid, self.table)
        self.obstacle: Box | None = None
        self._obstacle_body: int | None = None
        self.memory = ClearanceMemory()
        self.version = 0
        """Counts the scenes the checks have seen: a new number whenever the obstacle box
        is replaced, its number again when a box is put back (``set_obstacle(box,
        version)``).  What was checked against the scene (a prepared first move) holds
        while it is unchanged."""
        self._versions = 0
        self.held: HeldObject | None = None
        """The object in the gripper, checked with the arm (:meth:`hold`)."""
        self._held_body: int | None = None
        self._holds = 0  # counts hold() calls: what clearances were measured with
        self._held_self_links: list[int] | None = None  # (held_self_clearance's)
        self.hand: PersonHand | None = None
        """The person's hand, checked against the arm (not the held object) while it is set
        (:meth:`person_hand`)."""
        self._hand_body: int | None = None
        self._hand_shape: tuple | None = None
        self.set_obstacle(obstacle)

    def set_obstacle(self, box: Box | None, version: int | None = None) -> None:
        """Replace the obstacle box (None removes it); the clearances remembered go.
        ``version``: the scene's :attr:`version` when ``box`` was in use before (a measured
        box not taken, the box in use put back): the scene is that one again."""
        self.memory.clear()
        if version is None:
            self._versions += 1
            version = self._versions
        self.version = int(version)
        if self._obstacle_body is not None:
            pb.removeBody(self._obstacle_body, physicsClientId=self.arm.cid)
            self._obstacle_body = None
        self.obstacle = box
        if box is not None:
            self._obstacle_body = box_body(self.arm.cid, box)

    def hold(self, held: HeldObject | None) -> None:
        """The object now in the gripper (None: nothing); the clearances remembered go."""
        if held is None and self.held is None:
            return  # (nothing held before either: the scene is the same)
        self.memory.clear()
        self._holds += 1
        if self._held_body is not None:
            pb.removeBody(self._held_body, physicsClientId=self.arm.cid)
            self._held_body = None
        self.held = held
        if held is not None:
            half = (np.asarray(held.size, float) / 2.0).tolist()
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=self.arm.cid)
            self._held_body = pb.createMultiBody(0.0, col, -1, physicsClientId=self.arm.cid)

    @contextlib.contextmanager
    def person_hand(self, hand: PersonHand | None):
        """Check against ``hand`` inside the ``with`` block (None: no hand; nothing
        changes).  Only there: a hand that moves would be checked where it was, and the
        live check (each control step) does not model it."""
        if hand is None:
            yield
            return
        was = self.hand
        self._place_hand(hand)
        try:
            yield
        finally:
            self._place_hand(was)

    def _place_hand(self, hand: PersonHand | None) -> None:
        self.hand = hand
        if hand is None:
            return
        cid = self.arm.cid
        shape = (hand.radius, hand.half_thickness)
        if self._hand_body is None or self._hand_shape != shape:
            if self._hand_body is not None:
                pb.removeBody(self._hand_body, physicsClientId=cid)
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=hand.radius, height=2.0 * hand.half_thickness,
                                          physicsClientId=cid)
            self._hand_body, self._hand_shape = pb.createMultiBody(0.0, col, -1, physicsClientId=cid), shape
        pb.resetBasePositionAndOrientation(self._hand_body, np.asarray(hand.position, float).tolist(),
                                           [0.0, 0.0, 0.0, 1.0], physicsClientId=cid)

    @property
    def held_key(self) -> tuple:
        """What the clearances depend on besides the joints, the fingers and the box."""
        return (self._holds, None if self.hand is None else self.hand.key())

    def joint_reach(self) -> np.ndarray:
        """:meth:`UR5eArm.joint_reach` with the held object: its points lie within
        :attr:`HeldObject.radius` of the TCP, so no farther than ``r_j + radius`` from joint
        ``j``'s axis (``r_j`` already bounds the TCP's distance)."""
        reach = self.arm.joint_reach()
        return reach if self.held is None else reach + self.held.radius

    def clearances(self, q, cfg: SafetyConfig, max_distance: float = 0.1) -> dict:
        """Distance (m) and nearest link (or ``held <name>``) to the table and the obstacle
        at joints ``q``, and to the person's hand while one is set (:meth:`person_hand`).
        The held object counts against the obstacle box, not the table: it is taken from
        the table and put down on it by design; nor against the hand, which takes it."""
        self.arm.set_joints(q)
        bodies = {"table": self._table_body}
        if self._obstacle_body is not None:
            bodies["obstacle"] = self._obstacle_body
        if self.hand is not None:
            bodies["hand"] = self._hand_body
        out = self.arm.clearance(bodies, max_distance=max_distance,
                                 skip_links={"table": cfg.table_skip_links})
        if self._held_body is not None and self._obstacle_body is not None:
            self._place_held()
            pts = pb.getClosestPoints(self._held_body, self._obstacle_body, max_distance, physicsClientId=self.arm.cid)
            d = min((float(pt[8]) for pt in pts), default=max_distance)
            if d < out["obstacle"][0]:
                out["obstacle"] = (d, f"held {self.held.name}")
        return out

    def _place_held(self) -> None:
        """The held object's body where the arm (at its current joints) holds it."""
        cid, held = self.arm.cid, self.held
        tcp_p, tcp_o = pb.getLinkState(self.arm.body, self.arm.tcp, computeForwardKinematics=True,
                                       physicsClientId=cid)[4:6]
        p, o = pb.multiplyTransforms(tcp_p, tcp_o, held.position.tolist(), held.orientation.tolist())
        pb.resetBasePositionAndOrientation(self._held_body, p, o, physicsClientId=cid)

    HELD_SELF_SKIPPED = ("wrist_3_link", "flange", "tool0", "tcp")
    """Links the held object is not checked against (with the gripper's): fixed to it."""

    def held_self_clearance(self, max_distance: float = 0.1) -> tuple[float, str | None]:
        """The held object's least distance (m) to the arm's own links at its current joints,
        and the link (None: nothing held, or nothing within ``max_distance``).  Not the
        gripper's links, nor those fixed to the TCP (``HELD_SELF_SKIPPED``): the object is
        in the gripper.  Its points move with the TCP, so no faster relative to a link than
        :meth:`joint_reach` bounds (the sweep's advancement holds)."""
        if self._held_body is None:
            return max_distance, None
        self._place_held()
        names = self.arm._link_names
        if self._held_self_links is None:
            self._held_self_links = [i for i, n in sorted(names.items())
                                     if not n.startswith("gripper") and n not in self.HELD_SELF_SKIPPED]
        best = (max_distance, None)
        # link by link: against the whole arm, pybullet also measured the gripper's links
        # round the object, to be dropped (189 us a check, against 35)
        for i in self._held_self_links:
            for pt in pb.getClosestPoints(self._held_body, self.arm.body, max_distance, linkIndexB=i,
                                          physicsClientId=self.arm.cid):
                if pt[8] < best[0]:
                    best = (float(pt[8]), names[i])
        return best


def plan_arrays(plan: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(times_ns int64 (N,), positions (N,3), orientations (N,4), gripper (N,) or None)."""
    from pickassist.bus.arrays import as_array

    t = np.asarray(as_array(plan["times_ns"]), dtype=np.int64).reshape(-1)
    p = np.asarray(as_array(plan["positions"]), dtype=float)
    o = np.asarray(as_array(plan["orientations"]), dtype=float)
    g = plan.get("gripper")
    g = None if g is None else np.asarray(as_array(g), dtype=float).reshape(-1)
    return t, p, o, g


def _reject(reason: str, **details) -> Verdict:
    return Verdict(False, reason, details)


@dataclass
class PlanCheck:
    """Everything :func:`check_plan` needs besides the plan: the scene and the thresholds."""

    scene: SafetyScene
    config: SafetyConfig = field(default_factory=SafetyConfig)


def check_plan(plan: dict, state_q, scene: SafetyScene | PlanCheck, now_ns: int,
               config: SafetyConfig | None = None, validate_schema: bool = True,
               from_ns: int | None = None) -> Verdict:
    """Check one ``plan/robot`` message before any of it is executed.

    Parameters
    ----------
    plan : dict
        A decoded ``robot_plan`` message.
    state_q : array_like, shape (6,)
        The arm's current joints: the IK seed of the first waypoint.
    scene : SafetyScene or PlanCheck
        The executor's kinematic scene (arm, table, obstacle box).
    now_ns : int
        The executor's current time (its control clock), ns.
    config : SafetyConfig, optional
    validate_schema : bool
        Skip the schema check for plans the executor made itself (already well formed).
    from_ns : int, optional
        Only the part of the plan from this time on is checked (and returned): waypoints
        before it are dropped, except the last one before it (the segment in progress).

    Returns
    -------
    Verdict
        ``ok`` with the joint solution per waypoint, or the first failed check.
    """
    if isinstance(scene, PlanCheck):
        config = config or scene.config
        scene = scene.scene
    cfg = config or SafetyConfig()
    try:
        t, p, o, g = plan_arrays(plan)
    except Exception as exc:  # noqa: BLE001 - any parse failure is a malformed plan
        t = None
        parse_error = f"{type(exc).__name__}: {exc}"[:300]
    # NaN first: a NaN is reported as such even where the schema would also object
    if t is not None:
        for name, arr in (("positions", p), ("orientations", o), ("gripper", g)):
            if arr is not None and arr.size and not np.all(np.isfinite(arr)):
                bad = int(np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))[0][0])
                return _reject("nan", field=name, index=bad)
    # 1. schema
    if validate_schema:
        from pickassist.bus.codec import DecodeError, check

        try:
            check("robot_plan", plan)
        except DecodeError as exc:
            return _reject("schema", error=exc.reason[:300])
    if t is None:
        return _reject("malformed", error=parse_error)
    # 3. structure
    n = len(t)
    if n < 1 or p.shape != (n, 3) or o.shape != (n, 4) or (g is not None and g.shape != (n,)):
        return _reject("malformed", error=f"shapes times {t.shape}, positions {p.shape}, "
                                          f"orientations {o.shape}, gripper {None if g is None else g.shape}")
    if n > 1 and np.any(np.diff(t) <= 0):
        return _reject("malformed", error="times_ns not strictly increasing",
                       index=int(np.argmax(np.diff(t) <= 0)))
    qn = np.linalg.norm(o, axis=1)
    if np.any(np.abs(qn - 1.0) > cfg.quat_norm_tol):
        return _reject("malformed", error="orientation not a unit quaternion",
                       index=int(np.argmax(np.abs(qn - 1.0))))
    o = o / qn[:, None]
    # 4. freshness
    age = int(now_ns) - int(plan["stamp_ns"])
    if age > cfg.max_plan_age_ns:
        return _reject("stale", age_ms=round(age / 1e6, 1), limit_ms=cfg.max_plan_age_ns / 1e6)
    if -age > cfg.max_clock_skew_ns:
        return _reject("stale", error="stamped in the future", ahead_ms=round(-age / 1e6, 1))
    if int(t[-1]) < int(now_ns):
        return _reject("stale", error="plan ends in the past",
                       ended_ms_ago=round((int(now_ns) - int(t[-1])) / 1e6, 1))
    if from_ns is not None and n > 1:
        k = max(0, int(np.searchsorted(t, int(from_ns), side="right")) - 1)
        t, p, o = t[k:], p[k:], o[k:]
        g = None if g is None else g[k:]
        n = len(t)
    # 5. workspace
    lo, hi = np.array(cfg.workspace_lo), np.array(cfg.workspace_hi)
    out = np.any((p < lo) | (p > hi), axis=1)
    if np.any(out):
        i = int(np.argmax(out))
        return _reject("workspace", index=i, position=[round(float(v), 4) for v in p[i]])
    # 6. reach (IK, each waypoint seeded by the previous solution)
    arm = scene.arm
    saved_q = arm.q
    try:
        qs, failed = arm.ik_chain(p, o, np.asarray(state_q, dtype=float), pos_tol=cfg.reach_tol,
                                  rot_tol=cfg.rot_tol)
        if failed is not None:
            i, r = failed
            return _reject("unreachable", index=i, position_error_mm=round(r.position_error * 1e3, 2),
                           orientation_error_deg=round(float(np.degrees(r.orientation_error)), 2))
        # 7. joint position limits
        lim = arm.limits
        bad = (qs < lim.lower) | (qs > lim.upper)
        if np.any(bad):
            i, j = map(int, np.argwhere(bad)[0])
            return _reject("joint_limit", index=i, joint=lim.names[j], value=float(qs[i, j]))
        # 8.-9. velocity and acceleration
        bad = dynamics_check(t, qs, lim, cfg)
        if bad is not None:
            # with the joint solution, so that a caller may re-time the same path
            # (ExecutorCore._slowed) without solving it again
            return Verdict(False, bad.reason, bad.details, times_ns=t, joints=qs, gripper=g)
        # 10. swept clearance
        v = sweep_clearance(scene, qs, cfg)
        if v is not None:
            return v
    finally:
        arm.set_joints(saved_q)
    return Verdict(True, "ok", {"waypoints": n}, times_ns=t, joints=qs, gripper=g)


def _joint_rates(t: np.ndarray, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Joint velocities by finite differences and accelerations by the non-uniform central
    difference a_i = 2 (v_i - v_{i-1}) / (dt_i + dt_{i-1}) (None for fewer than 3 points);
    ``t`` in ns, at least 2 points."""
    dt = np.diff(t).astype(float) * 1e-9
    v = np.diff(qs, axis=0) / dt[:, None]
    a = 2.0 * np.diff(v, axis=0) / (dt[1:] + dt[:-1])[:, None] if len(t) > 2 else None
    return v, a


def dynamics_check(t: np.ndarray, qs: np.ndarray, lim, cfg: SafetyConfig) -> Verdict | None:
    """Checks 8 and 9 on a joint path with its times: None if within the limits
    (:func:`_joint_rates`)."""
    if len(t) < 2:
        return None
    v, a = _joint_rates(t, qs)
    vmax = lim.velocity * cfg.velocity_margin
    bad = np.abs(v) > vmax
    if np.any(bad):
        i, j = map(int, np.argwhere(bad)[0])
        return _reject("velocity", index=i, joint=lim.names[j],
                       value=round(float(v[i, j]), 3), limit=float(vmax[j]))
    if a is not None:
        amax = lim.acceleration * cfg.acceleration_margin
        bad = np.abs(a) > amax
        if np.any(bad):
            i, j = map(int, np.argwhere(bad)[0])
            return _reject("acceleration", index=i + 1, joint=lim.names[j],
                           value=round(float(a[i, j]), 3), limit=float(amax[j]))
    return None


def dynamics_stretch(t: np.ndarray, qs: np.ndarray, lim, cfg: SafetyConfig) -> float:
    """The smallest factor (>= 1) by which stretching the times of ``(t, qs)`` about their
    start brings every joint within checks 8 and 9 (:func:`dynamics_check`'s differences):
    a stretch by ``k`` divides velocities by ``k`` and accelerations by ``k**2``, so

        k = max(1, max |v| / v_max, sqrt(max |a| / a_max)).
    """
    if len(t) < 2:
        return 1.0
    v, a = _joint_rates(t, qs)
    k = float(np.max(np.abs(v) / (lim.velocity * cfg.velocity_margin)))
    if a is not None:
        k = max(k, float(np.sqrt(np.max(np.abs(a) / (lim.acceleration * cfg.acceleration_margin)))))
    return max(1.0, k)


def sweep_samples(arm: UR5eArm, qs: np.ndarray, cfg: SafetyConfig, tcp=None) -> np.ndarray:
    """Joint configurations along the piecewise-linear joint path, densely enough.

    Between waypoints ``k`` and ``k+1`` the number of samples is
    ``ceil(max(max|dq| / sweep_joint_step, |dp_tcp| / sweep_tcp_step))``; ``tcp``: the
    waypoints' TCP positions where the caller has them (else the closed-form forward
    kinematics, :meth:`UR5eArm.tcp_positions`).
    """
    qs = np.asarray(qs, float)
    if len(qs) < 2:
        return qs.copy()
    tcp = arm.tcp_positions(qs) if tcp is None else np.asarray(tcp, float)
    dq = np.diff(qs, axis=0)
    m = np.maximum(np.max(np.abs(dq), axis=1) / cfg.sweep_joint_step,
                   np.linalg.norm(np.diff(tcp, axis=0), axis=1) / cfg.sweep_tcp_step)
    m = np.maximum(1, np.ceil(m)).astype(int)
    seg = np.repeat(np.arange(len(m)), m)  # the segment of each sample, and its step in it:
    step = np.arange(len(seg)) - np.repeat(np.cumsum(m) - m, m) + 1
    return np.vstack([qs[:1], qs[seg] + (step / m[seg])[:, None] * dq[seg]])


def sweep_clearance(scene: SafetyScene, qs: np.ndarray, cfg: SafetyConfig,
                    from_end: bool = False, tcp=None) -> Verdict | None:
    """None if the swept path keeps ``min_clearance``; else the ``clearance`` verdict.

    ``from_end``: the samples are looked at from the path's end backwards (the same verdict
    on a clear path).  An executor's own move starts where the arm is, and the moves
    refused are those that end beside the box: meeting a hand 5-6 cm from its corner (a
    replayed OHTH_screw run), each of the 7 refused routes first came within the margin
    in the last quarter of its samples, and two ended inside the box.
    """
    samples = sweep_samples(scene.arm, qs, cfg, tcp)
    order = range(len(samples) - 1, -1, -1) if from_end else range(len(samples))
    work = sweep_steps(scene, samples, cfg, order)
    while True:
        try:
            next(work)
        except StopIteration as done:
            return done.value


def sweep_steps(scene: SafetyScene, samples: np.ndarray, cfg: SafetyConfig, order=None):
    """The swept check of ``samples`` (in ``order``; default first to last) as a generator
    that yields after each sample it measures and returns the verdict (None: clear).

    Conservative advancement: a sample measured at clearance ``d`` (up to
    ``sweep_lookahead``) proves clear every later one that no point of the arm can be more
    than ``d - min_clearance - sweep_tolerance`` away from, by the bound
    ``sum_j r_j |dq_j|`` (:meth:`UR5eArm.joint_reach`) summed over the steps between
    samples; the first sample it does not vouch for is measured, and vouches in its turn.
    A sample the path does not vouch for may be vouched for by a posture measured before
    in the same scene (:class:`ClearanceMemory`, the same bound).  So a failing sample is
    always measured, and the verdict (which sample, link, distance) is that of measuring
    all.
    """
    order = np.arange(len(samples)) if order is None else np.asarray(order, dtype=int)
    reach = scene.joint_reach()
    # how far any point of the arm may move from each sample to the next, along the path:
    # the bound of the step (summed, no less than that of two postures' difference)
    steps = np.abs(np.diff(samples[order], axis=0)) @ reach
    look = max(cfg.sweep_lookahead, cfg.min_clearance + 0.01)
    need = cfg.min_clearance + cfg.sweep_tolerance  # a lower bound above this vouches
    memory = scene.memory
    key = (scene.arm.gripper_width, tuple(cfg.table_skip_links), scene.held_key,
           _self_offset(cfg), cfg.min_hand_clearance)  # (_pose_check's least)
    remembered = memory.bounds(key, samples[order], reach)
    lower = -np.inf  # the best lower bound on the current sample's clearance
    for i, k in enumerate(order):
        if i:
            lower -= float(steps[i - 1])
        if lower <= need < remembered[i]:
            memory.vouched += 1
            lower = float(remembered[i])
        if lower > need:
            continue
        least, bad = _pose_check(scene, samples[k], cfg, look)
        if bad is not None:
            bad.details.update(sample=int(k), samples=len(samples))
            return bad
        memory.add(key, samples[k], least)
        lower = least
        yield


def pose_clearance(scene: SafetyScene, q, cfg: SafetyConfig) -> Verdict | None:
    """None if the arm at joints ``q`` keeps ``min_clearance``; else the ``clearance`` verdict."""
    return _pose_check(scene, q, cfg, cfg.min_clearance + 0.01)[1]


def _pose_check(scene: SafetyScene, q, cfg: SafetyConfig, look: float) -> tuple[float, Verdict | None]:
    """(least clearance seen, up to ``look`` m; the ``clearance`` verdict or None).

    The least clearance is that to the table and the box, or the self distance less
    ``min_self_clearance`` plus ``min_clearance`` where that is less: so one bound on how
    far the arm moves vouches for both margins (a pair's distance changes no more than
    any point of the arm moves: :meth:`UR5eArm.pair_reach`).
    """
    c = scene.clearances(q, cfg, max_distance=look)
    for what, (d, link) in c.items():
        if d < (cfg.min_hand_clearance if what == "hand" else cfg.min_clearance):
            return d, _reject("clearance", against=what, link=link, distance_mm=round(d * 1e3, 1))
    # the hand's distance shifted like the self distance: one bound vouches for both margins
    least = min(d + (cfg.min_clearance - cfg.min_hand_clearance if what == "hand" else 0.0)
                for what, (d, _) in c.items())
    d, pair = scene.arm.self_clearance(look, exact_below=max(cfg.self_measured_below, cfg.min_self_clearance))
    if d < cfg.min_self_clearance:
        return d, _reject("clearance", against="self", link=pair[1], other_link=pair[0],
                          distance_mm=round(d * 1e3, 1))
    # the held object against the arm's own links, with the self margin
    h, link = scene.held_self_clearance(look)
    if h < cfg.min_self_clearance:
        return h, _reject("clearance", against="self", link=f"held {scene.held.name}", other_link=link,
                          distance_mm=round(h * 1e3, 1))
    return min(least, d + _self_offset(cfg), h + _self_offset(cfg)), None


def _self_offset(cfg: SafetyConfig) -> float:
    """What the self distance is shifted by to be compared with ``min_clearance``."""
    return cfg.min_clearance - cfg.min_self_clearance


class Watchdog:
    """Input freshness during motion: which required inputs are older than their timeout.

    Parameters
    ----------
    timeouts_ns : dict of str to int
        Input name -> largest allowed age (ns) while the arm moves.

    Notes
    -----
    The watchdog is fed the stamp of every accepted input (:meth:`feed`) and asked at each
    control step (:meth:`stale`) with the current control time.  An input never seen is
    stale.  Only inputs named in ``required`` count, so a subtask that does not follow
    plans does not need them.
    """

    def __init__(self, timeouts_ns: dict):
        self.timeouts_ns = dict(timeouts_ns)
        self.last_ns: dict[str, int] = {}

    def feed(self, name: str, stamp_ns: int) -> None:
        prev = self.last_ns.get(name)
        if prev is None or stamp_ns > prev:
            self.last_ns[name] = int(stamp_ns)

    def age_ns(self, name: str, now_ns: int) -> int | None:
        last = self.last_ns.get(name)
        return None if last is None else int(now_ns) - last

    def stale(self, now_ns: int, required) -> list[str]:
        """Names of the required inputs that are missing or too old at ``now_ns``."""
        out = []
        for name in required:
            age = self.age_ns(name, now_ns)
            if age is None or age > self.timeouts_ns[name]:
                out.append(name)
        return out


class ProtectiveStop:
    """A latched protective stop: once triggered it stays until an explicit :meth:`reset`.

    States: ``"armed"`` (normal), ``"stopping"`` (decelerating), ``"stopped"`` (at rest,
    latched).  Nothing here ever goes back to ``"armed"`` by itself; :meth:`reset` does,
    and only when the arm is at rest and the reason given is acknowledged.
    """

    def __init__(self):
        self.state = "armed"
        self.reason: str | None = None
        self.since_ns: int | None = None

    @property
    def active(self) -> bool:
        return self.state != "armed"

    def trigger(self, reason: str, now_ns: int) -> bool:
        """Latch a stop; returns True if this call latched it (False if already latched)."""
        if self.state != "armed":
            return False
        self.state, self.reason, self.since_ns = "stopping", reason, int(now_ns)
        return True

    def update(self, at_rest: bool) -> None:
        """Advance ``stopping`` to ``stopped`` once the arm is at rest."""
        if self.state == "stopping" and at_rest:
            self.state = "stopped"

    def reset(self, at_rest: bool) -> bool:
        """Operator reset: re-arm only from ``stopped`` with the arm at rest."""
        if self.state == "stopped" and at_rest:
            self.state, self.reason, self.since_ns = "armed", None, None
            return True
        return False


"""A UR5e + Robotiq 2F-85 in a pybullet client: forward and inverse kinematics, clearance.

Used by the executor (its own DIRECT client: inverse kinematics and checks) and by the
simulated world (the robot the cameras see).

Inverse kinematics of a full pose (position and orientation) is closed-form: the UR5e's
analytic solution (Hawkins, "Analytic inverse kinematics for the Universal Robots UR-5/
UR-10 arms", 2013; the ``ur-analytic-ik`` package of the airo-models authors) gives its up
to 8 solutions for the flange, and the one nearest the seed is taken, so a path stays on
its branch.  The flange target is the TCP target times the fixed flange-to-TCP transform
of this URDF, in the UR base frame; both transforms are read from the loaded model and
checked against the package's forward kinematics (they agree to 1e-7 m).  Measured
(``benchmarks/bench_ik.py``, with the forward-kinematics check of the result): 0.28 ms per
pose solved from the home posture against 1.7 ms for the numerical solver below, 0.23
against 0.37 ms along a path seeded by the previous waypoint.

A pose with no analytic solution (out of reach) and a position-only target go to the
numerical solver: pybullet's damped-least-squares ``calculateInverseKinematics`` with
null-space rest poses, followed by an iterative refinement: Gauss-Newton steps on the
full 6-D pose error with the geometric Jacobian (``calculateJacobian``), damped as in
Wampler's DLS,

    dq = J^T (J J^T + lambda^2 I)^-1 e,      e = [p* - p ; log(R* R^T)],

until the position error is below the tolerance (5 mm is the issue's reach criterion; we
converge to well under a millimetre where the pose is reachable).  Its best effort is
what an unreachable pose's :class:`IKResult` reports.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb
import ur_analytic_ik

from pickassist.geometry import CELL, Box
from pickassist.robot.model import ARM_JOINT_NAMES, TCP_LINK, RobotModel, robot_model
from pickassist.robot.self_collision import checked_pairs, shape_points

__all__ = ["HOME_Q", "IKResult", "UR5eArm", "box_body", "down_quat", "half_turned", "nearer_twin", "quat_angle",
           "robot_base_pose"]

HOME_Q = np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])
"""Home posture: elbow up, gripper pointing down over the table in front of the robot."""

REST_Q = HOME_Q
"""Null-space rest posture for inverse kinematics (keeps the elbow up, wrist down)."""

#: Preferred joint ranges for the null-space term (rad): the elbow-up, wrist-down family
#: of solutions the tasks use.  The hard limits stay the URDF's (about +-2 pi).
IK_LOWER = np.array([-np.pi, -np.pi, 0.0, -2.5 * np.pi / 2, -np.pi, -np.pi])
IK_UPPER = np.array([np.pi, 0.0, np.pi, np.pi / 2, 0.0, np.pi])


PROBE = 0.25
"""How far (m) :meth:`UR5eArm.self_clearance` measures a pair: the farther, the longer the
distance remembered vouches for the pair."""


def robot_base_pose(cell=CELL) -> tuple[np.ndarray, np.ndarray]:
    """World pose of the arm's ``base_link``: on the table at the cell's robot base, facing +x.

    With ``base_link`` axes aligned to the world's, the home posture :data:`HOME_Q` reaches
    towards +x (the person) with the gripper pointing down.
    """
    return cell.robot_base.copy(), np.array([0.0, 0.0, 0.0, 1.0])


def down_quat(yaw: float = 0.0) -> np.ndarray:
    """TCP orientation (x, y, z, w) pointing straight down, turned by ``yaw`` about +z.

    ``yaw = 0`` is the home orientation: approach axis (TCP z) along -z of the world.  The
    fingers close along the TCP's x axis, which is world -y at ``yaw = 0`` (so a tool lying
    along world x is grasped across).  R = Rz(yaw - pi/2) Rx(pi).
    """
    return np.array(pb.getQuaternionFromEuler((np.pi, 0.0, yaw - np.pi / 2.0)))


def quat_angle(q1, q2) -> float:
    """Angle (rad) of the rotation between two unit quaternions (x, y, z, w)."""
    a = np.asarray(q1, float)
    b = np.asarray(q2, float)
    # relative rotation r = conj(a) * b; angle = 2 atan2(|r_xyz|, |r_w|) (well conditioned)
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    w = aw * bw + ax * bx + ay * by + az * bz
    # vector part of conj(a) * b = aw b_v - bw a_v - a_v x b_v
    vx = aw * bx - bw * ax - (ay * bz - az * by)
    vy = aw * by - bw * ay - (az * bx - ax * bz)
    vz = aw * bz - bw * az - (ax * by - ay * bx)
    return 2.0 * float(np.arctan2(np.sqrt(vx * vx + vy * vy + vz * vz), abs(w)))



def half_turned(q) -> list[float]:
    """``q`` turned half about the TCP's z (the approach): the same 2F-85 grasp, its two
    fingers trading places."""
    from scipy.spatial.transform import Rotation

    return [float(v) for v in (Rotation.from_quat(q) * Rotation.from_euler("z", np.pi)).as_quat()]


def nearer_twin(q, ref) -> list[float]:
    """``q`` or :func:`half_turned` ``q``: the one nearer ``ref``."""
    twin = half_turned(q)
    return twin if quat_angle(twin, ref) < quat_angle(q, ref) else [float(v) for v in q]

def _rot_log(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix."""
    c = (np.trace(r) - 1.0) / 2.0
    ang = np.arccos(np.clip(c, -1.0, 1.0))
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if ang < 1e-9:
        return 0.5 * v
    if np.pi - ang < 1e-6:
        # near pi: axis from the symmetric part
        w, vecs = np.linalg.eigh((r + r.T) / 2.0)
        axis = vecs[:, np.argmax(w)]
        return axis * ang
    return v * (ang / (2.0 * np.sin(ang)))


def _pose_matrix(position, quaternion) -> np.ndarray:
    """4x4 homogeneous transform of a pose (position, quaternion xyzw)."""
    m = np.eye(4)
    m[:3, :3] = _mat(quaternion)
    m[:3, 3] = position
    return m


def _mat(q) -> np.ndarray:
    return np.array(pb.getMatrixFromQuaternion(q)).reshape(3, 3)


@dataclass(frozen=True)
class IKResult:
    """Outcome of one inverse-kinematics query.

    Attributes
    ----------
    q : ndarray, shape (6,)
        Arm joint angles (rad), within the joint limits.
    position_error : float
        Distance between the reached and the wanted TCP position (m).
    orientation_error : float
        Angle between the reached and the wanted TCP orientation (rad); 0 when no
        orientation was asked for.
    ok : bool
        ``position_error <= pos_tol`` and ``orientation_error <= rot_tol``.
    """

    q: np.ndarray
    position_error: float
    orientation_error: float
    ok: bool


class UR5eArm:
    """The robot in one pybullet client.

    Parameters
    ----------
    client : int, optional
        A pybullet client id; a new DIRECT client is made (and owned) if omitted.
    model : RobotModel, optional
        Defaults to :func:`robot_model` with collision geometry as visuals.
    cell : CellGeometry
        Where the base stands.
    """

    def __init__(self, client: int | None = None, model: RobotModel | None = None, cell=CELL):
        self._own = client is None
        self.cid = pb.connect(pb.DIRECT) if client is None else client
        self.model = model or robot_model()
        pos, orn = robot_base_pose(cell)
        self.base_position, self.base_orientation = pos, orn
        self.body = pb.loadURDF(self.model.urdf_path, pos.tolist(), orn.tolist(), useFixedBase=True,
                                physicsClientId=self.cid)
        n = pb.getNumJoints(self.body, physicsClientId=self.cid)
        self.joint_index: dict[str, int] = {}
        self.link_index: dict[str, int] = {"base_link": -1}
        self.movable: list[int] = []
        for j in range(n):
            info = pb.getJointInfo(self.body, j, physicsClientId=self.cid)
            self.joint_index[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
            if info[2] != pb.JOINT_FIXED:
                self.movable.append(j)
        self.arm_joints = [self.joint_index[n] for n in ARM_JOINT_NAMES]
        self.tcp = self.link_index[TCP_LINK]
        self._link_names = {v: k for k, v in self.link_index.items()}
        self.limits = self.model.limits
        # position of each arm joint within pybullet's list of movable DoFs (IK output order)
        self._dof_of_arm = [self.movable.index(j) for j in self.arm_joints]
        self._colour_links()
        self._q = HOME_Q.copy()
        self._q_set_key = b""  # the bytes of the joints last written to pybullet
        self._ik_cache: dict = {}
        self._reach: np.ndarray | None = None  # joint_reach(), once asked
        self._self: dict | None = None  # the self check's pairs and memory, once asked
        self._width = self.model.max_opening
        self._analytic = ur_analytic_ik.ur5e
        self._base_inv, self._tcp_in_flange_inv = self._analytic_frames()
        self._base, self._tcp_in_flange = np.linalg.inv(self._base_inv), np.linalg.inv(self._tcp_in_flange_inv)
        self.set_joints(HOME_Q)
        self.set_gripper(self._width)

    def _analytic_frames(self) -> tuple[np.ndarray, np.ndarray]:
        """(world -> UR base, TCP -> flange) transforms for the analytic solver.

        Read from the loaded URDF at two postures; a model whose kinematics differ from the
        UR5e's nominal ones is refused (the analytic solution would be wrong for it).
        """
        frames = []
        for q in (np.zeros(6), np.array([0.4, -1.2, 1.1, -0.9, 0.7, 0.3])):
            self.set_joints(q)
            flange = _pose_matrix(*self.link_pose("tool0"))
            tcp = _pose_matrix(*self.link_pose(TCP_LINK))
            base = flange @ np.linalg.inv(self._analytic.forward_kinematics(*q))
            frames.append((base, np.linalg.inv(flange) @ tcp))
        (b0, t0), (b1, t1) = frames
        if np.max(np.abs(b0 - b1)) > 1e-5 or np.max(np.abs(t0 - t1)) > 1e-5:
            raise RuntimeError("the robot model's kinematics are not the UR5e's: analytic IK does not apply")
        return np.linalg.inv(b0), np.linalg.inv(t0)

    def _colour_links(self) -> None:
        """Flat UR colours on every link (pybullet takes mesh colours from the OBJ's .mtl
        files and ignores the URDF material for them)."""
        from pickassist.robot.model import LINK_RGBA

        for name, idx in self.link_index.items():
            rgba = LINK_RGBA(name)
            if rgba is not None:
                pb.changeVisualShape(self.body, idx, rgbaColor=rgba, physicsClientId=self.cid)

    # ------------------------------------------------------------------ state
    def close(self) -> None:
        """Disconnect the client if this object made it."""
        if self._own and self.cid is not None:
            pb.disconnect(self.cid)
            self.cid = None

    @property
    def q(self) -> np.ndarray:
        return self._q.copy()

    @property
    def gripper_width(self) -> float:
        return self._width

    def set_joints(self, q) -> None:
        """Place the arm at joint angles ``q`` (rad), kinematically."""
        q = np.asarray(q, dtype=float)
        key = q.tobytes()  # (a byte compare: 0.4 us against array_equal's 6; the sweeps call this ~10^4 times a run)
        if key == self._q_set_key:
            return
        pb.resetJointStatesMultiDof(self.body, self.arm_joints, q.reshape(6, 1).tolist(),
                                    physicsClientId=self.cid)
        self._q = q.copy()
        self._q_set_key = key

    def set_gripper(self, width: float) -> None:
        """Open the pads ``width`` metres apart (clipped to the stroke)."""
        width = float(np.clip(width, 0.0, self.model.max_opening))
        for name, a in self.model.gripper_joint_positions(width).items():
            pb.resetJointState(self.body, self.joint_index[name], a, physicsClientId=self.cid)
        self._width = width

    # ------------------------------------------------------------- kinematics
    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World pose (position, quaternion xyzw) of a link's URDF frame at the current joints."""
        i = self.link_index[link]
        if i == -1:
            p, o = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.cid)
            return np.array(p), np.array(o)
        s = pb.getLinkState(self.body, i, computeForwardKinematics=True, physicsClientId=self.cid)
        return np.array(s[4]), np.array(s[5])

    def fk(self, q=None) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose (position m, quaternion xyzw) at joints ``q`` (current joints if None).

        The arm is left at ``q``.
        """
        if q is not None:
            self.set_joints(q)
        return self.link_pose(TCP_LINK)

    def tcp_positions(self, qs) -> np.ndarray:
        """TCP positions (N, 3) at each row of joints ``qs`` (N, 6), in closed form.

        The UR5e's forward kinematics (``ur_analytic_ik``) in the frames read from the URDF
        (:meth:`_analytic_frames`), within 1e-7 m of :meth:`fk`; the arm is not moved.
        8 us a configuration against 57-76 us for :meth:`fk` through pybullet, which the
        swept clearance check called for every waypoint of every plan.
        """
        flange = self._flange_poses(qs)
        tcp = flange[:, :3, :3] @ self._tcp_in_flange[:3, 3] + flange[:, :3, 3]  # TCP in the UR base
        return tcp @ self._base[:3, :3].T + self._base[:3, 3]

    def _flange_poses(self, qs) -> np.ndarray:
        """(N, 4, 4) flange poses in the UR base at each row of joints ``qs``, in closed form."""
        qs = np.atleast_2d(np.asarray(qs, dtype=float))
        return np.array([self._analytic.forward_kinematics(*q) for q in qs]).reshape(-1, 4, 4)

    def joint_reach(self) -> np.ndarray:
        """Per arm joint, a bound (m) on how far any point of the links it moves lies from
        its axis, in every posture and gripper opening: ``r_j`` of (6,).

        A joint change ``dq`` then moves no point of the robot more than
        ``sum_j r_j |dq_j|`` (each joint turns every point after it by ``|dq_j|`` about its
        axis, on an arc at most ``r_j |dq_j|`` long; the arcs add up), which is what lets a
        measured clearance vouch for nearby postures (conservative advancement:
        :func:`~pickassist.executor_core.safety.sweep_steps`).

        The bound: a link's points lie within its radius (the farthest corner of its world
        bounding box from its URDF frame) of its frame's origin, and that origin within the
        frame-to-frame distances along the chain (fixed: every joint's axis passes through
        its child frame's origin) of joint ``j``'s axis.  Both gripper openings are taken.
        """
        if self._reach is not None:
            return self._reach.copy()
        cid, body = self.cid, self.body
        parent = {i: pb.getJointInfo(body, i, physicsClientId=cid)[16]
                  for i in range(pb.getNumJoints(body, physicsClientId=cid))}
        q_was, width_was = self._q.copy(), self._width
        reach = np.zeros(6)
        self.set_joints(HOME_Q)
        for width in (0.0, self.model.max_opening):
            self.set_gripper(width)
            origin = {i: np.array(pb.getLinkState(body, i, computeForwardKinematics=True,
                                                  physicsClientId=cid)[4]) for i in parent}
            for link in parent:
                lo, hi = (np.asarray(c) for c in pb.getAABB(body, link, physicsClientId=cid))
                corners = np.array(np.meshgrid(*zip(lo, hi))).reshape(3, -1).T
                radius = float(np.max(np.linalg.norm(corners - origin[link], axis=1)))
                along, i = 0.0, link  # frame-to-frame distance from the link up to each joint
                while i != -1:
                    if i in self.arm_joints:
                        j = self.arm_joints.index(i)
                        reach[j] = max(reach[j], along + radius)
                    if parent[i] == -1:
                        break
                    along += float(np.linalg.norm(origin[i] - origin[parent[i]]))
                    i = parent[i]
        self.set_gripper(width_was)
        self.set_joints(q_was)
        self._reach = reach
        return reach.copy()

    def jacobian(self) -> np.ndarray:
        """6x6 geometric Jacobian of the TCP (linear rows first) at the current joints."""
        states = pb.getJointStates(self.body, self.movable, physicsClientId=self.cid)
        qs = [s[0] for s in states]
        zeros = [0.0] * len(qs)
        jl, ja = pb.calculateJacobian(self.body, self.tcp, [0.0, 0.0, 0.0], qs, zeros, zeros,
                                      physicsClientId=self.cid)
        j = np.vstack([np.array(jl), np.array(ja)])
        return j[:, self._dof_of_arm]

    def _wrap(self, q: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Shift each angle by multiples of 2 pi to be nearest ``ref`` and inside the limits."""
        out = ref + (q - ref + np.pi) % (2 * np.pi) - np.pi
        lo, hi = self.limits.lower, self.limits.upper
        out = np.where(out > hi, out - 2 * np.pi, out)
        out = np.where(out < lo, out + 2 * np.pi, out)
        return out

    def ik(self, position, orientation=None, seed=None, pos_tol: float = 5e-3,
           rot_tol: float = np.radians(2.0), refine_tol: float = 2e-4,
           max_refine: int = 60, fast: bool = True, analytic: bool = True) -> IKResult:
        """Joint angles that put the TCP at ``position`` (and ``orientation``).

        Parameters
        ----------
        position : array_like, shape (3,)
            Wanted TCP position in the world (m).
        orientation : array_like, shape (4,), optional
            Wanted TCP orientation (x, y, z, w); position-only IK if omitted.
        seed : array_like, shape (6,), optional
            Start posture (current joints if omitted); the solution stays on its branch.
        pos_tol, rot_tol : float
            Acceptance tolerances (m, rad) for :attr:`IKResult.ok`.
        refine_tol : float
            Position error (m) the refinement aims for before stopping early.
        max_refine : int
            Maximum number of damped Gauss-Newton refinement steps.
        fast : bool
            First try the refinement alone from the seed (a few steps suffice when the
            seed is the previous waypoint's solution); pybullet's solver runs only if that
            does not converge.
        analytic : bool
            Solve a full pose in closed form (the default); False: numerically (the
            benchmark's peer).

        Returns
        -------
        IKResult
            The arm is left at the returned joints.
        """
        target = np.asarray(position, dtype=float)
        want_o = None if orientation is None else np.asarray(orientation, dtype=float)
        seed = self._q if seed is None else np.asarray(seed, dtype=float)
        # Re-stamped and re-timed plans repeat their waypoints: reuse a solution found for
        # the very same pose if it lies on the seed's branch.  Exactly the same: a key
        # quantised to 0.1 mm handed out solutions of poses up to 0.07 mm away, and at the
        # start of a move, where the waypoints of every candidate route crowd within a few
        # mm of each other, the plan check's finite differences read that as up to ~1 rad/s^2
        # of extra acceleration (moves refused at 5.02-5.9 against 5.0, then re-timed).
        key = (target.tobytes(), None if want_o is None else want_o.tobytes(), pos_tol, rot_tol, analytic)
        hit = self._ik_cache.get(key)
        if hit is not None and np.max(np.abs(hit.q - seed)) < 0.5:
            self.set_joints(hit.q)
            return hit
        r = self._ik_solve(target, want_o, seed, pos_tol, rot_tol, refine_tol, max_refine, fast, analytic)
        if len(self._ik_cache) > 20000:
            self._ik_cache.clear()
        self._ik_cache[key] = r
        return r

    def ik_chain(self, positions, orientations, seed, pos_tol: float = 5e-3,
                 rot_tol: float = np.radians(2.0), numeric: bool = True
                 ) -> tuple[np.ndarray, tuple[int, IKResult] | None]:
        """IK of a sequence of poses, each seeded by the solution before it (the first by
        ``seed``): the solutions :meth:`ik` gives called pose by pose, with its cache.

        The closed-form solutions are checked all at once afterwards, by the closed-form
        forward kinematics (:meth:`tcp_positions`' frames, within 1e-7 m of :meth:`fk`),
        instead of a pybullet round trip per pose: a joint path of a move or a plan
        (``timing.path_joints``, the plan check's reach) costs ~1.6x less
        (``bench_ik.py``: 94 against 151 us a pose).  A pose without a
        closed-form solution is solved numerically by :meth:`ik` (``numeric``; else it
        fails, with an infinite error: the numerical solver's 10-15 ms a pose is not
        worth it for a check that may be skipped).

        Returns
        -------
        (qs, failed)
            ``qs`` (N, 6), the solutions; ``failed`` None, or (index, IKResult) of the first
            pose not solved within the tolerances, with ``qs`` then the ones before it.
            The arm is left at the last solution.
        """
        ps = np.asarray(positions, dtype=float)
        os_ = np.asarray(orientations, dtype=float)
        n = len(ps)
        qs = np.empty((n, 6))
        pending: list[tuple[int, tuple]] = []  # closed-form solutions to check, and their cache keys
        prev = np.asarray(seed, dtype=float)
        failed = None
        for i in range(n):
            key = (ps[i].tobytes(), os_[i].tobytes(), pos_tol, rot_tol, True)
            hit = self._ik_cache.get(key)
            if hit is not None and np.max(np.abs(hit.q - prev)) < 0.5:
                r = hit
            else:
                q = self._ik_analytic(ps[i], os_[i], prev)
                if q is not None:
                    qs[i] = prev = q
                    pending.append((i, key))
                    continue
                if not numeric:
                    failed = (i, IKResult(prev.copy(), np.inf, np.inf, False))
                    break
                r = self.ik(ps[i], os_[i], seed=prev, pos_tol=pos_tol, rot_tol=rot_tol)
            if not r.ok:
                failed = (i, r)
                break
            qs[i] = prev = r.q
        if pending:
            idx = np.array([i for i, _ in pending])
            pe, oe = self._pose_errors(qs[idx], ps[idx], os_[idx])
            if len(self._ik_cache) > 20000:
                self._ik_cache.clear()
            for (i, key), e_p, e_o in zip(pending, pe, oe):
                r = IKResult(qs[i].copy(), float(e_p), float(e_o), bool(e_p <= pos_tol and e_o <= rot_tol))
                self._ik_cache[key] = r
                if not r.ok and (failed is None or i < failed[0]):
                    failed = (i, r)
        if failed is not None:
            qs = qs[:failed[0]]
        if len(qs):
            self.set_joints(qs[-1])
        return qs, failed

    def _pose_errors(self, qs, positions, orientations) -> tuple[np.ndarray, np.ndarray]:
        """Position (m) and orientation (rad) errors of the TCP at joints ``qs`` (N, 6) from
        the wanted poses, in closed form."""
        tcp = self._base @ self._flange_poses(qs) @ self._tcp_in_flange  # world <- TCP
        pe = np.linalg.norm(tcp[:, :3, 3] - positions, axis=1)
        want = np.array([_mat(o) for o in orientations])
        # the chord: |R - W|_F = 2 sqrt(2) sin(angle / 2) (well conditioned near 0)
        chord = np.linalg.norm(tcp[:, :3, :3] - want, axis=(1, 2)) / (2.0 * np.sqrt(2.0))
        return pe, 2.0 * np.arcsin(np.clip(chord, 0.0, 1.0))

    def _ik_solve(self, target, want_o, seed, pos_tol, rot_tol, refine_tol, max_refine, fast, analytic):
        if want_o is not None and analytic:
            q = self._ik_analytic(target, want_o, seed)
            if q is not None:
                p, o = self.fk(q)
                pe, oe = float(np.linalg.norm(p - target)), quat_angle(o, want_o)
                return IKResult(q, pe, oe, bool(pe <= pos_tol and oe <= rot_tol))
        if fast:
            # a near seed (the previous waypoint) converges in a few damped Newton steps
            q = self._refine(seed.copy(), target, want_o, refine_tol, 12, seed)
            p, o = self.fk(q)
            pe = float(np.linalg.norm(p - target))
            oe = 0.0 if want_o is None else quat_angle(o, want_o)
            if pe <= refine_tol * 2 and oe <= min(rot_tol, 0.01):
                return IKResult(q, pe, oe, bool(pe <= pos_tol and oe <= rot_tol))
        self.set_joints(seed)
        n = len(self.movable)
        lower = [-10.0] * n
        upper = [10.0] * n
        ranges = [20.0] * n
        rest = [0.0] * n
        for k, d in enumerate(self._dof_of_arm):
            lower[d], upper[d] = float(IK_LOWER[k]), float(IK_UPPER[k])
            ranges[d] = float(IK_UPPER[k] - IK_LOWER[k])
            rest[d] = float(seed[k])
        kw = dict(lowerLimits=lower, upperLimits=upper, jointRanges=ranges, restPoses=rest,
                  maxNumIterations=100, residualThreshold=1e-5, physicsClientId=self.cid)
        if want_o is not None:
            sol = pb.calculateInverseKinematics(self.body, self.tcp, target.tolist(),
                                                want_o.tolist(), **kw)
        else:
            sol = pb.calculateInverseKinematics(self.body, self.tcp, target.tolist(), **kw)
        q = self._wrap(np.array([sol[d] for d in self._dof_of_arm]), seed)
        if not np.all(np.isfinite(q)):
            q = seed.copy()
        q = self._refine(q, target, want_o, refine_tol, max_refine, seed)
        p, o = self.fk(q)
        pe = float(np.linalg.norm(p - target))
        oe = 0.0 if want_o is None else quat_angle(o, want_o)
        return IKResult(q, pe, oe, bool(pe <= pos_tol and oe <= rot_tol))

    def _ik_analytic(self, target, want_o, seed) -> np.ndarray | None:
        """The closed-form solution nearest ``seed`` (largest joint change), None if none.

        Each solution's angles are shifted by multiples of 2 pi towards the seed within
        the joint limits (:meth:`_wrap`); one still outside the limits is not taken.
        """
        flange = self._base_inv @ _pose_matrix(target, want_o) @ self._tcp_in_flange_inv
        sols = self._analytic.inverse_kinematics(np.ascontiguousarray(flange))
        if not sols:
            return None
        q = self._wrap(np.array(sols, dtype=float), seed)  # all solutions at once (broadcast)
        lo, hi = self.limits.lower, self.limits.upper
        fine = np.isfinite(q).all(axis=1) & (q >= lo).all(axis=1) & (q <= hi).all(axis=1)
        if not fine.any():
            return None
        q = q[fine]
        return q[int(np.argmin(np.abs(q - seed).max(axis=1)))]

    def _refine(self, q, target, want_o, tol, steps, seed) -> np.ndarray:
        lam = 0.02
        best_q, best_err = q.copy(), np.inf
        for _ in range(steps):
            p, o = self.fk(q)
            e_p = target - p
            if want_o is not None:
                e_r = _rot_log(_mat(want_o) @ _mat(o).T)
                e = np.concatenate([e_p, e_r * 0.2])  # 0.2 m/rad: 1 degree ~ 3.5 mm
                jac = self.jacobian()
                jac = np.vstack([jac[:3], jac[3:] * 0.2])
            else:
                e = e_p
                jac = self.jacobian()[:3]
            err = float(np.linalg.norm(e_p)) + (0.0 if want_o is None else 0.2 * float(np.linalg.norm(e_r)))
            if err < best_err:
                best_q, best_err = q.copy(), err
            if err < tol:
                break
            # DLS step  dq = J^T (J J^T + lambda^2 I)^-1 e
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam**2 * np.eye(jac.shape[0]), e)
            if want_o is None:
                # null-space pull towards the seed keeps the branch (I - J+ J)(seed - q)
                jp = np.linalg.pinv(jac)
                dq = dq + (np.eye(6) - jp @ jac) @ (0.1 * (seed - q))
            step = np.linalg.norm(dq)
            if step > 0.3:
                dq *= 0.3 / step
            q = np.clip(q + dq, self.limits.lower, self.limits.upper)
        self.set_joints(best_q)
        return best_q

    # -------------------------------------------------------------- clearance
    def clearance(self, others: dict, max_distance: float = 0.1, skip_links=()) -> dict:
        """Smallest distance (m) between the robot and each of some other bodies.

        Parameters
        ----------
        others : dict of str to int
            Name -> pybullet body id (in this client) of each obstacle.
        max_distance : float
            Distances beyond this are reported as ``max_distance`` (pybullet
            ``getClosestPoints`` only looks that far).
        skip_links : dict of str to set of str, optional
            Per obstacle name, robot link names not to check (the base stands on the table).

        Returns
        -------
        dict of str to tuple
            Name -> ``(distance, robot link name)``; negative distance is penetration.
        """
        names = self._link_names
        skip_links = dict(skip_links) if skip_links else {}
        out = {}
        for name, body in others.items():
            pts = pb.getClosestPoints(self.body, body, max_distance, physicsClientId=self.cid)
            skip = {self.link_index[s] for s in skip_links.get(name, ())}
            best = (max_distance, None)
            for pt in pts:
                if pt[3] in skip:
                    continue
                if pt[8] < best[0]:
                    best = (float(pt[8]), names.get(pt[3]))
            out[name] = best
        return out


    def self_collision_pairs(self) -> list[tuple[str, str]]:
        """The link pairs the self check tests (proximal link first), derived once per
        arm from the model: :func:`~pickassist.robot.self_collision.checked_pairs`."""
        names = self._link_names
        return [(names[a], names[b]) for a, b in self._self_setup()["pairs"]]

    def _self_setup(self) -> dict:
        """The checked pairs, their reach bounds (:meth:`pair_reach`) and the distances
        last measured, once per arm."""
        if self._self is None:
            pairs = checked_pairs(self)
            self._self = {"pairs": pairs, "rho": self.pair_reach(pairs), "memory": {}}
        return self._self

    def pair_reach(self, pairs) -> np.ndarray:
        """Per link pair ``(a, b)`` (indices, ``a`` proximal) and arm joint ``j``, a bound
        (m) on how far any point of ``b`` lies from ``j``'s axis, zero for the joints that
        move both links or neither: (P, 6).

        A joint change ``dq`` then changes the pair's distance by at most
        ``sum_j rho_j |dq_j|``: in ``a``'s frame only the joints between the two links
        move ``b``, each point of ``b`` on an arc at most ``rho_j |dq_j|`` long about joint
        ``j``'s axis (:meth:`joint_reach`'s argument, for ``b``'s points alone: ``rho_j <=
        r_j``).  ``rho_j``: the frame-to-frame distances along the chain from joint ``j``
        to ``b``'s frame (fixed: every joint's axis passes through its child frame's
        origin) plus ``b``'s radius about its frame's origin, plus 1 mm.
        """
        cid, body = self.cid, self.body
        parent = {i: pb.getJointInfo(body, i, physicsClientId=cid)[16]
                  for i in range(pb.getNumJoints(body, physicsClientId=cid))}
        q_was = self._q.copy()
        self.set_joints(HOME_Q)
        origin = {i: np.array(pb.getLinkState(body, i, computeForwardKinematics=True,
                                              physicsClientId=cid)[4]) for i in parent}
        self.set_joints(q_was)
        rho = np.zeros((len(pairs), 6))
        for k, (a, b) in enumerate(pairs):
            pts, rad = shape_points(self, b)
            along, i = float(np.max(np.linalg.norm(pts, axis=1) + rad)) + 1e-3, b
            between = set(self._moved_by(b)) - set(self._moved_by(a))
            while i != -1:
                if i in between:
                    rho[k, self.arm_joints.index(i)] = along
                along += float(np.linalg.norm(origin[i] - origin[parent[i]])) if parent[i] != -1 else 0.0
                i = parent[i]
        return rho

    def _moved_by(self, link: int) -> list[int]:
        """The arm joints in a link's chain (their indices)."""
        out = []
        while link != -1:
            if link in self.arm_joints:
                out.append(link)
            link = pb.getJointInfo(self.body, link, physicsClientId=self.cid)[16]
        return out

    def self_clearance(self, max_distance: float = 0.1, exact_below: float | None = None
                       ) -> tuple[float, tuple[str, str] | None]:
        """Smallest distance (m) between two links of the robot that may collide (the pairs
        of :meth:`self_collision_pairs`), at the current joints and opening.

        Each pair's distance last measured at this opening bounds it from below at the
        current joints (:meth:`pair_reach`); a pair whose bound is under ``exact_below``
        is measured (pybullet's ``getClosestPoints``), the others' bounds stand for their
        distances.  So every pair nearer than ``exact_below`` is measured.

        Parameters
        ----------
        max_distance : float
            Distances beyond this are reported as ``max_distance``.
        exact_below : float, optional
            Default ``max_distance``.

        Returns
        -------
        (distance, pair)
            ``pair`` the two link names (proximal first) when ``distance`` was measured,
            None for a bound or ``max_distance``; a negative distance is penetration.
        """
        s = self._self_setup()
        exact_below = max_distance if exact_below is None else min(exact_below, max_distance)
        mem = s["memory"].get(self._width)
        if mem is None:
            if len(s["memory"]) > 16:
                s["memory"].clear()
            n = len(s["pairs"])
            mem = s["memory"][self._width] = (np.zeros((n, 6)), np.full(n, -np.inf))
        qs, ds = mem
        q = self._q
        lower = ds - np.einsum("ij,ij->i", np.abs(q - qs), s["rho"])
        measured = np.flatnonzero(lower < exact_below).tolist()
        pairs, body, cid = s["pairs"], self.body, self.cid
        for k in measured:
            a, b = pairs[k]
            pts = pb.getClosestPoints(body, body, PROBE, linkIndexA=a, linkIndexB=b, physicsClientId=cid)
            lower[k] = ds[k] = min([p[8] for p in pts], default=PROBE)
            qs[k] = q
        k = int(np.argmin(lower))
        least = float(lower[k])
        if least >= max_distance:
            return max_distance, None
        a, b = pairs[k]
        return least, ((self._link_names[a], self._link_names[b]) if k in measured else None)


def box_body(client: int, box: Box, rgba=(0.6, 0.5, 0.4, 1.0), collision: bool = True) -> int:
    """Create a static pybullet box for a :class:`~pickassist.geometry.Box`."""
    half = (np.asarray(box.size, float) / 2.0).tolist()
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client) if collision else -1
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=list(rgba), physicsClientId=client)
    orn = pb.getQuaternionFromEuler((0.0, 0.0, float(box.yaw)))
    return pb.createMultiBody(0.0, col, vis, np.asarray(box.center, float).tolist(), orn,
                              physicsClientId=client)

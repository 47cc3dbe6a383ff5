"""Joint-space trajectory following with blending and catch-up, as a pure stepped class.

The executor turns each accepted plan into a joint trajectory (the inverse-kinematics
solution of every waypoint, see :func:`~pickassist.executor_core.safety.check_plan`) and
follows it with feed-forward plus proportional feedback, saturated at the joint limits:

    e     = q_ref(t) - q
    v_des = qdot_ref(t) + sign(e) min(K_p |e|, sqrt(2 a_max |e|))
    v_cmd = v_des * min(1, min_j v_max,j / |v_des,j|)             (speed limit, same direction)
    qdot <- qdot + clip(v_cmd - qdot) with |dv_j| <= a_max,j dt   (acceleration limit)
    q    <- q + qdot dt

When the arm lags behind the reference (it started late, or a new plan jumped ahead)
the feedback term raises the speed above the plan's, up to the joint limits: the paper's
robot "sped up to catch up" (Qian et al., as quoted in issue 4).  A newer plan is blended in over
``blend_s`` seconds with the minimum-jerk weight s:

    q_ref(t) = (1 - s) q_old(t) + s q_new(t),    s = 10 u^3 - 15 u^4 + 6 u^5,

so the reference stays continuous.  :meth:`JointFollower.stop` decelerates to rest at the
acceleration limits (the watchdog's smooth stop and the protective stop).
"""

from __future__ import annotations

import bisect
import copy
from dataclasses import dataclass

import numpy as np

__all__ = ["FollowerConfig", "JointFollower", "JointTrajectory"]


@dataclass(frozen=True)
class JointTrajectory:
    """Piecewise-linear joint trajectory (the path the safety sweep checked).

    Attributes
    ----------
    times_ns : ndarray int64 (N,)
    q : ndarray (N, 6)
    gripper : ndarray (N,) or None
    """

    times_ns: np.ndarray
    q: np.ndarray
    gripper: np.ndarray | None = None

    @property
    def end_ns(self) -> int:
        return int(self.times_ns[-1])

    def __post_init__(self):
        # the times as Python ints, for sample() (numpy scalars cost ~10x in its arithmetic)
        object.__setattr__(self, "_t", [int(v) for v in self.times_ns])

    def sample(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Reference position and velocity (rad, rad/s) at ``t_ns`` (held at the ends)."""
        t = self._t
        if len(t) == 1 or t_ns <= t[0]:
            return self.q[0].copy(), np.zeros(6)
        if t_ns >= t[-1]:
            return self.q[-1].copy(), np.zeros(6)
        k = bisect.bisect_right(t, t_ns) - 1
        dt = (t[k + 1] - t[k]) * 1e-9
        u = (t_ns - t[k]) * 1e-9 / dt
        dq = self.q[k + 1] - self.q[k]
        return self.q[k] + u * dq, dq / dt

    def gripper_at(self, t_ns: int) -> float | None:
        if self.gripper is None:
            return None
        return float(np.interp(t_ns, self.times_ns.astype(float), self.gripper))


@dataclass(frozen=True)
class FollowerConfig:
    """Gains and limits of the follower."""

    kp: float = 4.0
    """Feedback gain (1/s)."""
    blend_s: float = 0.3
    """Blend time into a newer plan (s)."""
    velocity_fraction: float = 1.0
    """Fraction of the URDF velocity limits the follower may use when catching up."""
    acceleration_fraction: float = 1.0
    settle_tol: float = 0.01
    """Joint error (rad, max norm) under which a finished trajectory counts as reached."""
    rest_speed: float = 0.01
    """Joint speed (rad/s, max norm) under which the arm counts as at rest."""


class JointFollower:
    """Follows joint trajectories within velocity and acceleration limits.

    Parameters
    ----------
    q0 : array_like (6,)
        Start joints.
    v_max, a_max : array_like (6,)
        Joint velocity and acceleration limits (rad/s, rad/s^2), from the URDF.
    config : FollowerConfig
    """

    def __init__(self, q0, v_max, a_max, config: FollowerConfig | None = None):
        self.cfg = config or FollowerConfig()
        self.q = np.asarray(q0, dtype=float).copy()
        self.qd = np.zeros(6)
        self.v_max = np.asarray(v_max, float) * self.cfg.velocity_fraction
        self.a_max = np.asarray(a_max, float) * self.cfg.acceleration_fraction
        self.traj: JointTrajectory | None = None
        self._old: JointTrajectory | None = None
        self._blend_t0: int | None = None
        self.stopping = False
        self.last_t_ns: int | None = None
        self.lag = 0.0
        """Joint error to the reference (rad, max norm) at the last step."""
        self._v_ref: np.ndarray | None = None  # the reference speed at the last step
        self._two_a_max = 2.0 * self.a_max
        self.generation = 0
        """Counts the commands (follow, stop, hold): a check made for the follower as it
        was holds only while this is unchanged."""

    # ------------------------------------------------------------------ commands
    def follow(self, traj: JointTrajectory, now_ns: int, from_rest: bool = False) -> None:
        """Follow ``traj`` from now on, blending from the current reference.

        ``from_rest``: ``traj`` starts at rest where the arm is (the executor's own moves,
        and a plan behind the move from the arm to its start),
        so if the reference is at rest too (no trajectory, or the last one has ended) it is
        followed from its start without a blend: blended in from a held reference, a 0.5 s
        move lagged 0.06 rad behind its own start (the blend's weight still rising) and
        took 0.5 s more to settle.  The arm's last few mrad onto the old end are left to
        the feedback.  A stop (:meth:`stop`) the arm has come to rest from counts as a
        reference at rest: a move after it (the put-down's carry after the fetch's stop)
        was blended in from a held reference.
        """
        ref_at_rest = self.traj is None or (now_ns >= self.traj.end_ns and self._old is None)
        if (from_rest and ref_at_rest and (not self.stopping or self.at_rest)
                and float(np.max(np.abs(traj.q[0] - self.q))) < self.cfg.settle_tol):
            self._old, self._blend_t0 = None, None
        elif self.traj is not None and not self.stopping:
            self._old, self._blend_t0 = self.traj, int(now_ns)
        else:
            # start from where the arm is: a held reference at the current joints
            self._old = JointTrajectory(np.array([int(now_ns)], dtype=np.int64), self.q[None].copy())
            self._blend_t0 = int(now_ns)
        self.traj = traj
        self.stopping = False
        self.generation += 1

    def follow_on(self, traj: JointTrajectory, now_ns: int) -> None:
        """Follow ``traj`` from now on without a blend: it starts where the arm is, on its
        course at its speed (an own move timed from the arm's speed,
        ``time_path(start_speed=...)``).  Blended in from the trajectory it replaces, whose
        reference goes on elsewhere, such a move ran 0.04-0.08 rad behind its own
        reference (replayed hand-overs; 0.01-0.02 unblended)."""
        self._old, self._blend_t0 = None, None
        self.traj = traj
        self.stopping = False
        self.generation += 1

    def stop(self) -> None:
        """Decelerate to rest at the acceleration limits and hold there."""
        self.generation += 1
        self.stopping = True
        self.traj = None
        self._old = None

    def hold(self) -> None:
        """Drop any trajectory and hold the current joints (the arm must be at rest)."""
        self.generation += 1
        self.traj = None
        self._old = None
        self.stopping = False

    def copy(self) -> "JointFollower":
        """An independent follower in the same state (to simulate ahead): its own joints,
        speeds and counters; the trajectories, never written once made, are shared."""
        other = copy.copy(self)
        other.q, other.qd = self.q.copy(), self.qd.copy()
        return other

    # -------------------------------------------------------------------- queries
    @property
    def speed_scale(self) -> float:
        """Commanded speed over the reference speed at the last step (>1: catching up)."""
        if self._v_ref is None:
            return 1.0
        ref_speed = float(np.linalg.norm(self._v_ref))
        return float(np.linalg.norm(self.qd)) / ref_speed if ref_speed > 1e-6 else 1.0

    @property
    def at_rest(self) -> bool:
        return float(np.max(np.abs(self.qd))) < self.cfg.rest_speed

    def moves_after(self, t_ns: int) -> bool:
        """The arm moves, or its reference still will after ``t_ns``: a trajectory not yet
        ended or a blend from the last one not yet over, whatever the arm's speed now (an
        own move just started from rest, its reference 20 ms ahead; a plan that holds
        still, then moves)."""
        if not self.at_rest:
            return True
        if self.traj is None:
            return False
        blending = self._old is not None and self._blend_t0 is not None \
            and t_ns < self._blend_t0 + int(self.cfg.blend_s * 1e9)
        return t_ns < self.traj.end_ns or blending

    def reference(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Blended reference position and velocity at ``t_ns``."""
        q_new, v_new = self.traj.sample(t_ns)
        if self._old is None or self._blend_t0 is None:
            return q_new, v_new
        u = (t_ns - self._blend_t0) * 1e-9 / max(self.cfg.blend_s, 1e-9)
        if u >= 1.0:
            self._old = None
            return q_new, v_new
        s = u**3 * (10.0 - 15.0 * u + 6.0 * u**2) if u > 0.0 else 0.0  # min_jerk(u), on a float
        q_old, v_old = self._old.sample(t_ns)
        return (1.0 - s) * q_old + s * q_new, (1.0 - s) * v_old + s * v_new

    def reached(self, t_ns: int) -> bool:
        """True once the trajectory has ended and the arm is within ``settle_tol`` of its
        last point (it may still be creeping onto it)."""
        if self.traj is None:
            return self.at_rest
        return t_ns >= self.traj.end_ns and float(np.max(np.abs(self.traj.q[-1] - self.q))) < self.cfg.settle_tol

    def done(self, t_ns: int) -> bool:
        """True once the trajectory has ended and the arm has settled on its last point."""
        if self.traj is None:
            return self.at_rest
        if t_ns < self.traj.end_ns:
            return False
        err = float(np.max(np.abs(self.traj.q[-1] - self.q)))
        return err < self.cfg.settle_tol and self.at_rest

    # ----------------------------------------------------------------------- step
    def step(self, t_ns: int) -> np.ndarray:
        """Advance to time ``t_ns``; returns the new joint positions."""
        if self.last_t_ns is None:
            self.last_t_ns = int(t_ns)
            return self.q.copy()
        dt = (int(t_ns) - self.last_t_ns) * 1e-9
        self.last_t_ns = int(t_ns)
        if dt <= 0:
            return self.q.copy()
        if self.traj is None:
            v_des = np.zeros(6)  # stop / hold
            self.lag, self._v_ref = 0.0, None
            if not self.stopping and np.all(np.abs(self.qd) <= self.a_max * dt):
                self.qd[:] = 0.0  # within one step's deceleration of rest: hold exactly
                return self.q.copy()
        else:
            q_ref, v_ref = self.reference(int(t_ns))
            err = q_ref - self.q
            abs_err = np.abs(err)
            # feedback K_p e, but never faster than what can still stop within |e| at the
            # acceleration limit:  |v_fb| <= sqrt(2 a_max |e|)  (no overshoot when catching up)
            fb = np.sign(err) * np.minimum(self.cfg.kp * abs_err, np.sqrt(self._two_a_max * abs_err))
            v_des = v_ref + fb
            self.lag = float(abs_err.max())
        # speed limit, keeping the direction: v * min(1, min_j vmax_j / |v_j|)
        over = float((np.abs(v_des) / self.v_max).max())
        if over > 1.0:
            v_des = v_des / over
        # acceleration limit on the change of velocity
        dv = v_des - self.qd
        ratio = float((np.abs(dv) / (self.a_max * dt)).max())
        if ratio > 1.0:
            dv = dv / ratio
        self.qd = self.qd + dv
        self.q = self.q + self.qd * dt
        # (speed_scale, from these, only when asked)
        self._v_ref = v_ref if self.traj is not None else None
        return self.q.copy()

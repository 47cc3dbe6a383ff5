"""Time-optimal moves of the TCP along a straight line or a path of lines with rounded
corners (:mod:`~pickassist.executor_core.tcp_path`), timed by TOPP-RA.

The executor's own moves (pick-up, meeting the hand, retreat, home) go in straight lines
of the TCP, through rounded corners where they have via points.  Their joint path is
fixed by the TCP path, so only its timing is free: the
fastest one within the joint limits is a time-optimal path parameterization (TOPP),
solved here by TOPP-RA (Pham & Pham, "A New Approach to Time-Optimal Path
Parameterization Based on Reachability Analysis", IEEE T-RO 34(3), 2018) through the
``toppra`` library.  The path q(s), s in [0, 1], is the cubic spline through inverse-
kinematics solutions every ``step_m`` along the TCP path; the constraints are

    |q_j'(s) s_dot|                        <= f v_max,j      (joint speed)
    |q_j''(s) s_dot^2 + q_j'(s) s_ddot|    <= f a_max,j      (joint acceleration)
    D s_dot                                <= v_tcp          (TCP speed, D the path's length)

the last as an extra path coordinate ``D s`` with only a speed limit.  The result rests
at both ends and has piecewise-constant path acceleration, the trapezoid of Universal
Robots' own ``movel``.

Measured against the minimum-jerk timing it replaces (T = max(0.5 s, D / 0.4 m/s,
1.875 dq / (0.7 v_max), sqrt(5.77 dq / (0.7 a_max)))), on the moves of a hand-over cell
run (OHTH_screwdriver seed 0): approach 0.90 -> 0.70 s, descend 0.71 -> 0.54 s, lift
0.78 -> 0.59 s, meeting the hand 1.26 -> 1.00 s, at f = 0.85; 30-40 ms of computing
per move.
"""

from __future__ import annotations

import functools
import logging

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint

from pickassist.executor_core.tcp_path import TcpPath

toppra.setup_logging("WARNING")

__all__ = ["joint_segment", "path_joints", "path_leg", "straight_leg", "time_path"]

_FREE = 1e6
"""A limit that never binds (the path parameter's own speed and acceleration)."""


def _hold(t0_ns: int, dt_s: float) -> np.ndarray:
    """The times of a move that goes nowhere: two waypoints one sample apart."""
    return int(t0_ns) + np.array([0, int(dt_s * 1e9)], dtype=np.int64)


def straight_leg(arm, q0, p0, p1, o0, o1, t0_ns: int, v_max: float, a_max: float,
                 tcp_speed: float, dt_s: float = 0.02, step_m: float = 0.01,
                 step_rad: float = 0.05):
    """The fastest rest-to-rest straight-line move of the TCP from pose 0 to pose 1.

    Parameters
    ----------
    arm : UR5eArm
        Its inverse kinematics gives the joint path (the arm is left at the last solution).
    q0 : array_like (6,)
        Joints at pose 0 (the IK seed of the first point).
    p0, p1 : array_like (3,)
        TCP positions (m).
    o0, o1 : array_like (4,)
        TCP orientations (x, y, z, w), slerped along the line.
    t0_ns : int
        Time of the start.
    v_max, a_max : float
        Joint speed and acceleration limits the timing keeps (rad/s, rad/s^2).
    tcp_speed : float
        TCP speed limit (m/s).
    dt_s : float
        Sample interval of the returned waypoints.
    step_m, step_rad : float
        Largest TCP step (m) and joint step (rad) between the IK points of the path.

    Returns
    -------
    (times_ns, positions, orientations) or None
        Waypoints on the line (the poses themselves, not forward kinematics of the spline)
        with their times; None if a point of the line has no IK solution or TOPP-RA finds
        no parameterization (the caller's checks then report the move's fault).
    """
    return path_leg(arm, q0, TcpPath([p0, p1], [o0, o1]), t0_ns, v_max, a_max, tcp_speed,
                    dt_s=dt_s, step_m=step_m, step_rad=step_rad)


def path_leg(arm, q0, path: TcpPath, t0_ns: int, v_max: float, a_max: float,
             tcp_speed: float, dt_s: float = 0.02, step_m: float = 0.01,
             step_rad: float = 0.05):
    """The fastest rest-to-rest move of the TCP along ``path`` (a line, or legs whose
    corners are rounded: :class:`~pickassist.executor_core.tcp_path.TcpPath`).

    As :func:`straight_leg`, whose parameters these are, with the line replaced by the
    path; ``D s`` of the TCP speed constraint is the arc length.  Through a rounded corner
    the path speed is bounded only by the joint accelerations the curve's turn needs.
    It is :func:`path_joints` then :func:`time_path`.
    """
    joints = path_joints(arm, q0, path, step_m=step_m, step_rad=step_rad)
    if joints is None:
        return None
    return time_path(path, *joints, t0_ns, v_max, a_max, tcp_speed, dt_s=dt_s)


def path_joints(arm, q0, path: TcpPath, step_m: float = 0.01, step_rad: float = 0.05):
    """The joint path of ``path``: IK solutions at path fractions ``ss`` (0 to 1), no two
    more than ``step_m`` of the TCP or ``step_rad`` of a joint apart.

    Returns
    -------
    (ss, qs) or None
        ``ss`` (N,) and the joints (N, 6), the first row ``q0``; None if a point of the
        path has no IK solution.  The arm is left at the last solution.
    """
    q0 = np.asarray(q0, float)
    r_end = arm.ik(path.position(1.0), path.orientation(1.0), seed=q0)
    if not r_end.ok:
        return None
    span = float(np.max(np.abs(r_end.q - q0)))
    if span < 1e-4 and path.length < 1e-4:  # nowhere to go
        return np.array([0.0, 1.0]), np.vstack([q0, r_end.q])
    n = max(3, int(np.ceil(max(path.length / step_m, span / step_rad))) + 1)
    ss = np.linspace(0.0, 1.0, n)
    qs, failed = arm.ik_chain(path.position(ss[1:]), path.orientation(ss[1:]), q0)
    if failed is not None:
        return None
    return ss, np.vstack([q0[None], qs])


def path_tail_joints(arm, path: TcpPath, q_end, tail_m: float, step_m: float = 0.01):
    """The joint path of ``path``'s last ``tail_m`` (m), solved backwards from its end's
    IK solution ``q_end``, every ``step_m`` of the TCP: (positions (N, 3), joints (N, 6)),
    first row the end; None if a point has no closed-form IK solution (the whole path's
    solution, numerical where it must be, then says) or the path has no length.

    A route that ends beside the box is refused near its end: sweeping this tail before
    :func:`path_joints` solves the whole path costs ~10 IK solutions instead of ~100.
    """
    n = int(np.ceil(min(path.length, tail_m) / step_m))
    if n < 1 or path.length < 1e-6:
        return None
    ss = np.clip(1.0 - np.arange(1, n + 1) * (step_m / path.length), 0.0, 1.0)
    qs, failed = arm.ik_chain(path.position(ss), path.orientation(ss), q_end, numeric=False)
    if failed is not None:
        return None
    return path.position(np.concatenate([[1.0], ss])), np.vstack([np.asarray(q_end, float)[None], qs])


@functools.lru_cache(maxsize=16)
def _constraints(v_max: float, a_max: float, tcp_speed: float) -> tuple:
    """TOPP-RA's velocity and acceleration constraints on :func:`time_path`'s coordinates
    (the joints, the TCP's arc length, s).  They hold only the limits, and building them
    formats the limit arrays into strings (toppra's debug messages, at any log level):
    2 ms of each own move's 30-40 ms, built once per limits instead."""
    v_lim = np.array([v_max] * 6 + [tcp_speed, _FREE])
    a_lim = np.array([a_max] * 6 + [_FREE, _FREE])
    return (toppra.constraint.JointVelocityConstraint(np.column_stack([-v_lim, v_lim])),
            toppra.constraint.JointAccelerationConstraint(np.column_stack([-a_lim, a_lim])))


def time_path(path: TcpPath, ss: np.ndarray, qs: np.ndarray, t0_ns: int, v_max: float,
              a_max: float, tcp_speed: float, dt_s: float = 0.02, start_speed: float = 0.0):
    """TOPP-RA's timing of the joint path ``(ss, qs)`` of ``path`` (:func:`path_joints`):
    (times_ns, positions, orientations) every ``dt_s``, or None if it finds none.

    ``start_speed``: the TCP's speed (m/s) along the path at its start (0: from rest), the
    path parameter's rate ``s_dot(0) = v / length`` (``s`` is the arc length's fraction).
    """
    length = path.length
    if len(ss) == 2 and float(np.max(np.abs(qs[-1] - qs[0]))) < 1e-4 and length < 1e-4:
        return _hold(t0_ns, dt_s), np.vstack([path.position(0.0), path.position(1.0)]), \
            np.vstack([path.orientation(0.0), path.orientation(1.0)])
    # path coordinates: the joints, the TCP's arc length along the path, s itself
    coords = np.column_stack([qs, length * ss, ss])
    spline = toppra.SplineInterpolator(ss, coords)
    problem = toppra.algorithm.TOPPRA(list(_constraints(float(v_max), float(a_max), float(tcp_speed))),
                                      spline, parametrizer="ParametrizeConstAccel")
    toppra_log = logging.getLogger("toppra")
    level = toppra_log.level
    if start_speed > 0.0:  # a start too fast for the path is an answer the caller handles
        toppra_log.setLevel(logging.ERROR)
    try:
        timed = problem.compute_trajectory(start_speed / length if length > 0.0 else 0.0, 0.0)
    finally:
        toppra_log.setLevel(level)
    if timed is None:
        return None
    duration = float(timed.duration)
    k = max(2, int(np.ceil(duration / dt_s)) + 1)
    ts = np.linspace(0.0, duration, k)
    s = np.clip(timed(ts)[:, 7], 0.0, 1.0)
    s[0], s[-1] = 0.0, 1.0
    s = np.maximum.accumulate(s)  # the path is travelled forwards only
    times = int(t0_ns) + np.round(ts * 1e9).astype(np.int64)
    return times, path.position(s), path.orientation(s)


def joint_segment(q0, q1, t0_ns: int, v_max: float, a_max: float, dt_s: float = 0.02):
    """The fastest rest-to-rest move along the straight joint-space line from q0 to q1.

    On q(s) = q0 + s (q1 - q0) the path speed and acceleration are bounded by the joint
    that moves most, s_dot <= v_max / max|dq| and s_ddot <= a_max / max|dq|, so the
    time-optimal profile is the trapezoid (or the triangle, when the top speed is never
    reached) with those bounds:

        T = 1 / s_dot_max + s_dot_max / s_ddot_max     if s_dot_max^2 / s_ddot_max < 1
        T = 2 / sqrt(s_ddot_max)                       otherwise

    Closed form, not TOPP-RA: on this path both give the same duration (0.775 s for a
    0.6 rad move at 4 rad/s^2), and TOPP-RA took 13-18 ms of the control loop, at the
    moment a first plan is taken.

    Returns
    -------
    times_ns : ndarray int64 (N,)
    q : ndarray (N, 6)
    """
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    span = float(np.max(np.abs(q1 - q0)))
    if span < 1e-9:
        return _hold(t0_ns, dt_s), np.vstack([q0, q1])
    sd, sdd = v_max / span, a_max / span
    if sd * sd / sdd >= 1.0:  # triangle: accelerating half the way, to s_dot = sqrt(s_ddot)
        sd = float(np.sqrt(sdd))
        t_acc = sd / sdd
        duration = 2.0 * t_acc
    else:
        t_acc = sd / sdd
        duration = 1.0 / sd + t_acc
    ts = np.linspace(0.0, duration, max(2, int(np.ceil(duration / dt_s)) + 1))
    up = np.minimum(ts, t_acc)
    down = np.clip(ts - (duration - t_acc), 0.0, t_acc)
    # s(t): accelerate, cruise, decelerate (the cruise is empty on a triangle)
    s = 0.5 * sdd * up**2 + sd * np.clip(ts - t_acc, 0.0, duration - 2.0 * t_acc) \
        + (sd * down - 0.5 * sdd * down**2)
    s[-1] = 1.0
    times = int(t0_ns) + np.round(ts * 1e9).astype(np.int64)
    return times, q0 + s[:, None] * (q1 - q0)

"""The motion into a newer plan, checked a share at a time while the arm moves on.

Blending (:meth:`JointFollower.follow`) mixes the old and new references over ``blend_s``,
and the follower's speed and acceleration limits and its catch-up feedback make the arm
leave both checked paths when they differ at the same instant (two plans slowed by
different factors, or a plan that starts elsewhere than the connecting move being
followed): covering runs cut the box's corner and came 4-8 mm from it.  So the motion the
arm would really make into a newer plan is simulated (a copy of the follower, stepped at
``sim_step_ns`` through the blend and on until it has settled on the plan's end, at most
``settle_ns`` more) and its joint path swept for clearance like any plan's.

That check took 20-40 ms of computing per plan in replay, and done at once, when the plan
came, it held the control loop, and ``robot/state``, for 60-208 ms at a time in the live
cell while the arm moved at up to 2 rad/s (covering, series 8 of issue 6).  A controller
must not go quiet while the arm moves.  So the check is a job, :class:`BlendCheck`:

1. the plan is to be taken at ``adopt_ns``, a whole number of control steps ahead;
2. the job predicts the arm until then on what it follows now (the follower's copy,
   stepped at the control step, as the control loop steps the follower itself), then
   follows the new plan from there in simulation and sweeps that motion;
3. each control step does a share of the work (:meth:`BlendCheck.advance`), and the last
   step before ``adopt_ns`` does whatever is left;
4. at ``adopt_ns`` the plan is taken only if the check passed, nothing else was followed
   or stopped meanwhile (the follower's ``generation``), and the arm is within
   ``drift_tol`` of where the prediction put it (:meth:`BlendCheck.holds`).

Given the same inputs at the same control steps (a replay) the job gives the same
verdict and the same adoption, whatever the computer's speed.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from pickassist.executor_core.follower import JointFollower, JointTrajectory
from pickassist.executor_core.safety import (SafetyConfig, SafetyScene, Verdict, sweep_clearance, sweep_samples,
                                             sweep_steps)

__all__ = ["BlendCheck", "follow_through", "motion_clearance"]


def follow_through(sim: JointFollower, t: int, step_ns: int, settle_ns: int):
    """Step ``sim`` every ``step_ns`` from ``t`` through its trajectory (and any blend into
    it) and on until it has settled on the end, at most ``settle_ns`` more; yields each
    step's time.  On past the end: an arm that lags its plan is still converging on it
    after the blend, on a path of its own (a covering run: 0.7 rad from the end when the
    blend was over, and that unchecked rest came 8 mm from the box)."""
    end = sim.traj.end_ns + int(sim.cfg.blend_s * 1e9)
    settle_by = end + settle_ns
    while t < end or (t < settle_by and not sim.done(t)):
        t += step_ns
        sim.step(t)
        yield t


def motion_clearance(follower: JointFollower, scene: SafetyScene, safety: SafetyConfig, min_clearance: float,
                     step_ns: int, settle_ns: int) -> Verdict | None:
    """The swept check (at ``min_clearance``) of the motion ``follower`` makes from its last
    step on, simulated to its end as :func:`follow_through` does; None if it is clear.
    The follower is not touched; one never stepped, or following nothing, makes no motion."""
    if follower.last_t_ns is None or follower.traj is None:
        return None
    sim = follower.copy()
    qs = [sim.q.copy()]
    for _ in follow_through(sim, sim.last_t_ns, step_ns, settle_ns):
        qs.append(sim.q.copy())
    cfg = replace(safety, min_clearance=min_clearance)
    return sweep_clearance(scene, np.array(qs), cfg)


class BlendCheck:
    """The check of the motion into ``traj`` if the follower takes it at ``adopt_ns``.

    Parameters
    ----------
    follower : JointFollower
        The arm's follower now (copied; the original is not touched).
    traj : JointTrajectory
        The newer plan's joint trajectory (checked on its own already).
    adopt_ns : int
        When the plan is to be taken: ``follower.last_t_ns`` plus whole control steps.
    scene : SafetyScene
    safety : SafetyConfig
        Thresholds of the sweep; its ``min_clearance`` is replaced by ``min_clearance``.
    min_clearance : float
        Clearance (m) the simulated motion keeps.
    control_step_ns, sim_step_ns, settle_ns : int
        The control loop's step, the simulation's step after ``adopt_ns``, and how long
        past the plan's end and the blend the arm may take to settle.
    """

    def __init__(self, follower: JointFollower, traj: JointTrajectory, adopt_ns: int,
                 scene: SafetyScene, safety: SafetyConfig, min_clearance: float,
                 control_step_ns: int, sim_step_ns: int, settle_ns: int):
        self.traj = traj
        self.adopt_ns = int(adopt_ns)
        self.generation = follower.generation
        self.predicted_q: np.ndarray | None = None
        """The arm's joints at ``adopt_ns`` as predicted (set once the job gets there)."""
        self.verdict: Verdict | None = None
        """None while working or when clear; else the failed check."""
        self.finished = False
        self._scene, self._cfg = scene, replace(safety, min_clearance=min_clearance)
        self._control, self._sim_step, self._settle = int(control_step_ns), int(sim_step_ns), int(settle_ns)
        self._sim = follower.copy()
        self._units_done = 0
        # a guess of the work, to share it out over the steps until adoption: the steps up
        # to adoption, the simulated steps after it, and as many sweep samples measured (the
        # sweep's 1 cm / 0.02 rad spacing: 123-196 samples for 60-100 simulated steps,
        # covering replays, of which 35-45 % are measured); what the guess misses, the last
        # step before adoption does
        start = follower.last_t_ns if follower.last_t_ns is not None else self.adopt_ns
        after = max(0, traj.end_ns + int(follower.cfg.blend_s * 1e9) - self.adopt_ns) // self._sim_step
        self._units_guess = (self.adopt_ns - start) // self._control + 2 * after + 1
        self._work = self._run(start)

    def _run(self, start: int):
        """The job, one unit of work per ``yield``."""
        sim, t = self._sim, int(start)
        while t < self.adopt_ns:  # the arm until adoption, on what it follows now
            t = min(t + self._control, self.adopt_ns)
            sim.step(t)
            yield
        self.predicted_q = sim.q.copy()
        sim.follow(self.traj, self.adopt_ns)
        qs = [sim.q.copy()]
        for t in follow_through(sim, t, self._sim_step, self._settle):
            qs.append(sim.q.copy())
            yield
        samples = sweep_samples(self._scene.arm, np.array(qs), self._cfg)
        self.verdict = yield from sweep_steps(self._scene, samples, self._cfg)
        if self.verdict is not None:
            return
        if not sim.done(t):  # (follow_through gave up blend_s + settle_ns past the plan's end)
            self.verdict = Verdict(False, "unsettled", {"settle_s": round(sim.cfg.blend_s + self._settle / 1e9, 2),
                                                        "lag_rad": round(sim.lag, 3)})

    def advance(self, now_ns: int) -> bool:
        """Do the control step at ``now_ns``'s share of the work: all that is left if the
        next step is at or after ``adopt_ns``.  Returns :attr:`finished`.

        The arm's pybullet joints are left where the work put them (the caller's next
        kinematics call sets them again).
        """
        if self.finished:
            return True
        steps_left = (self.adopt_ns - int(now_ns)) // self._control
        if steps_left <= 1:
            units = math.inf
        else:
            units = max(1, -(-(self._units_guess - self._units_done) // steps_left))
        while units > 0:
            try:
                next(self._work)
            except StopIteration:
                self.finished = True
                break
            self._units_done += 1
            units -= 1
        return self.finished

    def holds(self, follower: JointFollower, drift_tol: float) -> str | None:
        """None if the checked plan may be taken now by ``follower`` (stepped to
        ``adopt_ns``); else why not."""
        if not self.finished:
            return "its check was not finished"
        if follower.generation != self.generation:
            return "another plan was taken or the arm stopped meanwhile"
        drift = float(np.max(np.abs(follower.q - self.predicted_q)))
        if drift > drift_tol:
            return f"the arm is {drift * 1e3:.1f} mrad from where its check put it"
        return None

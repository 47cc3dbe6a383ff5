"""The predictor's core: hand samples and obstacle measurements in, intent and plans out.

Pure (no bus, no clock): every decision uses the messages' ``stamp_ns`` (DESIGN §3), so
the same ordered inputs give the same outputs, byte for byte after encoding.  The
service module (``services/predictor``) only feeds it messages and publishes what it
returns; replay tests feed it a recording.

Per hand sample, while a motion is under way (Qian et al., §4):

1. the observation since the motion started is the growing partial trajectory;
2. each task's SUII estimator gives its phase (incrementally, :class:`SUIITracker`);
3. task recognition: ``p(task | obs) ∝ p(obs | task, phase) p(task)`` with the
   (E)IProMP marginal likelihood at that phase (:func:`task_probabilities`);
4. the decided task (the last one whose probability passed ``decide_probability`` on
   ``decide_samples`` samples in a row - ``decide_samples_alone`` when the start gate
   admitted that task alone, ``revise_samples`` samples of a moving hand to replace a
   decided one - at an estimated phase of ``decide_min_phase`` or more and, alone,
   ``decide_min_samples`` hand samples into the motion, or the likeliest
   task that is done when the hand rests short of the decided one's end,
   ``stopped_phase``; the most likely one until then) is conditioned on the observation
   and, if an obstacle has been measured and the model has an environment regression, on ``e* = (w, h)``
   (EIProMP); otherwise plain IProMP, and the output says so (``model``); an ``e*`` far
   outside the demonstrations' environments is still used, and the output says that too
   (``env_extrapolated``, ``PredictorConfig.env_max_distance``);
5. ``plan/robot`` (the robot's end-effector trajectory, each point with its time),
   ``task/intent`` and ``predict/human`` (mean, standard deviation, phase) are returned,
   in that order (:meth:`PredictorCore.outputs` yields each when it is ready).  The plan
   is what the robot waits for (and the prediction's 6.6 kB put was measured to stall
   7-12 ms now and then in Zenoh's put).  Once a task is decided and no other one can
   replace it on this sample (``revise_samples``), the decided task's plan is computed
   before the other candidates are scored.

A motion starts when the hand has moved ``start_distance`` (``start_distance_alone`` where
the start gate admits one task only) from where it rested (the observation then begins
at the last resting sample, the shared start of Assumption 2) and ends when it rests
again near the end of its phase (or rests for ``stop_rest_s`` anywhere), or when samples
stop coming.

**Start gate.**  Recognition by likelihood (Qian et al., §4) compares the tasks with each
other: the posterior ``p(task | obs)`` sums to one even when the observation fits no
task at all, and then the least bad task wins with probability 1.  That is what decided
OHTR_screwdriver and OCWC after a finished hand-over (cell runs, series final3, seeds 5
and 9): the robot's gripper hid part of the resting glove, the tracked position moved
4-5 cm, a "motion" started from the end of the reach, and 2 samples later one task had
it.  Every demonstration of a task starts from that task's start (Assumption 2), so a
motion is a candidate for task ``k`` only if its first point ``s`` is plausible under
task ``k``'s primitive at phase 0:

    d_k^2 = (s - mu_k(0))^T (Sigma_k(0) + r^2 I)^-1 (s - mu_k(0)) <= chi2_3(start_quantile)

with ``mu_k(0), Sigma_k(0)`` the human marginal of the (E)IProMP prior at ``z = 0``
(Maeda et al. 2017, §3) and ``r = start_tolerance`` the uncertainty of the resting point
itself (tracker bias, the start threshold).  Tasks that fail it get likelihood 0;
a motion that no task's start admits (a resting hand's tracker drift, a second motion
from where the first ended) is followed for its end but publishes nothing, so it can
neither decide nor replace the decision of the motion before it.  In the 40 recorded
runs every real motion started within 1.1 cm of its task's start and every spurious one
23 cm or more from any task's start.
"""

from __future__ import annotations

import collections
import copy
from dataclasses import dataclass
from typing import Callable, Iterator, Mapping

import numpy as np
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from pickassist.models import TaskModel
from pickassist.perception import TRUSTED_HAND_CONFIDENCE
from pickassist.phase.suii import SUIITracker
from pickassist.primitives.recognition import task_probabilities

__all__ = ["PredictorConfig", "PredictorCore", "GRIPPER_DOWN"]

GRIPPER_DOWN = tuple(float(v) for v in Rotation.from_euler("xyz", [np.pi, 0.0, -np.pi / 2]).as_quat())
"""End-effector orientation (x, y, z, w) of every plan point: the robot's home tool
orientation, approach axis straight down (``pickassist.robot.arm.down_quat()``, tested
equal).  The demonstrations carry positions only; the executor keeps a held object's grasp
orientation instead (``ExecutorConfig.hold_grasp_orientation``)."""

PLAN_DT_S = 0.05
"""Plan points are resampled every 50 ms: SUII's index grid is uniform in space, not in
time, and its uneven time steps (7 ms next to 50 ms) would look like acceleration
spikes to the executor's checks."""

# The environment a model's regression uses, read from an env/obstacle message.
ENV_FROM_OBSTACLE = {"width": lambda m: float(m["size"][1]),
                     "height": lambda m: float(m["size"][2]),
                     "length": lambda m: float(m["size"][0])}


def _phase(estimate) -> float:
    """A SUII estimate's phase in [0, 1] (its last index over the grid's); 0 for None."""
    return 0.0 if estimate is None else estimate.index_last / max(estimate.n_points - 1, 1)


@dataclass(frozen=True)
class PredictorConfig:
    """Thresholds of the motion segmentation and the decision (SI units)."""

    start_distance: float = 0.02
    """The hand must move this far (m) from its resting point for a motion to start (where
    the start gate admits more than one task: the hand-overs).  Was 3 cm.  Replayed through
    this core (every hand sample of 40 cell runs at ~11 Hz, series final8, and 24 at ~17
    Hz), 2 cm decided OHTR_screwdriver at phase 0.34 instead of 0.39 (medians; 0.34 / 0.40
    at 17 Hz) and OCWC at 0.23 instead of 0.24 (17 Hz), the others unchanged, with no
    decision of a wrong task added: the start gate (below) still turns the spurious motions
    away."""
    start_distance_alone: float = 0.01
    """``start_distance`` from a resting point the start gate admits one task from (the
    covering's, the fetch's): that task is already told by where the hand rests, so all the
    motion has to show is that it began.  Replayed through this core over the hand samples
    of three 40-run series (~20 Hz), with ``decide_min_phase`` 0.02 and
    ``decide_min_samples`` 2, 1 cm decided OCWC at a median phase of 0.166 / 0.170 / 0.164
    instead of 0.186 / 0.177 / 0.187 and OHTR_screwdriver at 0.241 / 0.255 / 0.254 instead
    of 0.272 / 0.268 / 0.248, with no decision of a wrong task and no intent while the
    person rested; the executor replayed on those intents and plans (one series, the same
    hand samples both ways) ended every fetch sooner (median 0.44 s after the person
    against 0.47) and 7 of 10 coverings 0.01-0.15 s sooner.  Not for the hand-overs: 1 cm
    there decided the screwdriver later (0.354 against 0.333) and ended its hand-overs a
    median 0.025 s later.  A resting glove's samples scatter by up to +-3 mm a coordinate."""
    rest_speed: float = 0.03
    """Below this speed (m/s) the hand rests …"""
    speed_window_s: float = 0.25
    """… the speed measured over this window."""
    end_phase: float = 0.85
    """A motion ends when the hand rests at a phase beyond this …"""
    end_rest_s: float = 0.3
    """… for this long, or at any phase for ``stop_rest_s`` (the person stopped)."""
    stop_rest_s: float = 1.0
    max_gap_s: float = 0.5
    """A gap between hand samples longer than this ends the motion."""
    min_points: int = 3
    """SUII points needed before the first prediction."""
    decide_probability: float = 0.9
    """A task is decided (and stays decided for the motion) at this probability …"""
    decide_samples: int = 2
    """… on this many hand samples in a row.  One sample is not enough: when the robot's
    gripper came to the resting hand and hid part of the glove, the tracker jumped 5 cm
    and back, and that single jump decided another task at once (cell run, OHTH_screw)."""
    decide_samples_alone: int = 1
    """``decide_samples`` of a motion whose start only one task admits (the start gate):
    the others then have likelihood 0 and its posterior is 1 on every sample, so a
    second sample adds no evidence of the task; ``decide_min_samples`` still keeps a
    one-sample tracker jump from deciding.  Replayed through this core (the
    hand samples of 60 covering and fetching cell runs), 1 instead of 2 decided OCWC at
    phase 0.236 instead of 0.276 and OHTR_screwdriver at 0.312 instead of 0.365 (medians;
    earliest 0.19 and 0.25), no wrong or early decision added; the hand-overs, whose start
    both hand-over tasks admit, are unchanged."""
    revise_samples: int = 4
    """A decided task is replaced only by one that passed ``decide_probability`` on this
    many samples of a moving hand (speed ``rest_speed`` or more) in a row (hysteresis):
    the screw and screwdriver posteriors flipped from 0.99 to 0.001 and back on
    consecutive samples (cell run OHTH_screw seed 1: two samples of the screwdriver
    mid-reach were a wrong decision; the executor, already picking up the screw box,
    ignored it)."""
    decide_min_phase: float = 0.02
    """… and once the task's estimated phase has reached this.  Was 0.05, from before the
    start gate: a 3 cm tracker drift of the resting hand after a hand-over (the robot's
    gripper hiding part of the glove) started a "motion" that decided OCWC at 2 % of a
    covering sweep; the gate now turns such motions away (23 cm or more from any task's
    start in 40 runs).  At 0.05 a covering whose motion started at 1 cm
    (``start_distance_alone``) was decided where one started at 2 cm was: its first ~2.3 cm
    are 5 % of the sweep (0.186 / 0.177 / 0.187 in three series replayed, both ways)."""
    decide_min_samples: int = 2
    """… and, a task the start gate admitted alone (decided on ``decide_samples_alone``
    sample), once the motion has this many hand samples after its resting start: one sample
    1 cm from the rest (``start_distance_alone``) and beyond ``decide_min_phase`` may be a
    tracker jump (a 5 cm one for one sample at the covering's start: its SUII phase is
    2/99, the grid's first step past the start), the second one is the motion going on.
    (Where the gate admits more, ``decide_samples`` in a row already need two.)"""
    stopped_phase: float = 0.65
    """A hand that has rested ``end_rest_s`` ends the motion of no task whose estimated
    phase is below this: the decided task is replaced by the likeliest candidate at or
    over it, if there is one (the person stopped short of the decided task's end, at the
    end of another).  At the end of the person's motion in 20 live hand-overs (a 40-run
    series), the screwdriver's SUII phase on the 10 screw-box reaches was 0.47-0.55 and
    the screw box's own 0.76-1.0; on the screwdriver reaches the screwdriver's was
    0.87-1.0 (offline, 20 held-out people each with the tracker's noise: 0.42-0.57,
    0.69-1.0 and 0.87-1.0).  The one held-out person whose screw-box reach ends where a
    screwdriver reach is half done (seed 6: decided the screwdriver at phase 0.76, at
    p = 0.998) rests at the screwdriver's 0.53 and the screw box's 0.80."""
    max_observation: int = 2000
    """Samples kept per motion; a longer motion is cut (it cannot be a demonstrated one)."""
    min_confidence: float = TRUSTED_HAND_CONFIDENCE
    """Hand samples with a lower confidence are ignored."""
    start_tolerance: float = 0.02
    """``r`` of the start gate (module docstring): standard deviation (m) of where a
    resting hand is taken to start, added to the task's own start spread."""
    start_quantile: float = 0.999
    """The start gate admits a task when the start's squared Mahalanobis distance is
    within this quantile of chi-square with 3 degrees of freedom (radius about 4 r)."""
    env_max_distance: float = 3.0
    """An environment ``e*`` (the obstacle's size) more than this many standard deviations
    (Mahalanobis distance) from the environments of a task's demonstrations is outside
    what they show: EIProMP extrapolates linearly there, and the task's plans and
    predictions carry ``env_extrapolated`` (:attr:`PredictorCore.env_outside`).  The
    spread is the model's own: ``e`` under the prior, ``N(e_bar, beta^T Sigma_w beta +
    R_e)`` (the covering model's: standard deviations 0.058 m in width and 0.059 m in
    height, those of its demonstrations' 0.07-0.21 m and 0.117-0.259 m, 0.057 / 0.058 m).
    The demonstrated grid's corners lie 1.7 from its centre.  Measured on the covering
    (tests/test_bad_bus_input.py's motion): at 3.6 (a 0.35 m wide box) its plans moved
    2.5 cm from those at the demonstrated size, a 0.5 x 0.5 m box (8.2) 4.6 cm and up to
    1.29 m high, a 1 m one 11 cm and 1.8 m high, a 5 m one to 6 m high."""
    axis_tolerance: float = 0.01
    """Reversal (m) along a task's monotone SUII axis taken as tracker noise (the
    non-advancing samples are dropped, Algorithm 1 needs a monotone axis).  Without it a
    2 mm jitter of the resting hand at the end of a reach made the observation "not
    monotone" for the right task and handed the decision to another one."""


def resample_in_time(times_ns: np.ndarray, positions: np.ndarray, dt_s: float):
    """Points every ``dt_s`` from the first to the last time (the last one kept)."""
    t = np.asarray(times_ns, dtype=np.int64)
    if len(t) < 2 or t[-1] <= t[0]:
        return t[:1], np.asarray(positions)[:1]
    step = int(round(dt_s * 1e9))
    grid = np.arange(t[0], t[-1], step, dtype=np.int64)
    if grid[-1] != t[-1]:
        grid = np.append(grid, t[-1])
    # np.interp needs increasing x: equal times (a paused index) keep their first point.
    keep = np.concatenate([[True], np.diff(t) > 0])
    tk, pk = t[keep].astype(float), np.asarray(positions)[keep]
    return grid, np.column_stack([np.interp(grid.astype(float), tk, pk[:, j]) for j in range(pk.shape[1])])


class PredictorCore:
    """EIProMP task recognition and prediction over a stream of hand observations.

    Parameters
    ----------
    models :
        Task name → :class:`TaskModel` (from :func:`pickassist.models.load_model`).
    priors :
        Task name → prior probability (default uniform).
    """

    def __init__(self, models: Mapping[str, TaskModel], config: PredictorConfig = PredictorConfig(),
                 priors: Mapping[str, float] | None = None):
        if not models:
            raise ValueError("the predictor needs at least one task model")
        self.models = dict(sorted(models.items()))
        self.config = config
        if priors is not None:
            bad = {k: v for k, v in priors.items() if k not in self.models or not v > 0}
            if bad or set(priors) != set(self.models):
                raise ValueError(f"priors must give every task {sorted(self.models)} a positive "
                                 f"probability, got {dict(priors)}")
        self.priors = dict(priors) if priors else None
        # Human marginal of each task's prior at phase 0 (the start gate's mu_k(0), Sigma_k(0)).
        self._starts = {}
        for name, m in self.models.items():
            pred = m.forecaster.model.predict(np.zeros(1))
            cov = pred.human_cov[0] + config.start_tolerance ** 2 * np.eye(pred.human_cov.shape[1])
            self._starts[name] = (pred.human_mean[0], np.linalg.inv(cov))
        self._start_bound = float(chi2.ppf(config.start_quantile, df=len(next(iter(self._starts.values()))[0])))
        # The environment under each EIProMP task's prior (config.env_max_distance).
        self._env_priors = {}
        for name, m in self.models.items():
            fm = m.forecaster.model
            if m.env_names and m.forecaster.kind == "eipromp":
                cov = fm.beta.T @ fm.promp.cov @ fm.beta + fm.env_noise
                self._env_priors[name] = (fm.predict_env(), np.sqrt(np.diag(cov)), np.linalg.inv(cov))
        self.env_outside: dict[str, float] = {}
        """Tasks whose environment, from the obstacle in use, lies more than
        ``env_max_distance`` from their demonstrations' (task -> its Mahalanobis distance)."""
        self.obstacle: dict | None = None
        self.obstacle_key: str | None = None
        self._reset_motion()
        self._rest_anchor: tuple[int, np.ndarray] | None = None
        self._recent: collections.deque = collections.deque()
        self._last_stamp: int | None = None
        self.stale = 0
        """Hand samples dropped as stale: stamped at or before :attr:`latest_stamp`."""

    # --- inputs ---------------------------------------------------------------------

    def on_obstacle(self, msg: dict, key: str) -> None:
        """Keep the latest detected obstacle: its (w, h) is ``e*`` for EIProMP."""
        if msg.get("detected"):
            self.obstacle, self.obstacle_key = msg, key
            self.env_outside = {}
            for name in self._env_priors:
                d = self.env_distance(name)
                if d is not None and d > self.config.env_max_distance:
                    self.env_outside[name] = d

    def env_distance(self, task: str) -> float | None:
        """Mahalanobis distance of the obstacle's environment from task ``task``'s
        demonstrations' (``PredictorConfig.env_max_distance``); None without an
        obstacle or an environment regression."""
        env = self.environment(task)
        if env is None or task not in self._env_priors:
            return None
        mean, _, prec = self._env_priors[task]
        r = env - mean
        return float(np.sqrt(max(float(r @ prec @ r), 0.0)))

    def environment(self, task: str) -> np.ndarray | None:
        """``e*`` of task ``task`` from the obstacle in use (its model's ``env_names``);
        None when none enters its conditioning."""
        return self._env_for(self.models[task])

    def env_spread(self, task: str) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean and standard deviation of task ``task``'s demonstrated environment (its
        model's ``env_names``); None without an environment regression."""
        prior = self._env_priors.get(task)
        return None if prior is None else (prior[0], prior[1])

    @property
    def latest_stamp(self) -> int | None:
        """``stamp_ns`` of the newest hand sample taken (None before the first)."""
        return self._last_stamp

    def on_hand(self, msg: dict, key: str) -> list[tuple[str, dict]]:
        """One hand sample; returns ``[(message type, message), ...]`` to publish."""
        return list(self.outputs(msg, key))

    def outputs(self, msg: dict, key: str) -> Iterator[tuple[str, dict]]:
        """One hand sample's outputs, each yielded as soon as it is computed.

        The same messages as :meth:`on_hand`, for a service that publishes the plan while
        the rest is still being computed (module docstring, step 5).  Consume it to the
        end: the motion's bookkeeping after the last output (has it ended?) belongs to the
        sample.
        """
        stamp = int(msg["stamp_ns"])
        if self._last_stamp is not None and stamp <= self._last_stamp:
            self.stale += 1  # stale or repeated sample: order is the stamp order
            return
        gap = None if self._last_stamp is None else (stamp - self._last_stamp) * 1e-9
        self._last_stamp = stamp
        if not msg.get("detected") or msg.get("position") is None or \
                float(msg.get("confidence", 0.0)) < self.config.min_confidence:
            return
        p = np.asarray(msg["position"], dtype=float)
        if gap is not None and gap > self.config.max_gap_s:
            self._reset_motion()
            self._rest_anchor = None
            self._recent.clear()
        if not self.moving:
            yield from self._idle(stamp, p, key, msg)
        else:
            yield from self._moving(stamp, p, key, msg)

    # --- motion segmentation ----------------------------------------------------------

    def _reset_motion(self) -> None:
        self.moving = False
        self._t: list[float] = []
        self._x: list[np.ndarray] = []
        self._trackers = {name: None for name in getattr(self, "models", {})}
        self._candidates: tuple[str, ...] = ()
        self._decided: str | None = None
        self._leading: tuple[str | None, int] = (None, 0)  # task over the threshold, samples in a row
        self._rest_since: int | None = None
        self._t0_ns: int | None = None
        self._last_phase: float | None = None
        self._decided_phase: float | None = None  # the decided task's phase at the last sample

    def _speed(self, stamp, p) -> float:
        """Hand speed over the last ``speed_window_s`` (m/s): one sample's tracker noise
        would otherwise look like motion (2 mm at 30 Hz is 6 cm/s)."""
        cfg = self.config
        self._recent.append((stamp, p))
        while len(self._recent) > 2 and (stamp - self._recent[1][0]) * 1e-9 >= cfg.speed_window_s:
            self._recent.popleft()
        s0, p0 = self._recent[0]
        dt = (stamp - s0) * 1e-9
        return float(np.linalg.norm(p - p0) / dt) if dt > 0 else 0.0

    def _idle(self, stamp, p, key, msg):
        cfg = self.config
        speed = self._speed(stamp, p)
        if self._rest_anchor is None:
            self._rest_anchor = (stamp, p)
            return
        a_stamp, a_pos = self._rest_anchor
        moved = np.linalg.norm(p - a_pos)
        if moved < self._start_distance(a_pos):
            if speed < cfg.rest_speed:
                self._rest_anchor = (stamp, p)  # still resting: the motion will start here
            return
        # The motion began at the last resting sample.
        self.moving = True
        self._t0_ns = a_stamp
        self._t, self._x = [0.0], [a_pos]
        self._candidates = self.start_candidates(a_pos)
        self._trackers = {name: SUIITracker(self._suii(self.models[name])) for name in self._candidates}
        yield from self._moving(stamp, p, key, msg, speed)

    def _start_distance(self, rest) -> float:
        """How far the hand must move from ``rest`` for a motion to start: ``start_distance_alone``
        where the start gate admits one task only, else ``start_distance``."""
        alone = len(self.start_candidates(rest)) == 1
        return self.config.start_distance_alone if alone else self.config.start_distance

    @property
    def candidates(self) -> tuple[str, ...]:
        """The tasks the start gate admits for the motion under way (empty when none is)."""
        return self._candidates

    @property
    def motion_start(self) -> np.ndarray | None:
        """First point of the motion under way (the last resting sample), or None."""
        return np.asarray(self._x[0]) if self.moving and self._x else None

    def start_candidates(self, start) -> tuple[str, ...]:
        """Tasks whose demonstrated start admits a motion starting at ``start`` (the start
        gate of the module docstring: ``d_k^2 <= chi2_3(start_quantile)``)."""
        s = np.asarray(start, float)
        out = []
        for name, (mu, prec) in self._starts.items():
            d = s - mu
            if float(d @ prec @ d) <= self._start_bound:
                out.append(name)
        return tuple(out)

    def _moving(self, stamp, p, key, msg, speed=None):
        cfg = self.config
        if speed is None:
            speed = self._speed(stamp, p)
        self._t.append((stamp - self._t0_ns) * 1e-9)
        self._x.append(p)
        if len(self._t) > cfg.max_observation:
            self._reset_motion()
            self._rest_anchor = (stamp, p)
            return
        yield from self._predict(stamp, key, msg, resting=speed < cfg.rest_speed)
        # End of the motion: resting near the end of its phase, or resting long.
        phase = self._last_phase
        if speed < cfg.rest_speed:
            self._rest_since = self._rest_since if self._rest_since is not None else stamp
            rested = (stamp - self._rest_since) * 1e-9
            near_end = phase is not None and phase >= cfg.end_phase
            if (near_end and rested >= cfg.end_rest_s) or rested >= cfg.stop_rest_s:
                self._reset_motion()
                self._rest_anchor = (stamp, p)
        else:
            self._rest_since = None

    def _suii(self, model: TaskModel):
        """The model's SUII estimator with at least ``axis_tolerance`` for observations."""
        suii = model.forecaster.suii
        if suii.tolerance >= self.config.axis_tolerance:
            return suii
        noisy = copy.copy(suii)
        noisy.tolerance = float(self.config.axis_tolerance)
        return noisy

    # --- recognition and prediction ---------------------------------------------------

    def _env_for(self, model: TaskModel):
        if self.obstacle is None or not model.env_names or model.forecaster.kind != "eipromp":
            return None
        try:
            return np.array([ENV_FROM_OBSTACLE[n](self.obstacle) for n in model.env_names])
        except KeyError:
            return None  # a model whose environment an obstacle message does not describe

    def _rested_s(self, stamp: int) -> float:
        """How long the hand has rested before this sample (s; 0 if it moved)."""
        return 0.0 if self._rest_since is None else (stamp - self._rest_since) * 1e-9

    def _may_stop_short(self, stamp: int) -> bool:
        """This resting sample may replace the decision (``stopped_phase``): the hand has
        rested ``end_rest_s`` short of the decided task's end."""
        return (self._rested_s(stamp) >= self.config.end_rest_s and self._decided_phase is not None
                and self._decided_phase < self.config.stopped_phase)

    def _stopped_short(self, stamp: int, estimates, loglik) -> str | None:
        """The task that replaces the decided one because the hand rests where the decided
        task is not done (``stopped_phase``): the likeliest candidate whose phase is at or
        over it; None if the decision stands."""
        stop = self.config.stopped_phase
        if not self._may_stop_short(stamp) or _phase(estimates.get(self._decided)) >= stop:
            return None
        done = {name: loglik[name] for name, est in estimates.items()
                if name != self._decided and _phase(est) >= stop}
        return max(done, key=done.get) if done else None

    def _decision_holds(self, resting: bool, stamp: int) -> str | None:
        """The task this sample's plan is for when that is known before any task is
        scored: the decided task if this sample cannot change the decision, or the
        motion's only candidate; else None.

        Only a task that has led for ``revise_samples - 1`` samples of a moving hand in a
        row can replace the decided one on this sample, and on a resting hand's sample
        only a task the decided one stopped short of (:meth:`_may_stop_short`); if none
        can, the plan is the decided task's whatever the other candidates score, and it
        is computed (and published) before they are scored:
        ~0.8 ms per other candidate off the plan's latency
        (``benchmarks/bench_cell_latency.py``).  A motion with one candidate (the covering
        and the fetch start where no other task does) plans for it before it is decided
        too: its score cannot lose to a task that is not a candidate (probability 0).
        Replayed, a covering's first plans spent 0.4-0.7 ms of their 2-2.5 ms scoring it.
        """
        if len(self._candidates) == 1:
            return self._candidates[0]  # (no other task can be decided, nor stop it short)
        if self._decided is None:
            return None
        if resting:
            return None if self._may_stop_short(stamp) else self._decided
        leader, run = self._leading
        reach = run + 1 if leader not in (None, self._decided) else 1
        return self._decided if reach < self.config.revise_samples else None

    def _estimate(self, name, t, x, estimates):
        """Task ``name``'s SUII estimate of the observation (once per sample), None if
        the observation cannot be that task (kept in ``estimates`` either way)."""
        if name in estimates:
            return estimates[name]
        est = None
        if name in self._candidates:
            try:
                est = self.models[name].forecaster.estimate_phase(t, x, tracker=self._trackers[name])
            except ValueError:
                est = None  # not monotone along this task's axis: it cannot be this task
            if est is not None and est.observation.t.shape[0] < self.config.min_points:
                est = None
        estimates[name] = est
        return est

    def _predict(self, stamp, key, msg, resting: bool = False) -> Iterator[tuple[str, dict]]:
        self._last_phase = None
        if not self._candidates:
            return  # no task starts here (start gate): nothing to recognise or predict
        t = np.asarray(self._t)
        x = np.asarray(self._x)
        inputs = [{"key": key, "seq": int(msg["seq"])}]
        estimates: dict = {}
        planned, human = self._decision_holds(resting, stamp), None
        if planned is not None and self._estimate(planned, t, x, estimates) is not None:
            plan, human = self._forecast(planned, estimates[planned], t, x, stamp, inputs)
            yield ("robot_plan", plan)
        else:
            planned = None
        loglik = {}
        for name, model in self.models.items():
            est = self._estimate(name, t, x, estimates)
            loglik[name] = -np.inf if est is None else model.forecaster.log_likelihood(est)
        if all(e is None for e in estimates.values()):
            return
        probs = task_probabilities(loglik, self._priors_for(loglik))
        best = max(probs, key=probs.get)
        # Decided once a task passes the threshold; revised only when another one does
        # (hysteresis: the executor is not sent back and forth between tasks).
        phase_best = _phase(estimates.get(best))
        if resting and self._decided is not None:
            # A resting hand adds no evidence of which task it did, only tracker jitter:
            # at the end of a screw-box reach, 5 mm of it moved the screwdriver's phase
            # estimate on and its likelihood past the screw box's, and the same resting
            # samples, counted 4 times, replaced the right decision after the motion
            # (cell run OHTH_screw seed 1).  A revision needs moving samples in a row, or
            # a rest where the decided task is not done (stopped_phase).
            self._leading = (None, 0)
            stopped = self._stopped_short(stamp, estimates, loglik)
            if stopped is not None:
                self._decided = stopped
        elif (probs[best] >= self.config.decide_probability and phase_best >= self.config.decide_min_phase
              and (len(self._candidates) > 1 or len(self._x) - 1 >= self.config.decide_min_samples)):
            self._leading = (best, self._leading[1] + 1 if self._leading[0] == best else 1)
        else:
            self._leading = (None, 0)
        if self._decided not in (None, best):
            need = self.config.revise_samples
        elif len(self._candidates) == 1:
            need = self.config.decide_samples_alone
        else:
            need = self.config.decide_samples
        if self._leading[0] is not None and self._leading[1] >= need:
            self._decided = best
        decided_est = estimates.get(self._decided)
        self._decided_phase = None if decided_est is None else _phase(decided_est)
        task = self._decided or best
        if estimates.get(task) is None:  # the decided task no longer fits: fall back to the best
            task = best
        assert planned in (None, task), (planned, task)  # _decision_holds said it could not change
        if planned is None:
            plan, human = self._forecast(task, estimates[task], t, x, stamp, inputs)
            yield ("robot_plan", plan)
        yield ("task_intent", {"stamp_ns": stamp, "inputs": inputs,
                               "probabilities": {k: float(v) for k, v in probs.items()},
                               "decided": self._decided})
        yield ("human_prediction", human())

    def _forecast(self, task, est, t, x, stamp, inputs) -> tuple[dict, Callable[[], dict]]:
        """Task ``task``'s ``plan/robot`` for the observation, and a function building
        its ``predict/human`` (after the plan is out)."""
        model = self.models[task]
        env = self._env_for(model)
        fc = model.forecaster.forecast(t, x, env=env, estimate=est)
        self._last_phase = fc.phase_last
        used = inputs + ([{"key": self.obstacle_key, "seq": int(self.obstacle["seq"])}]
                         if env is not None else [])
        times_ns = (self._t0_ns + np.round(fc.t * 1e9)).astype(np.int64)
        times_ns = np.maximum(times_ns, 0)
        label = "eipromp" if fc.env_used else "ipromp"
        # The robot plans the rest of the motion, from the current phase on, every PLAN_DT_S.
        k = min(int(est.index_last), len(times_ns) - 1)
        plan_t, plan_p = resample_in_time(times_ns[k:], fc.robot_mean[k:], PLAN_DT_S)
        plan = {"stamp_ns": stamp, "inputs": used, "task": task,
                "times_ns": plan_t.tolist(), "positions": plan_p.tolist(),
                "orientations": [list(GRIPPER_DOWN)] * len(plan_t), "model": label}
        outside = env is not None and task in self.env_outside
        if outside:
            plan["env_extrapolated"] = True

        def human() -> dict:
            std = np.sqrt(np.clip(np.diagonal(fc.human_cov, axis1=1, axis2=2), 0.0, None))
            out = {"stamp_ns": stamp, "inputs": used, "task": task, "phase": float(fc.phase_last),
                   "phase_index": int(est.index_last), "times_ns": times_ns.tolist(),
                   "mean": fc.human_mean.tolist(), "std": std.tolist(), "model": label,
                   "env": None if env is None else [float(v) for v in env]}
            if outside:
                out["env_extrapolated"] = True
            return out
        return plan, human

    def _priors_for(self, loglik):
        return None if self.priors is None else {k: self.priors[k] for k in loglik}

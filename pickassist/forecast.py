"""From a partial observation of the hand to the rest of the human and robot motion.

Two forecasters share one interface, ``forecast(t_obs, human_obs, env=None, ...)``:

* :class:`IndexForecaster` — the paper's pipeline (Qian et al., §4): demonstrations are
  resampled by Single-axis Uniform Interval Interpolation (SUII, Algorithm 1), the
  primitive lives over the interval index ``i = 0 … N-1`` (phase ``z = i / (N-1)``), the
  observation's phase comes from open-end DTW against the mean, and the environment
  ``e*`` enters the conditioning (EIProMP, §4.1).
* :class:`TimeForecaster` — the time-normalised Interaction ProMP of Maeda et al. with
  its phase from a time-scaling factor ``alpha`` (MAP, DI, MLE; Maeda et al. 2017) or
  from the true duration (the oracle).

Both are pure (no bus, no clock): the predictor service, the evaluation and the
benchmarks call them directly.  A forecast carries a time for every predicted point so
the robot can execute it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Literal, Sequence

import numpy as np

from pickassist.demos.format import Demo, DemoSet
from pickassist.errors import UserError
from pickassist.phase import alpha as alpha_phase
from pickassist.phase.suii import SUII, resample_uniform_axis
from pickassist.phase.timing import index_times
from pickassist.primitives.basis import GaussianBasis
from pickassist.primitives.environment import EIProMP, JointEnvIProMP
from pickassist.primitives.interaction import IProMP

__all__ = [
    "Forecast",
    "ForecastConfig",
    "IndexForecaster",
    "TimeForecaster",
    "PrimitiveKind",
    "PhaseMethod",
]

PrimitiveKind = Literal["ipromp", "eipromp", "joint"]
PhaseMethod = Literal["suii", "map", "di", "mle", "oracle"]


@dataclass(frozen=True)
class ForecastConfig:
    """Hyper-parameters shared by both forecasters.

    Attributes
    ----------
    n_basis, basis_width :
        Normalised Gaussian basis (count; width, ``None`` = the basis' default).
    n_points :
        SUII interval points ``N`` (paper: 100); also the length of every forecast.
    ridge :
        Ridge factor of the per-demonstration weight fit.
    env_ridge :
        ``lambda`` of the environment regression (paper eq. 6).
    obs_noise :
        Observation noise variance of a hand point (m²); 1e-4 is a 1 cm standard deviation.
    n_candidates :
        Number of time-scaling candidates for MAP / DI / MLE.
    """

    n_basis: int = 20
    basis_width: float | None = None
    n_points: int = 100
    ridge: float = 1e-6
    env_ridge: float = 1e-3
    obs_noise: float = 1e-4
    n_candidates: int = 50

    def basis(self) -> GaussianBasis:
        return GaussianBasis(self.n_basis, self.basis_width)

    def problems(self) -> list[tuple[str, str]]:
        """(field, what is wrong with its value) for each field a forecaster cannot use.

        Checked by ``pickassist train`` and ``eval`` before any work (naming the option)
        and by the model loader (naming the file's field): a model trained with
        ``obs_noise`` inf loaded, and the predictor then refused every hand sample.
        ``n_basis`` is at most ``n_points``: more basis functions than interval points
        fit nothing more, and 10^5 of them asked for a 75 GB array.
        """
        def number(v) -> bool:
            return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

        out = []
        points_ok = isinstance(self.n_points, int) and MIN_POINTS <= self.n_points <= MAX_POINTS
        if not points_ok:
            out.append(("n_points", f"must be a whole number in {MIN_POINTS}..{MAX_POINTS}, got {self.n_points!r}"))
        top = self.n_points if points_ok else MAX_POINTS
        if not (isinstance(self.n_basis, int) and 2 <= self.n_basis <= top):
            out.append(("n_basis", f"must be a whole number in 2..{top} (n_points), got {self.n_basis!r}"))
        if self.basis_width is not None and not (number(self.basis_width) and self.basis_width > 0):
            out.append(("basis_width", f"must be over 0 and finite (or none), got {self.basis_width!r}"))
        for name in ("ridge", "env_ridge"):
            v = getattr(self, name)
            if not (number(v) and v >= 0):
                out.append((name, f"must be 0 or more and finite, got {v!r}"))
        if not (number(self.obs_noise) and self.obs_noise > 0):
            out.append(("obs_noise", f"must be over 0 and finite (a variance, m^2), got {self.obs_noise!r}"))
        if not (isinstance(self.n_candidates, int) and 1 <= self.n_candidates <= 1000):
            out.append(("n_candidates", f"must be a whole number in 1..1000, got {self.n_candidates!r}"))
        return out


MIN_POINTS, MAX_POINTS = 10, 2000
"""Range of ``ForecastConfig.n_points``, the SUII interval points (paper: 100)."""


@dataclass(frozen=True)
class Forecast:
    """A predicted continuation of one partial observation.

    Attributes
    ----------
    method, primitive :
        Phase estimator and primitive that produced it.
    phase_last :
        Estimated phase of the last observed point, in [0, 1].
    z :
        Phase of every forecast point, shape (N,).
    t :
        Time (same clock as the observation, s) at which each point is expected.
    human_mean, human_cov, robot_mean, robot_cov :
        Posterior mean (N, D) and per-point covariance (N, D, D) of the whole motion,
        observed part included.
    env_used :
        Whether an environment entered the conditioning.
    """

    method: str
    primitive: str
    phase_last: float
    z: np.ndarray
    t: np.ndarray
    human_mean: np.ndarray
    human_cov: np.ndarray
    robot_mean: np.ndarray
    robot_cov_source: "np.ndarray | Callable[[], np.ndarray]" = field(repr=False)
    """The robot covariance, or a function computing it on first use of :attr:`robot_cov`
    (the predictor executes the robot's mean only: ~0.15 ms per sample not spent)."""
    env_used: bool
    observed_phases: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    @property
    def robot_cov(self) -> np.ndarray:
        """Posterior per-point robot covariance, shape (N, Dr, Dr)."""
        src = self.robot_cov_source
        if callable(src):
            src = src()
            object.__setattr__(self, "robot_cov_source", src)  # computed once (frozen class)
        return src

    @property
    def index_last(self) -> int:
        return int(round(self.phase_last * (len(self.z) - 1)))


def _fit_primitive(kind: PrimitiveKind, phases, humans, robots, envs, cfg: ForecastConfig):
    basis = cfg.basis()
    if kind == "ipromp" or envs is None or envs.shape[1] == 0:
        return IProMP.fit(phases, humans, robots, basis, ridge=cfg.ridge)
    if kind == "eipromp":
        return EIProMP.fit(phases, humans, robots, envs, basis, ridge=cfg.ridge,
                           env_ridge=cfg.env_ridge)
    if kind == "joint":
        return JointEnvIProMP.fit(phases, humans, robots, envs, basis, ridge=cfg.ridge)
    raise ValueError(f"unknown primitive kind {kind!r}")


def _condition(model, z_obs, human_obs, env, noise):
    if env is not None and isinstance(model, (EIProMP, JointEnvIProMP)):
        return model.condition(z_obs, human_obs, noise=noise, env=np.asarray(env, float)), True
    return model.condition(z_obs, human_obs, noise=noise), False


def _check_observation(t_obs, human_obs, n_human):
    t_obs = np.asarray(t_obs, dtype=float)
    human_obs = np.asarray(human_obs, dtype=float)
    if human_obs.ndim != 2 or human_obs.shape[1] != n_human:
        raise UserError(f"observation has shape {human_obs.shape}, expected (M, {n_human})")
    if t_obs.shape != (human_obs.shape[0],):
        raise UserError(f"observation times have shape {t_obs.shape}, expected ({human_obs.shape[0]},)")
    if len(t_obs) < 2:
        raise UserError("observation needs at least 2 points")
    if not (np.all(np.isfinite(t_obs)) and np.all(np.isfinite(human_obs))):
        raise UserError("observation contains NaN or inf")
    return t_obs, human_obs


class IndexForecaster:
    """SUII phase + (E)IProMP over the interval index (Qian et al., §4, Algorithm 1).

    Parameters
    ----------
    demo_set :
        Training demonstrations; must name a ``phase_axis`` (the monotone ``Fdim``).
    kind :
        ``"eipromp"`` (paper), ``"ipromp"`` (no environment) or ``"joint"`` (ablation).
    """

    method = "suii"

    def __init__(self, demo_set: DemoSet, kind: PrimitiveKind = "eipromp",
                 config: ForecastConfig = ForecastConfig()):
        axis = demo_set.phase_axis_index
        if axis is None:
            raise UserError(f"demonstration set for task {demo_set.task!r} names no phase_axis; "
                            "SUII needs a monotone axis (demos.json: \"phase_axis\")")
        self.config = config
        self.kind = kind
        self.axis = axis
        self.n_human = len(demo_set.human_columns)
        self.suii = SUII(axis=axis, n_points=config.n_points).fit(
            [(d.t, d.human, d.robot) for d in demo_set.demos])
        n = config.n_points
        self.z = np.linspace(0.0, 1.0, n)
        phases = [self.z] * len(demo_set.demos)
        envs = demo_set.envs if demo_set.env_names else None
        self.model = _fit_primitive(kind, phases, list(self.suii.resampled_human),
                                    list(self.suii.resampled_robot), envs, config)
        # Mean time (since the motion's start) at which the demos reach each index: the
        # reference for turning a predicted index sequence back into time.
        self.reference_t = self.suii.reference_t

    @classmethod
    def from_parts(cls, suii: SUII, model, kind: PrimitiveKind, n_human: int,
                   config: ForecastConfig) -> "IndexForecaster":
        """A forecaster from fitted parts (a model file), without the demonstrations."""
        self = cls.__new__(cls)
        self.config, self.kind, self.axis, self.n_human = config, kind, suii.axis, n_human
        self.suii, self.model = suii, model
        self.z = np.linspace(0.0, 1.0, config.n_points)
        self.reference_t = suii.reference_t
        return self

    def estimate_phase(self, t_obs, human_obs, tracker=None):
        """SUII phase of an observation; ``tracker`` (a :class:`SUIITracker` of this
        forecaster's SUII) makes it incremental for a growing observation."""
        t_obs, human_obs = _check_observation(t_obs, human_obs, self.n_human)
        return tracker.update(t_obs, human_obs) if tracker is not None else \
            self.suii.estimate(t_obs, human_obs)

    def log_likelihood(self, estimate) -> float:
        """log p(observation | this task) at its SUII phase: the recognition score (§4)."""
        z_obs = np.asarray(estimate.indices, float) / (self.config.n_points - 1)
        return float(self.model.log_likelihood(z_obs, estimate.observation.human,
                                               noise=self.config.obs_noise))

    def forecast(self, t_obs, human_obs, env=None, true_index: int | None = None,
                 estimate=None) -> Forecast:
        """Estimate the phase, condition, predict the whole motion with times.

        ``true_index`` turns this into the index-domain oracle: the observation keeps
        its own SUII resampling but its last point is told its true index.  A phase
        ``estimate`` already computed for this observation (:meth:`estimate_phase`) is
        reused instead of being computed again.
        """
        t_obs, human_obs = _check_observation(t_obs, human_obs, self.n_human)
        est = estimate if estimate is not None else self.suii.estimate(t_obs, human_obs)
        indices = np.asarray(est.indices, dtype=float)
        method = self.method
        if true_index is not None:
            # Oracle: shift the DTW alignment so the last point lands on the truth.
            indices = np.clip(indices + (true_index - indices[-1]), 0, self.config.n_points - 1)
            method = "oracle_index"
        z_obs = indices / (self.config.n_points - 1)
        post, env_used = _condition(self.model, z_obs, est.observation.human, env,
                                    self.config.obs_noise)
        pred = post.predict(self.z, robot_cov=False)
        times = index_times(est, self.reference_t, float(t_obs[-1]))
        z = self.z
        return Forecast(method=method, primitive=self.kind, phase_last=float(z_obs[-1]),
                        z=z, t=times, human_mean=pred.human_mean, human_cov=pred.human_cov,
                        robot_mean=pred.robot_mean, robot_cov_source=lambda: post.robot_cov(z),
                        env_used=env_used,
                        observed_phases=z_obs)

    def truth(self, demo: Demo):
        """A held-out demo on this forecaster's index grid: (t, human, robot), each (N, ·)."""
        r = resample_uniform_axis(demo.t, demo.human, self.axis, n_points=self.config.n_points,
                                  robot=demo.robot)
        return r.t, r.human, r.robot

    def true_phase(self, demo: Demo, t_cut: float) -> float:
        return self.suii.true_index(demo.t, demo.human, t_cut) / (self.config.n_points - 1)


class TimeForecaster:
    """Time-normalised (E)IProMP with a time-scaling phase (Maeda et al. 2017).

    Each demonstration's phase is ``z = (t - t0) / T_n``; an observation's phase under
    the scaling ``alpha`` is ``z_k = alpha (t_k - t_0) / T_ref`` (see
    :mod:`pickassist.phase.alpha` for the candidate sets and criteria).
    """

    def __init__(self, demo_set: DemoSet, kind: PrimitiveKind = "ipromp",
                 config: ForecastConfig = ForecastConfig()):
        self.config = config
        self.kind = kind
        self.n_human = len(demo_set.human_columns)
        phases = [(d.t - d.t[0]) / (d.t[-1] - d.t[0]) for d in demo_set.demos]
        envs = demo_set.envs if demo_set.env_names else None
        self.model = _fit_primitive(kind, phases, [d.human for d in demo_set.demos],
                                    [d.robot for d in demo_set.demos], envs, config)
        self.alphas, self.T_ref = alpha_phase.training_alphas([d.duration for d in demo_set.demos])
        self.z = np.linspace(0.0, 1.0, config.n_points)

    def forecast(self, t_obs, human_obs, env=None, method: PhaseMethod = "mle",
                 true_duration: float | None = None) -> Forecast:
        t_obs, human_obs = _check_observation(t_obs, human_obs, self.n_human)
        t_rel = t_obs - t_obs[0]
        if method == "oracle":
            if true_duration is None:
                raise ValueError("the oracle needs the true duration")
            z_obs = alpha_phase.oracle_phases(t_rel, true_duration)
            duration = float(true_duration)
        elif method in ("map", "di", "mle"):
            est = alpha_phase.estimate_alpha(method, self.model, t_rel, human_obs, self.T_ref,
                                             self.alphas, noise=self.config.obs_noise,
                                             n_candidates=self.config.n_candidates)
            z_obs = est.phases
            duration = self.T_ref / est.alpha
        else:
            raise ValueError(f"unknown time-domain phase method {method!r}")
        post, env_used = _condition(self.model, z_obs, human_obs, env, self.config.obs_noise)
        pred = post.predict(self.z)
        return Forecast(method=method, primitive=self.kind, phase_last=float(z_obs[-1]),
                        z=self.z, t=t_obs[0] + self.z * duration,
                        human_mean=pred.human_mean, human_cov=pred.human_cov,
                        robot_mean=pred.robot_mean, robot_cov_source=pred.robot_cov,
                        env_used=env_used, observed_phases=np.asarray(z_obs))

    def truth(self, demo: Demo):
        """A held-out demo at this forecaster's phases (its own true duration)."""
        tq = demo.t[0] + self.z * demo.duration
        human = np.column_stack([np.interp(tq, demo.t, demo.human[:, j])
                                 for j in range(demo.human.shape[1])])
        robot = np.column_stack([np.interp(tq, demo.t, demo.robot[:, j])
                                 for j in range(demo.robot.shape[1])])
        return tq, human, robot

    @staticmethod
    def true_phase(demo: Demo, t_cut: float) -> float:
        return float((t_cut - demo.t[0]) / demo.duration)


def observe(demo: Demo, ratio: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The first ``ratio`` of a demonstration's duration: (t, human, t_cut)."""
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"observation ratio must be in (0, 1], got {ratio}")
    t_cut = demo.t[0] + ratio * demo.duration
    n = int(np.searchsorted(demo.t, t_cut + 1e-12, side="right"))
    n = max(n, 2)
    return demo.t[:n], demo.human[:n], float(demo.t[n - 1])


def methods_available(demo_set: DemoSet) -> Sequence[str]:
    """Phase methods that make sense for a set (SUII needs a phase axis)."""
    base = ["map", "di", "mle", "oracle"]
    return (["suii", "oracle_index"] + base) if demo_set.phase_axis else base

"""Interaction ProMP (Maeda et al. 2014, 2017).

An Interaction ProMP is one ProMP over the stacked weights of the human and the robot,
``w = [w_human (Dh*K); w_robot (Dr*K)]``, learned from synchronised demonstrations.
Observing the human DoFs only and conditioning the joint Gaussian (Maeda et al. 2017,
IJRR, §3, eq. for ``mu_w^new``/``Sigma_w^new``; same update as Paraschos et al. 2013,
eqs. 5-6, with the observation matrix that selects the human DoFs) gives the posterior
over the robot weights, i.e. the robot trajectory that matches the observed human.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pickassist.errors import UserError

from .basis import GaussianBasis
from .promp import ProMP, _as_float_array, _cov_blocks


@dataclass(frozen=True)
class Prediction:
    """Predicted human and robot trajectory distributions at phases ``z``.

    Attributes
    ----------
    z : ndarray, shape (T,)
    human_mean : ndarray, shape (T, Dh)
    human_cov : ndarray, shape (T, Dh, Dh)
    robot_mean : ndarray, shape (T, Dr)
    robot_cov : ndarray, shape (T, Dr, Dr), or None
        None when :meth:`IProMP.predict` was asked not to compute it.
    """

    z: np.ndarray
    human_mean: np.ndarray
    human_cov: np.ndarray
    robot_mean: np.ndarray
    robot_cov: np.ndarray


def stack_demos(human_trajs, robot_trajs, phases) -> list[np.ndarray]:
    """Column-stack ``[human | robot]`` per demonstration, with shape checks."""
    if not (len(human_trajs) == len(robot_trajs) == len(phases)):
        raise UserError(
            f"IProMP.fit: {len(phases)} phase arrays, {len(human_trajs)} human and "
            f"{len(robot_trajs)} robot trajectories; the counts must match"
        )
    out = []
    for i, (h, r) in enumerate(zip(human_trajs, robot_trajs)):
        h = _as_float_array(h, f"demonstration {i} human trajectory")
        r = _as_float_array(r, f"demonstration {i} robot trajectory")
        if h.ndim == 1:
            h = h[:, None]
        if r.ndim == 1:
            r = r[:, None]
        if h.ndim != 2 or r.ndim != 2 or h.shape[0] != r.shape[0]:
            raise UserError(
                f"demonstration {i}: human shape {h.shape} and robot shape {r.shape} must be "
                "(T, Dh) and (T, Dr) with the same T"
            )
        out.append(np.hstack([h, r]))
    return out


class IProMP:
    """Interaction ProMP (Maeda et al. 2014/2017) over stacked human+robot DoFs; conditioned on the human DoFs only.

    Parameters
    ----------
    promp : ProMP
        ProMP over ``n_human + n_robot`` DoFs, human DoFs first.
    n_human, n_robot : int

    Attributes
    ----------
    promp : ProMP
    n_human, n_robot : int
    human_dofs : range
        ``range(0, n_human)``.
    robot_dofs : range
        ``range(n_human, n_human + n_robot)``.
    """

    def __init__(self, promp: ProMP, n_human: int, n_robot: int):
        if not isinstance(promp, ProMP):
            raise UserError(f"IProMP: promp must be a ProMP, got {type(promp).__name__}")
        if int(n_human) < 1 or int(n_robot) < 0 or int(n_human) + int(n_robot) != promp.n_dims:
            raise UserError(
                f"IProMP: n_human={n_human} + n_robot={n_robot} must equal the ProMP's "
                f"{promp.n_dims} DoFs (n_human >= 1)"
            )
        self.promp = promp
        self.n_human = int(n_human)
        self.n_robot = int(n_robot)
        self.human_dofs = range(0, self.n_human)
        self.robot_dofs = range(self.n_human, self.n_human + self.n_robot)

    @property
    def basis(self) -> GaussianBasis:
        return self.promp.basis

    @classmethod
    def fit(
        cls,
        phases: Sequence[np.ndarray],
        human_trajs: Sequence[np.ndarray],
        robot_trajs: Sequence[np.ndarray],
        basis: GaussianBasis,
        ridge: float = 1e-6,
        cov_reg: float = 1e-8,
    ) -> "IProMP":
        """Fit from synchronised demonstrations (Maeda et al. 2017, §3).

        ``human_trajs[i]`` (T_i, Dh) and ``robot_trajs[i]`` (T_i, Dr) share ``phases[i]``;
        they are stacked ``[human | robot]`` and fitted with :meth:`ProMP.fit`.
        """
        stacked = stack_demos(human_trajs, robot_trajs, phases)
        n_human = _ncols(human_trajs[0])
        promp = ProMP.fit(phases, stacked, basis, ridge=ridge, cov_reg=cov_reg)
        return cls(promp, n_human, promp.n_dims - n_human)

    def _replace(self, promp: ProMP) -> "IProMP":
        return IProMP(promp, self.n_human, self.n_robot)

    def condition(self, z_obs, human_obs, noise=1e-4) -> "IProMP":
        """Condition on observed human points only; returns a new IProMP.

        Parameters
        ----------
        z_obs : array_like, shape (M,)
        human_obs : array_like, shape (M, Dh)
        noise : float or ndarray
            Observation variance (m^2), see :meth:`ProMP.condition`.
        """
        return self._replace(self.promp.condition(z_obs, human_obs, self.human_dofs, noise))

    def predict(self, z, robot_cov: bool = True) -> Prediction:
        """Human and robot trajectory distributions at phases ``z`` (Maeda et al. 2017, §3).

        ``robot_cov=False`` leaves ``Prediction.robot_cov`` None (a third of the cost when
        only the robot's mean is executed; :meth:`robot_cov` gives it later, the same
        floats).  (Addition to the agreed API.)
        """
        z = np.atleast_1d(np.asarray(z, dtype=float))
        pm = self.promp
        k = pm.basis.n_basis
        phi = pm.basis.cached(z)  # once for the mean and both blocks; grids repeat per step
        mean = phi @ pm.mean.reshape(pm.n_dims, k).T
        hcov = _cov_blocks(phi, pm.cov, k, pm.n_dims, np.arange(self.n_human))
        rcov = self.robot_cov(z) if robot_cov else None
        return Prediction(
            z=z,
            human_mean=mean[:, : self.n_human],
            human_cov=hcov,
            robot_mean=mean[:, self.n_human:],
            robot_cov=rcov,
        )

    def robot_cov(self, z) -> np.ndarray:
        """Per-phase robot covariance ``Psi_t^T Sigma_w[robot] Psi_t`` at ``z``, (T, Dr, Dr)."""
        z = np.atleast_1d(np.asarray(z, dtype=float))
        pm = self.promp
        if not self.n_robot:
            return np.zeros((z.shape[0], 0, 0))
        k = pm.basis.n_basis
        return _cov_blocks(pm.basis.cached(z), pm.cov, k, pm.n_dims, np.arange(self.n_human, pm.n_dims))

    def log_likelihood(self, z_obs, human_obs, noise=1e-4) -> float:
        """``log p(human_obs | model)`` marginalising the weights (Maeda et al. 2017, §5)."""
        return self.promp.log_likelihood(z_obs, human_obs, self.human_dofs, noise)

    def log_likelihood_many(self, z_obs_batch, human_obs, noise=1e-4) -> np.ndarray:
        """:meth:`log_likelihood` under C phase hypotheses, ``z_obs_batch`` (C, M).

        See :meth:`ProMP.log_likelihood_many`.  (Addition to the agreed API.)
        """
        return self.promp.log_likelihood_many(z_obs_batch, human_obs, self.human_dofs, noise)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_human={self.n_human}, n_robot={self.n_robot}, basis={self.basis!r})"


def _ncols(a) -> int:
    a = np.asarray(a)
    return 1 if a.ndim == 1 else int(a.shape[1])

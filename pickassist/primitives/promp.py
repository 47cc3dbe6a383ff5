"""Probabilistic Movement Primitive (Paraschos et al. 2013).

A ProMP is a Gaussian ``p(w) = N(mu_w, Sigma_w)`` over basis weights, so that
``p(tau) = int p(tau | w) p(w) dw`` (Paraschos et al. 2013, §2.1, eqs. 1-3).

Weights are stacked per DoF::

    w = [w_dof0 (K); w_dof1 (K); ...; w_dof(D-1) (K)]        (length D*K)

so that a trajectory point is ``y_t[d] = phi(z_t)^T w[d*K:(d+1)*K]``, i.e.
``y_t = Psi_t^T w`` with ``Psi_t = blockdiag(phi(z_t), ..., phi(z_t))`` (eq. 1).

Observation compression
-----------------------
Conditioning on M points of a DoF ``d`` with noise variances ``r_t`` uses the whitened
design ``A = diag(r)^-1/2 Phi`` (M x K) and its reduced QR ``A = Q U``.  Because
``Q^T (r^-1/2 y) = U w_d + Q^T eps'`` with ``Q^T eps' ~ N(0, I)`` and the orthogonal
complement of ``Q`` carries no information about ``w``, conditioning on the ``min(M, K)``
rows ``U w_d = Q^T r^-1/2 y`` (unit noise) gives *exactly* the same posterior as the M
original rows.  The marginal likelihood differs only by a term that does not depend on
the ProMP, which :meth:`ProMP.log_likelihood` adds back::

    log N(y | .) = log N(Q^T y' | U mu, U Sigma U^T + I)
                   - 1/2 ||y' - Q Q^T y'||^2 - (M - p)/2 log 2 pi - 1/2 sum_t log r_t

This keeps the innovation matrix at most ``len(dofs) * K`` square however many points
are observed, and avoids building the dense ``(M*len(dofs)) x (D*K)`` Kronecker design.
With the noise constant over the points (the usual case) one QR serves all DoFs.

Citation note: equation numbers refer to the NIPS 2013 paper; the conditioning equations
are the ones movement_primitives also labels "(5)" and "(6)".  Section numbers of Maeda
et al. (2014, 2017) are from our reading and were not re-checked against the published
versions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.linalg.lapack import dgeqrf as _geqrf

from pickassist.errors import UserError

from ._linalg import (
    gaussian_loglik_blocks,
    gaussian_update,
    gaussian_update_blocks,
    sample_gaussian,
    symmetrize,
)
from .basis import GaussianBasis

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class _Compressed:
    """Whitened, compressed observation: ``y = H w[cols] + N(0, I)`` plus a constant.

    ``H = blockdiag(blocks[0], ..., blocks[d-1])``, one ``p x K`` block per observed DoF.
    """

    blocks: np.ndarray  # (d, p, K)
    y: np.ndarray  # (d*p,), DoF-major
    cols: np.ndarray | slice  # (d*K,) weight indices (a slice when contiguous)
    log_const: float  # likelihood term not depending on the Gaussian

    @property
    def h(self) -> np.ndarray:
        """Dense block-diagonal ``H``, shape (d*p, d*K) (for the generic kernels)."""
        d, p, k = self.blocks.shape
        h = np.zeros((d * p, d * k))
        for j in range(d):
            h[j * p:(j + 1) * p, j * k:(j + 1) * k] = self.blocks[j]
        return h


def _as_float_array(x, what: str) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{what}: not a numeric array ({exc})") from None
    return a


def _check_finite(a: np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(a)):
        idx = np.argwhere(~np.isfinite(a))[0]
        where = ", ".join(f"{n} {i}" for n, i in zip(("row", "column", "depth"), idx))
        raise UserError(f"{what}: non-finite value at {where or 'index 0'}")


def _noise_matrix(noise, m: int, d: int, what: str) -> np.ndarray:
    """Per-point, per-DoF observation variances, shape (m, d).

    ``noise`` may be a scalar (same variance everywhere), shape (d,) (per DoF) or
    (m, d) (per point and DoF).  Variances are in m^2 and must be > 0.
    """
    a = _as_float_array(noise, what)
    if a.ndim == 0:
        a = np.full((m, d), float(a))
    elif a.shape == (d,):
        a = np.broadcast_to(a, (m, d))
    elif a.shape != (m, d):
        raise UserError(
            f"{what}: noise must be a scalar variance, shape ({d},) per DoF or ({m}, {d}) "
            f"per point; got shape {a.shape}"
        )
    _check_finite(a, what)
    if np.any(a <= 0.0):
        raise UserError(f"{what}: noise variances must be > 0 (use e.g. 1e-10 for near noise-free)")
    return a


class ProMP:
    """Gaussian N(mean, cov) over weights w in R^{D*K}, stacked per DoF: w = [w_dof0 (K); w_dof1 (K); ...].

    Paraschos et al. (2013), §2.1: ``y_t = Psi_t^T w + eps`` (eq. 1), ``p(w; theta) =
    N(w | mu_w, Sigma_w)`` and the marginal ``p(y_t) = N(Psi_t^T mu_w, Psi_t^T Sigma_w
    Psi_t + Sigma_y)`` (eqs. 2-3); conditioning on via-points by eqs. (5)-(6).  Instances are immutable in practice: the arrays are
    read-only and every method returns a new object.

    Parameters
    ----------
    basis : GaussianBasis
    n_dims : int
        Number of DoFs ``D``.
    mean : array_like, shape (D*K,)
    cov : array_like, shape (D*K, D*K)
        Symmetric PSD (it is symmetrised on construction).
    """

    def __init__(self, basis: GaussianBasis, n_dims: int, mean, cov):
        if not isinstance(basis, GaussianBasis):
            raise UserError(f"ProMP: basis must be a GaussianBasis, got {type(basis).__name__}")
        if isinstance(n_dims, bool) or not isinstance(n_dims, (int, np.integer)) or n_dims < 1:
            raise UserError(f"ProMP: n_dims must be a positive integer, got {n_dims!r}")
        n = int(n_dims) * basis.n_basis
        mean = np.array(mean, dtype=float).reshape(-1)
        cov = np.array(cov, dtype=float)
        if mean.shape != (n,):
            raise UserError(f"ProMP: mean must have shape ({n},) = D*K, got {mean.shape}")
        if cov.shape != (n, n):
            raise UserError(f"ProMP: cov must have shape ({n}, {n}), got {cov.shape}")
        _check_finite(mean, "ProMP mean")
        _check_finite(cov, "ProMP cov")
        cov = symmetrize(cov)
        mean.flags.writeable = False
        cov.flags.writeable = False
        self.basis = basis
        self.n_dims = int(n_dims)
        self.mean = mean
        self.cov = cov

    # ------------------------------------------------------------------ fitting
    @staticmethod
    def fit_weights(
        phases: Sequence[np.ndarray],
        trajectories: Sequence[np.ndarray],
        basis: GaussianBasis,
        ridge: float = 1e-6,
    ) -> np.ndarray:
        """Ridge-regressed weights of every demonstration.

        For demonstration ``i`` and every DoF at once (Paraschos et al. 2013, §2.1; the
        per-demonstration least-squares fit used by Maeda et al. 2017, §3)::

            W_i = (Phi_i^T Phi_i + ridge I)^-1 Phi_i^T Y_i        (K x D, Cholesky solve)

        Parameters
        ----------
        phases : sequence of ndarray, each (T_i,)
        trajectories : sequence of ndarray, each (T_i, D)
        basis : GaussianBasis
        ridge : float
            Ridge ``lambda >= 0``.  With ``ridge = 0`` a demonstration needs at least K
            distinct phases.

        Returns
        -------
        ndarray, shape (N, D*K)
            Row ``i`` is ``[W_i[:, 0]; W_i[:, 1]; ...]`` (stacked per DoF).
        """
        ridge = float(ridge)
        if not (math.isfinite(ridge) and ridge >= 0.0):
            raise UserError(f"fit_weights: ridge must be finite and >= 0, got {ridge!r}")
        if len(phases) != len(trajectories):
            raise UserError(
                f"fit_weights: {len(phases)} phase arrays but {len(trajectories)} trajectories"
            )
        if len(phases) == 0:
            raise UserError("fit_weights: no demonstrations given")
        k = basis.n_basis
        out = []
        n_dims = None
        for i, (z, y) in enumerate(zip(phases, trajectories)):
            z = _as_float_array(z, f"demonstration {i} phases").reshape(-1)
            y = _as_float_array(y, f"demonstration {i} trajectory")
            if y.ndim == 1:
                y = y[:, None]
            if y.ndim != 2 or y.shape[0] != z.shape[0]:
                raise UserError(
                    f"demonstration {i}: trajectory shape {y.shape} does not match "
                    f"{z.shape[0]} phases (expected ({z.shape[0]}, D))"
                )
            if y.shape[0] == 0:
                raise UserError(f"demonstration {i}: empty trajectory")
            if n_dims is None:
                n_dims = y.shape[1]
            elif y.shape[1] != n_dims:
                raise UserError(
                    f"demonstration {i}: {y.shape[1]} DoFs, demonstration 0 has {n_dims}"
                )
            _check_finite(z, f"demonstration {i} phases")
            _check_finite(y, f"demonstration {i} trajectory")
            phi = basis(z)
            gram = phi.T @ phi
            gram[np.diag_indices(k)] += ridge
            try:
                fac = cho_factor(gram, lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                raise UserError(
                    f"demonstration {i}: {z.shape[0]} phases do not determine {k} weights "
                    "with ridge=0; use ridge > 0"
                ) from None
            w = cho_solve(fac, phi.T @ y, check_finite=False)  # (K, D)
            out.append(w.T.reshape(-1))
        return np.asarray(out)

    @classmethod
    def fit(
        cls,
        phases: Sequence[np.ndarray],
        trajectories: Sequence[np.ndarray],
        basis: GaussianBasis,
        ridge: float = 1e-6,
        cov_reg: float = 1e-8,
    ) -> "ProMP":
        """Fit ``N(mu_w, Sigma_w)`` to demonstrations (Paraschos et al. 2013, §2.1 / §3).

        Per-demonstration ridge weights (:meth:`fit_weights`), then the maximum-likelihood
        Gaussian over them::

            mu_w    = 1/N sum_i w_i
            Sigma_w = 1/N sum_i (w_i - mu_w)(w_i - mu_w)^T + cov_reg I

        ``cov_reg`` keeps ``Sigma_w`` positive definite when N <= D*K (e.g. one
        demonstration gives ``Sigma_w = cov_reg I``).
        """
        cov_reg = float(cov_reg)
        if not (math.isfinite(cov_reg) and cov_reg >= 0.0):
            raise UserError(f"ProMP.fit: cov_reg must be finite and >= 0, got {cov_reg!r}")
        w = cls.fit_weights(phases, trajectories, basis, ridge)
        n_dims = w.shape[1] // basis.n_basis
        mean, cov = gaussian_of_weights(w, cov_reg)
        return cls(basis, n_dims, mean, cov)

    # ------------------------------------------------------------- trajectories
    def _phi(self, z) -> np.ndarray:
        return self.basis(z)

    def mean_trajectory(self, z) -> np.ndarray:
        """Mean ``Psi_t^T mu_w`` at phases ``z`` (Paraschos et al. 2013, eq. 3).

        Returns
        -------
        ndarray, shape (T, D)
        """
        return self._phi(z) @ self.mean.reshape(self.n_dims, -1).T

    def cov_trajectory(self, z, dofs: Sequence[int] | None = None) -> np.ndarray:
        """Per-phase covariance ``Psi_t^T Sigma_w Psi_t`` (eq. 3), restricted to ``dofs``.

        Parameters
        ----------
        z : array_like, shape (T,)
        dofs : sequence of int, optional
            DoFs to return (default all).  (Addition to the agreed API.)

        Returns
        -------
        ndarray, shape (T, d, d)
            ``out[t, a, b] = phi(z_t)^T Sigma_w[dof_a block, dof_b block] phi(z_t)``.
        """
        phi = self._phi(z)
        dofs = self._dofs(dofs)
        return _cov_blocks(phi, self.cov, self.basis.n_basis, self.n_dims, dofs)

    def var_trajectory(self, z) -> np.ndarray:
        """Per-phase, per-DoF variance (diagonal of :meth:`cov_trajectory`), shape (T, D)."""
        phi = self._phi(z)
        k = self.basis.n_basis
        t = phi.shape[0]
        out = np.empty((t, self.n_dims))
        for d in range(self.n_dims):
            blk = self.cov[d * k:(d + 1) * k, d * k:(d + 1) * k]
            out[:, d] = np.einsum("tk,kl,tl->t", phi, blk, phi)
        return np.clip(out, 0.0, None)

    def sample_trajectories(self, z, n: int, rng: np.random.Generator) -> np.ndarray:
        """Sample ``n`` trajectories: ``w ~ N(mu_w, Sigma_w)``, ``y_t = Psi_t^T w``.

        Parameters
        ----------
        z : array_like, shape (T,)
        n : int
        rng : numpy.random.Generator
            Seeded generator (the only source of randomness).

        Returns
        -------
        ndarray, shape (n, T, D)
        """
        if not isinstance(rng, np.random.Generator):
            raise UserError("sample_trajectories: rng must be a numpy.random.Generator")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise UserError(f"sample_trajectories: n must be an integer >= 0, got {n!r}")
        phi = self._phi(z)
        w = sample_gaussian(self.mean, self.cov, int(n), rng)  # (n, D*K)
        w = w.reshape(int(n), self.n_dims, self.basis.n_basis)
        return np.einsum("tk,ndk->ntd", phi, w)

    # ------------------------------------------------------------- conditioning
    def _dofs(self, dofs) -> np.ndarray:
        if dofs is None:
            return np.arange(self.n_dims)
        if isinstance(dofs, range):
            if len(dofs) == 0 or dofs.step != 1 or dofs.start < 0 or dofs.stop > self.n_dims:
                raise UserError(f"dofs {list(dofs)} out of range for a {self.n_dims}-DoF ProMP")
            return np.arange(dofs.start, dofs.stop)
        arr = np.asarray(list(dofs) if not isinstance(dofs, np.ndarray) else dofs)
        if arr.ndim != 1 or arr.size == 0 or not np.issubdtype(arr.dtype, np.integer):
            raise UserError(f"dofs must be a non-empty sequence of integers, got {dofs!r}")
        if np.any(arr < 0) or np.any(arr >= self.n_dims):
            raise UserError(f"dofs {arr.tolist()} out of range for a {self.n_dims}-DoF ProMP")
        if np.unique(arr).size != arr.size:
            raise UserError(f"dofs {arr.tolist()} contain duplicates")
        return arr.astype(int)

    def _check_obs(self, z_obs, y_obs, dofs, noise):
        """Validate an observation; returns (z, y, dofs, var or None, var_row)."""
        dofs = self._dofs(dofs)
        try:
            z = np.asarray(z_obs, dtype=float).reshape(-1)
            y = np.asarray(y_obs, dtype=float)
        except (TypeError, ValueError) as exc:
            raise UserError(f"z_obs / y_obs: not numeric arrays ({exc})") from None
        m, d = z.shape[0], dofs.shape[0]
        if y.ndim == 1 and d == 1:
            y = y[:, None]
        if y.shape != (m, d):
            raise UserError(
                f"y_obs: expected shape ({m}, {d}) for {m} phases and dofs {dofs.tolist()}, "
                f"got {y.shape}"
            )
        if m == 0:
            raise UserError("z_obs: no observed points")
        if not np.isfinite(y.sum()):
            _check_finite(y, "y_obs")
        if isinstance(noise, (float, int)) and not isinstance(noise, bool):
            if not (math.isfinite(noise) and noise > 0.0):
                raise UserError(f"noise: variance must be > 0 and finite, got {noise!r}")
            var = None  # scalar fast path
            var_row = np.full(d, float(noise))
        else:
            var = _noise_matrix(noise, m, d, "noise")
            var_row = var[0]
            if bool(np.all(var == var_row)):
                var = None
        return z, y, dofs, var, var_row

    def _compress(self, z_obs, y_obs, dofs, noise) -> _Compressed:
        """Whitened, QR-compressed observation (see module docstring).

        The last result is kept, keyed by the exact bytes of the validated phases, points,
        DoFs and noise: the predictor scores an observation under each task
        (:meth:`log_likelihood`) and then conditions the decided task on the very same
        points (:meth:`condition`), so one basis evaluation and QR serve both.  The kept
        arrays are read-only.
        """
        z, y, dofs, var, var_row = self._check_obs(z_obs, y_obs, dofs, noise)
        key = (z.tobytes(), y.shape, y.tobytes(), dofs.tobytes(), var_row.tobytes(),
               None if var is None else var.tobytes())
        hit = getattr(self, "_last_compressed", None)  # absent on instances made by _with
        if hit is not None and hit[0] == key:
            return hit[1]
        obs = self._compress_checked(self._phi(z), y, dofs, var, var_row)
        obs.blocks.flags.writeable = False
        obs.y.flags.writeable = False
        self._last_compressed = (key, obs)
        return obs

    def _compress_checked(self, phi, y, dofs, var, var_row) -> _Compressed:
        """:meth:`_compress` on validated arrays and an evaluated basis ``phi`` (M, K)."""
        m, d = y.shape
        k = self.basis.n_basis
        p = min(m, k)
        blocks = np.empty((d, p, k))
        yc = np.empty(d * p)
        resid2 = 0.0
        if var is None:
            # One QR of the augmented [Phi | Y] shared by all DoFs (noise constant over the
            # points): its R factor is [[U, Q^T Y], [0, R22]], so U and Q^T Y come without
            # forming Q, and the residual norm of column j is the norm of R22's column j.
            # Whitening by sd_j then scales U and Q^T y_j: A_j = Phi / sd_j = Q (U / sd_j).
            aug = np.empty((m, k + d), order="F")  # Fortran order: dgeqrf without a copy
            aug[:, :k] = phi
            aug[:, k:] = y
            r_aug = _qr_r(aug)
            u, qty = r_aug[:p, :k], r_aug[:p, k:]
            sd = np.sqrt(var_row)
            res2 = np.sum(r_aug[p:, k:] ** 2, axis=0)  # (d,)
            np.divide(u[None, :, :], sd[:, None, None], out=blocks)
            yc[:] = (qty / sd).T.reshape(-1)
            resid2 = float(np.sum(res2 / var_row))
            sum_log_var = m * float(np.sum(np.log(var_row)))
        else:
            for j in range(d):
                sd = np.sqrt(var[:, j])
                aug = np.empty((m, k + 1), order="F")
                aug[:, :k] = phi / sd[:, None]
                aug[:, k] = y[:, j] / sd
                r_aug = _qr_r(aug)
                blocks[j] = r_aug[:p, :k]
                yc[j * p:(j + 1) * p] = r_aug[:p, k]
                resid2 += float(np.sum(r_aug[p:, k] ** 2))
            sum_log_var = float(np.sum(np.log(var)))
        dl = dofs.tolist()
        if dl == list(range(dl[0], dl[0] + d)):
            cols = slice(dl[0] * k, (dl[0] + d) * k)  # a view, not a copy
        else:
            cols = (dofs[:, None] * k + np.arange(k)[None, :]).reshape(-1)
        log_const = -0.5 * (resid2 + (m * d - d * p) * _LOG_2PI + sum_log_var)
        return _Compressed(blocks=blocks, y=yc, cols=cols, log_const=log_const)

    def _with(self, mean, cov) -> "ProMP":
        """New ProMP with the same basis, skipping validation (internal, trusted arrays).

        ``cov`` must already be exactly symmetric (as returned by the update kernels).
        """
        new = object.__new__(type(self))
        mean = np.asarray(mean, dtype=float)
        cov = np.asarray(cov, dtype=float)
        mean.flags.writeable = False
        cov.flags.writeable = False
        new.basis = self.basis
        new.n_dims = self.n_dims
        new.mean = mean
        new.cov = cov
        return new

    def condition(
        self,
        z_obs,
        y_obs,
        dofs: Sequence[int] | None = None,
        noise: float | np.ndarray = 1e-4,
    ) -> "ProMP":
        """Condition on observed points of some DoFs (Paraschos et al. 2013, eqs. 5-6).

        Model ``y = Psi w + eps``, ``eps ~ N(0, noise)``; the Kalman/Gaussian update is
        done in innovation form on the QR-compressed observation (module docstring).

        Parameters
        ----------
        z_obs : array_like, shape (M,)
            Phases of the observed points.
        y_obs : array_like, shape (M, len(dofs))
        dofs : sequence of int, optional
            Observed DoFs (default all).
        noise : float or ndarray
            Observation noise *variance* (m^2): scalar, per DoF ``(len(dofs),)`` or per
            point ``(M, len(dofs))``; must be > 0.

        Returns
        -------
        ProMP
            A new ProMP; ``self`` is unchanged.
        """
        obs = self._compress(z_obs, y_obs, dofs, noise)
        mean, cov, _ = gaussian_update_blocks(self.mean, self.cov, obs.blocks, obs.y, obs.cols)
        return self._with(mean, cov)

    def log_likelihood(self, z_obs, y_obs, dofs=None, noise=1e-4) -> float:
        """``log N(y | Psi mu_w, Psi Sigma_w Psi^T + R)``, the ProMP evidence of the points.

        Used for phase estimation and task recognition (Maeda et al. 2017, §4-5).
        Arguments as in :meth:`condition`.
        """
        obs = self._compress(z_obs, y_obs, dofs, noise)
        return obs.log_const + gaussian_loglik_blocks(self.mean, self.cov, obs.blocks, obs.y, obs.cols)

    def log_likelihood_many(self, z_obs_batch, y_obs, dofs=None, noise=1e-4) -> np.ndarray:
        """:meth:`log_likelihood` of the same points under C phase hypotheses.

        Equal to ``[self.log_likelihood(z, y_obs, dofs, noise) for z in z_obs_batch]``
        but validates once and evaluates the basis for all hypotheses in one call (used
        by :func:`pickassist.phase.alpha.estimate_alpha`).  (Addition to the agreed API.)

        Parameters
        ----------
        z_obs_batch : array_like, shape (C, M)
        y_obs : array_like, shape (M, len(dofs))
        dofs, noise
            As :meth:`condition`.

        Returns
        -------
        ndarray, shape (C,)
        """
        zb = _as_float_array(z_obs_batch, "z_obs_batch")
        if zb.ndim != 2 or zb.shape[0] == 0:
            raise UserError(f"z_obs_batch: expected shape (C, M) with C >= 1, got {zb.shape}")
        _, y, dofs_a, var, var_row = self._check_obs(zb[0], y_obs, dofs, noise)
        c_n, m = zb.shape
        phi_all = self._phi(zb.reshape(-1)).reshape(c_n, m, self.basis.n_basis)
        out = np.empty(c_n)
        for c in range(c_n):
            obs = self._compress_checked(phi_all[c], y, dofs_a, var, var_row)
            out[c] = obs.log_const + gaussian_loglik_blocks(
                self.mean, self.cov, obs.blocks, obs.y, obs.cols
            )
        return out

    def condition_linear(self, H, y, R) -> "ProMP":
        """Generic linear-Gaussian update: observe ``y = H w + eps``, ``eps ~ N(0, R)``.

        ``mu' = mu + Sigma H^T S^-1 (y - H mu)``, ``Sigma' = Sigma - Sigma H^T S^-1 H Sigma``,
        ``S = H Sigma H^T + R`` (Paraschos et al. 2013, eqs. 5-6 with a general ``H``).

        Parameters
        ----------
        H : array_like, shape (p, D*K)
        y : array_like, shape (p,)
        R : array_like, shape (p, p), or scalar (times identity)
            Symmetric PSD; ``R = 0`` is allowed when ``H Sigma H^T`` is positive definite.

        Returns
        -------
        ProMP
        """
        h, yv, r = _check_linear(H, y, R, self.mean.shape[0])
        mean, cov, _ = gaussian_update(self.mean, self.cov, h, yv, r, None)
        return self._with(mean, cov)

    def __repr__(self) -> str:
        return f"ProMP(n_dims={self.n_dims}, basis={self.basis!r})"


def _check_linear(H, y, R, n: int):
    h = _as_float_array(H, "condition_linear H")
    if h.ndim == 1:
        h = h[None, :]
    if h.ndim != 2 or h.shape[1] != n:
        raise UserError(f"condition_linear: H must have shape (p, {n}), got {h.shape}")
    p = h.shape[0]
    yv = _as_float_array(y, "condition_linear y").reshape(-1)
    if yv.shape != (p,):
        raise UserError(f"condition_linear: y must have shape ({p},), got {yv.shape}")
    r = _as_float_array(R, "condition_linear R")
    if r.ndim == 0:
        r = float(r) * np.eye(p)
    if r.shape != (p, p):
        raise UserError(f"condition_linear: R must have shape ({p}, {p}), got {r.shape}")
    for a, what in ((h, "H"), (yv, "y"), (r, "R")):
        _check_finite(a, f"condition_linear {what}")
    return h, yv, symmetrize(r)


_UPPER_MASKS: dict[tuple[int, int], np.ndarray] = {}


def _upper_mask(rows: int, cols: int) -> np.ndarray:
    """Cached float mask of the upper triangle/trapezoid (1 on and above the diagonal)."""
    mask = _UPPER_MASKS.get((rows, cols))
    if mask is None:
        mask = np.triu(np.ones((rows, cols)))
        mask.flags.writeable = False
        if len(_UPPER_MASKS) < 256:
            _UPPER_MASKS[(rows, cols)] = mask
    return mask


def _qr_r(a: np.ndarray) -> np.ndarray:
    """Upper-triangular/trapezoidal R of the QR of ``a`` (LAPACK dgeqrf, Q not formed).

    ``a`` should be Fortran-ordered (then no copy is made and it is overwritten); a
    C-ordered input is copied.  Returns R, shape (min(M, n), n).
    """
    if not a.flags.f_contiguous:
        a = np.asfortranarray(a)
    qr, _, _, info = _geqrf(a, overwrite_a=1)
    if info != 0:  # pragma: no cover - only on an illegal argument
        raise np.linalg.LinAlgError(f"dgeqrf failed (info={info})")
    r = qr[: min(a.shape)]
    return r * _upper_mask(*r.shape)  # np.triu is ~6x slower at this size


def gaussian_of_weights(w: np.ndarray, cov_reg: float) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-likelihood Gaussian over weight rows ``w`` (N, n), plus ``cov_reg * I``."""
    mean = w.mean(axis=0)
    c = w - mean
    cov = (c.T @ c) / w.shape[0]
    cov[np.diag_indices_from(cov)] += cov_reg
    return mean, symmetrize(cov)


def _cov_blocks(phi, cov, k, n_dims, dofs) -> np.ndarray:
    """``out[t, a, b] = phi_t^T Sigma[dofs[a] block, dofs[b] block] phi_t``, shape (T, d, d).

    One matrix product ``Phi (T x K)`` times the ``K x (d*K)`` row blocks of the selected
    covariance, then a contraction with ``phi_t``; no ``(T*d) x (D*K)`` design matrix.
    """
    d = dofs.shape[0]
    dl = dofs.tolist()
    if d == n_dims and dl == list(range(n_dims)):
        sub = cov
    elif dl == list(range(dl[0], dl[0] + d)):
        sub = cov[dl[0] * k:(dl[0] + d) * k, dl[0] * k:(dl[0] + d) * k]
    else:
        cols = (dofs[:, None] * k + np.arange(k)[None, :]).reshape(-1)
        sub = cov[np.ix_(cols, cols)]
    t = phi.shape[0]
    # a[a, t, (b, l)] = phi_t^T Sigma[a block, (b, l)]   (d batched T x K x dK products)
    a = phi @ sub.reshape(d, k, d * k)
    # out[a, t, b] = a[a, t, b, :] . phi_t               (batched matrix-vector products)
    out = (a.reshape(d, t, d, k) @ phi[None, :, :, None])[..., 0]
    return symmetrize(out.transpose(1, 0, 2))

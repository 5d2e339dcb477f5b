"""The GMM policy Omega^q of the paper (§3.2): a mixture over [t, q], read out by GMR as q(t).

Search parameters Theta = {mu_i, a_i,1} for i = 1..K, packed per component as
``theta = [mu_1, a_1, mu_2, a_2, ..., mu_K, a_K]``, where mu_i is the component mean and
a_i,1 = sqrt(lambda_1) v_1 the scaled first (largest) eigenvector of Sigma_i. By default both include the
context (time) coordinate, i.e. they are the full (1+D)-vectors of the joint model (so exploration may also
move and re-orient components in time); with ``explore_context=False`` only their q part (D entries each) is
searched and the time coordinates are kept. Each covariance is Sigma_i = a_i a_i^T + R_i with the residual
R_i (the other eigen-directions, plus a floor along v_1) fixed at construction: R_i is SPD, so every Theta
gives SPD covariances. The policy stores a_i and R_i, so ``with_theta(to_theta())`` and
``to_theta(with_theta(theta))`` round-trip exactly.

Sign convention for v_1: its entry of largest magnitude is positive (ties: the first such entry).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from stiffflop_mj.learning.gmm import GMM

__all__ = ["GMMPolicy"]


def _first_axis(cov: np.ndarray, eig_floor_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """Split an SPD (n, n) matrix into a = sqrt(l1) v1 (sign-fixed) and an SPD residual R."""
    lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
    l1 = max(float(lam[-1]), 0.0)
    v1 = V[:, -1]
    j = int(np.argmax(np.abs(v1)))
    if v1[j] < 0:
        v1 = -v1
    floor = eig_floor_rel * l1 if l1 > 0 else eig_floor_rel
    rest = np.maximum(lam[:-1], floor)
    Vr = V[:, :-1]
    R = (Vr * rest) @ Vr.T + floor * np.outer(v1, v1)
    return np.sqrt(l1) * v1, 0.5 * (R + R.T)


@dataclass(frozen=True, eq=False)
class GMMPolicy:
    """GMM policy over [t, q] (dimension 1+D, context = dimension 0).

    priors (K,), means (K, 1+D), first_axes a_i,1 (K, 1+D), residuals R_i (K, 1+D, 1+D) SPD.
    ``covariances`` (K, 1+D, 1+D) = a a^T + R is derived. Build with ``from_gmm`` or ``from_params``.
    """

    priors: np.ndarray
    means: np.ndarray
    first_axes: np.ndarray
    residuals: np.ndarray
    explore_context: bool = True
    covariances: np.ndarray = field(init=False, repr=False)
    _gmm: GMM = field(init=False, repr=False)

    def __post_init__(self) -> None:
        priors = np.array(self.priors, dtype=float)
        means = np.array(self.means, dtype=float)
        axes = np.array(self.first_axes, dtype=float)
        res = np.array(self.residuals, dtype=float)
        if priors.ndim != 1 or priors.size == 0:
            raise ValueError(f"priors must have shape (K,), got {priors.shape}")
        K = priors.size
        if means.ndim != 2 or means.shape[0] != K or means.shape[1] < 2:
            raise ValueError(f"means must have shape ({K}, 1+D) with D >= 1, got {means.shape}")
        n = means.shape[1]
        if axes.shape != (K, n):
            raise ValueError(f"first_axes must have shape ({K}, {n}), got {axes.shape}")
        if res.shape != (K, n, n):
            raise ValueError(f"residuals must have shape ({K}, {n}, {n}), got {res.shape}")
        for name, arr in (("priors", priors), ("means", means), ("first_axes", axes), ("residuals", res)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contain NaN or infinite values")
        if np.any(priors < 0) or abs(priors.sum() - 1.0) > 1e-8:
            raise ValueError(f"priors must be non-negative and sum to 1, got sum {priors.sum()!r}")
        if np.abs(res - res.transpose(0, 2, 1)).max() > 1e-12 * max(1.0, float(np.abs(res).max())):
            raise ValueError("residuals must be symmetric")
        res = 0.5 * (res + res.transpose(0, 2, 1))  # a no-op on exactly symmetric input
        try:
            np.linalg.cholesky(res)
        except np.linalg.LinAlgError:
            raise ValueError("residuals must be positive definite") from None
        if not isinstance(self.explore_context, (bool, np.bool_)):
            raise ValueError(f"explore_context must be a bool, got {self.explore_context!r}")
        covs = axes[:, :, None] * axes[:, None, :] + res
        for name, arr in (
            ("priors", priors),
            ("means", means),
            ("first_axes", axes),
            ("residuals", res),
            ("covariances", covs),
        ):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "explore_context", bool(self.explore_context))
        object.__setattr__(self, "_gmm", GMM.from_params(priors, means, covs))

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_params(
        cls,
        priors: object,
        means: object,
        covariances: object,
        *,
        explore_context: bool = True,
        eig_floor_rel: float = 1e-9,
    ) -> GMMPolicy:
        """Policy from joint GMM parameters over [t, q]: priors (K,), means (K, 1+D), covs (K, 1+D, 1+D).

        Eigenvalues of each residual are floored at eig_floor_rel * lambda_1 (also along v_1), so the
        policy's covariances equal the given ones up to that relative floor.
        """
        if not (np.isfinite(eig_floor_rel) and 0 < eig_floor_rel < 1):
            raise ValueError(f"eig_floor_rel must be in (0, 1), got {eig_floor_rel!r}")
        gmm = GMM.from_params(priors, means, covariances)  # validates shapes, symmetry, PD
        axes = np.empty_like(gmm.means)
        res = np.empty_like(gmm.covariances)
        for k in range(gmm.n_components):
            axes[k], res[k] = _first_axis(gmm.covariances[k], eig_floor_rel)
        return cls(gmm.priors, gmm.means, axes, res, explore_context=explore_context)

    @classmethod
    def from_gmm(cls, gmm: GMM, *, explore_context: bool = True, eig_floor_rel: float = 1e-9) -> GMMPolicy:
        """Policy from a fitted GMM on [t, q] (time is dimension 0)."""
        if not isinstance(gmm, GMM) or gmm.means is None:
            raise ValueError("gmm must be a fitted stiffflop_mj.gmm.GMM")
        return cls.from_params(
            gmm.priors,
            gmm.means,
            gmm.covariances,
            explore_context=explore_context,
            eig_floor_rel=eig_floor_rel,
        )

    # ----------------------------------------------------------------- sizes
    @property
    def n_components(self) -> int:
        return int(self.priors.size)

    @property
    def n_outputs(self) -> int:
        """D, the dimension of q."""
        return int(self.means.shape[1] - 1)

    @property
    def n_params(self) -> int:
        """P = len(theta) = K * 2 * (1+D), or K * 2 * D with explore_context=False."""
        per = self.means.shape[1] if self.explore_context else self.n_outputs
        return self.n_components * 2 * per

    @property
    def gmm(self) -> GMM:
        """The joint GMM over [t, q] (shared, do not refit)."""
        return self._gmm

    # ----------------------------------------------------------------- readout
    def predict(self, t: object) -> np.ndarray:
        """GMR mean q(t). t (T,) [context units, e.g. s] -> (T, D)."""
        mean, _ = self._gmm.condition([0], self._check_t(t), cov=None)
        return mean

    def predict_with_cov(self, t: object, *, cov: Literal["total", "eq2"] = "total") -> tuple[np.ndarray, np.ndarray]:
        """GMR mean (T, D) and covariance (T, D, D) of q given t (T,); cov as in ``GMM.condition``."""
        if cov not in ("total", "eq2"):
            raise ValueError(f"cov must be 'total' or 'eq2', got {cov!r}")
        return self._gmm.condition([0], self._check_t(t), cov=cov)

    def responsibilities(self, t: object) -> np.ndarray:
        """h_i(t), the activation of each component over time. t (T,) -> (T, K)."""
        return self._gmm.condition([0], self._check_t(t), cov=None, return_responsibilities=True)[2]

    @staticmethod
    def _check_t(t: object) -> np.ndarray:
        ta = np.asarray(t, dtype=float)
        if ta.ndim != 1 or ta.size == 0:
            raise ValueError(f"t must be a non-empty 1-D array (T,), got shape {ta.shape}")
        if not np.all(np.isfinite(ta)):
            raise ValueError("t contains NaN or infinite values")
        return ta[:, None]

    # ----------------------------------------------------------------- search parameters
    def to_theta(self) -> np.ndarray:
        """Theta packed as [mu_1, a_1, ..., mu_K, a_K] (P,)."""
        sl = slice(None) if self.explore_context else slice(1, None)
        return np.concatenate([self.means[:, sl], self.first_axes[:, sl]], axis=1).reshape(-1)

    def with_theta(self, theta: object) -> GMMPolicy:
        """A new policy with means and first axes from theta (P,); priors and residuals kept."""
        th = np.asarray(theta, dtype=float)
        if th.shape != (self.n_params,):
            raise ValueError(f"theta must have shape ({self.n_params},), got {th.shape}")
        if not np.all(np.isfinite(th)):
            raise ValueError("theta contains NaN or infinite values")
        blocks = th.reshape(self.n_components, 2, -1)
        means = np.array(self.means)
        axes = np.array(self.first_axes)
        sl = slice(None) if self.explore_context else slice(1, None)
        means[:, sl] = blocks[:, 0]
        axes[:, sl] = blocks[:, 1]
        return GMMPolicy(self.priors, means, axes, self.residuals, explore_context=self.explore_context)

    def component_of_theta(self) -> np.ndarray:
        """The component each entry of theta belongs to (P,): labels 0..K-1 in the packing order."""
        return np.repeat(np.arange(self.n_components), self.n_params // self.n_components)

    def theta_variances(self) -> np.ndarray:
        """A per-parameter scale (P,): the variance of each coordinate within its component, diag(Sigma_i).

        Useful to shape RWEM's cov0 / min_cov, e.g. ``min_cov = 0.01 * policy.theta_variances()``.
        """
        var = np.diagonal(self.covariances, axis1=1, axis2=2)
        if not self.explore_context:
            var = var[:, 1:]
        return np.concatenate([var, var], axis=1).reshape(-1)

    # ----------------------------------------------------------------- readout fit
    def with_readout_fit(self, t: object, outputs: object, *, exact_at: object = ()) -> GMMPolicy:
        """The policy whose GMR mean best matches ``outputs`` (T, D) at ``t`` (T,) in least squares, and
        exactly at the samples ``exact_at`` (indices into t; as closely as the K components allow).

        Only the output part of the means moves: with priors, time coordinates and covariances fixed the
        responsibilities h_i(t) are fixed and the GMR mean sum_i h_i(t) (mu_i^q + A_i (t - mu_i^t)) is
        affine in the mu_i^q, so this is one equality-constrained linear least-squares solve (its KKT
        system). EM fits the joint density of [t, q]; this fits what the policy executes.
        """
        ta = self._check_t(t)[:, 0]
        Y = np.asarray(outputs, dtype=float)
        if Y.shape != (ta.size, self.n_outputs) or not np.all(np.isfinite(Y)):
            raise ValueError(f"outputs must be finite with shape ({ta.size}, {self.n_outputs}), got {Y.shape}")
        idx = np.unique(np.asarray(exact_at, dtype=int).reshape(-1))  # a repeated index would make the KKT singular
        if idx.size and (idx.min() < 0 or idx.max() >= ta.size):
            raise ValueError(f"exact_at: sample indices must lie in [0, {ta.size}), got {idx.tolist()}")
        H = self.responsibilities(ta)  # (T, K)
        offset = self.predict(ta) - H @ self.means[:, 1:]  # the part of the readout the means do not set
        target = Y - offset
        K, J = H.shape[1], idx.size
        kkt = np.block([[H.T @ H, H[idx].T], [H[idx], np.zeros((J, J))]])
        rhs = np.vstack([H.T @ target, target[idx]])
        solution = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
        means = np.array(self.means)
        means[:, 1:] = solution[:K]
        return GMMPolicy(self.priors, means, self.first_axes, self.residuals, explore_context=self.explore_context)

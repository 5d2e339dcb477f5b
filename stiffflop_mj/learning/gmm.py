"""Gaussian mixture models: weighted EM with k-means init (paper Eq. 1), BIC, and GMR (paper Eq. 2).

Arrays in, arrays out; nothing here knows about robots. Sample weights are *frequency* weights: an integer
weight n is the same as n copies of the row, a zero weight the same as removing the row (also for BIC, whose
sample count is ``sum(weights)``). All log-densities go through per-component Cholesky factors; there is no
Python loop over samples or queries (only over the K components).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from stiffflop_mj.learning.checks import as_rng

__all__ = ["GMM", "NotFittedError", "select_n_components"]

_LOG_2PI = float(np.log(2.0 * np.pi))
_EPS = float(np.finfo(float).eps)


class NotFittedError(ValueError):
    """A GMM method needing parameters was called before ``fit`` or ``from_params``."""


def _check_data(X: object, *, name: str = "X", n_features: int | None = None) -> np.ndarray:
    arr = np.asarray(X, dtype=float)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array (n_samples, n_features), got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} must be non-empty, got shape {arr.shape}")
    if n_features is not None and arr.shape[1] != n_features:
        raise ValueError(f"{name} has {arr.shape[1]} features, the model has {n_features}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def _check_weights(weights: object, n_samples: int) -> np.ndarray:
    if weights is None:
        return np.ones(n_samples)
    w = np.asarray(weights, dtype=float)
    if w.shape != (n_samples,):
        raise ValueError(f"weights must have shape ({n_samples},), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ValueError("weights contain NaN or infinite values")
    if np.any(w < 0):
        raise ValueError(f"weights must be non-negative, got minimum {w.min():g}")
    with np.errstate(over="ignore"):  # an overflowing sum is refused just below
        total = w.sum()
    if not total > 0:
        raise ValueError("weights must not all be zero")
    if not np.isfinite(total):
        raise ValueError("weights: their sum overflows; rescale them (they are frequencies)")
    return w


def logsumexp(a: np.ndarray, axis: int, keepdims: bool = False) -> np.ndarray:
    """log(sum(exp(a))) along an axis, stable for -inf entries."""
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    return out if keepdims else np.squeeze(out, axis=axis)


def _log_priors(priors: np.ndarray) -> np.ndarray:
    """log(priors) with log(0) = -inf and no warning."""
    return np.log(priors, out=np.full(priors.shape, -np.inf), where=priors > 0)


def _cholesky_factors(covariances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Precision factors P_k (Sigma_k^-1 = P_k P_k^T), log|Sigma_k|^-1/2. (K, D, D) -> (K, D, D), (K,)."""
    L = np.linalg.cholesky(covariances)  # raises LinAlgError if any is not PD
    prec_chol = np.linalg.inv(L).transpose(0, 2, 1)
    half_log_det_prec = -np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)
    return prec_chol, half_log_det_prec


def _log_gauss(X: np.ndarray, means: np.ndarray, prec_chol: np.ndarray, half_log_det_prec: np.ndarray) -> np.ndarray:
    """log N(x_n | mu_k, Sigma_k). X (N, D) -> (N, K)."""
    N, D = X.shape
    K = means.shape[0]
    out = np.empty((N, K))
    for k in range(K):
        y = X @ prec_chol[k] - means[k] @ prec_chol[k]
        out[:, k] = np.einsum("nd,nd->n", y, y)
    out *= -0.5
    out += half_log_det_prec - 0.5 * D * _LOG_2PI
    return out


def _weighted_cov(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    mu = w @ X / w.sum()
    diff = X - mu
    return (w * diff.T) @ diff / w.sum()


class GMM:
    """Gaussian mixture with full covariances, fitted by weighted EM (paper Eq. 1).

    ``GMM(K).fit(X (N, D), weights (N,))`` -> ``.priors (K,)``, ``.means (K, D)``,
    ``.covariances (K, D, D)``. ``init``: ``"kmeans"`` (weighted greedy k-means++ then Lloyd, paper §3.1),
    ``"random"`` (K weighted-random rows as centers) or an array (K, D) of initial centers (deterministic:
    rows are hard-assigned to the nearest one). ``reg_covar`` is added to every covariance diagonal; EM
    stops when the weighted mean log-likelihood changes by less than ``tol``. ``n_init`` restarts keep the
    best likelihood. Empty components (no responsibility mass) and collapsed ones (covariance not positive
    definite) are re-seeded on the worst-explained sample. After ``fit``: ``converged_``, ``n_iter_``,
    ``lower_bound_`` (final weighted mean log-likelihood).
    """

    def __init__(
        self,
        n_components: int,
        *,
        reg_covar: float = 1e-6,
        max_iter: int = 200,
        tol: float = 1e-6,
        init: Literal["kmeans", "random"] | np.ndarray = "kmeans",
        n_init: int = 1,
        rng: np.random.Generator | int | None = None,
    ) -> None:
        if isinstance(n_components, bool) or not isinstance(n_components, (int, np.integer)) or n_components < 1:
            raise ValueError(f"n_components must be a positive integer, got {n_components!r}")
        if not (np.isfinite(reg_covar) and reg_covar >= 0):
            raise ValueError(f"reg_covar must be finite and >= 0, got {reg_covar!r}")
        if not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
        if not (np.isfinite(tol) and tol >= 0):
            raise ValueError(f"tol must be finite and >= 0, got {tol!r}")
        if not isinstance(n_init, (int, np.integer)) or n_init < 1:
            raise ValueError(f"n_init must be a positive integer, got {n_init!r}")
        if isinstance(init, str):
            if init not in ("kmeans", "random"):
                raise ValueError(f"init must be 'kmeans', 'random' or an array of centers, got {init!r}")
        else:
            init = np.array(init, dtype=float)
            if init.ndim != 2 or init.shape[0] != n_components or not np.all(np.isfinite(init)):
                raise ValueError(f"init centers must be a finite ({n_components}, D) array, got shape {init.shape}")
        self.n_components = int(n_components)
        self.reg_covar = float(reg_covar)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.init = init
        self.n_init = int(n_init)
        if not (rng is None or isinstance(rng, (np.random.Generator, int, np.integer))):
            raise ValueError(f"rng must be a numpy Generator, an int seed or None, got {type(rng).__name__}")
        self._rng_arg = rng
        self._rng: np.random.Generator | None = None
        self.priors: np.ndarray | None = None
        self.means: np.ndarray | None = None
        self.covariances: np.ndarray | None = None
        self.converged_: bool = False
        self.n_iter_: int = 0
        self.lower_bound_: float = -np.inf
        self._cond_cache: dict[tuple[int, ...], tuple[np.ndarray, ...]] = {}

    @property
    def rng(self) -> np.random.Generator:
        """The generator used by initialization (created on first use from the ``rng`` argument)."""
        if self._rng is None:
            self._rng = as_rng(self._rng_arg)
        return self._rng

    # ----------------------------------------------------------------- parameters
    @classmethod
    def from_params(cls, priors: object, means: object, covariances: object) -> GMM:
        """A fitted-looking GMM from given parameters: priors (K,), means (K, D), covariances (K, D, D)."""
        priors = np.array(priors, dtype=float)
        means = np.array(means, dtype=float)
        covariances = np.array(covariances, dtype=float)
        if priors.ndim != 1 or priors.size == 0:
            raise ValueError(f"priors must have shape (K,), got {priors.shape}")
        K = priors.size
        if means.ndim != 2 or means.shape[0] != K:
            raise ValueError(f"means must have shape ({K}, D), got {means.shape}")
        D = means.shape[1]
        if covariances.shape != (K, D, D):
            raise ValueError(f"covariances must have shape ({K}, {D}, {D}), got {covariances.shape}")
        for name, arr in (("priors", priors), ("means", means), ("covariances", covariances)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contain NaN or infinite values")
        if np.any(priors < 0) or abs(priors.sum() - 1.0) > 1e-8:
            raise ValueError(f"priors must be non-negative and sum to 1, got sum {priors.sum()!r}")
        scale = max(1.0, float(np.abs(covariances).max()))
        if np.abs(covariances - covariances.transpose(0, 2, 1)).max() > 1e-10 * scale:
            raise ValueError("covariances must be symmetric")
        gmm = cls(K)
        gmm._set_params(priors / priors.sum(), means, 0.5 * (covariances + covariances.transpose(0, 2, 1)))
        return gmm

    def _set_params(self, priors: np.ndarray, means: np.ndarray, covariances: np.ndarray) -> None:
        try:
            prec_chol, hldp = _cholesky_factors(covariances)
        except np.linalg.LinAlgError:
            raise ValueError("covariances must be positive definite") from None
        self.priors, self.means, self.covariances = priors, means, covariances
        self._prec_chol, self._half_log_det_prec = prec_chol, hldp
        self._cond_cache = {}

    def _check_fitted(self) -> None:
        if self.means is None:
            raise NotFittedError("this GMM has no parameters yet: call fit() or use GMM.from_params()")

    @property
    def n_features(self) -> int:
        self._check_fitted()
        return int(self.means.shape[1])

    def n_parameters(self) -> int:
        """Free parameters for full covariances: K-1 priors + K D means + K D (D+1)/2 covariances."""
        K, D = self.n_components, self.n_features
        return K - 1 + K * D + K * D * (D + 1) // 2

    # ----------------------------------------------------------------- fitting
    def fit(self, X: object, weights: object = None) -> GMM:
        """EM on X (N, D) with optional non-negative frequency weights (N,). Returns self."""
        X = _check_data(X)
        w = _check_weights(weights, X.shape[0])
        keep = w > 0
        X, w = X[keep], w[keep]
        K = self.n_components
        if X.shape[0] < K:
            raise ValueError(f"need at least n_components={K} samples with positive weight, got {X.shape[0]}")
        if isinstance(self.init, np.ndarray) and self.init.shape[1] != X.shape[1]:
            raise ValueError(f"init centers have {self.init.shape[1]} features, X has {X.shape[1]}")
        best = None
        for _ in range(self.n_init):
            result = self._fit_once(X, w)
            if best is None or result[3] > best[3]:
                best = result
        params, converged, n_iter, ll = best
        if not (math.isfinite(ll) and all(np.all(np.isfinite(a)) for a in params)):
            raise ValueError("X: EM overflowed (non-finite means or covariances); the data's magnitude is too "
                             "large, rescale it")
        self._set_params(*params)
        self.converged_, self.n_iter_, self.lower_bound_ = converged, n_iter, ll
        return self

    def _fit_once(self, X: np.ndarray, w: np.ndarray) -> tuple[tuple[np.ndarray, ...], bool, int, float]:
        K = self.n_components
        centers = self._initial_centers(X, w)
        d2 = _sq_dists(X, centers)
        resp = np.zeros((X.shape[0], K))
        resp[np.arange(X.shape[0]), np.argmin(d2, axis=1)] = 1.0
        wtot = w.sum()
        data_cov = _weighted_cov(X, w) + self.reg_covar * np.eye(X.shape[1])
        try:
            np.linalg.cholesky(data_cov)
        except np.linalg.LinAlgError:
            raise ValueError("X is degenerate (its covariance is singular): use reg_covar > 0") from None
        priors, means, covs = self._m_step(X, w, resp)
        ll_prev = -np.inf
        converged = False
        n_iter = 0
        ll = -np.inf
        for n_iter in range(1, self.max_iter + 1):  # noqa: B007 (n_iter is reported)
            priors, means, covs, reseeded, chol = self._repair(X, w, priors, means, covs, data_cov, wtot)
            log_p = _log_gauss(X, means, *chol) + np.log(priors)
            lse = logsumexp(log_p, axis=1)
            ll = float(w @ lse / wtot)
            if not reseeded and abs(ll - ll_prev) < self.tol:
                converged = True
                break
            ll_prev = ll if not reseeded else -np.inf
            resp = np.exp(log_p - lse[:, None])
            priors, means, covs = self._m_step(X, w, resp)
        if not converged:
            # parameters were updated after the last likelihood evaluation: keep them consistent
            priors, means, covs, _, chol = self._repair(X, w, priors, means, covs, data_cov, wtot)
            ll = float(w @ logsumexp(_log_gauss(X, means, *chol) + np.log(priors), axis=1) / wtot)
        return (priors, means, covs), converged, n_iter, ll

    def _m_step(self, X: np.ndarray, w: np.ndarray, resp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        K, D = self.n_components, X.shape[1]
        wr = resp * w[:, None]
        nk = wr.sum(axis=0)
        safe = np.where(nk > 0, nk, 1.0)
        means = (wr.T @ X) / safe[:, None]
        covs = np.empty((K, D, D))
        for k in range(K):
            diff = X - means[k]
            covs[k] = (wr[:, k] * diff.T) @ diff / safe[k]
            covs[k].flat[:: D + 1] += self.reg_covar
        return nk / nk.sum(), means, covs

    def _repair(
        self,
        X: np.ndarray,
        w: np.ndarray,
        priors: np.ndarray,
        means: np.ndarray,
        covs: np.ndarray,
        data_cov: np.ndarray,
        wtot: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, tuple[np.ndarray, np.ndarray]]:
        """Re-seed empty / non-PD components. -> parameters, whether any was re-seeded, Cholesky factors."""
        K, D = means.shape
        bad = priors <= 1e-12
        prec_chol = np.empty_like(covs)
        hldp = np.zeros(K)
        try:
            if bad.any():
                raise np.linalg.LinAlgError
            prec_chol, hldp = _cholesky_factors(covs)
            return priors, means, covs, False, (prec_chol, hldp)
        except np.linalg.LinAlgError:
            for k in range(K):  # find the culprits one by one (rare path)
                if bad[k]:
                    continue
                try:
                    pc, hl = _cholesky_factors(covs[k : k + 1])
                except np.linalg.LinAlgError:
                    bad[k] = True
                    continue
                prec_chol[k], hldp[k] = pc[0], hl[0]
        priors, means, covs = priors.copy(), means.copy(), covs.copy()
        good = ~bad
        if good.any():
            log_p = _log_gauss(X, means[good], prec_chol[good], hldp[good]) + np.log(priors[good])
            score = logsumexp(log_p, axis=1)
        else:
            score = np.zeros(X.shape[0])
        seed_cov = data_cov * (1.0 / K) ** (2.0 / D)
        seed_cov.flat[:: D + 1] += self.reg_covar
        seed_pc, seed_hl = _cholesky_factors(seed_cov[None])
        order = np.argsort(score, kind="stable")  # worst-explained samples first
        for j, k in enumerate(np.flatnonzero(bad)):
            means[k] = X[order[j % X.shape[0]]]
            covs[k] = seed_cov
            priors[k] = 1.0 / K
            prec_chol[k] = seed_pc[0]
            hldp[k] = seed_hl[0]
        priors /= priors.sum()
        return priors, means, covs, True, (prec_chol, hldp)

    def _initial_centers(self, X: np.ndarray, w: np.ndarray) -> np.ndarray:
        K = self.n_components
        if isinstance(self.init, np.ndarray):
            return self.init.copy()
        if self.init == "random":
            idx = []
            p = w.copy()
            for _ in range(K):
                i = _weighted_choice(p, self.rng)
                idx.append(i)
                p[i] = 0.0
                if not p.sum() > 0:
                    p = w.copy()
            return X[idx].copy()
        return _weighted_kmeans(X, w, K, self.rng)

    # ----------------------------------------------------------------- scoring
    def score_samples(self, X: object) -> np.ndarray:
        """Log-density log p(x_n). X (N, D) -> (N,)."""
        self._check_fitted()
        X = _check_data(X, n_features=self.n_features)
        return logsumexp(
            _log_gauss(X, self.means, self._prec_chol, self._half_log_det_prec) + _log_priors(self.priors), axis=1
        )

    def log_likelihood(self, X: object, weights: object = None) -> float:
        """(Weighted) mean log-density per sample."""
        lp = self.score_samples(X)
        w = _check_weights(weights, lp.shape[0])
        return float(w @ lp / w.sum())

    def bic(self, X: object, weights: object = None) -> float:
        """Bayesian information criterion (lower is better): -2 ln L + n_params ln N, N = sum of weights.

        Same definition as scikit-learn's ``GaussianMixture.bic`` for full covariances.
        """
        lp = self.score_samples(X)
        w = _check_weights(weights, lp.shape[0])
        n = float(w.sum())
        return float(-2.0 * (w @ lp) + self.n_parameters() * np.log(n))

    def predict_proba(self, X: object) -> np.ndarray:
        """Responsibilities h_k(x_n). X (N, D) -> (N, K)."""
        self._check_fitted()
        X = _check_data(X, n_features=self.n_features)
        log_p = _log_gauss(X, self.means, self._prec_chol, self._half_log_det_prec) + _log_priors(self.priors)
        return np.exp(log_p - logsumexp(log_p, axis=1, keepdims=True))

    def sample(self, n_samples: int, *, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """Draw samples from the mixture. -> (n_samples, D)."""
        self._check_fitted()
        gen = as_rng(rng)
        labels = gen.choice(self.n_components, size=int(n_samples), p=self.priors)
        z = gen.standard_normal((int(n_samples), self.n_features))
        L = np.linalg.cholesky(self.covariances)
        return self.means[labels] + np.einsum("nij,nj->ni", L[labels], z)

    # ----------------------------------------------------------------- regression
    def _conditioning_terms(self, in_dims: tuple[int, ...], *, with_cov: bool) -> dict[str, np.ndarray]:
        """Per-split precomputation: input-block Cholesky factors and regression tensors (cached)."""
        t = self._cond_cache.get(in_dims)
        if t is None:
            D, K = self.n_features, self.n_components
            I = np.array(in_dims, dtype=int)
            mask = np.ones(D, dtype=bool)
            mask[I] = False
            O = np.flatnonzero(mask)
            nI = I.size
            S = self.covariances
            S_II = S[:, I[:, None], I[None, :]]
            S_OI = S[:, O[:, None], I[None, :]]
            prec_chol, hldp = _cholesky_factors(S_II)
            A = S_OI @ (prec_chol @ prec_chol.transpose(0, 2, 1))  # (K, nO, nI) regression matrices
            log_priors = _log_priors(self.priors)
            mu_I, mu_O = self.means[:, I], self.means[:, O]
            # centre inputs and outputs so that E[m m^T] - m m^T below does not cancel catastrophically
            x_ref = self.priors @ mu_I
            y_ref = self.priors @ mu_O
            a = A.transpose(0, 2, 1)  # (K, nI, nO): a[k, i] = column i of A_k
            b = mu_O - y_ref + ((x_ref - mu_I)[:, None, :] @ a)[:, 0, :]  # m_k(x) - y_ref = b_k + A_k (x - x_ref)
            t = {
                "I": I,
                "O": O,
                "S_OI": S_OI,
                "A": A,
                "P_T": np.ascontiguousarray(prec_chol.transpose(0, 2, 1).reshape(K * nI, nI)),
                "offset": (mu_I[:, None, :] @ prec_chol)[:, 0, :].reshape(K * nI),
                "log_norm": hldp - 0.5 * nI * _LOG_2PI + log_priors,
                "x_ref": x_ref,
                "y_ref": y_ref,
                "b": b,
                "a": a,
                "b_T": np.ascontiguousarray(b.T),
                "a_T": np.ascontiguousarray(a.reshape(K * nI, O.size).T),
            }
            self._cond_cache[in_dims] = t
        if with_cov and "C_flat" not in t:
            K, nI, nO = self.n_components, t["I"].size, t["O"].size
            O, A, a, b = t["O"], t["A"], t["a"], t["b"]
            C = self.covariances[:, O[:, None], O[None, :]] - A @ t["S_OI"].transpose(0, 2, 1)
            C = 0.5 * (C + C.transpose(0, 2, 1))  # (K, nO, nO) conditional covariances
            bb = b[:, :, None] * b[:, None, :]
            ba = b[:, None, :, None] * a[:, :, None, :]  # (K, nI, nO, nO): b_k a_ki^T
            ba = ba + ba.transpose(0, 1, 3, 2)
            aa = a[:, :, None, :, None] * a[:, None, :, None, :]  # (K, nI, nI, nO, nO)
            t["C_flat"] = C.reshape(K, nO * nO)
            t["W_cov"] = np.concatenate(
                [(C + bb).reshape(K, nO * nO), ba.reshape(K * nI, nO * nO), aa.reshape(K * nI * nI, nO * nO)]
            )
        return t

    def condition(
        self,
        in_dims: Sequence[int],
        x: object,
        *,
        cov: Literal["total", "eq2"] | None = "total",
        return_responsibilities: bool = False,
    ) -> tuple[np.ndarray, np.ndarray | None] | tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Gaussian mixture regression p(x_O | x_I) for M queries (paper Eq. 2).

        in_dims: input dimensions I (any subset); outputs O are the other dimensions in increasing order.
        x: (M, |I|) queries (a 1-D array is read as M scalar queries when |I| = 1).
        Returns mean (M, |O|), covariance (M, |O|, |O|) and, if asked, responsibilities h (M, K).
        cov="total": the law of total covariance, sum_i h_i (Sigma_i^O|I + m_i m_i^T) - m m^T (as PbDlib);
        cov="eq2": the paper's Eq. 2, sum_i h_i^2 Sigma_i^O|I; cov=None: skip it (returned as None).
        """
        self._check_fitted()
        D, K = self.n_features, self.n_components
        try:
            dims = tuple(int(d) for d in in_dims)
        except TypeError:
            raise ValueError(f"in_dims must be a sequence of ints, got {in_dims!r}") from None
        if len(dims) == 0 or len(dims) >= D:
            raise ValueError(f"in_dims must name between 1 and {D - 1} of the {D} dimensions, got {dims}")
        if len(set(dims)) != len(dims) or min(dims) < 0 or max(dims) >= D:
            raise ValueError(f"in_dims must be distinct dimensions in [0, {D}), got {dims}")
        if cov not in ("total", "eq2", None):
            raise ValueError(f"cov must be 'total', 'eq2' or None, got {cov!r}")
        xa = np.asarray(x, dtype=float)
        if xa.ndim == 1 and len(dims) == 1:
            xa = xa[:, None]
        xa = _check_data(xa, name="x", n_features=len(dims))
        t = self._conditioning_terms(dims, with_cov=cov is not None)
        M, nI = xa.shape
        nO = t["O"].size
        # work in (K, M) layout: reductions over the K components then run along contiguous rows (fast)
        y = t["P_T"] @ xa.T  # (K nI, M) whitened inputs
        y -= t["offset"][:, None]
        y *= y
        log_p = y if nI == 1 else y.reshape(K, nI, M).sum(axis=1)
        log_p *= -0.5
        log_p += t["log_norm"][:, None]
        log_p -= log_p.max(axis=0)
        h = np.exp(log_p, out=log_p)  # (K, M) responsibilities h_k(x) from the input marginals
        h /= h.sum(axis=0)
        xc = xa.T - t["x_ref"][:, None]  # (nI, M)
        hx = h * xc if nI == 1 else (h[:, None, :] * xc[None, :, :]).reshape(K * nI, M)
        mean_c = t["b_T"] @ h  # (nO, M) centred GMR mean
        mean_c += t["a_T"] @ hx
        mean_c = mean_c.T
        out_cov = None
        if cov == "eq2":
            out_cov = ((h * h).T @ t["C_flat"]).reshape(M, nO, nO)
        elif cov == "total":
            if nI == 1:
                hxx = hx * xc
            else:
                hxx = (hx.reshape(K, nI, 1, M) * xc[None, None, :, :]).reshape(K * nI * nI, M)
            feats = np.concatenate([h, hx, hxx], axis=0)  # (K (1 + nI + nI^2), M)
            out_cov = (feats.T @ t["W_cov"]).reshape(M, nO, nO)  # E[m m^T | x] + sum_k h_k C_k
            out_cov -= mean_c[:, :, None] * mean_c[:, None, :]
        mean = mean_c + t["y_ref"]
        if return_responsibilities:
            return mean, out_cov, h.T
        return mean, out_cov


def _sq_dists(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    d2 = np.einsum("nd,nd->n", X, X)[:, None] - 2.0 * X @ C.T + np.einsum("kd,kd->k", C, C)[None, :]
    return np.maximum(d2, 0.0)


def _weighted_choice(p: np.ndarray, rng: np.random.Generator) -> int:
    """Index drawn with probability p / sum(p); zero entries are never drawn (same as removing them)."""
    c = np.cumsum(p)
    i = int(np.searchsorted(c, rng.random() * c[-1], side="right"))
    return min(i, p.size - 1)


def _weighted_kmeans(X: np.ndarray, w: np.ndarray, K: int, rng: np.random.Generator, max_iter: int = 100) -> np.ndarray:
    """Weighted greedy k-means++ seeding (2 + ln K trials per center), weighted Lloyd. -> centers (K, D)."""
    N = X.shape[0]
    n_trials = 2 + int(np.log(K))
    centers = np.empty((K, X.shape[1]))
    centers[0] = X[_weighted_choice(w, rng)]
    d2 = _sq_dists(X, centers[:1])[:, 0]
    for k in range(1, K):
        p = w * d2
        if not p.sum() > 0:
            p = w
        trials = [_weighted_choice(p, rng) for _ in range(n_trials)]
        cand_d2 = np.minimum(d2[:, None], _sq_dists(X, X[trials]))  # (N, n_trials)
        best = int(np.argmin(w @ cand_d2))
        centers[k] = X[trials[best]]
        d2 = cand_d2[:, best]
    labels = np.full(N, -1)
    for _ in range(max_iter):
        new = np.argmin(_sq_dists(X, centers), axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
        onehot = np.zeros((N, K))
        onehot[np.arange(N), labels] = w
        mass = onehot.sum(axis=0)
        filled = mass > 0
        centers[filled] = (onehot.T @ X)[filled] / mass[filled, None]
    return centers


def select_n_components(
    X: object,
    candidates: Sequence[int],
    *,
    weights: object = None,
    rng: np.random.Generator | int | None = None,
    n_init: int = 3,
    reg_covar: float = 1e-6,
    max_iter: int = 200,
    tol: float = 1e-4,
    return_scores: bool = False,
) -> GMM | tuple[GMM, dict[int, float]]:
    """Fit one GMM per candidate K and return the one with the lowest BIC (paper: number of phases).

    Deterministic given ``rng``. ``tol`` defaults to PbDlib's stopping rule (mean log-likelihood gain below
    1e-4), ample for ranking BIC values. With ``return_scores`` also returns {K: BIC}.
    """
    X = _check_data(X)
    w = _check_weights(weights, X.shape[0])
    cands = [int(k) for k in candidates]
    if not cands:
        raise ValueError("candidates must not be empty")
    n_pos = int(np.count_nonzero(w > 0))
    if min(cands) < 1 or max(cands) > n_pos:
        raise ValueError(f"candidates must lie in [1, {n_pos}] (samples with positive weight), got {cands}")
    gen = as_rng(rng)
    best: GMM | None = None
    scores: dict[int, float] = {}
    for K in cands:
        gmm = GMM(K, reg_covar=reg_covar, max_iter=max_iter, tol=tol, n_init=n_init, rng=gen).fit(X, w)
        scores[K] = gmm.bic(X, w)
        if best is None or scores[K] < scores[best.n_components]:
            best = gmm
    if return_scores:
        return best, scores
    return best

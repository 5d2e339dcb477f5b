"""Argument checks shared by the learning code: random generators and covariance matrices."""

from __future__ import annotations

import numpy as np

__all__ = ["as_cov", "as_rng", "spd"]


def as_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    """A Generator as is; an int seed or None -> ``np.random.default_rng``."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise ValueError(f"rng must be a numpy Generator, an int seed or None, got {type(rng).__name__}")


def spd(name: str, value: object, P: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate a (P, P) symmetric positive definite matrix; returns it and its Cholesky factor."""
    cov = np.array(value, dtype=float)
    if cov.shape != (P, P):
        raise ValueError(f"{name} must have shape ({P}, {P}), got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise ValueError(f"{name} contains NaN or infinite values")
    if np.abs(cov - cov.T).max() > 1e-10 * max(1.0, float(np.abs(cov).max())):
        raise ValueError(f"{name} must be symmetric")
    cov = 0.5 * (cov + cov.T)
    try:
        chol = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} must be positive definite") from None
    return cov, chol


def as_cov(name: str, value: object, P: int) -> tuple[np.ndarray, np.ndarray]:
    """Scalar s -> s I; vector (P,) -> diag; matrix (P, P) as is. Must be SPD."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(P)
    elif arr.ndim == 1:
        if arr.shape != (P,):
            raise ValueError(f"{name} as a vector of variances must have shape ({P},), got {arr.shape}")
        arr = np.diag(arr)
    return spd(name, arr, P)

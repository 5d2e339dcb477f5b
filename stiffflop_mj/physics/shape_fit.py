"""Internal variables fitted to measured segment ends: the analytic forward kinematics of the fitted q
passes exactly through them (``Q_1 = p(seg1_end)``, ``R_01 = link_rotation(Q_1)``,
``Q_2 = R_01^T (p(seg2_end) - p(seg1_end))``, ...); pure numpy."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["fit_q", "fit_shape", "fit_shapes"]

Array = NDArray[np.float64]


def _link_rotation(Q: Array) -> Array:
    """The paper's R_(i-1)i for one link tip Q (3,) (same as kinematics.link_rotation, unchecked)."""
    x, y, z = Q
    xx, yy, zz = x * x, y * y, z * z
    return np.array([[zz + yy - xx, -2 * x * y, 2 * x * z],
                     [-2 * x * y, xx + zz - yy, 2 * y * z],
                     [-2 * x * z, -2 * y * z, zz - xx - yy]]) / (xx + yy + zz)


def fit_shape(ends: Array, rest_length_m: float) -> Array:
    """Shape coordinates (K, 3) of the fitted q of segment ends (K+1, 3): ``fit_q`` + ``control.shape_from_q``,
    in scalar arithmetic (this runs at every control step)."""
    K = ends.shape[0] - 1
    out = np.empty((K, 3))
    e = ends.tolist()
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0
    for i in range(K):
        dx, dy, dz = e[i + 1][0] - e[i][0], e[i + 1][1] - e[i][1], e[i + 1][2] - e[i][2]
        x = r00 * dx + r10 * dy + r20 * dz  # Q = R^T d
        y = r01 * dx + r11 * dy + r21 * dz
        z = r02 * dx + r12 * dy + r22 * dz
        r = math.hypot(x, y)
        n2 = x * x + y * y + z * z
        if z > 0 and r < 1e-4 * z:
            ratio = r / z
            B = 2.0 / z * (1.0 - ratio * ratio / 3.0)
        else:
            B = 2.0 * math.atan2(r, z) / r
        out[i, 0], out[i, 1], out[i, 2] = -B * y, B * x, 0.5 * n2 * B - rest_length_m
        if i + 1 < K:  # R <- R @ R(Q)
            xx, yy, zz, inv = x * x, y * y, z * z, 1.0 / n2
            a00, a01, a02 = (zz + yy - xx) * inv, -2 * x * y * inv, 2 * x * z * inv
            a10, a11, a12 = a01, (xx + zz - yy) * inv, 2 * y * z * inv
            a20, a21, a22 = -a02, -a12, (zz - xx - yy) * inv
            r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
                r00 * a00 + r01 * a10 + r02 * a20, r00 * a01 + r01 * a11 + r02 * a21,
                r00 * a02 + r01 * a12 + r02 * a22, r10 * a00 + r11 * a10 + r12 * a20,
                r10 * a01 + r11 * a11 + r12 * a21, r10 * a02 + r11 * a12 + r12 * a22,
                r20 * a00 + r21 * a10 + r22 * a20, r20 * a01 + r21 * a11 + r22 * a21,
                r20 * a02 + r21 * a12 + r22 * a22)
    return out


def fit_q(ends: ArrayLike) -> Array:
    """Internal variables whose analytic kinematics passes through the given segment ends.

    ends (K+1, 3) [m] in the base frame (row 0 = base = 0) -> q (3K,): Q_1 = e_1, R_01 = R(Q_1),
    Q_2 = R_01^T (e_2 - e_1), ...
    """
    e = np.asarray(ends, dtype=np.float64)
    K = e.shape[0] - 1
    R = np.eye(3)
    out = np.empty((K, 3))
    for i in range(K):
        Q = R.T @ (e[i + 1] - e[i])
        out[i] = Q
        R = R @ _link_rotation(Q)
    return out.reshape(-1)


def fit_shapes(ends: ArrayLike, rest_length_m: float) -> Array:
    """``fit_shape`` of many states at once: segment ends (T, K+1, 3) [m] -> shapes (T, K, 3)."""
    e = np.asarray(ends, dtype=np.float64)
    T, K = e.shape[0], e.shape[1] - 1
    out = np.empty((T, K, 3))
    R = np.empty((T, 3, 3))
    R[...] = np.eye(3)
    for i in range(K):
        Q = np.einsum("tji,tj->ti", R, e[:, i + 1] - e[:, i])  # Q = R^T d
        x, y, z = Q[:, 0], Q[:, 1], Q[:, 2]
        r = np.hypot(x, y)
        n2 = x * x + y * y + z * z
        near = (z > 0) & (r < 1e-4 * z)
        with np.errstate(divide="ignore", invalid="ignore"):
            if near.any():
                zs = np.where(near, z, 1.0)
                ratio = np.where(near, r / zs, 0.0)
                B = np.where(near, 2.0 / zs * (1.0 - ratio * ratio / 3.0),
                             2.0 * np.arctan2(r, z) / np.where(near, 1.0, r))
            else:  # the same numbers: no link is nearly straight
                B = 2.0 * np.arctan2(r, z) / r
        out[:, i, 0], out[:, i, 1], out[:, i, 2] = -B * y, B * x, 0.5 * n2 * B - rest_length_m
        if i + 1 < K:
            xx, yy, zz = x * x, y * y, z * z
            A = np.empty((T, 3, 3))
            A[:, 0, 0], A[:, 0, 1], A[:, 0, 2] = zz + yy - xx, -2 * x * y, 2 * x * z
            A[:, 1, 0], A[:, 1, 1], A[:, 1, 2] = A[:, 0, 1], xx + zz - yy, 2 * y * z
            A[:, 2, 0], A[:, 2, 1], A[:, 2, 2] = -2 * x * z, -2 * y * z, zz - xx - yy
            R = R @ (A / n2[:, None, None])
    return out

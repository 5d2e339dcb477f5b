"""Shape coordinates of the arm's segments and the spring pressures that hold them.

Per segment ``s = (Theta_x, Theta_y, dL)``: the bend rotation vector of the constant-curvature link (beta
about ``(-sin a, cos a, 0)``, so ``Theta = beta (-sin a, cos a)``) and the elongation ``dL = L - L0``. They
are smooth functions of the link's tip position Q_i (also through the straight link), and the arm's
statics is linear in them: ``diag(K_b, K_b, K_a) s = C p + G`` (``physics.control``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.link import shape_of_links, sinc
from stiffflop_mj.physics.arm_model import ArmParams

__all__ = ["check_segments", "pressures_from_q", "q_from_pressures", "q_from_shape", "segment_stiffness",
           "shape_from_q"]

Array = NDArray[np.float64]


def shape_from_q(q: ArrayLike, rest_length_m: float) -> Array:
    """Shape coordinates of each link: q (..., 3K) [m] -> s (..., K, 3) = (Theta_x, Theta_y [rad], dL [m])."""
    Q = np.asarray(q, dtype=np.float64)
    if Q.ndim == 0 or Q.shape[-1] % 3:
        raise ValueError(f"q: expected a trailing dimension 3K, got shape {Q.shape}")
    if not np.isfinite(Q).all():
        raise ValueError("q: contains NaN or inf")
    Q = Q.reshape(Q.shape[:-1] + (-1, 3))
    r = np.hypot(Q[..., 0], Q[..., 1])
    n2 = np.sum(Q * Q, axis=-1)
    if ((Q[..., 2] <= 0) & (r <= 1e-12 * np.abs(Q[..., 2]))).any() or (n2 <= 0).any():
        raise ValueError("q: a link has zero length or is folded onto its own axis")
    return shape_of_links(Q, r, n2, rest_length_m)  # shape_unchecked, its hypot and |Q|^2 reused


def q_from_shape(s: ArrayLike, rest_length_m: float) -> Array:
    """Inverse of ``shape_from_q``: s (..., K, 3) -> q (..., 3K) [m]."""
    S = np.asarray(s, dtype=np.float64)
    if S.ndim < 2 or S.shape[-1] != 3:
        raise ValueError(f"s: expected shape (..., K, 3), got {S.shape}")
    beta = np.hypot(S[..., 0], S[..., 1])
    length = rest_length_m + S[..., 2]
    half = 0.5 * length * sinc(0.5 * beta) ** 2
    Q = np.stack([half * S[..., 1], -half * S[..., 0], length * sinc(beta)], axis=-1)
    return Q.reshape(S.shape[:-2] + (-1,))


def segment_stiffness(params: ArmParams) -> Array:
    """diag(S) of a segment (3,): bending K_b, K_b [N m/rad] and axial K_a [N/m] stiffness."""
    return np.array([params.bend_stiffness_nm_per_rad, params.bend_stiffness_nm_per_rad,
                     params.axial_stiffness_n_per_m])


def pressures_from_q(params: ArmParams, q: ArrayLike) -> Array:
    """The chamber pressures that hold q against the springs alone, as fractions of p_max:
    q (..., 3K) [m] -> u (..., 3K) = C^-1 S s / p_max, three chambers per segment (no gravity or motion
    loads; the arm holds u within [0, 1] only at rest). Inverse: :func:`q_from_pressures`."""
    check_segments(params, q, "q")
    s = shape_from_q(q, params.rest_length_m)
    u = (segment_stiffness(params) * s) @ np.linalg.inv(params.chamber_matrix()).T / params.p_max_pa
    return u.reshape(s.shape[:-2] + (-1,))


def check_segments(params: ArmParams, a: ArrayLike, name: str) -> None:
    """ValueError unless a's trailing dimension is the arm's 3K."""
    shape = np.shape(a)
    if not shape or shape[-1] != 3 * params.n_segments:
        raise ValueError(f"{name}: expected a trailing dimension {3 * params.n_segments} (3 per segment, "
                         f"K = {params.n_segments}), got shape {shape}")


def q_from_pressures(params: ArmParams, u: ArrayLike, *, within_limits: bool = False) -> Array:
    """Inverse of :func:`pressures_from_q`: spring pressures / p_max u (..., 3K) -> q (..., 3K) [m].
    ``within_limits``: the shape is first clipped to the kinematic limits (bend at most max_bend_rad at its
    direction, length within [L0, (1 + max_elongation) L0], as ``ContinuumArm.clip_to_limits``), so
    that pressures far beyond them do not wrap the arc around."""
    U = np.asarray(u, dtype=np.float64)
    check_segments(params, U, "u")
    if not np.all(np.isfinite(U)):
        raise ValueError("u: contains NaN or inf")
    P = U.reshape(U.shape[:-1] + (-1, 3)) * params.p_max_pa
    s = P @ params.chamber_matrix().T / segment_stiffness(params)
    if within_limits:
        beta = np.hypot(s[..., 0], s[..., 1])
        s[..., :2] *= np.minimum(1.0, params.max_bend_rad / np.maximum(beta, 1e-300))[..., None]
        s[..., 2] = np.clip(s[..., 2], 0.0, params.max_elongation * params.rest_length_m)
    return q_from_shape(s, params.rest_length_m)

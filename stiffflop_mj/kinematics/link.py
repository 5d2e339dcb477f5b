"""Closed forms of one constant-curvature link (paper §4). Pure numpy, batched over leading axes.

Conventions
-----------
* Each link is a circular arc. Its internal variable is the paper's ``Q_i``: the position of the link tip
  in the frame at the end of the previous link (the "rest frame of the base" of link i). A straight rest
  link of length ``L0`` is ``Q = [0, 0, L0]``.
* ``beta`` is the bending angle (arc angle), ``alpha`` the bending direction around the link axis and
  ``rho`` the curvature radius, so ``Q = [rho (1 - cos b) cos a, rho (1 - cos b) sin a, rho sin b]``.
  Internally ``beta = 2 atan2(r, Q3)`` with ``r = |Q_xy|``, which equals the paper's
  ``arccos(1 - r / rho)`` for ``beta <= pi`` and stays smooth through the straight limit.
* ``R_(i-1)i`` is the paper's matrix: the rotation by ``beta`` about ``(-sin a, cos a, 0)``, i.e. the link
  frame is carried along the arc without twist.
* With a base (``with_base=True``) ``q = [eta0, Q0, Q1..QK]``; ``eta0 = [psi, theta, phi]`` are Z-Y-X
  (yaw-pitch-roll) Euler angles, ``R0 = Rz(psi) Ry(theta) Rx(phi)``, and ``Q0`` is the base position.
* The orientation task ``theta`` (2 values) is the vector part ``[z2, z3]`` of the quaternion that turns
  the tip axis ``e3`` onto the desired direction ``V``, both expressed in the tip frame:
  ``theta = (-V_y, V_x) / sqrt(2 (1 + V_z))`` with ``V`` the desired direction in tip coordinates.
  It is zero when the tip axis points along ``V`` (default ``V`` = the base ``e3``).

All the formulas below are written with even functions of ``beta`` (``sinc``-like ratios) so that they,
and their exact Jacobians, are finite and smooth at ``beta = 0``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = [
    "euler_to_matrix",
    "link_params",
    "link_point",
    "link_rotation",
    "link_shape",
    "link_tip",
]

_SMALL = 1e-4  # |x| below which the series expansions of the sinc-like functions are used


# --------------------------------------------------------------------------------------------------
# Input checking
# --------------------------------------------------------------------------------------------------
def as_float(x: ArrayLike, name: str) -> Array:
    """x as a float array, all finite; ValueError naming ``name`` otherwise."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from err
    if not np.isfinite(a).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def check_trailing(a: Array, size: int, name: str) -> None:
    """Require a trailing dimension of ``size``; ValueError naming ``name`` otherwise."""
    if a.ndim == 0 or a.shape[-1] != size:
        raise ValueError(f"{name}: expected trailing dimension {size}, got shape {a.shape}")


def check_links(Q: Array, name: str = "Q") -> None:
    """Reject links of zero length and links folded onto themselves (beta -> 2 pi)."""
    z = Q[..., 2]
    negative = z < 0.0
    if negative.any():  # rare: only strongly bent links have Q3 < 0
        r = np.hypot(Q[..., 0], Q[..., 1])
        if np.any(negative & (r <= 1e-12 * np.abs(z))):
            raise ValueError(f"{name}: a link tip lies on the negative link axis (bend of 2 pi, undefined)")
    elif (z > 0.0).all():
        return
    if np.any(np.einsum("...i,...i->...", Q, Q) <= 0.0):
        raise ValueError(f"{name}: a link has zero length (Q = 0)")


# --------------------------------------------------------------------------------------------------
# Even, smooth helper functions of the bending angle
# --------------------------------------------------------------------------------------------------
def sinc(x: Array) -> Array:
    """sin(x)/x, smooth at 0."""
    x = np.asarray(x, dtype=np.float64)
    small = np.abs(x) < _SMALL
    if x.ndim and not small.any():  # the same numbers, without the series
        return np.sin(x) / x
    xs = np.where(small, 1.0, x)
    x2 = x * x
    return np.where(small, 1.0 - x2 / 6.0 + x2 * x2 / 120.0, np.sin(xs) / xs)


def _dsinc_over_x(x: Array) -> Array:
    """sinc'(x) / x = (x cos x - sin x) / x^3, smooth at 0 (-> -1/3)."""
    x = np.asarray(x, dtype=np.float64)
    small = np.abs(x) < 1e-2
    xs = np.where(small, 1.0, x)
    x2 = x * x
    series = -1.0 / 3.0 + x2 / 30.0 - x2 * x2 / 840.0
    return np.where(small, series, (xs * np.cos(xs) - np.sin(xs)) / xs**3)


def beta_over_r(r: Array, q3: Array, beta: Array | None = None) -> Array:
    """beta / r with beta = 2 atan2(r, q3) (given, or computed here); smooth at r = 0 for q3 > 0 (-> 2 / q3)."""
    ratio = r / np.where(q3 > 0.0, q3, 1.0)
    use_series = (q3 > 0.0) & (ratio < _SMALL)
    rs = np.where(r > 0.0, r, 1.0)
    direct = (2.0 * np.arctan2(r, q3) if beta is None else beta) / rs
    if use_series.ndim and not use_series.any():  # the same numbers, without the series
        return direct
    q3s = np.where(q3 > 0.0, q3, 1.0)
    series = 2.0 / q3s * (1.0 - ratio**2 / 3.0 + ratio**4 / 5.0)
    return np.where(use_series, series, direct)


# --------------------------------------------------------------------------------------------------
# Single link
# --------------------------------------------------------------------------------------------------
def link_tip(rho: ArrayLike, alpha: ArrayLike, beta: ArrayLike) -> Array:
    """Tip of a constant-curvature link (paper §4). rho [m] (inf = straight), alpha, beta [rad] -> Q (..., 3).

    ``rho = inf, beta = 0`` carries no length, so a straight link is given as a tiny ``beta`` with
    ``rho = L / beta`` (any beta > 0 works, including 1e-12; the result is exact to rounding).
    """
    rho_a = as_float(rho, "rho")
    alpha_a = as_float(alpha, "alpha")
    beta_a = as_float(beta, "beta")
    if np.any(rho_a <= 0.0):
        raise ValueError("rho: curvature radius must be positive")
    if np.any(beta_a <= 0.0):
        raise ValueError("beta: bending angle must be positive (a straight link is a tiny beta with rho = L / beta)")
    rho_a, alpha_a, beta_a = np.broadcast_arrays(rho_a, alpha_a, beta_a)
    return tip_from_arc(rho_a * beta_a, alpha_a, beta_a)


def tip_from_arc(length: Array, alpha: Array, beta: Array) -> Array:
    """Q from arc length, direction and bend; exact at beta = 0. rho (1 - cos b) = L b/2 sinc(b/2)^2."""
    planar = length * 0.5 * beta * sinc(0.5 * beta) ** 2
    return np.stack([planar * np.cos(alpha), planar * np.sin(alpha), length * sinc(beta)], axis=-1)


def link_params(Q: ArrayLike) -> tuple[Array, Array, Array]:
    """Inverse relations of the paper: Q (..., 3) -> (rho, alpha, beta), each (...,).

    A link along its axis (straight) gives exactly rho = inf, alpha = 0, beta = 0, without warnings.
    """
    Qa = as_float(Q, "Q")
    check_trailing(Qa, 3, "Q")
    check_links(Qa)
    r = np.hypot(Qa[..., 0], Qa[..., 1])
    straight = r == 0.0
    beta = 2.0 * np.arctan2(r, Qa[..., 2])
    alpha = np.where(straight, 0.0, np.arctan2(Qa[..., 1], Qa[..., 0]))
    norm2 = np.sum(Qa * Qa, axis=-1)
    rho = np.where(straight, np.inf, norm2 / (2.0 * np.where(straight, 1.0, r)))
    return rho, alpha, beta


def shape_unchecked(Q: Array, rest_length_m: float) -> Array:
    """link_shape without checks."""
    return shape_of_links(Q, np.hypot(Q[..., 0], Q[..., 1]), np.sum(Q * Q, axis=-1), rest_length_m)


def shape_of_links(Q: Array, r: Array, n2: Array, rest_length_m: float) -> Array:
    """``shape_unchecked`` given r = hypot(Q_x, Q_y) and n2 = |Q|^2 (np.sum(Q * Q, axis=-1)) of the links."""
    B = beta_over_r(r, Q[..., 2])
    length = 0.5 * n2 * B
    return np.stack([-B * Q[..., 1], B * Q[..., 0], length - rest_length_m], axis=-1)


def link_shape(Q: ArrayLike, rest_length_m: float) -> Array:
    """Shape coordinates of links Q (..., 3) -> (..., 3) = (Theta_x, Theta_y [rad], L - L0 [m]).

    Theta = beta (-sin alpha, cos alpha) is the link's bend rotation vector (the axis of R_(i-1)i times
    the bend) and L - L0 its elongation; both are smooth in Q, also through the straight link.
    """
    Qa = as_float(Q, "Q")
    check_trailing(Qa, 3, "Q")
    check_links(Qa)
    return shape_unchecked(Qa, float(rest_length_m))


def _rotation_unchecked(Q: Array) -> Array:
    """The paper's matrix M(Q) / |Q|^2 without input checks: (..., 3) -> (..., 3, 3)."""
    x, y, z = Q[..., 0], Q[..., 1], Q[..., 2]
    xx, yy, zz = x * x, y * y, z * z
    inv = 1.0 / (xx + yy + zz)
    mxy, xz, yz = -2.0 * x * y * inv, 2.0 * x * z * inv, 2.0 * y * z * inv
    rows = [(zz + yy - xx) * inv, mxy, xz, mxy, (xx + zz - yy) * inv, yz, -xz, -yz, (zz - xx - yy) * inv]
    return np.stack(rows, axis=-1).reshape(Q.shape[:-1] + (3, 3))


def link_rotation(Q: ArrayLike) -> Array:
    """The paper's R_(i-1)i: orientation of the link tip frame. Q (..., 3) -> (..., 3, 3); I when straight."""
    Qa = as_float(Q, "Q")
    check_trailing(Qa, 3, "Q")
    check_links(Qa)
    return _rotation_unchecked(Qa)


def point_terms(Q: Array, gamma: Array) -> tuple[Array, ...]:
    """Shared pieces of F(gamma): returns (F, g, h, beta, B, r, n2, norm)."""
    x, y, z = Q[..., 0], Q[..., 1], Q[..., 2]
    r = np.hypot(x, y)
    n2 = x * x + y * y + z * z
    norm = np.sqrt(n2)
    B = beta_over_r(r, z)
    beta = B * r
    s_half = sinc(0.5 * beta)
    # F_xy = Q_xy * g^2,  F_z = |Q| * h, with g = gamma sinc(b g / 2) / sinc(b / 2),
    # h = gamma sinc(b g) / sinc(b / 2) / ... see module docstring: F_z = |Q| sin(b g) / (2 sin(b/2)).
    g = gamma * sinc(0.5 * beta * gamma) / s_half
    h = gamma * sinc(beta * gamma) / s_half
    F = np.stack([x * g * g, y * g * g, norm * h], axis=-1)
    return F, g, h, beta, B, r, n2, norm


def link_point(Q: ArrayLike, gamma: ArrayLike) -> Array:
    """The paper's F(gamma): backbone point at fraction gamma in [0, 1] of the link. -> (..., 3)."""
    Qa = as_float(Q, "Q")
    check_trailing(Qa, 3, "Q")
    check_links(Qa)
    ga = as_float(gamma, "gamma")
    if np.any((ga < 0.0) | (ga > 1.0)):
        raise ValueError("gamma: must lie in [0, 1]")
    shape = np.broadcast_shapes(Qa.shape[:-1], ga.shape)
    Qb = np.broadcast_to(Qa, shape + (3,))
    gb = np.broadcast_to(ga, shape)
    return point_terms(Qb, gb)[0]


def point_jacobian(Q: Array, gamma: Array) -> tuple[Array, Array]:
    """F(gamma) and dF/dQ: (..., 3), (..., 3, 3). Exact, smooth through the straight limit."""
    F, g, h, beta, B, r, n2, norm = point_terms(Q, gamma)
    x, y, z = Q[..., 0], Q[..., 1], Q[..., 2]
    # d(beta^2)/dQ / 2 = beta * dbeta/dQ = [2 B z x / n2, 2 B z y / n2, -2 B r^2 / n2]
    bdb = np.stack([2 * B * z * x / n2, 2 * B * z * y / n2, -2 * B * r * r / n2], axis=-1)
    # d sinc(c beta)/dQ = c^2 * (sinc'(c b)/(c b)) * beta dbeta/dQ
    s_half = sinc(0.5 * beta)
    ds_half = 0.25 * _dsinc_over_x(0.5 * beta)[..., None] * bdb
    c1 = 0.5 * gamma
    ds_g = (c1 * c1 * _dsinc_over_x(c1 * beta))[..., None] * bdb
    ds_h = (gamma * gamma * _dsinc_over_x(gamma * beta))[..., None] * bdb
    s_g = sinc(c1 * beta)
    s_h = sinc(gamma * beta)
    dg = gamma[..., None] * (ds_g / s_half[..., None] - (s_g / s_half**2)[..., None] * ds_half)
    dh = gamma[..., None] * (ds_h / s_half[..., None] - (s_h / s_half**2)[..., None] * ds_half)
    J = np.empty(Q.shape[:-1] + (3, 3))
    g2 = g * g
    J[..., 0, :] = (2 * x * g)[..., None] * dg
    J[..., 0, 0] += g2
    J[..., 1, :] = (2 * y * g)[..., None] * dg
    J[..., 1, 1] += g2
    J[..., 2, :] = norm[..., None] * dh + (h / norm)[..., None] * Q
    return F, J


def quat_chain(Q: Array, *, all_frames: bool = True) -> tuple[Array, Array]:
    """Chain the links with quaternions: frame positions (..., K+1, 3) and unit quaternions (..., K+1, 4)
    (only the tip frame, (..., 1, 3) and (..., 1, 4), when ``all_frames`` is False).

    The paper's R_(i-1)i is the rotation by beta about (-sin a, cos a, 0); with tan(beta/2) = r / Q3 its
    quaternion is exactly (Q3, -Q2, Q1, 0) / |Q| — no trigonometry, smooth through straight links.
    """
    K = Q.shape[-2]
    lead = Q.shape[:-2]
    comps = np.moveaxis(Q, (-2, -1), (0, 1)).copy()  # (K, 3, ...) contiguous components
    nf = K + 1 if all_frames else 1
    P = np.zeros((nf, 3) + lead)
    W = np.zeros((nf, 4) + lead)
    W[0, 0] = 1.0
    qw, qx, qy, qz = np.ones(lead), np.zeros(lead), np.zeros(lead), np.zeros(lead)
    px, py, pz = np.zeros(lead), np.zeros(lead), np.zeros(lead)
    for i in range(K):
        x, y, z = comps[i]
        # rotate (x, y, z) by the accumulated quaternion: v' = v + w t + u x t, t = 2 u x v
        tx, ty, tz = 2.0 * (qy * z - qz * y), 2.0 * (qz * x - qx * z), 2.0 * (qx * y - qy * x)
        px = px + x + qw * tx + (qy * tz - qz * ty)
        py = py + y + qw * ty + (qz * tx - qx * tz)
        pz = pz + z + qw * tz + (qx * ty - qy * tx)
        inv = 1.0 / np.sqrt(x * x + y * y + z * z)
        lw, lx, ly = z * inv, -y * inv, x * inv
        qw, qx, qy, qz = (
            qw * lw - qx * lx - qy * ly,
            qw * lx + qx * lw - qz * ly,
            qw * ly + qy * lw + qz * lx,
            qx * ly - qy * lx + qz * lw,
        )
        if all_frames:
            P[i + 1] = px, py, pz
            W[i + 1] = qw, qx, qy, qz
    if not all_frames:
        P[0] = px, py, pz
        W[0] = qw, qx, qy, qz
    return np.moveaxis(P, (0, 1), (-2, -1)), np.moveaxis(W, (0, 1), (-2, -1))


def quat_to_matrix(W: Array) -> Array:
    """Unit quaternions (..., 4) [w, x, y, z] -> rotation matrices (..., 3, 3)."""
    w, x, y, z = W[..., 0], W[..., 1], W[..., 2], W[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    rows = [
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    ]  # fmt: skip
    return np.stack(rows, axis=-1).reshape(W.shape[:-1] + (3, 3))


def chord_block(chord: Array, lever: Array, n2: Array) -> Array:
    """d(position beyond a link)/dQ_link, in world axes but before the link base rotation is applied.

    The paper's R(Q) varies as dR/dQ_k = [w_k]x R with w_k = 2 Q x e_k / |Q|^2 (in the link base frame).
    A point at ``lever`` beyond the link end (both vectors in the link base frame) moves as
    e_k + w_k x lever = e_k + (2/|Q|^2) (e_k (Q . lever) - Q lever_k). Returns (..., 3, 3).
    """
    c = 2.0 / n2
    dot = np.einsum("...i,...i->...", chord, lever)
    block = -c[..., None, None] * chord[..., :, None] * lever[..., None, :]
    diag = 1.0 + c * dot
    block[..., 0, 0] += diag
    block[..., 1, 1] += diag
    block[..., 2, 2] += diag
    return block


# --------------------------------------------------------------------------------------------------
# Base orientation
# --------------------------------------------------------------------------------------------------
def euler_to_matrix(eta: ArrayLike) -> Array:
    """Z-Y-X Euler angles eta = [psi, theta, phi] [rad] (..., 3) -> R0 = Rz(psi) Ry(theta) Rx(phi) (..., 3, 3)."""
    e = as_float(eta, "eta")
    check_trailing(e, 3, "eta")
    return euler_and_derivative(e)[0]


def euler_and_derivative(e: Array) -> tuple[Array, Array]:
    """R0 (..., 3, 3) and dR0/deta_k (..., 3 [k], 3, 3)."""
    cz, sz = np.cos(e[..., 0]), np.sin(e[..., 0])
    cy, sy = np.cos(e[..., 1]), np.sin(e[..., 1])
    cx, sx = np.cos(e[..., 2]), np.sin(e[..., 2])
    zero, one = np.zeros_like(cz), np.ones_like(cz)

    def mat(rows: list[list[Array]]) -> Array:
        return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)

    Rz = mat([[cz, -sz, zero], [sz, cz, zero], [zero, zero, one]])
    Ry = mat([[cy, zero, sy], [zero, one, zero], [-sy, zero, cy]])
    Rx = mat([[one, zero, zero], [zero, cx, -sx], [zero, sx, cx]])
    dRz = mat([[-sz, -cz, zero], [cz, -sz, zero], [zero, zero, zero]])
    dRy = mat([[-sy, zero, cy], [zero, zero, zero], [-cy, zero, -sy]])
    dRx = mat([[zero, zero, zero], [zero, -sx, -cx], [zero, cx, -sx]])
    R = Rz @ Ry @ Rx
    dR = np.stack([dRz @ Ry @ Rx, Rz @ dRy @ Rx, Rz @ Ry @ dRx], axis=-3)
    return R, dR



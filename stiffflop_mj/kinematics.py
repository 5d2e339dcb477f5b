"""Constant-curvature kinematics of the STIFF-FLOP arm (paper §4). Pure numpy, batched over leading axes.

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

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = [
    "ContinuumArm",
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
def _as_float(x: ArrayLike, name: str) -> Array:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array, got {type(x).__name__}") from err
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def _check_trailing(a: Array, size: int, name: str) -> None:
    if a.ndim == 0 or a.shape[-1] != size:
        raise ValueError(f"{name}: expected trailing dimension {size}, got shape {a.shape}")


def _check_links(Q: Array, name: str = "Q") -> None:
    """Reject links of zero length and links folded onto themselves (beta -> 2 pi)."""
    z = Q[..., 2]
    negative = z < 0.0
    if np.any(negative):  # rare: only strongly bent links have Q3 < 0
        r = np.hypot(Q[..., 0], Q[..., 1])
        if np.any(negative & (r <= 1e-12 * np.abs(z))):
            raise ValueError(f"{name}: a link tip lies on the negative link axis (bend of 2 pi, undefined)")
    elif np.all(z > 0.0):
        return
    if np.any(np.einsum("...i,...i->...", Q, Q) <= 0.0):
        raise ValueError(f"{name}: a link has zero length (Q = 0)")


# --------------------------------------------------------------------------------------------------
# Even, smooth helper functions of the bending angle
# --------------------------------------------------------------------------------------------------
def _sinc(x: Array) -> Array:
    """sin(x)/x, smooth at 0."""
    x = np.asarray(x, dtype=np.float64)
    small = np.abs(x) < _SMALL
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


def _beta_over_r(r: Array, q3: Array) -> Array:
    """beta / r with beta = 2 atan2(r, q3); smooth at r = 0 for q3 > 0 (-> 2 / q3)."""
    ratio = r / np.where(q3 > 0.0, q3, 1.0)
    use_series = (q3 > 0.0) & (ratio < _SMALL)
    rs = np.where(r > 0.0, r, 1.0)
    direct = 2.0 * np.arctan2(r, q3) / rs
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
    rho_a = _as_float(rho, "rho")
    alpha_a = _as_float(alpha, "alpha")
    beta_a = _as_float(beta, "beta")
    if np.any(rho_a <= 0.0):
        raise ValueError("rho: curvature radius must be positive")
    if np.any(beta_a <= 0.0):
        raise ValueError("beta: bending angle must be positive (a straight link is a tiny beta with rho = L / beta)")
    rho_a, alpha_a, beta_a = np.broadcast_arrays(rho_a, alpha_a, beta_a)
    return _tip_from_arc(rho_a * beta_a, alpha_a, beta_a)


def _tip_from_arc(length: Array, alpha: Array, beta: Array) -> Array:
    """Q from arc length, direction and bend; exact at beta = 0. rho (1 - cos b) = L b/2 sinc(b/2)^2."""
    planar = length * 0.5 * beta * _sinc(0.5 * beta) ** 2
    return np.stack([planar * np.cos(alpha), planar * np.sin(alpha), length * _sinc(beta)], axis=-1)


def link_params(Q: ArrayLike) -> tuple[Array, Array, Array]:
    """Inverse relations of the paper: Q (..., 3) -> (rho, alpha, beta), each (...,).

    A link along its axis (straight) gives exactly rho = inf, alpha = 0, beta = 0, without warnings.
    """
    Qa = _as_float(Q, "Q")
    _check_trailing(Qa, 3, "Q")
    _check_links(Qa)
    r = np.hypot(Qa[..., 0], Qa[..., 1])
    straight = r == 0.0
    beta = 2.0 * np.arctan2(r, Qa[..., 2])
    alpha = np.where(straight, 0.0, np.arctan2(Qa[..., 1], Qa[..., 0]))
    norm2 = np.sum(Qa * Qa, axis=-1)
    rho = np.where(straight, np.inf, norm2 / (2.0 * np.where(straight, 1.0, r)))
    return rho, alpha, beta


def _shape_unchecked(Q: Array, rest_length_m: float) -> Array:
    """link_shape without checks."""
    r = np.hypot(Q[..., 0], Q[..., 1])
    B = _beta_over_r(r, Q[..., 2])
    length = 0.5 * np.sum(Q * Q, axis=-1) * B
    return np.stack([-B * Q[..., 1], B * Q[..., 0], length - rest_length_m], axis=-1)


def link_shape(Q: ArrayLike, rest_length_m: float) -> Array:
    """Shape coordinates of links Q (..., 3) -> (..., 3) = (Theta_x, Theta_y [rad], L - L0 [m]).

    Theta = beta (-sin alpha, cos alpha) is the link's bend rotation vector (the axis of R_(i-1)i times
    the bend) and L - L0 its elongation; both are smooth in Q, also through the straight link.
    """
    Qa = _as_float(Q, "Q")
    _check_trailing(Qa, 3, "Q")
    _check_links(Qa)
    return _shape_unchecked(Qa, float(rest_length_m))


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
    Qa = _as_float(Q, "Q")
    _check_trailing(Qa, 3, "Q")
    _check_links(Qa)
    return _rotation_unchecked(Qa)


def _point_terms(Q: Array, gamma: Array) -> tuple[Array, ...]:
    """Shared pieces of F(gamma): returns (F, g, h, beta, B, r, n2, norm)."""
    x, y, z = Q[..., 0], Q[..., 1], Q[..., 2]
    r = np.hypot(x, y)
    n2 = x * x + y * y + z * z
    norm = np.sqrt(n2)
    B = _beta_over_r(r, z)
    beta = B * r
    s_half = _sinc(0.5 * beta)
    # F_xy = Q_xy * g^2,  F_z = |Q| * h, with g = gamma sinc(b g / 2) / sinc(b / 2),
    # h = gamma sinc(b g) / sinc(b / 2) / ... see module docstring: F_z = |Q| sin(b g) / (2 sin(b/2)).
    g = gamma * _sinc(0.5 * beta * gamma) / s_half
    h = gamma * _sinc(beta * gamma) / s_half
    F = np.stack([x * g * g, y * g * g, norm * h], axis=-1)
    return F, g, h, beta, B, r, n2, norm


def link_point(Q: ArrayLike, gamma: ArrayLike) -> Array:
    """The paper's F(gamma): backbone point at fraction gamma in [0, 1] of the link. -> (..., 3)."""
    Qa = _as_float(Q, "Q")
    _check_trailing(Qa, 3, "Q")
    _check_links(Qa)
    ga = _as_float(gamma, "gamma")
    if np.any((ga < 0.0) | (ga > 1.0)):
        raise ValueError("gamma: must lie in [0, 1]")
    shape = np.broadcast_shapes(Qa.shape[:-1], ga.shape)
    Qb = np.broadcast_to(Qa, shape + (3,))
    gb = np.broadcast_to(ga, shape)
    return _point_terms(Qb, gb)[0]


def _point_jacobian(Q: Array, gamma: Array) -> tuple[Array, Array]:
    """F(gamma) and dF/dQ: (..., 3), (..., 3, 3). Exact, smooth through the straight limit."""
    F, g, h, beta, B, r, n2, norm = _point_terms(Q, gamma)
    x, y, z = Q[..., 0], Q[..., 1], Q[..., 2]
    # d(beta^2)/dQ / 2 = beta * dbeta/dQ = [2 B z x / n2, 2 B z y / n2, -2 B r^2 / n2]
    bdb = np.stack([2 * B * z * x / n2, 2 * B * z * y / n2, -2 * B * r * r / n2], axis=-1)
    # d sinc(c beta)/dQ = c^2 * (sinc'(c b)/(c b)) * beta dbeta/dQ
    s_half = _sinc(0.5 * beta)
    ds_half = 0.25 * _dsinc_over_x(0.5 * beta)[..., None] * bdb
    c1 = 0.5 * gamma
    ds_g = (c1 * c1 * _dsinc_over_x(c1 * beta))[..., None] * bdb
    ds_h = (gamma * gamma * _dsinc_over_x(gamma * beta))[..., None] * bdb
    s_g = _sinc(c1 * beta)
    s_h = _sinc(gamma * beta)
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


def _quat_chain(Q: Array, *, all_frames: bool = True) -> tuple[Array, Array]:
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


def _quat_to_matrix(W: Array) -> Array:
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


def _chord_block(chord: Array, lever: Array, n2: Array) -> Array:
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
    e = _as_float(eta, "eta")
    _check_trailing(e, 3, "eta")
    return _euler_and_derivative(e)[0]


def _euler_and_derivative(e: Array) -> tuple[Array, Array]:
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


# --------------------------------------------------------------------------------------------------
# The multi-link arm
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ContinuumArm:
    """A chain of K constant-curvature links (paper §4), optionally on a 6-DOF base.

    q = [Q1, ..., QK] (3K) or, with ``with_base``, q = [eta0, Q0, Q1, ..., QK] (3K + 6) [rad, m].
    """

    n_links: int = 3
    rest_length_m: float = 0.05
    max_elongation: float = 0.8
    max_bend_rad: float = math.pi
    with_base: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.n_links, int | np.integer) or self.n_links < 1:
            raise ValueError(f"n_links: must be an integer >= 1, got {self.n_links!r}")
        if not (math.isfinite(self.rest_length_m) and self.rest_length_m > 0):
            raise ValueError(f"rest_length_m: must be positive and finite, got {self.rest_length_m!r}")
        if not (math.isfinite(self.max_elongation) and self.max_elongation >= 0):
            raise ValueError(f"max_elongation: must be >= 0, got {self.max_elongation!r}")
        if not (0 < self.max_bend_rad <= math.pi):
            raise ValueError(f"max_bend_rad: must lie in (0, pi], got {self.max_bend_rad!r}")

    # ---- sizes and layout ---------------------------------------------------------------------
    @property
    def dof(self) -> int:
        """Number of internal variables: 3K, or 3K + 6 with the base."""
        return 3 * self.n_links + (6 if self.with_base else 0)

    @property
    def length_m(self) -> float:
        """Total rest length K L0 [m]."""
        return self.n_links * self.rest_length_m

    @property
    def reach_m(self) -> float:
        """Farthest distance of the tip from the base: every link straight and fully elongated,
        K (1 + max_elongation) L0 [m]."""
        return self.length_m * (1.0 + self.max_elongation)

    @property
    def _offset(self) -> int:
        return 6 if self.with_base else 0

    def rest_q(self) -> Array:
        """Straight rest configuration (dof,): links [0, 0, L0], base at the origin with no rotation."""
        q = np.zeros(self.dof)
        q[self._offset + 2 :: 3] = self.rest_length_m
        return q

    def links(self, q: ArrayLike) -> Array:
        """Link tips Q_i from q: (..., dof) -> (..., K, 3). Validates shape, finiteness and link lengths."""
        qa = _as_float(q, "q")
        _check_trailing(qa, self.dof, "q")
        Q = qa[..., self._offset :].reshape(qa.shape[:-1] + (self.n_links, 3))
        _check_links(Q, "q")
        return Q

    def _base(self, q: Array) -> tuple[Array, Array] | None:
        if not self.with_base:
            return None
        return q[..., 0:3], q[..., 3:6]

    # ---- frames -------------------------------------------------------------------------------
    def _local_frames(self, Q: Array) -> tuple[Array, Array]:
        """Link-end frames in the arm base frame (before the base transform): positions (..., K+1, 3)
        and rotations (..., K+1, 3, 3), index 0 = base."""
        P, W = _quat_chain(Q)
        return P, _quat_to_matrix(W)

    def link_frames(self, q: ArrayLike) -> tuple[Array, Array]:
        """Positions (..., K+1, 3) [m] and rotations (..., K+1, 3, 3) of the base and every link end (Eq. 5)."""
        qa = _as_float(q, "q")
        Q = self.links(qa)
        P, R = self._local_frames(Q)
        base = self._base(qa)
        if base is None:
            return P, R
        R0 = euler_to_matrix(base[0])
        P = base[1][..., None, :] + np.einsum("...ij,...kj->...ki", R0, P)
        R = R0[..., None, :, :] @ R
        return P, R

    def forward(self, q: ArrayLike) -> tuple[Array, Array]:
        """Tip position y (..., 3) [m] and orientation R_0K (..., 3, 3) (paper Eq. 5)."""
        qa = _as_float(q, "q")
        P, W = _quat_chain(self.links(qa), all_frames=False)
        y, R = P[..., -1, :], _quat_to_matrix(W[..., -1, :])
        base = self._base(qa)
        if base is None:
            return y, R
        R0 = euler_to_matrix(base[0])
        return base[1] + np.einsum("...ij,...j->...i", R0, y), R0 @ R

    # ---- backbone points ----------------------------------------------------------------------
    def _split_s(self, s: ArrayLike) -> tuple[Array, Array]:
        sa = _as_float(s, "s")
        if np.any((sa < 0.0) | (sa > self.n_links)):
            raise ValueError(f"s: must lie in [0, {self.n_links}] (0 = base, K = tip)")
        idx = np.minimum(np.floor(sa), self.n_links - 1).astype(np.int64)
        return idx, sa - idx

    def point(self, q: ArrayLike, s: ArrayLike) -> Array:
        """The paper's P(s): backbone point at s in [0, K] (s = K tip, K/2 mid-point). -> (..., 3) [m].

        ``q`` (..., dof) and ``s`` (...) broadcast against each other.
        """
        qa = _as_float(q, "q")
        Q = self.links(qa)
        idx, gamma = self._split_s(s)
        P, R = self._local_frames(Q)
        shape = np.broadcast_shapes(Q.shape[:-2], idx.shape)
        P = np.broadcast_to(P, shape + P.shape[-2:])
        R = np.broadcast_to(R, shape + R.shape[-3:])
        Qb = np.broadcast_to(Q, shape + Q.shape[-2:])
        idx = np.broadcast_to(idx, shape)
        gamma = np.broadcast_to(gamma, shape)
        sel = idx[..., None, None]
        Qi = np.take_along_axis(Qb, sel, axis=-2)[..., 0, :]
        Pi = np.take_along_axis(P, sel, axis=-2)[..., 0, :]
        Ri = np.take_along_axis(R, sel[..., None], axis=-3)[..., 0, :, :]
        F = _point_terms(Qi, gamma)[0]
        local = Pi + np.einsum("...ij,...j->...i", Ri, F)
        base = self._base(np.broadcast_to(qa, shape + (self.dof,)))
        if base is None:
            return local
        return base[1] + np.einsum("...ij,...j->...i", euler_to_matrix(base[0]), local)

    def backbone(self, q: ArrayLike, n_per_link: int = 20) -> Array:
        """Backbone sampled uniformly in arc length per link: (..., K*n_per_link + 1, 3) [m], base first."""
        if not isinstance(n_per_link, int | np.integer) or n_per_link < 1:
            raise ValueError(f"n_per_link: must be an integer >= 1, got {n_per_link!r}")
        qa = _as_float(q, "q")
        Q = self.links(qa)
        P, R = self._local_frames(Q)
        lead = Q.shape[:-2]
        gam = np.arange(1, n_per_link + 1) / n_per_link
        Qb = np.broadcast_to(Q[..., None, :, :], lead + (n_per_link, self.n_links, 3))
        gb = np.broadcast_to(gam[:, None], lead + (n_per_link, self.n_links))
        F = _point_terms(Qb, gb)[0]  # (..., n, K, 3), each in its link's base frame
        pts = P[..., None, :-1, :] + np.einsum("...kij,...nkj->...nki", R[..., :-1, :, :], F)
        pts = np.swapaxes(pts, -3, -2).reshape(Q.shape[:-2] + (self.n_links * n_per_link, 3))
        out = np.concatenate([P[..., :1, :], pts], axis=-2)
        base = self._base(qa)
        if base is None:
            return out
        return base[1][..., None, :] + np.einsum("...ij,...kj->...ki", euler_to_matrix(base[0]), out)

    # ---- limits -------------------------------------------------------------------------------
    def lengths(self, q: ArrayLike) -> Array:
        """Arc length of each link L_i = rho_i beta_i: (..., K) [m]."""
        Q = self.links(q)
        r = np.hypot(Q[..., 0], Q[..., 1])
        B = _beta_over_r(r, Q[..., 2])
        # L = rho beta = |Q|^2 beta / (2 r) = |Q|^2 B / 2, finite through the straight limit
        return 0.5 * np.sum(Q * Q, axis=-1) * B

    def bends(self, q: ArrayLike) -> Array:
        """Bending angle beta_i of each link: (..., K) [rad]."""
        Q = self.links(q)
        return 2.0 * np.arctan2(np.hypot(Q[..., 0], Q[..., 1]), Q[..., 2])

    def feasible(self, q: ArrayLike, *, tol: float = 1e-9) -> Array:
        """L0 <= L_i <= (1 + max_elongation) L0 and beta_i <= max_bend_rad for every link: bool (...)."""
        L = self.lengths(q)
        b = self.bends(q)
        L0 = self.rest_length_m
        ok = (L >= L0 * (1 - tol)) & (L <= (1 + self.max_elongation) * L0 * (1 + tol))
        ok &= b <= self.max_bend_rad + tol
        return np.all(ok, axis=-1)

    def clip_to_limits(self, q: ArrayLike) -> Array:
        """Nearest configuration within the limits, clipping each link's arc length to
        [L0, (1 + max_elongation) L0] and its bend to max_bend_rad at fixed bending direction. (..., dof)."""
        qa = _as_float(q, "q")
        Q = self.links(qa)
        r = np.hypot(Q[..., 0], Q[..., 1])
        beta = 2.0 * np.arctan2(r, Q[..., 2])
        alpha = np.arctan2(Q[..., 1], Q[..., 0])
        L0 = self.rest_length_m
        length = np.clip(self.lengths(qa), L0, (1.0 + self.max_elongation) * L0)
        Qc = _tip_from_arc(length, alpha, np.minimum(beta, self.max_bend_rad))
        out = qa.copy()
        out[..., self._offset :] = Qc.reshape(qa.shape[:-1] + (3 * self.n_links,))
        return out

    # ---- Jacobians ----------------------------------------------------------------------------
    def _jacobian_local(self, Q: Array, idx: Array, gamma: Array) -> tuple[Array, Array]:
        """Point in the arm frame and its Jacobian w.r.t. the link variables: (..., 3), (..., 3, 3K)."""
        K = self.n_links
        P, R = self._local_frames(Q)
        scalar = idx.ndim == 0 or np.all(idx == idx.flat[0])
        sel = idx[..., None, None]
        Qi = np.take_along_axis(Q, sel, axis=-2)[..., 0, :]
        Pi = np.take_along_axis(P, sel, axis=-2)[..., 0, :]
        Ri = np.take_along_axis(R, sel[..., None], axis=-3)[..., 0, :, :]
        F, JF = _point_jacobian(Qi, gamma)
        point = Pi + np.einsum("...ij,...j->...i", Ri, F)
        n2 = np.einsum("...ki,...ki->...k", Q, Q)
        J = np.zeros(Q.shape[:-2] + (3, 3 * K))
        last = int(idx.flat[0]) if scalar else K - 1
        for j in range(last + 1):
            if scalar and j == last:
                J[..., :, 3 * j : 3 * j + 3] = Ri @ JF
                break
            # lever from the end of link j to the point, in link j's base frame
            lever = np.einsum("...ji,...j->...i", R[..., j, :, :], point - P[..., j + 1, :])
            block = R[..., j, :, :] @ _chord_block(Q[..., j, :], lever, n2[..., j])
            if scalar:
                J[..., :, 3 * j : 3 * j + 3] = block
            else:
                at = (idx == j)[..., None, None]
                before = (idx > j)[..., None, None]
                J[..., :, 3 * j : 3 * j + 3] = np.where(before, block, np.where(at, Ri @ JF, 0.0))
        return point, J

    def _tip_jacobian_local(self, Q: Array) -> Array:
        """Tip Jacobian in the arm frame (..., 3, 3K): block j = a_j R_j - c_j chord_j (R_j^T lever_j)^T,
        the last block R_(K-1) (F(1) = Q, so dF/dQ = I); see _chord_block for the derivation."""
        K = self.n_links
        P, W = _quat_chain(Q)
        R = _quat_to_matrix(W[..., :K, :])  # link base frames
        J = np.empty(Q.shape[:-2] + (3, 3 * K))
        y = P[..., K, :]
        for j in range(K - 1):
            chord = P[..., j + 1, :] - P[..., j, :]
            lever = y - P[..., j + 1, :]
            c = 2.0 / np.einsum("...i,...i->...", chord, chord)
            a = 1.0 + c * np.einsum("...i,...i->...", chord, lever)
            Rj = R[..., j, :, :]
            row = np.einsum("...ji,...j->...i", Rj, lever)
            J[..., :, 3 * j : 3 * j + 3] = (
                a[..., None, None] * Rj - (c[..., None] * chord)[..., :, None] * row[..., None, :]
            )
        J[..., :, 3 * K - 3 :] = R[..., K - 1, :, :]
        return J

    def jacobian(self, q: ArrayLike, s: ArrayLike | None = None) -> Array:
        """Exact Jacobian of point(q, s) (tip when s is None) w.r.t. q: (..., 3, dof)."""
        qa = _as_float(q, "q")
        Q = self.links(qa)
        if s is None or (np.ndim(s) == 0 and float(s) == self.n_links):
            J = self._tip_jacobian_local(Q)
            s = float(self.n_links)
            shape = Q.shape[:-2]
            point = None
        else:
            J = None
        idx, gamma = self._split_s(s)
        shape = np.broadcast_shapes(Q.shape[:-2], idx.shape)
        Qb = np.broadcast_to(Q, shape + Q.shape[-2:])
        idx = np.broadcast_to(idx, shape)
        gamma = np.broadcast_to(gamma, shape)
        base = self._base(np.broadcast_to(qa, shape + (self.dof,)))
        if J is None:
            point, J = self._jacobian_local(Qb, idx, gamma)
        elif base is not None:
            point = _quat_chain(Q, all_frames=False)[0][..., -1, :]
        if base is None:
            return J
        R0, dR0 = _euler_and_derivative(base[0])
        out = np.zeros(shape + (3, self.dof))
        out[..., :, 0:3] = np.einsum("...kab,...b->...ak", dR0, point)
        out[..., :, 3:6] = np.eye(3)
        out[..., :, 6:] = R0 @ J
        return out

    def _angular_jacobian(self, Q: Array, R: Array) -> Array:
        """Angular velocity of the tip frame per unit change of each link variable, in the arm frame:
        (..., 3, 3K). Uses dR_j/dQ_jk = [w_k]x R_j with w_k = 2 Q_j x e_k / |Q_j|^2."""
        K = self.n_links
        n2 = np.einsum("...ki,...ki->...k", Q, Q)
        J = np.empty(Q.shape[:-2] + (3, 3 * K))
        for j in range(K):
            x, y, z = Q[..., j, 0], Q[..., j, 1], Q[..., j, 2]
            c = 2.0 / n2[..., j]
            o = np.zeros_like(x)
            # columns Q x e_x, Q x e_y, Q x e_z
            W = np.stack([o, z, -y, -z, o, x, y, -x, o], axis=-1).reshape(x.shape + (3, 3))
            W = np.swapaxes(W, -1, -2) * c[..., None, None]
            J[..., :, 3 * j : 3 * j + 3] = R[..., j, :, :] @ W
        return J

    @staticmethod
    def _theta_from_direction(V: Array) -> tuple[Array, Array]:
        """theta (..., 2) and dtheta/dV (..., 2, 3) for V a unit direction in tip coordinates."""
        c2 = 2.0 * (1.0 + V[..., 2])
        if np.any(c2 <= 1e-12):
            raise ValueError("direction: the tip axis points exactly opposite to the desired direction")
        c = np.sqrt(c2)
        theta = np.stack([-V[..., 1] / c, V[..., 0] / c], axis=-1)
        d = np.zeros(V.shape[:-1] + (2, 3))
        d[..., 0, 1] = -1.0 / c
        d[..., 0, 2] = V[..., 1] / c**3
        d[..., 1, 0] = 1.0 / c
        d[..., 1, 2] = -V[..., 0] / c**3
        return theta, d

    def _direction(self, direction: ArrayLike | None) -> Array:
        if direction is None:
            return np.array([0.0, 0.0, 1.0])
        d = _as_float(direction, "direction")
        _check_trailing(d, 3, "direction")
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        if np.any(n <= 0):
            raise ValueError("direction: must be a non-zero vector")
        return d / n

    def task(self, q: ArrayLike, direction: ArrayLike | None = None) -> Array:
        """Task vector W = [y, theta] (..., 5): tip position [m] and the 2 quaternion components theta.

        ``direction`` (..., 3) is the desired tip axis in the base frame (default e3); theta = 0 when
        the tip axis points along it. See the module docstring for the definition.
        """
        y, R = self.forward(q)
        V = np.einsum("...ji,...j->...i", R, self._direction(direction))  # R^T V: in tip frame
        theta, _ = self._theta_from_direction(V)
        return np.concatenate([y, theta], axis=-1)

    def task_jacobian(self, q: ArrayLike, direction: ArrayLike | None = None) -> Array:
        """Exact Jacobian of task(q, direction) w.r.t. q: (..., 5, dof)."""
        qa = _as_float(q, "q")
        Q = self.links(qa)
        Vw = self._direction(direction)
        Jy = self.jacobian(qa)
        shape = Jy.shape[:-2]
        _, Rf = self._local_frames(Q)
        Rk = Rf[..., -1, :, :]
        Jw = self._angular_jacobian(Q, Rf)  # (..., 3, 3K) in the arm frame
        base = self._base(qa)
        Jw_full = np.zeros(shape + (3, self.dof))
        if base is None:
            R = Rk
            Jw_full[...] = Jw
        else:
            R0, dR0 = _euler_and_derivative(base[0])
            R = R0 @ Rk
            Jw_full[..., :, 6:] = R0 @ Jw
            # angular velocity of the base rotation: vee(dR0_k R0^T)
            S = dR0 @ np.swapaxes(R0, -1, -2)[..., None, :, :]
            Jw_full[..., :, 0:3] = np.stack([S[..., 2, 1], S[..., 0, 2], S[..., 1, 0]], axis=-2)
        Vw = np.broadcast_to(Vw, shape + (3,))
        V = np.einsum("...ji,...j->...i", R, Vw)
        # dV = R^T (Vw x w) for an angular velocity w in the base frame
        cross = np.cross(Vw[..., None, :], np.swapaxes(Jw_full, -1, -2))  # (..., dof, 3)
        dV = np.einsum("...ji,...pj->...ip", R, cross)
        _, dtheta = self._theta_from_direction(V)
        J = np.empty(shape + (5, self.dof))
        J[..., :3, :] = Jy
        J[..., 3:, :] = dtheta @ dV
        return J

"""A chain of constant-curvature links, optionally on a 6-DOF base (paper §4, Eq. 5). Pure numpy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.link import (
    as_float,
    beta_over_r,
    check_links,
    check_trailing,
    chord_block,
    euler_and_derivative,
    euler_to_matrix,
    point_jacobian,
    point_terms,
    quat_chain,
    quat_to_matrix,
    tip_from_arc,
)

Array = NDArray[np.float64]

__all__ = ["ContinuumArm"]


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
    radius_m: float = 0.016  # the body's radius about its backbone: its surface is what touches the scene

    def __post_init__(self) -> None:
        if not isinstance(self.n_links, int | np.integer) or self.n_links < 1:
            raise ValueError(f"n_links: must be an integer >= 1, got {self.n_links!r}")
        if not (math.isfinite(self.rest_length_m) and self.rest_length_m > 0):
            raise ValueError(f"rest_length_m: must be positive and finite, got {self.rest_length_m!r}")
        if not (math.isfinite(self.max_elongation) and self.max_elongation >= 0):
            raise ValueError(f"max_elongation: must be >= 0, got {self.max_elongation!r}")
        if not (0 < self.max_bend_rad <= math.pi):
            raise ValueError(f"max_bend_rad: must lie in (0, pi], got {self.max_bend_rad!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m >= 0):
            raise ValueError(f"radius_m: must be >= 0 and finite, got {self.radius_m!r}")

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
        qa = as_float(q, "q")
        check_trailing(qa, self.dof, "q")
        Q = qa[..., self._offset :].reshape(qa.shape[:-1] + (self.n_links, 3))
        check_links(Q, "q")
        return Q

    def _base(self, q: Array) -> tuple[Array, Array] | None:
        if not self.with_base:
            return None
        return q[..., 0:3], q[..., 3:6]

    # ---- frames -------------------------------------------------------------------------------
    def _local_frames(self, Q: Array) -> tuple[Array, Array]:
        """Link-end frames in the arm base frame (before the base transform): positions (..., K+1, 3)
        and rotations (..., K+1, 3, 3), index 0 = base."""
        P, W = quat_chain(Q)
        return P, quat_to_matrix(W)

    def link_frames(self, q: ArrayLike) -> tuple[Array, Array]:
        """Positions (..., K+1, 3) [m] and rotations (..., K+1, 3, 3) of the base and every link end (Eq. 5)."""
        qa = as_float(q, "q")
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
        qa = as_float(q, "q")
        P, W = quat_chain(self.links(qa), all_frames=False)
        y, R = P[..., -1, :], quat_to_matrix(W[..., -1, :])
        base = self._base(qa)
        if base is None:
            return y, R
        R0 = euler_to_matrix(base[0])
        return base[1] + np.einsum("...ij,...j->...i", R0, y), R0 @ R

    # ---- backbone points ----------------------------------------------------------------------
    def _split_s(self, s: ArrayLike) -> tuple[Array, Array]:
        sa = as_float(s, "s")
        if np.any((sa < 0.0) | (sa > self.n_links)):
            raise ValueError(f"s: must lie in [0, {self.n_links}] (0 = base, K = tip)")
        idx = np.minimum(np.floor(sa), self.n_links - 1).astype(np.int64)
        return idx, sa - idx

    def point(self, q: ArrayLike, s: ArrayLike) -> Array:
        """The paper's P(s): backbone point at s in [0, K] (s = K tip, K/2 mid-point). -> (..., 3) [m].

        ``q`` (..., dof) and ``s`` (...) broadcast against each other.
        """
        qa = as_float(q, "q")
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
        F = point_terms(Qi, gamma)[0]
        local = Pi + np.einsum("...ij,...j->...i", Ri, F)
        base = self._base(np.broadcast_to(qa, shape + (self.dof,)))
        if base is None:
            return local
        return base[1] + np.einsum("...ij,...j->...i", euler_to_matrix(base[0]), local)

    def backbone(self, q: ArrayLike, n_per_link: int = 20) -> Array:
        """Backbone sampled uniformly in arc length per link: (..., K*n_per_link + 1, 3) [m], base first."""
        if not isinstance(n_per_link, int | np.integer) or n_per_link < 1:
            raise ValueError(f"n_per_link: must be an integer >= 1, got {n_per_link!r}")
        qa = as_float(q, "q")
        Q = self.links(qa)
        P, R = self._local_frames(Q)
        lead = Q.shape[:-2]
        gam = np.arange(1, n_per_link + 1) / n_per_link
        Qb = np.broadcast_to(Q[..., None, :, :], lead + (n_per_link, self.n_links, 3))
        gb = np.broadcast_to(gam[:, None], lead + (n_per_link, self.n_links))
        F = point_terms(Qb, gb)[0]  # (..., n, K, 3), each in its link's base frame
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
        return _arc_lengths(Q, np.hypot(Q[..., 0], Q[..., 1]))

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
        qa = as_float(q, "q")
        Q = self.links(qa)
        r = np.hypot(Q[..., 0], Q[..., 1])
        beta = 2.0 * np.arctan2(r, Q[..., 2])
        alpha = np.arctan2(Q[..., 1], Q[..., 0])
        L0 = self.rest_length_m
        length = np.clip(_arc_lengths(Q, r, beta), L0, (1.0 + self.max_elongation) * L0)
        Qc = tip_from_arc(length, alpha, np.minimum(beta, self.max_bend_rad))
        out = qa.copy()
        out[..., self._offset :] = Qc.reshape(qa.shape[:-1] + (3 * self.n_links,))
        return out

    # ---- Jacobians ----------------------------------------------------------------------------
    def _jacobian_local(self, Q: Array, idx: Array, gamma: Array) -> tuple[Array, Array]:
        """Point in the arm frame and its Jacobian w.r.t. the link variables: (..., 3), (..., 3, 3K)."""
        K = self.n_links
        P, R = self._local_frames(Q)
        scalar = idx.size > 0 and (idx.ndim == 0 or np.all(idx == idx.flat[0]))  # an empty batch: general path
        sel = idx[..., None, None]
        Qi = np.take_along_axis(Q, sel, axis=-2)[..., 0, :]
        Pi = np.take_along_axis(P, sel, axis=-2)[..., 0, :]
        Ri = np.take_along_axis(R, sel[..., None], axis=-3)[..., 0, :, :]
        F, JF = point_jacobian(Qi, gamma)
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
            block = R[..., j, :, :] @ chord_block(Q[..., j, :], lever, n2[..., j])
            if scalar:
                J[..., :, 3 * j : 3 * j + 3] = block
            else:
                at = (idx == j)[..., None, None]
                before = (idx > j)[..., None, None]
                J[..., :, 3 * j : 3 * j + 3] = np.where(before, block, np.where(at, Ri @ JF, 0.0))
        return point, J

    def _tip_jacobian_local(self, Q: Array) -> tuple[Array, Array]:
        """Tip in the arm frame (..., 3) (the numbers of ``forward``: the same chain) and its Jacobian
        (..., 3, 3K): block j = a_j R_j - c_j chord_j (R_j^T lever_j)^T, the last block R_(K-1) (F(1) = Q,
        so dF/dQ = I); see chord_block for the derivation."""
        K = self.n_links
        P, W = quat_chain(Q)
        R = quat_to_matrix(W[..., :K, :])  # link base frames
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
        return y, J

    def jacobian(self, q: ArrayLike, s: ArrayLike | None = None) -> Array:
        """Exact Jacobian of point(q, s) (tip when s is None) w.r.t. q: (..., 3, dof)."""
        qa = as_float(q, "q")
        Q = self.links(qa)
        if s is None or (np.ndim(s) == 0 and float(s) == self.n_links):
            J = self._tip_jacobian_local(Q)[1]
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
            point = quat_chain(Q, all_frames=False)[0][..., -1, :]
        if base is None:
            return J
        R0, dR0 = euler_and_derivative(base[0])
        out = np.zeros(shape + (3, self.dof))
        out[..., :, 0:3] = np.einsum("...kab,...b->...ak", dR0, point)
        out[..., :, 3:6] = np.eye(3)
        out[..., :, 6:] = R0 @ J
        return out

    def point_and_jacobian(self, q: ArrayLike, s: ArrayLike | None = None) -> tuple[Array, Array]:
        """``point(q, s)`` (the tip ``forward(q)[0]`` when s is None) and ``jacobian(q, s)``: (..., 3) [m],
        (..., 3, dof), from one chain of the link frames (the same numbers as the two calls)."""
        qa = as_float(q, "q")
        if self.with_base or (s is not None and np.ndim(s) == 0 and float(s) == self.n_links):
            return (self.forward(qa)[0] if s is None else self.point(qa, s)), self.jacobian(qa, s)
        Q = self.links(qa)
        if s is None:
            return self._tip_jacobian_local(Q)
        idx, gamma = self._split_s(s)
        shape = np.broadcast_shapes(Q.shape[:-2], idx.shape)
        return self._jacobian_local(np.broadcast_to(Q, shape + Q.shape[-2:]), np.broadcast_to(idx, shape),
                                    np.broadcast_to(gamma, shape))  # fmt: skip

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
        d = as_float(direction, "direction")
        check_trailing(d, 3, "direction")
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
        qa = as_float(q, "q")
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
            R0, dR0 = euler_and_derivative(base[0])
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


def _arc_lengths(Q: Array, r: Array, beta: Array | None = None) -> Array:
    """Arc length of links Q (..., K, 3) given r = hypot(Q_x, Q_y) (and their bends, if known): (..., K) [m].
    L = rho beta = |Q|^2 beta / (2 r) = |Q|^2 B / 2, finite through the straight limit."""
    return 0.5 * np.sum(Q * Q, axis=-1) * beta_over_r(r, Q[..., 2], beta)

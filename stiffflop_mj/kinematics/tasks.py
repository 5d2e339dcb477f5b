"""Tracking tasks for the IK solvers: the tip, backbone points, a trocar port, and shape limits.

Each task gives, at trajectory sample n, its error (target - current) and the Jacobian of the tracked
quantity; the solvers in :mod:`stiffflop_mj.kinematics.ik` stack them by priority and solve each in the
nullspace of the ones before it.

* :class:`TipTask` — tip position, optionally with the tip axis along a direction (paper's W, 5-D).
* :class:`PointTask` — a backbone point ``P(s)`` follows its own trajectory (mid-point control).
* :class:`TrocarTask` — the backbone passes through a fixed port point (needs a base: ``with_base``).
* :class:`KeepOutTask` — the backbone stays outside a ball (an obstacle inflated by the body's radius): an
  inequality, active only near the ball.
* :class:`ShapeLimits` — linear bounds on each link's shape coordinates (e.g. what the chambers of the
  pneumatic arm can hold: ``physics.control.actuation_limits``), held by the solvers like the arm's
  length and bend limits.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.link import shape_unchecked

Array = NDArray[np.float64]

__all__ = ["KeepOutTask", "PointTask", "ShapeLimits", "TipTask", "TrocarTask", "nearest_s"]


def finite_array(x: ArrayLike, name: str, shape_tail: tuple[int, ...]) -> Array:
    """x as a float array with trailing shape ``shape_tail``, all finite; ValueError naming ``name``."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array") from err
    if a.shape[a.ndim - len(shape_tail) :] != shape_tail:
        raise ValueError(f"{name}: expected trailing shape {shape_tail}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def point_error(
    arm: ContinuumArm, q: Array, target: Array, s: float | None, direction: Array | None
) -> tuple[Array, Array]:
    """Error (target - current) (3,) or (5,) [m] and Jacobian (3 or 5, dof) of P(s) (tip when s is None),
    with the tip-axis rows when ``direction`` (3,) is given."""
    if direction is None:
        p = arm.point(q, arm.n_links if s is None else s)
        return target - p, arm.jacobian(q, s)
    W = arm.task(q, direction)
    J = arm.task_jacobian(q, direction)
    e = np.concatenate([target - W[:3], -W[3:]])
    return e, J


def _check_n_search(n: object, owner: str) -> None:
    """ValueError unless n is an integer >= 1 (backbone samples per link of a nearest-point search)."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"{owner}.n_search: must be an integer >= 1, got {n!r}")


def nearest_s(arm: ContinuumArm, q: Array, point_m: Array, n_search: int = 64) -> float:
    """Arc coordinate s in [0, K] of the backbone point of q (dof,) closest to ``point_m`` (3,) [m]: the
    nearest of ``n_search`` samples per link, refined by a few Newton steps on |P(s) - point|^2."""
    pts = arm.backbone(q, n_search)
    i = int(np.argmin(np.sum((pts - point_m) ** 2, axis=-1)))
    K = arm.n_links
    h = 1.0 / n_search
    s = i * h
    for _ in range(3):  # dP/ds by central differences
        lo, hi = max(s - 1e-4, 0.0), min(s + 1e-4, K)
        t = (arm.point(q, hi) - arm.point(q, lo)) / (hi - lo)
        ds = float(np.dot(point_m - arm.point(q, s), t) / max(np.dot(t, t), 1e-18))
        s = float(np.clip(s + ds, max(s - h, 0.0), min(s + h, K)))
    return s


class Task(Protocol):
    """A tracking task: error (target - current) and its Jacobian at sample n."""

    def error_jacobian(self, arm: ContinuumArm, q: Array, n: int) -> tuple[Array, Array]: ...

    def n_samples(self) -> int | None: ...


@dataclass(frozen=True)
class TipTask:
    """The tip follows ``positions`` (T, 3) [m]; with ``directions`` (T, 3) or (3,) its axis too."""

    positions: ArrayLike
    directions: ArrayLike | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "positions", finite_array(self.positions, "TipTask.positions", (3,)))
        if np.ndim(self.positions) != 2:
            raise ValueError("TipTask.positions: expected shape (T, 3)")
        if self.directions is not None:
            d = finite_array(self.directions, "TipTask.directions", (3,))
            d = np.broadcast_to(d, np.shape(self.positions)).copy()
            if np.any(np.linalg.norm(d, axis=-1) <= 0):
                raise ValueError("TipTask.directions: zero vector")
            object.__setattr__(self, "directions", d / np.linalg.norm(d, axis=-1, keepdims=True))

    def n_samples(self) -> int | None:
        return len(self.positions)  # type: ignore[arg-type]

    def error_jacobian(self, arm: ContinuumArm, q: Array, n: int) -> tuple[Array, Array]:
        if self.directions is None:
            return point_error(arm, q, self.positions[n], None, None)  # type: ignore[index]
        e, J = point_error(arm, q, self.positions[n], None, self.directions[n])  # type: ignore[index]
        # orientation rows in meters at the arm's scale, so one damping fits both
        e[3:] *= arm.length_m
        J[3:] *= arm.length_m
        return e, J


@dataclass(frozen=True)
class PointTask:
    """Backbone point P(s) (s in [0, K]; K/2 = mid-point) follows ``positions`` (T, 3) [m]."""

    s: float
    positions: ArrayLike

    def __post_init__(self) -> None:
        object.__setattr__(self, "positions", finite_array(self.positions, "PointTask.positions", (3,)))
        if np.ndim(self.positions) != 2:
            raise ValueError("PointTask.positions: expected shape (T, 3)")

    def n_samples(self) -> int | None:
        return len(self.positions)  # type: ignore[arg-type]

    def error_jacobian(self, arm: ContinuumArm, q: Array, n: int) -> tuple[Array, Array]:
        return point_error(arm, q, self.positions[n], self.s, None)  # type: ignore[index]


@dataclass(frozen=True)
class TrocarTask:
    """The backbone passes through ``port_m`` (3,) [m]: the backbone point nearest to the port is kept on
    it, which for an inserting base is a remote-centre-of-motion constraint (2-D, across the body)."""

    port_m: ArrayLike
    n_search: int = 64

    def __post_init__(self) -> None:
        object.__setattr__(self, "port_m", finite_array(self.port_m, "TrocarTask.port_m", (3,)))
        _check_n_search(self.n_search, "TrocarTask")

    def n_samples(self) -> int | None:
        return None

    def nearest_s(self, arm: ContinuumArm, q: Array) -> float:
        """Arc coordinate s in [0, K] of the backbone point closest to the port."""
        return nearest_s(arm, q, np.asarray(self.port_m), self.n_search)

    def error_jacobian(self, arm: ContinuumArm, q: Array, n: int) -> tuple[Array, Array]:
        s = self.nearest_s(arm, q)
        lo, hi = max(s - 1e-4, 0.0), min(s + 1e-4, arm.n_links)
        t = arm.point(q, hi) - arm.point(q, lo)
        t = t / np.linalg.norm(t)
        # two directions across the body at the port
        a = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(t, a)
        basis = np.stack([a, b])
        e = basis @ (np.asarray(self.port_m) - arm.point(q, s))
        return e, basis @ arm.jacobian(q, s)


@dataclass(frozen=True)
class KeepOutTask:
    """The backbone stays at least ``radius_m`` [m] from ``center_m`` (3,) [m] (a ball inflated by the
    body's radius keeps the body's surface off it): a one-row inequality task on the backbone point
    nearest the centre. While that point is more than ``radius_m + zone_m`` away the row is zero (far from
    the ball the tasks below get every freedom); within the zone it asks the point to move out along the
    ball's normal to ``radius_m + margin_m`` (0 when it is already there, so it is held)."""

    center_m: ArrayLike
    radius_m: float
    margin_m: float = 0.002
    zone_m: float = 0.004
    n_search: int = 20

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_m", finite_array(self.center_m, "KeepOutTask.center_m", (3,)))
        if np.shape(self.center_m) != (3,):
            raise ValueError(f"KeepOutTask.center_m: expected shape (3,), got {np.shape(self.center_m)}")
        for name in ("radius_m", "margin_m", "zone_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"KeepOutTask.{name}: must be a finite length >= 0, got {v!r}")
        if self.zone_m < self.margin_m:
            raise ValueError(f"KeepOutTask.zone_m: must be >= margin_m ({self.margin_m}), got {self.zone_m}")
        _check_n_search(self.n_search, "KeepOutTask")

    def n_samples(self) -> int | None:
        return None

    def clearance_m(self, arm: ContinuumArm, q: Array) -> float:
        """Distance [m] of the backbone from the ball (negative: inside)."""
        c = np.asarray(self.center_m)
        return float(np.linalg.norm(arm.point(q, nearest_s(arm, q, c, self.n_search)) - c) - self.radius_m)

    def outside(self, points_m: ArrayLike) -> Array:
        """Points (..., 3) [m] closer to the centre than ``radius_m + zone_m`` moved radially out to that
        distance (a path for a point the ball keeps out; a point at the centre itself stays)."""
        p = finite_array(points_m, "points_m", (3,))
        c = np.asarray(self.center_m)
        d = np.linalg.norm(p - c, axis=-1, keepdims=True)
        r = self.radius_m + self.zone_m
        inside = (d < r) & (d > 0.0)
        return np.where(inside, c + (p - c) * (r / np.where(inside, d, 1.0)), p)

    def error_jacobian(self, arm: ContinuumArm, q: Array, n: int) -> tuple[Array, Array]:
        c = np.asarray(self.center_m)
        s = nearest_s(arm, q, c, self.n_search)
        away = arm.point(q, s) - c
        dist = float(np.linalg.norm(away))
        gap = dist - self.radius_m
        if gap >= self.zone_m or dist == 0.0:
            return np.zeros(1), np.zeros((1, arm.dof))
        return np.array([max(self.margin_m - gap, 0.0)]), ((away / dist) @ arm.jacobian(q, s))[None]


@dataclass(frozen=True, eq=False)
class ShapeLimits:
    """Linear bounds on every link's shape ``s = (Theta_x, Theta_y [rad], L - L0 [m])``:
    ``lower <= matrix @ s + offset <= upper`` row by row (dimensionless, e.g. normalized pressures).

    ``matrix`` (m, 3); ``offset`` (K, m), or (T, K, m) per trajectory sample (None: zero).
    A margin of 1 in these units counts as ``rest_length_m`` meters in the solvers' error rows.
    """

    matrix: Array
    lower: float
    upper: float
    offset: Array | None = None

    def __post_init__(self) -> None:
        A = np.asarray(self.matrix, dtype=np.float64)
        if A.ndim != 2 or A.shape[1] != 3 or not np.all(np.isfinite(A)):
            raise ValueError(f"ShapeLimits.matrix: expected a finite (m, 3) array, got shape {A.shape}")
        try:
            lo, hi = float(self.lower), float(self.upper)
        except (TypeError, ValueError) as err:
            raise ValueError(
                f"ShapeLimits: lower and upper must be numbers, got {self.lower!r}, {self.upper!r}") from err
        if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
            raise ValueError(f"ShapeLimits: need finite lower < upper, got {lo}, {hi}")
        object.__setattr__(self, "matrix", A)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        if self.offset is not None:
            off = np.asarray(self.offset, dtype=np.float64)
            if off.ndim not in (2, 3) or off.shape[-1] != A.shape[0] or not np.all(np.isfinite(off)):
                raise ValueError(f"ShapeLimits.offset: expected finite (K, {A.shape[0]}) or (T, K, {A.shape[0]}), "
                                 f"got shape {off.shape}")
            object.__setattr__(self, "offset", off)

    def values(self, arm: ContinuumArm, q: Array) -> Array:
        """The bounded quantities ``matrix @ s + offset``: (..., K, m)."""
        return self._of_shape(shape_unchecked(arm.links(q), arm.rest_length_m))

    def _of_shape(self, shape: Array) -> Array:
        u = shape @ self.matrix.T
        return u if self.offset is None else u + self.offset

    def margins(self, arm: ContinuumArm, q: Array) -> Array:
        """(..., K, 2m) signed margins [m]: (u - lower, upper - u) x L0, >= 0 inside."""
        return self.margins_of_shape(shape_unchecked(arm.links(q), arm.rest_length_m), arm.rest_length_m)

    def margins_of_shape(self, shape: Array, rest_length_m: float) -> Array:
        """margins from the link shapes (..., K, 3) directly."""
        u = self._of_shape(shape)
        return np.concatenate([u - self.lower, self.upper - u], axis=-1) * rest_length_m

    def sample(self, n: int) -> ShapeLimits:
        """The limits of trajectory sample n (the offset's row n if it has one per sample)."""
        if self.offset is None or self.offset.ndim == 2:
            return self
        return ShapeLimits(self.matrix, self.lower, self.upper, self.offset[n])

    def contains(self, arm: ContinuumArm, q: ArrayLike, *, tol: float = 1e-9) -> Array:
        """Whether every link satisfies the bounds (within tol): bool (...)."""
        return np.all(self.margins(arm, np.asarray(q, dtype=np.float64)) >= -tol * arm.rest_length_m,
                      axis=(-1, -2))


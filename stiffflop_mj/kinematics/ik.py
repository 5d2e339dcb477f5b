"""Inverse kinematics of the continuum arm: point IK, trajectory tracking (paper Eq. 6) and nullspace tasks.

Trajectory tracking integrates ``dq = J^+ dW`` with closed-loop error feedback: at every sample the
configuration is corrected towards the next task target with damped least squares, several times if
asked. Secondary tasks are solved in the nullspace of the higher-priority ones (recursive nullspace
projection), which for a mid-point task is exactly the paper's
``q0(t) = integral (I - J^+ J) J^+(s) dP/dt``. After each update the link lengths and bends are clipped
to the arm's limits, so every returned configuration is feasible.

Tasks (highest priority first in the list you pass):

* :class:`TipTask` — tip position, optionally with the tip axis along a direction (paper's W, 5-D).
* :class:`PointTask` — a backbone point ``P(s)`` follows its own trajectory (mid-point control).
* :class:`TrocarTask` — the backbone passes through a fixed port point (needs a base: ``with_base``).

Besides the arm's length and bend limits, :class:`ShapeLimits` adds linear bounds on each link's shape
coordinates (e.g. what the chambers of the pneumatic arm can hold: ``control.actuation_limits``); the
solvers treat them as they treat the limits (held as top-priority rows while active).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter1d

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.link import shape_unchecked, tip_from_arc

Array = NDArray[np.float64]

__all__ = [
    "IKDidNotConverge",
    "PointTask",
    "ShapeLimits",
    "TipTask",
    "TrackResult",
    "TrocarTask",
    "solve_position",
    "solve_trajectory",
    "solve_within_limits",
    "step_tasks",
    "track",
]


class IKDidNotConverge(RuntimeError):
    """The IK could not bring the residual below the tolerance."""

    def __init__(self, residual_m: float, iters: int) -> None:
        super().__init__(f"IK did not converge: residual {residual_m:.3e} m after {iters} iterations")
        self.residual_m = residual_m
        self.iters = iters


def _finite(x: ArrayLike, name: str, shape_tail: tuple[int, ...]) -> Array:
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a numeric array") from err
    if a.shape[a.ndim - len(shape_tail) :] != shape_tail:
        raise ValueError(f"{name}: expected trailing shape {shape_tail}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def _dls(J: Array, damping: float, *, eps: float = 0.05, max_damping: float = 0.05) -> Array:
    """Singularity-robust pseudo-inverse: (m, n) -> (n, m).

    Damped least squares with a damping that grows as the smallest singular value falls below
    ``eps`` (Maciejewski & Klein), so near-singular directions of a (projected) task Jacobian cannot
    produce large steps. Jacobians here are dimensionless (m per m) and O(1).
    """
    U, sv, Vt = np.linalg.svd(J, full_matrices=False)
    smin = sv[-1] if sv.size else 0.0
    lam2 = damping**2 + (max(0.0, 1.0 - (smin / eps) ** 2)) * max_damping**2
    return (Vt.T * (sv / (sv * sv + lam2))) @ U.T


def _tip_error(
    arm: ContinuumArm, q: Array, target: Array, s: float | None, direction: Array | None
) -> tuple[Array, Array]:
    """Stacked error (target - current) and Jacobian for a point (+ optional tip axis) task."""
    if direction is None:
        p = arm.point(q, arm.n_links if s is None else s)
        return target - p, arm.jacobian(q, s)
    W = arm.task(q, direction)
    J = arm.task_jacobian(q, direction)
    e = np.concatenate([target - W[:3], -W[3:]])
    return e, J


def _arc_coords(arm: ContinuumArm, q: Array) -> Array:
    """q -> x = [base..., (beta, alpha, L) per link], the coordinates in which the limits are boxes."""
    Q = arm.links(q)
    beta = arm.bends(q)
    alpha = np.arctan2(Q[..., 1], Q[..., 0])
    x = np.stack([beta, alpha, arm.lengths(q)], axis=-1).reshape(-1)
    off = arm.dof - 3 * arm.n_links
    return np.concatenate([q[:off], x])


def _from_arc_coords(arm: ContinuumArm, x: Array) -> Array:
    off = arm.dof - 3 * arm.n_links
    arc = x[off:].reshape(arm.n_links, 3)
    Q = tip_from_arc(arc[:, 2], arc[:, 1], arc[:, 0])
    return np.concatenate([x[:off], Q.reshape(-1)])


def solve_position(
    arm: ContinuumArm,
    target: ArrayLike,
    *,
    s: float | None = None,
    q0: ArrayLike | None = None,
    direction: ArrayLike | None = None,
    tol_m: float = 1e-6,
    max_iters: int = 200,
    n_restarts: int = 8,
) -> Array:
    """Feasible q placing P(s) (tip when s is None) at ``target`` (3,) [m], optionally with the tip axis
    along ``direction`` (3,).

    Bounded least squares (scipy's trust-region reflective) in arc coordinates (beta, alpha, L) per link,
    where the length and bending limits are exact box bounds. Starts from ``q0`` (default: slightly bent
    rest pose), then from up to ``n_restarts`` deterministic random feasible poses. The orientation
    residual is weighted by the arm length (meters at the arm's scale). Raises IKDidNotConverge.
    """
    from scipy.optimize import least_squares

    tgt = _finite(target, "target", (3,))
    dirn = None if direction is None else _finite(direction, "direction", (3,))
    if s is not None and not 0.0 <= float(s) <= arm.n_links:
        raise ValueError(f"s: must lie in [0, {arm.n_links}], got {s}")
    if max_iters < 1:
        raise ValueError("max_iters: must be >= 1")
    off = arm.dof - 3 * arm.n_links
    L0 = arm.rest_length_m
    lo = np.concatenate([np.full(off, -np.inf), np.tile([0.0, -np.inf, L0], arm.n_links)])
    hi = np.concatenate(
        [np.full(off, np.inf), np.tile([arm.max_bend_rad, np.inf, (1 + arm.max_elongation) * L0], arm.n_links)]
    )

    row_scale = np.ones(3 if dirn is None else 5)
    row_scale[3:] = arm.length_m

    def residual(x: Array) -> Array:
        e, _ = _tip_error(arm, _from_arc_coords(arm, x), tgt, s, dirn)
        return e * row_scale

    def jac(x: Array) -> Array:
        _, J = _tip_error(arm, _from_arc_coords(arm, x), tgt, s, dirn)
        # chain rule through the arc coordinates: dQ/d(beta, alpha, L) per link by central differences
        # of the closed-form map (cheap, no kinematics involved)
        arc = x[off:].reshape(arm.n_links, 3)
        dQdx = np.zeros((arm.n_links, 3, 3))
        for c, h in enumerate((1e-7, 1e-7, 1e-7 * L0)):
            dp, dm = arc.copy(), arc.copy()
            dp[:, c] += h
            dm[:, c] -= h
            dQdx[:, :, c] = (
                tip_from_arc(dp[:, 2], dp[:, 1], dp[:, 0]) - tip_from_arc(dm[:, 2], dm[:, 1], dm[:, 0])
            ) / (2 * h)
        Jx = J.copy()
        for i in range(arm.n_links):
            cols = slice(off + 3 * i, off + 3 * i + 3)
            Jx[:, cols] = J[:, cols] @ dQdx[i]
        return -Jx * row_scale[:, None]

    rng = np.random.default_rng(0)
    starts = []
    if q0 is not None:
        starts.append(_arc_coords(arm, arm.clip_to_limits(_finite(q0, "q0", (arm.dof,)))))
    x_rest = _arc_coords(arm, arm.rest_q())
    x_rest[off::3] = 0.1
    x_rest[off + 2 :: 3] = L0 * (1 + 0.5 * arm.max_elongation)
    starts.append(x_rest)
    for _ in range(n_restarts):
        x = x_rest.copy()
        x[off::3] = rng.uniform(0.0, arm.max_bend_rad, arm.n_links)
        x[off + 1 :: 3] = rng.uniform(-np.pi, np.pi, arm.n_links)
        x[off + 2 :: 3] = rng.uniform(L0, (1 + arm.max_elongation) * L0, arm.n_links)
        starts.append(x)
    best_cost, evals = np.inf, 0
    for x_start in starts:
        x_start = np.clip(x_start, lo, hi)
        sol = least_squares(
            residual, x_start, jac=jac, bounds=(lo, hi), method="trf", x_scale="jac",
            xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=max_iters,
        )  # fmt: skip
        evals += sol.nfev
        cost = float(np.linalg.norm(sol.fun))
        if cost < best_cost:
            best_cost, best_x = cost, sol.x
        if best_cost <= tol_m:
            return arm.clip_to_limits(_from_arc_coords(arm, best_x))
    raise IKDidNotConverge(best_cost, evals)


# --------------------------------------------------------------------------------------------------
# Trajectory tracking with prioritized nullspace tasks
# --------------------------------------------------------------------------------------------------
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
        object.__setattr__(self, "positions", _finite(self.positions, "TipTask.positions", (3,)))
        if np.ndim(self.positions) != 2:
            raise ValueError("TipTask.positions: expected shape (T, 3)")
        if self.directions is not None:
            d = _finite(self.directions, "TipTask.directions", (3,))
            d = np.broadcast_to(d, np.shape(self.positions)).copy()
            if np.any(np.linalg.norm(d, axis=-1) <= 0):
                raise ValueError("TipTask.directions: zero vector")
            object.__setattr__(self, "directions", d / np.linalg.norm(d, axis=-1, keepdims=True))

    def n_samples(self) -> int | None:
        return len(self.positions)  # type: ignore[arg-type]

    def error_jacobian(self, arm: ContinuumArm, q: Array, n: int) -> tuple[Array, Array]:
        if self.directions is None:
            return _tip_error(arm, q, self.positions[n], None, None)  # type: ignore[index]
        e, J = _tip_error(arm, q, self.positions[n], None, self.directions[n])  # type: ignore[index]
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
        object.__setattr__(self, "positions", _finite(self.positions, "PointTask.positions", (3,)))
        if np.ndim(self.positions) != 2:
            raise ValueError("PointTask.positions: expected shape (T, 3)")

    def n_samples(self) -> int | None:
        return len(self.positions)  # type: ignore[arg-type]

    def error_jacobian(self, arm: ContinuumArm, q: Array, n: int) -> tuple[Array, Array]:
        return _tip_error(arm, q, self.positions[n], self.s, None)  # type: ignore[index]


@dataclass(frozen=True)
class TrocarTask:
    """The backbone passes through ``port_m`` (3,) [m]: the backbone point nearest to the port is kept on
    it, which for an inserting base is a remote-centre-of-motion constraint (2-D, across the body)."""

    port_m: ArrayLike
    n_search: int = 64

    def __post_init__(self) -> None:
        object.__setattr__(self, "port_m", _finite(self.port_m, "TrocarTask.port_m", (3,)))

    def n_samples(self) -> int | None:
        return None

    def nearest_s(self, arm: ContinuumArm, q: Array) -> float:
        """Arc coordinate s in [0, K] of the backbone point closest to the port."""
        pts = arm.backbone(q, self.n_search)
        port = np.asarray(self.port_m)
        i = int(np.argmin(np.sum((pts - port) ** 2, axis=-1)))
        K = arm.n_links
        h = 1.0 / self.n_search
        s = i * h
        # refine by a few Newton steps on |P(s) - port|^2 with dP/ds by central differences
        for _ in range(3):
            lo, hi = max(s - 1e-4, 0.0), min(s + 1e-4, K)
            t = (arm.point(q, hi) - arm.point(q, lo)) / (hi - lo)
            ds = float(np.dot(port - arm.point(q, s), t) / max(np.dot(t, t), 1e-18))
            s = float(np.clip(s + ds, max(s - h, 0.0), min(s + h, K)))
        return s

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


def _limit_values(arm: ContinuumArm, q: Array, extra: ShapeLimits | None = None) -> Array:
    """(K, 3 [+ 2m]) signed limit margins per link: L - L0, Lmax - L, beta_max - beta, then the margins
    of the extra shape limits [m] (>= 0 when feasible)."""
    L0 = arm.rest_length_m
    if extra is None:
        L, bend = arm.lengths(q), arm.bends(q)
    else:  # one shape evaluation for both: |Theta| is the bend, dL + L0 the length
        shape = shape_unchecked(arm.links(q), L0)
        L, bend = shape[..., 2] + L0, np.hypot(shape[..., 0], shape[..., 1])
    out = np.stack([L - L0, (1 + arm.max_elongation) * L0 - L, arm.max_bend_rad - bend], axis=-1)
    return out if extra is None else np.concatenate([out, extra.margins_of_shape(shape, L0)], axis=-1)


def _violated_limits(arm: ContinuumArm, q: Array, extra: ShapeLimits | None = None) -> list[tuple[int, int]]:
    margins = _limit_values(arm, q, extra)
    tol = 1e-12 * arm.rest_length_m
    return [(int(i), int(k)) for i, k in zip(*np.nonzero(margins < -tol), strict=True)]


def _limit_task(
    arm: ContinuumArm, q: Array, active: list[tuple[int, int]], buffer: float = 1e-3,
    extra: ShapeLimits | None = None,
) -> tuple[Array, Array]:
    """Active limits as equality constraints that bring the margin to a small buffer inside the limit
    (``buffer`` x L0, or x 1 rad), so the clip after the step rarely has anything left to do.
    Jacobian by central differences."""
    off = arm.dof - 3 * arm.n_links
    h = 1e-7 * arm.rest_length_m
    margins = _limit_values(arm, q, extra)
    e = np.empty(len(active))
    J = np.zeros((len(active), arm.dof))
    for row, (i, k) in enumerate(active):
        e[row] = buffer * (1.0 if k == 2 else arm.rest_length_m) - margins[i, k]
        for c in range(3):
            col = off + 3 * i + c
            qp, qm = q.copy(), q.copy()
            qp[col] += h
            qm[col] -= h
            J[row, col] = (_limit_values(arm, qp, extra)[i, k] - _limit_values(arm, qm, extra)[i, k]) / (2 * h)
    scale = np.where([k == 2 for _, k in active], arm.rest_length_m, 1.0)
    return e * scale, J * scale[:, None]


def _rest_budget(a: Array, b: Array, cap: float) -> Array:
    """Largest f in [0, 1] with |a + f b| <= cap, given |a| <= cap, for steps a, b (..., n) -> (...)."""
    aa, ab, bb = np.sum(a * a, -1), np.sum(a * b, -1), np.sum(b * b, -1)
    root = np.sqrt(np.maximum(ab * ab - bb * (aa - cap * cap), 0.0))
    f = (root - ab) / np.where(bb > 0.0, bb, 1.0)
    fits = (bb == 0.0) | (aa + 2.0 * ab + bb <= cap * cap)
    return np.where(fits, 1.0, np.clip(f, 0.0, 1.0))


def step_tasks(
    arm: ContinuumArm,
    q: Array,
    stack: Sequence[tuple[Array, Array]],
    *,
    damping: float,
    max_step_m: float,
    posture_gain: float = 0.0,
    q_posture: Array | None = None,
    limits: ShapeLimits | None = None,
) -> Array:
    """One prioritized damped least-squares correction of q (dof,) with active length/bend limits
    (and the shape ``limits``, if given).

    ``stack``: (error (m,), Jacobian (m, dof)) per task, highest priority first; each level is solved in
    the nullspace of the ones before. Limits that the step would cross become top-priority equality
    tasks (active set, a few passes), an optional posture pull acts in the remaining nullspace, the step
    is capped at ``max_step_m``, and the result is clipped to the limits. Returns the new q.
    """
    eye = np.eye(arm.dof)
    active: list[tuple[int, int]] = []
    dq = np.zeros(arm.dof)
    for _attempt in range(1 + 2 * arm.n_links):
        levels = ([_limit_task(arm, q, active, extra=limits)] if active else []) + list(stack)
        dq = np.zeros(arm.dof)
        dq_limits = dq
        N = eye
        for level, (e, J) in enumerate(levels):
            JN = J @ N
            pinv = _dls(JN, damping)
            dq = dq + pinv @ (e - J @ dq)
            N = N - pinv @ JN
            if level == 0 and active:
                dq_limits = dq
        if posture_gain > 0.0 and q_posture is not None:
            dq = dq + N @ (posture_gain * (q_posture - q))
        # cap the step, the limits' part first: the tasks get what is left of the budget
        top = float(np.linalg.norm(dq_limits))
        if top > max_step_m:
            dq = dq_limits * (max_step_m / top)
        else:
            rest = dq - dq_limits
            dq = dq_limits + float(_rest_budget(dq_limits, rest, max_step_m)) * rest
        new = [c for c in _violated_limits(arm, q + dq, limits) if c not in active]
        if not new:
            break
        active += new
    return arm.clip_to_limits(q + dq)


@dataclass(frozen=True)
class TrackResult:
    """q (T, dof) along the trajectory and the residual norm of each task at each sample (T, n_tasks)."""

    q: Array
    errors: Array = field(repr=False)


def track(
    arm: ContinuumArm,
    q0: ArrayLike,
    tasks: Sequence[Task],
    *,
    iters_per_step: int = 3,
    damping: float = 1e-3,
    max_step: float = 0.2,
    posture_gain: float = 0.0,
    q_posture: ArrayLike | None = None,
    limits: ShapeLimits | None = None,
) -> TrackResult:
    """Follow the tasks' trajectories from ``q0`` (paper Eq. 6 with closed-loop error feedback).

    ``tasks`` are in priority order; each is solved in the nullspace of the ones before it. At each of
    the T samples, ``iters_per_step`` damped least-squares corrections move q towards the sample's
    targets. ``max_step`` bounds a correction (in units of the rest length), ``posture_gain`` adds a
    pull towards ``q_posture`` (default the rest configuration) in the remaining nullspace, which
    keeps redundant configurations away from the limits. ``limits``: extra shape limits (an offset per
    sample is taken row by row). Returns feasible configurations.
    """
    if not tasks:
        raise ValueError("tasks: give at least one task")
    lengths = {t.n_samples() for t in tasks} - {None}
    if len(lengths) != 1:
        raise ValueError(f"tasks: trajectory tasks must share one number of samples, got {sorted(lengths)}")
    T = lengths.pop()
    if iters_per_step < 1:
        raise ValueError("iters_per_step: must be >= 1")
    q = arm.clip_to_limits(_finite(q0, "q0", (arm.dof,)))
    posture = arm.rest_q() if q_posture is None else _finite(q_posture, "q_posture", (arm.dof,))
    lam = damping * arm.length_m
    step_cap = max_step * arm.rest_length_m
    out = np.empty((T, arm.dof))
    errs = np.empty((T, len(tasks)))
    for n in range(T):
        lim = None if limits is None else limits.sample(n)
        for _ in range(iters_per_step):
            q = step_tasks(
                arm, q, [task.error_jacobian(arm, q, n) for task in tasks], damping=lam, max_step_m=step_cap,
                posture_gain=posture_gain, q_posture=posture, limits=lim,
            )  # fmt: skip
        out[n] = q
        errs[n] = [np.linalg.norm(task.error_jacobian(arm, q, n)[0]) for task in tasks]
    return TrackResult(q=out, errors=errs)


# --------------------------------------------------------------------------------------------------
# Batched trajectory solve (every sample at once)
# --------------------------------------------------------------------------------------------------
def _batched_pinv(J: Array, damping: float, *, eps: float = 0.05, max_damping: float = 0.05) -> Array:
    """Singularity-robust pseudo-inverse of a stack of Jacobians (..., m, n) -> (..., n, m) (see _dls)."""
    U, sv, Vt = np.linalg.svd(J, full_matrices=False)
    smin = sv[..., -1:]
    lam2 = damping**2 + np.clip(1.0 - (smin / eps) ** 2, 0.0, None) * max_damping**2
    return np.swapaxes(Vt, -1, -2) @ ((sv / (sv * sv + lam2))[..., :, None] * np.swapaxes(U, -1, -2))


def _cap(dq: Array, cap: float) -> Array:
    """Scale each row of dq (T, n) down to a norm of at most ``cap``."""
    norm = np.linalg.norm(dq, axis=-1, keepdims=True)
    return dq * np.minimum(1.0, cap / np.maximum(norm, 1e-300))


_LIMIT_BUFFER = 1e-3  # how far inside a limit a held limit is kept (x L0 for lengths, rad for bends)
_SHAPE_ZONE = 0.02  # how close to a shape limit (in its units) the batched solve starts holding it


def _limit_rows(arm: ContinuumArm, q: Array, extra: ShapeLimits | None = None) -> tuple[Array, Array]:
    """Limit margins (T, K, M) and their gradients w.r.t. each link's Q (T, K, M, 3), by central
    differences (a link's margins depend on its own Q only, so all links are perturbed at once)."""
    off = arm.dof - 3 * arm.n_links
    h = 1e-7 * arm.rest_length_m
    margins = _limit_values(arm, q, extra)
    grads = np.empty(margins.shape + (3,))
    for c in range(3):
        qp, qm = q.copy(), q.copy()
        qp[:, off + c :: 3] += h
        qm[:, off + c :: 3] -= h
        grads[..., c] = (_limit_values(arm, qp, extra) - _limit_values(arm, qm, extra)) / (2 * h)
    scale = np.ones(margins.shape[-1])
    scale[2] = arm.rest_length_m  # bends in meters at the link scale
    return margins * scale, grads * scale[:, None]


def solve_trajectory(
    arm: ContinuumArm,
    q_init: ArrayLike,
    tip_m: ArrayLike,
    *,
    points: Sequence[tuple[float, ArrayLike]] = (),
    iters: int = 8,
    damping: float = 1e-3,
    hold_limits: bool = False,
    repair_tol_m: float | None = 1e-6,
    limits: ShapeLimits | None = None,
) -> TrackResult:
    """Tip on ``tip_m`` (T, 3) first, then backbone points P(s) on their paths in its nullspace, at every
    sample at once (batched Gauss-Newton from ``q_init`` (T, dof), e.g. the previous solution).

    The fast counterpart of :func:`track` for many rollouts of the same kind: samples are solved
    independently from a smooth initial guess, so the result is as smooth as the guess and the targets.
    Each correction is clipped to the limits; with ``hold_limits`` the limits reached are also held as
    top-priority equality tasks (exact where limits are active, but a limit switching on between two
    neighbouring samples can make the redundant solution jump there). Samples whose tip residual is
    still above ``repair_tol_m`` (typically where limits are active) are then re-solved one by one with
    the active-set limit handling of :func:`track` (None: no repair). Shape ``limits`` are always held
    while active, like the limits with ``hold_limits``, and no secondary step may leave them. Errors:
    (T, 1 + len(points)) residual norms [m].
    """
    q = arm.clip_to_limits(_finite(q_init, "q_init", (arm.dof,)))
    tip = _finite(tip_m, "tip_m", (3,))
    if q.ndim != 2 or tip.shape != (q.shape[0], 3):
        raise ValueError(f"tip_m: expected shape ({q.shape[0]}, 3) matching q_init, got {tip.shape}")
    pts = [(float(s), _finite(p, "points", (3,))) for s, p in points]
    for s, p in pts:
        if p.shape != tip.shape:
            raise ValueError(f"points: path for s = {s} must have shape {tip.shape}, got {p.shape}")
    lam = damping * arm.length_m
    eye = np.eye(arm.dof)
    step_cap = 0.2 * arm.rest_length_m
    off = arm.dof - 3 * arm.n_links
    T = q.shape[0]
    for _ in range(iters):
        # limits first: each link limit within a small buffer becomes a 1-row equality task that holds
        # it at the buffer (inactive rows are zero), so the tip and points use the remaining freedom
        dq = np.zeros((T, arm.dof))
        N = np.broadcast_to(eye, (T, arm.dof, arm.dof)).copy()
        held = list(range(3)) if hold_limits else []
        if limits is not None:
            held += list(range(3, 3 + 2 * limits.matrix.shape[0]))
        margins, grads = _limit_rows(arm, q, limits) if held else (None, None)
        buf = _LIMIT_BUFFER * arm.rest_length_m
        for i in range(arm.n_links if held else 0):
            for k in held:
                # shape limits are held from a wider zone on (no step may move towards them from there,
                # since the samples are not re-checked within an iteration), and pushed back only if crossed
                zone = buf if k < 3 else _SHAPE_ZONE * arm.rest_length_m
                active = margins[:, i, k] < zone
                if not np.any(active):
                    continue
                row = np.zeros((T, arm.dof))
                row[:, off + 3 * i : off + 3 * i + 3] = grads[:, i, k] * active[:, None]
                push = buf - margins[:, i, k]
                if k >= 3:
                    push = np.maximum(push, 0.0)
                e_row = np.where(active, push, 0.0)
                rN = np.einsum("tj,tjk->tk", row, N)
                n2 = np.sum(rN * rN, axis=-1, keepdims=True)
                # a row (nearly) dependent on the rows held before it is already held by them: skip it
                pinv_row = np.where(n2 > 1e-8, rN / np.maximum(n2, 1e-300), 0.0)
                dq = dq + pinv_row * (e_row - np.sum(row * dq, axis=-1))[:, None]
                N = N - pinv_row[:, :, None] * rN[:, None, :]
        dq_limits = _cap(dq, step_cap)  # the held limits get the step budget first
        e = tip - arm.forward(q)[0]
        J = arm.jacobian(q)
        JN = J @ N
        pinv = _batched_pinv(JN, lam)
        dq_tip = np.einsum("tij,tj->ti", pinv, e - np.einsum("tij,tj->ti", J, dq))
        dq = dq_limits + _rest_budget(dq_limits, dq_tip, step_cap)[:, None] * dq_tip
        N = N - pinv @ JN
        dq_sec = np.zeros_like(dq)
        for s, p in pts:
            e2 = p - arm.point(q, s)
            J2 = arm.jacobian(q, s)
            J2N = J2 @ N
            pinv2 = _batched_pinv(J2N, lam)
            dq_sec = dq_sec + np.einsum("tij,tj->ti", pinv2, e2 - np.einsum("tij,tj->ti", J2, dq + dq_sec))
            N = N - pinv2 @ J2N
        # the secondary tasks may not push the arm into a limit: take the largest fraction of their step
        # (1, 1/2, ... 0) that keeps every link within its limits, so the clip never spoils the tip
        dq_sec = _cap(dq_sec, step_cap)
        # (a violation below 1e-4 L0 is allowed: the clip then moves the tip by micrometres at most; a
        # shape limit the primary step leaves violated may not get worse)
        frac = np.zeros(T)
        tol = -1e-4 * arm.rest_length_m
        floor = np.minimum(_limit_values(arm, q + dq, limits), tol) if limits is not None else tol
        for f in (1.0, 0.5, 0.25, 0.125):
            ok = (frac == 0.0) & np.all(_limit_values(arm, q + dq + f * dq_sec, limits) >= floor, axis=(-1, -2))
            frac[ok] = f
        q = arm.clip_to_limits(q + dq + frac[:, None] * dq_sec)
    tip_err = np.linalg.norm(tip - arm.forward(q)[0], axis=-1)
    if repair_tol_m is not None:
        for n in np.nonzero(tip_err > repair_tol_m)[0]:
            tasks: list[Task] = [TipTask(tip[n : n + 1])]
            tasks += [PointTask(s, p[n : n + 1]) for s, p in pts]
            lim = None if limits is None else limits.sample(int(n))
            q[n] = track(arm, q[n], tasks, iters_per_step=iters, damping=damping, limits=lim).q[0]
    errs = [np.linalg.norm(tip - arm.forward(q)[0], axis=-1)]
    errs += [np.linalg.norm(p - arm.point(q, s), axis=-1) for s, p in pts]
    return TrackResult(q=q, errors=np.stack(errs, axis=-1))


def solve_within_limits(
    arm: ContinuumArm,
    q_init: ArrayLike,
    tip_m: ArrayLike,
    limits_of: Callable[[Array | None], ShapeLimits | None],
    *,
    points: Sequence[tuple[float, ArrayLike]] = (),
    iters: int = 6,
    smoothing_samples: float = 0.0,
    rounds: int = 2,
) -> Array:
    """:func:`solve_trajectory` under shape limits that depend on the motion itself.

    ``limits_of(None)`` gives the static limits and ``limits_of(q)`` those along the motion q (T, dof)
    (e.g. the chambers' pressure range under the motion's gravity and inertial loads). The tip and
    points are solved within the static limits; then ``rounds`` times the motion is smoothed in time
    (Gaussian, ``smoothing_samples``: where limits switch on, neighbouring samples can land on distant
    solutions) and the tip re-solved, within the limits of the smoothed motion except in the last round:
    there the small tip correction of the smoothed, nearly feasible motion is made without limits, so
    that no limit switching on between two samples makes the motion jump again. Returns q (T, dof).
    """
    if rounds < 1:
        raise ValueError(f"rounds: must be >= 1, got {rounds!r}")
    lim = limits_of(None)
    q = solve_trajectory(arm, q_init, tip_m, points=points, iters=iters, repair_tol_m=None, limits=lim).q
    if lim is None:
        return q
    for r in range(rounds):
        if smoothing_samples > 0.0:
            q = gaussian_filter1d(q, smoothing_samples, axis=0, mode="nearest")
        lim = limits_of(q) if r < rounds - 1 else None
        q = solve_trajectory(arm, q, tip_m, iters=4, repair_tol_m=None, limits=lim).q
    return q

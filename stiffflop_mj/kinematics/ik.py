"""Inverse kinematics of the continuum arm: point IK, trajectory tracking (paper Eq. 6), batched solves.

Trajectory tracking integrates ``dq = J^+ dW`` with closed-loop error feedback: at every sample the
configuration is corrected towards the next task target with damped least squares, several times if
asked. Secondary tasks (:mod:`stiffflop_mj.kinematics.tasks`, highest priority first in the list you
pass) are solved in the nullspace of the higher-priority ones (recursive nullspace projection), which for
a mid-point task is exactly the paper's ``q0(t) = integral (I - J^+ J) J^+(s) dP/dt``. After each update
the link lengths and bends are clipped to the arm's limits, so every returned configuration is feasible.
:class:`~stiffflop_mj.kinematics.tasks.ShapeLimits` are treated as the limits are (held as top-priority
rows while active).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter1d

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.link import shape_unchecked, tip_from_arc
from stiffflop_mj.kinematics.tasks import PointTask, ShapeLimits, Task, TipTask, finite_array, point_error

Array = NDArray[np.float64]

__all__ = [
    "IKDidNotConverge",
    "TrackResult",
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


def _arc_jacobian(arm: ContinuumArm, x: Array, J: Array) -> Array:
    """J (m, dof) w.r.t. q -> (m, dof) w.r.t. the arc coordinates x: the chain rule through dQ/d(beta,
    alpha, L) per link, by central differences of the closed-form map (cheap, no kinematics involved)."""
    off = arm.dof - 3 * arm.n_links
    arc = x[off:].reshape(arm.n_links, 3)
    dQdx = np.zeros((arm.n_links, 3, 3))
    for c, h in enumerate((1e-7, 1e-7, 1e-7 * arm.rest_length_m)):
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
    return Jx


def _ik_starts(arm: ContinuumArm, q0: ArrayLike | None, n_restarts: int) -> list[Array]:
    """Starting points of solve_position in arc coordinates: q0 (if given), a slightly bent rest pose,
    then ``n_restarts`` feasible poses drawn from a fixed seed (deterministic)."""
    off = arm.dof - 3 * arm.n_links
    L0 = arm.rest_length_m
    rng = np.random.default_rng(0)
    starts = []
    if q0 is not None:
        starts.append(_arc_coords(arm, arm.clip_to_limits(finite_array(q0, "q0", (arm.dof,)))))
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
    return starts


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

    tgt = finite_array(target, "target", (3,))
    dirn = None if direction is None else finite_array(direction, "direction", (3,))
    for name, a in (("target", tgt), ("direction", dirn)):
        if a is not None and a.shape != (3,):
            raise ValueError(f"{name}: expected one point (3,), got shape {a.shape}")
    if s is not None and not 0.0 <= float(s) <= arm.n_links:
        raise ValueError(f"s: must lie in [0, {arm.n_links}], got {s}")
    if isinstance(max_iters, bool) or not isinstance(max_iters, int | np.integer) or max_iters < 1:
        raise ValueError(f"max_iters: must be an integer >= 1, got {max_iters!r}")
    off = arm.dof - 3 * arm.n_links
    L0 = arm.rest_length_m
    lo = np.concatenate([np.full(off, -np.inf), np.tile([0.0, -np.inf, L0], arm.n_links)])
    hi = np.concatenate(
        [np.full(off, np.inf), np.tile([arm.max_bend_rad, np.inf, (1 + arm.max_elongation) * L0], arm.n_links)]
    )

    row_scale = np.ones(3 if dirn is None else 5)
    row_scale[3:] = arm.length_m

    def residual(x: Array) -> Array:
        e, _ = point_error(arm, _from_arc_coords(arm, x), tgt, s, dirn)
        return e * row_scale

    def jac(x: Array) -> Array:
        _, J = point_error(arm, _from_arc_coords(arm, x), tgt, s, dirn)
        return -_arc_jacobian(arm, x, J) * row_scale[:, None]

    starts = _ik_starts(arm, q0, n_restarts)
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


def rest_budget(a: Array, b: Array, cap: float) -> Array:
    """Largest f in [0, 1] with |a + f b| <= cap, given |a| <= cap, for steps a, b (..., n) -> (...).

    How much of the tasks' step ``b`` fits in the step budget ``cap`` that the limits' step ``a`` left.
    """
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
            dq = dq_limits + float(rest_budget(dq_limits, rest, max_step_m)) * rest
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


def _check_gains(damping: float, max_step: float | None) -> None:
    """ValueError unless damping >= 0 and max_step > 0 (when given) are finite numbers."""
    if not (isinstance(damping, int | float | np.number) and math.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping: must be a finite number >= 0, got {damping!r}")
    if max_step is not None and not (isinstance(max_step, int | float | np.number) and math.isfinite(max_step)
                                     and max_step > 0):
        raise ValueError(f"max_step: must be a finite number > 0, got {max_step!r}")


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
    q = arm.clip_to_limits(finite_array(q0, "q0", (arm.dof,)))
    if q.shape != (arm.dof,):
        raise ValueError(f"q0: expected one configuration ({arm.dof},), got shape {q.shape}")
    posture = arm.rest_q() if q_posture is None else finite_array(q_posture, "q_posture", (arm.dof,))
    _check_gains(damping, max_step)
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
    # q and, per coordinate c, q + h and q - h in that coordinate of every link: one evaluation of all seven
    # (elementwise per sample, so each gives the numbers it gives on its own)
    batch = np.empty((7,) + q.shape)
    batch[...] = q
    for c in range(3):
        batch[1 + 2 * c][:, off + c :: 3] += h
        batch[2 + 2 * c][:, off + c :: 3] -= h
    values = _limit_values(arm, batch, extra)
    margins = values[0]
    grads = np.empty(margins.shape + (3,))
    for c in range(3):
        grads[..., c] = (values[1 + 2 * c] - values[2 + 2 * c]) / (2 * h)
    scale = np.ones(margins.shape[-1])
    scale[2] = arm.rest_length_m  # bends in meters at the link scale
    return margins * scale, grads * scale[:, None]


def _held_limits_step(
    arm: ContinuumArm, q: Array, held: list[int], limits: ShapeLimits | None
) -> tuple[Array, Array]:
    """The step dq (T, dof) of the held limits and the nullspace N (T, dof, dof) they leave.

    Each link limit ``k`` in ``held`` within a small buffer becomes a 1-row equality task that holds it at
    the buffer (inactive rows are zero), so the tip and points use the remaining freedom.
    """
    T = q.shape[0]
    off = arm.dof - 3 * arm.n_links
    dq = np.zeros((T, arm.dof))
    N = np.broadcast_to(np.eye(arm.dof), (T, arm.dof, arm.dof)).copy()
    if not held:
        return dq, N
    margins, grads = _limit_rows(arm, q, limits)
    buf = _LIMIT_BUFFER * arm.rest_length_m
    # shape limits are held from a wider zone on (no step may move towards them from there, since the
    # samples are not re-checked within an iteration), and pushed back only if crossed
    zones = np.array([buf if k < 3 else _SHAPE_ZONE * arm.rest_length_m for k in held])
    actives = margins[:, :, held] < zones  # (T, K, len(held)): which samples hold each limit
    any_active = actives.any(axis=0).tolist()
    row, outer = np.zeros((T, arm.dof)), np.empty_like(N)
    add = np.add.reduce  # np.sum(x, axis) is add.reduce(x, axis)
    for i in range(arm.n_links):
        for h, k in enumerate(held):
            if not any_active[i][h]:
                continue
            active = actives[:, i, h]
            row[:, off : off + 3 * arm.n_links] = 0.0
            row[:, off + 3 * i : off + 3 * i + 3] = grads[:, i, k] * active[:, None]
            push = buf - margins[:, i, k]
            if k >= 3:
                push = np.maximum(push, 0.0)
            e_row = np.where(active, push, 0.0)
            rN = np.einsum("tj,tjk->tk", row, N)
            n2 = add(rN * rN, axis=-1, keepdims=True)
            # a row (nearly) dependent on the rows held before it is already held by them: skip it
            pinv_row = np.where(n2 > 1e-8, rN / np.maximum(n2, 1e-300), 0.0)
            dq = dq + pinv_row * (e_row - add(row * dq, axis=-1))[:, None]
            np.subtract(N, np.multiply(pinv_row[:, :, None], rN[:, None, :], out=outer), out=N)  # N - outer
    return dq, N


def _secondary_fraction(
    arm: ContinuumArm, q: Array, dq: Array, dq_sec: Array, limits: ShapeLimits | None
) -> Array:
    """Per sample (T,), the largest fraction (1, 1/2, 1/4, 1/8, else 0) of the secondary step ``dq_sec``
    that keeps every link within its limits after the primary step ``dq``, so the clip never spoils the
    tip. A violation below 1e-4 L0 is allowed (the clip then moves the tip by micrometres at most); a
    shape limit the primary step leaves violated may not get worse."""
    frac = np.zeros(q.shape[0])
    tol = -1e-4 * arm.rest_length_m
    fractions = (1.0, 0.5, 0.25, 0.125)
    # the primary step's end (for the floor, with shape limits) and every candidate, in one evaluation
    first = 0 if limits is None else 1
    trials = np.empty((first + len(fractions),) + q.shape)
    base = q + dq if limits is None else np.add(q, dq, out=trials[0])
    for n, f in enumerate(fractions):
        np.add(base, f * dq_sec, out=trials[first + n])  # q + dq + f dq_sec
    values = _limit_values(arm, trials, limits)
    floor = np.minimum(values[0], tol) if limits is not None else tol
    for n, f in enumerate(fractions):
        ok = (frac == 0.0) & np.all(values[first + n] >= floor, axis=(-1, -2))
        frac[ok] = f
    return frac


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
    q = arm.clip_to_limits(finite_array(q_init, "q_init", (arm.dof,)))
    if isinstance(iters, bool) or not isinstance(iters, int | np.integer) or iters < 1:
        raise ValueError(f"iters: must be an integer >= 1, got {iters!r}")
    _check_gains(damping, None)
    tip = finite_array(tip_m, "tip_m", (3,))
    if q.ndim != 2 or tip.shape != (q.shape[0], 3):
        raise ValueError(f"tip_m: expected shape ({q.shape[0]}, 3) matching q_init, got {tip.shape}")
    pts = [(float(s), finite_array(p, "points", (3,))) for s, p in points]
    for s, p in pts:
        if p.shape != tip.shape:
            raise ValueError(f"points: path for s = {s} must have shape {tip.shape}, got {p.shape}")
    lam = damping * arm.length_m
    step_cap = 0.2 * arm.rest_length_m
    held = list(range(3)) if hold_limits else []
    if limits is not None:
        held += list(range(3, 3 + 2 * limits.matrix.shape[0]))
    for _ in range(iters):
        # limits first, then the tip in their nullspace, then the points in the tip's
        dq, N = _held_limits_step(arm, q, held, limits)
        dq_limits = _cap(dq, step_cap)  # the held limits get the step budget first
        y, J = arm.point_and_jacobian(q)
        e = tip - y
        JN = J @ N
        pinv = _batched_pinv(JN, lam)
        dq_tip = np.einsum("tij,tj->ti", pinv, e - np.einsum("tij,tj->ti", J, dq))
        dq = dq_limits + rest_budget(dq_limits, dq_tip, step_cap)[:, None] * dq_tip
        N = N - pinv @ JN
        dq_sec = np.zeros_like(dq)
        for s, p in pts:
            ps, J2 = arm.point_and_jacobian(q, s)
            e2 = p - ps
            J2N = J2 @ N
            pinv2 = _batched_pinv(J2N, lam)
            dq_sec = dq_sec + np.einsum("tij,tj->ti", pinv2, e2 - np.einsum("tij,tj->ti", J2, dq + dq_sec))
            N = N - pinv2 @ J2N
        dq_sec = _cap(dq_sec, step_cap)
        frac = _secondary_fraction(arm, q, dq, dq_sec, limits)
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
    settled: Callable[[Array], bool] | None = None,
    max_rounds: int = 8,
) -> Array:
    """:func:`solve_trajectory` under shape limits that depend on the motion itself.

    ``limits_of(None)`` gives the static limits and ``limits_of(q)`` those along the motion q (T, dof)
    (e.g. the chambers' pressure range under the motion's gravity and inertial loads). The tip and
    points are solved within the static limits; then ``rounds`` times the motion is smoothed in time
    (Gaussian, ``smoothing_samples``: where limits switch on, neighbouring samples can land on distant
    solutions) and the tip re-solved, within the limits of the smoothed motion except in the last round:
    there the small tip correction of the smoothed, nearly feasible motion is made without limits, so
    that no limit switching on between two samples makes the motion jump again. With ``settled``, a
    test of the result (e.g. that the arm is commanded the motion as planned), one more limited round and
    a last unlimited one follow while it fails, up to ``max_rounds`` rounds in all. Returns q (T, dof).
    """
    if rounds < 1:
        raise ValueError(f"rounds: must be >= 1, got {rounds!r}")
    if settled is not None and max_rounds < rounds:
        raise ValueError(f"max_rounds: must be >= rounds ({rounds}), got {max_rounds!r}")
    lim = limits_of(None)
    q = solve_trajectory(arm, q_init, tip_m, points=points, iters=iters, repair_tol_m=None, limits=lim).q
    if lim is None:
        return q
    done, limited = 0, rounds - 1
    while True:
        for last in [False] * limited + [True]:
            if smoothing_samples > 0.0:
                q = gaussian_filter1d(q, smoothing_samples, axis=0, mode="nearest")
            lim = None if last else limits_of(q)
            q = solve_trajectory(arm, q, tip_m, iters=4, repair_tol_m=None, limits=lim).q
        done += limited + 1
        if settled is None or done + 2 > max_rounds or settled(q):
            return q
        limited = 1

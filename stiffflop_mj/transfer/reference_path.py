"""The hand's path: a human-like, deliberately sub-optimal minimum-jerk path built from the task geometry.

The hand pulls the demonstrator's end-effector along a minimum-jerk trajectory (Flash & Hogan 1985)
through via-knots, with a little smooth, seeded wobble and tremor on top (:class:`ReferencePath`).

The path is sub-optimal on purpose, as in the paper (section 5.1): it passes *near* each relevant
via-point (offset by 15-35 % of the distance to the nearest other via-point, across the path and never
toward an irrelevant candidate; the route is not otherwise steered, so an irrelevant candidate placed on
the route between via-points would be passed closely), and grazes the proscribed sphere from outside
(closest approach 5-15 % of the radius outside its surface: the demonstrator avoids the sphere, so the
learned mask keeps avoidance at full weight and penalizes the soft arm's trials that enter it, as in the
paper's §5.1). A positive ``PathStyle.graze_depth_fraction`` enters the sphere instead (``stiffflop demo
--graze-depth 0.08 0.20``); a route that crosses the sphere elsewhere is pushed out as far as the knot
allows. The path is built in the soft arm's frame and scale [m]; the recording scales it up to the
demonstrator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.transfer.task import Task

__all__ = [
    "PathStyle",
    "ReferencePath",
    "build_reference_path",
    "evaluate_minimum_jerk",
    "minimum_jerk_coefficients",
]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class PathStyle:
    """How sub-optimal and how noisy the human's path is (fractions are of task lengths, see module doc)."""

    via_offset_fraction: tuple[float, float] = (0.15, 0.35)  # of the distance to the nearest via-point
    graze_depth_fraction: tuple[float, float] = (-0.15, -0.05)  # of the sphere radius; < 0: outside it
    timing_jitter_fraction: float = 0.03  # of the duration, on each via-knot time
    wobble_fraction: float = 0.02  # smooth 0.3-1.5 Hz wobble amplitude, of the via-point spacing
    tremor_fraction: float = 0.002  # 8-12 Hz tremor amplitude, of the via-point spacing

    def __post_init__(self) -> None:
        lo, hi = self.via_offset_fraction
        if not (0 < lo <= hi < 1):
            raise ValueError(f"via_offset_fraction: expected 0 < low <= high < 1, got {(lo, hi)}")
        lo, hi = self.graze_depth_fraction
        if not (-1 < lo <= hi < 1):  # negative depths pass the sphere outside, that fraction of r away
            raise ValueError(f"graze_depth_fraction: expected -1 < low <= high < 1, got {(lo, hi)}")
        for name in ("timing_jitter_fraction", "wobble_fraction", "tremor_fraction"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v < 0.2):
                raise ValueError(f"{name}: expected 0 <= value < 0.2, got {v}")


def minimum_jerk_coefficients(knot_t: ArrayLike, knot_p: ArrayLike) -> Array:
    """Minimum-jerk trajectory through knots, at rest at both ends (Flash & Hogan 1985).

    The jerk integral is minimal for a piecewise quintic whose derivatives up to the 4th are continuous at
    interior knots. knot_t: (m+1,) increasing [s]; knot_p: (m+1, D). Returns coefficients (m, 6, D) of
    p(t) = sum_i c_i (t - t_k)^i on segment k.
    """
    t = np.asarray(knot_t, dtype=float)
    p = np.asarray(knot_p, dtype=float)
    m = t.size - 1
    if m < 1 or p.shape[0] != t.size or np.any(np.diff(t) <= 0):
        raise ValueError(f"knot_t: need >= 2 strictly increasing knot times matching knot_p, got {t}")
    scale = t[-1] - t[0]
    h = np.diff(t) / scale  # work in normalized time for conditioning

    def row(hk: float, d: int) -> Array:
        """Coefficients of the d-th derivative of sum c_i s^i at s = hk."""
        out = np.zeros(6)
        for i in range(d, 6):
            out[i] = math.factorial(i) / math.factorial(i - d) * hk ** (i - d)
        return out

    A = np.zeros((6 * m, 6 * m))
    B = np.zeros((6 * m, p.shape[1]))
    r = 0
    for d in range(3):  # start: position, zero velocity and acceleration
        A[r, 0:6] = row(0.0, d)
        B[r] = p[0] if d == 0 else 0.0
        r += 1
    for k in range(m - 1):
        A[r, 6 * k : 6 * k + 6] = row(h[k], 0)
        B[r] = p[k + 1]
        r += 1
        A[r, 6 * (k + 1) : 6 * (k + 2)] = row(0.0, 0)
        B[r] = p[k + 1]
        r += 1
        for d in range(1, 5):
            A[r, 6 * k : 6 * k + 6] = row(h[k], d)
            A[r, 6 * (k + 1) : 6 * (k + 2)] = -row(0.0, d)
            r += 1
    for d in range(3):  # end
        A[r, 6 * (m - 1) : 6 * m] = row(h[-1], d)
        B[r] = p[-1] if d == 0 else 0.0
        r += 1
    c = np.linalg.solve(A, B).reshape(m, 6, -1)
    return c / (scale ** np.arange(6))[None, :, None]


def evaluate_minimum_jerk(knot_t: ArrayLike, coeffs: Array, t: ArrayLike) -> tuple[Array, Array]:
    """Position and velocity of the piecewise quintic at times t: (M,) -> (M, D), (M, D)."""
    knot_t = np.asarray(knot_t, dtype=float)
    t = np.clip(np.asarray(t, dtype=float), knot_t[0], knot_t[-1])
    k = np.clip(np.searchsorted(knot_t, t, side="right") - 1, 0, coeffs.shape[0] - 1)
    s = (t - knot_t[k])[:, None]
    c = coeffs[k]  # (M, 6, D)
    powers = s ** np.arange(6)[None, :]  # (M, 6)
    dpowers = np.concatenate(
        [np.zeros_like(s), np.arange(1, 6)[None, :] * s ** np.arange(5)[None, :]], axis=1
    )
    return np.einsum("mi,mid->md", powers, c), np.einsum("mi,mid->md", dpowers, c)


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """The hand's path in the soft arm's frame and scale [m]: knots plus smooth noise.

    knot_t: (m+1,) [s]; knot_p: (m+1, 3) [m]; noise_terms: (n_terms, 3, 3), per term the rows
    (amplitude [m], frequency [Hz], phase [rad]) for x, y, z; coeffs: (m, 6, 3) minimum-jerk quintics.
    """

    knot_t: Array
    knot_p: Array
    duration_s: float
    noise_terms: Array
    coeffs: Array

    def __call__(self, t: ArrayLike) -> tuple[Array, Array]:
        """Position and velocity at times t: (M,) -> (M, 3) [m], (M, 3) [m/s]."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        p, v = evaluate_minimum_jerk(self.knot_t, self.coeffs, t)
        n, dn = _noise(self.noise_terms, t, self.duration_s)
        return p + n, v + dn


def _noise(terms: Array, t: Array, duration_s: float) -> tuple[Array, Array]:
    """Sum of sinusoids (amplitude, frequency [Hz], phase) per axis, faded in and out by sin^2."""
    if terms.size == 0:
        return np.zeros((t.size, 3)), np.zeros((t.size, 3))
    amp, freq, phase = terms[:, 0], terms[:, 1], terms[:, 2]  # each (n_terms, 3)
    arg = 2 * np.pi * freq[None] * t[:, None, None] + phase[None]
    s = np.einsum("mkd->md", amp[None] * np.sin(arg))
    ds = np.einsum("mkd->md", amp[None] * 2 * np.pi * freq[None] * np.cos(arg))
    w = np.pi * t / duration_s
    env, denv = np.sin(w) ** 2, 2 * np.sin(w) * np.cos(w) * np.pi / duration_s
    return env[:, None] * s, env[:, None] * ds + denv[:, None] * s


def _unit(v: Array) -> Array:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v * 0.0


def _perpendicular_part(u: Array, axis: Array) -> Array:
    """u with its component along axis removed, normalized (u itself if that leaves nothing)."""
    a = _unit(axis)
    w = _unit(u - a * (u @ a))
    return w if np.linalg.norm(w) > 0 else _unit(u)


def _random_perpendicular(axis: Array, rng: np.random.Generator) -> Array:
    u = rng.normal(size=3)
    a = _unit(axis)
    if np.linalg.norm(a) > 0:
        u = u - a * (u @ a)
    return _unit(u)


def build_reference_path(
    task: Task,
    rest_tip_m: ArrayLike,
    *,
    rng: np.random.Generator,
    style: PathStyle = PathStyle(),
    n_eval: int = 2001,
) -> ReferencePath:
    """The human's sub-optimal path in the soft arm's frame [m] (see module docstring for the recipe).

    Starts and ends at rest at rest_tip_m; passes near via-point j at about (j+1)/(P+1) of the duration;
    grazes the sphere. n_eval: samples used to measure the path's closest approaches while building it.
    """
    start = np.asarray(rest_tip_m, dtype=float)
    if start.shape != (3,) or not np.all(np.isfinite(start)):
        raise ValueError(f"rest_tip_m: expected a finite (3,) position, got {rest_tip_m!r}")
    T = task.duration_s
    via = task.via_points_m
    P = via.shape[0]

    # Via-point spacing: distance to the nearest other via-point (to the start if there is only one).
    pts = np.vstack([via, start[None]]) if P == 1 else via
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.diag(np.full(len(pts), np.inf))
    spacing = dist.min(axis=1)[:P]
    if np.any(spacing < 1e-6):
        raise ValueError("task: two via-points (or the only via-point and the start) coincide")

    # Knot times near (j+1)/(P+1) T.
    jitter = style.timing_jitter_fraction * T
    knot_t = np.concatenate([[0.0], T * np.arange(1, P + 1) / (P + 1) + rng.uniform(-jitter, jitter, P), [T]])
    knot_p = _via_knots(task, start, spacing, knot_t, rng=rng, style=style)
    noise_terms = _noise_terms(float(np.min(spacing)), rng=rng, style=style)
    return _graze(task, knot_t, knot_p, noise_terms, rng=rng, style=style, n_eval=n_eval)


def _via_knots(
    task: Task, start: Array, spacing: Array, knot_t: Array, *, rng: np.random.Generator, style: PathStyle
) -> Array:
    """Knots start, via-knots..., start: (P + 2, 3) [m]. Each via-knot is offset from its via-point by
    ``style.via_offset_fraction`` of its spacing (P,), roughly across the route, not into the sphere, not
    toward the irrelevant candidates, and across the path's own velocity there."""
    via = task.via_points_m
    P = via.shape[0]
    c, r = task.sphere_center_m, task.sphere_radius_m
    route = np.vstack([start, via, start])
    knots = [start]
    lo, hi = style.via_offset_fraction
    for j in range(P):
        mag = rng.uniform(lo, hi) * spacing[j]
        tangent = route[j + 2] - route[j]
        best, best_score = None, -np.inf
        for _ in range(32):
            w = via[j] + mag * _random_perpendicular(tangent, rng)
            clear = np.linalg.norm(w - c) - r - 0.5 * mag  # keep the knot itself outside the sphere
            away = min(
                (np.linalg.norm(w - q) - np.linalg.norm(via[j] - q) for q in task.irrelevant_m), default=0.0
            )
            score = min(clear, 0.0) + min(away, 0.0)
            if score > best_score:
                best, best_score = w, score
            if score >= 0:
                break
        knots.append(best)
    knots.append(start)
    knot_p = np.asarray(knots)
    # The hand passes each via-knot moving across its offset, so the offset is the closest approach:
    # re-project the offsets perpendicular to the path's actual velocity there (a fixed point, few sweeps).
    offsets = knot_p[1:-1] - via
    mags = np.linalg.norm(offsets, axis=1)
    for _ in range(4):
        _, vel = evaluate_minimum_jerk(knot_t, minimum_jerk_coefficients(knot_t, knot_p), knot_t[1:-1])
        for j in range(P):
            knot_p[j + 1] = via[j] + mags[j] * _perpendicular_part(offsets[j], vel[j])
    return knot_p


def _noise_terms(scale_m: float, *, rng: np.random.Generator, style: PathStyle) -> Array:
    """Smooth wobble (0.3-1.5 Hz) and tremor (8-12 Hz), amplitudes scaled by the via-point spacing
    ``scale_m``: (n_terms, 3, 3) rows (amplitude [m], frequency [Hz], phase [rad]) for x, y, z."""
    terms = []
    for amp_frac, (f_lo, f_hi), n_terms in (
        (style.wobble_fraction, (0.3, 1.5), 3),
        (style.tremor_fraction, (8.0, 12.0), 2),
    ):
        for _ in range(n_terms):
            amplitude = np.full(3, amp_frac * scale_m / math.sqrt(n_terms))
            frequency = rng.uniform(f_lo, f_hi, 3)
            phase = rng.uniform(0, 2 * np.pi, 3)
            terms.append(np.stack([amplitude, frequency, phase]))
    return np.asarray(terms) if terms else np.zeros((0, 3, 3))


def _graze(
    task: Task,
    knot_t: Array,
    knot_p: Array,
    noise_terms: Array,
    *,
    rng: np.random.Generator,
    style: PathStyle,
    n_eval: int,
) -> ReferencePath:
    """The path with one more knot where it comes closest to the sphere (away from the other knots), on the
    ray from the centre, at the radius (found by bisection) that puts the path's closest approach at the
    depth drawn from ``style.graze_depth_fraction``."""
    T = task.duration_s
    P = task.via_points_m.shape[0]
    c, r = task.sphere_center_m, task.sphere_radius_m

    def path(kt: Array, kp: Array) -> ReferencePath:
        return ReferencePath(kt, kp, T, noise_terms, minimum_jerk_coefficients(kt, kp))

    t_eval = np.linspace(0.0, T, n_eval)
    nominal = path(knot_t, knot_p)
    d_nom = np.linalg.norm(nominal(t_eval)[0] - c, axis=1)
    gap = np.min(np.abs(t_eval[:, None] - knot_t[None]), axis=1)
    allowed = gap >= 0.3 * T / (P + 1)
    i_g = int(np.argmin(np.where(allowed, d_nom, np.inf)))
    t_g = t_eval[i_g]
    ray = _unit(nominal(t_g)[0][0] - c)
    if np.linalg.norm(ray) == 0:
        ray = _random_perpendicular(knot_p[-1] - knot_p[0], rng)
    target = r * (1.0 - rng.uniform(*style.graze_depth_fraction))
    order = np.argsort(np.append(knot_t, t_g))
    kt = np.append(knot_t, t_g)[order]

    def closest(rho: float) -> tuple[float, ReferencePath]:
        kp = np.vstack([knot_p, c + rho * ray])[order]
        ref = path(kt, kp)
        return float(np.min(np.linalg.norm(ref(t_eval)[0] - c, axis=1))), ref

    lo_rho, hi_rho = 0.0, max(d_nom[i_g], r) * 1.5
    d_hi, ref_hi = closest(hi_rho)
    if d_hi <= target:  # the route crosses the sphere elsewhere: keep the knot that pushes out most
        return ref_hi
    for _ in range(40):
        mid = 0.5 * (lo_rho + hi_rho)
        d_mid, ref_mid = closest(mid)
        if d_mid < target:
            lo_rho = mid
        else:
            hi_rho, ref_hi = mid, ref_mid
        if hi_rho - lo_rho < 1e-6 * r:
            break
    return ref_hi

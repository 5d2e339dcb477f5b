"""The demonstrator: a gravity-compensated 7-DOF WAM-like rigid arm moved by a simulated human hand.

The paper recorded a kinesthetic demonstration on a Barrett WAM; this module stands in for it. A human
hand is modelled as a Cartesian impedance at the end-effector (a spring-damper force and a weak rotational
spring that holds the tool's orientation, both mapped through the Jacobian transpose, plus a weak posture
term in the nullspace; the joints have their own viscous damping). The hand pulls the end-effector along a
human-like path: a minimum-jerk trajectory (Flash & Hogan) through via-knots, with a little smooth,
seeded wobble and tremor on top.

The path is deliberately sub-optimal, as in the paper (section 5.1): it passes *near* each relevant
via-point (offset by 15-35% of the distance to the nearest other via-point, across the path and never
toward an irrelevant candidate; the route is not otherwise steered, so an irrelevant candidate placed on
the route between via-points would be passed closely), and grazes the proscribed sphere from outside
(closest approach 5-15% of the radius outside its surface: the demonstrator avoids the sphere, so the
learned mask keeps avoidance at full weight and penalizes the soft arm's trials that enter it, as in the
paper's §5.1; a positive ``PathStyle.graze_depth_fraction`` enters it instead, ``stiffflop demo
--graze-depth 0.08 0.20``; a route that crosses the sphere elsewhere is pushed out as far as the knot
allows). All of it is built from the task geometry in the soft arm's frame, then scaled up to the
demonstrator by the ratio of the two arms' lengths. The recording is in the demonstrator's frame
relative to its task origin (the point the soft arm's base maps to), axes parallel to the soft arm's
base frame, so a reader recovers soft-arm coordinates by multiplying by soft_arm_length /
demonstrator_length.

At that scale the path spans most of a metre, a large part of the WAM's workspace, so where the task sits
in front of the robot matters: a geometric pre-selection (wrist distance from the shoulder, clear of the
yaw axis and of the shoulder-pitch limit) proposes a few origins, a kinematic rehearsal of the path from
each keeps the one that stays farthest from singularities and joint limits. With it the end-effector
tracks the hand's path to ~1-5 mm (demonstrator scale) on tasks of the tip experiment's size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.task import Task

__all__ = [
    "DemonstratorArm",
    "DemonstratorDidNotReach",
    "DemonstratorDiverged",
    "DemonstratorResult",
    "HandImpedance",
    "PathStyle",
    "ReferencePath",
    "build_demonstrator_spec",
    "build_reference_path",
    "closest_approaches",
    "evaluate_minimum_jerk",
    "minimum_jerk_coefficients",
    "placement_candidates",
    "record_demonstration",
    "rehearse",
    "sphere_incursion",
    "summarize",
]

Array = NDArray[np.float64]

JOINT_NAMES = tuple(f"j{i}" for i in range(1, 8))
EE_SITE = "ee"


class DemonstratorDiverged(ValueError):
    """The demonstrator's simulation produced non-finite states."""

    def __init__(self, time_s: float) -> None:
        super().__init__(f"demonstrator simulation diverged at t = {time_s:.3f} s")
        self.time_s = time_s


class DemonstratorDidNotReach(ValueError):
    """The demonstrator's IK could not place the end-effector at the start of the path."""

    def __init__(self, residual_m: float) -> None:
        super().__init__(f"demonstrator cannot reach the start of the path (residual {residual_m:.3g} m)")
        self.residual_m = residual_m


# ------------------------------------------------------------------------------------------ the arm


@dataclass(frozen=True)
class DemonstratorArm:
    """WAM-like 7-DOF arm (joint axes z y z y z y z, pointing up at q = 0). Lengths [m], masses [kg].

    Link lengths follow the Barrett WAM (shoulder 0.346 m above the base, upper arm 0.55, elbow offset
    0.045, forearm 0.30, wrist 0.06) plus a 0.09 m handle-and-tool, so the arm length from the shoulder
    to the tool tip is 1.0 m.
    """

    shoulder_height_m: float = 0.346
    upper_arm_m: float = 0.55
    elbow_offset_m: float = 0.045
    forearm_m: float = 0.30
    wrist_m: float = 0.06
    tool_m: float = 0.09
    link_masses_kg: tuple[float, ...] = (10.8, 3.9, 1.8, 2.4, 0.12, 0.42, 0.37)
    joint_damping_nms_per_rad: tuple[float, ...] = (0.6, 0.6, 0.3, 0.3, 0.05, 0.05, 0.02)
    armature_kgm2: tuple[float, ...] = (0.1, 0.1, 0.05, 0.05, 0.01, 0.01, 0.005)
    timestep_s: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("shoulder_height_m", "upper_arm_m", "forearm_m", "wrist_m", "tool_m", "timestep_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be > 0, got {v}")
        if not (math.isfinite(self.elbow_offset_m) and self.elbow_offset_m >= 0):
            raise ValueError(f"elbow_offset_m: must be >= 0, got {self.elbow_offset_m}")
        for name in ("link_masses_kg", "joint_damping_nms_per_rad", "armature_kgm2"):
            v = getattr(self, name)
            if len(v) != 7 or not all(math.isfinite(x) and x >= 0 for x in v):
                raise ValueError(f"{name}: expected 7 non-negative values, got {v}")
        if min(self.link_masses_kg) <= 0:
            raise ValueError(f"link_masses_kg: must be > 0, got {self.link_masses_kg}")

    @property
    def length_m(self) -> float:
        """Arm length from the shoulder to the tool tip (straight, q = 0) [m]."""
        return round(self.upper_arm_m + self.forearm_m + self.wrist_m + self.tool_m, 12)

    @property
    def shoulder_m(self) -> Array:
        return np.array([0.0, 0.0, self.shoulder_height_m])


# WAM joint limits [rad] (Barrett documentation, rounded inwards).
_JOINT_RANGES = ((-2.6, 2.6), (-2.0, 2.0), (-2.8, 2.8), (-0.9, 3.1), (-4.7, 1.3), (-1.6, 1.6), (-3.0, 3.0))
# Preferred posture (elbow bent, upper arm tilted forward, off the shoulder singularity): IK seed and
# nullspace target when the start posture is chosen.
_NOMINAL_Q = np.array([0.0, 0.8, 0.0, 1.6, 0.0, 0.4, 0.0])


def build_demonstrator_spec(arm: DemonstratorArm = DemonstratorArm()) -> mujoco.MjSpec:
    """MjSpec of the demonstrator: fixed base, 7 hinges, gravity compensation on every body, no contacts."""
    spec = mujoco.MjSpec()
    spec.modelname = "wam_like_demonstrator"
    spec.option.timestep = arm.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # joint ranges below are in radians
    world = spec.worldbody
    world.add_light(pos=[0, 0, 3], dir=[0, 0, -1])
    world.add_camera(name="overview", pos=[2.2, -2.2, 1.6], xyaxes=[0.707, 0.707, 0, -0.3, 0.3, 0.9])

    def geom(
        body: mujoco.MjsBody, fromto: list[float], radius: float, mass: float, rgba: list[float]
    ) -> None:
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            fromto=fromto,
            size=[radius, 0, 0],
            mass=mass,
            rgba=rgba,
            contype=0,
            conaffinity=0,
        )

    grey, light, dark = [0.55, 0.55, 0.6, 1], [0.85, 0.85, 0.88, 1], [0.2, 0.2, 0.25, 1]
    base = world.add_body(name="base")
    base.add_geom(
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        pos=[0, 0, arm.shoulder_height_m / 2 - 0.05],
        size=[0.09, arm.shoulder_height_m / 2 - 0.05, 0],
        rgba=dark,
        contype=0,
        conaffinity=0,
    )
    axes = ([0, 0, 1], [0, 1, 0]) * 4
    positions = (
        [0, 0, arm.shoulder_height_m],  # j1 shoulder yaw
        [0, 0, 0],  # j2 shoulder pitch
        [0, 0, 0],  # j3 upper-arm twist
        [arm.elbow_offset_m, 0, arm.upper_arm_m],  # j4 elbow
        [-arm.elbow_offset_m, 0, arm.forearm_m],  # j5 wrist yaw
        [0, 0, 0],  # j6 wrist pitch
        [0, 0, 0],  # j7 wrist roll
    )
    shapes = (
        ([0, 0, -0.04, 0, 0, 0.04], 0.08, grey),
        ([0, -0.05, 0, 0, 0.05, 0], 0.07, grey),
        ([0, 0, 0.0, 0, 0, arm.upper_arm_m - 0.02], 0.045, light),
        ([0, 0, 0, -arm.elbow_offset_m, 0, arm.forearm_m - 0.02], 0.035, light),
        ([0, 0, -0.02, 0, 0, 0.02], 0.03, grey),
        ([0, -0.03, 0, 0, 0.03, 0], 0.028, grey),
        ([0, 0, 0, 0, 0, arm.wrist_m + arm.tool_m], 0.012, dark),
    )
    parent = world
    for i in range(7):
        body = parent.add_body(name=f"link{i + 1}", pos=positions[i], gravcomp=1.0)
        body.add_joint(
            name=JOINT_NAMES[i],
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=axes[i],
            range=_JOINT_RANGES[i],
            damping=arm.joint_damping_nms_per_rad[i],
            armature=arm.armature_kgm2[i],
        )
        fromto, radius, rgba = shapes[i]
        geom(body, fromto, radius, arm.link_masses_kg[i], rgba)
        parent = body
    parent.add_site(name=EE_SITE, pos=[0, 0, arm.wrist_m + arm.tool_m], size=[0.01, 0, 0])
    return spec


# ------------------------------------------------------------------------------------------ the hand


@dataclass(frozen=True)
class HandImpedance:
    """The simulated hand: Cartesian spring-damper at the end-effector and weak posture term.

    The translational stiffness is that of a firm grip (a few kN/m); the rotational spring only keeps
    the tool roughly at its initial orientation, as a hand holding a handle loosely does. A person moving
    a passive arm anticipates its inertia: ``anticipation`` scales a feedforward force Lambda(q) a_ref
    (Lambda = (J M^-1 J^T)^-1, the end-effector's apparent mass) added to the spring-damper force.
    """

    stiffness_n_per_m: float = 6000.0
    damping_ns_per_m: float = 250.0
    rot_stiffness_nm_per_rad: float = 3.0
    rot_damping_nms_per_rad: float = 0.4
    posture_stiffness_nm_per_rad: float = 2.0
    posture_damping_nms_per_rad: float = 0.3
    anticipation: float = 1.0  # share of the arm's inertial force the hand supplies ahead (internal model)

    def __post_init__(self) -> None:
        for name, v in vars(self).items():
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")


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


# ------------------------------------------------------------------------------------------ the path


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
    c, r = task.sphere_center_m, task.sphere_radius_m

    # Via-point spacing: distance to the nearest other via-point (to the start if there is only one).
    pts = np.vstack([via, start[None]]) if P == 1 else via
    dist = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.diag(np.full(len(pts), np.inf))
    spacing = dist.min(axis=1)[:P]
    if np.any(spacing < 1e-6):
        raise ValueError("task: two via-points (or the only via-point and the start) coincide")

    # Knot times near (j+1)/(P+1) T.
    jitter = style.timing_jitter_fraction * T
    knot_t = np.concatenate([[0.0], T * np.arange(1, P + 1) / (P + 1) + rng.uniform(-jitter, jitter, P), [T]])

    # Via-knots: offset from each via-point, roughly across the route, not into the sphere, not toward the
    # irrelevant candidates.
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

    # Smooth wobble (0.3-1.5 Hz) and tremor (8-12 Hz), amplitudes scaled by the via-point spacing.
    scale = float(np.min(spacing))
    terms = []
    for amp_frac, (f_lo, f_hi), n_terms in (
        (style.wobble_fraction, (0.3, 1.5), 3),
        (style.tremor_fraction, (8.0, 12.0), 2),
    ):
        for _ in range(n_terms):
            terms.append(
                np.stack(
                    [
                        np.full(3, amp_frac * scale / math.sqrt(n_terms)),
                        rng.uniform(f_lo, f_hi, 3),
                        rng.uniform(0, 2 * np.pi, 3),
                    ]
                )
            )
    noise_terms = np.asarray(terms) if terms else np.zeros((0, 3, 3))

    def path(kt: Array, kp: Array) -> ReferencePath:
        return ReferencePath(kt, kp, T, noise_terms, minimum_jerk_coefficients(kt, kp))

    # Graze: add a knot where the path comes closest to the sphere (away from the other knots), on the ray
    # from the centre, at the radius that puts the path's closest approach at the chosen depth.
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


# ------------------------------------------------------------------------------------------ recording


@dataclass(frozen=True, eq=False)
class DemonstratorResult:
    """A recorded demonstration and how it was made.

    demonstration: samples at the task's times, demonstrator frame relative to the task origin [m];
    reference_m: (N, 3) the hand's path at the same times and scale; scale: demonstrator / soft-arm length;
    task_origin_m: (3,) where the soft arm's base maps to, in the demonstrator's base frame;
    tracking_error_max_m / tracking_error_rms_m: end-effector vs hand path over every simulation step;
    q: (N, 7) joint angles [rad] at the sample times; path: the hand's path (soft-arm frame and scale).
    """

    demonstration: Demonstration
    reference_m: Array
    scale: float
    task_origin_m: Array
    tracking_error_max_m: float
    tracking_error_rms_m: float
    q: Array
    path: ReferencePath


def _ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    site: int,
    target: Array,
    q0: Array,
    *,
    posture_iters: int = 200,
    iters: int = 2000,
    tol_m: float = 1e-7,
) -> tuple[Array, float]:
    """Damped least-squares position IK -> (q, residual [m]).

    The first ``posture_iters`` steps also pull toward q0 in the nullspace (so the redundant joints settle
    near the preferred posture, away from the shoulder singularity); the rest refine the position only.
    """
    q = q0.copy()
    jacp = np.zeros((3, model.nv))
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    err = np.inf
    for it in range(iters):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        e = target - data.site_xpos[site]
        err = float(np.linalg.norm(e))
        if err < tol_m and it >= posture_iters:
            break
        mujoco.mj_jacSite(model, data, jacp, None, site)
        JJt = jacp @ jacp.T + 1e-4 * np.eye(3)
        dq = jacp.T @ np.linalg.solve(JJt, e)
        if it < posture_iters:
            null = np.eye(model.nv) - jacp.T @ np.linalg.solve(JJt, jacp)
            dq += null @ (0.1 * (q0 - q))
        q = np.clip(q + dq, lo + 1e-3, hi - 1e-3)
    return q, err


def placement_candidates(
    path_m: Array, arm: DemonstratorArm, *, tool_dir_m: Array, band: float = 0.7, count: int = 12
) -> Array:
    """Candidate task origins in the demonstrator's base frame, best first by a geometric cost: (C, 3) [m].

    path_m: (M, 3) the hand's path at demonstrator scale, relative to the origin. The wrist centre
    (end-effector minus tool_dir_m, the wrist-to-tool-tip vector of the nominal posture) should stay inside
    the reach R of upper arm + forearm without stretching out (singular), away from the shoulder (where
    the elbow folds onto its limit), at least 0.35 R from the shoulder-yaw axis (singular) and no lower
    than ~27 degrees below the shoulder (the shoulder-pitch limit). The cost is the worst deviation of
    the wrist distance from ``band`` R plus penalties; candidates come from a grid in front of the robot,
    at least 5 cm apart.
    """
    reach = arm.upper_arm_m + arm.forearm_m
    wrist = path_m - tool_dir_m
    wrist = wrist[:: max(1, len(wrist) // 400)]
    centre = 0.5 * (wrist.min(axis=0) + wrist.max(axis=0))
    xs = np.linspace(0.2, 1.0, 17) * reach
    ys = np.linspace(-0.4, 0.4, 5) * reach
    zs = np.linspace(-0.7, 0.5, 25) * reach
    cand = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)  # bbox-centre spots
    costs = []
    for chunk in np.array_split(cand, max(1, len(cand) // 512)):
        rel = wrist[None] - centre[None, None] + chunk[:, None]  # (C, M, 3) relative to the shoulder
        d = np.linalg.norm(rel, axis=-1)
        horizontal = np.linalg.norm(rel[..., :2], axis=-1).min(axis=1)  # from the shoulder-yaw axis
        low = (rel[..., 2] / d).min(axis=1)  # sine of the lowest elevation seen from the shoulder
        costs.append(
            np.abs(d / reach - band).max(axis=1)
            + 10.0 * np.maximum(0.0, 0.35 - horizontal / reach)
            + 10.0 * np.maximum(0.0, -0.45 - low)
        )
    order = np.argsort(np.concatenate(costs), kind="stable")
    chosen = [cand[order[0]]]
    for k in order[1:]:
        if len(chosen) == count:
            break
        if np.min(np.linalg.norm(np.asarray(chosen) - cand[k], axis=1)) >= 0.05:
            chosen.append(cand[k])
    return arm.shoulder_m + np.asarray(chosen) - centre


def rehearse(
    model: mujoco.MjModel, data: mujoco.MjData, site: int, x_path: Array, q_start: Array, *, sweeps: int = 2
) -> tuple[float, float, float]:
    """Follow x_path (M, 3) [m] kinematically from q_start as the hand would (position first, orientation
    held loosely, posture pulled toward q_start) -> (min smallest singular value of the end-effector
    Jacobian [m/rad] (rotation rows x 0.15 m), min distance to a joint limit [rad], max position residual
    [m])."""
    nv = model.nv
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
    quat, quat_des, e_rot = np.zeros(4), np.zeros(4), np.zeros(3)
    q = q_start.copy()
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mju_mat2Quat(quat_des, data.site_xmat[site])
    sigma, margin, residual = np.inf, np.inf, 0.0
    for x in x_path:
        for _ in range(sweeps):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacSite(model, data, jacp, jacr, site)
            mujoco.mju_mat2Quat(quat, data.site_xmat[site])
            mujoco.mju_subQuat(e_rot, quat_des, quat)
            e_rot_w = data.site_xmat[site].reshape(3, 3) @ e_rot
            J = np.vstack([jacp, 0.05 * jacr])  # the orientation counts for little
            e = np.concatenate([x - data.site_xpos[site], 0.05 * e_rot_w])
            JJt = J @ J.T + 1e-4 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, e)
            dq += (np.eye(nv) - J.T @ np.linalg.solve(JJt, J)) @ (0.05 * (q_start - q))
            q = np.clip(q + dq, lo, hi)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        # Rotations weighted by a hand's length, so that the shoulder and wrist singularities (two joint
        # axes aligned) show as well as the stretched-out arm.
        sigma = min(sigma, float(np.linalg.svd(np.vstack([jacp, 0.15 * jacr]), compute_uv=False)[-1]))
        margin = min(margin, float(np.min(np.minimum(q - lo, hi - q))))
        residual = max(residual, float(np.linalg.norm(x - data.site_xpos[site])))
    return sigma, margin, residual


def record_demonstration(
    task: Task,
    *,
    seed: int | None = None,
    rng: np.random.Generator | None = None,
    rest_tip_m: ArrayLike = (0.0, 0.0, 0.15),
    soft_arm_length_m: float | None = None,
    arm: DemonstratorArm = DemonstratorArm(),
    hand: HandImpedance = HandImpedance(),
    style: PathStyle = PathStyle(),
    task_reference: str = "",
) -> DemonstratorResult:
    """Simulate the hand moving the demonstrator along its path; sample at ``task.times_s``.

    rest_tip_m: the soft arm's straight rest tip in its base frame [m] (start and end of the path);
    soft_arm_length_m: its length (default |rest_tip_m|); the path is scaled by length_m / soft_arm_length_m.
    Give either seed or rng (seed 0 if neither). task_reference is written into the metadata.
    """
    if rng is None:
        rng = np.random.default_rng(0 if seed is None else seed)
    elif seed is not None:
        raise ValueError("seed/rng: give one of them, not both")
    rest = np.asarray(rest_tip_m, dtype=float)
    if rest.shape != (3,) or not np.all(np.isfinite(rest)):
        raise ValueError(f"rest_tip_m: expected a finite (3,) position, got {rest_tip_m!r}")
    L_soft = float(np.linalg.norm(rest)) if soft_arm_length_m is None else float(soft_arm_length_m)
    if not (math.isfinite(L_soft) and L_soft > 0):
        raise ValueError(f"soft_arm_length_m: must be a positive length, got {soft_arm_length_m}")
    scale = arm.length_m / L_soft

    ref = build_reference_path(task, rest, rng=rng, style=style)

    model = build_demonstrator_spec(arm).compile()
    data = mujoco.MjData(model)
    site = model.site(EE_SITE).id
    nv = model.nv

    n_sim = int(math.ceil(task.duration_s / arm.timestep_s - 1e-9))
    t_sim = np.arange(n_sim + 1) * arm.timestep_s
    p_ref, v_ref = ref(t_sim)
    data.qpos[:] = _NOMINAL_Q
    mujoco.mj_forward(model, data)
    tool_dir = data.site_xmat[site].reshape(3, 3)[:, 2].copy()
    # Place the task where the arm stays most dexterous: rehearse the path kinematically from each of a
    # few geometrically good origins, keep the one whose worst Jacobian conditioning is best.
    candidates = placement_candidates(scale * p_ref, arm, tool_dir_m=(arm.wrist_m + arm.tool_m) * tool_dir)
    stride = max(1, int(round(0.05 / arm.timestep_s)))
    best_score, origin, q_start = -np.inf, candidates[0], _NOMINAL_Q
    for cand in candidates:
        q0, res0 = _ik(model, data, site, cand + scale * p_ref[0], _NOMINAL_Q)
        if res0 > 1e-4:
            continue
        sigma, margin, residual = rehearse(model, data, site, cand + scale * p_ref[::stride], q0)
        score = sigma - 10.0 * max(0.0, 0.05 - margin) - 10.0 * max(0.0, residual - 1e-3)
        if score > best_score:
            best_score, origin, q_start = score, cand, q0
    x_ref = origin + scale * p_ref
    xd_ref = scale * v_ref
    xdd_ref = np.gradient(xd_ref, arm.timestep_s, axis=0)

    q_start, residual = _ik(model, data, site, x_ref[0], q_start, posture_iters=0)
    if residual > 1e-4:
        raise DemonstratorDidNotReach(residual)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = q_start
    mujoco.mj_forward(model, data)
    quat_des = np.zeros(4)
    mujoco.mju_mat2Quat(quat_des, data.site_xmat[site])

    Kp, Dp = hand.stiffness_n_per_m, hand.damping_ns_per_m
    Kr, Dr = hand.rot_stiffness_nm_per_rad, hand.rot_damping_nms_per_rad
    Kn, Dn = hand.posture_stiffness_nm_per_rad, hand.posture_damping_nms_per_rad
    jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
    quat, e_local = np.zeros(4), np.zeros(3)
    eye = np.eye(nv)
    minv_jt = np.zeros((3, nv))
    bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
    xs = np.empty((n_sim + 1, 3))
    quats = np.empty((n_sim + 1, 4))
    qs = np.empty((n_sim + 1, nv))
    for k in range(n_sim + 1):
        mujoco.mj_step1(model, data)
        x = data.site_xpos[site]
        R = data.site_xmat[site].reshape(3, 3)
        mujoco.mju_mat2Quat(quat, data.site_xmat[site])
        xs[k], quats[k], qs[k] = x, quat, data.qpos
        if k == n_sim:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        qd = data.qvel
        force = Kp * (x_ref[k] - x) + Dp * (xd_ref[k] - jacp @ qd)
        if hand.anticipation > 0:
            mujoco.mj_solveM(model, data, minv_jt, jacp)  # rows: (M^-1 Jp^T)^T
            apparent_mass = np.linalg.inv(jacp @ minv_jt.T + 1e-3 * np.eye(3))
            force += hand.anticipation * (apparent_mass @ xdd_ref[k])
        mujoco.mju_subQuat(e_local, quat_des, quat)
        torque = Kr * (R @ e_local) - Dr * (jacr @ qd)
        J = np.vstack([jacp, jacr])
        null = eye - J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), J)
        tau = jacp.T @ force + jacr.T @ torque + null @ (Kn * (q_start - data.qpos) - Dn * qd)
        data.qfrc_applied[:] = tau
        mujoco.mj_step2(model, data)
        # MuJoCo resets the state on a bad acceleration and counts a warning instead of returning NaN
        if data.warning[bad_qacc].number or not np.all(np.isfinite(data.qpos)):
            raise DemonstratorDiverged(float(t_sim[k + 1]))

    err = np.linalg.norm(xs - x_ref, axis=1)
    t_s = task.times_s
    pos = np.stack([np.interp(t_s, t_sim, xs[:, d] - origin[d]) for d in range(3)], axis=-1)
    qout = np.stack([np.interp(t_s, t_sim, qs[:, d]) for d in range(nv)], axis=-1)
    quats[np.einsum("nd,d->n", quats, quats[0]) < 0] *= -1  # one hemisphere before interpolating
    qq = np.stack([np.interp(t_s, t_sim, quats[:, d]) for d in range(4)], axis=-1)
    qq /= np.linalg.norm(qq, axis=1, keepdims=True)
    meta = {
        "generator": "stiffflop demo: WAM-like 7-DOF arm, impedance-driven hand, minimum-jerk path",
        "soft_arm_length_m": f"{L_soft:.12g}",
        "soft_arm_rest_tip_m": " ".join(f"{v:.12g}" for v in rest),
        "task": task_reference or "(in memory)",
        "seed": "rng" if seed is None else str(seed),
        "frame": "demonstrator base axes, relative to the task origin; soft-arm coordinates = xyz * "
        "soft_arm_length_m / demonstrator_arm_length_m",
        "task_origin_in_demonstrator_base_m": " ".join(f"{v:.6f}" for v in origin),
    }
    demo = Demonstration(
        t=t_s, positions=pos, quaternions=qq, demonstrator_arm_length_m=arm.length_m, metadata=meta
    )
    return DemonstratorResult(
        demonstration=demo,
        reference_m=scale * ref(t_s)[0],
        scale=scale,
        task_origin_m=origin,
        tracking_error_max_m=float(err.max()),
        tracking_error_rms_m=float(np.sqrt(np.mean(err**2))),
        q=qout,
        path=ref,
    )


# ------------------------------------------------------------------------------------------ summary


def closest_approaches(positions_m: Array, points_m: Array) -> Array:
    """Closest distance of a path (N, 3) to each point (P, 3) -> (P,) [m]."""
    points_m = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if points_m.shape[0] == 0:
        return np.zeros(0)
    return np.linalg.norm(positions_m[:, None] - points_m[None], axis=-1).min(axis=0)


def sphere_incursion(
    t_s: Array, positions_m: Array, center_m: Array, radius_m: float
) -> tuple[int, float, float]:
    """Samples inside the sphere, time inside [s] (samples x mean step) and deepest penetration [m]."""
    d = np.linalg.norm(positions_m - center_m, axis=1)
    inside = d < radius_m
    dt = float(np.mean(np.diff(t_s))) if t_s.size > 1 else 0.0
    return int(inside.sum()), float(inside.sum() * dt), float(max(0.0, radius_m - d.min()))


def summarize(result: DemonstratorResult, task: Task) -> str:
    """One line: closest approaches (soft-arm scale), time inside the sphere, tracking error."""
    demo = result.demonstration
    y = demo.positions / result.scale
    via = closest_approaches(y, task.via_points_m) * 1e3
    irr = closest_approaches(y, task.irrelevant_m) * 1e3
    n_in, t_in, depth = sphere_incursion(demo.t, y, task.sphere_center_m, task.sphere_radius_m)
    via_s = ", ".join(f"{d:.1f}" for d in via)
    irr_s = ", ".join(f"{d:.1f}" for d in irr) or "none"
    return (
        f"{demo.n_samples} samples over {demo.duration_s:.2f} s; closest approach (soft-arm scale) "
        f"via-points [{via_s}] mm, irrelevant [{irr_s}] mm; inside the sphere {t_in:.2f} s "
        f"({n_in} samples, {depth * 1e3:.1f} mm deep); tracking error max "
        f"{result.tracking_error_max_m * 1e3:.1f} mm at demonstrator scale"
    )

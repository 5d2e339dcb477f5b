"""Identification of a one-segment module from recordings (``stiffflop calibrate``).

Unknowns (vector ``x``, :data:`PARAMETERS`): bending and axial stiffness, the three chambers' effective areas
and moment arms, the quadratic coefficient of the pressure-to-force map, the angles of chambers 2 and 3
(chamber 1 fixes the frame), the deformable mass and the fixture mass, the Kelvin-Voigt relaxation time, the
direction of gravity in the base frame (two angles), the tracked tip point in the fixture frame (3), the share
of the chambers' load that builds up slowly and its time constant (creep: after every pressure step the
residual of a module without it decays over seconds, in both recordings), the dry friction of the bending
hinges and of the slides (from none: in mN m and N, so that the finite-difference step at 0 moves the tip by
micrometres; optional, ``with_friction``: fitted on Load1 it leaves the tip error where it was,
``docs/calibration.md``) and, optionally, the pressure lag;
``identify(fixed=...)`` holds named ones at the start's values. Per recording, the tracker registration (a
rigid transform, 6 parameters) is solved in closed form (Kabsch) for every candidate ``x``, so the residual is
the registered tip error of every sample; ``scipy.optimize.least_squares`` minimizes it. The measured tip
force and moment (tracker frame) act as a follower load in the fixture's frame (turned by the recorded tip
orientation and the current registration, :func:`follower_loads`), the registration updated in an outer loop.
Standard errors come from the Jacobian at the optimum, ``s^2 (J^T J)^-1``; they treat samples as independent
and so are lower bounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from stiffflop_mj.calibration.module_model import ModuleModel
from stiffflop_mj.calibration.recordings import Recording
from stiffflop_mj.calibration.registration import Registration, fit_registration
from stiffflop_mj.physics.module import ModuleParams

__all__ = ["FRICTION", "PARAMETERS", "Fit", "best_start", "follower_loads", "identify", "loads_in_model",
           "module_from_geometry", "module_from_vector", "registered", "simulate_tips"]

Array = NDArray[np.float64]

# name, how x maps to the value ("log": exp(x); "lin": x), typical scale of x (finite-difference step)
PARAMETERS: tuple[tuple[str, str], ...] = (
    ("bend_stiffness_nm_per_rad", "log"), ("axial_stiffness_n_per_m", "log"), ("chamber_area_1_m2", "log"),
    ("chamber_area_2_m2", "log"), ("chamber_area_3_m2", "log"), ("pressure_quadratic_per_bar", "lin"),
    ("chamber_angle_2_rad", "lin"), ("chamber_angle_3_rad", "lin"), ("mass_kg", "log"),
    ("fixture_mass_kg", "log"), ("relaxation_time_s", "log"), ("gravity_polar_rad", "lin"),
    ("gravity_azimuth_rad", "lin"), ("tip_point_x_m", "lin"), ("tip_point_y_m", "lin"),
    ("tip_point_z_m", "lin"), ("chamber_radius_1_m", "log"), ("chamber_radius_2_m", "log"),
    ("chamber_radius_3_m", "log"), ("pressure_timeconst_s", "log"), ("creep_fraction", "lin"),
    ("creep_time_s", "log"), ("bend_friction_mnm", "lin"), ("axial_friction_n", "lin"),
)
# bounds of each value (physical ranges: the tracked point within 40 mm of the fixture; chambers 2 and 3 at
# least 0.3 rad from chamber 1, either way round)
BOUNDS: tuple[tuple[float, float], ...] = (
    (0.005, 1.0), (5.0, 5000.0), (2e-6, 3e-4), (2e-6, 3e-4), (2e-6, 3e-4), (-0.5, 2.0),
    (0.3, 2.0 * math.pi - 0.3), (0.3, 2.0 * math.pi - 0.3),
    (0.005, 0.06), (1e-4, 0.1), (0.005, 2.0), (0.0, math.pi), (-2.0 * math.pi, 2.0 * math.pi),
    (-0.04, 0.04), (-0.04, 0.04), (-0.01, 0.04), (0.002, 0.012), (0.002, 0.012), (0.002, 0.012), (0.005, 1.0),
    (-0.5, 0.9), (0.1, 20.0), (0.0, 5.0), (0.0, 2.0),
)
# the dry friction's parameters, identified only when asked (identify's with_friction)
FRICTION = ("bend_friction_mnm", "axial_friction_n")
BAR_PA = 1.0e5
APPLY_MOMENT = True
# the load on the tip is the reading itself, a follower load fixed in the tip's frame
# (:func:`follower_loads`): in Load1's four force pulses the reading lies along the tip's axis, pointing to
# the base, and the tip moves with the reading's lateral part and straightens, as a compressive load along
# the tip's axis makes a bent arc do (``tests/test_calibration_dynamics.py``, the pulse test)
LOAD_SIGN = 1.0


def _gravity(polar: float, azimuth: float) -> tuple[float, float, float]:
    """Unit gravity direction in the base frame; polar angle measured from -z."""
    s = math.sin(polar)
    return (s * math.cos(azimuth), s * math.sin(azimuth), -math.cos(polar))


def vector_from_module(module: ModuleParams) -> Array:
    """The identification vector of a module (inverse of :func:`module_from_vector`)."""
    g = np.asarray(module.gravity_dir)
    polar = math.acos(float(np.clip(-g[2], -1.0, 1.0)))
    azimuth = math.atan2(g[1], g[0]) if polar > 1e-12 else 0.0
    tau_p = module.pressure_timeconst_s if module.pressure_timeconst_s is not None else 0.05
    values = [module.bend_stiffness_nm_per_rad, module.axial_stiffness_n_per_m, *module.chamber_area_m2,
              module.pressure_quadratic_per_pa * BAR_PA, module.chamber_angles_rad[1],
              module.chamber_angles_rad[2], module.mass_kg, max(module.fixture_mass_kg, 1e-4),
              module.relaxation_time_s, polar, azimuth, *module.tip_point_m, *module.chamber_radius_m, tau_p,
              module.creep_fraction, module.creep_time_s, module.bend_friction_nm * 1e3, module.axial_friction_n]
    return np.array([math.log(v) if kind == "log" else v for v, (_, kind) in zip(values, PARAMETERS, strict=True)])


def module_from_vector(x: Array, base: ModuleParams, *, with_lag: bool) -> ModuleParams:
    """A module with the identified values of x (:data:`PARAMETERS`); other fields from ``base``."""
    v = [math.exp(xi) if kind == "log" else float(xi) for xi, (_, kind) in zip(x, PARAMETERS, strict=True)]
    return replace(base, bend_stiffness_nm_per_rad=v[0], axial_stiffness_n_per_m=v[1],
                   chamber_area_m2=(v[2], v[3], v[4]), pressure_quadratic_per_pa=v[5] / BAR_PA,
                   chamber_angles_rad=(base.chamber_angles_rad[0], v[6], v[7]), mass_kg=v[8],
                   fixture_mass_kg=v[9], relaxation_time_s=v[10], gravity_dir=_gravity(v[11], v[12]),
                   tip_point_m=(v[13], v[14], v[15]), chamber_radius_m=(v[16], v[17], v[18]),
                   pressure_timeconst_s=v[19] if with_lag else None, creep_fraction=v[20], creep_time_s=v[21],
                   bend_friction_nm=max(v[22], 0.0) * 1e-3, axial_friction_n=max(v[23], 0.0))


# the module's cross-section and material as the data README gives them (TMTDyn's model of it, exp1_SRL.m)
YOUNG_MODULUS_PA = 1.0e5
INNER_RADIUS_M = 0.0045
CHAMBER_BORE_RADIUS_M = 0.00275


def module_from_geometry(base: ModuleParams, *, clockwise: bool) -> ModuleParams:
    """A starting module from the section's geometry and an order-of-magnitude modulus (constants above):
    ``K_b = E I / l_s`` and ``K_a = E A / l_s`` of the annulus less its three chambers, each chamber's area
    its bore ``pi a^2`` at its moment arm ``base.chamber_radius_m``, the chambers 120 degrees apart in the
    order given (the registration absorbs chamber 1's direction), the tracked point on the fixture's axis
    at its end. Without a measured force the data fix only ratios of these values; a fit started from a
    physically sized module lands near physically sized values."""
    R, r, a = base.outer_radius_m, INNER_RADIUS_M, CHAMBER_BORE_RADIUS_M
    bore = math.pi * a**2
    arms = np.asarray(base.chamber_radius_m, dtype=np.float64)
    # second moment of area about a bending axis: the annulus less each chamber (own + parallel axis,
    # averaged over the bending direction: sin^2 -> 1/2)
    inertia = math.pi / 4.0 * (R**4 - r**4) - float(np.sum(math.pi * a**4 / 4.0 + bore * arms**2 / 2.0))
    area = math.pi * (R**2 - r**2) - 3.0 * bore
    E, L = YOUNG_MODULUS_PA, base.length_m
    third = 2.0 * math.pi / 3.0
    angles = (0.0, 2.0 * third, third) if clockwise else (0.0, third, 2.0 * third)
    return replace(base, bend_stiffness_nm_per_rad=E * inertia / L, axial_stiffness_n_per_m=E * area / L,
                   chamber_area_m2=(bore, bore, bore), chamber_angles_rad=angles,
                   tip_point_m=(0.0, 0.0, base.fixture_length_m))


def best_start(recordings: Sequence[Recording], starts: Sequence[ModuleParams], *, max_evals: int = 5,
               with_friction: bool = False, **model_kw: Any) -> tuple[int, list[float]]:
    """Index of the start whose short fit (one optimizer pass of ``max_evals``) leaves the least squared
    tip error over all recordings, and each start's rms error [m] after it (e.g. the two orders in which
    the chambers may be numbered: a fit started in the wrong one stays in a poor local minimum)."""
    rms = []
    for start in starts:
        fit = identify(recordings, start=start, outer=1, max_evals=max_evals, with_friction=with_friction,
                       **model_kw)
        e = np.concatenate(fit.errors_m)
        rms.append(float(np.sqrt(np.mean(e**2))))
    return int(np.argmin(rms)), rms


def loads_in_model(rec: Recording, reg: Registration) -> tuple[Array | None, Array | None]:
    """The load on the tip, force (T, 3) [N] and moment (T, 3) [N m], in the model base frame: the
    recorded reading (:data:`LOAD_SIGN`), tracker frame turned by the registration; or None."""
    if rec.force_n is None:
        return None, None
    force = LOAD_SIGN * rec.force_n @ reg.rotation
    moment = None if rec.moment_nm is None or not APPLY_MOMENT else LOAD_SIGN * rec.moment_nm @ reg.rotation
    return force, moment


def follower_loads(rec: Recording, reg: Registration) -> tuple[Array | None, Array | None]:
    """The load on the tip in the fixture's own frame, force (T, 3) [N] and moment (T, 3) [N m]: the
    reading (tracker frame, :data:`LOAD_SIGN`) turned into the tip marker's frame by the recorded tip
    orientation R_m(t), then into the fixture's by the marker's fixed place on it, taken at the first
    sample, where the module rests unloaded with its fixture along the base frame:
    ``f_fix(t) = R_reg^T R_m(0) R_m(t)^T f(t)``. None without a force or without a tip orientation."""
    if rec.force_n is None or rec.tip_quat is None:
        return None, None
    Rm = rec.tip_rotations()
    C = reg.rotation.T @ Rm[0]
    force = LOAD_SIGN * np.einsum("ij,tkj,tk->ti", C, Rm, rec.force_n)
    moment = None
    if rec.moment_nm is not None and APPLY_MOMENT:
        moment = LOAD_SIGN * np.einsum("ij,tkj,tk->ti", C, Rm, rec.moment_nm)
    return force, moment


def simulate_tips(module: ModuleParams, rec: Recording, reg: Registration, **model_kw: Any) -> Array:
    """Simulated tip points (T, 3) [m] in the module base frame for a recording (loads via ``reg``): a
    follower load in the fixture's frame where the tip orientation was recorded
    (:func:`follower_loads`), else the reading fixed in the base frame (:func:`loads_in_model`)."""
    model = ModuleModel(module, **model_kw)
    force, moment = follower_loads(rec, reg)
    if force is not None:
        return model.replay(rec.time_s, rec.pressures_pa, force, moment, loads_frame="fixture")[0]
    force, moment = loads_in_model(rec, reg)
    return model.replay(rec.time_s, rec.pressures_pa, force, moment)[0]


def registered(module: ModuleParams, rec: Recording, *, outer: int = 3, **model_kw: Any) -> tuple[Array, Registration]:
    """Simulated tips (T, 3) and the fitted registration, iterated ``outer`` times when the recording has
    loads (their model-frame direction depends on the registration)."""
    reg = Registration.identity()
    tips = simulate_tips(module, replace(rec, force_n=None, moment_nm=None), reg, **model_kw)
    reg = fit_registration(tips, rec.tip_m)
    for _ in range(outer if rec.has_force else 0):
        tips = simulate_tips(module, rec, reg, **model_kw)
        reg = fit_registration(tips, rec.tip_m)
    return tips, reg


@dataclass(frozen=True)
class Fit:
    """Result of :func:`identify`: the module, the standard errors of PARAMETERS (by name, in the
    parameter's own units), the registrations, per-recording tip errors (T,) [m], cost evaluations."""

    module: ModuleParams
    std: dict[str, float]
    registrations: tuple[Registration, ...]
    errors_m: tuple[Array, ...]
    evaluations: int


def _std(result: Any, x: Array, n_free: Sequence[int]) -> dict[str, float]:
    J = result.jac
    dof = max(1, J.shape[0] - J.shape[1])
    s2 = 2.0 * result.cost / dof
    try:
        cov = np.linalg.pinv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        return {}
    out = {}
    for k, i in enumerate(n_free):
        name, kind = PARAMETERS[i]
        sd = math.sqrt(max(cov[k, k], 0.0))
        out[name] = sd * math.exp(x[i]) if kind == "log" else sd  # delta method for exp
    return out


def identify(recordings: Sequence[Recording], *, start: ModuleParams | None = None, with_lag: bool = False,
             with_friction: bool = False, fixed: Sequence[str] = (), outer: int = 2, max_evals: int = 400,
             progress: Callable[[str], None] | None = None, **model_kw: Any) -> Fit:
    """Fit the module to the recordings (module docstring); ``with_lag`` identifies a pressure lag,
    ``with_friction`` the dry friction (:data:`FRICTION`; without, it keeps the start's, by default none);
    the parameters named in ``fixed`` (:data:`PARAMETERS`) keep the start's values.
    ``outer`` optimizer passes (registrations updated in between) with loads, one without."""
    if isinstance(recordings, Recording) or not recordings or not all(isinstance(r, Recording) for r in recordings):
        raise ValueError("recordings: expected a non-empty sequence of Recording (read_recording), got "
                         f"{type(recordings).__name__}")
    base = ModuleParams() if start is None else start
    x0 = vector_from_module(base)
    names = [name for name, _ in PARAMETERS]
    unknown = sorted(set(fixed) - set(names))
    if unknown:
        raise ValueError(f"fixed: unknown parameters {unknown}; known: {', '.join(names)}")
    held = set(fixed) | ({"pressure_timeconst_s"} if not with_lag else set()) | (
        set(FRICTION) if not with_friction else set())
    free = [i for i, name in enumerate(names) if name not in held]
    regs = [registered(base, rec, outer=1, **model_kw)[1] for rec in recordings]
    evals = 0

    def residual(xf: Array) -> Array:
        nonlocal evals
        evals += 1
        x = x0.copy()
        x[free] = xf
        module = module_from_vector(x, base, with_lag=with_lag)
        out = []
        for rec, reg in zip(recordings, regs, strict=True):
            try:
                tips = simulate_tips(module, rec, reg, **model_kw)
            except ValueError:
                return np.full(sum(3 * r.samples for r in recordings), 1.0)
            r = fit_registration(tips, rec.tip_m)
            out.append((r.apply(tips) - rec.tip_m).ravel())
        return np.concatenate(out)

    lo = np.array([math.log(a) if kind == "log" else a for (a, _), (_, kind) in zip(BOUNDS, PARAMETERS, strict=True)])
    hi = np.array([math.log(b) if kind == "log" else b for (_, b), (_, kind) in zip(BOUNDS, PARAMETERS, strict=True)])
    xf = np.clip(x0[free], lo[free] + 1e-9, hi[free] - 1e-9)
    result = None
    passes = outer if any(rec.has_force for rec in recordings) else 1
    for k in range(passes):
        result = least_squares(residual, xf, bounds=(lo[free], hi[free]), method="trf", x_scale="jac",
                               diff_step=1e-3, max_nfev=max_evals)
        xf = result.x
        x = x0.copy()
        x[free] = xf
        module = module_from_vector(x, base, with_lag=with_lag)
        regs = [registered(module, rec, outer=1, **model_kw)[1] for rec in recordings]
        if progress is not None:
            rms = math.sqrt(2.0 * result.cost / result.fun.size) * 1e3
            progress(f"pass {k + 1}/{passes}: rms residual {rms:.2f} mm after {evals} evaluations")
    assert result is not None
    x = x0.copy()
    x[free] = xf
    module = module_from_vector(x, base, with_lag=with_lag)
    fits = [registered(module, rec, **model_kw) for rec in recordings]
    errors = tuple(np.linalg.norm(reg.apply(t) - rec.tip_m, axis=1)
                   for (t, reg), rec in zip(fits, recordings, strict=True))
    return Fit(module, _std(result, x, free), tuple(reg for _, reg in fits), errors, evals)

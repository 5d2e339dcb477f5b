"""One calibrated STIFF-FLOP module (``module.json``) and the arm built from it.

``ModuleParams`` holds what ``stiffflop calibrate`` identifies from recordings of one real module: its
deformable section (length, bending and axial stiffness, mass, Kelvin-Voigt relaxation time), its three
chambers (angle, moment arm ``chamber_radius_m``, effective area and a quadratic pressure-to-force map
``F_j = A_j p (1 + c p)``), the rigid
tip fixture beyond it, the direction of gravity in the module's base frame on its rig, the pressure lag and
the share of the chambers' load that builds up slowly (creep) and dry (Coulomb) friction on its joints.
``read_module_json`` / ``write_module_json`` read and write it; ``arm_params_from_module`` builds the
arm's ``ArmParams`` from it.

Scaling rule from one module to an arm segment (``arm_params_from_module``): a segment is the module's
deformable section made ``rest_length_m`` long (default: the module's own length) with the same
cross-section and material, so the bending and axial rigidities per unit length are kept,
``K_b,seg = K_b l_s / L0`` and ``K_a,seg = K_a l_s / L0``, and the mass scales with L0; the segment's
diameter and p_max are the module's, its (linear) chamber area the mean secant area at p_max,
``A = mean_j A_j (1 + c p_max)``, and its chamber radius ``mean_j (A_j r_j) (1 + c p_max) / A``, so one
chamber at p_max bends and elongates the segment as much as the module's average chamber. ``max_bend_rad`` and
``max_elongation`` follow from these (``ArmParams`` derives its stiffnesses from them); a bend beyond
pi at p_max is refused. The creep and the dry friction are left out of the arm (``ArmParams`` has no term
for them, and the arm's controller no model of them).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.physics.arm_model import CHAMBER_ANGLES_RAD, ArmParams

__all__ = ["MODULE_SCHEMA", "ModuleParams", "arm_params_from_module", "read_module_json", "write_module_json"]

MODULE_SCHEMA = "stiffflop-module/1"
_VECTORS = ("chamber_radius_m", "chamber_area_m2", "chamber_angles_rad", "gravity_dir", "tip_point_m")
_OPTIONAL_KEYS = frozenset({"uncertainty", "baseline", "fit"})  # what calibration reports beside the parameters
# parameters added after the schema's first files, which leave them out: absent means their default (none)
_ADDED_KEYS = frozenset({"bend_friction_nm", "axial_friction_n"})


@dataclass(frozen=True)
class ModuleParams:
    """A one-segment module. Lengths in m, pressures in Pa, masses in kg, stiffnesses per segment.

    ``tip_point_m`` is the tracked tip point in the fixture frame (origin at the deformable end, z along
    the fixture). ``gravity_dir`` is the unit direction of gravity in the module base frame (z along the rest axis,
    x towards chamber 1 at angle 0). ``creep_fraction`` of each chamber's load builds up with the time
    constant ``creep_time_s`` [s] after a change of pressure (the elastomer's slow relaxation; the rest acts
    at once; negative: the load overshoots at once and relaxes back), the same steady state as without it.
    ``bend_friction_nm`` [N m] and ``axial_friction_n`` [N] are dry (Coulomb) friction: the moment that
    slips each bending hinge and the force that slips each slide of the chain (MuJoCo ``frictionloss``).
    Every joint of the series chain carries the same chamber moment (force), so these are the module's
    own: a bend that was loading reverses only once the moment has fallen by ``2 bend_friction_nm`` (a
    dead band ``2 bend_friction_nm / bend_stiffness_nm_per_rad`` rad wide, whatever the number of disks);
    0: none.
    ``uncertainty`` maps a parameter name to its standard error (identification); ``baseline`` and
    ``fit`` hold what calibration reports beside the parameters.
    """

    length_m: float = 0.044
    fixture_length_m: float = 0.0145
    outer_radius_m: float = 0.0125
    chamber_radius_m: tuple[float, float, float] = (0.0085, 0.0085, 0.0085)
    bend_stiffness_nm_per_rad: float = 0.05
    axial_stiffness_n_per_m: float = 200.0
    chamber_area_m2: tuple[float, float, float] = (2.5e-5, 2.5e-5, 2.5e-5)
    pressure_quadratic_per_pa: float = 0.0
    chamber_angles_rad: tuple[float, float, float] = CHAMBER_ANGLES_RAD
    mass_kg: float = 0.02
    fixture_mass_kg: float = 0.01
    tip_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0145)
    gravity_dir: tuple[float, float, float] = (0.0, 0.0, -1.0)
    relaxation_time_s: float = 0.05
    pressure_timeconst_s: float | None = None
    creep_fraction: float = 0.0
    creep_time_s: float = 1.0
    bend_friction_nm: float = 0.0
    axial_friction_n: float = 0.0
    p_max_pa: float = 1.2e5
    uncertainty: dict[str, float] = field(default_factory=dict)
    baseline: dict[str, Any] = field(default_factory=dict)
    fit: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        positive = ("length_m", "fixture_length_m", "outer_radius_m",
                    "bend_stiffness_nm_per_rad", "axial_stiffness_n_per_m", "mass_kg", "relaxation_time_s",
                    "creep_time_s", "p_max_pa")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if not (math.isfinite(self.fixture_mass_kg) and self.fixture_mass_kg >= 0):
            raise ValueError(f"fixture_mass_kg must be >= 0, got {self.fixture_mass_kg!r}")
        for name in _VECTORS:
            v = getattr(self, name)
            if len(v) != 3 or not all(isinstance(x, int | float) and math.isfinite(x) for x in v):
                raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
        if min(self.chamber_area_m2) <= 0:
            raise ValueError(f"chamber_area_m2 must be > 0, got {self.chamber_area_m2!r}")
        if abs(float(np.linalg.norm(self.gravity_dir)) - 1.0) > 1e-6:
            raise ValueError(f"gravity_dir must be a unit vector, got {self.gravity_dir!r}")
        if not all(0 < r < self.outer_radius_m for r in self.chamber_radius_m):
            raise ValueError(f"chamber_radius_m must lie in (0, outer_radius_m), got {self.chamber_radius_m!r}")
        c = self.pressure_quadratic_per_pa
        if not (isinstance(c, int | float) and math.isfinite(c)) or 1.0 + c * self.p_max_pa <= 0:
            raise ValueError(f"pressure_quadratic_per_pa must keep the chamber force positive up to p_max, "
                             f"got {self.pressure_quadratic_per_pa!r}")
        f = self.creep_fraction
        if not (isinstance(f, int | float) and not isinstance(f, bool) and math.isfinite(f) and -1.0 < f < 1.0):
            raise ValueError(f"creep_fraction must lie in (-1, 1), got {f!r}")
        for name in ("bend_friction_nm", "axial_friction_n"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.pressure_timeconst_s is not None and not (
                math.isfinite(self.pressure_timeconst_s) and self.pressure_timeconst_s > 0):
            raise ValueError(f"pressure_timeconst_s must be None or > 0, got {self.pressure_timeconst_s!r}")

    @property
    def total_length_m(self) -> float:
        """Deformable section plus fixture, l_s + l_f [m] (the length errors are normalized by)."""
        return self.length_m + self.fixture_length_m

    def effective_pressure(self, pressures_pa: np.ndarray) -> np.ndarray:
        """The nonlinear map, p (1 + c p), of gauge pressures (...,) [Pa] (negative readings count as 0)."""
        p = np.maximum(np.asarray(pressures_pa, dtype=np.float64), 0.0)
        return p * (1.0 + self.pressure_quadratic_per_pa * p)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict with the schema tag."""
        out: dict[str, Any] = {"schema": MODULE_SCHEMA}
        for k, v in asdict(self).items():
            out[k] = list(v) if isinstance(v, tuple) else v
        return out


def read_module_json(path: str | Path) -> ModuleParams:
    """A ``ModuleParams`` from module.json; ValueError naming the file and the problem."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
    try:
        raw = json.loads(p.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{p}: not valid JSON ({err})") from err
    if not isinstance(raw, dict) or raw.get("schema") != MODULE_SCHEMA:
        raise ValueError(f"{p}: not a module file (expected \"schema\": \"{MODULE_SCHEMA}\")")
    names = {f.name for f in fields(ModuleParams)}
    unknown = sorted(set(raw) - names - {"schema"})
    if unknown:
        raise ValueError(f"{p}: unknown keys {unknown}")
    missing = sorted(names - set(raw) - _OPTIONAL_KEYS - _ADDED_KEYS)
    if missing:  # a parameter left out must not silently take a default
        raise ValueError(f"{p}: missing keys {missing}")
    kwargs: dict[str, Any] = {}
    for k, v in raw.items():
        if k == "schema":
            continue
        if k in _VECTORS:
            if not isinstance(v, list):
                raise ValueError(f"{p}: {k} must be a list of 3 numbers, got {v!r}")
            v = tuple(v)
        kwargs[k] = v
    try:
        return ModuleParams(**kwargs)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{p}: {err}") from err


def write_module_json(module: ModuleParams, path: str | Path) -> Path:
    """Write module.json; returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(module.to_json(), indent=2) + "\n")
    return out


def arm_params_from_module(module: ModuleParams, *, n_segments: int = 3, rest_length_m: float | None = None,
                           **overrides: Any) -> ArmParams:
    """The arm whose segments are the calibrated module scaled to ``rest_length_m`` (module docstring);
    ``overrides`` set the other ``ArmParams`` fields (n_bodies, gravity, timestep_s, ...)."""
    if not isinstance(module, ModuleParams):
        raise ValueError(f"module must be a ModuleParams, got {type(module).__name__}")
    L0 = module.length_m if rest_length_m is None else float(rest_length_m)
    if not (math.isfinite(L0) and L0 > 0):
        raise ValueError(f"rest_length_m must be positive, got {rest_length_m!r}")
    scale = module.length_m / L0
    k_b = module.bend_stiffness_nm_per_rad * scale
    k_a = module.axial_stiffness_n_per_m * scale
    secant = 1.0 + module.pressure_quadratic_per_pa * module.p_max_pa
    area = float(np.mean(module.chamber_area_m2)) * secant
    force = module.p_max_pa * area
    moment_arm_area = float(np.mean(np.multiply(module.chamber_area_m2, module.chamber_radius_m))) * secant
    radius = moment_arm_area / area
    max_bend = force * radius / k_b
    if max_bend > math.pi:
        raise ValueError(f"module: one chamber at p_max bends a {L0:g} m segment by {max_bend:.2f} rad > pi")
    kwargs: dict[str, Any] = {
        "n_segments": n_segments, "rest_length_m": L0, "diameter_m": 2.0 * module.outer_radius_m,
        "mass_per_segment_kg": module.mass_kg / scale, "chamber_radius_m": radius,
        "chamber_area_m2": area, "p_max_pa": module.p_max_pa, "max_bend_rad": max_bend,
        "max_elongation": 3.0 * force / (k_a * L0), "relaxation_time_s": module.relaxation_time_s,
        "pressure_timeconst_s": module.pressure_timeconst_s,
    }
    kwargs.update(overrides)
    return ArmParams(**kwargs)

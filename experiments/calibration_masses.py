"""Does gravity fix a module's absolute stiffness when no tip force was measured?

    .venv/bin/python experiments/calibration_masses.py [--fit FILE ...] [--score FILE ...]
        [--gravity free|axis] [--max-evals 30]

Without a measured force, a recording identifies only ratios: bend per pascal, elongation per pascal, and
mass over stiffness (docs/calibration.md). Held at known masses, the sag under gravity would fix the
absolute stiffness. This script fits the module to the ``--fit`` recordings (default NoLoad) as
``stiffflop calibrate`` does. The masses are held at the values of TMTDyn's model of the module
(``exp1_SRL.m``, the source of the data README's geometry): the section is silicone at 1.4 x 1300 kg/m^3
over the annulus less its six 2.5 mm chambers, 44 mm long, and the sensor with its mount weighs 13.47 g.
With ``--gravity axis``, gravity is also held along the module's rest axis, pointing from base to tip
(the module hanging, as in that model); otherwise its direction is fitted.

The script prints the identified stiffnesses and, for each ``--score`` recording (default NoLoad and
Load1), the mean and max tip error in % of the module's length. Only the recording's registration is
fitted there, as ``stiffflop validate`` does. A stiffness that carries over from NoLoad to Load1 would
show as a low Load1 error.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from stiffflop_mj import data_path
from stiffflop_mj.calibration.identify import best_start, identify, module_from_geometry, registered
from stiffflop_mj.calibration.recordings import align_inputs, read_recording
from stiffflop_mj.physics.module import ModuleParams

# TMTDyn's model of the module (exp1_SRL.m)
SILICONE_DENSITY_KG_PER_M3 = 1.4 * 1300.0
SECTION_RADII_M = (0.0125, 0.0045)  # outer, inner
CHAMBERS, CHAMBER_RADIUS_M = 6, 0.0025
SENSOR_MASS_KG = 13.47e-3


def section_mass_kg(length_m: float) -> float:
    """The silicone section's mass [kg]: the annulus less its chambers, times the length and the density."""
    (r_out, r_in), a = SECTION_RADII_M, CHAMBER_RADIUS_M
    area = math.pi * (r_out**2 - r_in**2 - CHAMBERS * a**2)
    return area * length_m * SILICONE_DENSITY_KG_PER_M3


def main(argv: list[str] | None = None) -> int:
    data = data_path("stiff-flop-module")
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fit", type=Path, nargs="+", default=[data / "NoLoad.mat"], help="recordings to fit")
    parser.add_argument("--score", type=Path, nargs="+", default=[data / "NoLoad.mat", data / "Load1.mat"],
                        help="recordings to score the fitted module on")
    parser.add_argument("--gravity", choices=("free", "axis"), default="free",
                        help="gravity's direction: fitted, or held along the rest axis (hanging)")
    parser.add_argument("--max-evals", type=int, default=30, help="as stiffflop calibrate's")
    args = parser.parse_args(argv)
    if args.max_evals < 1:
        parser.error(f"--max-evals must be >= 1, got {args.max_evals}")
    t0 = time.perf_counter()
    try:
        fits = [align_inputs(read_recording(p))[0] for p in args.fit]
        scores = [align_inputs(read_recording(p))[0] for p in args.score]
    except ValueError as err:
        print(f"calibration_masses: error: {err}", file=sys.stderr)
        return 2
    held = {"mass_kg": section_mass_kg(ModuleParams().length_m), "fixture_mass_kg": SENSOR_MASS_KG}
    fixed = ["mass_kg", "fixture_mass_kg"]
    if args.gravity == "axis":  # along the rest axis, from base to tip
        held["gravity_dir"] = (0.0, 0.0, 1.0)
        fixed += ["gravity_polar_rad", "gravity_azimuth_rad"]
    base = ModuleParams(p_max_pa=max(float(r.pressures_pa.max()) for r in fits), **held)
    starts = [module_from_geometry(base, clockwise=cw) for cw in (True, False)]
    k, _ = best_start(fits, starts)
    fit = identify(fits, start=starts[k], fixed=fixed, max_evals=args.max_evals)
    m = fit.module
    print(f"masses held: section {m.mass_kg * 1e3:.2f} g, sensor and mount {m.fixture_mass_kg * 1e3:.2f} g; gravity "
          f"{args.gravity} {tuple(round(g, 3) for g in m.gravity_dir)}; fitted on "
          f"{', '.join(p.name for p in args.fit)} ({fit.evaluations} evaluations)")
    print(f"identified: bend stiffness {m.bend_stiffness_nm_per_rad:.4g} +- "
          f"{fit.std.get('bend_stiffness_nm_per_rad', float('nan')):.2g} N m/rad, axial stiffness "
          f"{m.axial_stiffness_n_per_m:.4g} +- {fit.std.get('axial_stiffness_n_per_m', float('nan')):.2g} N/m")
    L = m.total_length_m
    for path, rec in zip(args.score, scores, strict=True):
        tips, reg = registered(m, rec)
        e = np.linalg.norm(reg.apply(tips) - rec.tip_m, axis=1)
        print(f"scored on {path.name}: tip error mean {e.mean() / L * 100:.2f} % (max {e.max() / L * 100:.2f} %) "
              f"of {L * 1e3:.1f} mm")
    print(f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""`stiffflop calibrate`: identify a one-segment MuJoCo module from recordings of a real one.

``stiffflop calibrate --data FILE [FILE ...] --out module.json [--lag] [--friction] [--max-evals N]``: reads the
recordings (.mat in the STIFF-FLOP module layouts, or .csv, see ``calibration.recordings``), fits the
baseline (``calibration.baseline``) and, starting from the section's geometry with the chambers in
the order a short fit prefers (``identify.module_from_geometry``, ``identify.best_start``), the module
(``calibration.identify``) on all of them, prints the identified values with their standard errors and
the tip errors of both on every recording, and writes module.json (``physics.module``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from stiffflop_mj.calibration.baseline import fit_baseline, registered_baseline
from stiffflop_mj.calibration.identify import FRICTION, PARAMETERS, best_start, identify, module_from_geometry
from stiffflop_mj.calibration.recordings import align_inputs, read_recording
from stiffflop_mj.calibration.validate import error_stats
from stiffflop_mj.physics.module import ModuleParams, write_module_json

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, nargs="+", required=True,
                        help="recordings to fit (.mat STIFF-FLOP layouts or .csv); required")
    parser.add_argument("--out", type=Path, required=True, help="module.json to write; required")
    parser.add_argument("--lag", action="store_true",
                        help="also identify a first-order pressure lag (default: pressures act at once)")
    parser.add_argument("--friction", action="store_true",
                        help="also identify dry friction of the bending hinges and slides (default: none)")
    parser.add_argument("--max-evals", type=int, default=30,
                        help="cost evaluations per optimizer pass, not counting those of its finite-difference "
                             "Jacobians (scipy's max_nfev; the printed count includes them); two passes when a "
                             "recording has tip loads (default 30)")


def check_output(path: Path, option: str) -> None:
    """Refuse an output file that cannot be written, before any work is done."""
    if path.is_dir():
        raise ValueError(f"{option}: {path} is a folder; give a file name")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option}: {parent} is not a folder")


def run(args: argparse.Namespace) -> int:
    check_output(args.out, "--out")
    if args.max_evals < 1:
        raise ValueError(f"--max-evals must be >= 1, got {args.max_evals}")
    recordings, delays = [], []
    for path in args.data:
        rec, delay = align_inputs(read_recording(path))
        recordings.append(rec)
        delays.append(delay)
    start = time.perf_counter()
    p_max = max(float(r.pressures_pa.max()) for r in recordings)
    base = ModuleParams(p_max_pa=p_max)
    L = base.total_length_m
    untracked = sum(r.untracked_samples for r in recordings)
    dropped = f" ({untracked} more without a tracked tip left out)" if untracked else ""
    print(f"calibrate: {len(recordings)} recording(s), {sum(r.samples for r in recordings)} samples{dropped}; "
          f"module l_s + l_f = {L * 1e3:.1f} mm", flush=True)
    baseline = fit_baseline(recordings, length_m=base.length_m, fixture_length_m=base.fixture_length_m)
    starts = [module_from_geometry(base, clockwise=cw) for cw in (True, False)]
    k, rms = best_start(recordings, starts, with_friction=args.friction)
    print(f"  start: chambers numbered clockwise / counterclockwise, rms {rms[0] * 1e3:.2f} / "
          f"{rms[1] * 1e3:.2f} mm after a short fit: {('clockwise', 'counterclockwise')[k]}", flush=True)
    fit = identify(recordings, start=starts[k], with_lag=args.lag, with_friction=args.friction,
                   max_evals=args.max_evals, progress=lambda msg: print(f"  {msg}", flush=True))
    per_recording = []
    for rec, err, delay in zip(recordings, fit.errors_m, delays, strict=True):
        tips, reg = registered_baseline(baseline, rec)
        ours = error_stats(err, L)
        theirs = error_stats(((reg.apply(tips) - rec.tip_m) ** 2).sum(axis=1) ** 0.5, L)
        per_recording.append({"recording": rec.name, "samples": rec.samples, "input_delay_samples": delay,
                              "tip_error_mm": ours["mm"],
                              "tip_error_pct": ours["pct"], "baseline_tip_error_pct": theirs["pct"]})
        print(f"fitted {rec.name} (inputs delayed {delay} samples to the tracker): tip error mean "
              f"{ours['mm']['mean']:.2f} mm = {ours['pct']['mean']:.2f} % "
              f"(max {ours['pct']['max']:.2f} %) | baseline mean {theirs['pct']['mean']:.2f} % "
              f"(max {theirs['pct']['max']:.2f} %)")
    module = fit.module
    print("identified (value +- standard error):")
    values = {"bend_stiffness_nm_per_rad": module.bend_stiffness_nm_per_rad,
              "axial_stiffness_n_per_m": module.axial_stiffness_n_per_m,
              **{f"chamber_area_{j + 1}_m2": a for j, a in enumerate(module.chamber_area_m2)},
              "pressure_quadratic_per_bar": module.pressure_quadratic_per_pa * 1e5,
              "chamber_angle_2_rad": module.chamber_angles_rad[1], "chamber_angle_3_rad": module.chamber_angles_rad[2],
              "mass_kg": module.mass_kg, "fixture_mass_kg": module.fixture_mass_kg,
              "relaxation_time_s": module.relaxation_time_s,
              **{f"tip_point_{a}_m": v for a, v in zip("xyz", module.tip_point_m, strict=True)},
              **{f"chamber_radius_{j + 1}_m": r for j, r in enumerate(module.chamber_radius_m)},
              "pressure_timeconst_s": module.pressure_timeconst_s, "creep_fraction": module.creep_fraction,
              "creep_time_s": module.creep_time_s, "bend_friction_mnm": module.bend_friction_nm * 1e3,
              "axial_friction_n": module.axial_friction_n}
    shown = [name for name, _ in PARAMETERS if args.friction or name not in FRICTION]
    for name in shown:
        if name in values and values[name] is not None:
            sd = fit.std.get(name)
            print(f"  {name:<28} {values[name]:>12.5g}" + ("" if sd is None else f" +- {sd:.2g}"))
    print(f"  {'gravity_dir (base frame)':<28} {tuple(round(g, 3) for g in module.gravity_dir)}")
    from dataclasses import replace

    module = replace(module, uncertainty={k: v for k, v in fit.std.items() if k in values}, baseline=baseline,
                     fit={"recordings": per_recording, "evaluations": fit.evaluations,
                          "pressure_lag_identified": bool(args.lag), "friction_identified": bool(args.friction)})
    write_module_json(module, args.out)
    print(f"wrote {args.out} ({fit.evaluations} evaluations, {time.perf_counter() - start:.0f} s)")
    return 0

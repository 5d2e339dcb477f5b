"""Is dry friction the hysteresis after Load1's force pulses?

    .venv/bin/python experiments/calibration_friction.py --params load1.json [--max-evals 30]

``load1.json``: ``stiffflop calibrate --data data/stiff-flop-module/Load1.mat --out load1.json`` (the
default fit, without friction). From that module the script fits Load1 again as ``stiffflop calibrate``
does, with the dry friction freed (``identify(with_friction=True)``, a warm start), and prints the
identified friction and both modules' tip errors on Load1 and NoLoad (only the registration fitted, as
``stiffflop validate`` does). Then, for each of Load1's four force pulses (|F| > 0.2 N for at least 5
samples), how far the tip has moved from 0.25-1 s before the pulse to 0.5-1.25 s after it, measured and
in both modules: friction that explains the pulses' after-effect would follow the measured values.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from stiffflop_mj import data_path
from stiffflop_mj.calibration.identify import identify, registered
from stiffflop_mj.calibration.recordings import Recording, align_inputs, read_recording
from stiffflop_mj.calibration.validate import error_stats
from stiffflop_mj.physics.module import ModuleParams, read_module_json

PULSE_FORCE_N = 0.2


def pulse_moves_mm(rec: Recording, tips: np.ndarray) -> list[float]:
    """Distance [mm] from the mean tip 20-5 samples before each force pulse to 10-25 samples after it."""
    F = np.linalg.norm(rec.force_n, axis=1)
    on = F > PULSE_FORCE_N
    starts = np.flatnonzero(on[1:] & ~on[:-1]) + 1
    ends = np.flatnonzero(~on[1:] & on[:-1]) + 1
    out = []
    for s, e in zip(starts, ends, strict=True):
        if e - s >= 5:
            before, after = tips[s - 20 : s - 5].mean(axis=0), tips[e + 10 : e + 25].mean(axis=0)
            out.append(float(np.linalg.norm(after - before) * 1e3))
    return out


def scored(module: ModuleParams, rec: Recording) -> tuple[str, np.ndarray]:
    """'mean (max) %' of the module's tip error on the recording, and its registered tips (T, 3) [m]."""
    tips, reg = registered(module, rec)
    sim = reg.apply(tips)
    e = error_stats(np.linalg.norm(sim - rec.tip_m, axis=1), module.total_length_m)["pct"]
    return f"{e['mean']:.2f} % ({e['max']:.2f} %)", sim


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--params", type=Path, required=True, help="module.json of the default Load1 fit")
    parser.add_argument("--max-evals", type=int, default=30, help="as stiffflop calibrate's (default 30)")
    args = parser.parse_args(argv)
    if args.max_evals < 1:
        parser.error(f"--max-evals must be >= 1, got {args.max_evals}")
    folder = data_path("stiff-flop-module")
    try:
        plain = replace(read_module_json(args.params), uncertainty={}, baseline={}, fit={})
        load1 = align_inputs(read_recording(folder / "Load1.mat"))[0]
        noload = align_inputs(read_recording(folder / "NoLoad.mat"))[0]
    except ValueError as err:
        print(f"calibration_friction: error: {err}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    fit = identify([load1], start=plain, with_friction=True, max_evals=args.max_evals)
    rough = fit.module
    print(
        f"friction from {args.params} (warm start): bend {rough.bend_friction_nm * 1e3:.3g} +- "
        f"{fit.std['bend_friction_mnm']:.2g} mN m, axial {rough.axial_friction_n:.3g} +- "
        f"{fit.std['axial_friction_n']:.2g} N ({fit.evaluations} evaluations, {time.perf_counter() - start:.0f} s)"
    )
    measured = pulse_moves_mm(load1, load1.tip_m)
    print("tip moved over each Load1 force pulse [mm]: measured " + ", ".join(f"{m:.2f}" for m in measured))
    for name, module in (("without friction", plain), ("with friction", rough)):
        on_load1, sim = scored(module, load1)
        on_noload, _ = scored(module, noload)
        moves = ", ".join(f"{m:.2f}" for m in pulse_moves_mm(load1, sim))
        print(f"  {name}: Load1 {on_load1}, NoLoad {on_noload}; over the pulses {moves}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

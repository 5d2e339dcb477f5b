"""`stiffflop validate`: a calibrated module against a recording.

``stiffflop validate --data FILE --params module.json [--json OUT] [--plot OUT.png]``: replays the
recording's pressures (and tip loads) in the module of module.json, fits only the recording's tracker
registration, and prints the mean and max tip error in mm and in % of the module's length, beside the
baseline's (``calibration.validate``). ``--json`` writes the report (keys ``tip_error_mm``,
``tip_error_pct``, ``baseline_tip_error_pct``, ``samples``, ...); ``--plot`` the tip coordinates over time.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from stiffflop_mj.calibration.baseline import check_baseline
from stiffflop_mj.calibration.recordings import align_inputs, read_recording
from stiffflop_mj.calibration.validate import plot_validation, validate
from stiffflop_mj.cli.calibrate import check_output
from stiffflop_mj.physics.module import read_module_json

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="recording (.mat or .csv); required")
    parser.add_argument("--params", type=Path, required=True,
                        help="module.json written by stiffflop calibrate; required")
    parser.add_argument("--json", type=Path, default=None, help="write the report as JSON (default: none)")
    parser.add_argument("--plot", type=Path, default=None,
                        help="write a PNG of measured and simulated tip coordinates (default: none)")


def run(args: argparse.Namespace) -> int:
    for path, option in ((args.json, "--json"), (args.plot, "--plot")):
        if path is not None:
            check_output(path, option)
    module = read_module_json(args.params)
    if not module.baseline:
        raise ValueError(f"{args.params}: no baseline parameters (write it with stiffflop calibrate)")
    try:
        check_baseline(module.baseline)
    except ValueError as err:
        raise ValueError(f"{args.params}: {err}") from err
    rec, delay = align_inputs(read_recording(args.data))
    start = time.perf_counter()
    report, arrays = validate(rec, module)
    report["params"] = str(args.params)
    report["input_delay_samples"] = delay
    report["wall_time_s"] = time.perf_counter() - start
    e, b = report["tip_error_pct"], report["baseline_tip_error_pct"]
    mm = report["tip_error_mm"]
    untracked = f", {rec.untracked_samples} more without a tracked tip left out" if rec.untracked_samples else ""
    print(f"validate {rec.name} ({rec.samples} samples{untracked}, inputs delayed {delay} samples to the tracker, "
          f"loads {'none' if report['loads_frame'] is None else 'in the ' + report['loads_frame'] + ' frame'}) with "
          f"{args.params}: tip error mean {mm['mean']:.2f} mm = {e['mean']:.2f} % (max {mm['max']:.2f} mm = "
          f"{e['max']:.2f} %) of {report['module_length_m'] * 1e3:.1f} mm | baseline mean {b['mean']:.2f} % "
          f"(max {b['max']:.2f} %) | {report['wall_time_s']:.1f} s")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    if args.plot is not None:
        fig = plot_validation(arrays, f"{Path(rec.name).name} with {args.params.name}: tip error mean "
                                      f"{e['mean']:.2f} % (baseline {b['mean']:.2f} %)")
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=110)
        print(f"wrote {args.plot}")
    return 0

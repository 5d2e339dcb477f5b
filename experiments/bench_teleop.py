"""Teleoperation controller benchmark: solve time per control step against the control period.

Run: .venv/bin/python experiments/bench_teleop.py [--repeats 3] [--json OUT]
K = 3 with the trocar, one marked via-point and the proscribed sphere, 1 s of a scripted surgeon. Prints the
median and 95th-percentile solve time per step, the whole loop's time per step and their ratios to the
control period (the controller keeps up when the loop's ratio is below 1). Best of ``--repeats`` sessions.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from stiffflop_mj.teleop import ScriptedInput, TeleopController, TeleopParams, run_session


def one_session() -> tuple[np.ndarray, float, int]:
    """Solve times [s] of each step, wall time [s] and steps of one scripted 1 s session."""
    params = TeleopParams(sphere_center_m=(0.03, 0.0, 0.065), sphere_radius_m=0.012)
    ctrl = TeleopController(params)
    tip0 = ctrl.tip_m
    script = ScriptedInput([0.0, 1.0], [tip0, tip0 + [0.03, 0.0, 0.0]], mark_times_s=[0.2])
    t0 = time.perf_counter()
    log = run_session(ctrl, script, duration_s=1.0)
    return np.asarray(log.solve_time_s), time.perf_counter() - t0, log.n_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="sessions; the best is reported (default 3)")
    parser.add_argument("--json", type=Path, help="also write the figures as JSON here")
    args = parser.parse_args()
    period_s = 1.0 / TeleopParams().control_rate_hz
    best: dict[str, float] | None = None
    for _ in range(max(1, args.repeats)):
        solve, wall, steps = one_session()
        figures = {
            "control_period_ms": 1e3 * period_s,
            "solve_median_ms": 1e3 * float(np.median(solve)),
            "solve_p95_ms": 1e3 * float(np.percentile(solve, 95)),
            "loop_per_step_ms": 1e3 * wall / steps,
        }
        if best is None or figures["loop_per_step_ms"] < best["loop_per_step_ms"]:
            best = figures
    assert best is not None
    best["solve_median_to_period"] = best["solve_median_ms"] / best["control_period_ms"]
    best["loop_to_period"] = best["loop_per_step_ms"] / best["control_period_ms"]
    print(f"teleop controller (K = 3, trocar, via-point, sphere): control period {best['control_period_ms']:.1f} ms, "
          f"solve median {best['solve_median_ms']:.2f} ms (p95 {best['solve_p95_ms']:.2f}), loop "
          f"{best['loop_per_step_ms']:.2f} ms per step: {best['solve_median_to_period']:.2f} / "
          f"{best['loop_to_period']:.2f} of the period")
    if args.json:
        args.json.write_text(json.dumps(best, indent=2) + "\n")


if __name__ == "__main__":
    main()

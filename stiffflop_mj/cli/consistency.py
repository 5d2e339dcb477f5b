"""`stiffflop consistency`: drive the MuJoCo arm to target internal variables and compare it with the
analytic model (``physics.consistency.evaluate``), one line per configuration and a summary.

``stiffflop consistency [--configs FILE.npy] [--n 50] [--seed S] [--margin 0.05] [--gravity on|off]
[--params module.json] [--json OUT]``: the targets are ``--configs`` (an (M, 3K) array in units of the rest
length L0, a straight link being [0, 0, 1]) or ``--n`` random configurations; ``--params`` builds the arm
from a calibrated module; ``--json`` writes the report. Each line says whether the closed loop held the
configuration and, if not, why (which chamber saturates).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from stiffflop_mj.cli.render import load_npy
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.consistency import evaluate, random_configurations
from stiffflop_mj.physics.control import ShapeController
from stiffflop_mj.physics.module import arm_params_from_module, read_module_json
from stiffflop_mj.physics.sim import Simulation

__all__ = ["MAX_TIMESTEP_S", "add_arguments", "run"]

MAX_TIMESTEP_S = 0.01  # the longest physics step the consistency check accepts [s]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--configs", type=Path, default=None,
                        help="(M, 3K) .npy, target internal variables in units of L0 (straight link: 0 0 1); "
                             "default: --n random configurations")
    parser.add_argument("--n", type=int, default=50,
                        help="number of random configurations without --configs (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random configurations (default 0)")
    parser.add_argument("--margin", type=float, default=0.05,
                        help="random configurations: spring pressures drawn in [margin, 1 - margin] p_max "
                             "(default 0.05)")
    parser.add_argument("--gravity", choices=("on", "off"), default="off",
                        help="gravity in the simulation (default off)")
    parser.add_argument("--segments", type=int, default=3,
                        help="K, number of segments without --configs (default 3)")
    parser.add_argument("--bodies", type=int, default=10, help="N, rigid bodies per segment (default 10)")
    parser.add_argument("--timestep", type=float, default=None,
                        help=f"physics step [s], at most {MAX_TIMESTEP_S:g} (default: the arm's, 0.005)")
    parser.add_argument("--params", type=Path, default=None,
                        help="module.json from stiffflop calibrate: segments built from the calibrated module "
                             "(physics.module scaling rule, segment length = the module's); default: the "
                             "default ArmParams")
    parser.add_argument("--json", type=Path, default=None,
                        help="write the report as JSON to this file (default: none)")


def _check_output(path: Path | None) -> None:
    """Refuse an output file that cannot be written, before any work is done."""
    if path is None:
        return
    if path.is_dir():
        raise ValueError(f"--json: {path} is a folder; give a file name")
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"--json: {parent} is not a folder")


def run(args: argparse.Namespace) -> int:
    _check_output(args.json)
    if args.configs is not None:
        configs = load_npy(args.configs, "--configs")
        if configs.ndim != 2 or configs.shape[1] % 3 or configs.shape[1] == 0:
            raise ValueError(f"--configs: expected an (M, 3K) array, got shape {configs.shape}")
        K = configs.shape[1] // 3
    else:
        if args.n < 1:
            raise ValueError(f"--n must be >= 1, got {args.n}")
        if not 0.0 <= args.margin < 0.5:
            raise ValueError(f"--margin must lie in [0, 0.5), got {args.margin}")
        K = args.segments
    if args.timestep is not None and not 0.0 < args.timestep <= MAX_TIMESTEP_S:
        raise ValueError(f"--timestep must lie in (0, {MAX_TIMESTEP_S:g}] s, got {args.timestep:g} (a longer step "
                         "no longer resolves the arm's dynamics)")
    step = {} if args.timestep is None else {"timestep_s": args.timestep}
    if args.params is not None:
        params = arm_params_from_module(read_module_json(args.params), n_segments=K, n_bodies=args.bodies,
                                        gravity=args.gravity == "on", **step)
    else:
        params = ArmParams(n_segments=K, n_bodies=args.bodies, gravity=args.gravity == "on", **step)
    if args.configs is not None:
        q = configs * params.rest_length_m
        source = str(args.configs)
    else:
        ctrl = ShapeController(Simulation(params=params)) if params.gravity else None
        q = random_configurations(params, args.n, np.random.default_rng(args.seed), controller=ctrl,
                                  margin=args.margin)
        source = f"{args.n} random (seed {args.seed}, pressures in [{args.margin:g}, {1 - args.margin:g}] p_max)"
    arm = "default arm" if args.params is None else f"arm from {args.params}"
    print(f"consistency: K={K}, N={params.n_bodies}, L0={params.rest_length_m:g} m, {arm}, gravity {args.gravity}, "
          f"{source}, MuJoCo {mujoco.__version__}")
    print(f"{'#':>4} {'open tip %':>10} {'closed tip %':>12} {'backbone %':>10} {'conv':>5} {'sim t':>6} "
          f"{'held':>5}  why not")
    start = time.perf_counter()

    def show(row: dict[str, Any]) -> None:
        print(f"{row['index']:>4} {row['open_loop_tip_error_pct']:>10.3f} "
              f"{row['closed_loop_tip_error_pct']:>12.4f} "
              f"{row['backbone_deviation_pct']:>10.3f} {'yes' if row['closed_loop_converged'] else 'NO':>5} "
              f"{row['closed_loop_time_s']:>6.2f} {'yes' if row['reachable'] else 'NO':>5}  "
              f"{row['reason'] or ''}", flush=True)

    report = evaluate(q, params=params, progress=show)
    report["seed"] = None if args.configs is not None else args.seed
    report["wall_time_s"] = time.perf_counter() - start
    o, c, b = (report[k] for k in ("open_loop_tip_error_pct", "closed_loop_tip_error_pct",
                                   "backbone_deviation_pct"))
    print(f"summary over {report['configs']} configs (% of K L0 = {params.arm_length_m:g} m): "
          f"open-loop tip mean {o['mean']:.3f} max {o['max']:.3f} | closed-loop tip mean {c['mean']:.4f} "
          f"max {c['max']:.4f} | backbone mean {b['mean']:.3f} max {b['max']:.3f} | "
          f"converged {report['closed_loop_converged']}/{report['configs']} | wall time {report['wall_time_s']:.1f} s")
    ro, rc = report["reachable_open_loop_tip_error_pct"], report["reachable_closed_loop_tip_error_pct"]
    held = f"reachable (held by the closed loop) {report['reachable']}/{report['configs']}"
    if rc is not None:
        held += (f": open-loop tip mean {ro['mean']:.3f} max {ro['max']:.3f} | closed-loop tip mean "
                 f"{rc['mean']:.4f} max {rc['max']:.4f}")
    print(held + f" | feedforward within [0, p_max] for {report['feedforward_in_range']}")
    for item in report["not_reachable"]:
        print(f"  not reachable #{item['index']}: {item['reason']}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    return 0

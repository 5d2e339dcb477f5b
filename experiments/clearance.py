"""Where do an experiment's final motions pass each via-point, and how close is the body to the sphere then?

Run: .venv/bin/python experiments/clearance.py OUT_DIR [--task FILE]

The via-points are judged at the experiment's controlled point: the tip, or in the mid-point experiment
the backbone point at s = K/2 (``refinement.point_s`` of its ``config.json``).

OUT_DIR is one experiment's (or one variant's) output folder: its ``arrays.npz`` (the final bodies of every
run) and the task in its ``config.json`` (or ``--task``). Per run, prints each relevant via-point's closest
distance [mm] from the controlled point and the time step where it occurs, the body's clearance from the
sphere [mm] (the body's surface, 16 mm around the backbone, to the sphere's surface; negative in contact)
at the first via-point's closest step and over the whole motion, where along the backbone the sphere is
nearest at that step (s/K, the paper's backbone parameter over the number of segments: 0 the base, 1 the
tip), and whether the run succeeds (every via-point within 2 % of the arm length, no step in contact with
the sphere). Then the clearance at the first via-point, and where along the body it is, for the runs that
succeed and for those that miss it by more than 10 mm: the question is whether the runs that stop short of
a via-point next to the sphere are held off by the body against the sphere, and with which part of it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from stiffflop_mj.kinematics import ContinuumArm
from stiffflop_mj.transfer.objectives import SUCCESS_TOLERANCE, sphere_clearance_m, succeeded
from stiffflop_mj.transfer.task import Task, load_task


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="an experiment's output folder (with arrays.npz)")
    parser.add_argument("--task", type=Path, default=None, help="task JSON (default: from config.json)")
    args = parser.parse_args(argv)
    arrays = args.out / "arrays.npz"
    if not arrays.exists():
        parser.error(f"{arrays}: not found (give one experiment's or one variant's output folder)")
    config = None
    for cfg in (args.out / "config.json", args.out.parent / "config.json"):
        if cfg.exists():
            config = json.loads(cfg.read_text())
            break
    if args.task is not None:
        task, label = load_task(args.task), str(args.task)
    elif config is not None:
        tasks = config["tasks"]
        label = args.out.name if args.out.name in tasks else next(iter(tasks))
        task = Task.from_dict(tasks[label])
    else:
        parser.error("no config.json in or above the folder: give --task")
    with np.load(arrays) as data:
        body = data["final_body"]  # (runs, T, points, 3) [m]
        runs = data["runs"]
    if config is not None:
        arm_length_m = config["n_links"] * config["rest_length_m"]
    else:  # the straight rest shape at t = 0
        arm_length_m = float(np.linalg.norm(body[0, 0, -1] - body[0, 0, 0]))
    tolerance_m = SUCCESS_TOLERANCE * arm_length_m
    # the controlled point: the tip, or the backbone point at s = point_s for the mid-point experiment, the
    # body sampled at n_per_link points per segment (the experiment's own rule, refinement.point_s)
    refinement = (config or {}).get("refinement", {})
    point_s, n_per_link = refinement.get("point_s"), refinement.get("n_per_link")
    index = -1
    if point_s is not None:
        index = round(point_s * n_per_link) if n_per_link else -1
        if not n_per_link or abs(index - point_s * n_per_link) > 1e-9 or index >= body.shape[2]:
            parser.error(f"config.json: refinement.point_s {point_s} is not a point of the {body.shape[2]} body "
                         f"points sampled {n_per_link} per segment")  # fmt: skip
    point = body[:, :, index]
    via = np.linalg.norm(point[:, :, None, :] - task.via_points_m[None, None], axis=-1)  # (runs, T, V)
    radius_m = ContinuumArm().radius_m  # the experiments' arm
    clearance = np.stack([sphere_clearance_m(b, task.sphere_center_m, task.sphere_radius_m, body_radius_m=radius_m)
                          for b in body])  # (runs, T): the body's surface to the sphere's [m]
    closest = via.min(axis=1)  # (runs, V)
    step1 = via[:, :, 0].argmin(axis=1)
    ok = succeeded(closest, np.sum(clearance < 0.0, axis=1), arm_length_m)  # the experiment's success rule
    at_v1 = clearance[np.arange(len(runs)), step1]
    # where along the backbone (s / K: the body points are evenly spaced in s) the sphere is nearest then
    gap = np.linalg.norm(body[np.arange(len(runs)), step1] - task.sphere_center_m, axis=-1)  # (runs, points)
    nearest_s = gap.argmin(axis=1) / (body.shape[2] - 1)
    which = "tip" if index == -1 else f"backbone point s = {point_s}"
    print(f"{label}: {len(runs)} runs, tolerance {1e3 * tolerance_m:.1f} mm, via-points judged at the {which}")
    print("run  via-points [mm] (step)            clearance at via-point 1 / min [mm]  nearest at s/K  success")
    for i, r in enumerate(runs):
        vias = ", ".join(f"{1e3 * closest[i, v]:5.1f} ({int(via[i, :, v].argmin()):3d})" for v in range(via.shape[2]))
        print(f"{int(r):3d}  {vias:<34} {1e3 * at_v1[i]:6.1f} / {1e3 * clearance[i].min():6.1f}"
              f"                 {nearest_s[i]:4.2f}            {'yes' if ok[i] else 'no'}")  # fmt: skip
    far = closest[:, 0] > 0.010
    for name, sel in (("succeed", ok), ("miss via-point 1 by > 10 mm", far)):
        if np.any(sel):
            c = 1e3 * at_v1[sel]
            sn = nearest_s[sel]
            print(f"runs that {name}: {int(sel.sum())}, clearance at via-point 1 median {np.median(c):.1f} mm, "
                  f"range {c.min():.1f}-{c.max():.1f} mm; body point nearest the sphere then at s/K "
                  f"{sn.min():.2f}-{sn.max():.2f}")  # fmt: skip
        else:
            print(f"runs that {name}: none")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where the mid-point task's sphere goes by the task rule: the demonstration, mapped onto the soft arm's
mid-point with the tip on the surgeon's cut, passes the sphere from outside with its body.

Run: .venv/bin/python experiments/midpoint_sphere.py [--task FILE]

Prints the mapped demonstration's closest body-to-sphere clearance [mm] (the body's surface, the arm's
radius around the backbone, to the sphere's surface; negative in contact) for the task's sphere; if it
touches, the centre pushed straight away from the body until it only grazes it
(``transfer.graze_sphere``, radius kept), the via-points' distances from the new sphere's surface, and
the mid-point's reach of each via-point on the physics arm with the body clear of that sphere
(``transfer.midpoint_reach``).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.backends import PhysicsBackend
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.midpoint import midpoint_reach, prepare_midpoint
from stiffflop_mj.transfer.objectives import graze_sphere, sphere_clearance_m
from stiffflop_mj.transfer.refinement import RefinementConfig
from stiffflop_mj.transfer.task import default_task_path, load_task


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, default=default_task_path("midpoint"), help="task JSON with a cut")
    args = parser.parse_args(argv)
    try:
        task = load_task(args.task)
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    if task.cut_m is None:
        parser.error(f"{args.task}: not a mid-point task (no 'cut')")
    arm = ContinuumArm()
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    s = arm.n_links / 2
    prepared, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=s))
    body = arm.backbone(q_ref)
    c0, r = task.sphere_center_m, task.sphere_radius_m
    gap = sphere_clearance_m(body, c0, r, body_radius_m=arm.radius_m)
    print(f"{args.task.name}: mapped demonstration's body-sphere clearance min {gap.min() * 1e3:.2f} mm "
          f"(step {int(gap.argmin())}), sphere centre {np.round(c0, 4).tolist()}, radius {r} m")
    center = graze_sphere(body, c0, r, body_radius_m=arm.radius_m)
    moved = float(np.linalg.norm(center - c0))
    print(f"grazing centre {np.round(center, 4).tolist()} (moved {moved * 1e3:.1f} mm)")
    task = dataclasses.replace(task, sphere_center_m=np.round(center, 4))
    prepared = dataclasses.replace(prepared, task=task)
    reach = midpoint_reach(prepared, tip, q_ref, PhysicsBackend(arm, duration_s=task.duration_s), s)
    for j, v in enumerate(task.via_points_m):
        surface = (np.linalg.norm(v - task.sphere_center_m) - r) * 1e3
        print(f"via_points[{j}] {v.tolist()}: {surface:.1f} mm from the sphere's surface; physics mid-point "
              f"reaches it to {reach.distance_m[j] * 1e3:.1f} mm with the body clear")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How close can the physics arm bring its tip (or its mid-point) to each via-point of a task?

Run: .venv/bin/python experiments/reach.py [--task FILE] [--smoothing S ...]   (tip tasks: the tip; tasks
with a "cut": the mid-point, with the tip on the surgeon's cut)

For every time sample, the controlled point is asked to sit on the via-point (batched IK,
``ik.solve_within_limits``): for a tip task the tip itself, from the demonstration's retargeted shapes;
for a mid-point task the mid-point in the nullspace of the tip following the cut. Once within the
kinematic limits only and once within what the physics arm's chambers hold under the motion's loads
(``PhysicsBackend.limits``, the limits the experiments plan with). Prints, per via-point, the closest
distance reachable and for how long the point can stay within 1.5x of it (at least 1 mm); for the physics
arm also the closest distance of the experiment's own planner's motion (smoothed over the backend's
0.15 s, or each ``--smoothing``) when it asks the point to sit on the via-point throughout, and the closest
distance measured in simulation with how far the simulated point strays from the plan (mid-point tasks:
per planner iteration count too, ``--iters``): bounds for what
the refinement can reach on that arm (it also has to get there smoothly, in time with the mask).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import solve_within_limits
from stiffflop_mj.transfer.backends import PhysicsBackend
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.midpoint import PLANNER_ITERS, MidpointPlanner, prepare_midpoint
from stiffflop_mj.transfer.refinement import RefinementConfig, demo_path, retarget
from stiffflop_mj.transfer.task import default_task_path, load_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, default=default_task_path("tip"), help="task JSON (default tip)")
    parser.add_argument("--smoothing", type=float, nargs="+", default=[PhysicsBackend.smoothing_s],
                        help="planner smoothing [s] for the simulated check (default: the experiments' 0.15)")
    parser.add_argument("--iters", type=int, nargs="+", default=[PLANNER_ITERS],
                        help="iterations of the mid-point planner's solve (default: the experiments' "
                             f"{PLANNER_ITERS}); mid-point tasks only")  # fmt: skip
    args = parser.parse_args()
    if any(not np.isfinite(x) or x < 0 for x in args.smoothing):
        parser.error("--smoothing: values must be >= 0 seconds")
    if any(n < 1 for n in args.iters):
        parser.error("--iters: values must be >= 1")
    try:
        task = load_task(args.task)
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    arm = ContinuumArm()
    n_per_link = 10
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    physics = PhysicsBackend(arm, duration_s=task.duration_s, n_per_link=n_per_link)
    dt = task.duration_s / (task.steps - 1)
    midpoint = task.cut_m is not None
    if midpoint:
        s = arm.n_links / 2
        _, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=s))
        index = int(round(s * n_per_link))
    else:
        q_ref, _ = retarget(arm, demo_path(arm, task, demo))
        index = -1
    print(f"{args.task.name}: the {'mid-point (tip on the cut)' if midpoint else 'tip'} on each via-point")
    for j, v in enumerate(task.via_points_m):
        target = np.tile(v, (task.steps, 1))
        for name, limits in (("kinematic", lambda q: None), ("physics", physics.limits)):
            if midpoint:
                q = solve_within_limits(arm, q_ref, tip, limits, points=[(s, target)], iters=10, rounds=1)
            else:
                q = solve_within_limits(arm, q_ref, target, limits, iters=10, rounds=1)
            body = arm.backbone(q, n_per_link)
            d = np.linalg.norm(body[:, index] - v, axis=1)
            near = d <= max(1.5 * d.min(), 1e-3)
            line = (f"via{j + 1} {name:9s}: closest distance {d.min() * 1e3:5.1f} mm at "
                    f"t = {task.times_s[d.argmin()]:.2f} s; within max(1.5x, 1 mm) of it for {near.sum() * dt:.2f} s")
            if midpoint:
                line += f"; tip error max {np.linalg.norm(body[:, -1] - tip, axis=1).max() * 1e3:.2f} mm"
            print(line)
            if name != "physics":
                continue
            # the experiment's own planner and the simulated arm
            for smoothing, iters in [(a, b) for a in args.smoothing for b in (args.iters if midpoint else [10])]:
                physics.smoothing_s = smoothing
                if midpoint:
                    q = MidpointPlanner(physics, tip, q_ref, s, task.duration_s, iters=iters).plan(target)
                else:
                    q = solve_within_limits(arm, q_ref, target, physics.limits, iters=iters,
                                            smoothing_samples=smoothing / dt)
                how = f"smoothing {smoothing:.2f} s" + (f", {iters} iterations" if midpoint else "")
                measured = physics.execute(q)
                planned = arm.backbone(q, n_per_link)[:, index]
                dp = np.linalg.norm(planned - v, axis=1)
                print(f"    planned ({how}): closest {dp.min() * 1e3:5.1f} mm at t = {task.times_s[dp.argmin()]:.2f} s")
                dm = np.linalg.norm(measured[:, index] - v, axis=1)
                off = np.linalg.norm(measured[:, index] - planned, axis=1).max()
                line = (f"    simulated as planned ({how}): closest {dm.min() * 1e3:5.1f} mm "
                        f"at t = {task.times_s[dm.argmin()]:.2f} s; {off * 1e3:.2f} mm at most from the plan")
                if midpoint:
                    line += f"; tip error max {np.linalg.norm(measured[:, -1] - tip, axis=1).max() * 1e3:.2f} mm"
                print(line)


if __name__ == "__main__":
    main()

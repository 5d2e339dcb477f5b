"""How close can the physics arm bring its mid-point to each mid-point via-point while the tip follows the cut?

Run: .venv/bin/python experiments/reach_midpoint.py [--task FILE]

For every time sample of the mid-point task, the mid-point is asked to sit on the via-point while the tip
follows the surgeon's cut (batched nullspace IK, ``ik.solve_within_limits``), once within the kinematic
limits only and once within what the physics arm's chambers hold under the motion's loads
(``PhysicsBackend.limits``, the same limits the experiment's planner uses). Prints, per via-point, the
closest mid-point distance reachable and for how long the mid-point can stay within 1.5x of it: a bound
for what the refinement can reach on that arm (it also has to get there smoothly, in time with the mask).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from stiffflop_mj.backends import PhysicsBackend
from stiffflop_mj.collaborative import prepare_midpoint
from stiffflop_mj.demonstrator import record_demonstration
from stiffflop_mj.ik import solve_within_limits
from stiffflop_mj.kinematics import ContinuumArm
from stiffflop_mj.task import default_task_path, load_task
from stiffflop_mj.transfer import RefinementConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, default=default_task_path("midpoint"), help="mid-point task JSON")
    args = parser.parse_args()
    task = load_task(args.task)
    arm = ContinuumArm()
    s = arm.n_links / 2
    demo = record_demonstration(load_task(default_task_path("tip")), seed=0).demonstration
    _, tip, q_ref = prepare_midpoint(arm, task, demo, RefinementConfig(point_s=s))
    physics = PhysicsBackend(arm, duration_s=task.duration_s)
    dt = task.duration_s / (task.steps - 1)
    index = int(round(s * 10))
    for j, v in enumerate(task.via_points_m):
        target = np.tile(v, (len(tip), 1))
        for name, limits in (("kinematic", lambda q: None), ("physics", physics.limits)):
            q = solve_within_limits(arm, q_ref, tip, limits, points=[(s, target)], iters=10, rounds=1)
            body = arm.backbone(q, 10)
            d = np.linalg.norm(body[:, index] - v, axis=1)
            tip_err = np.linalg.norm(body[:, -1] - tip, axis=1).max()
            near = d <= 1.5 * d.min() + 1e-4
            print(f"via{j + 1} {name:9s}: closest mid-point distance {d.min() * 1e3:5.1f} mm at "
                  f"t = {task.times_s[d.argmin()]:.2f} s; within 1.5x of it for {near.sum() * dt:.2f} s; "
                  f"tip error max {tip_err * 1e3:.2f} mm")  # fmt: skip


if __name__ == "__main__":
    main()

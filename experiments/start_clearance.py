"""How close does the adapted start of each moved task bring the body to the sphere, with and without the keep-out?

Run: .venv/bin/python experiments/start_clearance.py [--seed N] [--tasks NAME ...]

Records the tip task's demonstration (master seed N), learns its mask and initial policy on the analytic
model with the default ``RefinementConfig``, and for each moved task (default generalize_1-3) displaces the
demonstration toward the task's via-points (``adapt.displaced_path``). Prints, for the plain retarget of that
path and for the adapted start (``adapt.adapt_prepared``, which holds the backbone off the sphere where the
plain retarget touches it; both policies pass their motion at the via-points' peaks): the body's surface
distance from the sphere's at its closest sample [mm]
(negative: inside), then the refitted initial policy's steps with the body on the sphere, its via-point
distances [mm] and its learned return.
"""

from __future__ import annotations

import argparse

import numpy as np

from stiffflop_mj.kinematics import ContinuumArm
from stiffflop_mj.transfer.adapt import adapt_prepared, displaced_path, mask_phases
from stiffflop_mj.transfer.backends import KinematicBackend
from stiffflop_mj.transfer.demonstrator import record_demonstration
from stiffflop_mj.transfer.objectives import sphere_clearance_m
from stiffflop_mj.transfer.refinement import RefinementConfig, evaluate_policy, initial_policy, prepare, retarget
from stiffflop_mj.transfer.task import Task, default_task_path, load_task


def _gap_mm(arm: ContinuumArm, q: np.ndarray, task: Task) -> float:
    return 1e3 * float(sphere_clearance_m(arm.backbone(q), task.sphere_center_m, task.sphere_radius_m,
                                          body_radius_m=arm.radius_m).min())  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="master seed of the demonstration (default 0)")
    parser.add_argument("--tasks", nargs="+", default=["generalize_1", "generalize_2", "generalize_3"],
                        help="shipped task names (default generalize_1 generalize_2 generalize_3)")
    args = parser.parse_args(argv)
    try:
        tasks = {name: load_task(default_task_path(name)) for name in args.tasks}
    except (ValueError, OSError) as err:
        parser.error(str(err))
    tip = load_task(default_task_path("tip"))
    config = RefinementConfig(iterations=0)
    arm = ContinuumArm()
    prepared = prepare(arm, tip, record_demonstration(tip, seed=args.seed).demonstration, config, seed=args.seed)
    backend = KinematicBackend(arm, n_per_link=config.n_per_link)
    for name, task in tasks.items():
        path = displaced_path(prepared, task)
        plain_q = retarget(arm, path)[0]
        peaks, _ = mask_phases(prepared.mask, prepared.t_norm, len(task.via_points_m))
        rng = np.random.default_rng([args.seed, 1])
        plain_policy = initial_policy(arm, task, path, config, rng, anchors_t=peaks)[3]
        plain = evaluate_policy(prepared, task, plain_policy, backend, config)[0]
        kept = adapt_prepared(prepared, task, config, seed=args.seed)
        start = evaluate_policy(kept, task, kept.policy0, backend, config)[0]
        for label, q, ev in (("plain", plain_q, plain), ("keep-out", kept.q_retarget, start)):
            via = np.round(ev.via_point_distance_m * 1e3, 1).tolist()
            print(f"{name} {label}: retargeted body {_gap_mm(arm, q, task):.1f} mm from the sphere; start policy "
                  f"{ev.violation_steps} steps on the sphere, via {via} mm, return {ev.ret:.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where does the adapted start of a tip task lose its via-points: retarget, hold-off, range, or policy fit?

Run: .venv/bin/python experiments/start_fit.py [--task FILE ...] [--backend physics] [--seed 0]
[--components K ...]

The adapted start (``--init adapt``, ``transfer.adapt``) is built in stages, and each can move the tip
away from the via-points it was moved onto. Per task (default: the shipped tip and generalize tasks) this
prints, per stage, each via-point's closest distance [mm] from the tip and the body's clearance from the
sphere [mm] (negative: in contact), once on the analytic model, once as the backend commands it
(``backend.project``: clipped to the chambers' range under the motion's loads) and once measured
(``backend.execute``):

- ``displaced``: the retargeted demonstration moved onto the via-points (``adapt.displaced_path``);
- ``held off``: retargeted again with the body kept off the sphere (``retarget.hold_off``);
- ``in range once``: re-solved within the backend's limits in the solver's default rounds, the last one
  without limits (backends with limits only);
- ``in range``: re-solved within the backend's limits until the backend commands it as solved
  (``ik.solve_within_limits``, ``backends.commanded_as_planned``), the motion the policy is fitted to;
- ``policy``: the experiment's initial policy (GMR of the GMM fitted to that motion, K by BIC over
  ``RefinementConfig.policy_components``, its means refitted so that it passes the motion at the
  via-points' peaks, with the keep-out refits of ``transfer.start.initial_policy``).

With ``--components``, also the policy fitted by EM alone with each K given to the ``in range`` motion
(from the same seed), with its BIC: how much a fit without the via-point passes loses.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from stiffflop_mj.experiments.jobs import shared_backend
from stiffflop_mj.experiments.plan import load_demonstration
from stiffflop_mj.experiments.settings import ExperimentSettings
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import solve_within_limits
from stiffflop_mj.learning.gmm import GMM
from stiffflop_mj.learning.policy import GMMPolicy
from stiffflop_mj.transfer.adapt import adapt_prepared, displaced_path
from stiffflop_mj.transfer.backends import Backend, commanded_as_planned
from stiffflop_mj.transfer.coordinates import PolicyCoordinates
from stiffflop_mj.transfer.objectives import sphere_clearance_m
from stiffflop_mj.transfer.refinement import policy_trajectory, prepare, retarget
from stiffflop_mj.transfer.retarget import hold_off, sphere_keep_out
from stiffflop_mj.transfer.task import Task, default_task_path, load_task

DEFAULT_TASKS = ("tip", "generalize_1", "generalize_2", "generalize_3")


def _figures(arm: ContinuumArm, task: Task, tip: np.ndarray, body: np.ndarray) -> str:
    """"via [a, b] clear c": closest via-point distances and the least clearance [mm]."""
    via = np.linalg.norm(tip[:, None, :] - task.via_points_m[None], axis=-1).min(axis=0)
    clear = sphere_clearance_m(body, task.sphere_center_m, task.sphere_radius_m, body_radius_m=arm.radius_m).min()
    return f"via [{', '.join(f'{d * 1e3:4.1f}' for d in via)}] clear {clear * 1e3:5.1f}"


def _line(name: str, arm: ContinuumArm, task: Task, q: np.ndarray, backend: Backend) -> str:
    """One stage: the motion q (T, 3K) on the analytic model, as commanded and as measured."""
    commanded = backend.project(q)
    measured = backend.execute(q)
    return (f"  {name:14s} analytic {_figures(arm, task, arm.forward(q)[0], arm.backbone(q))} | commanded "
            f"{_figures(arm, task, arm.forward(commanded)[0], arm.backbone(commanded))} | measured "
            f"{_figures(arm, task, measured[:, -1], measured)}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", type=Path, action="append", default=None,
                        help="a tip task JSON with the demonstration's number of via-points (repeatable; "
                             "default: the shipped tip and generalize tasks)")  # fmt: skip
    parser.add_argument("--backend", choices=("physics", "pneumatic", "kinematic"), default="physics")
    parser.add_argument("--seed", type=int, default=0, help="master seed of the experiment (default 0)")
    parser.add_argument("--components", type=int, nargs="+", default=[], help="also fit the policy with these K")
    args = parser.parse_args(argv)
    if any(k < 1 for k in args.components):
        parser.error("--components: values must be >= 1")
    paths = args.task or [default_task_path(name) for name in DEFAULT_TASKS]
    try:
        settings = ExperimentSettings("generalize", args.backend, runs=1, iterations=1, seed=args.seed, workers=1,
                                      task_paths=tuple(str(p) for p in paths), video=False, progress=False)  # fmt: skip
    except (OSError, ValueError) as exc:
        parser.error(str(exc))
    config, arm = settings.refinement(), settings.arm()
    demo = load_demonstration(settings, settings.demo_task)
    backend = shared_backend(args.backend, arm, settings.demo_task.duration_s, config.n_per_link,
                             smoothing_s=settings.plan_smoothing_s)  # fmt: skip
    prepared = prepare(arm, settings.demo_task, demo, config, seed=args.seed, backend=backend)
    t = prepared.t_norm
    for path in paths:
        task = load_task(path)
        print(f"{Path(path).name} ({args.backend}, seed {args.seed}; distances in mm)")
        path_m = displaced_path(prepared, task)
        q, _ = retarget(arm, path_m)
        print(_line("displaced", arm, task, q, backend))
        held = hold_off(arm, q, path_m, sphere_keep_out(arm, task))
        q = q if held is None else held
        print(_line("held off", arm, task, q, backend))
        if backend.limits(None) is not None:
            sigma = backend.smoothing_s / (task.duration_s / (len(task.times_s) - 1))
            once = solve_within_limits(arm, q, arm.forward(q)[0], backend.limits, smoothing_samples=sigma)
            print(_line("in range once", arm, task, once, backend))
            q = solve_within_limits(arm, q, arm.forward(q)[0], backend.limits, smoothing_samples=sigma,
                                    settled=lambda x: commanded_as_planned(backend, x))  # fmt: skip
        print(_line("in range", arm, task, q, backend))
        adapted = adapt_prepared(prepared, task, config, seed=args.seed, backend=backend)
        policy0 = adapted.policy0
        print(_line(f"policy (K={policy0.n_components})", arm, task, policy_trajectory(adapted, policy0), backend))
        coords = PolicyCoordinates.make(config.policy_space, arm, q)
        data = np.column_stack([t, coords.from_q(q)])
        for k in args.components:
            gmm = GMM(k, n_init=3, rng=np.random.default_rng(args.seed)).fit(data)
            policy = GMMPolicy.from_gmm(gmm, explore_context=config.explore_time)
            motion = coords.to_q(policy.predict(t))
            print(_line(f"K={k} bic {gmm.bic(data):.0f}", arm, task, motion, backend))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

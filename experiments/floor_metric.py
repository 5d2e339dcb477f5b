"""How unequally do the search parameters move the tip? The metric behind the "motion" exploration floor.

Run: .venv/bin/python experiments/floor_metric.py [--backend B] [--policy-space q|pressure] [--seed S]

Prepares the tip experiment as ``stiffflop experiment tip`` does (same demonstration, retarget and
initial policy) and, per credit group (one GMM component's mean and first axis), prints the singular
values of J_g = d(tip path) / d theta_g on the analytic model (``transfer.point_jacobian``) [m per unit
of theta, over the 3T stacked coordinates of the path] and how evenly a floor spreads the tip's motion
over the directions the tip can move (eigenvalues of the normalized metric >= the ridge): the ratio of
the smallest to the largest tip variance along them, for the isotropic floor and for
``transfer.motion_floor`` (1 = perfectly even).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from stiffflop_mj.experiments.plan import load_demonstration
from stiffflop_mj.experiments.settings import ExperimentSettings
from stiffflop_mj.transfer.backends import BACKENDS, make_backend
from stiffflop_mj.transfer.refinement import POLICY_SPACES, motion_floor, point_jacobian, prepare
from stiffflop_mj.transfer.task import default_task_path, load_task


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=BACKENDS, default="physics", help="whose limits shape the retarget")
    parser.add_argument("--policy-space", choices=POLICY_SPACES, default=None, help="default: the experiment's")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    settings = ExperimentSettings("tip", args.backend, 1, 1, args.seed, 1, policy_space=args.policy_space)
    task = load_task(default_task_path("tip"))
    arm = settings.arm()
    config = dataclasses.replace(settings.refinement(), floor_shape="motion")
    backend = make_backend(args.backend, arm, duration_s=task.duration_s)
    prepared = prepare(arm, task, load_demonstration(settings, task), config, seed=args.seed, backend=backend)
    J = point_jacobian(prepared, config)
    floor = motion_floor(prepared, config)
    groups = prepared.policy0.component_of_theta()
    print(f"tip, {args.backend} retarget, policy over {config.policy_space}: {groups.max() + 1} groups of "
          f"{np.sum(groups == 0)} parameters, ridge {config.floor_ridge}")  # fmt: skip
    for g in range(groups.max() + 1):
        ix = np.flatnonzero(groups == g)
        sv = np.linalg.svd(J[:, ix], compute_uv=False)
        metric = J[:, ix].T @ J[:, ix]
        metric /= np.trace(metric) / ix.size
        m, V = np.linalg.eigh(metric)
        seen = m >= config.floor_ridge
        motion = np.einsum("pk,pq,qk->k", V, floor[np.ix_(ix, ix)], V)[seen] * m[seen]
        print(f"group {g}: singular values [m/unit] {np.array2string(sv[:8], precision=3)} ...; "
              f"{seen.sum()} directions seen, tip variance spread min/max: isotropic "
              f"{m[seen].min() / m[seen].max():.3f}, motion {motion.min() / motion.max():.3f}")  # fmt: skip


if __name__ == "__main__":
    main()

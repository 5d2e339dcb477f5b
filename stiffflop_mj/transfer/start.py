"""The initial policy of a skill transfer (paper §3): the demonstration's path retargeted to the soft arm,
re-solved within what the backend holds, optionally with the body held off the task's sphere, and the GMM
Omega^q fitted to it (``refinement.prepare`` and ``adapt.adapt_prepared`` start from it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import solve_within_limits
from stiffflop_mj.kinematics.tasks import KeepOutTask
from stiffflop_mj.learning.gmm import select_n_components
from stiffflop_mj.learning.policy import GMMPolicy
from stiffflop_mj.transfer.backends import Backend, commanded_as_planned
from stiffflop_mj.transfer.coordinates import PolicyCoordinates
from stiffflop_mj.transfer.objectives import sphere_clearance_m
from stiffflop_mj.transfer.retarget import hold_off, retarget, sphere_keep_out
from stiffflop_mj.transfer.task import Task

if TYPE_CHECKING:
    from stiffflop_mj.transfer.refinement import RefinementConfig

Array = NDArray[np.float64]

__all__ = ["KEEP_OUT_FITS", "fit_policy", "initial_policy"]

KEEP_OUT_FITS = 4  # fits of a kept-out start at most: its margin widened by the shortfall, then bisected


def fit_policy(t_norm: Array, outputs: Array, config: RefinementConfig, rng: np.random.Generator) -> GMMPolicy:
    """The initial policy: a GMM on [t / duration, outputs (T, D)] with K^q by BIC (paper §3)."""
    candidates = [k for k in config.policy_components if k <= len(t_norm)]
    gmm = select_n_components(np.column_stack([t_norm, outputs]), candidates, rng=rng)
    return GMMPolicy.from_gmm(gmm, explore_context=config.explore_time)


def initial_policy(
    arm: ContinuumArm,
    task: Task,
    path_m: Array,
    config: RefinementConfig,
    rng: np.random.Generator,
    *,
    backend: Backend | None = None,
    keep_out: bool = False,
    anchors_t: ArrayLike = (),
) -> tuple[Array, Array, PolicyCoordinates, GMMPolicy]:
    """Retarget a tip path (T, 3) and fit the initial policy to it (see ``refinement.prepare``).

    With ``keep_out``, the body's surface is held off the task's sphere: the path is retargeted with the
    backbone outside the sphere inflated by the arm's radius (``retarget.hold_off``), and re-solved within
    the backend's limits until the backend commands it as solved (``backends.commanded_as_planned``). The
    fitted policy's motion can still put the body on the sphere (GMR smooths the detour), so the keep-out's
    margin is searched (:func:`_kept_out_start`): of the fits whose commanded body is clear, the start is
    the one nearest the via-point passes. ``anchors_t`` (t / duration) are times where the policy's GMR
    must pass the motion it is fitted to (``GMMPolicy.with_readout_fit``; the adapted start's via-point
    passes). Returns q (T, 3K) [m], the tip error (T,) [m], the policy's coordinates and the policy."""
    q, err = retarget(arm, path_m)
    t_norm = task.times_s / task.duration_s
    anchors = np.array([np.argmin(np.abs(t_norm - a)) for a in np.ravel(np.asarray(anchors_t, dtype=float))], dtype=int)
    if not keep_out:
        return _fit_start(arm, task, path_m, q, err, None, config, rng, backend, anchors)
    return _kept_out_start(arm, task, path_m, q, err, config, rng, backend, anchors)


def _kept_out_start(arm: ContinuumArm, task: Task, path_m: Array, q: Array, err: Array, config: RefinementConfig,
                    rng: np.random.Generator, backend: Backend | None, anchors: NDArray[np.int_],
                    ) -> tuple[Array, Array, PolicyCoordinates, GMMPolicy]:  # fmt: skip
    """The kept-out start (:func:`initial_policy`): up to ``KEEP_OUT_FITS`` fits, each with the next draws of
    ``rng``. The keep-out's margin is widened by the last fit's shortfall while no fit's commanded body is
    clear of the sphere, then bisected between the widest margin that touched and the narrowest that
    cleared. Returns, of the clear fits, the one whose commanded tip misses the path least at ``anchors``
    (summed; the via-point passes), the narrower margin on a tie; if none is clear, the one least on the
    sphere."""
    t_norm = task.times_s / task.duration_s
    extra_m, touching_m, narrowest_m = 0.0, None, None
    best: tuple[float, Any] | None = None
    clear: tuple[float, float, Any] | None = None
    for _ in range(KEEP_OUT_FITS):
        start = _fit_start(arm, task, path_m, q, err, sphere_keep_out(arm, task, extra_m=extra_m), config,
                           rng, backend, anchors)  # fmt: skip
        motion = start[2].to_q(start[3].predict(t_norm))
        commanded = motion if backend is None else backend.project(motion)
        gap_m = float(sphere_clearance_m(arm.backbone(commanded), task.sphere_center_m, task.sphere_radius_m,
                                         body_radius_m=arm.radius_m).min())  # fmt: skip
        if best is None or gap_m > best[0]:
            best = (gap_m, start)
        if gap_m >= 0.0:
            miss_m = float(np.linalg.norm(arm.forward(commanded[anchors])[0] - path_m[anchors], axis=-1).sum())
            if clear is None or (miss_m, extra_m) < clear[:2]:
                clear = (miss_m, extra_m, start)
            narrowest_m = extra_m if narrowest_m is None else min(narrowest_m, extra_m)
            if touching_m is None:  # the plain margin cleared: nothing narrower to try
                break
        else:
            touching_m = extra_m
        extra_m = extra_m - gap_m if narrowest_m is None else 0.5 * (touching_m + narrowest_m)
    assert best is not None
    return clear[2] if clear is not None else best[1]


def _fit_start(
    arm: ContinuumArm,
    task: Task,
    path_m: Array,
    q: Array,
    err: Array,
    keep_out: KeepOutTask | None,
    config: RefinementConfig,
    rng: np.random.Generator,
    backend: Backend | None,
    anchors: NDArray[np.int_],
) -> tuple[Array, Array, PolicyCoordinates, GMMPolicy]:
    """The retargeted q (T, 3K) held out of ``keep_out`` where it enters it (and then until the backend
    commands it as solved), re-solved within the backend's limits, and the policy fitted to it, through
    the samples ``anchors`` (:func:`initial_policy`'s returns)."""
    tip = path_m  # what the tip follows within the backend's limits: the path as the body's clearance leaves it
    held = hold_off(arm, q, path_m, keep_out) if keep_out is not None else None
    if held is not None:
        q, tip = held, arm.forward(held)[0]
        err = np.linalg.norm(tip - path_m, axis=-1)
    if backend is not None and backend.limits(None) is not None:
        sigma = backend.smoothing_s / (task.duration_s / (len(task.times_s) - 1))
        settled = (lambda x: commanded_as_planned(backend, x)) if keep_out is not None else None
        q = solve_within_limits(arm, q, tip, backend.limits, smoothing_samples=sigma, settled=settled)
        err = np.linalg.norm(arm.forward(q)[0] - path_m, axis=-1)
    coords = PolicyCoordinates.make(config.policy_space, arm, q)
    t_norm, outputs = task.times_s / task.duration_s, coords.from_q(q)
    policy0 = fit_policy(t_norm, outputs, config, rng)
    if anchors.size:
        policy0 = policy0.with_readout_fit(t_norm, outputs, exact_at=anchors)
    return q, err, coords, policy0

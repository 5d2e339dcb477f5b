"""A start that moves with the task: the initial policy adapted to where the task's via-points are.

The mask says *when* each candidate matters; the task says *where* it is. For the demonstration's task or
a variant of it (the same candidates, moved), the retargeted demonstration is displaced toward each
relevant via-point around the time its mask is active, from where the demonstration was then,
re-solved within what the backend can hold, and the initial policy refitted to it. On the
demonstration's own task that corrects the demonstration's misses (a demonstration that passed a
via-point 20 mm away starts on it); on a variant it also carries the move. Nothing else changes: the
mask, the candidates and the refinement are those learned from the demonstration. ``--init demo`` keeps
the paper's start, the retargeted demonstration as it is.

The displacement is a sum of Gaussian bumps in time, one per relevant via-point j, centred at the peak
t_j of its mask column and as wide as that column's activation (its half-maximum width), plus two nodes
that hold the motion's start and end where they were; the bumps' weights are solved so that at t_j the
displaced demonstration is exactly on the via-point v_j.

The sphere's mask is active throughout, so the adapted start also keeps the body's surface off it where
the displaced motion would put it there: the displaced path is retargeted with the backbone held
outside the sphere inflated by the arm's radius and the tip in that task's nullspace
(``retarget.hold_off``); a motion that stays clear of the sphere is retargeted as before. The motion is
re-solved within the backend's limits until the backend commands it as solved, and the policy refitted
to it passes it exactly at the via-points' peaks (``GMMPolicy.with_readout_fit``: EM alone, with the K
that BIC picks, smooths a brief pass 5-25 mm off the via-point). The refitted policy is checked too:
while the motion the backend commands for it puts the body on the sphere, the start is fitted again
with a wider margin, and once a fit clears, the margin is bisected (``transfer.start``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.transfer.backends import Backend
from stiffflop_mj.transfer.refinement import Prepared, RefinementConfig, initial_policy, motion_floor
from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = ["INITS", "adapt_prepared", "displaced_onto", "displaced_path", "mask_phases", "start_displacement"]

INITS = ("adapt", "demo")  # the adapted start (default) and the paper's: the retargeted demonstration as it is


def _half_max_width(t: Array, col: Array, k: int) -> float:
    """Width of the run of samples around index k where col >= col[k] / 2, its ends interpolated linearly."""
    half = 0.5 * col[k]
    lo, hi = k, k
    while lo > 0 and col[lo - 1] >= half:
        lo -= 1
    while hi < len(col) - 1 and col[hi + 1] >= half:
        hi += 1
    left = t[lo] if lo == 0 else np.interp(half, [col[lo - 1], col[lo]], [t[lo - 1], t[lo]])
    right = t[hi] if hi == len(col) - 1 else np.interp(half, [col[hi + 1], col[hi]], [t[hi + 1], t[hi]])
    return float(right - left)


def mask_phases(mask: Array, t_norm: Array, n_via: int) -> tuple[Array, Array]:
    """When each relevant via-point's mask is active: the peak time and the std of a Gaussian as wide as
    the column's half-maximum width above its baseline (in t / duration). mask (T, J), t_norm (T,) ->
    ((n_via,), (n_via,))."""
    peaks, widths = np.empty(n_via), np.empty(n_via)
    dt = float(np.mean(np.diff(t_norm)))
    for j in range(n_via):
        col = mask[:, j] - mask[:, j].min()
        k = int(np.argmax(col))
        peaks[j] = t_norm[k]
        fwhm = max(_half_max_width(t_norm, col, k), dt) if col[k] > 0 else 0.1  # flat: a tenth of the motion
        widths[j] = fwhm / (2.0 * np.sqrt(2.0 * np.log(2.0)))
    return peaks, widths


def start_displacement(t_norm: Array, peaks: Array, widths: Array, moves_m: Array) -> Array:
    """The displacement (T, 3) [m] that is ``moves_m[j]`` at ``peaks[j]``, 0 at the start and the end, and
    a sum of Gaussian bumps of std ``widths`` (the ends' bumps take their nearest via-point's width)."""
    nodes = np.concatenate([[t_norm[0]], peaks, [t_norm[-1]]])
    sig = np.concatenate([[widths[np.argmin(peaks)]], widths, [widths[np.argmax(peaks)]]])
    values = np.vstack([np.zeros(3), moves_m, np.zeros(3)])
    phi = np.exp(-0.5 * ((nodes[:, None] - nodes[None, :]) / sig[None, :]) ** 2)
    weights = np.linalg.lstsq(phi, values, rcond=None)[0]
    basis = np.exp(-0.5 * ((t_norm[:, None] - nodes[None, :]) / sig[None, :]) ** 2)
    return basis @ weights


def displaced_onto(path_m: Array, mask: Array, t_norm: Array, via_points_m: Array) -> Array:
    """A path (T, 3) [m] displaced onto each via-point (J, 3) at the peak of its mask column (mask (T, >= J),
    t_norm (T,)), from where the path was then, around that time as wide as the column is active."""
    peaks, widths = mask_phases(mask, t_norm, len(via_points_m))
    at_peaks = np.array([np.interp(p, t_norm, path_m[:, d]) for d in range(3) for p in peaks])
    moves = via_points_m - at_peaks.reshape(3, -1).T  # from where the path was then
    return path_m + start_displacement(t_norm, peaks, widths, moves)


def displaced_path(prepared: Prepared, task: Task) -> Array:
    """The demonstration's tip path (T, 3) [m] displaced toward each of ``task``'s via-points around the
    time its mask is active (module docstring)."""
    return displaced_onto(prepared.demo_path_m, prepared.mask, prepared.t_norm, task.via_points_m)


def adapt_prepared(
    prepared: Prepared,
    task: Task,
    config: RefinementConfig,
    *,
    seed: int = 0,
    backend: Backend | None = None,
) -> Prepared:
    """The preparation for ``task`` (``prepared.task`` itself or a variant of it): the initial policy
    refitted to the displaced demonstration (module docstring)."""
    demo_task = prepared.task
    if task.via_points_m.shape != demo_task.via_points_m.shape:
        raise ValueError(f"adapt: the task has {len(task.via_points_m)} via-points, the demonstration's "
                         f"{len(demo_task.via_points_m)}")  # fmt: skip
    path = displaced_path(prepared, task)
    rng = np.random.default_rng([seed, 1])
    peaks, _ = mask_phases(prepared.mask, prepared.t_norm, len(task.via_points_m))
    q, err, coords, policy0 = initial_policy(prepared.arm, task, path, config, rng, backend=backend, keep_out=True,
                                             anchors_t=peaks)  # fmt: skip
    adapted = replace(prepared, task=task, q_retarget=q, retarget_error_m=err, policy0=policy0,
                      coordinates=coords, paper_start=prepared.paper_start or prepared, floors={})  # fmt: skip
    if config.floor_shape == "motion":
        motion_floor(adapted, config)
    return adapted

"""The demonstration on the soft arm: rescaled to it and retargeted by IK (paper §4's W with a fixed tip
axis), with the body optionally held off the task's sphere (``kinematics.tasks.KeepOutTask``)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import TipTask, solve_position, track
from stiffflop_mj.kinematics.tasks import KeepOutTask
from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = ["demo_path", "hold_off", "retarget", "sphere_keep_out"]


def retarget(arm: ContinuumArm, path_m: Array, *, direction: Array | None = None) -> tuple[Array, Array]:
    """Least-squares IK of a tip path (T, 3) with a fixed tip axis (default the base e3).

    Returns q (T, 3K) and the tip position error (T,) [m]; unreachable parts are matched in the
    least-squares sense (damped, within the arm's limits).
    """
    axis = np.array([0.0, 0.0, 1.0]) if direction is None else np.asarray(direction, dtype=float)
    try:
        q0 = solve_position(arm, path_m[0], direction=axis, tol_m=1e-6 * arm.length_m)
    except Exception:  # noqa: BLE001 - an unreachable start is matched in the least-squares sense below
        q0 = arm.rest_q()
    q = track(arm, q0, [TipTask(path_m, directions=axis)], iters_per_step=4).q
    return q, np.linalg.norm(arm.forward(q)[0] - path_m, axis=-1)


def hold_off(arm: ContinuumArm, q: Array, path_m: Array, keep_out: KeepOutTask) -> Array | None:
    """A retargeted motion q (T, 3K) of the tip path (T, 3) tracked again with its backbone outside the
    ``keep_out`` ball, or None if its backbone never comes within the ball's margin (q is then kept).

    The re-tracking starts from q's first shape with the ball first and the tip's position (axis free) in
    its nullspace, on the path moved radially out of the ball's zone where it comes closer."""
    if min(keep_out.clearance_m(arm, qn) for qn in q) >= keep_out.margin_m:
        return None
    return track(arm, q[0], [keep_out, TipTask(keep_out.outside(path_m))], iters_per_step=4).q


def demo_path(arm: ContinuumArm, task: Task, demo: Demonstration) -> Array:
    """The demonstration rescaled to the arm (ratio of arm lengths) at the task's sample times: (T, 3) [m].

    The demonstration's own time span is mapped onto the task's duration."""
    t_demo = demo.t[0] + (task.times_s / task.duration_s) * demo.duration_s
    return Demonstration(demo.t, demo.rescaled(arm.length_m)).resampled(t_demo)


def sphere_keep_out(arm: ContinuumArm, task: Task, *, extra_m: float = 0.0) -> KeepOutTask:
    """The ball the backbone keeps out of so that the body's surface stays off the task's sphere: the
    sphere inflated by the arm's radius, with a margin of one tenth of the arm's radius plus ``extra_m``
    [m] (its zone as much wider)."""
    return KeepOutTask(task.sphere_center_m, task.sphere_radius_m + arm.radius_m,
                       margin_m=0.1 * arm.radius_m + extra_m, zone_m=0.2 * arm.radius_m + extra_m)  # fmt: skip

"""A logged session executed on the MuJoCo arm and scored like the kinematic one (``stiffflop teleop --physics``).

The links' part q[6:] of every logged step is tracked by the ``ShapeController`` (``physics.execute``:
feedforward of gravity, damping and inertial loads, plus feedback), in the arm's base frame; the base
motion (eta0, Q0) is taken as executed exactly (a rigid robot holds the base outside the patient). The
physics backbone is mapped to the task frame with the logged base pose.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stiffflop_mj.kinematics.link import euler_to_matrix
from stiffflop_mj.physics.control import execute
from stiffflop_mj.teleop.controller import arm_params
from stiffflop_mj.teleop.session import SessionLog

__all__ = ["physics_check", "physics_line"]


def _error_stats(a_m: np.ndarray, b_m: np.ndarray) -> dict[str, float]:
    d = np.linalg.norm(a_m - b_m, axis=1)
    return {"mean": float(np.mean(d)), "max": float(np.max(d))}


def physics_check(log: SessionLog, *, n_bodies: int = 10, gravity: bool = True) -> dict[str, Any]:
    """Execute the session's link motion on the MuJoCo arm and measure the same things on the physics.

    Returns {"tip_error_m": {"mean", "max"} (vs the target), "tip_vs_kinematic_m": {"mean", "max"},
    "trocar_error_m_max", "sphere_clearance_m_min", "via_distance_m_max" (one per via-point, from its
    mark on)} [m].
    """
    p = log.params
    if log.n_steps < 2:
        raise ValueError("log: need at least 2 steps for a physics check")
    params = arm_params(p, n_bodies=n_bodies, gravity=gravity)
    n_per_link = 4 * p.n_search
    body_local = execute(params, log.q[:, 6:], float(log.t_s[-1] - log.t_s[0]), n_per_link=n_per_link)
    R0 = euler_to_matrix(log.q[:, :3])
    body = log.q[:, None, 3:6] + np.einsum("tij,tnj->tni", R0, body_local)
    tip = body[:, -1]
    port = np.asarray(p.port_m)
    out: dict[str, Any] = {
        "tip_error_m": _error_stats(tip, log.target_m),
        "tip_vs_kinematic_m": _error_stats(tip, log.tip_m),
        "trocar_error_m_max": float(np.max(np.min(np.linalg.norm(body - port, axis=-1), axis=1))),
        "sphere_clearance_m_min": math.inf,
        "via_distance_m_max": [],
    }
    if p.has_sphere:
        d = np.linalg.norm(body - np.asarray(p.sphere_center_m), axis=-1).min(axis=1)
        out["sphere_clearance_m_min"] = float(d.min() - float(p.sphere_radius_m))  # type: ignore[arg-type]
    for v, tm in zip(log.via_points_m, log.marks_t_s, strict=True):
        after = log.t_s >= (tm if math.isfinite(tm) else -math.inf)
        d = np.linalg.norm(body[after] - v, axis=-1).min(axis=1)
        out["via_distance_m_max"].append(float(d.max()))
    return out


def physics_line(check: dict[str, Any]) -> str:
    """One-line summary of ``physics_check`` in mm."""
    via = ", ".join(f"{1e3 * d:.2f}" for d in check["via_distance_m_max"]) or "none"
    clear = check["sphere_clearance_m_min"]
    return (
        f"tip error mean {1e3 * check['tip_error_m']['mean']:.2f} max {1e3 * check['tip_error_m']['max']:.2f} mm "
        f"(vs kinematic: max {1e3 * check['tip_vs_kinematic_m']['max']:.2f} mm); trocar error max "
        f"{1e3 * check['trocar_error_m_max']:.2f} mm; sphere clearance min "
        f"{'no sphere' if not math.isfinite(clear) else f'{1e3 * clear:.1f} mm'}; via-point body distance max "
        f"[{via}] mm"
    )

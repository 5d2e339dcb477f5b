"""Physics versus kinematics: drive the MuJoCo arm to target internal variables and compare with the model.

For every target q (given, or drawn by ``random_configurations``) the arm is driven there open-loop
(feedforward pressures only, then settled) and closed-loop (``ShapeController.drive``), and compared with
the analytic model: tip error and backbone deviation (largest distance between simulated and analytic backbone points
at equal arc-length fractions, after the closed loop), all in percent of the total rest length K L0.

Random configurations are drawn uniformly in *pressure* space, p ~ U[margin, 1 - margin] p_max per
chamber, mapped to shapes by the analytic statics without gravity (so every one is kinematically feasible:
L0 <= L <= 1.8 L0, bend <= 180 deg); with gravity on, configurations whose gravity-compensated
feedforward pressures leave [0.1, 0.9] p_max are redrawn: the arm could not hold them (the projected
gravity load of the feedforward underestimates the true one by up to ~15 %, hence the margin).

Reachability is reported from what the closed loop did, not from the feedforward alone: a configuration is
``reachable`` when the closed loop holds it (``ShapeController.drive`` converged to its tolerance, 0.05 %
of K L0 on every segment end, with the arm at rest). Otherwise ``reason`` names why: the chambers whose
final pressure sits at a bound (``seg2/chamber3 at p_max``), the chambers whose feedforward pressure is
outside [0, p_max] (``feedforward needs -1.2 kPa``), that the arm is unstable at the shape without
feedback (it buckles under gravity: no integral gain keeps the loop stable, ``physics.stability``), or that
the arm did not settle in time. The feedforward's own verdict is kept as ``feedforward_in_range``.
The closed loop's integral gain is ``physics.stability``'s at each target (``integral_gain_per_s`` per
row): with more segments the arm's slowest modes are slower and less damped, and a fixed gain that holds
three segments sets four swaying.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.control import DriveResult, ShapeController, q_from_shape, shape_from_q
from stiffflop_mj.physics.sim import Simulation

__all__ = ["evaluate", "random_configurations"]

Array = NDArray[np.float64]


def random_configurations(params: ArmParams, n: int, rng: np.random.Generator, *, margin: float = 0.05,
                          controller: ShapeController | None = None, reach_margin: float = 0.1,
                          max_tries: int = 1000) -> Array:
    """n random reachable targets q (n, 3K) [m], uniform in pressure space (module docstring).

    With a model-based ``controller`` (gravity), a draw is kept only if its feedforward pressures lie in
    [reach_margin, 1 - reach_margin] p_max.
    """
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not 0.0 <= margin < 0.5:
        raise ValueError(f"margin must lie in [0, 0.5), got {margin!r}")
    C = params.chamber_matrix()
    S = np.array([params.bend_stiffness_nm_per_rad, params.bend_stiffness_nm_per_rad,
                  params.axial_stiffness_n_per_m])
    out = np.empty((n, 3 * params.n_segments))
    for i in range(n):
        for _ in range(max_tries):
            p = rng.uniform(margin, 1.0 - margin, (params.n_segments, 3)) * params.p_max_pa
            q = q_from_shape((p @ C.T) / S, params.rest_length_m)
            if controller is None or controller.reachable(q, margin=reach_margin):
                break
        else:
            raise ValueError(f"no reachable configuration found in {max_tries} draws (gravity too strong?)")
        out[i] = q
    return out


def _saturation(params: ArmParams, ff_raw: Array, res: DriveResult, tip_pct: float) -> str | None:
    """Why a configuration is not held (module docstring), or None when it is."""
    if res.converged:
        return None
    final = res.pressures_pa
    p_max = params.p_max_pa
    reasons = []
    for (i, j), p in np.ndenumerate(final):
        name = f"seg{i + 1}/chamber{j + 1}"
        bound = "p_max" if p >= p_max * (1 - 1e-6) else "0" if p <= 1e-6 * p_max else None
        need = ff_raw[i, j]
        needs = f", feedforward needs {need / 1e3:.1f} kPa" if not 0.0 <= need <= p_max else ""
        if bound is not None:
            reasons.append(f"{name} at {bound}{needs}")
        elif needs:
            reasons.append(f"{name}{needs}")
    if not reasons and res.integral_gain_per_s == 0:
        why = " (it buckles under gravity)" if params.gravity else ""
        return (f"unstable at this shape without feedback{why}, which integral feedback cannot hold "
                f"(tip {tip_pct:.2f} % of K L0 away after {res.time_s:.3g} s)")
    if not reasons:
        return f"not settled within {res.time_s:.3g} s (tip {tip_pct:.2f} % of K L0 away, no chamber saturated)"
    return "; ".join(reasons)


def _tip_error(arm: ContinuumArm, q: Array, tip: Array) -> float:
    return float(np.linalg.norm(tip - arm.forward(q)[0]))


def _backbone_deviation(arm: ContinuumArm, q: Array, backbone: Array, n_per_link: int) -> float:
    return float(np.max(np.linalg.norm(backbone - arm.backbone(q, n_per_link), axis=-1)))


def evaluate(q_targets: Array, *, params: ArmParams, n_per_link: int = 20, settle_max_s: float = 3.0,
             drive_max_s: float | None = None, progress: Any = None) -> dict[str, Any]:
    """Open- and closed-loop consistency of the physics arm with the analytic model for targets (M, 3K) [m].

    Returns the JSON-ready report (module docstring); errors in percent of K L0.
    """
    q_targets = np.asarray(q_targets, dtype=np.float64)
    K = params.n_segments
    if q_targets.ndim != 2 or q_targets.shape[1] != 3 * K or q_targets.shape[0] < 1:
        raise ValueError(f"configs: expected shape (M >= 1, {3 * K}), got {q_targets.shape}")
    if not np.all(np.isfinite(q_targets)):
        raise ValueError("configs: contains NaN or inf")
    arm = params.arm
    feasible = arm.feasible(q_targets)
    if not np.all(feasible):
        bad = np.flatnonzero(~feasible)[:5].tolist()
        raise ValueError(f"configs: rows {bad} are not kinematically feasible (length in [L0, 1.8 L0], "
                         f"bend <= {math.degrees(params.max_bend_rad):.0f} deg)")
    sim = Simulation(params=params)
    ctrl = ShapeController(sim)
    scale = 100.0 / params.arm_length_m
    Cinv = np.linalg.inv(params.chamber_matrix())
    rows: list[dict[str, Any]] = []
    for m, q in enumerate(q_targets):
        sim.reset()
        ctrl.reset()
        sim.set_pressures(ctrl.feedforward(q))
        settled = sim.settle(max_time_s=settle_max_s)
        open_tip = _tip_error(arm, q, sim.tip()) * scale
        open_bb = _backbone_deviation(arm, q, sim.backbone(n_per_link), n_per_link) * scale
        res = ctrl.drive(sim, q, max_time_s=drive_max_s)
        closed_tip = _tip_error(arm, q, sim.tip()) * scale
        closed_bb = _backbone_deviation(arm, q, sim.backbone(n_per_link), n_per_link) * scale
        ff_raw = ctrl.load(shape_from_q(q, params.rest_length_m)) @ Cinv.T
        reason = _saturation(params, ff_raw, res, closed_tip)
        rows.append({
            "index": m,
            "q_over_L0": (q / params.rest_length_m).round(6).tolist(),
            "reachable": reason is None,
            "reason": reason,
            "feedforward_in_range": ctrl.reachable(q),
            "open_loop_settled": settled,
            "open_loop_tip_error_pct": open_tip,
            "open_loop_backbone_deviation_pct": open_bb,
            "closed_loop_converged": res.converged,
            "closed_loop_time_s": res.time_s,
            "integral_gain_per_s": res.integral_gain_per_s,
            "closed_loop_tip_error_pct": closed_tip,
            "backbone_deviation_pct": closed_bb,
            "pressures_kpa": (res.pressures_pa / 1e3).round(3).tolist(),
        })
        if progress is not None:
            progress(rows[-1])

    def stats(key: str, only_reachable: bool = False) -> dict[str, float] | None:
        v = np.array([r[key] for r in rows if r["reachable"] or not only_reachable])
        return {"mean": float(v.mean()), "max": float(v.max())} if v.size else None

    return {
        "n_links": K,
        "n_bodies": params.n_bodies,
        "rest_length_m": params.rest_length_m,
        "arm_length_m": params.arm_length_m,
        "gravity": params.gravity,
        "timestep_s": params.timestep_s,
        "mujoco_version": mujoco.__version__,
        "configs": len(rows),
        "open_loop_tip_error_pct": stats("open_loop_tip_error_pct"),
        "closed_loop_tip_error_pct": stats("closed_loop_tip_error_pct"),
        "backbone_deviation_pct": stats("backbone_deviation_pct"),
        "open_loop_backbone_deviation_pct": stats("open_loop_backbone_deviation_pct"),
        "closed_loop_converged": int(sum(r["closed_loop_converged"] for r in rows)),
        "reachable": int(sum(r["reachable"] for r in rows)),
        "feedforward_in_range": int(sum(r["feedforward_in_range"] for r in rows)),
        "reachable_open_loop_tip_error_pct": stats("open_loop_tip_error_pct", True),
        "reachable_closed_loop_tip_error_pct": stats("closed_loop_tip_error_pct", True),
        "not_reachable": [{"index": r["index"], "reason": r["reason"]} for r in rows if not r["reachable"]],
        "per_config": rows,
    }

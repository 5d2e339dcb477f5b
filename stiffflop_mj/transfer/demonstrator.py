"""The recording: the simulated hand moves the demonstrator along its path; the end-effector is sampled.

The hand's path (``reference_path.build_reference_path``) is built from the task geometry in the soft
arm's frame, then scaled up to the demonstrator (``demonstrator_arm.DemonstratorArm``) by the ratio of the
two arms' lengths. The recording is in the demonstrator's frame relative to its task origin (the point the
soft arm's base maps to), axes parallel to the soft arm's base frame, and states the demonstrator's arm
length, so that a reader recovers soft-arm coordinates by multiplying by soft_arm_length /
demonstrator_length (``Demonstration.rescaled``).

At that scale the path spans most of a metre, a large part of the WAM's workspace, so where the task sits
in front of the robot matters: a geometric pre-selection (``placement_candidates``: wrist distance from
the shoulder, clear of the yaw axis and of the shoulder-pitch limit) proposes a few origins, a kinematic
rehearsal of the path from each (``rehearse``) keeps the one that stays farthest from singularities and
joint limits. With it the end-effector tracks the hand's path to ~1-5 mm (demonstrator scale) on tasks of
the tip experiment's size.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.demonstrator_arm import (
    EE_SITE,
    NOMINAL_Q_RAD,
    DemonstratorArm,
    HandImpedance,
    build_demonstrator_spec,
)
from stiffflop_mj.transfer.objectives import inside_sphere
from stiffflop_mj.transfer.reference_path import PathStyle, ReferencePath, build_reference_path
from stiffflop_mj.transfer.task import Task

__all__ = [
    "DemonstratorDidNotReach",
    "DemonstratorDiverged",
    "DemonstratorResult",
    "closest_approaches",
    "placement_candidates",
    "record_demonstration",
    "rehearse",
    "sphere_incursion",
    "summarize",
]

Array = NDArray[np.float64]

_DEFAULT_ARM, _DEFAULT_HAND, _DEFAULT_STYLE = DemonstratorArm(), HandImpedance(), PathStyle()  # frozen
_T = TypeVar("_T")
MAX_TRACKING_FRACTION = 0.10  # tracking error max beyond which a recording is refused, of the arm length


class DemonstratorDiverged(ValueError):
    """The demonstrator's simulation produced non-finite states."""

    def __init__(self, time_s: float) -> None:
        super().__init__(f"demonstrator simulation diverged at t = {time_s:.3f} s")
        self.time_s = time_s


class DemonstratorDidNotReach(ValueError):
    """The demonstrator's IK could not place the end-effector at the start of the path."""

    def __init__(self, residual_m: float) -> None:
        super().__init__(f"the demonstrator cannot put its tool on the start of the task's path from any of the "
                         f"places it tries for the task (residual {residual_m:.3g} m): the path, via-points "
                         "included, does not fit in its workspace")
        self.residual_m = residual_m


@dataclass(frozen=True, eq=False)
class DemonstratorResult:
    """A recorded demonstration and how it was made.

    demonstration: samples at the task's times, demonstrator frame relative to the task origin [m];
    reference_m: (N, 3) the hand's path at the same times and scale; scale: demonstrator / soft-arm length;
    task_origin_m: (3,) where the soft arm's base maps to, in the demonstrator's base frame;
    tracking_error_max_m / tracking_error_rms_m: end-effector vs hand path over every simulation step;
    q: (N, 7) joint angles [rad] at the sample times; path: the hand's path (soft-arm frame and scale).
    """

    demonstration: Demonstration
    reference_m: Array
    scale: float
    task_origin_m: Array
    tracking_error_max_m: float
    tracking_error_rms_m: float
    q: Array
    path: ReferencePath


def _ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    site: int,
    target: Array,
    q0: Array,
    *,
    posture_iters: int = 200,
    iters: int = 2000,
    tol_m: float = 1e-7,
) -> tuple[Array, float]:
    """Damped least-squares position IK -> (q, residual [m]).

    The first ``posture_iters`` steps also pull toward q0 in the nullspace (so the redundant joints settle
    near the preferred posture, away from the shoulder singularity); the rest refine the position only.
    """
    q = q0.copy()
    jacp = np.zeros((3, model.nv))
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    err = np.inf
    for it in range(iters):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        e = target - data.site_xpos[site]
        err = float(np.linalg.norm(e))
        if err < tol_m and it >= posture_iters:
            break
        mujoco.mj_jacSite(model, data, jacp, None, site)
        JJt = jacp @ jacp.T + 1e-4 * np.eye(3)
        dq = jacp.T @ np.linalg.solve(JJt, e)
        if it < posture_iters:
            null = np.eye(model.nv) - jacp.T @ np.linalg.solve(JJt, jacp)
            dq += null @ (0.1 * (q0 - q))
        q = np.clip(q + dq, lo + 1e-3, hi - 1e-3)
    return q, err


def placement_candidates(
    path_m: Array, arm: DemonstratorArm, *, tool_dir_m: Array, band: float = 0.7, count: int = 12
) -> Array:
    """Candidate task origins in the demonstrator's base frame, best first by a geometric cost: (C, 3) [m].

    path_m: (M, 3) the hand's path at demonstrator scale, relative to the origin. The wrist centre
    (end-effector minus tool_dir_m, the wrist-to-tool-tip vector of the nominal posture) should stay inside
    the reach R of upper arm + forearm without stretching out (singular), away from the shoulder (where
    the elbow folds onto its limit), at least 0.35 R from the shoulder-yaw axis (singular) and no lower
    than ~27 degrees below the shoulder (the shoulder-pitch limit). The cost is the worst deviation of
    the wrist distance from ``band`` R plus penalties; candidates come from a grid in front of the robot,
    at least 5 cm apart.
    """
    reach = arm.upper_arm_m + arm.forearm_m
    wrist = path_m - tool_dir_m
    wrist = wrist[:: max(1, len(wrist) // 400)]
    centre = 0.5 * (wrist.min(axis=0) + wrist.max(axis=0))
    xs = np.linspace(0.2, 1.0, 17) * reach
    ys = np.linspace(-0.4, 0.4, 5) * reach
    zs = np.linspace(-0.7, 0.5, 25) * reach
    cand = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)  # bbox-centre spots
    costs = []
    for chunk in np.array_split(cand, max(1, len(cand) // 512)):
        rel = wrist[None] - centre[None, None] + chunk[:, None]  # (C, M, 3) relative to the shoulder
        d = np.linalg.norm(rel, axis=-1)
        horizontal = np.linalg.norm(rel[..., :2], axis=-1).min(axis=1)  # from the shoulder-yaw axis
        low = (rel[..., 2] / d).min(axis=1)  # sine of the lowest elevation seen from the shoulder
        costs.append(
            np.abs(d / reach - band).max(axis=1)
            + 10.0 * np.maximum(0.0, 0.35 - horizontal / reach)
            + 10.0 * np.maximum(0.0, -0.45 - low)
        )
    order = np.argsort(np.concatenate(costs), kind="stable")
    chosen = [cand[order[0]]]
    for k in order[1:]:
        if len(chosen) == count:
            break
        if np.min(np.linalg.norm(np.asarray(chosen) - cand[k], axis=1)) >= 0.05:
            chosen.append(cand[k])
    return arm.shoulder_m + np.asarray(chosen) - centre


def rehearse(
    model: mujoco.MjModel, data: mujoco.MjData, site: int, x_path: Array, q_start: Array, *, sweeps: int = 2
) -> tuple[float, float, float]:
    """Follow x_path (M, 3) [m] kinematically from q_start as the hand would (position first, orientation
    held loosely, posture pulled toward q_start) -> (min smallest singular value of the end-effector
    Jacobian [m/rad] (rotation rows x 0.15 m), min distance to a joint limit [rad], max position residual
    [m])."""
    nv = model.nv
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
    quat, quat_des, e_rot = np.zeros(4), np.zeros(4), np.zeros(3)
    q = q_start.copy()
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mju_mat2Quat(quat_des, data.site_xmat[site])
    sigma, margin, residual = np.inf, np.inf, 0.0
    for x in x_path:
        for _ in range(sweeps):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_jacSite(model, data, jacp, jacr, site)
            mujoco.mju_mat2Quat(quat, data.site_xmat[site])
            mujoco.mju_subQuat(e_rot, quat_des, quat)
            e_rot_w = data.site_xmat[site].reshape(3, 3) @ e_rot
            J = np.vstack([jacp, 0.05 * jacr])  # the orientation counts for little
            e = np.concatenate([x - data.site_xpos[site], 0.05 * e_rot_w])
            JJt = J @ J.T + 1e-4 * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, e)
            dq += (np.eye(nv) - J.T @ np.linalg.solve(JJt, J)) @ (0.05 * (q_start - q))
            q = np.clip(q + dq, lo, hi)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        # Rotations weighted by a hand's length, so that the shoulder and wrist singularities (two joint
        # axes aligned) show as well as the stretched-out arm.
        sigma = min(sigma, float(np.linalg.svd(np.vstack([jacp, 0.15 * jacr]), compute_uv=False)[-1]))
        margin = min(margin, float(np.min(np.minimum(q - lo, hi - q))))
        residual = max(residual, float(np.linalg.norm(x - data.site_xpos[site])))
    return sigma, margin, residual



def record_demonstration(
    task: Task,
    *,
    seed: int | None = None,
    rng: np.random.Generator | None = None,
    rest_tip_m: ArrayLike = (0.0, 0.0, 0.15),
    soft_arm_length_m: float | None = None,
    arm: DemonstratorArm = _DEFAULT_ARM,
    hand: HandImpedance = _DEFAULT_HAND,
    style: PathStyle = _DEFAULT_STYLE,
    task_reference: str = "",
) -> DemonstratorResult:
    """Simulate the hand moving the demonstrator along its path; sample at ``task.times_s``.

    rest_tip_m: the soft arm's straight rest tip in its base frame [m] (start and end of the path);
    soft_arm_length_m: its length (default |rest_tip_m|); the path is scaled by length_m / soft_arm_length_m.
    Give either seed or rng (seed 0 if neither). task_reference is written into the metadata.
    """
    if rng is None:
        rng = np.random.default_rng(0 if seed is None else seed)
    elif seed is not None:
        raise ValueError("seed/rng: give one of them, not both")
    rest = np.asarray(rest_tip_m, dtype=float)
    if rest.shape != (3,) or not np.all(np.isfinite(rest)):
        raise ValueError(f"rest_tip_m: expected a finite (3,) position, got {rest_tip_m!r}")
    L_soft = float(np.linalg.norm(rest)) if soft_arm_length_m is None else float(soft_arm_length_m)
    if not (math.isfinite(L_soft) and L_soft > 0):
        raise ValueError(f"soft_arm_length_m: must be a positive length, got {soft_arm_length_m}")
    scale = arm.length_m / L_soft

    ref = _naming(task_reference, build_reference_path, task, rest, rng=rng, style=style)
    model = build_demonstrator_spec(arm).compile()
    data = mujoco.MjData(model)
    site = model.site(EE_SITE).id

    n_sim = int(math.ceil(task.duration_s / arm.timestep_s - 1e-9))
    t_sim = np.arange(n_sim + 1) * arm.timestep_s
    p_ref, v_ref = ref(t_sim)
    origin, q_start = _naming(task_reference, _choose_origin, model, data, site, arm, scale * p_ref)
    x_ref = origin + scale * p_ref
    xd_ref = scale * v_ref
    xs, quats, qs = _drive(model, data, site, hand, t_sim, x_ref, xd_ref, q_start)

    err = np.linalg.norm(xs - x_ref, axis=1)
    _naming(task_reference, _check_tracking, err, t_sim, arm.length_m)
    t_s = task.times_s
    pos = np.stack([np.interp(t_s, t_sim, xs[:, d] - origin[d]) for d in range(3)], axis=-1)
    qout = np.stack([np.interp(t_s, t_sim, qs[:, d]) for d in range(model.nv)], axis=-1)
    quats[np.einsum("nd,d->n", quats, quats[0]) < 0] *= -1  # one hemisphere before interpolating
    qq = np.stack([np.interp(t_s, t_sim, quats[:, d]) for d in range(4)], axis=-1)
    qq /= np.linalg.norm(qq, axis=1, keepdims=True)
    meta = {
        "generator": "stiffflop demo: WAM-like 7-DOF arm, impedance-driven hand, minimum-jerk path",
        "soft_arm_length_m": f"{L_soft:.12g}",
        "soft_arm_rest_tip_m": " ".join(f"{v:.12g}" for v in rest),
        "task": task_reference or "(in memory)",
        "seed": "rng" if seed is None else str(seed),
        "frame": "demonstrator base axes, relative to the task origin; soft-arm coordinates = xyz * "
        "soft_arm_length_m / demonstrator_arm_length_m",
        "task_origin_in_demonstrator_base_m": " ".join(f"{v:.6f}" for v in origin),
    }
    demo = Demonstration(
        t=t_s, positions=pos, quaternions=qq, demonstrator_arm_length_m=arm.length_m, metadata=meta
    )
    return DemonstratorResult(
        demonstration=demo,
        reference_m=scale * ref(t_s)[0],
        scale=scale,
        task_origin_m=origin,
        tracking_error_max_m=float(err.max()),
        tracking_error_rms_m=float(np.sqrt(np.mean(err**2))),
        q=qout,
        path=ref,
    )


def _naming(task_reference: str, fn: Callable[..., _T], *args: Any, **kwargs: Any) -> _T:
    """fn(*args, **kwargs), its ValueError prefixed with the task file (if one is named)."""
    try:
        return fn(*args, **kwargs)
    except ValueError as err:
        if not task_reference:
            raise
        raise ValueError(f"{task_reference}: {err}") from err


def _check_tracking(err_m: Array, t_s: Array, arm_length_m: float) -> None:
    """Refuse a recording whose tool left the path (tracking errors (n,) [m] at times t_s (n,))."""
    if err_m.max() > MAX_TRACKING_FRACTION * arm_length_m:  # the hand could not take the tool along the path
        raise ValueError(f"the demonstrator's tool does not follow the task's path (tracking error max "
                         f"{err_m.max() * 1e3:.1f} mm at demonstrator scale, more than {MAX_TRACKING_FRACTION:.0%} "
                         f"of its {arm_length_m:g} m length, at t = {t_s[int(np.argmax(err_m))]:.2f} s): its "
                         "via-points put the path outside the demonstrator's workspace")  # fmt: skip


def _choose_origin(
    model: mujoco.MjModel, data: mujoco.MjData, site: int, arm: DemonstratorArm, path_m: Array
) -> tuple[Array, Array]:
    """Where to place the task: rehearse the path (M, 3) [m] (demonstrator scale, relative to the origin)
    kinematically from each of a few geometrically good origins, keep the one whose worst Jacobian
    conditioning is best. Returns (origin (3,) [m] in the base frame, start posture (7,) [rad])."""
    data.qpos[:] = NOMINAL_Q_RAD
    mujoco.mj_forward(model, data)
    tool_dir = data.site_xmat[site].reshape(3, 3)[:, 2].copy()
    candidates = placement_candidates(path_m, arm, tool_dir_m=(arm.wrist_m + arm.tool_m) * tool_dir)
    stride = max(1, int(round(0.05 / arm.timestep_s)))
    best_score, origin, q_start = -np.inf, candidates[0], NOMINAL_Q_RAD
    for cand in candidates:
        q0, res0 = _ik(model, data, site, cand + path_m[0], NOMINAL_Q_RAD)
        if res0 > 1e-4:
            continue
        sigma, margin, residual = rehearse(model, data, site, cand + path_m[::stride], q0)
        score = sigma - 10.0 * max(0.0, 0.05 - margin) - 10.0 * max(0.0, residual - 1e-3)
        if score > best_score:
            best_score, origin, q_start = score, cand, q0
    q_start, residual = _ik(model, data, site, origin + path_m[0], q_start, posture_iters=0)
    if residual > 1e-4:
        raise DemonstratorDidNotReach(residual)
    return origin, q_start


def _drive(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    site: int,
    hand: HandImpedance,
    t_sim: Array,
    x_ref: Array,
    xd_ref: Array,
    q_start: Array,
) -> tuple[Array, Array, Array]:
    """Simulate the hand's impedance pulling the end-effector along x_ref / xd_ref (M, 3) [m], [m/s] at the
    simulation times t_sim (M,) [s], from q_start. Returns the end-effector positions (M, 3) [m],
    orientations (M, 4) and joint angles (M, 7) [rad]; DemonstratorDiverged if the simulation blows up."""
    nv, n_sim = model.nv, t_sim.size - 1
    xdd_ref = np.gradient(xd_ref, model.opt.timestep, axis=0)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = q_start
    mujoco.mj_forward(model, data)
    quat_des = np.zeros(4)
    mujoco.mju_mat2Quat(quat_des, data.site_xmat[site])

    Kp, Dp = hand.stiffness_n_per_m, hand.damping_ns_per_m
    Kr, Dr = hand.rot_stiffness_nm_per_rad, hand.rot_damping_nms_per_rad
    Kn, Dn = hand.posture_stiffness_nm_per_rad, hand.posture_damping_nms_per_rad
    jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
    quat, e_local = np.zeros(4), np.zeros(3)
    eye = np.eye(nv)
    minv_jt = np.zeros((3, nv))
    bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
    xs = np.empty((n_sim + 1, 3))
    quats = np.empty((n_sim + 1, 4))
    qs = np.empty((n_sim + 1, nv))
    for k in range(n_sim + 1):
        mujoco.mj_step1(model, data)
        x = data.site_xpos[site]
        R = data.site_xmat[site].reshape(3, 3)
        mujoco.mju_mat2Quat(quat, data.site_xmat[site])
        xs[k], quats[k], qs[k] = x, quat, data.qpos
        if k == n_sim:
            break
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        qd = data.qvel
        force = Kp * (x_ref[k] - x) + Dp * (xd_ref[k] - jacp @ qd)
        if hand.anticipation > 0:
            mujoco.mj_solveM(model, data, minv_jt, jacp)  # rows: (M^-1 Jp^T)^T
            apparent_mass = np.linalg.inv(jacp @ minv_jt.T + 1e-3 * np.eye(3))
            force += hand.anticipation * (apparent_mass @ xdd_ref[k])
        mujoco.mju_subQuat(e_local, quat_des, quat)
        torque = Kr * (R @ e_local) - Dr * (jacr @ qd)
        J = np.vstack([jacp, jacr])
        null = eye - J.T @ np.linalg.solve(J @ J.T + 1e-3 * np.eye(6), J)
        tau = jacp.T @ force + jacr.T @ torque + null @ (Kn * (q_start - data.qpos) - Dn * qd)
        data.qfrc_applied[:] = tau
        mujoco.mj_step2(model, data)
        # MuJoCo resets the state on a bad acceleration and counts a warning instead of returning NaN
        if data.warning[bad_qacc].number or not np.all(np.isfinite(data.qpos)):
            raise DemonstratorDiverged(float(t_sim[k + 1]))
    return xs, quats, qs


# ------------------------------------------------------------------------------------------ summary


def closest_approaches(positions_m: Array, points_m: Array) -> Array:
    """Closest distance of a path (N, 3) to each point (P, 3) -> (P,) [m]."""
    points_m = np.asarray(points_m, dtype=float).reshape(-1, 3)
    if points_m.shape[0] == 0:
        return np.zeros(0)
    return np.linalg.norm(positions_m[:, None] - points_m[None], axis=-1).min(axis=0)


def sphere_incursion(
    t_s: Array, positions_m: Array, center_m: Array, radius_m: float
) -> tuple[int, float, float]:
    """Samples inside the sphere, time inside [s] (samples x mean step) and deepest penetration [m]."""
    d = np.linalg.norm(positions_m - center_m, axis=1)
    inside = inside_sphere(positions_m, center_m, radius_m)
    dt = float(np.mean(np.diff(t_s))) if t_s.size > 1 else 0.0
    return int(inside.sum()), float(inside.sum() * dt), float(max(0.0, radius_m - d.min()))


def summarize(result: DemonstratorResult, task: Task) -> str:
    """One line: closest approaches (soft-arm scale), time inside the sphere, tracking error."""
    demo = result.demonstration
    y = demo.positions / result.scale
    via = closest_approaches(y, task.via_points_m) * 1e3
    irr = closest_approaches(y, task.irrelevant_m) * 1e3
    n_in, t_in, depth = sphere_incursion(demo.t, y, task.sphere_center_m, task.sphere_radius_m)
    via_s = ", ".join(f"{d:.1f}" for d in via)
    irr_s = ", ".join(f"{d:.1f}" for d in irr) or "none"
    return (
        f"{demo.n_samples} samples over {demo.duration_s:.2f} s; closest approach (soft-arm scale) "
        f"via-points [{via_s}] mm, irrelevant [{irr_s}] mm; inside the sphere {t_in:.2f} s "
        f"({n_in} samples, {depth * 1e3:.1f} mm deep); tracking error max "
        f"{result.tracking_error_max_m * 1e3:.1f} mm at demonstrator scale"
    )

"""The per-step nullspace controller of the teleoperated arm (paper §2.2 and §5.2).

The surgeon drives the tip; the arm uses its redundancy, in the nullspace of the tip task, to keep its
body through the via-points the surgeon marked, out of a proscribed sphere, and in the trocar port. The
arm has a 6-DOF base (``ContinuumArm(with_base=True)``) that pivots and inserts about the port (remote
centre of motion).

``TeleopController.step`` solves, by recursive nullspace projection with singularity-robust damped least
squares (``ik.step_tasks``), in priority order:

1. active joint limits (link length / bend, as equality constraints, as in ``ik.track``);
2. the trocar: the backbone point nearest to the port stays on it (2-D, across the body, as
   ``ik.TrocarTask``), and the base may not pass the port (1-D inequality: the port stays at least
   0.1 link past the base);
3. the tip follows the command (3-D);
3b. the actuation (``actuation_limits``), an inequality task: every chamber's static pressure stays in
   [0.02, 1 - ``pressure_margin`` - 0.02] p_max (the shape controller's inverse statics without gravity,
   ``physics.actuation_limits``), so that the shapes are ones the pneumatic links can hold; the
   length/bend box of 1. is far wider (a link cannot bend without elongating). Below the tip: where the
   command asks for more, the tip wins;
4. the proscribed sphere, an inequality task: when the body point nearest to the centre comes closer
   than ``radius + sphere_margin_m`` it is pushed outward (1-D, inactive otherwise). It is ranked above
   the via-points: a vital organ overrides a guide point;
5. the via-points, one 2-D task each: the body point nearest to the via-point is pulled onto it across
   the body (§2.2: "the nearest point on the robot's body is always kept as close as possible to the
   viapoint, perpendicularly to the trajectory"). It needs no timing (which body point reaches which
   via-point when), and the point slides along the body as the base inserts (follow-the-leader). The
   body point is searched in s <= K - ``via_release_s``: while the tip has just left the via-point (its
   nearest point is the tip), the task turns the tip's last millimetres so that the body's tangent line
   passes through it, which is the same cross-body error, continuous when the nearest point moves into
   the body;
6. a posture pull towards the start configuration in the remaining nullspace (keeps the redundant base
   from drifting).

With ``tip_fixture`` the tip target is kept out of the sphere (a virtual fixture: the tip itself is the
surgeon's, the nullspace cannot move it out).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.ik import step_tasks
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.control import actuation_limits, pressures_from_q, shape_from_q
from stiffflop_mj.teleop.params import TeleopParams
from stiffflop_mj.teleop.pose import ArmPose, cross_basis
from stiffflop_mj.transfer import sphere_clearance_m

Array = NDArray[np.float64]

__all__ = ["PRESSURE_FLOOR", "StepInfo", "TeleopController", "arm_params"]

PRESSURE_FLOOR = 0.02  # lowest normalized chamber pressure the actuation task keeps (a slightly inflated arm)


def arm_params(params: TeleopParams, **overrides: Any) -> ArmParams:
    """The physics arm matching the session's links (segments, rest length, elongation)."""
    return ArmParams.for_arm(params.arm(), **overrides)


@dataclass(frozen=True)
class StepInfo:
    """Outcome of one control step. q (3K + 6,); tip_m, target_m (3,) [m]; via_distances_m (V,) [m] from
    the body to each via-point; sphere_clearance_m: signed distance [m] of the body (whole backbone, tip
    included) to the sphere's surface (inf without a sphere; < 0 inside); body_sphere_distance_m: the same
    from the body's surface (a capsule of the arm's radius around the backbone, ``transfer.sphere_clearance_m``);
    solve_time_s: controller time."""

    q: Array
    tip_m: Array
    target_m: Array
    tip_error_m: float
    trocar_error_m: float
    sphere_clearance_m: float
    via_distances_m: Array
    solve_time_s: float
    body_sphere_distance_m: float = math.inf


def _clamp_norm(e: Array, cap: float) -> Array:
    """e scaled down to a norm of at most cap."""
    n = float(np.linalg.norm(e))
    return e if n <= cap else e * (cap / n)


class TeleopController:
    """Per-step prioritized nullspace controller of the teleoperated arm (see the module docstring).

    ``step(target_m)`` moves q one control period towards the tip target (3,) [m] and returns a
    ``StepInfo``. Via-points are added with ``mark(point_m)`` (or ``mark()``: the current tip).
    """

    def __init__(self, params: TeleopParams | None = None, *, q0: ArrayLike | None = None) -> None:
        self.params = TeleopParams() if params is None else params
        p = self.params
        self.arm = p.arm()
        start = p.start_q() if q0 is None else np.asarray(q0, dtype=float)
        if start.shape != (self.arm.dof,) or not np.all(np.isfinite(start)):
            raise ValueError(f"q0: expected {self.arm.dof} finite values, got shape {start.shape}")
        self.q = self.arm.clip_to_limits(start)
        self.q_posture = self.q.copy()
        self.via_points: list[Array] = []
        self._port = np.asarray(p.port_m)
        self._center = None if p.sphere_center_m is None else np.asarray(p.sphere_center_m)
        self._lam = p.damping * self.arm.length_m
        self._step_cap = p.max_step * p.rest_length_m
        # the body tasks correct at most 1 mm per step (10 cm/s): a far via-point (preset, or after a
        # conflict) or a deep sphere intrusion is approached smoothly instead of in one jump
        self._task_step = 0.02 * p.rest_length_m
        K = self.arm.n_links
        self._arm_params = arm_params(p)
        self._u_map = actuation_limits(self._arm_params).matrix  # (3, 3): link shape -> p / p_max
        self._grid = np.linspace(0.0, K, K * p.n_search + 1)
        self._dense = np.linspace(0.0, K, K * 4 * p.n_search + 1)
        self._s_min = 0.1  # the port stays at least 0.1 link past the base (the base cannot pass it)
        self._s_via_max = K - p.via_release_s
        self._last_pose: ArmPose | None = None

    # ---- state ------------------------------------------------------------------------------------
    def pose(self, q: ArrayLike | None = None) -> ArmPose:
        """The kinematics of q (default: the current configuration). The last one is kept: a step
        measures the configuration it reached, and the next step starts from it."""
        qa = np.asarray(self.q if q is None else q, dtype=np.float64)
        last = self._last_pose
        if last is not None and np.array_equal(last.q, qa):
            return last
        self._last_pose = ArmPose(self.arm, qa.copy())
        return self._last_pose

    @property
    def tip_m(self) -> Array:
        """Current tip position (3,) [m]."""
        return self.pose().tip()

    def mark(self, point_m: ArrayLike | None = None) -> Array:
        """Add a via-point for the body (default: the current tip position); returns it (3,) [m]."""
        pt = self.tip_m if point_m is None else np.asarray(point_m, dtype=float)
        if pt.shape != (3,) or not np.all(np.isfinite(pt)):
            raise ValueError(f"point_m: expected 3 finite coordinates, got {point_m!r}")
        self.via_points.append(pt.copy())
        return pt.copy()

    def unmark(self) -> Array | None:
        """Remove the last via-point (returns it, or None if there was none)."""
        return self.via_points.pop() if self.via_points else None

    # ---- geometry ---------------------------------------------------------------------------------
    def _nearest(self, pose: ArmPose, targets: list[Array], grid: Array, pts: Array) -> list[float]:
        """Arc coordinate s of the backbone point nearest to each target point: grid search on ``pts``
        (the backbone at ``grid``), then one Newton step; all tangents from one batched evaluation."""
        K = self.arm.n_links
        h = float(grid[1] - grid[0])
        idx = [int(np.argmin(np.sum((pts - point) ** 2, axis=-1))) for point in targets]
        bounds = [(max(float(grid[i]) - 1e-4, 0.0), min(float(grid[i]) + 1e-4, K)) for i in idx]
        ends = pose.points(np.array(bounds).reshape(-1)).reshape(-1, 2, 3)
        out = []
        for point, i, (lo, hi), end in zip(targets, idx, bounds, ends, strict=True):
            s = float(grid[i])
            t = (end[1] - end[0]) / (hi - lo)
            ds = float(np.dot(point - pts[i], t) / max(np.dot(t, t), 1e-18))
            out.append(float(np.clip(s + ds, max(s - h, 0.0), min(s + h, K))))
        return out

    def _distances(self, pose: ArmPose, targets: list[Array], pts: Array) -> list[float]:
        """Distance [m] from each target point to the backbone sampled on the dense grid (refined by Newton)."""
        if not targets:
            return []
        s = self._nearest(pose, targets, self._dense, pts)
        near = pose.points(np.array(s))
        return [float(np.linalg.norm(p - point)) for p, point in zip(near, targets, strict=True)]

    def _across(
        self, pose: ArmPose, targets: list[Array], s: list[float], extra_s: tuple[float, ...] = ()
    ) -> tuple[list[tuple[Array, Array, Array]], Array]:
        """Per target: the error across the body at its s towards it (2,), the cross basis (2, 3) and the
        tangent (3,); plus the backbone points at ``extra_s`` (n, 3), from the same batched evaluation."""
        K = self.arm.n_links
        bounds = [(max(si - 1e-4, 0.0), min(si + 1e-4, K), si) for si in s]
        flat = np.array([x for b in bounds for x in b] + list(extra_s))
        pts = pose.points(flat)
        ends, extra = pts[: 3 * len(s)].reshape(-1, 3, 3), pts[3 * len(s) :]
        out = []
        for point, end in zip(targets, ends, strict=True):
            t = end[1] - end[0]
            t /= np.linalg.norm(t)
            basis = cross_basis(t)
            out.append((basis @ (point - end[2]), basis, t))
        return out, extra

    def _body_rows(self, pose: ArmPose, pts: Array) -> tuple[list[tuple[Array, Array, float]], int]:
        """(error, row basis (m, 3), s) of the trocar, sphere and via-point tasks, and how many rows rank
        above the tip (the trocar's)."""
        p = self.params
        vias = self.via_points if p.use_via_points else []
        targets = ([self._port] if p.use_trocar else []) + vias
        s = self._nearest(pose, targets, self._grid, pts) if targets else []
        if p.use_trocar:
            s[0] = max(s[0], self._s_min)
        n_trocar = 1 if p.use_trocar else 0
        s[n_trocar:] = [min(x, self._s_via_max) for x in s[n_trocar:]]
        across, extra = self._across(pose, targets, s, (self._s_min,) if p.use_trocar else ())
        rows: list[tuple[Array, Array, float]] = []
        if p.use_trocar:
            e, basis, t = across[0]
            rows.append((e, basis, s[0]))
            # the base may not pass the port: P(s_min) stays at or before it along the body
            g = float(t @ (extra[0] - self._port))
            if g > 0.0:
                rows.append((np.array([-g]), t[None, :], self._s_min))
        n_high = len(rows)
        if self._center is not None and p.use_sphere:
            r_out = float(p.sphere_radius_m) + p.sphere_margin_m  # type: ignore[arg-type]
            d2 = np.sum((pts - self._center) ** 2, axis=-1)
            i = int(np.argmin(d2))
            if d2[i] < r_out**2:
                d = max(math.sqrt(float(d2[i])), 1e-12)
                e = _clamp_norm(np.array([r_out - d]), self._task_step)
                rows.append((e, ((pts[i] - self._center) / d)[None, :], float(self._grid[i])))
        for (e, basis, _), si in zip(across[n_trocar:], s[n_trocar:], strict=True):
            rows.append((_clamp_norm(p.via_gain * e, self._task_step), basis, si))
        return rows, n_high

    def _stack(self, q: Array, target: Array) -> list[tuple[Array, Array]]:
        """The prioritized (error, Jacobian) list at q, highest first (limits excluded)."""
        pose = self.pose(q)
        rows, n_high = self._body_rows(pose, pose.points(self._grid))
        J = pose.jacobians(np.array([r[2] for r in rows] + [float(self.arm.n_links)]))
        stack = [(e, basis @ J[k]) for k, (e, basis, _) in enumerate(rows)]
        stack.insert(n_high, (target - pose.tip(), J[-1]))
        if self.params.actuation_limits:
            stack[n_high + 1 : n_high + 1] = self._actuation_rows(q)
        return stack

    def _solve(self, q: Array, target: Array) -> Array:
        """One DLS correction with prioritized tasks and active limits (the per-step logic of ik.track)."""
        p = self.params
        return step_tasks(
            self.arm, q, self._stack(q, target), damping=self._lam, max_step_m=self._step_cap,
            posture_gain=p.posture_gain, q_posture=self.q_posture,
        )  # fmt: skip

    # ---- actuation limits -------------------------------------------------------------------------
    def pressures(self, q: ArrayLike | None = None) -> Array:
        """Normalized chamber pressures p / p_max (K, 3) holding q's link shapes statically (no gravity)."""
        qa = self.q if q is None else np.asarray(q, dtype=float)
        return pressures_from_q(self._arm_params, qa[6:]).reshape(self.arm.n_links, 3)

    def _actuation_rows(self, q: Array) -> list[tuple[Array, Array]]:
        """Inequality rows (1, dof) for the chambers near or beyond their pressure bounds: each is pushed
        back to [PRESSURE_FLOOR, 1 - margin - PRESSURE_FLOOR], rows scaled to meters by L0; Jacobian of
        the link's shape map by central differences."""
        p = self.params
        L0 = p.rest_length_m
        lo, hi = PRESSURE_FLOOR, 1.0 - p.pressure_margin - PRESSURE_FLOOR
        Q = q[6:].reshape(-1, 3)
        u = shape_from_q(Q, L0)[..., 0, :] @ self._u_map.T  # (K, 3)
        rows: list[tuple[Array, Array]] = []
        h = 1e-7 * L0
        for i in np.flatnonzero(np.any((u < lo) | (u > hi), axis=1)):
            du = np.empty((3, 3))  # du_j / dQ_i,c
            for c in range(3):
                Qp, Qm = Q[i].copy(), Q[i].copy()
                Qp[c] += h
                Qm[c] -= h
                du[:, c] = (shape_from_q(Qp, L0)[0] - shape_from_q(Qm, L0)[0]) @ self._u_map.T / (2 * h)
            for j in range(3):
                if lo <= u[i, j] <= hi:
                    continue
                J = np.zeros((1, self.arm.dof))
                J[0, 6 + 3 * i : 9 + 3 * i] = du[j] * L0
                rows.append((np.array([((lo if u[i, j] < lo else hi) - u[i, j]) * L0]), J))
        return rows

    # ---- the control step -------------------------------------------------------------------------
    def clamp_target(self, target_m: ArrayLike) -> Array:
        """The tip target kept out of the sphere (virtual fixture) when ``tip_fixture`` is on: (3,) [m]."""
        tgt = np.asarray(target_m, dtype=float)
        if self._center is None or not self.params.tip_fixture:
            return tgt
        v = tgt - self._center
        d = float(np.linalg.norm(v))
        r = float(self.params.sphere_radius_m)  # type: ignore[arg-type]
        if d >= r:
            return tgt
        n = v / d if d > 1e-12 else np.array([0.0, 0.0, 1.0])
        return self._center + r * n

    def step(self, target_m: ArrayLike) -> StepInfo:
        """One control period towards the tip target (3,) [m] (clamped by the fixture); -> StepInfo."""
        tgt = np.asarray(target_m, dtype=float)
        if tgt.shape != (3,) or not np.all(np.isfinite(tgt)):
            raise ValueError(f"target_m: expected 3 finite coordinates, got {target_m!r}")
        tgt = self.clamp_target(tgt)
        t0 = time.perf_counter()
        q = self.q
        for _ in range(self.params.iters_per_step):
            q = self._solve(q, tgt)
        self.q = q
        solve_time = time.perf_counter() - t0
        return self.measure(tgt, solve_time)

    def measure(self, target_m: ArrayLike, solve_time_s: float = 0.0) -> StepInfo:
        """Errors of the current configuration: tip vs target, port off the body, body clearance from the
        sphere and body distance to each via-point (dense backbone, 4x the control grid)."""
        pose = self.pose()
        tip = pose.tip()
        pts = pose.points(self._dense)
        trocar, *vias = self._distances(pose, [self._port, *self.via_points], pts)
        clearance = body = math.inf
        if self._center is not None:
            radius = float(self.params.sphere_radius_m)  # type: ignore[arg-type]
            clearance = float(np.min(np.linalg.norm(pts - self._center, axis=-1))) - radius
            body = float(sphere_clearance_m(pts[None], self._center, radius, body_radius_m=self.arm.radius_m)[0])
        tgt = np.asarray(target_m, dtype=float)
        return StepInfo(
            q=self.q.copy(), tip_m=tip, target_m=tgt.copy(), tip_error_m=float(np.linalg.norm(tip - tgt)),
            trocar_error_m=trocar, sphere_clearance_m=clearance, via_distances_m=np.array(vias, dtype=float),
            solve_time_s=solve_time_s, body_sphere_distance_m=body,
        )  # fmt: skip

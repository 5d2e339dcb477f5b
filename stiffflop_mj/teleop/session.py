"""Live teleoperation of the soft arm's tip with nullspace body control (paper §2.2 and §5.2).

The surgeon drives the tip; the arm uses its redundancy, in the nullspace of the tip task, to keep its
body through the via-points the surgeon marked, out of a proscribed sphere, and in the trocar port.

Frame and arm: lengths in meters in the task frame of ``experiments/tasks/*.json`` (the soft arm's
base frame of the experiments: origin at the entry into the cavity, arm along +z). The trocar port sits
at ``TeleopParams.port_m`` (default the origin); the arm has a 6-DOF base (``ContinuumArm(with_base=
True)``, q = [eta0, Q0, Q1..QK]) that starts ``standoff_m`` behind the port, so the backbone passes
through the port inside its first link and the base pivots and inserts about it (remote centre of
motion).

The per-step controller (``TeleopController.step``) solves, by recursive nullspace projection with
singularity-robust damped least squares, in priority order:

1. active joint limits (link length / bend, as equality constraints, as in ``ik.track``);
2. the trocar: the backbone point nearest to the port stays on it (2-D, across the body, as
   ``ik.TrocarTask``), and the base may not pass the port (1-D inequality: the port stays at least
   0.1 link past the base);
3. the tip follows the command (3-D);
3b. the actuation (``actuation_limits``), an inequality task: every chamber's static pressure stays in
   [0.02, 1 - ``pressure_margin`` - 0.02] p_max (the shape controller's inverse statics, no gravity), so
   that the shapes are ones the pneumatic links can hold; the length/bend box of 1. is far wider (a link
   cannot bend without elongating). Below the tip: where the command asks for more, the tip wins;
4. the proscribed sphere, an inequality task: when the body point nearest to the centre comes closer
   than ``radius + sphere_margin_m`` it is pushed outward (1-D, inactive otherwise). It is ranked above
   the via-points: a vital organ overrides a guide point;
5. the via-points, one 2-D task each: the body point nearest to the via-point is pulled onto it across
   the body (the paper's "the nearest point on the robot's body is always kept as close as possible to
   the viapoint, perpendicularly to the trajectory"). We chose this nearest-point formulation over a
   fixed mid-point s = K/2 following the via-points: it is what §2.2 describes for teleoperation, it needs
   no timing (which body point reaches which via-point when), and the point slides along the body as the
   base inserts (follow-the-leader). The body point is searched in s <= K - ``via_release_s``: while the
   tip has just left the via-point (its nearest point is the tip), the task turns the tip's last
   millimetres so that the body's tangent line passes through it, which is the same cross-body error,
   continuous when the nearest point moves into the body;
6. a posture pull towards the start configuration in the remaining nullspace (keeps the redundant base
   from drifting).

The tip command is rate-limited to ``max_tip_speed_m_per_s``, kept within 0.2 L0 of the actual tip (no
wind-up when the arm cannot follow) and, with ``tip_fixture``, out of the sphere (a virtual fixture: the
tip itself is the surgeon's, the nullspace cannot move it out).

``physics_check`` executes a logged session's link motion on the MuJoCo arm with the shape controller
(``control.execute``) and scores the physics backbone like the kinematic one (``--physics``).

``run_session`` is the headless loop (input -> controller -> log); the ``stiffflop teleop`` subcommand
adds the viewers (MuJoCo passive viewer with keyboard, MuJoCo Studio web viewer) and the CSV recording.
A recorded session is a ``Demonstration`` (t, x, y, z of the tip, plus metadata) usable by
``stiffflop experiment --demo``.

Interactive use::

    stiffflop teleop --input keyboard --record session.csv     # MuJoCo viewer (needs a display)
    stiffflop teleop --input studio --http-port 8080            # headless: open http://localhost:8080/
    stiffflop teleop --input replay --replay session.csv         # play a recorded session back

Keyboard (in the viewer window): arrows move the tip in x / y, Page Up / Page Down in z (3 mm per press,
``--step-mm``; keypad 4/6, 8/2, 9/3 too), Insert (or keypad Enter / 0) marks the tip position as a
via-point, Delete drops the last one, Home returns to the start, End (or closing the window) ends the
session. Studio: the same actions are buttons of the "STIFF-FLOP teleop" panel in the browser page.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import step_tasks
from stiffflop_mj.teleop.inputs import ScriptedInput, TipCommand, TipInput
from stiffflop_mj.transfer.demonstration import Demonstration, write_demo_csv

if TYPE_CHECKING:
    from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = [
    "SessionLog",
    "StepInfo",
    "TeleopController",
    "TeleopParams",
    "add_arguments",
    "default_script",
    "physics_check",
    "run",
    "run_session",
    "session_demonstration",
]


def _vec3(value: Any, name: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected 3 numbers [x, y, z], got {value!r}") from err
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name}: expected 3 finite numbers [x, y, z], got {value!r}")
    return v  # type: ignore[return-value]


@dataclass(frozen=True)
class TeleopParams:
    """Arm, scene and controller settings of a teleoperation session (lengths in m, in the task frame).

    sphere_center_m / sphere_radius_m: the proscribed sphere (None: none); sphere_margin_m: the body is
    pushed out once closer than radius + margin; gains are fractions of the error corrected per control
    step (1 = full Gauss-Newton step); iters_per_step: DLS corrections per control step; n_search:
    backbone samples per link for the nearest-point searches; use_*: switch the trocar, sphere and
    via-point tasks (for comparisons); actuation_limits / pressure_margin: the actuation task (module
    docstring, 3b).
    """

    n_links: int = 3
    rest_length_m: float = 0.05
    max_elongation: float = 0.8
    port_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    standoff_m: float = 0.02
    sphere_center_m: tuple[float, float, float] | None = None
    sphere_radius_m: float | None = None
    sphere_margin_m: float = 0.004
    tip_fixture: bool = True
    control_rate_hz: float = 100.0
    max_tip_speed_m_per_s: float = 0.05
    iters_per_step: int = 1
    damping: float = 1e-3
    max_step: float = 0.2
    via_gain: float = 0.5
    via_release_s: float = 0.05
    posture_gain: float = 0.02
    n_search: int = 24
    use_trocar: bool = True
    use_sphere: bool = True
    use_via_points: bool = True
    actuation_limits: bool = True
    pressure_margin: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.n_links, int) or self.n_links < 1:
            raise ValueError(f"n_links: must be an integer >= 1, got {self.n_links!r}")
        object.__setattr__(self, "port_m", _vec3(self.port_m, "port_m"))
        for name in ("rest_length_m", "control_rate_hz", "max_tip_speed_m_per_s", "damping", "max_step"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("standoff_m", "sphere_margin_m", "max_elongation", "posture_gain", "via_release_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")
        if not self.standoff_m < self.rest_length_m:
            raise ValueError(
                f"standoff_m: must be < rest_length_m ({self.rest_length_m}) so the port lies on the first "
                f"link, got {self.standoff_m}"
            )
        if not 0 <= self.pressure_margin < 0.5:
            raise ValueError(f"pressure_margin: must lie in [0, 0.5), got {self.pressure_margin!r}")
        if not 0 < self.via_gain <= 1:
            raise ValueError(f"via_gain: must lie in (0, 1], got {self.via_gain!r}")
        if not isinstance(self.iters_per_step, int) or self.iters_per_step < 1:
            raise ValueError(f"iters_per_step: must be an integer >= 1, got {self.iters_per_step!r}")
        if not isinstance(self.n_search, int) or self.n_search < 2:
            raise ValueError(f"n_search: must be an integer >= 2, got {self.n_search!r}")
        if (self.sphere_center_m is None) != (self.sphere_radius_m is None):
            raise ValueError("sphere_center_m / sphere_radius_m: give both or neither")
        if self.sphere_center_m is not None:
            object.__setattr__(self, "sphere_center_m", _vec3(self.sphere_center_m, "sphere_center_m"))
            r = self.sphere_radius_m
            if not (isinstance(r, int | float) and math.isfinite(r) and r > 0):
                raise ValueError(f"sphere_radius_m: must be a finite number > 0, got {r!r}")

    @property
    def dt_s(self) -> float:
        """Control period [s]."""
        return 1.0 / self.control_rate_hz

    @property
    def has_sphere(self) -> bool:
        return self.sphere_center_m is not None

    def arm(self) -> ContinuumArm:
        """The kinematic arm with its 6-DOF base."""
        return ContinuumArm(
            n_links=self.n_links, rest_length_m=self.rest_length_m, max_elongation=self.max_elongation,
            with_base=True,
        )  # fmt: skip

    def start_q(self) -> Array:
        """Straight arm along +z with the base ``standoff_m`` behind the port: (3K + 6,)."""
        arm = self.arm()
        q = arm.rest_q()
        q[3:6] = np.asarray(self.port_m) - np.array([0.0, 0.0, self.standoff_m])
        return q

    @classmethod
    def from_task(cls, task: Task, **overrides: Any) -> TeleopParams:
        """Settings with the task's proscribed sphere."""
        kwargs: dict[str, Any] = {
            "sphere_center_m": tuple(float(x) for x in task.sphere_center_m),
            "sphere_radius_m": float(task.sphere_radius_m),
        }
        kwargs.update(overrides)
        return cls(**kwargs)


@dataclass(frozen=True)
class StepInfo:
    """Outcome of one control step. Distances in m: via_distances_m (V,) from the body to each
    via-point; sphere_clearance_m: signed distance of the body (whole backbone, tip included) to the
    sphere's surface (inf without a sphere; < 0 inside); solve_time_s: controller time of the step."""

    q: Array
    tip_m: Array
    target_m: Array
    tip_error_m: float
    trocar_error_m: float
    sphere_clearance_m: float
    via_distances_m: Array
    solve_time_s: float


def _clamp_norm(e: Array, cap: float) -> Array:
    """e scaled down to a norm of at most cap."""
    n = float(np.linalg.norm(e))
    return e if n <= cap else e * (cap / n)


def _cross_basis(t: Array) -> Array:
    """Two unit vectors (2, 3) orthogonal to the unit tangent t."""
    a = np.cross(t, [1.0, 0.0, 0.0] if abs(t[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(t, a)])


def _euler_zyx(eta: Array) -> tuple[Array, Array]:
    """R0 = Rz(psi) Ry(theta) Rx(phi) (3, 3) and dR0/deta_k (3, 3, 3) for one eta (3,): the scalar
    version of the kinematics' base rotation (the batched one costs ~0.5 ms a call, too slow per step)."""
    cz, sz = math.cos(eta[0]), math.sin(eta[0])
    cy, sy = math.cos(eta[1]), math.sin(eta[1])
    cx, sx = math.cos(eta[2]), math.sin(eta[2])
    Rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    dRz = np.array([[-sz, -cz, 0.0], [cz, -sz, 0.0], [0.0, 0.0, 0.0]])
    dRy = np.array([[-sy, 0.0, cy], [0.0, 0.0, 0.0], [-cy, 0.0, -sy]])
    dRx = np.array([[0.0, 0.0, 0.0], [0.0, -sx, -cx], [0.0, cx, -sx]])
    RyRx = Ry @ Rx
    return Rz @ RyRx, np.stack([dRz @ RyRx, Rz @ dRy @ Rx, Rz @ Ry @ dRx])


_U_LO = 0.02  # lowest normalized chamber pressure the actuation task keeps (a slightly pre-inflated arm)


def _pressure_map(params: TeleopParams) -> Array:
    """(3, 3) map of a link's shape (Theta_x, Theta_y [rad], dL [m]) to its normalized static chamber
    pressures p / p_max: C^-1 S / p_max of the physics arm (``arm_model``, ``control``)."""
    from stiffflop_mj.physics.arm_model import ArmParams

    ap = ArmParams(n_segments=params.n_links, rest_length_m=params.rest_length_m, max_elongation=params.max_elongation)
    S = np.diag([ap.bend_stiffness_nm_per_rad, ap.bend_stiffness_nm_per_rad, ap.axial_stiffness_n_per_m])
    return np.linalg.inv(ap.chamber_matrix()) @ S / ap.p_max_pa


class _Pose:
    """Kinematics of one configuration q = [eta0, Q0, Q1..QK] of the arm with base, in the task frame.

    The link frames are computed once (fixed-base arm + one base transform); points at any s then cost
    one closed-form ``link_point`` each, and the Jacobians of several points come from one batched call.
    """

    def __init__(self, local: ContinuumArm, q: Array) -> None:
        self.local = local
        self.K = local.n_links
        self.Ql = q[6:]
        self.Q = self.Ql.reshape(self.K, 3)
        self.origin = q[3:6]
        self.R0, self.dR0 = _euler_zyx(q[:3])
        Pf, Rf = local.link_frames(self.Ql)
        self.Pl, self.Rl = Pf, Rf  # link-end frames in the arm frame
        self.Pw = self.origin + Pf @ self.R0.T
        self.Rw = self.R0 @ Rf
        self._F: tuple[Array, Array, Array] | None = None

    def _split(self, s: Array) -> tuple[Array, Array]:
        idx = np.minimum(np.floor(s), self.K - 1).astype(np.int64)
        return idx, s - idx

    def _link_points(self, idx: Array, gamma: Array) -> Array:
        """F(gamma) of links idx in their base frames (n, 3): the closed form of ``link_point``
        (F_xy = Q_xy g^2, F_z = |Q| h), inlined because a call per point costs too much per step."""
        if self._F is None:
            Q = self.Q
            r = np.hypot(Q[:, 0], Q[:, 1])
            beta = 2.0 * np.arctan2(r, Q[:, 2])
            self._F = (beta, np.sinc(0.5 * beta / np.pi), np.linalg.norm(Q, axis=1))
        beta, s_half, norm = self._F
        b, Q = beta[idx], self.Q[idx]
        g = gamma * np.sinc(0.5 * b * gamma / np.pi) / s_half[idx]
        h = gamma * np.sinc(b * gamma / np.pi) / s_half[idx]
        return np.stack([Q[:, 0] * g * g, Q[:, 1] * g * g, norm[idx] * h], axis=-1)

    def _local_points(self, s: Array) -> Array:
        idx, gamma = self._split(s)
        return self.Pl[idx] + np.einsum("nij,nj->ni", self.Rl[idx], self._link_points(idx, gamma))

    def points(self, s: Array) -> Array:
        """P(s) for s (n,) in [0, K] -> (n, 3) [m]."""
        idx, gamma = self._split(s)
        return self.Pw[idx] + np.einsum("nij,nj->ni", self.Rw[idx], self._link_points(idx, gamma))

    def tip(self) -> Array:
        return self.Pw[-1].copy()

    def jacobians(self, s: Array) -> Array:
        """dP(s)/dq for s (n,) -> (n, 3, 3K + 6)."""
        Jl = self.local.jacobian(self.Ql, s)
        pl = self._local_points(s)
        J = np.empty((s.size, 3, 6 + 3 * self.K))
        J[:, :, 0:3] = np.einsum("kab,nb->nak", self.dR0, pl)
        J[:, :, 3:6] = np.eye(3)
        J[:, :, 6:] = self.R0 @ Jl
        return J


class TeleopController:
    """Per-step prioritized nullspace controller of the teleoperated arm (see the module docstring).

    ``step(target_m)`` moves q one control period towards the tip target (3,) [m] and returns a
    ``StepInfo``. Via-points are added with ``mark(point_m)`` (or ``mark()``: the current tip).
    """

    def __init__(self, params: TeleopParams | None = None, *, q0: ArrayLike | None = None) -> None:
        self.params = TeleopParams() if params is None else params
        p = self.params
        self.arm = p.arm()
        self._local = ContinuumArm(n_links=p.n_links, rest_length_m=p.rest_length_m, max_elongation=p.max_elongation)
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
        self._u_map: Array | None = None
        if p.actuation_limits:
            self._u_map = _pressure_map(p)
        self._grid = np.linspace(0.0, K, K * p.n_search + 1)
        self._dense = np.linspace(0.0, K, K * 4 * p.n_search + 1)
        self._s_min = 0.1  # the port stays at least 0.1 link past the base (the base cannot pass it)
        self._s_via_max = K - p.via_release_s

    # ---- state ------------------------------------------------------------------------------------
    @property
    def tip_m(self) -> Array:
        """Current tip position (3,) [m]."""
        return _Pose(self._local, self.q).tip()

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
    def _nearest(self, pose: _Pose, point: Array, grid: Array, pts: Array) -> float:
        """Arc coordinate s of the backbone point nearest to ``point``: grid search, one Newton step."""
        i = int(np.argmin(np.sum((pts - point) ** 2, axis=-1)))
        K = self.arm.n_links
        h = float(grid[1] - grid[0])
        s = float(grid[i])
        lo, hi = max(s - 1e-4, 0.0), min(s + 1e-4, K)
        ends = pose.points(np.array([lo, hi]))
        t = (ends[1] - ends[0]) / (hi - lo)
        ds = float(np.dot(point - pts[i], t) / max(np.dot(t, t), 1e-18))
        return float(np.clip(s + ds, max(s - h, 0.0), min(s + h, K)))

    def _distance(self, pose: _Pose, point: Array, pts: Array) -> float:
        """Distance [m] from ``point`` to the backbone sampled on the dense grid (refined by Newton)."""
        s = self._nearest(pose, point, self._dense, pts)
        return float(np.linalg.norm(pose.points(np.array([s]))[0] - point))

    def _across(self, pose: _Pose, point: Array, s: float) -> tuple[Array, Array, Array]:
        """Error across the body at s towards ``point`` (2,), the cross basis (2, 3), the tangent (3,)."""
        K = self.arm.n_links
        lo, hi = max(s - 1e-4, 0.0), min(s + 1e-4, K)
        ends = pose.points(np.array([lo, hi, s]))
        t = ends[1] - ends[0]
        t /= np.linalg.norm(t)
        basis = _cross_basis(t)
        return basis @ (point - ends[2]), basis, t

    def _stack(self, q: Array, target: Array) -> list[tuple[Array, Array]]:
        """The prioritized (error, Jacobian) list at q, highest first (limits excluded)."""
        p = self.params
        pose = _Pose(self._local, q)
        pts = pose.points(self._grid)
        # (error, row basis (m, 3), s) per task; the Jacobians come from one batched call below
        rows: list[tuple[Array, Array, float]] = []
        if p.use_trocar:
            s = self._nearest(pose, self._port, self._grid, pts)
            e, basis, t = self._across(pose, self._port, max(s, self._s_min))
            rows.append((e, basis, max(s, self._s_min)))
            # the base may not pass the port: P(s_min) stays at or before it along the body
            g = float(t @ (pose.points(np.array([self._s_min]))[0] - self._port))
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
        if p.use_via_points:
            for v in self.via_points:
                s = min(self._nearest(pose, v, self._grid, pts), self._s_via_max)
                e, basis, _ = self._across(pose, v, s)
                rows.append((_clamp_norm(p.via_gain * e, self._task_step), basis, s))
        J = pose.jacobians(np.array([r[2] for r in rows] + [float(self.arm.n_links)]))
        stack = [(e, basis @ J[k]) for k, (e, basis, _) in enumerate(rows)]
        stack.insert(n_high, (target - pose.tip(), J[-1]))
        if self._u_map is not None:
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
        from stiffflop_mj.physics.control import shape_from_q

        qa = self.q if q is None else np.asarray(q, dtype=float)
        M = _pressure_map(self.params) if self._u_map is None else self._u_map
        return np.einsum("jc,kc->kj", M, shape_from_q(qa[6:], self.params.rest_length_m))

    def _actuation_rows(self, q: Array) -> list[tuple[Array, Array]]:
        """Inequality rows (1, dof) for the chambers near or beyond their pressure bounds: each is pushed
        back to [u_lo, 1 - margin - u_lo] (u_lo = 0.02: a slightly pre-inflated arm), rows scaled to
        meters by L0; Jacobian of the link's closed-form shape map by central differences."""
        from stiffflop_mj.physics.control import shape_from_q

        assert self._u_map is not None
        p = self.params
        L0 = p.rest_length_m
        lo, hi = _U_LO, 1.0 - p.pressure_margin - _U_LO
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

    def measure(self, target_m: Array, solve_time_s: float = 0.0) -> StepInfo:
        """Errors of the current configuration: tip vs target, port off the body, body clearance from the
        sphere and body distance to each via-point (dense backbone, 4x the control grid)."""
        pose = _Pose(self._local, self.q)
        tip = pose.tip()
        pts = pose.points(self._dense)
        trocar = self._distance(pose, self._port, pts)
        if self._center is None:
            clearance = math.inf
        else:
            clearance = float(np.min(np.linalg.norm(pts - self._center, axis=-1))) - float(
                self.params.sphere_radius_m  # type: ignore[arg-type]
            )
        vias = np.array([self._distance(pose, v, pts) for v in self.via_points])
        tgt = np.asarray(target_m, dtype=float)
        return StepInfo(
            q=self.q.copy(), tip_m=tip, target_m=tgt.copy(), tip_error_m=float(np.linalg.norm(tip - tgt)),
            trocar_error_m=trocar, sphere_clearance_m=clearance, via_distances_m=vias.reshape(-1),
            solve_time_s=solve_time_s,
        )  # fmt: skip


# --------------------------------------------------------------------------------------------------
# The session loop
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SessionLog:
    """What happened in a session, one row per control step (T steps).

    t_s (T,); command_m (T, 3) the input's target; target_m (T, 3) after the speed limit and fixture;
    tip_m (T, 3); q (T, dof); tip_error_m, trocar_error_m, sphere_clearance_m (T,); via_distances_m
    (T, V) (nan before a via-point exists); via_points_m (V, 3); marks_t_s (V,) the times the
    via-points were marked (nan for preset ones); solve_time_s (T,) controller time per step.
    """

    params: TeleopParams
    t_s: Array
    command_m: Array
    target_m: Array
    tip_m: Array
    q: Array
    tip_error_m: Array
    trocar_error_m: Array
    sphere_clearance_m: Array
    via_distances_m: Array
    via_points_m: Array
    marks_t_s: Array
    solve_time_s: Array
    input_name: str = ""

    @property
    def n_steps(self) -> int:
        return int(self.t_s.size)

    def chamber_pressures(self) -> Array:
        """Static chamber pressures p / p_max holding the logged link shapes (no gravity): (T, K, 3)."""
        from stiffflop_mj.physics.control import shape_from_q

        return shape_from_q(self.q[:, 6:], self.params.rest_length_m) @ _pressure_map(self.params).T

    def summary(self) -> dict[str, Any]:
        """Headline figures (JSON-ready)."""
        u = self.chamber_pressures()
        vd = self.via_distances_m
        bound = np.isfinite(vd)
        via_max = [float(np.max(vd[bound[:, k], k])) if bound[:, k].any() else None for k in range(vd.shape[1])]
        return {
            "steps": self.n_steps,
            "duration_s": float(self.t_s[-1]) if self.n_steps else 0.0,
            "tip_error_m": {"mean": float(np.mean(self.tip_error_m)), "max": float(np.max(self.tip_error_m))},
            "trocar_error_m_max": float(np.max(self.trocar_error_m)),
            "sphere_clearance_m_min": float(np.min(self.sphere_clearance_m)),
            "via_points": len(self.via_points_m),
            "via_distance_m_max": via_max,
            "solve_time_ms": {
                "mean": 1e3 * float(np.mean(self.solve_time_s)),
                "p95": 1e3 * float(np.percentile(self.solve_time_s, 95)),
            },
            "rate_hz": float(1.0 / max(np.mean(self.solve_time_s), 1e-9)),
            "chamber_pressure_fraction": {"min": float(u.min()), "max": float(u.max())},
        }

    def summary_line(self) -> str:
        s = self.summary()
        via = ", ".join("-" if d is None else f"{1e3 * d:.2f}" for d in s["via_distance_m_max"]) or "none"
        clear = s["sphere_clearance_m_min"]
        clear_txt = "no sphere" if not math.isfinite(clear) else f"{1e3 * clear:.1f} mm"
        return (
            f"{s['steps']} steps over {s['duration_s']:.2f} s; tip error mean {1e3 * s['tip_error_m']['mean']:.3f} "
            f"max {1e3 * s['tip_error_m']['max']:.3f} mm; trocar error max {1e3 * s['trocar_error_m_max']:.4f} mm; "
            f"sphere clearance min {clear_txt}; {s['via_points']} via-point(s), body distance max [{via}] mm; "
            f"chamber pressures [{s['chamber_pressure_fraction']['min']:.2f}, "
            f"{s['chamber_pressure_fraction']['max']:.2f}] p_max; "
            f"controller {s['solve_time_ms']['mean']:.2f} ms/step ({s['rate_hz']:.0f} Hz)"
        )


def run_session(
    controller: TeleopController,
    source: TipInput,
    *,
    duration_s: float | None,
    on_step: Callable[[float, StepInfo], bool] | None = None,
    realtime: bool = False,
    input_name: str = "",
) -> SessionLog:
    """Poll ``source`` and step ``controller`` at the control rate for ``duration_s`` [s] (None: until
    the source quits or ``on_step`` returns False). ``realtime`` paces the loop to the wall clock (the
    interactive modes); headless runs go as fast as they can. Returns the log."""
    p = controller.params
    dt = p.dt_s
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be > 0 or None, got {duration_s!r}")
    n_max = None if duration_s is None else int(round(duration_s / dt)) + 1
    n_preset = len(controller.via_points)
    marks_t: list[float] = [math.nan] * n_preset
    rows: dict[str, list[Any]] = {k: [] for k in ("t", "cmd", "tgt", "tip", "q", "te", "tr", "sc", "vd", "st")}
    source.start(controller.tip_m)
    target = controller.tip_m
    wall0 = time.perf_counter()
    n = 0
    while n_max is None or n < n_max:
        t = n * dt
        cmd: TipCommand = source.poll(t)
        if cmd.quit:
            break
        if cmd.position_m is not None:
            wanted = np.asarray(cmd.position_m, dtype=float)
        elif cmd.velocity_m_per_s is not None:
            wanted = target + dt * np.asarray(cmd.velocity_m_per_s, dtype=float)
        else:
            wanted = target
        # speed limit, and no wind-up: the target stays within a leash of the actual tip
        move = wanted - target
        cap = p.max_tip_speed_m_per_s * dt
        norm = float(np.linalg.norm(move))
        target = target + (move * (cap / norm) if norm > cap else move)
        tip_now = controller.tip_m
        leash = 0.2 * p.rest_length_m
        off = target - tip_now
        if np.linalg.norm(off) > leash:
            target = tip_now + off * (leash / np.linalg.norm(off))
        if cmd.unmark and controller.unmark() is not None:
            marks_t.pop()
        if cmd.mark:
            controller.mark()
            marks_t.append(t)
        info = controller.step(target)
        target = info.target_m  # the fixture may have moved it
        rows["t"].append(t)
        rows["cmd"].append(wanted)
        rows["tgt"].append(info.target_m)
        rows["tip"].append(info.tip_m)
        rows["q"].append(info.q)
        rows["te"].append(info.tip_error_m)
        rows["tr"].append(info.trocar_error_m)
        rows["sc"].append(info.sphere_clearance_m)
        rows["vd"].append(info.via_distances_m)
        rows["st"].append(info.solve_time_s)
        n += 1
        if on_step is not None and on_step(t, info) is False:
            break
        if realtime:
            lag = wall0 + n * dt - time.perf_counter()
            if lag > 0:
                time.sleep(lag)
    if n == 0:
        raise ValueError("the session ended before its first step (the input quit at once)")
    V = len(controller.via_points)
    vd = np.full((n, V), np.nan)
    for i, row in enumerate(rows["vd"]):  # columns of via-points dropped later (unmark) are left out
        vd[i, : min(row.size, V)] = row[:V]
    return SessionLog(
        params=p,
        t_s=np.asarray(rows["t"]),
        command_m=np.asarray(rows["cmd"]),
        target_m=np.asarray(rows["tgt"]),
        tip_m=np.asarray(rows["tip"]),
        q=np.asarray(rows["q"]),
        tip_error_m=np.asarray(rows["te"]),
        trocar_error_m=np.asarray(rows["tr"]),
        sphere_clearance_m=np.asarray(rows["sc"]),
        via_distances_m=vd,
        via_points_m=np.asarray(controller.via_points).reshape(-1, 3),
        marks_t_s=np.asarray(marks_t, dtype=float),
        solve_time_s=np.asarray(rows["st"]),
        input_name=input_name,
    )


def session_demonstration(log: SessionLog, *, every: int = 1, extra: dict[str, str] | None = None) -> Demonstration:
    """The session as a demonstration: tip positions (every ``every``-th step) at the soft arm's scale
    (no demonstrator length: the positions are already in the task frame), with metadata: source, the
    arm length, the port, the sphere, the marked via-points and their times (``teleop_marks_t``, which
    ``ReplayInput`` replays)."""
    from stiffflop_mj.teleop.inputs import MARKS_KEY

    if not isinstance(every, int) or every < 1:
        raise ValueError(f"every: must be an integer >= 1, got {every!r}")
    idx = np.arange(0, log.n_steps, every)
    if idx[-1] != log.n_steps - 1:
        idx = np.append(idx, log.n_steps - 1)
    p = log.params
    meta = {
        "source": "stiffflop teleop",
        "input": log.input_name or "unknown",
        "soft_arm_length_m": repr(p.n_links * p.rest_length_m),
        "frame": "task frame (port at port_m; arm along +z)",
        "port_m": json.dumps(list(p.port_m)),
        "via_points_m": json.dumps(np.round(log.via_points_m, 9).tolist()),
        MARKS_KEY: json.dumps([None if not math.isfinite(x) else round(float(x), 9) for x in log.marks_t_s]),
    }
    if p.has_sphere:
        meta["sphere"] = json.dumps({"center": list(p.sphere_center_m), "radius": p.sphere_radius_m})  # type: ignore[arg-type]
    meta.update(extra or {})
    return Demonstration(t=log.t_s[idx], positions=log.tip_m[idx], metadata=meta)


def default_script(tip0_m: ArrayLike, *, duration_s: float = 5.0, task: Task | None = None) -> ScriptedInput:
    """The scripted surgeon of ``--input scripted``: approach, mark a via-point, a back-and-forth cut,
    withdraw. With a task that has a ``cut`` polyline (the whole cutting motion, as in
    ``experiments/tasks/midpoint.json``): approach from ``tip0_m`` to its first point in 30% of the time
    (the half-way point is marked as a via-point), then the polyline at constant speed. Otherwise a
    generic path relative to the start tip ``tip0_m``: forward and sideways to A (marked at 30% of the
    time), on in about the same heading to B (the body follows through A), cut B <-> C twice (1.5 cm
    across), withdraw 1 cm. At the default 5 s the tip speed stays below 5 cm/s, and the shapes stay
    within what the pneumatic chambers can produce (``--physics`` tracks them to ~0.6 mm mean tip error).
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be > 0, got {duration_s!r}")
    tip0 = np.asarray(tip0_m, dtype=float)
    D = float(duration_s)
    if task is not None and task.cut_m is not None:
        cut = np.asarray(task.cut_m, dtype=float)
        seg = np.linalg.norm(np.diff(cut, axis=0), axis=1)
        frac = np.concatenate([[0.0], np.cumsum(seg)]) / max(float(seg.sum()), 1e-12)
        times = np.concatenate([[0.0], 0.3 * D + 0.7 * D * frac])
        times[1:] += np.arange(cut.shape[0]) * 1e-9  # strictly increasing even for repeated vertices
        return ScriptedInput(times, np.concatenate([tip0[None], cut]), mark_times_s=[0.15 * D])
    A = tip0 + np.array([0.02, 0.0, 0.02])
    B = A + np.array([0.02, 0.0, 0.015])
    C = B + np.array([0.0, 0.015, 0.0])
    W = C + np.array([-0.005, 0.0, -0.008])
    times = np.array([0.0, 0.3, 0.5, 0.6, 0.7, 0.8, 1.0]) * D
    return ScriptedInput(times, np.stack([tip0, A, B, C, B, C, W]), mark_times_s=[0.3 * D])


def physics_check(log: SessionLog, *, n_bodies: int = 10, gravity: bool = True) -> dict[str, Any]:
    """Execute the session's link motion on the MuJoCo arm and measure the same things on the physics.

    The links' part q[6:] of every logged step is tracked by the ``ShapeController`` (``control.execute``:
    feedforward of gravity, damping and inertial loads, plus feedback), in the arm's base frame; the base
    motion (eta0, Q0) is taken as executed exactly (a rigid robot holds the base outside the patient).
    The physics backbone is mapped to the task frame with the logged base pose and scored like the
    kinematic one. Returns {"tip_error_m": {"mean", "max"} (vs the target), "tip_vs_kinematic_m": {"mean", "max"},
    "trocar_error_m_max", "sphere_clearance_m_min", "via_distance_m_max"} [m].
    """
    from stiffflop_mj.physics.arm_model import ArmParams
    from stiffflop_mj.physics.control import execute

    p = log.params
    if log.n_steps < 2:
        raise ValueError("log: need at least 2 steps for a physics check")
    params = ArmParams(
        n_segments=p.n_links, n_bodies=n_bodies, rest_length_m=p.rest_length_m,
        max_elongation=p.max_elongation, gravity=gravity,
    )  # fmt: skip
    n_per_link = 4 * p.n_search
    body_local = execute(params, log.q[:, 6:], float(log.t_s[-1] - log.t_s[0]), n_per_link=n_per_link)
    R0 = np.stack([_euler_zyx(q[:3])[0] for q in log.q])
    body = log.q[:, None, 3:6] + np.einsum("tij,tnj->tni", R0, body_local)
    tip = body[:, -1]
    port = np.asarray(p.port_m)
    out: dict[str, Any] = {
        "tip_error_m": {
            "mean": float(np.mean(np.linalg.norm(tip - log.target_m, axis=1))),
            "max": float(np.max(np.linalg.norm(tip - log.target_m, axis=1))),
        },
        "tip_vs_kinematic_m": {
            "mean": float(np.mean(np.linalg.norm(tip - log.tip_m, axis=1))),
            "max": float(np.max(np.linalg.norm(tip - log.tip_m, axis=1))),
        },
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
    """One-line summary of ``physics_check``."""
    via = ", ".join(f"{1e3 * d:.2f}" for d in check["via_distance_m_max"]) or "none"
    clear = check["sphere_clearance_m_min"]
    return (
        f"tip error mean {1e3 * check['tip_error_m']['mean']:.2f} max {1e3 * check['tip_error_m']['max']:.2f} mm "
        f"(vs kinematic: max {1e3 * check['tip_vs_kinematic_m']['max']:.2f} mm); trocar error max "
        f"{1e3 * check['trocar_error_m_max']:.2f} mm; sphere clearance min "
        f"{'no sphere' if not math.isfinite(clear) else f'{1e3 * clear:.1f} mm'}; via-point body distance max "
        f"[{via}] mm"
    )


# --------------------------------------------------------------------------------------------------
# Visualization: a small MuJoCo model whose mocap bodies show the arm, the via-points and the target
# --------------------------------------------------------------------------------------------------
MAX_VIA_MARKERS = 16
_BODY_PER_LINK = 8
_LINK_RGBA = ("0.95 0.85 0.55 1", "0.85 0.75 0.45 1", "0.75 0.65 0.35 1")


def visual_model_xml(params: TeleopParams, *, arm_radius_m: float = 0.008) -> str:
    """MJCF of the visualization: backbone spheres (mocap ``bb{i}``), via-point markers (``via{k}``, parked
    below the floor while unused), the tip target (``target``), the port ring, the abdominal wall plane
    (z = port height, translucent) and the proscribed sphere. Cameras ``overview`` and ``side``."""
    K = params.n_links
    n_bb = K * _BODY_PER_LINK + 1
    port = np.asarray(params.port_m)
    L = params.n_links * params.rest_length_m
    look = port + np.array([0.03, 0.0, 0.6 * L])
    lines = [
        '<mujoco model="stiffflop_teleop">',
        '  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="2048"/></visual>',
        '  <asset><texture name="grid" type="2d" builtin="checker" rgb1=".25 .27 .3" rgb2=".3 .32 .36" '
        'width="256" height="256"/><material name="grid" texture="grid" texrepeat="8 8"/></asset>',
        "  <worldbody>",
        f'    <light pos="{port[0]} {port[1] - 0.3} {port[2] + 0.6}" dir="0 0.4 -1" diffuse=".8 .8 .8"/>',
        f'    <geom name="floor" type="plane" pos="0 0 {port[2] - 0.05}" size="0.3 0.3 0.01" material="grid" '
        'contype="0" conaffinity="0"/>',
        f'    <geom name="wall" type="box" pos="{port[0]} {port[1]} {port[2]}" size="0.12 0.12 0.0005" '
        'rgba="0.9 0.6 0.6 0.15" contype="0" conaffinity="0"/>',
        f'    <geom name="port" type="cylinder" pos="{port[0]} {port[1]} {port[2]}" size="{arm_radius_m * 1.6} 0.004" '
        'rgba="0.3 0.3 0.35 0.6" contype="0" conaffinity="0"/>',
        f'    <camera name="overview" mode="targetbody" target="bb{n_bb // 2}" '
        f'pos="{look[0] + 0.25} {look[1] - 0.35} {look[2] + 0.15}"/>',
        f'    <camera name="side" pos="{look[0]} {look[1] - 0.45} {look[2]}" xyaxes="1 0 0 0 0 1"/>',
    ]
    if params.has_sphere:
        c = params.sphere_center_m
        lines.append(
            f'    <geom name="proscribed" type="sphere" pos="{c[0]} {c[1]} {c[2]}" size="{params.sphere_radius_m}" '  # type: ignore[index]
            'rgba="0.85 0.15 0.15 0.35" contype="0" conaffinity="0"/>'
        )
    for i in range(n_bb):
        rgba = _LINK_RGBA[min(i // _BODY_PER_LINK, K - 1) % len(_LINK_RGBA)]
        lines.append(
            f'    <body name="bb{i}" mocap="true"><geom type="sphere" size="{arm_radius_m}" rgba="{rgba}" '
            'contype="0" conaffinity="0"/></body>'
        )
    for k in range(MAX_VIA_MARKERS):
        lines.append(
            f'    <body name="via{k}" mocap="true" pos="0 0 -1"><geom type="sphere" size="{1.4 * arm_radius_m}" '
            'rgba="0.1 0.9 0.2 0.45" contype="0" conaffinity="0"/></body>'
        )
    lines.append(
        f'    <body name="target" mocap="true"><geom type="sphere" size="{1.2 * arm_radius_m}" rgba="0.2 0.4 1 0.4" '
        'contype="0" conaffinity="0"/></body>'
    )
    lines += ["  </worldbody>", "</mujoco>"]
    return "\n".join(lines)


class SessionView:
    """The visualization model and data; ``show(q, target, via_points)`` updates the mocap bodies."""

    def __init__(self, params: TeleopParams) -> None:
        import mujoco

        self.params = params
        self.model = mujoco.MjModel.from_xml_string(visual_model_xml(params))
        self.data = mujoco.MjData(self.model)
        self._local = ContinuumArm(n_links=params.n_links, rest_length_m=params.rest_length_m,
                                   max_elongation=params.max_elongation)  # fmt: skip
        K = params.n_links
        self._s = np.linspace(0.0, K, K * _BODY_PER_LINK + 1)
        self._mocap = lambda name: int(self.model.body_mocapid[self.model.body(name).id])
        self._bb = [self._mocap(f"bb{i}") for i in range(self._s.size)]
        self._via = [self._mocap(f"via{k}") for k in range(MAX_VIA_MARKERS)]
        self._target = self._mocap("target")

    def show(self, q: Array, target_m: Array | None = None, via_points: Sequence[Array] = ()) -> None:
        import mujoco

        pts = _Pose(self._local, np.asarray(q, dtype=float)).points(self._s)
        self.data.mocap_pos[self._bb] = pts
        for k, slot in enumerate(self._via):
            self.data.mocap_pos[slot] = via_points[k] if k < len(via_points) else (0.0, 0.0, -1.0)
        if target_m is not None:
            self.data.mocap_pos[self._target] = target_m
        mujoco.mj_forward(self.model, self.data)

    def render(self, *, camera: str = "overview", width: int = 640, height: int = 480) -> NDArray[np.uint8]:
        """An RGB frame (H, W, 3) of the current state (needs an offscreen GL context, e.g. MUJOCO_GL=egl)."""
        from stiffflop_mj.viz.render import render_frames

        return render_frames(self.model, [self.data], camera=camera, width=width, height=height)[0]


# --------------------------------------------------------------------------------------------------
# CLI: stiffflop teleop
# --------------------------------------------------------------------------------------------------
INPUTS = ("scripted", "replay", "keyboard", "studio")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``stiffflop teleop``."""
    from stiffflop_mj.transfer.task import default_task_path

    parser.description = (
        "Drive the soft arm's tip live while the nullspace controller keeps the body in the trocar, through "
        "the marked via-points and out of the proscribed sphere; optionally record the session as a "
        "demonstration CSV (for `stiffflop experiment --demo`)."
    )
    parser.add_argument(
        "--input",
        choices=INPUTS,
        default="scripted",
        help="tip input: scripted surgeon (headless, default), replay of a recorded CSV, "
        "keyboard in the MuJoCo viewer (needs a display), MuJoCo Studio web viewer",
    )
    parser.add_argument("--replay", type=Path, metavar="CSV", help="session CSV to replay (--input replay)")
    parser.add_argument(
        "--task",
        type=Path,
        default=default_task_path("tip"),
        help="task JSON giving the proscribed sphere (and a 'cut' for the script); default experiments/tasks/tip.json",
    )
    parser.add_argument("--no-sphere", action="store_true", help="ignore the task's proscribed sphere")
    parser.add_argument(
        "--sphere",
        type=float,
        nargs=4,
        metavar=("X", "Y", "Z", "R"),
        help="proscribed sphere centre and radius [m] (instead of the task's)",
    )
    parser.add_argument(
        "--task-via-points",
        action="store_true",
        help="preset the task's via-points as body via-points (besides the marked ones)",
    )
    parser.add_argument(
        "--no-nullspace", action="store_true", help="tip and trocar only: no via-point or sphere tasks (for comparison)"
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="session length [s] (default: 5 s scripted, the recording's length for replay, "
        "until quit for the interactive inputs)",
    )
    parser.add_argument("--rate", type=float, default=100.0, help="control rate [Hz] (default 100)")
    parser.add_argument("--speed", type=float, default=0.05, help="max tip speed [m/s] (default 0.05)")
    parser.add_argument("--step-mm", type=float, default=3.0, help="tip step per key press [mm] (default 3)")
    parser.add_argument("--links", type=int, default=3, help="number of links K (default 3)")
    parser.add_argument("--record", type=Path, metavar="CSV", help="write the session as a demonstration CSV")
    parser.add_argument(
        "--record-every", type=int, default=1, metavar="N", help="record every N-th control step (default 1)"
    )
    parser.add_argument("--video", type=Path, metavar="MP4", help="render the session to a video (headless)")
    parser.add_argument("--snapshot", type=Path, metavar="PNG", help="render the final state to a PNG")
    parser.add_argument(
        "--http-port", type=int, default=0, help="Studio web viewer port (--input studio; 0 = first free port >= 8080)"
    )
    parser.add_argument(
        "--physics",
        action="store_true",
        help="after the session, execute its link motion on the MuJoCo arm (shape controller, gravity) "
        "and report the same errors on the physics",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _make_source(
    args: argparse.Namespace, controller: TeleopController, task: Task | None
) -> tuple[TipInput, float | None]:
    from stiffflop_mj.teleop.inputs import KeyboardInput, ReplayInput

    if args.input == "scripted":
        duration = 5.0 if args.duration is None else args.duration
        return default_script(controller.tip_m, duration_s=duration, task=task), duration
    if args.input == "replay":
        if args.replay is None:
            raise ValueError("--input replay needs --replay CSV (a session recorded with --record)")
        src = ReplayInput.from_csv(args.replay)
        return src, (src.duration_s if args.duration is None else args.duration)
    if not (np.isfinite(args.step_mm) and args.step_mm > 0):
        raise ValueError(f"--step-mm: must be a finite number > 0, got {args.step_mm}")
    return KeyboardInput(step_m=1e-3 * args.step_mm), args.duration


def run(args: argparse.Namespace) -> int:
    """Run one session, print its summary, write the requested files."""
    from stiffflop_mj.transfer.task import load_task

    if args.input == "keyboard" and not _has_display():
        raise ValueError(
            "--input keyboard opens the MuJoCo viewer and needs a display, but neither DISPLAY nor "
            "WAYLAND_DISPLAY is set. Headless: use --input studio (MuJoCo Studio's web viewer, open the "
            "printed http://localhost:PORT/ in a browser, e.g. through `ssh -L 8080:localhost:8080`), or "
            "--input scripted / --input replay"
        )
    if args.record_every < 1:
        raise ValueError(f"--record-every: must be >= 1, got {args.record_every}")
    task = load_task(args.task) if args.task is not None else None
    overrides: dict[str, Any] = {
        "n_links": args.links, "control_rate_hz": args.rate, "max_tip_speed_m_per_s": args.speed,
    }  # fmt: skip
    if args.no_nullspace:
        overrides.update(use_sphere=False, use_via_points=False)
    if args.sphere is not None:
        x, y, z, r = args.sphere
        params = TeleopParams(sphere_center_m=(x, y, z), sphere_radius_m=r, **overrides)
    elif task is None or args.no_sphere:
        params = TeleopParams(**overrides)
    else:
        params = TeleopParams.from_task(task, **overrides)
    controller = TeleopController(params)
    if args.task_via_points and task is not None:
        for v in task.via_points_m:
            controller.mark(v)
    source, duration = _make_source(args, controller, task)

    if args.input in ("scripted", "replay"):
        log = run_session(controller, source, duration_s=duration, input_name=args.input)
    elif args.input == "keyboard":
        log = _run_keyboard(controller, source, duration)
    else:
        log = _run_studio(controller, source, duration, args.http_port)

    summary = log.summary()
    check = physics_check(log) if args.physics else None
    if check is not None:
        summary["physics"] = check
    if args.json:
        print(json.dumps(summary, indent=2))
    print(f"teleop ({args.input}): {log.summary_line()}")
    if check is not None:
        print(f"physics (MuJoCo arm, shape controller): {physics_line(check)}")
    if args.record is not None:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        extra = {"task": str(args.task)} if task is not None else {}
        write_demo_csv(session_demonstration(log, every=args.record_every, extra=extra), args.record)
        print(f"recorded -> {args.record} (a demonstration: stiffflop experiment NAME --demo {args.record})")
    if args.video is not None or args.snapshot is not None:
        _render_outputs(log, controller, video=args.video, snapshot=args.snapshot)
    return 0


def _viewer_status(controller: TeleopController, info: StepInfo | None) -> str:
    if info is None:
        return "starting"
    return (
        f"tip error {1e3 * info.tip_error_m:.2f} mm | trocar {1e3 * info.trocar_error_m:.3f} mm | "
        f"sphere clearance {1e3 * info.sphere_clearance_m:.1f} mm | via-points {len(controller.via_points)}"
    )


def _run_keyboard(controller: TeleopController, source: Any, duration: float | None) -> SessionLog:
    """The MuJoCo passive viewer; keys -> KeyboardInput.key_callback; paced to real time."""
    try:
        import mujoco.viewer
    except Exception as err:  # noqa: BLE001 - missing GLFW and the like: one clean message
        raise ValueError(f"--input keyboard: cannot load the MuJoCo viewer ({err})") from None
    from stiffflop_mj.teleop.inputs import KEY_HELP

    view = SessionView(controller.params)
    view.show(controller.q, controller.tip_m, controller.via_points)
    print(KEY_HELP)
    with mujoco.viewer.launch_passive(
        view.model, view.data, key_callback=source.key_callback, show_left_ui=False, show_right_ui=False
    ) as viewer:
        with viewer.lock():  # look at the arm (Tab / Shift+Tab bring the viewer's panels back)
            L = controller.params.n_links * controller.params.rest_length_m
            viewer.cam.lookat[:] = np.asarray(controller.params.port_m) + [0.02, 0.0, 0.6 * L]
            viewer.cam.distance, viewer.cam.azimuth, viewer.cam.elevation = 3.5 * L, 120.0, -15.0
        grid = mujoco.mjtGridPos.mjGRID_BOTTOMLEFT
        help_text = "\n".join(("Right/Left  Up/Down  PgUp/PgDn", "Insert", "Delete", "Home", "End"))
        help_what = "\n".join(("tip x / y / z", "mark via-point", "drop last via-point", "back to start", "quit"))

        def on_step(t: float, info: StepInfo) -> bool:
            if not viewer.is_running():
                return False
            with viewer.lock():
                view.show(info.q, info.target_m, controller.via_points)
            if round(t * controller.params.control_rate_hz) % 10 == 0:
                status = _viewer_status(controller, info).replace(" | ", "\n")
                viewer.set_texts([(None, grid, help_text, help_what), (None, mujoco.mjtGridPos.mjGRID_TOPRIGHT,
                                  f"t = {t:.1f} s", status)])  # fmt: skip
            viewer.sync()
            return True

        return run_session(controller, source, duration_s=duration, on_step=on_step, realtime=True,
                           input_name="keyboard")  # fmt: skip


def _run_studio(controller: TeleopController, source: Any, duration: float | None, http_port: int) -> SessionLog:
    """MuJoCo Studio's web viewer (headless: serves a page) with a button panel; paced to real time."""
    try:
        from mujoco.studio import launch_web, viewer_protocol
    except Exception as err:  # noqa: BLE001 - an install without mujoco-studio
        raise ValueError(f"--input studio: MuJoCo Studio is not available ({err})") from None
    from stiffflop_mj.teleop.inputs import KEY_HELP, studio_panel

    view = SessionView(controller.params)
    view.show(controller.q, controller.tip_m, controller.via_points)
    last: list[StepInfo | None] = [None]
    config = viewer_protocol.ViewerConfig(gfx="web", http_port=int(http_port), title="STIFF-FLOP teleop")
    handle = launch_web.launch(
        config, plugins=[studio_panel(source, status=lambda: _viewer_status(controller, last[0]))]
    )
    print("open the URL above in a browser; use the 'STIFF-FLOP teleop' panel buttons (" + KEY_HELP + ")")
    try:
        every = max(1, round(controller.params.control_rate_hz / 30.0))

        def on_step(t: float, info: StepInfo) -> bool:
            last[0] = info
            if not handle.is_running():
                return False
            if round(t * controller.params.control_rate_hz) % every == 0:
                view.show(info.q, info.target_m, controller.via_points)
                handle.sync(view.model, view.data)
            return True

        return run_session(controller, source, duration_s=duration, on_step=on_step, realtime=True,
                           input_name="studio")  # fmt: skip
    finally:
        handle.close()


def _render_outputs(
    log: SessionLog, controller: TeleopController, *, video: Path | None, snapshot: Path | None
) -> None:
    from stiffflop_mj.viz.render import iter_frames, write_png, write_video

    view = SessionView(log.params)
    marks = log.marks_t_s
    vias = log.via_points_m

    def vias_at(t: float) -> list[Array]:
        return [v for v, tm in zip(vias, marks, strict=True) if not (math.isfinite(tm) and tm > t)]

    if snapshot is not None:
        view.show(log.q[-1], log.target_m[-1], vias_at(math.inf))
        snapshot.parent.mkdir(parents=True, exist_ok=True)
        write_png(np.concatenate([view.render(), view.render(camera="side")], axis=1), snapshot)
        print(f"snapshot -> {snapshot}")
    if video is not None:
        fps = 30.0
        idx = np.unique(np.round(np.arange(0.0, log.t_s[-1] + 1e-9, 1.0 / fps) / log.params.dt_s).astype(int))
        idx = idx[idx < log.n_steps]

        def states() -> Any:
            for i in idx:
                view.show(log.q[i], log.target_m[i], vias_at(float(log.t_s[i])))
                yield view.data

        video.parent.mkdir(parents=True, exist_ok=True)
        n = write_video(iter_frames(view.model, states(), camera="overview,side"), video, fps)
        print(f"video -> {video} ({n} frames)")

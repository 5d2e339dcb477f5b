"""Shape control of the soft arm: target internal variables q = [Q_1..Q_K] -> chamber pressures.

Per segment the controller works in *shape coordinates* ``s = (Theta_x, Theta_y, dL)``
(``physics.shape_coordinates``, whose functions this module also exports): the arm's statics is linear
in them (see ``arm_model``): ``diag(K_b, K_b, K_a) s = C p + G`` with C the (3, 3) chamber matrix and G
the generalized gravity load of the segment (zero without gravity).

- **Feedforward** (inverse statics of the analytic model): ``p = C^-1 (S s* - G)``, clipped to
  [0, p_max]. Given a MuJoCo model of the arm, G (and, along a moving target, the inertial loads) is
  computed at the analytic target shape with MuJoCo's RNE and projected on s; a moving target adds the
  Kelvin-Voigt damping term ``S relaxation_time_s ds*/dt`` that cancels the arm's lag.
- **Feedback**: an integral term on the measured shape, ``z += k_i dt (s* - s_measured)``, acting as
  ``C^-1 S z``, with back-calculation anti-windup when a pressure saturates; k_i by default the stable
  gain of ``physics.stability`` (it falls with the number of segments).

``execute`` runs a whole trajectory (the physics backend of the learning experiments).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.tasks import ShapeLimits
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.chain_loads import ChainLoads
from stiffflop_mj.physics.shape_coordinates import (
    check_segments,
    pressures_from_q,
    q_from_pressures,
    q_from_shape,
    segment_stiffness,
    shape_from_q,
)
from stiffflop_mj.physics.sim import Simulation
from stiffflop_mj.physics.stability import loop_decay_rate_per_s, stable_integral_gain_per_s

__all__ = [
    "DriveResult",
    "actuation_limits",
    "clip_motion_to_actuation",
    "clip_to_actuation",
    "ShapeController",
    "execute",
    "fast_execute_params",
    "motion_joint_loads",
    "motion_loads",
    "planned_motion",
    "pressures_from_q",
    "q_from_pressures",
    "q_from_shape",
    "shape_from_q",
]

Array = NDArray[np.float64]


# --------------------------------------------------------------------------------------------------
# Actuation limits
# --------------------------------------------------------------------------------------------------
def clip_to_actuation(params: ArmParams, q: ArrayLike, *, load_offset: ArrayLike | None = None) -> Array:
    """Configurations the chambers can hold: q (..., 3K) -> (..., 3K) [m].

    The pneumatic arm reaches much less than the kinematic limits: inflation always elongates, so a bend
    beta needs an elongation of at least (max_elongation / 3) (beta / max_bend) L0 away from a chamber and
    twice that between two chambers. The pressures of the analytic statics are clipped to [0, p_max]
    and mapped back: the links whose pressures are all in range are returned as given, bit for bit (so
    the motion's loads of an unclipped sample need not be computed again); the others lose bend and/or
    gain length. ``load_offset`` (..., K, 3) [N m, N m, N]: extra generalized loads the chambers must also
    supply (gravity, inertia; ``ShapeController.load`` minus the springs), held fixed.
    """
    C = params.chamber_matrix()
    check_segments(params, q, "q")
    s = shape_from_q(q, params.rest_length_m)
    g = 0.0 if load_offset is None else np.asarray(load_offset, dtype=np.float64)
    if load_offset is not None and (np.shape(g)[-2:] != (params.n_segments, 3) or not np.all(np.isfinite(g))):
        raise ValueError(f"load_offset: expected finite loads of shape (..., {params.n_segments}, 3), got shape "
                         f"{np.shape(g)}")
    return _clip_shapes(params, q, s, g, segment_stiffness(params), C, np.linalg.inv(C).T)


def clip_motion_to_actuation(ctrl: ShapeController, q_traj: ArrayLike, duration_s: float) -> Array:
    """``clip_to_actuation(ctrl.params, q, load_offset=motion_loads(ctrl, q, duration_s))``, bit for bit,
    reusing the motion's shapes and the controller's chamber matrices: q(t) (T, 3K) -> (T, 3K) [m]."""
    shapes, _, loads = planned_motion(ctrl, q_traj, duration_s)
    g = loads - ctrl._S * shapes  # motion_loads
    if not np.isfinite(g).all():
        raise ValueError("q_traj: the motion's loads are not finite")
    return _clip_shapes(ctrl.params, q_traj, shapes, g, ctrl._S, ctrl._C, ctrl._CinvT)


def rows_matmul(a: Array, m: Array) -> Array:
    """``a @ m`` for rows a (..., n) and a matrix m (n, p) as one 2-D product: one BLAS call instead of one
    per 2-D slice of a (several times faster for (T, K, 3)), each entry the same dot product (bit for bit)."""
    return (a.reshape(-1, a.shape[-1]) @ m).reshape(a.shape[:-1] + (m.shape[-1],))


def _clip_shapes(params: ArmParams, q: ArrayLike, s: Array, g: Array | float, S: Array, C: Array,
                 CinvT: Array) -> Array:
    """The projection of :func:`clip_to_actuation` for the shapes s (..., K, 3) of q and the loads g."""
    held = rows_matmul(S * s + g, CinvT)
    p = np.clip(held, 0.0, params.p_max_pa)
    keep = (p == held).all(axis=-1)
    given = np.broadcast_to(np.asarray(q, dtype=np.float64).reshape(s.shape), p.shape)
    if keep.all():
        return given.reshape(p.shape[:-2] + (-1,)).copy()
    out = q_from_shape((rows_matmul(p, C.T) - g) / S, params.rest_length_m)
    links = out.reshape(p.shape)
    links[keep] = given[keep]
    return out


def actuation_limits(params: ArmParams, *, margin: float = 0.05, load_offset: ArrayLike | None = None) -> ShapeLimits:
    """The chambers' pressure range as shape limits for the IK solvers (``kinematics.tasks.ShapeLimits``).

    Bounded quantity: each chamber's pressure / p_max holding the link shape, C^-1 (S s + G) / p_max,
    kept within [margin, 1 - margin] (the margin is headroom for the feedback to correct model errors).
    ``load_offset`` (K, 3) or (T, K, 3) [N m, N m, N]: the loads G besides the springs (gravity and the
    motion's inertia and damping, e.g. from :func:`motion_loads`), per trajectory sample if (T, K, 3).
    """
    if not (math.isfinite(margin) and 0.0 <= margin < 0.5):
        raise ValueError(f"margin must be in [0, 0.5), got {margin!r}")
    Cinv = np.linalg.inv(params.chamber_matrix())
    M = Cinv * segment_stiffness(params)[None, :] / params.p_max_pa
    off = None
    if load_offset is not None:
        G = np.asarray(load_offset, dtype=np.float64)
        if G.ndim not in (2, 3) or G.shape[-2:] != (params.n_segments, 3):
            raise ValueError(f"load_offset: expected shape (K, 3) or (T, K, 3) with K = {params.n_segments}, "
                             f"got {G.shape}")
        off = G @ Cinv.T / params.p_max_pa
    return ShapeLimits(M, margin, 1.0 - margin, off)


# --------------------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriveResult:
    """Outcome of ``ShapeController.drive``: converged flag, time spent [s], final position error [m]
    (max over segment ends of |FK(q_measured) - FK(q_target)|), the final pressures (K, 3) [Pa], the
    integral gain used [1/s] (0: no gain keeps the loop stable at the target, ``physics.stability``)."""

    converged: bool
    time_s: float
    error_m: float
    pressures_pa: Array
    integral_gain_per_s: float = math.nan


class ShapeController:
    """Feedforward inverse statics/dynamics plus integral feedback on the measured shape (module docstring).

    ``params``: the arm's ``ArmParams``, a ``Simulation`` (its params, and its model for the loads), or a
    ``kinematics.ContinuumArm`` (default ``ArmParams`` with its K, L0 and limits).
    ``model``: a model containing the arm; when given, the feedforward includes the chain's gravity and
    inertial loads (MuJoCo's recursive Newton-Euler at the analytic shape); without it, only the
    springs and dampers of the analytic statics.
    ``integral_gain_per_s``: k_i of the feedback; default (None) ``physics.stability``'s stable gain: at
    the straight, fully elongated arm for ``update`` and ``track``, at its target for ``drive``.
    """

    def __init__(self, params: ArmParams | Simulation | ContinuumArm, *, model: mujoco.MjModel | None = None,
                 integral_gain_per_s: float | None = None) -> None:
        if isinstance(params, Simulation):
            model = params.model if model is None else model
            params = params.params
        elif isinstance(params, ContinuumArm):
            params = ArmParams.for_arm(params)
        if not isinstance(params, ArmParams):
            raise ValueError(
                f"params must be an ArmParams, Simulation or ContinuumArm, got {type(params).__name__}")
        self._auto_gain = integral_gain_per_s is None
        if not (self._auto_gain or (math.isfinite(integral_gain_per_s) and integral_gain_per_s >= 0)):
            raise ValueError(f"integral_gain_per_s must be >= 0, got {integral_gain_per_s!r}")
        self.params = params
        self._gain = None if integral_gain_per_s is None else float(integral_gain_per_s)
        self._C = params.chamber_matrix()
        self._Cinv = np.linalg.inv(self._C)
        self._CinvT = self._Cinv.T
        self._CT = self._C.T
        self._S = segment_stiffness(params)
        self._rne: ChainLoads | None = None
        self._motion_cache: tuple[Any, tuple[Any, ...]] | None = None
        if model is not None:
            if not isinstance(model, mujoco.MjModel):
                raise ValueError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
            self._rne = ChainLoads(model, params)
        self.reset()

    @property
    def integral_gain_per_s(self) -> float:
        """k_i [1/s] of ``update`` and ``track`` (the default computed on first use)."""
        if self._gain is None:
            self._gain = stable_integral_gain_per_s(self.params)
        return self._gain

    @property
    def n_segments(self) -> int:
        return self.params.n_segments

    def reset(self) -> None:
        """Clear the integral state."""
        self._z = np.zeros((self.n_segments, 3))

    def _check_q(self, q: ArrayLike, name: str = "q_target") -> Array:
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (3 * self.n_segments,):
            raise ValueError(f"{name}: expected shape ({3 * self.n_segments},), got {qa.shape}")
        if not np.all(np.isfinite(qa)):
            raise ValueError(f"{name}: contains NaN or inf")
        return qa

    # ---- feedforward ----------------------------------------------------------------------------------
    def load(self, shape: ArrayLike, shape_rate: ArrayLike | None = None,
             shape_accel: ArrayLike | None = None) -> Array:
        """Generalized force (K, 3) [N m, N m, N] the chambers must supply to move along s(t).

        Springs and Kelvin-Voigt dampers ``S (s + tau_r ds/dt)`` plus, with a model, the chain's gravity,
        inertia and Coriolis loads (projected on the shape coordinates) and the joint armature.
        """
        s = np.asarray(shape, dtype=np.float64)
        v = np.zeros_like(s) if shape_rate is None else np.asarray(shape_rate, dtype=np.float64)
        a = np.zeros_like(s) if shape_accel is None else np.asarray(shape_accel, dtype=np.float64)
        want = (self.n_segments, 3)
        for name, x in (("shape", s), ("shape_rate", v), ("shape_accel", a)):
            if x.shape != want:
                raise ValueError(f"{name}: expected shape {want} (one row per segment), got {x.shape}")
        p = self.params
        out = self._S * (s + p.relaxation_time_s * v + p.armature_timeconst_s**2 * a)
        if self._rne is not None:
            out = out + self._rne(s, v, a)
        return out

    def static_loads(self, shape: ArrayLike) -> tuple[Array, Array]:
        """``load(shape)`` and ``joint_loads(shape)`` from one RNE call (the same numbers)."""
        if self._rne is None:
            raise ValueError("controller: joint loads need a controller built with a model")
        out = self.load(shape)
        return out, self._rne.joint_forces.copy()

    def joint_loads(self, shape: ArrayLike) -> Array:
        """Per-joint static loads (J,) of the chain at the uniform shape (K, 3) (gravity; ordered as in
        :func:`motion_joint_loads`). Needs a controller with a model."""
        if self._rne is None:
            raise ValueError("controller: joint loads need a controller built with a model")
        s = np.asarray(shape, dtype=np.float64)
        self._rne(s, np.zeros_like(s), np.zeros_like(s))
        return self._rne.joint_forces.copy()

    def pressures_for_load(self, load: ArrayLike) -> tuple[Array, bool]:
        """Pressures (K, 3) [Pa] supplying a generalized load (K, 3), clipped; and whether clipping occurred."""
        p = np.asarray(load, dtype=np.float64) @ self._Cinv.T
        clipped = np.clip(p, 0.0, self.params.p_max_pa)
        return clipped, bool(np.any(np.abs(clipped - p) > 1e-9 * self.params.p_max_pa))

    def feedforward(self, q_target: ArrayLike) -> Array:
        """Open-loop pressures (K, 3) [Pa] holding target q (3K,) [m] (inverse statics, clipped to [0, p_max])."""
        q = self._check_q(q_target)
        return self.pressures_for_load(self.load(shape_from_q(q, self.params.rest_length_m)))[0]

    def reachable(self, q_target: ArrayLike, *, margin: float = 0.0) -> bool:
        """Whether the unclipped feedforward pressures lie within [margin, 1 - margin] p_max."""
        q = self._check_q(q_target)
        p = self.load(shape_from_q(q, self.params.rest_length_m)) @ self._Cinv.T
        lo, hi = margin * self.params.p_max_pa, (1 - margin) * self.params.p_max_pa
        return bool(np.all((p >= lo) & (p <= hi)))

    def clip_to_reachable(self, q: ArrayLike, *, iterations: int = 10, relaxation: float = 0.6) -> Array:
        """Like ``clip_to_actuation`` but with the model's static loads (gravity): q (..., 3K) -> (..., 3K).

        Per configuration, the feedforward pressures are clipped to [0, p_max] and the shape they hold is
        solved by a relaxed fixed-point iteration on the load (approximate: the projected load of the
        uniform shape).
        """
        qa = np.asarray(q, dtype=np.float64)
        flat = qa.reshape(-1, qa.shape[-1]) if qa.ndim > 1 else qa[None]
        if flat.shape[-1] != 3 * self.n_segments:
            raise ValueError(f"q: expected a trailing dimension {3 * self.n_segments}, got shape {qa.shape}")
        L0 = self.params.rest_length_m
        out = np.empty_like(flat)
        for i, row in enumerate(flat):
            s = shape_from_q(row, L0)
            raw = self.load(s) @ self._Cinv.T
            p = np.clip(raw, 0.0, self.params.p_max_pa)
            if np.array_equal(p, raw):
                out[i] = row
                continue
            for _ in range(iterations):  # C p = S s + R(s), R the chain's static (gravity) load
                s_next = (p @ self._C.T - (self.load(s) - self._S * s)) / self._S
                s = s + relaxation * (s_next - s)
            out[i] = q_from_shape(s, L0)
        return out.reshape(qa.shape)

    # ---- feedback -------------------------------------------------------------------------------------
    def update(self, sim: Simulation, shape_target: Array, dt_s: float, *, load: Array | None = None,
               integrate: bool = True, gain_per_s: float | None = None) -> Array:
        """One control step: integrate the shape error over dt_s, command and return pressures (K, 3).

        ``load`` (K, 3) is the feedforward generalized force for the target (default: its statics);
        ``integrate=False`` holds the integral (conditional integration during large transients);
        ``gain_per_s`` overrides ``integral_gain_per_s`` for this step.
        """
        ff = self.load(shape_target) if load is None else load
        if integrate:
            ki = self.integral_gain_per_s if gain_per_s is None else gain_per_s
            self._z += ki * dt_s * (shape_target - sim.measured_shape())
        raw = (ff + self._S * self._z) @ self._CinvT
        if not np.isfinite(raw).all():  # never command NaN pressures: they reach MuJoCo unchecked
            raise ValueError("shape_target, load or dt_s: NaN or inf (the pressures would not be finite)")
        p = np.minimum(np.maximum(raw, 0.0), self.params.p_max_pa)  # np.clip, without its overhead
        if (p != raw).any():  # back-calculation: keep the integral consistent with the applied pressures
            self._z = (p @ self._CT - ff) / self._S
        sim._set_pressures_clipped(p)
        return p

    def track(self, sim: Simulation, q_target: ArrayLike, dt_s: float, *, q_rate: ArrayLike | None = None,
              q_accel: ArrayLike | None = None) -> Array:
        """Per-step tracking at control rate: command pressures toward q_target (3K,) for the next dt_s [s].

        ``q_rate`` (3K,) [m/s] and ``q_accel`` [m/s^2], the target's time derivatives, feed the damping and
        inertial terms of the feedforward (finite differences of the shape coordinates).
        """
        q = self._check_q(q_target)
        L0 = self.params.rest_length_m
        s = shape_from_q(q, L0)
        v = a = None
        if q_rate is not None:
            qd = self._check_q(q_rate, "q_rate")
            h = 1e-4 * L0 / max(float(np.max(np.abs(qd))), 1e-12)
            plus, minus = shape_from_q(q + h * qd, L0), shape_from_q(q - h * qd, L0)
            v = (plus - minus) / (2 * h)
            if q_accel is not None:
                qdd = self._check_q(q_accel, "q_accel")
                a = (plus - 2 * s + minus) / h**2 + (shape_from_q(q + h * qdd, L0) - s) / h
        return self.update(sim, s, dt_s, load=self.load(s, v, a))

    def drive(self, sim: Simulation, q_target: ArrayLike, *, tol_m: float | None = None,
              max_time_s: float | None = None, control_dt_s: float = 0.01, speed_tol_m_per_s: float = 1e-3,
              integrate_below_m_per_s: float = 0.02, reset: bool = True) -> DriveResult:
        """Closed loop to a fixed target: feedforward + integral feedback until the segment-end position
        error is below tol_m (default 0.05 % of the arm length) and the arm is at rest, or max_time_s.
        With the default gain, k_i is ``physics.stability``'s stable gain at the target shape; the default
        max_time_s is 12 time constants of the slowest mode of the loop linearized there, in [6, 60] s.

        The integral only runs while the segment ends move slower than integrate_below_m_per_s, so the
        large transient towards a distant target does not wind it up (and excite the arm's sway)."""
        q = self._check_q(q_target)
        p = self.params
        tol = 5e-4 * p.arm_length_m if tol_m is None else float(tol_m)
        s = shape_from_q(q, p.rest_length_m)
        ff = self.load(s)
        ki = self.integral_gain_per_s
        pressures = np.clip(ff @ self._CinvT, 0.0, p.p_max_pa)
        if self._auto_gain:
            ki = stable_integral_gain_per_s(p, s, pressures)
        if max_time_s is None:  # 12 time constants of the loop's slowest mode, at least 6 s
            decay = loop_decay_rate_per_s(p, s, pressures, ki) if ki > 0 else 0.0
            max_time_s = min(60.0, max(6.0, 12.0 / decay)) if decay > 0 else 6.0
        for name, v in (("tol_m", tol), ("max_time_s", max_time_s), ("control_dt_s", control_dt_s)):
            if not (math.isfinite(v) and v > 0):  # an infinite time would never end the loop
                raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")
        if reset:
            self.reset()
        target_ends = p.arm.link_frames(q)[0]
        n = max(1, round(control_dt_s / sim.timestep))
        dt = n * sim.timestep
        t0 = sim.time
        prev = sim.segment_ends()
        err, speed = float("inf"), 0.0
        while sim.time - t0 < max_time_s:
            pressures = self.update(sim, s, dt, load=ff, integrate=speed < integrate_below_m_per_s, gain_per_s=ki)
            sim.step(n)
            ends = sim.segment_ends()
            # the analytic kinematics of the measured q passes exactly through the measured ends
            err = float(np.max(np.linalg.norm(ends - target_ends, axis=-1)))
            speed = float(np.max(np.linalg.norm(ends - prev, axis=-1))) / dt
            prev = ends
            if err < tol and speed < speed_tol_m_per_s:
                return DriveResult(True, sim.time - t0, err, pressures, ki)
        return DriveResult(False, sim.time - t0, err, sim.pressures(), ki)


# --------------------------------------------------------------------------------------------------
# Trajectory execution (physics backend)
# --------------------------------------------------------------------------------------------------
def fast_execute_params(**overrides: object) -> ArmParams:
    """ArmParams for many fast rollouts: N = 5 bodies per segment and a 5 ms step (``overrides`` win).

    With K = 3 and gravity, ``execute`` of T = 100 samples over 4 s costs about a quarter of the CPU time of
    N = 10 at 2 ms, for a tip error vs the analytic model of ~0.13 % (max ~0.43 %) of K L0 instead of ~0.11 %
    (max ~0.29 %) on smooth trajectories (experiments/bench_physics.py measures both).
    """
    kwargs: dict[str, object] = {"n_bodies": 5, "timestep_s": 0.005}
    kwargs.update(overrides)
    return ArmParams(**kwargs)  # type: ignore[arg-type]


def _motion(ctrl: ShapeController, q: Array, duration_s: float) -> tuple[Array, Array, Array, Array | None]:
    """Shapes, shape rates and the generalized loads (T, K, 3) of q(t) (T, 3K) sampled over duration_s;
    and, with a model, the chain's joint loads (T, J) (see :func:`motion_joint_loads`)."""
    key = (q.shape, q.tobytes(), float(duration_s))
    cached = ctrl._motion_cache
    if cached is not None and cached[0] == key:  # PhysicsBackend asks twice when clipping changes nothing
        return cached[1][:4]
    shapes = shape_from_q(q, ctrl.params.rest_length_m)
    sample_dt = duration_s / (q.shape[0] - 1)
    rates = _gradient(shapes, sample_dt)
    accels = _gradient(rates, sample_dt)
    p = ctrl.params
    loads = ctrl._S * (shapes + p.relaxation_time_s * rates + p.armature_timeconst_s**2 * accels)
    joints = None
    if ctrl._rne is not None:
        chain, joints = _chain_batch(ctrl._rne, cached, shapes, rates, accels)
        loads = loads + chain
    out = (shapes, rates, loads, joints, accels, chain if joints is not None else None)
    for a in out:
        if a is not None:
            a.flags.writeable = False
    ctrl._motion_cache = (key, out)
    return out[:4]


def _gradient(f: Array, h: float) -> Array:
    """``np.gradient(f, h, axis=0)``: the same operations (uniform spacing h, first-order edges)."""
    out = np.empty_like(f)
    out[1:-1] = (f[2:] - f[:-2]) / (2.0 * h)
    out[0] = (f[1] - f[0]) / h
    out[-1] = (f[-1] - f[-2]) / h
    return out


def _chain_batch(rne: ChainLoads, cached: Any, shapes: Array, rates: Array, accels: Array) -> tuple[Array, Array]:
    """``rne.batch``, reusing the rows of the cached motion whose shape, rate and acceleration are the same
    (a projected q(t) differs from its request only where it was clipped): the same numbers."""
    if cached is None or cached[1][0].shape != shapes.shape or cached[1][5] is None:
        return rne.batch(shapes, rates, accels)
    old_s, old_v, _, old_j, old_a, old_chain = cached[1]
    flat = shapes.shape[0], -1
    redo = np.flatnonzero(((shapes != old_s).reshape(flat) | (rates != old_v).reshape(flat)
                           | (accels != old_a).reshape(flat)).any(axis=1))  # fmt: skip
    if redo.size == shapes.shape[0]:  # another motion: no row to reuse
        return rne.batch(shapes, rates, accels)
    chain, joints = old_chain.copy(), old_j.copy()
    if redo.size:
        chain[redo], joints[redo] = rne.batch(shapes[redo], rates[redo], accels[redo])
    return chain, joints


def motion_joint_loads(ctrl: ShapeController, q_traj: ArrayLike, duration_s: float) -> Array:
    """Per-joint loads (T, J) [N m or N] of the chain moving uniformly along q(t) (T, 3K) over duration_s:
    MuJoCo's RNE (gravity, inertia, Coriolis) at every sample, the joints ordered as the hinges
    (K, N, 2) then the slides (K, N - 1) of ``sim.chain_addresses``. Needs a controller with a model."""
    q = np.asarray(q_traj, dtype=np.float64)
    if ctrl._rne is None:
        raise ValueError("controller: joint loads need a controller built with a model")
    planned_motion(ctrl, q, duration_s)  # validates q_traj and fills the cache
    return _motion(ctrl, q, duration_s)[3]  # type: ignore[return-value]


def planned_motion(ctrl: ShapeController, q_traj: ArrayLike, duration_s: float) -> tuple[Array, Array, Array]:
    """The motion q(t) (T, 3K) sampled over duration_s [s] as the controller plans it: shapes (T, K, 3),
    shape rates (T, K, 3) [1/s] and the whole generalized load (T, K, 3) [N m, N m, N] the chambers supply
    (springs, dampers, armature and, with a model, the chain's gravity and inertia). Read-only arrays."""
    q = np.asarray(q_traj, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3 * ctrl.n_segments or q.shape[0] < 2:
        raise ValueError(f"q_traj: expected shape (T >= 2, {3 * ctrl.n_segments}), got {q.shape}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s!r}")
    return _motion(ctrl, q, duration_s)[:3]


def motion_loads(ctrl: ShapeController, q_traj: ArrayLike, duration_s: float) -> Array:
    """Loads (T, K, 3) [N m, N m, N] the chambers supply along q(t) (T, 3K) besides the springs: gravity,
    inertia and damping (what ``execute`` feeds forward), for :func:`actuation_limits` and
    :func:`clip_to_actuation`."""
    shapes, _, loads = planned_motion(ctrl, q_traj, duration_s)
    return loads - ctrl._S * shapes


def execute(sim_or_params: Simulation | ArmParams, q_traj: ArrayLike, duration_s: float, *,
            controller: ShapeController | None = None, n_per_link: int = 10, settle_s: float = 0.6,
            control_dt_s: float = 0.01) -> Array:
    """Run q(t) on the physics arm and return the backbone at the T sample times: (T, K*n+1, 3) [m].

    ``q_traj`` (T, 3K) holds targets at t_j = j duration_s / (T - 1). The arm is placed at the uniform
    analytic shape of q_traj[0] and held there under closed-loop control for settle_s; then it tracks
    q(t), interpolated linearly in shape coordinates, with the controller at control_dt_s, the
    feedforward including the damping and inertial loads of the motion (finite differences of the
    samples). Points are in the arm base frame. A ``Simulation`` is reset first; ``ArmParams`` builds one.
    """
    sim = Simulation(params=sim_or_params) if isinstance(sim_or_params, ArmParams) else sim_or_params
    if not isinstance(sim, Simulation):
        raise ValueError(
            f"sim_or_params must be a Simulation or ArmParams, got {type(sim_or_params).__name__}")
    p = sim.params
    K = p.n_segments
    q = np.asarray(q_traj, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3 * K or q.shape[0] < 2:
        raise ValueError(f"q_traj: expected shape (T >= 2, {3 * K}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("q_traj: contains NaN or inf")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s!r}")
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise ValueError(f"settle_s must be >= 0, got {settle_s!r}")
    if not isinstance(n_per_link, int | np.integer) or n_per_link < 1:
        raise ValueError(f"n_per_link must be an integer >= 1, got {n_per_link!r}")
    ctrl = ShapeController(sim) if controller is None else controller
    if ctrl.params.n_segments != K:
        raise ValueError("controller: its arm has a different number of segments than the simulation")
    T = q.shape[0]
    N = p.n_bodies
    shapes, rates, loads, _ = _motion(ctrl, q, duration_s)
    sample_dt = duration_s / (T - 1)
    sim.reset()
    ctrl.reset()
    s0 = shapes[0]
    sim.set_chain_shape(np.broadcast_to(s0[:, None, :2] / N, (K, N, 2)),
                        np.broadcast_to(s0[:, 2:3] / (N - 1), (K, N - 1)))
    n = max(1, round(control_dt_s / sim.timestep))
    dt = n * sim.timestep
    static0 = ctrl.load(s0)
    for _ in range(round(settle_s / dt)):
        ctrl.update(sim, s0, dt, load=static0)
        sim.step(n)
    # start on the trajectory: the chain already moves with the target's initial rate
    sim.set_chain_velocity(np.broadcast_to(rates[0][:, None, :2] / N, (K, N, 2)),
                           np.broadcast_to(rates[0][:, 2:3] / (N - 1), (K, N - 1)))
    polylines = np.empty((T, K, N + 2, 3))  # the backbone of every sample, sampled at the end
    polylines[0] = sim._polylines()
    # the control schedule: per control step its sample interval j, physics steps and the mid-interval
    # weight w of the targets (linear in shape coordinates and loads), computed for all steps at once
    sample_of, n_steps, h_of, w_of = [], [], [], []
    t_local = 0.0
    for j in range(1, T):
        t_end = j * sample_dt
        while t_local < t_end - 1e-9:
            steps = min(n, max(1, round((t_end - t_local) / sim.timestep)))
            h = steps * sim.timestep
            sample_of.append(j)
            n_steps.append(steps)
            h_of.append(h)
            w_of.append(min(1.0, (t_local + 0.5 * h - (j - 1) * sample_dt) / sample_dt))
            t_local += h
    jj = np.asarray(sample_of)
    w = np.asarray(w_of)[:, None, None]
    targets = shapes[jj - 1] + w * (shapes[jj] - shapes[jj - 1])
    step_loads = loads[jj - 1] + w * (loads[jj] - loads[jj - 1])
    last = len(sample_of) - 1
    for k, j in enumerate(sample_of):
        ctrl.update(sim, targets[k], h_of[k], load=step_loads[k])
        sim.step(n_steps[k])
        if k == last or sample_of[k + 1] != j:
            polylines[j] = sim._polylines()
    return Simulation.backbone_from_polylines(polylines, n_per_link)

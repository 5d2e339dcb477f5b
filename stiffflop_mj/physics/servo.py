"""Trajectories executed by the model itself: chamber servos driven by set-points known in advance.

With ``ArmParams.servo_stiffness_ratio`` > 0 every chamber actuator is a servo on its own length l (its
fixed tendon): pressure ``p = clip(u - kp (l + tau_r dl/dt), 0, p_max)`` for the set-point u (MuJoCo's
affine bias and force range; ``ArmParams.servo_gain_pa_per_m``). The shape controller's feedforward
becomes the set-point: per physics step, at mid-step, ``u = C^-1 G(t) + kp (l*(t) + tau_r dl*/dt)`` with
G the generalized load of the planned motion (springs, Kelvin-Voigt dampers, armature and, from
MuJoCo's RNE, the chain's gravity and inertia: ``control.motion_loads``) and l* the chamber lengths
of the target shape (``l* = s* C / A``, linear in the shape coordinates s*). At the target the servo
term vanishes and the pressures are those of the feedforward; away from it the servos pull back, with
the chambers' pressure range as their force range. A trial is then an open-loop control sequence, so
:class:`ServoRollouts` runs a batch of trials in one ``mujoco.rollout`` call on its threads and reads
the body points from the model's framepos sensors (in the arm base frame).

Each trial starts like ``control.execute``: the arm placed at the uniform shape of q(t_0), held there
for ``settle_s``, then started with the target's initial rate. Every trial is simulated on its own
(own initial state, zero warm-start), so the results do not depend on the batch or the thread count.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.control import ShapeController, motion_joint_loads, planned_motion, rows_matmul
from stiffflop_mj.physics.shape_fit import fit_shapes
from stiffflop_mj.physics.sim import Simulation, SimulationDiverged, arm_prefix, chain_addresses

__all__ = ["ChainSag", "ServoPlan", "ServoRollouts", "execute_in_simulation", "servo_plan"]

Array = NDArray[np.float64]
_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS


class ServoPlan:
    """The set-points of one trial: ``start`` (K, 3) shape at t_0, ``start_rate`` (K, 3) its rate [1/s],
    ``hold`` (3K,) set-points of the settling phase, ``controls`` (n, 3K) one row per physics step of
    the motion, ``samples`` (T,) the step counts at which the samples fall (0 = the motion's start)."""

    def __init__(self, start: Array, start_rate: Array, hold: Array, controls: Array, samples: NDArray[np.int64]):
        self.start, self.start_rate, self.hold = start, start_rate, hold
        self.controls, self.samples = controls, samples


def _check(params: ArmParams, q: Array, duration_s: float) -> Array:
    K = params.n_segments
    qa = np.asarray(q, dtype=np.float64)
    if qa.ndim != 2 or qa.shape[1] != 3 * K or qa.shape[0] < 2:
        raise ValueError(f"q_traj: expected shape (T >= 2, {3 * K}), got {qa.shape}")
    if not np.isfinite(qa).all():
        raise ValueError("q_traj: contains NaN or inf")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s must be positive, got {duration_s!r}")
    return qa


class ChainSag:
    """How far the chain's segment ends fall from a uniform shape when its joints carry uneven loads.

    The chamber tendons pull every hinge (and every slide) of a segment alike, so under per-joint loads f
    (gravity, inertia: ``control.motion_joint_loads``) joint k settles at the uniform value plus
    ``-(f_k - mean_segment f) / k_joint``: the joint sums (what the servos hold) are unchanged but the
    segment ends move. ``__call__(shapes, joint_loads)`` gives the shift (T, K, 3) of the shape fitted to
    the ends (``shape_fit.fit_shape``), from the model's kinematics at those poses.
    """

    def __init__(self, model: mujoco.MjModel, params: ArmParams) -> None:
        self.model, self.params = model, params
        self.data = mujoco.MjData(model)
        self._hq, self._sq, _, _ = chain_addresses(model)
        prefix = arm_prefix(model)
        site = mujoco.mjtObj.mjOBJ_SITE
        self._base = mujoco.mj_name2id(model, site, prefix + "base")
        self._ends = np.array([mujoco.mj_name2id(model, site, f"{prefix}seg{i}_end")
                               for i in range(1, params.n_segments + 1)])  # fmt: skip

    def __call__(self, shapes: Array, joint_loads: Array) -> Array:
        p, m, d = self.params, self.model, self.data
        K, N = p.n_segments, p.n_bodies
        nh = K * N * 2
        fh = joint_loads[:, :nh].reshape(-1, K, N, 2)
        fs = joint_loads[:, nh:].reshape(-1, K, N - 1)
        add = np.add.reduce  # x.mean(axis, keepdims=True) is add.reduce(x, axis, keepdims=True) / count
        dh = -(fh - add(fh, axis=2, keepdims=True) / N) / p.hinge_stiffness_nm_per_rad
        dsl = -(fs - add(fs, axis=2, keepdims=True) / (N - 1)) / p.slide_stiffness_n_per_m
        T = shapes.shape[0]
        qpos = np.empty((T, m.nq))
        qpos[...] = m.qpos0  # the other joints at qpos0
        qpos[:, self._hq] = shapes[:, :, None, :2] / N + dh
        qpos[:, self._sq] = shapes[:, :, 2:3] / (N - 1) + dsl
        xpos = np.empty((T, m.nsite, 3))
        kinematics, dq, site = mujoco.mj_kinematics, d.qpos, d.site_xpos
        for row, out in zip(qpos, xpos, strict=True):  # [...] = : the cheapest copy into an array
            dq[...] = row
            kinematics(m, d)
            out[...] = site
        base = self._base  # the joints above the base site stay at qpos0: one base frame for all poses
        ends = np.zeros((T, K + 1, 3))
        ends[:, 1:] = rows_matmul(xpos[:, self._ends] - xpos[:, base, None], d.site_xmat[base].reshape(3, 3))
        return fit_shapes(ends, p.rest_length_m) - shapes


def servo_plan(ctrl: ShapeController, sag: ChainSag | None, q_traj: ArrayLike, duration_s: float,
               timestep_s: float) -> ServoPlan:
    """Set-points of the chamber servos (module docstring) for q(t) (T, 3K) sampled over duration_s [s],
    one row per physics step of timestep_s [s]; targets linear in shape coordinates and loads between
    samples, taken at mid-step. With ``sag``, the servos' target shape is moved against the chain's sag
    under its joint loads so that the segment ends (not only the joint sums) reach q(t)."""
    p = ctrl.params
    if p.servo_stiffness_ratio <= 0:
        raise ValueError("params: servo_stiffness_ratio must be > 0 for servo set-points")
    q = _check(p, np.asarray(q_traj, dtype=np.float64), duration_s)
    T = q.shape[0]
    S = ctrl._S
    shapes, rates, loads = planned_motion(ctrl, q, duration_s)
    held, hold_shape = shapes, shapes[0]
    if sag is None:
        hold_load = ctrl.load(shapes[0])
    else:  # the motion's samples and, last, the start held at rest: one pass
        joints = motion_joint_loads(ctrl, q, duration_s)
        hold_load, hold_joints = ctrl.static_loads(shapes[0])
        shift = sag(np.concatenate([shapes, shapes[:1]]), np.concatenate([joints, hold_joints[None]]))
        held, hold_shape = shapes - shift[:-1], shapes[0] - shift[-1]
        loads = loads + S * (held - shapes)
        hold_load = hold_load + S * (hold_shape - shapes[0])
    C, to_pressure = ctrl._C, ctrl._CinvT
    kp, tau = p.servo_gain_pa_per_m, p.relaxation_time_s
    n, j, j1, w, samples = _schedule(T, float(duration_s), float(timestep_s))

    def lerp(a: Array) -> Array:  # a[j] + w * (a[j + 1] - a[j])
        a0 = a.take(j, axis=0)
        return a0 + w * (a.take(j1, axis=0) - a0)

    s_t, v_t, g_t = lerp(held), lerp(rates), lerp(loads)
    controls = rows_matmul(g_t, to_pressure) + kp * rows_matmul(s_t + tau * v_t, C) / p.chamber_area_m2
    hold = hold_load @ to_pressure + kp * (hold_shape @ C) / p.chamber_area_m2
    return ServoPlan(shapes[0], rates[0], hold.reshape(-1), controls.reshape(n, -1), samples.copy())


@functools.lru_cache(maxsize=16)
def _schedule(T: int, duration_s: float, timestep_s: float) -> tuple[int, NDArray[np.int64], NDArray[np.int64],
                                                                        Array, NDArray[np.int64]]:
    """The interpolation of T samples over duration_s at the mid-points of the physics steps of timestep_s
    (step count n, sample intervals [j, j + 1] (n,), weights w (n, 1, 1)) and the step of every sample (T,)."""
    sample_dt = duration_s / (T - 1)
    n = max(1, round(duration_s / timestep_s))
    x = np.minimum((np.arange(n) + 0.5) * timestep_s / sample_dt, T - 1.0)
    j = np.minimum(np.floor(x).astype(np.int64), T - 2)
    w = (x - j)[:, None, None]
    samples = np.minimum(np.rint(np.arange(T) * sample_dt / timestep_s).astype(np.int64), n)
    j1 = j + 1
    for a in (j, j1, w, samples):
        a.flags.writeable = False
    return n, j, j1, w, samples


class ServoRollouts:
    """Batches of trials of the servo arm alone (no hooks), each one ``mujoco.rollout`` call per phase.

    ``params``: the arm's ``ArmParams`` (``servo_stiffness_ratio`` > 0); ``nthread``: rollout threads.
    ``run(q_trajs, duration_s)`` returns the body points of every trial.
    """

    def __init__(self, params: ArmParams, *, nthread: int = 1, settle_s: float = 0.6) -> None:
        if not isinstance(params, ArmParams) or params.servo_stiffness_ratio <= 0:
            raise ValueError("params: an ArmParams with servo_stiffness_ratio > 0 is needed")
        if not isinstance(nthread, int | np.integer) or nthread < 1:
            raise ValueError(f"nthread must be an integer >= 1, got {nthread!r}")
        if not (math.isfinite(settle_s) and settle_s >= 0):
            raise ValueError(f"settle_s must be >= 0, got {settle_s!r}")
        self.sim = Simulation(params=params)
        self.params, self.model = params, self.sim.model
        self.controller = ShapeController(self.sim)
        self.sag = ChainSag(self.model, params)
        self.nthread = int(nthread)
        self.settle_s = float(settle_s)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        self._runner: Any = None
        self.rollout_seconds = 0.0  # wall time spent inside mujoco.rollout (benchmarks)
        # the chain's qpos and qvel entries in a full-physics state vector [time, qpos, qvel, ...]
        hinge_q, slide_q, hinge_v, slide_v = chain_addresses(self.model)
        at_qpos = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_TIME)
        at_qvel = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_TIME | mujoco.mjtState.mjSTATE_QPOS)
        self._state_addr = (at_qpos + hinge_q, at_qpos + slide_q, at_qvel + hinge_v, at_qvel + slide_v,
                            np.arange(at_qvel, at_qvel + self.model.nv))  # fmt: skip
        self._act = _chamber_actuators(self.sim)
        self.sim.reset()
        self._home_state = _get_state(self.model, self.sim.data)  # the home keyframe: every trial's start
        self._home_ctrl = self.sim.data.ctrl.copy()

    def close(self) -> None:
        """Stop the rollout threads."""
        if self._runner is not None:
            self._runner.close()
            self._runner = None

    def _rollout(self, initial: Array, controls: Array) -> tuple[Array, Array]:
        """``mujoco.rollout`` of initial states (B, nstate) under controls (B, n, nu): states and sensors
        (B, n, ...). One persistent runner (on the calling thread when nthread = 1); the arrays are built
        here with the shapes rollout expects, so its Python-side checks and tiling are skipped."""
        if self._runner is None:
            self._runner = rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        m = self.model
        B, n = controls.shape[:2]
        initial = np.ascontiguousarray(initial, dtype=np.float64)
        controls = np.ascontiguousarray(controls, dtype=np.float64)
        state = np.empty((B, n, initial.shape[1]))
        sensors = np.empty((B, n, m.nsensordata))
        t0 = time.perf_counter()
        self._runner.rollout([m] * B, self._datas, initial, controls, skip_checks=True, nstep=n,
                             initial_warmstart=np.zeros((B, m.nv)), state=state, sensordata=sensors)
        self.rollout_seconds += time.perf_counter() - t0
        if not np.isfinite(state).all():
            bad = int(np.flatnonzero(~np.all(np.isfinite(state), axis=(1, 2)))[0])
            step = int(np.flatnonzero(~np.all(np.isfinite(state[bad]), axis=1))[0])
            raise SimulationDiverged(float(state[bad, max(step - 1, 0), 0]), f"non-finite state in trial {bad}")
        return state, sensors

    def _initial_states(self, plans: list[ServoPlan]) -> Array:
        """The home state with the chain placed at each plan's start shape (velocities zero)."""
        out = np.empty((len(plans), self._home_state.size))
        out[...] = self._home_state
        for b, plan in enumerate(plans):
            _place(self._state_addr, out[b], plan.start, None)
        return out

    def _full_controls(self, rows: Array) -> Array:
        """Chamber set-points (..., 3K) -> full control vectors (..., nu) (other actuators at home)."""
        u = np.empty(rows.shape[:-1] + (self.model.nu,))
        u[...] = self._home_ctrl
        u[..., self._act] = rows
        return u

    def run(self, q_trajs: list[ArrayLike], duration_s: float, n_per_link: int = 10) -> list[Array]:
        """Body points (T, K*n+1, 3) [m] of every q(t) (T, 3K) of the batch, as ``control.execute``."""
        if not isinstance(n_per_link, int | np.integer) or n_per_link < 1:
            raise ValueError(f"n_per_link must be an integer >= 1, got {n_per_link!r}")
        if not q_trajs:
            return []
        dt = self.model.opt.timestep
        plans = [servo_plan(self.controller, self.sag, q, duration_s, dt) for q in q_trajs]
        if len({p.controls.shape for p in plans}) != 1:
            raise ValueError("q_trajs: the trajectories of a batch must have the same number of samples")
        if self.sim.jammed().any():  # jamming changes the shared model's stiffness: unjam it first
            self.sim.reset()
        initial = self._initial_states(plans)
        n_hold = round(self.settle_s / dt)
        if n_hold:
            hold = self._full_controls(np.stack([p.hold for p in plans]))[:, None, :]
            state, _ = self._rollout(initial, np.repeat(hold, n_hold, axis=1))
            initial = state[:, -1].copy()
        for b, plan in enumerate(plans):  # start on the trajectory: the chain moves at the target's rate
            _place(self._state_addr, initial[b], None, plan.start_rate)
        controls = self._full_controls(np.stack([p.controls for p in plans]))
        controls = np.concatenate([controls, controls[:, -1:]], axis=1)  # sensors lag one step
        _, sensors = self._rollout(initial, controls)
        K, N = self.params.n_segments, self.params.n_bodies
        out = []
        for b, plan in enumerate(plans):
            pts = sensors[b, plan.samples].reshape(len(plan.samples), K, N + 1, 3)
            poly = np.empty((len(plan.samples), K, N + 2, 3))
            poly[:, :, 1:] = pts
            poly[:, 0, 0] = 0.0
            poly[:, 1:, 0] = pts[:, :-1, -1]
            out.append(Simulation.backbone_from_polylines(poly, n_per_link))
        return out


def execute_in_simulation(sim: Simulation, controller: ShapeController, sag: ChainSag | None, q_traj: ArrayLike,
                          duration_s: float, *, n_per_link: int = 10, settle_s: float = 0.6) -> Array:
    """One trial on a servo ``Simulation`` stepped from Python (its hooks run before every step: a
    scene's pulsating organ, contact recorders): the set-points of :func:`servo_plan`, the start of
    ``ServoRollouts.run``; body points (T, K*n+1, 3) [m] in the base frame. Divergence is checked once per
    sample interval (``Simulation.step_controls``): a ``SimulationDiverged`` may come a few steps after the
    step that diverged."""
    if not sim.servo:
        raise ValueError("sim: its chambers must be servos (ArmParams.servo_stiffness_ratio > 0)")
    if not isinstance(n_per_link, int | np.integer) or n_per_link < 1:
        raise ValueError(f"n_per_link must be an integer >= 1, got {n_per_link!r}")
    if not (math.isfinite(settle_s) and settle_s >= 0):
        raise ValueError(f"settle_s must be >= 0, got {settle_s!r}")
    plan = servo_plan(controller, sag, q_traj, duration_s, sim.timestep)
    K, N = sim.n_segments, sim.n_bodies
    act = _chamber_actuators(sim)
    sim.reset()
    sim.set_chain_shape(np.broadcast_to(plan.start[:, None, :2] / N, (K, N, 2)),
                        np.broadcast_to(plan.start[:, 2:3] / (N - 1), (K, N - 1)))
    sim.data.ctrl[act] = plan.hold
    sim.step(round(settle_s / sim.timestep))
    sim.set_chain_velocity(np.broadcast_to(plan.start_rate[:, None, :2] / N, (K, N, 2)),
                           np.broadcast_to(plan.start_rate[:, 2:3] / (N - 1), (K, N - 1)))
    poly = np.empty((len(plan.samples), K, N + 2, 3))
    samples, controls = plan.samples.tolist(), plan.controls  # samples: non-decreasing step counts in [0, n]
    where = _as_slice(act)
    k, done = 0, 0
    while k < len(samples) and samples[k] < len(controls):
        i = samples[k]
        if i > done:  # the steps up to the sample; divergence is checked once per interval
            sim.step_controls(where, controls[done:i])
            done = i
        mujoco.mj_kinematics(sim.model, sim.data)  # positions of this state (mj_step leaves the last)
        while k < len(samples) and samples[k] == i:
            poly[k] = sim.chain_polylines()
            k += 1
    sim.step_controls(where, controls[done:])
    mujoco.mj_kinematics(sim.model, sim.data)
    poly[k:] = sim.chain_polylines()
    return Simulation.backbone_from_polylines(poly, n_per_link)


def _chamber_actuators(sim: Simulation) -> NDArray[np.int64]:
    """Actuator ids of the chambers, segment by segment (3K,)."""
    m = sim.model
    return np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{sim.prefix}seg{i}/chamber{j}")
                     for i in range(1, sim.n_segments + 1) for j in range(1, 4)])  # fmt: skip


def _as_slice(ids: NDArray[np.int64]) -> slice | NDArray[np.int64]:
    """Consecutive ids (n,) as the slice of the same entries (cheaper to index with), else ids."""
    if ids.size and np.array_equal(ids, np.arange(ids[0], ids[0] + ids.size)):
        return slice(int(ids[0]), int(ids[0]) + ids.size)
    return ids


def _place(addr: tuple[NDArray[np.int64], ...], state: Array, shape: Array | None, rate: Array | None) -> None:
    """In a full-physics state vector (``ServoRollouts._state_addr``): the uniform chain pose for shape (K, 3)
    (all velocities zeroed) and/or the uniform chain velocity for rate (K, 3)."""
    hinge_q, slide_q, hinge_v, slide_v, qvel = addr
    N = hinge_q.shape[1]
    if shape is not None:
        state[hinge_q] = shape[:, None, :2] / N  # broadcast over the N joints of each segment
        state[slide_q] = shape[:, 2:3] / (N - 1)
        state[qvel] = 0.0
    if rate is not None:
        state[hinge_v] = rate[:, None, :2] / N
        state[slide_v] = rate[:, 2:3] / (N - 1)


def _get_state(model: mujoco.MjModel, d: mujoco.MjData) -> Array:
    out = np.empty(mujoco.mj_stateSize(model, _STATE))
    mujoco.mj_getState(model, d, out, _STATE)
    return out

"""The soft arm as a reinforcement-learning environment: ``load(task="tip", **options)`` -> dm_control.

``load`` returns a ``dm_control.rl.control.Environment`` whose task is a ``dm_control.suite.base.Task``
(``SoftArmTask``) and whose physics (``ArmPhysics``) shares its ``MjModel``/``MjData`` with a
``sim.Simulation``, so every physics step runs the simulation's hooks (a pulsating organ) and its
divergence checks (``SimulationDiverged`` is raised, never silently continued).

Time: one environment step per task sample. The control interval is ``control_dt_s`` (default
``task.duration_s / (task.steps - 1)``) and the physics step is the largest step <= ``timestep_s`` that
divides it, so after k steps the simulated time is exactly k control intervals (the task's sample time
t_k by default). An episode has ``round(time_limit_s / control_dt_s)`` steps (default ``task.steps - 1``):
the first observation is at t_0 = 0, the k-th reward is that of the state at t_k.

Actions (``BoundedArray``, float64; values outside the bounds are clipped, NaN or a wrong shape raise
ValueError):

* ``action="pressure"``: the 3K chamber pressures as fractions of ``p_max`` in [0, 1] (segment-major,
  chambers 1..3 of each segment);
* ``action="shape"``: the 3K target internal variables q = [Q_1..Q_K] [m] in the box bounding one link's
  reachable set (|Q_x|, |Q_y| <= c L_max, 0 <= Q_z <= L_max with L_max = (1 + max_elongation) L0);
  the target is projected on the kinematic limits and tracked by ``control.ShapeController`` (its
  feedforward with the chain's gravity loads, plus integral feedback) updated every ``shape_control_dt_s``;
* with the insertion base (``insertion=True``, the default in the scene), one more entry: the insertion
  depth as a fraction in [0, 1] of the slide's range.

Observations (``OrderedDict`` of float64 ``BoundedArray``; lengths in the arm base frame [m], clipped to
bounds the physical arm does not reach): ``backbone`` (K n_per_link + 1, 3), ``tip`` (3,), ``midpoint``
(3,) (s = K/2), ``q`` (3K,) the measured internal variables (``Simulation.measured_q``), ``pressures``
(3K,) commanded, as fractions of p_max, ``insertion`` (1,) [m] (only with the insertion base),
``contact_forces`` (n_organs,) [N] the normal force of the arm on each organ (sorted organ names; zeros
of the default scene's size without a scene; at most ``contact_force_limit_n``), ``time`` (1,) [s] and
``phase`` (1,) = time / episode length in [0, 1].

Reward at step k (controlled point y = tip, or the mid-point with ``point="midpoint"``): with a
demonstration, ``sum_j mask[k, j] r_j`` over the task's candidate objectives
(``objectives.candidate_rewards``: via-points, irrelevant candidates, the sphere avoided by the whole
backbone) weighted by the mask ``transfer.prepare`` learns from the demonstration (at the task's sample
times; by GMR at other times); without one, the sum of the raw via-point rewards
``sum_v exp(-alpha ||y - y_v||)`` of the task's (relevant) via-points.

Randomness: ``seed`` seeds a ``SeedSequence``; episode e draws its own child, which seeds the pressure
noise (``pressure_noise_pa``) and the pulsating organ of the scene. The same seed gives the same episodes.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from dm_control.mujoco import engine, wrapper
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.control import ShapeController, shape_from_q
from stiffflop_mj.physics.sim import Simulation
from stiffflop_mj.transfer.demonstration import Demonstration, read_demo_csv
from stiffflop_mj.transfer.objectives import candidate_names, candidate_rewards, via_point_rewards
from stiffflop_mj.transfer.task import Task, default_task_path, load_task

__all__ = ["ACTIONS", "POINTS", "ArmPhysics", "EnvOptions", "SoftArmTask", "load"]

Array = NDArray[np.float64]

ACTIONS = ("pressure", "shape")
POINTS = ("tip", "midpoint")
_BOUND_MARGIN = 1.5  # observation bounds: this factor times the farthest the analytic arm reaches
_ZERO_G_TETHER_N_PER_M = 50.0  # organ tethers of a scene without gravity


@dataclass(frozen=True)
class EnvOptions:
    """Options of ``load`` (see the module docstring). Lengths in m, times in s, forces in N.

    action: "pressure" or "shape"; point: the controlled point of the reward, "tip" or "midpoint";
    scene: the full surgical scene (organs, trocar; slower) instead of the arm alone; seed: master seed;
    n_links, n_bodies, rest_length_m, gravity: the arm (``ArmParams``); insertion: whether the arm has
    the insertion base and the action its depth (None: only in the scene, where the arm must pass the
    trocar); control_dt_s: the environment step (None: the task's sample interval); time_limit_s: the
    episode length (None: the task's duration); timestep_s: the largest physics step; n_per_link:
    backbone samples per segment; shape_control_dt_s: the update interval of the shape controller;
    pressure_noise_pa: std of the seeded regulator noise on every pressure command; pulsating: drive the
    scene's pulsating organ; contact_force_limit_n: upper bound of the contact-force observation.
    """

    action: str = "pressure"
    point: str = "tip"
    scene: bool = False
    seed: int = 0
    n_links: int = 3
    n_bodies: int = 10
    rest_length_m: float = 0.05
    gravity: bool = True
    insertion: bool | None = None
    control_dt_s: float | None = None
    time_limit_s: float | None = None
    timestep_s: float = 0.002
    n_per_link: int = 10
    shape_control_dt_s: float = 0.01
    pressure_noise_pa: float = 0.0
    pulsating: bool = True
    contact_force_limit_n: float = 1000.0

    def __post_init__(self) -> None:
        if self.action not in ACTIONS:
            raise ValueError(f"action: expected one of {ACTIONS}, got {self.action!r}")
        if self.point not in POINTS:
            raise ValueError(f"point: expected one of {POINTS}, got {self.point!r}")
        for name in ("scene", "gravity", "pulsating"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        if self.insertion is not None and not isinstance(self.insertion, bool | np.bool_):
            raise ValueError(f"insertion: expected True, False or None, got {self.insertion!r}")
        if self.scene and self.insertion is False:
            raise ValueError("insertion: the scene needs the insertion base (the arm enters through the trocar)")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {self.seed!r}")
        for name, low in (("n_links", 1), ("n_bodies", 2), ("n_per_link", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
        for name in ("rest_length_m", "timestep_s", "shape_control_dt_s", "contact_force_limit_n",
                     "control_dt_s", "time_limit_s"):
            v = getattr(self, name)
            if v is None and name in ("control_dt_s", "time_limit_s"):
                continue
            if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating) \
                    or not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: expected a positive finite number, got {v!r}")
        if self.scene and self.timestep_s > 0.01:
            raise ValueError(f"timestep_s: the scene needs a step <= 0.01 s, got {self.timestep_s}")
        v = self.pressure_noise_pa
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating) \
                or not (math.isfinite(v) and v >= 0):
            raise ValueError(f"pressure_noise_pa: expected a finite number >= 0, got {v!r}")

    @property
    def has_insertion(self) -> bool:
        return bool(self.scene) if self.insertion is None else bool(self.insertion)


class ArmPhysics(engine.Physics):
    """dm_control ``Physics`` over a ``Simulation``'s model and data: steps through ``Simulation.step``.

    Build it with ``from_simulation``. ``substep(dt_s)``, when set, is called before every chunk of about
    ``substep_dt_s`` of physics (the shape controller's update). After stepping, ``mj_forward`` brings
    every position-dependent field (site positions, contacts) up to date with the new state, so the
    readouts describe it.
    """

    simulation: Simulation

    @classmethod
    def from_simulation(cls, sim: Simulation) -> ArmPhysics:
        """Wrap a simulation (its model and data are shared, not copied)."""
        physics = cls(wrapper.MjData(sim.data))
        physics.simulation = sim
        physics.substep = None
        physics.substep_dt_s = 0.01
        return physics

    def copy(self, share_model: bool = False) -> ArmPhysics:
        raise NotImplementedError("ArmPhysics steps through its Simulation and cannot be copied; load a new env")

    def step(self, nstep: int = 1) -> None:
        sim = self.simulation
        if self.substep is None:
            sim.step(int(nstep))
        else:
            chunks = max(1, round(nstep * sim.timestep / self.substep_dt_s))
            bounds = np.linspace(0, nstep, chunks + 1).round().astype(int)
            for n in np.diff(bounds):
                if n:
                    self.substep(int(n) * sim.timestep)
                    sim.step(int(n))
        with self.check_invalid_state():
            mujoco.mj_forward(self.model.ptr, self.data.ptr)


def _link_bound_factor(max_bend_rad: float) -> float:
    """max over beta in (0, max_bend] of the lateral tip offset / arc length, (1 - cos beta) / beta."""
    beta = np.linspace(1e-6, max_bend_rad, 4001)
    return float(np.max((1.0 - np.cos(beta)) / beta))


class SoftArmTask(base.Task):
    """The reward, observations and actions of the soft arm on a skill-transfer task (module docstring).

    Attributes: ``task`` (the ``Task``), ``options``, ``simulation``, ``arm`` (the analytic model),
    ``prepared`` (``transfer.Prepared`` of the demonstration, or None), ``mask`` (n_steps + 1, J) the
    reward weights at the step times (None without a demonstration), ``candidate_names``,
    ``contact_names``, ``n_steps``, ``control_dt_s``, ``last_rewards`` (J,) the candidate rewards of the
    latest state.
    """

    def __init__(self, task: Task, options: EnvOptions, sim: Simulation, *, n_steps: int, control_dt_s: float,
                 prepared: Any | None = None) -> None:
        super().__init__(random=int(options.seed) % 2**32)
        self.task = task
        self.options = options
        self.simulation = sim
        p = sim.params
        self.arm = ContinuumArm(n_links=p.n_segments, rest_length_m=p.rest_length_m,
                                max_elongation=p.max_elongation, max_bend_rad=p.max_bend_rad)
        self.n_steps = int(n_steps)
        self.control_dt_s = float(control_dt_s)
        self.prepared = prepared
        self.candidate_names = candidate_names(task)
        self.mask = None if prepared is None else self._mask_at_steps(prepared)
        if sim.organ_names():
            self.contact_names = tuple(sim.organ_names())
        else:
            from stiffflop_mj.physics.scene import SceneParams, organ_names

            self.contact_names = tuple(sorted(organ_names(SceneParams())))
        self.controller = ShapeController(sim) if options.action == "shape" else None
        self._seeds = np.random.SeedSequence(options.seed)
        self._episode_seed: np.random.SeedSequence | None = None
        K = p.n_segments
        self._n_act = 3 * K + (1 if sim.has_insertion else 0)
        self._ins_range = (0.0, 0.0)
        if sim.has_insertion:
            act = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_ACTUATOR, sim.prefix + "insertion")
            lo, hi = sim.model.actuator_ctrlrange[act]
            self._ins_range = (float(lo), float(hi))
        L_link = (1.0 + p.max_elongation) * p.rest_length_m
        c = _link_bound_factor(p.max_bend_rad)
        self._q_low = np.tile([-c * L_link, -c * L_link, 0.0], K)
        self._q_high = np.tile([c * L_link, c * L_link, L_link], K)
        self._reach_m = _BOUND_MARGIN * K * L_link
        spec = self.action_spec(None)  # type: ignore[arg-type]
        self._act_low, self._act_high = spec.minimum.copy(), spec.maximum.copy()
        self._obs: OrderedDict[str, Array] = OrderedDict()
        self.last_rewards = np.zeros(len(self.candidate_names))

    # ---- seeding ------------------------------------------------------------------------------------
    def reseed(self, seed: int) -> None:
        """Restart the episode seeds from ``seed`` (the next episode is the first of that sequence)."""
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
        self._seeds = np.random.SeedSequence(int(seed))
        self._random = np.random.RandomState(int(seed) % 2**32)

    def _mask_at_steps(self, prepared: Any) -> Array:
        """Mask rows at t_k = k control_dt: the learned mask at the task's sample times, GMR elsewhere."""
        t = np.arange(self.n_steps + 1) * self.control_dt_s
        mean, _ = prepared.mask_gmm.condition([0], (t / self.task.duration_s)[:, None], cov=None)
        mask = np.clip(mean, 0.0, None)
        times = self.task.times_s
        for k in range(min(len(t), len(times))):
            if abs(t[k] - times[k]) <= 1e-9 * max(1.0, self.task.duration_s):
                mask[k] = prepared.mask[k]
        return mask

    # ---- specs --------------------------------------------------------------------------------------
    def action_spec(self, physics: engine.Physics) -> specs.BoundedArray:
        K = self.simulation.n_segments
        if self.options.action == "pressure":
            low, high, name = np.zeros(3 * K), np.ones(3 * K), "pressures"
        else:
            low, high, name = self._q_low.copy(), self._q_high.copy(), "q_target"
        if self.simulation.has_insertion:
            low, high, name = np.append(low, 0.0), np.append(high, 1.0), name + "+insertion"
        return specs.BoundedArray((self._n_act,), np.float64, low, high, name=name)

    def _bounds(self) -> OrderedDict[str, tuple[tuple[int, ...], Array | float, Array | float]]:
        sim, o = self.simulation, self.options
        K = sim.n_segments
        r, L = self._reach_m, self._q_high[2] * _BOUND_MARGIN
        horizon = self.n_steps * self.control_dt_s
        out: OrderedDict[str, tuple[tuple[int, ...], Array | float, Array | float]] = OrderedDict()
        out["backbone"] = ((K * o.n_per_link + 1, 3), -r, r)
        out["tip"] = ((3,), -r, r)
        out["midpoint"] = ((3,), -r, r)
        out["q"] = ((3 * K,), -L, L)
        out["pressures"] = ((3 * K,), 0.0, 1.0)
        if sim.has_insertion:
            out["insertion"] = ((1,), self._ins_range[0], self._ins_range[1])
        out["contact_forces"] = ((len(self.contact_names),), 0.0, o.contact_force_limit_n)
        out["time"] = ((1,), 0.0, horizon * (1 + 1e-9))
        out["phase"] = ((1,), 0.0, 1.0)
        return out

    def observation_spec(self, physics: engine.Physics) -> OrderedDict[str, specs.BoundedArray]:
        return OrderedDict(
            (key, specs.BoundedArray(shape, np.float64, np.full(shape, low), np.full(shape, high), name=key))
            for key, (shape, low, high) in self._bounds().items())

    # ---- episode ------------------------------------------------------------------------------------
    def initialize_episode(self, physics: engine.Physics) -> None:
        sim = self.simulation
        sim.reset()
        self._episode_seed = self._seeds.spawn(1)[0]
        noise_seed, organ_seed = self._episode_seed.spawn(2)
        sim.rng = np.random.default_rng(noise_seed)
        if self.options.scene and self.options.pulsating:
            from stiffflop_mj.physics.scene import SceneParams, scene_hooks

            sim.hooks = scene_hooks(sim.model, SceneParams(), seed=int(organ_seed.generate_state(1)[0]))
        if self.controller is not None:
            self.controller.reset()
        physics.substep = None
        super().initialize_episode(physics)  # calls after_step: the first readouts

    def _clean_action(self, action: ArrayLike) -> Array:
        a = np.asarray(getattr(action, "continuous_actions", action), dtype=np.float64)
        if a.shape != (self._n_act,):
            raise ValueError(f"action: expected shape ({self._n_act},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action: contains NaN or inf")
        return np.clip(a, self._act_low, self._act_high)

    def before_step(self, action: ArrayLike, physics: engine.Physics) -> None:
        sim = self.simulation
        a = self._clean_action(action)
        K = sim.n_segments
        if sim.has_insertion:
            lo, hi = self._ins_range
            sim.set_insertion(min(hi, max(lo, lo + a[-1] * (hi - lo))))
        if self.options.action == "pressure":
            sim.set_pressures(a[: 3 * K] * sim.params.p_max_pa)
            physics.substep = None
            return
        q = a[: 3 * K].reshape(K, 3).copy()
        tiny = np.linalg.norm(q, axis=1) < 1e-6 * sim.params.rest_length_m
        q[tiny] = (0.0, 0.0, sim.params.rest_length_m)  # Q = 0 has no shape: hold the rest link
        q = self.arm.clip_to_limits(q.reshape(-1))
        target = shape_from_q(q, sim.params.rest_length_m)
        ctrl = self.controller
        assert ctrl is not None
        load = ctrl.load(target)

        def substep(dt_s: float) -> None:
            ctrl.update(sim, target, dt_s, load=load)

        physics.substep = substep
        physics.substep_dt_s = self.options.shape_control_dt_s

    def after_step(self, physics: engine.Physics) -> None:
        sim, o = self.simulation, self.options
        bounds = self._bounds()
        backbone = sim.backbone(o.n_per_link)
        tip = sim.tip()
        mid = sim.midpoint()
        forces = sim.contact_forces()
        t = sim.time
        raw: dict[str, Array] = {
            "backbone": backbone,
            "tip": tip,
            "midpoint": mid,
            "q": sim.measured_q(),
            "pressures": sim.pressures().reshape(-1) / sim.params.p_max_pa,
            "contact_forces": np.array([forces.get(n, 0.0) for n in self.contact_names]),
            "time": np.array([t]),
            "phase": np.array([t / (self.n_steps * self.control_dt_s)]),
        }
        if sim.has_insertion:
            raw["insertion"] = np.array([sim.insertion_m])
        self._obs = OrderedDict(
            (key, np.clip(np.asarray(raw[key], dtype=np.float64), low, high))
            for key, (_, low, high) in bounds.items())
        point = tip if o.point == "tip" else mid
        self.last_rewards = candidate_rewards(self.task, point[None], backbone[None],
                                              body_radius_m=0.5 * sim.params.diameter_m)[0]
        super().after_step(physics)

    # ---- readouts -----------------------------------------------------------------------------------
    def get_observation(self, physics: engine.Physics) -> OrderedDict[str, Array]:
        return OrderedDict((k, v.copy()) for k, v in self._obs.items())

    def step_index(self) -> int:
        """Index k of the current step time t_k = k control_dt_s."""
        return int(round(self.simulation.time / self.control_dt_s))

    def get_reward(self, physics: engine.Physics) -> float:
        if self.mask is None:
            point = self._obs["tip"] if self.options.point == "tip" else self._obs["midpoint"]
            return float(np.sum(via_point_rewards(point[None], self.task.via_points_m, self.task.alpha_per_m)))
        k = min(self.step_index(), len(self.mask) - 1)
        return float(self.mask[k] @ self.last_rewards)

    def get_termination(self, physics: engine.Physics) -> float | None:
        return None


def _resolve_task(task: str | Path | Task) -> Task:
    if isinstance(task, Task):
        return task
    if isinstance(task, Path) or (isinstance(task, str) and (task.endswith(".json") or "/" in task)):
        return load_task(task)
    if isinstance(task, str):
        path = default_task_path(task)
        if not path.exists():
            raise ValueError(f"task: no shipped task named {task!r} (looked for {path}); pass a path or a Task")
        return load_task(path)
    raise ValueError(f"task: expected a task name, a path or a Task, got {type(task).__name__}")


def _resolve_demo(demo: str | Path | Demonstration | None) -> Demonstration | None:
    if demo is None or isinstance(demo, Demonstration):
        return demo
    if isinstance(demo, str | Path):
        return read_demo_csv(demo)
    raise ValueError(f"demo: expected None, a CSV path or a Demonstration, got {type(demo).__name__}")


def load(task: str | Path | Task = "tip", *, demo: str | Path | Demonstration | None = None,
         **options: Any) -> control.Environment:
    """The soft arm on ``task`` (a shipped task name, a task JSON path or a ``Task``) as a dm_control
    environment; ``demo`` (a demonstration CSV path or a ``Demonstration``) selects the masked reward;
    ``options`` are the fields of ``EnvOptions`` (see the module docstring)."""
    names = {f.name for f in fields(EnvOptions)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise ValueError(f"options: unknown option(s) {', '.join(unknown)}; allowed: {', '.join(sorted(names))}")
    opts = EnvOptions(**options)
    the_task = _resolve_task(task)
    demonstration = _resolve_demo(demo)
    control_dt = the_task.duration_s / (the_task.steps - 1) if opts.control_dt_s is None else opts.control_dt_s
    horizon = the_task.duration_s if opts.time_limit_s is None else opts.time_limit_s
    n_steps = max(1, round(horizon / control_dt))
    n_sub = max(1, math.ceil(control_dt / opts.timestep_s - 1e-9))
    params = ArmParams(n_segments=opts.n_links, n_bodies=opts.n_bodies, rest_length_m=opts.rest_length_m,
                       gravity=opts.gravity, base="insertion" if opts.has_insertion else "none",
                       timestep_s=control_dt / n_sub)
    if opts.scene:
        from stiffflop_mj.physics.scene import SceneParams, load_scene_model

        # without gravity nothing holds the organs on their plates: tether them (as the render command does)
        scene_params = SceneParams(organ_tether_n_per_m=0.0 if opts.gravity else _ZERO_G_TETHER_N_PER_M)
        sim = Simulation(load_scene_model(params, scene_params), params=params,
                         pressure_noise_pa=opts.pressure_noise_pa)
    else:
        sim = Simulation(params=params, pressure_noise_pa=opts.pressure_noise_pa)
    prepared = None
    if demonstration is not None:
        from stiffflop_mj.transfer.refinement import RefinementConfig, prepare

        arm = ContinuumArm(n_links=opts.n_links, rest_length_m=opts.rest_length_m)
        prepared = prepare(arm, the_task, demonstration, RefinementConfig(), seed=opts.seed)
    soft_task = SoftArmTask(the_task, opts, sim, n_steps=n_steps, control_dt_s=control_dt, prepared=prepared)
    physics = ArmPhysics.from_simulation(sim)
    # half a step of slack: the step count is exact whatever the rounding of n_steps * control_dt
    return control.Environment(physics, soft_task, time_limit=(n_steps - 0.5) * control_dt, n_sub_steps=n_sub)

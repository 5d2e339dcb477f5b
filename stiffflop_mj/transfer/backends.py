"""Execution backends behind one small interface: ``execute(q_traj (T, 3K)) -> body points (T, P, 3)``.

* :class:`KinematicBackend` — the analytic constant-curvature model; the configuration is clipped to the
  arm's limits, as the real arm cannot leave them.
* :class:`PneumaticBackend` — the analytic model restricted to what the chambers can hold: the physics
  backend's commanded q(t) (``PhysicsBackend.project``) on the constant-curvature backbone, without
  simulating it. The chambers' range is most of what separates the physics arm's learning from the
  kinematic model's; this backend has it at a fraction of a simulation's cost
  (``experiments/bench_physics.py`` measures both).
* :class:`PhysicsBackend` — the MuJoCo arm (gravity on by default) driven by the shape controller; the
  body points are measured on the simulated chain. Built lazily, once per process, with N = 5 bodies per
  segment and a 5 ms step (the settings of ``physics.control.fast_execute_params``, made for many
  rollouts). The controller is part of the model (``physics.servo``: each chamber a servo on its length,
  the feedforward its set-point, the pressure range its force range), so a trial is a control sequence
  known in advance and ``execute_many`` runs a batch of them in one ``mujoco.rollout`` call on
  ``nthread`` threads (``servo_stiffness_ratio=0`` keeps the per-step Python controller,
  ``physics.control.execute``). The commanded q(t) is first projected onto what the chambers can hold
  under the motion's own gravity, inertia and damping loads (``physics.control.clip_to_actuation``:
  inflation always elongates, so a bend needs length the kinematic limits alone would not ask for).

Planners ask a backend what it can hold (``limits``: a ``kinematics.ik.ShapeLimits`` or None) and over
what time to smooth a plan for it (``smoothing_s``); see ``midpoint.MidpointPlanner``.

Body points are sampled ``n_per_link`` per segment, base first, in the arm base frame [m].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics import ContinuumArm, ShapeLimits

Array = NDArray[np.float64]

BACKENDS = ("physics", "pneumatic", "kinematic")
COMMAND_TOLERANCE_M = 1e-5  # a motion is commanded as planned if the backend's projection moves it less [m]

__all__ = ["BACKENDS", "COMMAND_TOLERANCE_M", "Backend", "KinematicBackend", "PhysicsBackend", "PneumaticBackend",
           "commanded_as_planned", "make_backend"]


class Backend(Protocol):
    """Executes a trajectory of internal variables and returns the body points over time; ``project``
    gives the q(t) it commands the arm for a request (within its limits); ``limits`` says which shapes it
    can hold beyond the kinematic limits (None: any within them) and ``smoothing_s`` over what time a
    planned motion should be smoothed for it (0: not at all)."""

    name: str
    arm: ContinuumArm
    smoothing_s: float

    def execute(self, q_traj: ArrayLike) -> Array: ...

    def project(self, q_traj: ArrayLike) -> Array: ...

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits | None: ...


def commanded_as_planned(backend: Backend, q: Array) -> bool:
    """Whether ``backend`` commands the motion q (T, 3K) as it is: its projection onto what the arm holds
    moves no sample by more than ``COMMAND_TOLERANCE_M``."""
    return bool(np.abs(backend.project(q) - q).max() <= COMMAND_TOLERANCE_M)


def _check_traj(arm: ContinuumArm, q_traj: ArrayLike) -> Array:
    q = np.asarray(q_traj, dtype=float)
    if q.ndim != 2 or q.shape[1] != arm.dof or q.shape[0] < 2:
        raise ValueError(f"q_traj: expected shape (T >= 2, {arm.dof}), got {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError("q_traj: contains NaN or inf")
    return q


@dataclass(frozen=True)
class KinematicBackend:
    """The analytic model as a backend: body = backbone(clip_to_limits(q))."""

    arm: ContinuumArm
    n_per_link: int = 10
    name: str = "kinematic"
    smoothing_s: float = 0.0

    def project(self, q_traj: ArrayLike) -> Array:
        """The q(t) (T, 3K) [m] executed for a request: clipped to the kinematic limits."""
        return self.arm.clip_to_limits(_check_traj(self.arm, q_traj))

    def execute(self, q_traj: ArrayLike) -> Array:
        return self.arm.backbone(self.project(q_traj), self.n_per_link)

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits | None:
        return None


@dataclass
class PhysicsBackend:
    """The MuJoCo arm tracking q(t) over ``duration_s`` with the shape controller (``physics.execute``).

    ``scene`` (a ``physics.SceneParams``, e.g. from ``physics.scene_for_task``): the arm runs in the surgical
    scene instead of alone: through the trocar (its base held at the cannula's inner mouth) among the
    soft organs, the pulsating one driven. After each ``execute``, ``last_contact_n`` holds the largest
    arm-organ contact force [N] per organ and ``last_trocar_error_m`` the largest distance [m] of the
    arm's base from its place on the trocar axis.
    ``limits``: the chambers' pressure range with headroom ``pressure_margin`` for the feedback;
    ``gravity_aware_clip``: the commanded q(t) is projected onto it under the motion's own loads
    (gravity, inertia, damping) rather than the springs alone; ``smoothing_s``: plans for this arm are
    smoothed over 0.15 s, 1.5x the material's relaxation time (0.1 s), the fastest shape change the
    chambers follow without saturating. ``servo_stiffness_ratio``: stiffness of the chamber servos over
    the axial spring (``physics.ArmParams``; 0: the per-step Python controller instead); ``nthread``:
    rollout threads of ``execute_many`` (the results do not depend on it).
    """

    arm: ContinuumArm
    duration_s: float
    n_per_link: int = 10
    n_bodies: int = 5
    timestep_s: float = 0.005
    gravity: bool = True
    pressure_margin: float = 0.1
    gravity_aware_clip: bool = True
    smoothing_s: float = 0.15
    scene: Any = None
    servo_stiffness_ratio: float = 2.0
    nthread: int = 1
    name: str = "physics"
    last_contact_n: dict[str, float] = field(default_factory=dict, init=False)
    last_trocar_error_m: float = field(default=0.0, init=False)
    _sim: Any = field(default=None, init=False, repr=False)
    _params: Any = field(default=None, init=False, repr=False)
    _controller: Any = field(default=None, init=False, repr=False)
    _recorder: Any = field(default=None, init=False, repr=False)
    _rollouts: Any = field(default=None, init=False, repr=False)
    _sag: Any = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not isinstance(self.nthread, int) or self.nthread < 1:
            raise ValueError(f"nthread: expected an integer >= 1, got {self.nthread!r}")
        if self.scene is not None:
            from stiffflop_mj.physics import SceneParams

            if not isinstance(self.scene, SceneParams):
                raise ValueError(f"scene: expected a SceneParams or None, got {type(self.scene).__name__}")

    def _ensure(self) -> None:
        if self._sim is None:
            from stiffflop_mj.physics import ArmParams, ShapeController, Simulation
            from stiffflop_mj.physics.servo import ChainSag, ServoRollouts

            params = ArmParams.for_arm(self.arm, n_bodies=self.n_bodies, timestep_s=self.timestep_s,
                                       gravity=self.gravity, servo_stiffness_ratio=self.servo_stiffness_ratio)
            self._params = params
            if self.scene is not None:
                self._sim, self._recorder = _scene_simulation(params, self.scene)
            elif params.servo_stiffness_ratio > 0:
                self._rollouts = ServoRollouts(params, nthread=self.nthread)
                self._sim = self._rollouts.sim
            else:
                self._sim = Simulation(params=params)
            self._controller = ShapeController(self._sim) if self._rollouts is None else self._rollouts.controller
            if params.servo_stiffness_ratio > 0:
                self._sag = ChainSag(self._sim.model, params)

    @property
    def rollouts(self) -> Any:
        """The ``physics.servo.ServoRollouts`` running the arm alone (None in a scene or with the per-step
        Python controller)."""
        self._ensure()
        return self._rollouts

    def close(self) -> None:
        """Stop the rollout threads (``nthread`` > 1); the backend still works afterwards."""
        if self._rollouts is not None:
            self._rollouts.close()

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits:
        """The chambers' pressure range (``physics.actuation_limits``, headroom ``pressure_margin``); with
        q_traj (T, 3K), per sample and including the gravity, inertia and damping loads of that motion."""
        from stiffflop_mj.physics import actuation_limits, motion_loads

        self._ensure()
        loads = None
        if q_traj is not None:
            q = self.arm.clip_to_limits(_check_traj(self.arm, q_traj))
            loads = motion_loads(self._controller, q, self.duration_s)
        return actuation_limits(self._params, margin=self.pressure_margin, load_offset=loads)

    def project(self, q_traj: ArrayLike) -> Array:
        """The q(t) (T, 3K) [m] the arm is commanded for a requested q_traj: clipped to the kinematic limits,
        then projected onto what the chambers hold (under the motion's own loads if ``gravity_aware_clip``)."""
        from stiffflop_mj.physics.control import clip_motion_to_actuation, clip_to_actuation

        q = self.arm.clip_to_limits(_check_traj(self.arm, q_traj))
        self._ensure()
        if self.gravity_aware_clip:  # = clip_to_actuation(..., load_offset=motion_loads(...)), bit for bit
            return clip_motion_to_actuation(self._controller, q, self.duration_s)
        return clip_to_actuation(self._params, q)

    def execute(self, q_traj: ArrayLike) -> Array:
        from stiffflop_mj.physics import execute
        from stiffflop_mj.physics.servo import execute_in_simulation

        q = self.project(q_traj)
        if self._rollouts is not None:
            return self._rollouts.run([q], self.duration_s, self.n_per_link)[0]
        if self._recorder is not None:
            self._recorder.clear()
        if self._sag is not None:
            body = execute_in_simulation(self._sim, self._controller, self._sag, q, self.duration_s,
                                         n_per_link=self.n_per_link)  # fmt: skip
        else:
            body = execute(self._sim, q, self.duration_s, controller=self._controller, n_per_link=self.n_per_link)
        if self._recorder is not None:
            self.last_contact_n = dict(self._recorder.max_force_n)
            self.last_trocar_error_m = self._recorder.max_trocar_error_m
        return body

    def execute_many(self, q_trajs: list[ArrayLike]) -> list[Array]:
        """``execute`` of several q(t) (T, 3K) of the same T: one ``mujoco.rollout`` batch on ``nthread``
        threads for the arm alone (each trial simulated on its own: the same bodies as one by one)."""
        if self._rollouts is None:
            self._ensure()
        if self._rollouts is None:
            return [self.execute(q) for q in q_trajs]
        return self._rollouts.run([self.project(q) for q in q_trajs], self.duration_s, self.n_per_link)


@dataclass
class PneumaticBackend:
    """The analytic model within the chambers' range: body = backbone(``PhysicsBackend.project(q)``).

    What the physics arm is commanded, on the constant-curvature backbone, without the simulation: the
    same limits and smoothing as :class:`PhysicsBackend` (so ``refinement.prepare`` gives both the same
    initial policy), none of its tracking error or dynamics. The chambers' range under the motion's
    gravity, inertia and damping loads still needs the MuJoCo model (``physics.motion_loads``), built
    lazily once per process; no step is simulated.
    """

    arm: ContinuumArm
    duration_s: float
    n_per_link: int = 10
    gravity: bool = True
    name: str = "pneumatic"
    smoothing_s: float = 0.15
    _physics: PhysicsBackend = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._physics = PhysicsBackend(self.arm, duration_s=self.duration_s, gravity=self.gravity,
                                       smoothing_s=self.smoothing_s)  # fmt: skip

    def project(self, q_traj: ArrayLike) -> Array:
        """The q(t) (T, 3K) [m] the physics arm would be commanded (``PhysicsBackend.project``)."""
        return self._physics.project(q_traj)

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits:
        return self._physics.limits(q_traj)

    def execute(self, q_traj: ArrayLike) -> Array:
        return self.arm.backbone(self.project(q_traj), self.n_per_link)


class _SceneRecorder:
    """Simulation hook: the largest arm-organ contact force [N] per organ, and the largest distance [m] of
    the arm's base from its place on the trocar axis, over the steps since ``clear``."""

    def __init__(self, sim: Any, port_m: Array, axis: Array, depth_m: float) -> None:
        import mujoco

        self.sim = sim
        self.home_m = port_m + depth_m * axis
        model, obj = sim.model, mujoco.mjtObj
        self.base_site = mujoco.mj_name2id(model, obj.mjOBJ_SITE, sim.prefix + "base")
        disks = [mujoco.mj_name2id(model, obj.mjOBJ_BODY, f"{sim.prefix}seg{i}/disk{k}")
                 for i in range(1, sim.n_segments + 1) for k in range(1, sim.n_bodies + 1)]  # fmt: skip
        # by geom id, with a last entry False for the id -1 of a contact without a geom (a flex vertex)
        self.is_arm_geom = np.append(np.isin(model.geom_bodyid, disks), False)
        self.max_force_n: dict[str, float] = {}
        self.max_trocar_error_m = 0.0
        self._arm_geoms = frozenset(np.flatnonzero(self.is_arm_geom).tolist())  # is_arm_geom[g] <=> g in it
        self._home = tuple(float(v) for v in self.home_m)  # math.dist reads floats: the same values
        self._data: Any = None  # the MjData whose base site position _base (a view) is of
        self._base: Array = np.empty(3)

    def clear(self) -> None:
        self.max_force_n = {name: 0.0 for name in self.sim.organ_names()}
        self.max_trocar_error_m = 0.0

    def __call__(self, model: Any, data: Any) -> None:  # noqa: ARG002 - the hook signature
        # runs before every physics step: read the contacts only when the arm touches something
        ncon = data.ncon
        if ncon and not self._arm_geoms.isdisjoint(data.contact.geom[:ncon].ravel().tolist()):
            forces = self.sim.contact_forces()
            for name in self.max_force_n:
                self.max_force_n[name] = max(self.max_force_n[name], forces[name])
        if data is not self._data:
            self._data, self._base = data, data.site_xpos[self.base_site]
        err = math.dist(self._base.tolist(), self._home)
        if err > self.max_trocar_error_m:
            self.max_trocar_error_m = err


def _scene_simulation(params: Any, scene: Any) -> tuple[Any, _SceneRecorder]:
    """The arm in the surgical scene, its base held at the cannula's inner mouth (half the trocar length
    beyond the port centre: the soft segments start inside the cavity), with the scene's pulsating organ,
    and a recorder of organ contacts and of the base's trocar error."""
    import dataclasses

    import mujoco

    from stiffflop_mj.physics import Simulation, load_scene_model, scene_hooks

    depth = 0.5 * scene.trocar_length_m
    scene = dataclasses.replace(scene, base_standoff_m=0.0)  # insertion 0: the base at the port centre
    model = load_scene_model(params, scene)
    lo, hi = params.insertion_range_m
    if not lo <= depth <= hi:
        raise ValueError(f"scene: the base depth {depth} m is outside the insertion range [{lo}, {hi}] m")
    key = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "home")
    joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "insertion")
    act = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "insertion")
    model.key_qpos[key, model.jnt_qposadr[joint]] = depth  # start inserted: no insertion transient
    model.key_ctrl[key, act] = depth
    sim = Simulation(model, params=params, hooks=scene_hooks(model, scene, seed=0))
    recorder = _SceneRecorder(sim, scene.port_center_m, scene.port_axis, depth)
    sim.hooks = (*sim.hooks, recorder)
    recorder.clear()
    return sim, recorder


def make_backend(
    name: str, arm: ContinuumArm, *, duration_s: float, n_per_link: int = 10, scene: Any = None,
    smoothing_s: float | None = None,
) -> Backend:
    """Backend by name ('physics', 'pneumatic' or 'kinematic'); ``scene`` (a ``SceneParams``) puts the
    physics arm in the surgical scene; ``smoothing_s`` sets the physics arm's plan smoothing [s] (None:
    its default)."""
    if name in ("kinematic", "pneumatic") and scene is not None:
        raise ValueError("scene: only the physics backend simulates the surgical scene")
    if name in ("kinematic", "pneumatic") and smoothing_s is not None:
        raise ValueError("smoothing_s: only the physics backend takes a plan smoothing")
    if name == "kinematic":
        return KinematicBackend(arm, n_per_link=n_per_link)
    if name == "pneumatic":
        return PneumaticBackend(arm, duration_s=duration_s, n_per_link=n_per_link)
    if name == "physics":
        extra = {} if smoothing_s is None else {"smoothing_s": float(smoothing_s)}
        return PhysicsBackend(arm, duration_s=duration_s, n_per_link=n_per_link, scene=scene, **extra)
    raise ValueError(f"backend: unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")

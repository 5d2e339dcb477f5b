"""Execution backends behind one small interface: ``execute(q_traj (T, 3K)) -> body points (T, P, 3)``.

* :class:`KinematicBackend` — the analytic constant-curvature model (fast; the configuration is clipped
  to the arm's limits, as the real arm cannot leave them).
* :class:`PhysicsBackend` — the MuJoCo arm (gravity on by default) driven by the shape controller; the
  body points are measured on the simulated chain. Built lazily, once per process. For the thousands
  of rollouts of an experiment it uses ``control.fast_execute_params`` (N = 5 bodies per segment, 5 ms
  step: ~3.5x faster than N = 10 at 2 ms for ~0.13 % vs ~0.11 % mean tip error against the analytic
  model, measured by experiments/bench_physics.py), and the commanded q(t) is first projected onto what
  the chambers can hold under the motion's own gravity, inertia and damping loads
  (``control.clip_to_actuation``: inflation always elongates, so a bend needs length the kinematic
  limits alone would not ask for).

Planners ask a backend what it can hold (``limits``: ``ik.ShapeLimits`` or None) and over what time
to smooth a plan for it (``smoothing_s``); see ``collaborative.CollaborativeBackend.plan``.

Body points are sampled ``n_per_link`` per segment, base first, in the arm base frame [m].
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.ik import ShapeLimits
from stiffflop_mj.kinematics import ContinuumArm

Array = NDArray[np.float64]

BACKENDS = ("physics", "kinematic")

__all__ = ["BACKENDS", "Backend", "KinematicBackend", "PhysicsBackend", "make_backend"]


class Backend(Protocol):
    """Executes a trajectory of internal variables and returns the body points over time; ``limits``
    says which shapes it can hold beyond the kinematic limits (None: any within them) and
    ``smoothing_s`` over what time a planned motion should be smoothed for it (0: not at all)."""

    name: str
    arm: ContinuumArm
    smoothing_s: float

    def execute(self, q_traj: ArrayLike) -> Array: ...

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits | None: ...


def _check_traj(arm: ContinuumArm, q_traj: ArrayLike) -> Array:
    q = np.asarray(q_traj, dtype=float)
    if q.ndim != 2 or q.shape[1] != arm.dof or q.shape[0] < 2:
        raise ValueError(f"q_traj: expected shape (T >= 2, {arm.dof}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError("q_traj: contains NaN or inf")
    return q


@dataclass(frozen=True)
class KinematicBackend:
    """The analytic model as a backend: body = backbone(clip_to_limits(q))."""

    arm: ContinuumArm
    n_per_link: int = 10
    name: str = "kinematic"
    smoothing_s: float = 0.0

    def execute(self, q_traj: ArrayLike) -> Array:
        q = self.arm.clip_to_limits(_check_traj(self.arm, q_traj))
        return self.arm.backbone(q, self.n_per_link)

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits | None:
        return None


@dataclass
class PhysicsBackend:
    """The MuJoCo arm tracking q(t) over ``duration_s`` with the shape controller (control.execute).

    ``limits``: the chambers' pressure range with headroom ``pressure_margin`` for the feedback;
    ``gravity_aware_clip``: the commanded q(t) is projected onto it under the motion's own loads
    (gravity, inertia, damping) rather than the springs alone; ``smoothing_s``: plans for this arm are
    smoothed over 0.15 s, 1.5x the material's relaxation time (0.1 s), the fastest shape change the
    chambers follow without saturating.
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
    name: str = "physics"
    _sim: Any = field(default=None, init=False, repr=False)
    _params: Any = field(default=None, init=False, repr=False)
    _controller: Any = field(default=None, init=False, repr=False)

    def _ensure(self) -> None:
        if self._sim is None:
            from stiffflop_mj.arm_model import ArmParams
            from stiffflop_mj.control import ShapeController
            from stiffflop_mj.sim import Simulation

            params = ArmParams(
                n_segments=self.arm.n_links,
                n_bodies=self.n_bodies,
                timestep_s=self.timestep_s,
                rest_length_m=self.arm.rest_length_m,
                max_elongation=self.arm.max_elongation,
                max_bend_rad=self.arm.max_bend_rad,
                gravity=self.gravity,
            )
            self._params = params
            self._sim = Simulation(params=params)
            self._controller = ShapeController(self._sim)

    def limits(self, q_traj: ArrayLike | None = None) -> ShapeLimits:
        """The chambers' pressure range (``control.actuation_limits``, headroom ``pressure_margin``); with
        q_traj (T, 3K), per sample and including the gravity, inertia and damping loads of that motion."""
        from stiffflop_mj.control import actuation_limits, motion_loads

        self._ensure()
        loads = None
        if q_traj is not None:
            q = self.arm.clip_to_limits(_check_traj(self.arm, q_traj))
            loads = motion_loads(self._controller, q, self.duration_s)
        return actuation_limits(self._params, margin=self.pressure_margin, load_offset=loads)

    def execute(self, q_traj: ArrayLike) -> Array:
        from stiffflop_mj.control import clip_to_actuation, execute, motion_loads

        q = self.arm.clip_to_limits(_check_traj(self.arm, q_traj))
        self._ensure()
        if self.gravity_aware_clip:
            q = clip_to_actuation(self._params, q, load_offset=motion_loads(self._controller, q, self.duration_s))
        else:
            q = clip_to_actuation(self._params, q)
        return execute(self._sim, q, self.duration_s, controller=self._controller, n_per_link=self.n_per_link)


def make_backend(name: str, arm: ContinuumArm, *, duration_s: float, n_per_link: int = 10) -> Backend:
    """Backend by name ('physics' or 'kinematic')."""
    if name == "kinematic":
        return KinematicBackend(arm, n_per_link=n_per_link)
    if name == "physics":
        return PhysicsBackend(arm, duration_s=duration_s, n_per_link=n_per_link)
    raise ValueError(f"backend: unknown backend {name!r}; choose one of {', '.join(BACKENDS)}")

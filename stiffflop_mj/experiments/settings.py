"""The one validated settings object of an experiment, built by the CLI, the sweeps and the scripts.

``ExperimentSettings`` checks everything it can before any work or file: the option values, the task
files (loaded once), that the arm's segments can reach every point the task asks for, that the sphere
leaves the arm's straight rest shape free, that every variant fits what is learned on the
demonstration's task, and the refinement settings the experiment resolves to.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stiffflop_mj.experiments.points import POINTS, ControlledPoint
from stiffflop_mj.experiments.registry import EXPERIMENTS, QUICK, ExperimentSpec
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.adapt import INITS
from stiffflop_mj.transfer.backends import BACKENDS
from stiffflop_mj.transfer.objectives import SUCCESS_TOLERANCE, sphere_avoidance
from stiffflop_mj.transfer.refinement import CREDITS, FINALS, FLOOR_RULES, FLOOR_SHAPES, POLICY_SPACES, RefinementConfig
from stiffflop_mj.transfer.task import Task, default_task_path, load_task

__all__ = ["MAX_LINKS", "METHODS", "PAPER_METHOD", "ExperimentSettings", "build_settings", "run_seeds"]

METHODS = ("default", "paper")
# the paper's method (Eq. 3 as written): the whole return, the constant Sigma_0 = min_std^2 I, the policy
# over q and the paper's start, the demonstration retargeted as it is (with Theta's time coordinates)
PAPER_METHOD: dict[str, str | int] = {"credit": "episode", "floor": "fixed", "floor_shape": "isotropic",
                                      "policy_space": "q", "init": "demo", "final": "mean", "finish": 0}  # fmt: skip
MAX_LINKS = 10  # the STIFF-FLOP arm has 2-3 segments; beyond 10 the model (and its IK) is not meant to go


def run_seeds(seed: int, runs: int) -> list[int]:
    """Per-run seeds from SeedSequence(seed).spawn(runs) (independent of the worker count)."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(runs)]


def _int_at_least(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name}: must be an integer, got {value!r}")
    if value < low:
        raise ValueError(f"{name}: must be >= {low}, got {value}")


def _choice(name: str, value: Any, choices: tuple[str, ...], optional: bool = False) -> None:
    if value is None and optional:
        return
    if value not in choices:
        raise ValueError(f"{name}: one of {', '.join(choices)}, got {value!r}")


@dataclass(frozen=True)
class ExperimentSettings:
    """Everything that defines one experiment (validated here; see the module docstring).

    runs / iterations None: the experiment's protocol; workers None: every core; task_paths (): the
    experiment's task files; demo_path None: record the demonstration on the demonstrator arm; the
    refinement options None: resolved for the experiment (``refinement``); scene: the mid-point
    experiment on the physics backend runs in the surgical scene (False: the arm alone); method: "default"
    (the extensions of ``RefinementConfig``) or "paper" (``PAPER_METHOD``); init: the initial policy,
    "adapt" (``transfer.adapt``: moved with the task's via-points; the default method's) or "demo" (the
    retargeted demonstration, the paper's); plan_smoothing_s: over what time [s] the planner smooths the
    motions it sends to the physics arm (None: the backend's ``PhysicsBackend.smoothing_s``); final: the
    policy each run returns (``RefinementConfig.final``; None: its default); finish: corrections of the
    mid-point's returned policy (``RefinementConfig.finish``; None: its default).
    """

    experiment: str
    backend: str = "physics"
    runs: int | None = None
    iterations: int | None = None
    seed: int = 0
    workers: int | None = None
    n_links: int = 3
    credit: str | None = None
    floor: str | None = None
    floor_scale_min: float | None = None
    final: str | None = None
    finish: int | None = None
    policy_space: str | None = None
    floor_shape: str | None = None
    rest_length_m: float = 0.05
    task_paths: tuple[str, ...] = ()
    demo_path: str | None = None
    video: bool = True
    progress: bool = True
    scene: bool = True
    method: str = "default"
    init: str | None = None
    plan_smoothing_s: float | None = None
    tasks: dict[str, Task] = field(init=False, repr=False, compare=False)
    demo_task: Task = field(init=False, repr=False, compare=False)
    demo_task_path: str = field(init=False, repr=False, compare=False)  # the file demo_task was read from

    def __post_init__(self) -> None:
        if self.experiment not in EXPERIMENTS:
            raise ValueError(f"experiment: one of {', '.join(sorted(EXPERIMENTS))}, got {self.experiment!r}")
        spec = self.spec
        self._set(runs=spec.runs if self.runs is None else self.runs,
                  iterations=spec.iterations if self.iterations is None else self.iterations,
                  workers=(os.cpu_count() or 1) if self.workers is None else self.workers,
                  task_paths=tuple(str(p) for p in self.task_paths)
                  or tuple(str(default_task_path(t)) for t in spec.tasks),
                  demo_path=None if self.demo_path is None else str(self.demo_path))  # fmt: skip
        _choice("--backend", self.backend, BACKENDS)
        _int_at_least("--runs", self.runs, 1)
        _int_at_least("--iterations", self.iterations, 0)
        _int_at_least("--seed", self.seed, 0)
        _int_at_least("--workers", self.workers, 1)
        _int_at_least("--n-links", self.n_links, 1)
        if self.n_links > MAX_LINKS:
            raise ValueError(f"--n-links {self.n_links}: at most {MAX_LINKS} segments (a "
                             f"{self.n_links * self.rest_length_m:.2f} m arm of {self.n_links} segments is beyond "
                             "what the model is built for)")  # fmt: skip
        if not (np.isfinite(self.rest_length_m) and 0 < self.rest_length_m <= 1):
            raise ValueError(f"rest_length_m: must be in (0, 1] m, got {self.rest_length_m!r}")
        if self.plan_smoothing_s is not None:
            if not (isinstance(self.plan_smoothing_s, int | float) and not isinstance(self.plan_smoothing_s, bool)
                    and np.isfinite(self.plan_smoothing_s)
                    and 0 <= self.plan_smoothing_s <= 1):
                raise ValueError(f"--plan-smoothing: seconds in [0, 1], got {self.plan_smoothing_s!r}")
            if self.backend != "physics":
                raise ValueError(f"--plan-smoothing applies to the physics backend (the {self.backend} backend "
                                 "plans without smoothing or with its own)")
        _choice("--method", self.method, METHODS)
        if self.finish is not None:
            _int_at_least("--finish", self.finish, 0)
        _choice("--init", self.init, INITS, optional=True)
        self._resolve_method()
        _choice("--credit", self.credit, CREDITS)
        _choice("--floor", self.floor, FLOOR_RULES, optional=True)
        _choice("--policy-space", self.policy_space, POLICY_SPACES, optional=True)
        _choice("--floor-shape", self.floor_shape, FLOOR_SHAPES, optional=True)
        _choice("--final", self.final, FINALS, optional=True)
        self._load_tasks()
        config = self.refinement()
        try:
            self.point.check(config, self.demo_task, dict(zip(self.task_paths, self.tasks.values(), strict=True)))
        except ValueError as err:
            raise _option_named(err) from None

    def _resolve_method(self) -> None:
        """--method paper fixes the options of ``PAPER_METHOD`` (refusing a conflicting one); the default
        method leaves them as given, with the phase credit and the adapted start where not given."""
        fixed = PAPER_METHOD if self.method == "paper" else {"credit": "phase", "init": "adapt"}
        for name, value in fixed.items():
            given = getattr(self, name)
            if self.method == "paper" and given is not None and given != value:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"--method paper sets {flag} {value} (the paper's Eq. 3 as written); got {flag} "
                                 f"{given}: drop {flag} or use --method default")  # fmt: skip
            if given is None:
                self._set(**{name: value})

    def _set(self, **values: Any) -> None:
        for k, v in values.items():
            object.__setattr__(self, k, v)

    def _load_tasks(self) -> None:
        """Load the task files and refuse the ones this arm cannot do (ValueError naming the file)."""
        stems = [Path(p).stem for p in self.task_paths]
        if len(set(stems)) != len(stems):
            raise ValueError("--task: two task files share a name; give them distinct file names")
        tasks = {Path(p).stem: load_task(p) for p in self.task_paths}
        spec, arm = self.spec, self.arm()
        if spec.demo_task is None and len(tasks) == 1:  # a tip task of the user's: demonstrated on itself
            demo_path, demo_task = str(self.task_paths[0]), next(iter(tasks.values()))
        else:
            demo_path = str(default_task_path(spec.demo_task or "tip"))
            demo_task = load_task(demo_path)
        rest_body = arm.backbone(arm.rest_q())[None]  # every motion starts and ends in the straight rest shape
        for path, task in zip(self.task_paths, tasks.values(), strict=True):
            try:
                task.check_reach(arm.reach_m, self.point.via_reach_m(arm), point=self.point.label)
            except ValueError as err:
                raise ValueError(f"{path}: {err}; --n-links {self.n_links} (segments of {self.rest_length_m} m) "
                                 "cannot reach it") from None  # fmt: skip
            if sphere_avoidance(rest_body, task.sphere_center_m, task.sphere_radius_m,
                                body_radius_m=arm.radius_m)[0] == 0.0:
                raise ValueError(f"{path}: the sphere (center {task.sphere_center_m.tolist()}, radius "
                                 f"{task.sphere_radius_m} m) touches the body of the arm's straight rest shape "
                                 f"(the base to [0, 0, {arm.length_m:.3g}] m, {arm.radius_m * 1e3:.0f} mm in "
                                 "radius), where every motion starts and ends: none can avoid it")  # fmt: skip
            self._check_room(path, task, arm)
        self._set(tasks=tasks, demo_task=demo_task, demo_task_path=demo_path)

    def _check_room(self, path: str, task: Task, arm: ContinuumArm) -> None:
        """The via-point rule: the controlled point can count as reaching a via-point anywhere within the
        success tolerance of it, and the body is ``arm.radius_m`` thick there, so a via-point must lie at
        least ``arm.radius_m + SUCCESS_TOLERANCE x length`` from the sphere's surface."""
        room = arm.radius_m + SUCCESS_TOLERANCE * arm.length_m
        gap = np.linalg.norm(task.via_points_m - task.sphere_center_m, axis=1) - task.sphere_radius_m
        for i in np.flatnonzero(gap < room):
            raise ValueError(f"{path}: via_points[{i}] {task.via_points_m[i].tolist()} is {gap[i] * 1e3:.1f} mm from "
                             f"the sphere's surface; the arm's body ({arm.radius_m * 1e3:.0f} mm in radius) reaches "
                             f"it within the {SUCCESS_TOLERANCE * arm.length_m * 1e3:.0f} mm success tolerance "
                             f"only from {room * 1e3:.0f} mm on without touching the sphere")  # fmt: skip

    @property
    def spec(self) -> ExperimentSpec:
        return EXPERIMENTS[self.experiment]

    @property
    def point(self) -> ControlledPoint:
        """The experiment's controlled point (the strategy that prepares, plans and reports for it)."""
        return POINTS[self.spec.point]

    @property
    def in_scene(self) -> bool:
        """Whether the runs take place in the surgical scene (the mid-point experiment on physics)."""
        return self.scene and self.backend == "physics" and self.point.has_scene

    def scene_params(self, task: Task) -> Any:
        """The surgical scene laid out around the task (``physics.scene.SceneParams``), or None."""
        if not self.in_scene:
            return None
        from stiffflop_mj.physics.arm_model import ArmParams

        return self.point.scene(task, 0.5 * ArmParams().diameter_m)

    def refinement(self) -> RefinementConfig:
        """The refinement settings (ValueError for a combination that does not apply)."""
        extra: dict[str, Any] = {} if self.floor_scale_min is None else {"floor_scale_min": self.floor_scale_min}
        if self.final is not None:
            extra["final"] = self.final
        if self.finish is not None:
            extra["finish"] = self.finish
        if self.method == "paper":  # Theta = {mu_i, a_i1} with their time coordinates; Sigma_0 = min_std^2 I
            extra.update(explore_time=True, exploration="isotropic")
        try:
            return RefinementConfig(iterations=int(self.iterations or 0), point_s=self.point.point_s(self.n_links),
                                    credit=str(self.credit), floor=self.floor,
                                    policy_space=self.resolved_policy_space(), floor_shape=self.floor_shape,
                                    **extra)  # fmt: skip
        except ValueError as err:
            raise _option_named(err) from None

    def resolved_policy_space(self) -> str:
        """The policy's coordinates: as given, else the controlled point's default on this backend."""
        return self.policy_space if self.policy_space is not None else self.point.policy_space(self.backend)

    def arm(self) -> ContinuumArm:
        return ContinuumArm(n_links=self.n_links, rest_length_m=self.rest_length_m)


# refinement settings given on the command line under their own name (field -> --field)
_OPTION_FIELDS = ("credit", "floor", "floor_shape", "floor_scale_min", "policy_space", "final", "finish")


def _option_named(err: ValueError) -> ValueError:
    """A refinement setting's error ("field: problem") naming its command-line option ("--field: problem")."""
    field_name, sep, rest = str(err).partition(": ")
    if sep and field_name in _OPTION_FIELDS:
        return ValueError(f"--{field_name.replace('_', '-')}: {rest}")
    return err


def build_settings(experiment: str, *, quick: bool = False, **options: Any) -> ExperimentSettings:
    """Settings from options as a command line gives them (None: not given): ``quick`` sets the backend,
    runs and iterations not given to ``registry.QUICK``'s."""
    given = {k: v for k, v in options.items() if v is not None}
    if quick:
        given = {"backend": QUICK.backend, "runs": QUICK.runs, "iterations": QUICK.iterations, **given}
    return ExperimentSettings(experiment, **given)

"""The controlled point of an experiment, as a strategy object: what is learned from the demonstration,
how a policy's motion becomes q(t), what the arm must reach, and the figures only that point has.

``TipPoint`` (tip and generalize): the policy is q(t) itself, learned once on the demonstration's task and
shared by every variant. ``MidpointPoint`` (the mid-point experiment): the policy is the mid-point's path,
learned per task and turned into q(t) by ``transfer.midpoint.MidpointPlanner`` with the tip on the cut.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.experiments.results import RunRecord, success_interval
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.transfer.adapt import adapt_prepared
from stiffflop_mj.transfer.backends import Backend
from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.midpoint import (
    PLANNER_ITERS,
    REACH_CORRECTIONS,
    MidpointFinish,
    MidpointPlanner,
    check_midpoint_config,
    check_midpoint_reach,
    cut_path,
    midpoint_reach,
    prepare_midpoint,
)
from stiffflop_mj.transfer.objectives import Evaluation
from stiffflop_mj.transfer.refinement import Finisher, Planner, Prepared, RefinementConfig, prepare
from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = ["POINTS", "ControlledPoint", "MidpointControl", "MidpointPoint", "PointControl", "TipControl", "TipPoint",
           "midpoint_criteria", "via_limits_m"]


class PointControl(Protocol):
    """What a run needs beyond its backend: the planner from the policy's motion to q(t) (None: the motion
    is q(t)), the surgeon's tip command to draw (None: none) and the point's own summary figures."""

    tip_command: Array | None

    def planner(self, backend: Backend, task: Task, config: RefinementConfig) -> Planner | None: ...

    def finisher(self, planner: Planner | None) -> Finisher | None: ...

    def figures(self, records: dict[int, RunRecord], demo: Evaluation, arm_length_m: float) -> dict[str, Any]: ...

    def warnings(self, demo: Evaluation, arm_length_m: float) -> list[str]: ...


@dataclass(frozen=True)
class TipControl:
    """The tip is the controlled point: the policy's motion is q(t)."""

    tip_command: None = None

    def planner(self, backend: Backend, task: Task, config: RefinementConfig) -> Planner | None:
        return None

    def finisher(self, planner: Planner | None) -> Finisher | None:
        return None

    def figures(self, records: dict[int, RunRecord], demo: Evaluation, arm_length_m: float) -> dict[str, Any]:
        return {}

    def warnings(self, demo: Evaluation, arm_length_m: float) -> list[str]:
        return []


@dataclass(frozen=True, eq=False)
class MidpointControl:
    """The mid-point is the controlled point: ``tip_command`` (T, 3) [m] the surgeon's cut at the tip,
    ``q_ref`` (T, 3K) [m] the reference solution the nullspace planner starts from, ``reach_m`` (J, T) [m]
    how near the planner brings the point to each via-point over time (``MidpointReach.profile_m``; the
    finish aims where it can, None: where the planned point passes) and ``reach_distance_m`` (J,) [m] the
    closest it brings it while the via-point's mask is active (``MidpointReach.distance_m``; None: unknown)."""

    tip_command: Array
    q_ref: Array
    reach_m: Array | None = None
    reach_distance_m: Array | None = None

    def planner(self, backend: Backend, task: Task, config: RefinementConfig) -> Planner | None:
        if config.point_s is None:
            raise ValueError("config.point_s: the mid-point experiment controls a backbone point (K/2)")
        return MidpointPlanner(backend, self.tip_command, self.q_ref, config.point_s, task.duration_s)

    def finisher(self, planner: Planner | None) -> Finisher | None:
        """The default method's finish on the run's planner (``midpoint.MidpointFinish``)."""
        if not isinstance(planner, MidpointPlanner):
            raise ValueError("the mid-point finish needs the mid-point planner (MidpointControl.planner)")
        return MidpointFinish(planner, self.reach_m)

    def figures(self, records: dict[int, RunRecord], demo: Evaluation, arm_length_m: float) -> dict[str, Any]:
        """How far the measured tip strayed from the surgeon's command, and the distance of the measured
        backbone from the trocar port (the base point, held during the cut); in the scene, the largest
        arm-organ contact force per organ [N]; and how many runs meet the §5.2 criteria
        (:func:`midpoint_criteria`) against the demonstration's evaluation ``demo`` (the paper's start)."""
        if not records:
            return {"tip_tracking_error_m": {"mean": None, "max": None}, "trocar_error_m_max": None}
        tip_err = np.stack([np.linalg.norm(r.final_body[:, -1, :] - self.tip_command, axis=-1)
                            for r in records.values()])  # fmt: skip
        out: dict[str, Any] = {"tip_tracking_error_m": {"mean": float(tip_err.mean()), "max": float(tip_err.max())}}
        scenes = [r.scene for r in records.values()]
        if all(s is not None for s in scenes):
            trocar = np.array([s.trocar_error_m for s in scenes if s is not None])
            names = scenes[0].organs if scenes[0] is not None else ()
            forces = np.stack([s.contact_n for s in scenes if s is not None])
            out["organ_contact_n_max"] = {k: float(v) for k, v in zip(names, forces.max(axis=0), strict=True)}
        else:  # the arm alone: the backbone's base point, the base frame's origin
            trocar = np.array([np.linalg.norm(r.final_body[:, 0, :], axis=-1).max() for r in records.values()])
        out["trocar_error_m_max"] = float(trocar.max())
        finals = list(records.values())
        finished = [r for r in finals if r.finish_returns.size > 1]
        if finished:
            out["finish"] = _finish_summary(finished)
        out["criteria"] = midpoint_criteria(np.array([r.final.via_point_distance_m for r in finals]),
                                            np.array([r.final.violation_steps for r in finals]),
                                            tip_err.max(axis=1), trocar, demo.via_point_distance_m,
                                            arm_length_m, reach_m=self.reach_distance_m)  # fmt: skip
        return out

    def warnings(self, demo: Evaluation, arm_length_m: float) -> list[str]:
        """One line per via-point the planner cannot bring the mid-point within the §5.2 criterion's distance
        of (:func:`midpoint_criteria` against ``demo``, the paper's start) while its mask is active (the reach
        check's distance): the experiment runs, but its runs are not expected to meet that criterion."""
        if self.reach_distance_m is None:
            return []
        demo_m = np.asarray(demo.via_point_distance_m, dtype=float)
        limit = via_limits_m(demo_m, arm_length_m)
        reach = self.reach_distance_m
        return [f"via_points[{j}]: the planner brings the mid-point no closer than {reach[j] * 1e3:.2f} mm to it "
                f"while its mask is active, and the §5.2 criterion asks {limit[j] * 1e3:.2f} mm (half the paper's "
                f"start's {demo_m[j] * 1e3:.2f} mm, at least 1 % of the arm's length): the runs are not expected "
                "to meet it"
                for j in np.flatnonzero(reach > limit)]  # fmt: skip


def _finish_summary(records: list[RunRecord]) -> dict[str, Any]:
    """What the finish (``midpoint.MidpointFinish``) changed over the finished runs: how many it changed, their
    farthest via-point's distance [m] before and after (mean; None for results written without it) and the
    return's change (mean, min)."""
    change = np.array([r.final_return - r.finish_returns[0] for r in records])
    out: dict[str, Any] = {"corrections": int(records[0].finish_returns.size - 1),
                           "runs_changed": int(np.sum(change != 0.0)), "return_change_mean": float(change.mean()),
                           "return_change_min": float(change.min()), "farthest_via_m": None}  # fmt: skip
    if all(r.finish_misses_m.size for r in records):
        out["farthest_via_m"] = {"before": float(np.mean([r.finish_misses_m[0] for r in records])),
                                 "after": float(np.mean([np.max(r.final.via_point_distance_m, initial=0.0)
                                                         for r in records]))}  # fmt: skip
    return out


TIP_TRACKING_LIMIT = 0.01  # the tip's largest distance from the surgeon's cut, as a fraction of the arm length
TROCAR_LIMIT_M = 0.002  # the backbone's largest distance from the trocar port [m]


def via_limits_m(demo_via_m: Array, arm_length_m: float) -> Array:
    """The §5.2 criterion's distance per via-point [m]: max(half the demonstration's distance
    ``demo_via_m`` (J,), 1 % of the arm length)."""
    return np.maximum(np.asarray(demo_via_m, dtype=float) / 2, TIP_TRACKING_LIMIT * arm_length_m)


def midpoint_criteria(via_m: ArrayLike, violation_steps: ArrayLike, tip_max_m: ArrayLike, trocar_max_m: ArrayLike,
                      demo_via_m: ArrayLike, arm_length_m: float, *,
                      reach_m: ArrayLike | None = None) -> dict[str, Any]:  # fmt: skip
    """How many of R runs meet each criterion of the mid-point experiment (paper §5.2: the refined mid-point
    "passes closer to the via-points than the initial demonstration" without interfering with the
    teleoperation) and all of them: ``sphere`` the body's surface clear of the sphere at every step
    (``violation_steps`` (R,) 0), ``via`` every via-point within max(half the demonstration's distance
    ``demo_via_m`` (J,) (its policy, the paper's start), 1 % of the arm length) (``via_m`` (R, J) [m]),
    ``tip`` the tip within 1 % of the arm length of the cut throughout (``tip_max_m`` (R,)), ``trocar`` the
    backbone within 2 mm of the port (``trocar_max_m`` (R,)). Returns the counts, the runs and the limits [m];
    given ``reach_m`` (J,) [m], the closest the planner brings the point to each via-point (the reach
    check's), also those and ``beyond_reach``, the via-points whose limit is nearer than that."""
    via, demo = np.atleast_2d(np.asarray(via_m, dtype=float)), np.asarray(demo_via_m, dtype=float)
    if demo.shape != via.shape[1:]:
        raise ValueError(f"midpoint_criteria: demo_via_m {demo.shape} must give one distance per via-point of "
                         f"via_m {via.shape}")  # fmt: skip
    via_limit = via_limits_m(demo, arm_length_m)
    tip_limit = TIP_TRACKING_LIMIT * arm_length_m
    met = {
        "sphere": np.asarray(violation_steps) == 0,
        "via": np.all(via <= via_limit, axis=1),
        "tip": np.asarray(tip_max_m, dtype=float) <= tip_limit,
        "trocar": np.asarray(trocar_max_m, dtype=float) <= TROCAR_LIMIT_M,
    }
    shapes = {k: v.shape for k, v in met.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"midpoint_criteria: one value per run for every criterion, got shapes {shapes}")
    every = np.logical_and.reduce(list(met.values()))
    out: dict[str, Any] = {
        "runs": int(every.size),
        "met": {k: int(v.sum()) for k, v in met.items()},
        "all": int(every.sum()),
        "all_rate_ci95": success_interval(int(every.sum()), int(every.size)),
        "limits_m": {"via": via_limit.tolist(), "tip": tip_limit, "trocar": TROCAR_LIMIT_M},
    }
    if reach_m is not None:
        reach = np.asarray(reach_m, dtype=float)
        if reach.shape != demo.shape:
            raise ValueError(f"midpoint_criteria: reach_m {reach.shape} must give one distance per via-point of "
                             f"via_m {via.shape}")  # fmt: skip
        out["reach_m"] = reach.tolist()
        out["beyond_reach"] = np.flatnonzero(reach > via_limit).tolist()
    return out


class ControlledPoint(Protocol):
    """An experiment's controlled point (see the module docstring)."""

    label: str
    has_scene: bool
    planner_iters: int | None  # iterations of the point's planner (config.json; None: no planner)
    planner_rounds: tuple[int, int] | None  # the planner's smoothing rounds, least and most (config.json)

    def point_s(self, n_links: int) -> float | None: ...

    def via_reach_m(self, arm: ContinuumArm) -> float: ...

    def policy_space(self, backend: str) -> str: ...

    def check(self, config: RefinementConfig, demo_task: Task, tasks: dict[str, Task]) -> None: ...

    def scene(self, task: Task, arm_radius_m: float) -> Any: ...

    def prepare(self, arm: ContinuumArm, demo_task: Task, tasks: dict[str, Task], demo: Demonstration,
                config: RefinementConfig, seed: int, backend: Backend,
                init: str) -> dict[str, tuple[Prepared, PointControl]]: ...  # fmt: skip


def _shape(t: Task) -> str:
    return (f"{len(t.via_points_m)} via-point(s), {len(t.irrelevant_m)} irrelevant candidate(s), "
            f"{t.duration_s:g} s in {t.steps} steps")  # fmt: skip


class TipPoint:
    """The tip experiments: the policy over q(t) (or the chambers' pressures), learned once."""

    label = "tip"
    has_scene = False
    planner_iters = None
    planner_rounds = None

    def point_s(self, n_links: int) -> float | None:
        return None

    def via_reach_m(self, arm: ContinuumArm) -> float:
        return arm.reach_m

    def policy_space(self, backend: str) -> str:
        """"pressure" on the backends that hold only the chambers' range (there it is a box), else "q"."""
        return "pressure" if backend in ("physics", "pneumatic") else "q"

    def check(self, config: RefinementConfig, demo_task: Task, tasks: dict[str, Task]) -> None:
        """Refuse a variant the mask and policy learned on ``demo_task`` do not fit: the mask has one column
        per candidate of the demonstration's task and one row per step, and the policy spans its duration."""
        for path, task in tasks.items():
            same = (len(task.via_points_m) == len(demo_task.via_points_m)
                    and len(task.irrelevant_m) == len(demo_task.irrelevant_m)
                    and task.duration_s == demo_task.duration_s and task.steps == demo_task.steps)  # fmt: skip
            if not same:
                raise ValueError(f"{path}: a variant is refined with the mask and policy learned on the "
                                 f"demonstration's task ({_shape(demo_task)}); this one has {_shape(task)}. Move "
                                 "the points but keep their number and the timing, or run it as its own tip "
                                 "experiment (stiffflop experiment tip --task FILE)")  # fmt: skip

    def scene(self, task: Task, arm_radius_m: float) -> Any:
        raise ValueError("scene: the tip experiments have no surgical scene")

    def prepare(self, arm: ContinuumArm, demo_task: Task, tasks: dict[str, Task], demo: Demonstration,
                config: RefinementConfig, seed: int, backend: Backend,
                init: str) -> dict[str, tuple[Prepared, PointControl]]:  # fmt: skip
        """One preparation on the demonstration's task, retargeted within what ``backend`` can hold; with
        ``init`` "adapt", each variant's initial policy moved to its via-points (``transfer.adapt``)."""
        prepared = prepare(arm, demo_task, demo, config, seed=seed, backend=backend)
        if init == "demo":
            return {name: (prepared, TipControl()) for name in tasks}
        return {name: (adapt_prepared(prepared, task, config, seed=seed, backend=backend), TipControl())
                for name, task in tasks.items()}  # fmt: skip


class MidpointPoint:
    """The mid-point experiment: the policy over the mid-point's path, learned per task on its cut."""

    label = "mid-point"
    has_scene = True
    planner_iters = PLANNER_ITERS
    planner_rounds = (MidpointPlanner.rounds, MidpointPlanner.max_rounds)

    def point_s(self, n_links: int) -> float | None:
        return n_links / 2

    def via_reach_m(self, arm: ContinuumArm) -> float:
        return arm.reach_m / 2  # the mid-point: half the links

    def policy_space(self, backend: str) -> str:
        return "q"

    def check(self, config: RefinementConfig, demo_task: Task, tasks: dict[str, Task]) -> None:
        check_midpoint_config(config)
        for path, task in tasks.items():
            if task.cut_m is None:
                raise ValueError(f"{path}: the mid-point experiment needs a 'cut' polyline (the surgeon's tip path)")

    def scene(self, task: Task, arm_radius_m: float) -> Any:
        """The surgical scene laid out around the cut and the via-points."""
        from stiffflop_mj.physics.scene import scene_for_task

        return scene_for_task(np.vstack([cut_path(task), task.via_points_m]), arm_radius_m=arm_radius_m)

    def prepare(self, arm: ContinuumArm, demo_task: Task, tasks: dict[str, Task], demo: Demonstration,
                config: RefinementConfig, seed: int, backend: Backend,
                init: str) -> dict[str, tuple[Prepared, PointControl]]:  # fmt: skip
        """Per task, the policy learned on its own cut (with ``init`` "adapt", its start moved onto the
        task's via-points while their masks are active, onto the subset of them that ``backend``'s execution
        scores highest, ``midpoint.displaced_start``); a task with a
        via-point the mid-point cannot come within the success tolerance of while its mask is active, with
        the tip on the cut and within what ``backend`` holds, is refused
        (``midpoint.check_midpoint_reach``)."""
        out: dict[str, tuple[Prepared, PointControl]] = {}
        for name, task in tasks.items():
            prepared, tip, q_ref = prepare_midpoint(arm, task, demo, config, seed=seed, adapt=init == "adapt",
                                                   backend=backend)
            try:
                reach = midpoint_reach(prepared, tip, q_ref, backend, float(config.point_s or 0.0),
                                       corrections=REACH_CORRECTIONS)
                check_midpoint_reach(reach, task, arm, backend.name)
            except ValueError as err:
                raise ValueError(f"{name}: {err}") from None
            out[name] = (prepared, MidpointControl(tip, q_ref, reach.profile_m, reach.distance_m))
        return out


POINTS: dict[str, ControlledPoint] = {"tip": TipPoint(), "midpoint": MidpointPoint()}

"""Collaborative control (paper §2.2 and §5.2): the surgeon drives the tip, the arm learns its body motion.

The tip follows a scripted teleoperated cutting motion (the task's ``cut`` polyline: approach, a short
back-and-forth cut, withdraw). The mid-point P(K/2) is moved in the nullspace of the tip task, the
paper's q0(t) = integral of (I - J^+ J) J^+(s) dP/dt; what is learned and refined is that mid-point motion.

* The policy Omega over [t, P_mid] (P in units of L0) is initialized from the same demonstration as the
  tip experiment, mapped onto the mid-point: the demonstration is rescaled to the soft arm (ratio of arm
  lengths), then by the ratio of the mid-point's and the demonstration's distance from the base at the
  start (the arm holding the first cut command with its nullspace at rest). The adapted start (the
  default) moves it onto the via-points it needs to be moved onto (``displaced_start``).
* The mask is learned from the demonstration's candidates at that scale (mid-point via-point distances
  and sphere avoidance; no irrelevant candidate, as in the paper).
* A trial's mid-point path is read out by GMR, turned into q(t) by the ``MidpointPlanner`` (the batched
  nullspace solve: tip first, mid-point second), executed by a backend and scored on the measured body.

The base is inserted through the trocar and held during the cut, so the port is the arm's base point;
the trocar error reported is the distance of the measured backbone from that port.
"""

from __future__ import annotations

import copy
import itertools
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.kinematics.ik import PointTask, TipTask, solve_position, solve_within_limits, track
from stiffflop_mj.learning.policy import GMMPolicy
from stiffflop_mj.transfer.adapt import mask_phases, start_displacement
from stiffflop_mj.transfer.backends import COMMAND_TOLERANCE_M, Backend, commanded_as_planned
from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.objectives import SUCCESS_TOLERANCE, Evaluation, candidate_names, sphere_clearance_m
from stiffflop_mj.transfer.refinement import (
    Prepared,
    RefinementConfig,
    demo_path,
    evaluate_policy,
    fit_policy,
    learn_mask,
    policy_trajectory,
)
from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]
PLANNER_ITERS = 12  # iterations of the mid-point planner's solve (MidpointPlanner)
PLAN_TOLERANCE_M = COMMAND_TOLERANCE_M  # a plan is commanded as planned if the backend's projection moves it less

__all__ = ["REACH_CORRECTIONS", "KeptPlan", "MidpointFinish", "MidpointPlanner", "MidpointReach", "best_subset",
           "check_midpoint_config", "check_midpoint_reach", "cut_path", "displaced_start", "midpoint_reach",
           "prepare_midpoint"]


def cut_path(task: Task) -> Array:
    """The surgeon's tip command at the task's sample times: (T, 3) [m].

    The ``cut`` polyline is followed at a speed profile that is uniform in arc length per leg with
    smooth (minimum-jerk) starts and stops at every corner, legs timed in proportion to their lengths.
    """
    if task.cut_m is None:
        raise ValueError("task: the mid-point experiment needs a 'cut' polyline (the surgeon's tip path)")
    pts = np.asarray(task.cut_m, dtype=float)
    legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)  # all > 0: the task refuses coinciding cut points
    bounds = np.concatenate([[0.0], np.cumsum(legs)]) / legs.sum()
    u = task.times_s / task.duration_s
    out = np.empty((len(u), 3))
    for n, x in enumerate(u):
        i = min(int(np.searchsorted(bounds, x, side="right")) - 1, len(legs) - 1)
        w = (x - bounds[i]) / (bounds[i + 1] - bounds[i])
        w = w * w * w * (10 - 15 * w + 6 * w * w)  # minimum-jerk ease within the leg
        out[n] = pts[i] + w * (pts[i + 1] - pts[i])
    return out


@dataclass(frozen=True, eq=False)
class MidpointPlanner:
    """Maps a mid-point path (T, 3) [m] to q(t) (T, 3K) [m] for a backend: the tip on the surgeon's cut
    path ``tip_m`` (T, 3), the backbone point at ``s`` on the mid-point path in the tip task's nullspace,
    within what ``backend`` can hold. ``q_ref`` (T, 3K) is the smooth reference solution the batched solve
    starts from; the backend itself executes the plan (``refinement.evaluate_policy(planner=...)``).
    ``iters`` Gauss-Newton iterations of the tip-and-mid-point solve: enough that doubling them moves the
    mid-point's closest approach to a via-point it is asked to hold by less than 0.5 mm
    (``experiments/reach.py --iters``; with 6 it stopped short of a via-point at the edge of the
    mid-point's reach by up to 3 mm, docs/results-0.2.0.md). ``rounds`` smoothing rounds at least and
    ``max_rounds`` at most (``ik.solve_within_limits``): more while the backend would not command the plan
    as planned (its ``project`` moves q by more than ``PLAN_TOLERANCE_M``: the plan leaves the chambers'
    range under its own loads, and the arm, clipped, leaves the cut)."""

    backend: Backend
    tip_m: Array
    q_ref: Array
    s: float
    duration_s: float
    iters: int = PLANNER_ITERS
    rounds: int = 2
    max_rounds: int = 8

    def plan(self, motion_m: ArrayLike) -> Array:
        """q(t) (T, 3K) putting the tip on its path and the mid-point on ``motion_m`` in its nullspace, within
        the backend's ``limits`` (for the physics arm the chambers' pressure range under the loads of the
        planned motion), smoothed over the backend's ``smoothing_s`` (see ``ik.solve_within_limits``)."""
        sigma = self.backend.smoothing_s / (self.duration_s / (self.q_ref.shape[0] - 1))
        return solve_within_limits(self.backend.arm, self.q_ref, self.tip_m, self.backend.limits,
                                   points=[(self.s, motion_m)], iters=self.iters, smoothing_samples=sigma,
                                   rounds=self.rounds, settled=self.commanded_as_planned,
                                   max_rounds=self.max_rounds)  # fmt: skip

    def commanded_as_planned(self, q: Array) -> bool:
        """True if the backend commands q (T, 3K) [m] as it is (``backends.commanded_as_planned``)."""
        return commanded_as_planned(self.backend, q)


class KeptPlan:
    """``planner``, keeping the last q (T, 3K) [m] it planned (the finish corrects by the planned miss), so
    that a policy is planned once."""

    def __init__(self, planner: MidpointPlanner) -> None:
        self.planner = planner
        self.q: Array | None = None

    def plan(self, motion_m: ArrayLike) -> Array:
        self.q = self.planner.plan(motion_m)
        return self.q


def _farthest(evaluation: Evaluation) -> float:
    """The largest closest distance [m] of the controlled point to a via-point (0 without via-points)."""
    return float(np.max(evaluation.via_point_distance_m, initial=0.0))


@dataclass(frozen=True, eq=False)
class MidpointFinish:
    """The default method's finish of a mid-point run (``RefinementConfig.finish`` corrections).

    The search's return sums the via-points' rewards over their masks, and near a via-point it hardly separates a
    pass 0.3 mm from it from one 3 mm away (exp(-alpha d) of 0.98 and 0.83 at the paper's alpha), so a run can end
    passing one via-point millimetres off. Each correction moves the policy's mid-point path toward every relevant
    via-point at the time t* in the half-maximum phase of its mask (``adapt.mask_phases``) where the planned
    mid-point passes it closest, by a Gaussian in time as wide as that phase: the path's point there moved by the
    planned miss v - P_plan(t*), as the reach check's corrections move their target. Given ``reach_m`` (J, T) [m]
    (``MidpointReach.profile_m``: how near the planner brings the point to each via-point at each sample), t* is
    where the larger of the planned pass's distance and that reach is smallest: where the pass is near and the
    planner can bring it on. The shifted path is read back into the policy's means (``GMMPolicy.with_readout_fit``:
    priors, time coordinates and covariances kept), planned and executed by ``planner``. Kept is the policy, of the
    given one and its corrections, whose farthest via-point the executed mid-point passes nearest (the largest of
    ``Evaluation.via_point_distance_m``), among those with no more steps on the sphere than the given one: the
    finish aims at the via-points, and its return may fall below the given one's (the summary prints by how much)."""

    planner: MidpointPlanner
    reach_m: Array | None = None

    def finish(self, prepared: Prepared, policy: GMMPolicy, evaluation: Evaluation, motion: Array, body: Array,
               config: RefinementConfig) -> tuple[GMMPolicy, Evaluation, Array, Array, Array]:
        """(policy, evaluation, motion (T, 3), body (T, P, 3), scores (1 + config.finish, 2)): the kept
        policy (see the class) and, per policy from the given one on, its return and the largest closest
        distance [m] of the executed mid-point to a via-point."""
        task, t, arm = prepared.task, prepared.t_norm, prepared.arm
        s = float(config.point_s or 0.0)
        if self.reach_m is not None and np.shape(self.reach_m) != (len(task.via_points_m), t.size):
            raise ValueError(f"reach_m: one distance per via-point and sample, shape "
                             f"{(len(task.via_points_m), t.size)}; got {np.shape(self.reach_m)}")  # fmt: skip
        peaks, widths = mask_phases(prepared.mask, t, len(task.via_points_m))
        half = widths * np.sqrt(2.0 * np.log(2.0))
        kept = KeptPlan(self.planner)
        best = (policy, evaluation, motion, body)
        current, planned = policy, arm.point(self.planner.plan(motion), s)
        scores = [(evaluation.ret, _farthest(evaluation))]
        for _ in range(int(config.finish or 0)):
            path = policy_trajectory(prepared, current)
            shift = np.zeros_like(path)
            for j, v in enumerate(task.via_points_m):
                active = np.flatnonzero(np.abs(t - peaks[j]) <= max(half[j], 1e-9))
                miss = np.linalg.norm(planned[active] - v, axis=1)
                if self.reach_m is not None and np.isfinite(self.reach_m[j, active]).any():
                    miss = np.maximum(miss, self.reach_m[j, active])
                n = int(active[np.argmin(miss)])
                weight = np.exp(-0.5 * ((t - t[n]) / max(widths[j], 1e-9)) ** 2)[:, None]
                shift += weight * (v - planned[n])
            current = current.with_readout_fit(t, prepared.coords.from_q(path + shift))
            ev, m, b = evaluate_policy(prepared, task, current, self.planner.backend, config, planner=kept)
            assert kept.q is not None  # evaluate_policy plans the policy's motion once
            planned = arm.point(kept.q, s)
            scores.append((ev.ret, _farthest(ev)))
            if ev.violation_steps <= evaluation.violation_steps and scores[-1][1] < _farthest(best[1]):
                best = (current, ev, m, b)
        if best[0] is not current:  # the backend's last measurements (e.g. the scene's) are the kept policy's
            ev, m, b = evaluate_policy(prepared, task, best[0], self.planner.backend, config, planner=self.planner)
            best = (best[0], ev, m, b)
        return (*best, np.asarray(scores))


def check_midpoint_config(config: RefinementConfig) -> None:
    """Refuse refinement settings that do not apply to a policy over the mid-point's path (ValueError)."""
    if config.point_s is None:
        raise ValueError("config.point_s: the mid-point experiment controls a backbone point (K/2)")
    if config.policy_space != "q":
        raise ValueError("policy_space: the mid-point experiment's policy is the mid-point's path; only 'q' applies")
    if config.floor_shape == "motion":
        raise ValueError("floor_shape: 'motion' shapes a policy over the arm's shapes (tip and generalize); the "
                         "mid-point experiment's policy is the mid-point's path: use 'policy' or 'isotropic'")


def prepare_midpoint(
    arm: ContinuumArm, task: Task, demo: Demonstration, config: RefinementConfig, *, seed: int = 0,
    adapt: bool = False, backend: Backend | None = None,
) -> tuple[Prepared, Array, Array]:
    """Mask, initial mid-point policy and the tip command from one demonstration.

    Returns (prepared, tip path (T, 3), q_ref (T, 3K)); ``prepared.q_retarget`` is q_ref and
    ``prepared.policy0`` is a GMM over [t / duration, P_mid / L0]: fitted to the mapped demonstration, or
    with ``adapt`` to it moved onto the via-points at the peaks of their masks, from where it was then (the
    adapted start of ``transfer.adapt``, on the mid-point's path; ``prepared.paper_start`` then holds the
    former). Without a ``backend`` it is moved onto every via-point; with one, onto the subset of them
    whose start the backend's execution scores highest (:func:`displaced_start`).
    """
    check_midpoint_config(config)
    times = task.times_s
    tip = cut_path(task)
    try:
        q0 = solve_position(arm, tip[0], tol_m=1e-6 * arm.length_m)
    except Exception:  # noqa: BLE001 - least squares from rest if the first command is out of reach
        q0 = arm.rest_q()
    # the demonstration mapped onto the controlled point by the ratio of distances from the base at t = 0
    path = demo_path(arm, task, demo)
    ratio = np.linalg.norm(arm.point(q0, config.point_s)) / max(float(np.linalg.norm(path[0])), 1e-9)
    mid_demo = path * ratio
    t_norm = times / task.duration_s
    rng = np.random.default_rng(seed)
    rewards, mask_gmm, mask = learn_mask(task, mid_demo, config, rng)
    # smooth reference: sequential nullspace tracking of the demonstrated mid-point path
    ref = track(arm, q0, [TipTask(tip), PointTask(config.point_s, mid_demo)], iters_per_step=2)
    fit_rng = copy.deepcopy(rng)  # every start is fitted from the same draws (the paper's as without ``adapt``)
    moved = np.ones(len(task.via_points_m), dtype=bool) if adapt else np.zeros(len(task.via_points_m), dtype=bool)
    policy0 = _start_policy(mid_demo, mask, t_norm, task.via_points_m, moved, config, fit_rng, arm.rest_length_m)
    prepared = Prepared(
        arm=arm,
        task=task,
        names=candidate_names(task),
        times_s=times,
        demo_path_m=mid_demo,
        demo_rewards=rewards,
        mask_gmm=mask_gmm,
        mask=mask,
        q_retarget=ref.q,
        retarget_error_m=ref.errors[:, 0],
        policy0=policy0,
    )
    if not adapt:
        return prepared, tip, ref.q
    paper = _start_policy(mid_demo, mask, t_norm, task.via_points_m, ~moved, config, fit_rng, arm.rest_length_m)
    prepared = replace(prepared, paper_start=replace(prepared, policy0=paper))
    if backend is not None:
        planner = MidpointPlanner(backend, tip, ref.q, float(config.point_s or 0.0), task.duration_s)
        policy0, _, tried = displaced_start(prepared, planner, config, fit_rng)
        prepared = replace(prepared, policy0=policy0, start_candidates=tried)
    return prepared, tip, ref.q


def _start_policy(path_m: Array, mask: Array, t_norm: Array, via_points_m: Array, moved: NDArray[np.bool_],
                  config: RefinementConfig, rng: np.random.Generator, length_m: float) -> GMMPolicy:
    """The mid-point policy fitted (with a copy of ``rng``) to ``path_m`` (T, 3) moved onto the via-points
    where ``moved`` (J,) is set at the peaks of their masks and held where it was at the others'."""
    start = path_m
    if np.any(moved):
        peaks, widths = mask_phases(mask, t_norm, len(via_points_m))
        at_peaks = np.stack([np.interp(peaks, t_norm, path_m[:, d]) for d in range(3)], axis=1)
        moves = np.where(moved[:, None], via_points_m - at_peaks, 0.0)
        start = path_m + start_displacement(t_norm, peaks, widths, moves)
    return fit_policy(t_norm, start / length_m, config, copy.deepcopy(rng))


EXHAUSTIVE_VIA_POINTS = 4  # up to this many via-points every subset is tried for the mid-point's start


def best_subset(n: int, score: Callable[[NDArray[np.bool_]], float], *,
                exhaustive_up_to: int = EXHAUSTIVE_VIA_POINTS) -> NDArray[np.bool_]:
    """The subset (n,) of n items with the highest ``score``, ties going to the larger subset tried first.

    Up to ``exhaustive_up_to`` items every subset is scored ("all" first, "none" last); beyond, a local
    search from "all": each step toggles the item whose toggle raises the score most, until none does.
    """
    if n <= exhaustive_up_to:
        subsets = [np.array(c, dtype=bool) for c in itertools.product((True, False), repeat=n)]
        scores = [score(c) for c in subsets]
        return subsets[int(np.argmax(scores))]  # argmax: the first of equal scores
    moved = np.ones(n, dtype=bool)
    best, seen = score(moved), {moved.tobytes()}
    while True:
        step = None
        for j in range(n):
            flip = moved.copy()
            flip[j] = ~flip[j]
            if flip.tobytes() in seen:
                continue
            seen.add(flip.tobytes())
            value = score(flip)
            if value > best:
                best, step = value, flip
        if step is None:
            return moved
        moved = step


def displaced_start(
    prepared: Prepared, planner: MidpointPlanner, config: RefinementConfig, rng: np.random.Generator,
) -> tuple[GMMPolicy, NDArray[np.bool_], dict[str, Evaluation]]:
    """The adapted mid-point start: (policy, which via-points (J,) its path was moved onto, the evaluation
    of every start tried, keyed by the via-points it was moved onto: "via1+via2", "via2", ..., "none").

    The mid-point is moved in the tip task's nullspace within what the backend holds, so the planner's
    mid-point is not the commanded path: moving the commanded path onto one via-point can carry the
    executed mid-point away from another that the demonstration already passed. Of the starts moved onto
    a subset of the via-points (held where the demonstration was at the others'; "none" is the paper's
    start), this keeps the one whose motion, planned and executed by ``planner.backend``, the learned
    objective scores highest (:func:`best_subset`: every subset up to ``EXHAUSTIVE_VIA_POINTS``
    via-points). Each candidate costs one planned and executed rollout; the refinement's trials are not
    spent on it.
    """
    task = prepared.task
    names = [n for n in prepared.names if n.startswith("via")][: len(task.via_points_m)]
    tried: dict[str, Evaluation] = {}
    policies: dict[bytes, GMMPolicy] = {}

    def score(moved: NDArray[np.bool_]) -> float:
        policy = _start_policy(prepared.demo_path_m, prepared.mask, prepared.t_norm, task.via_points_m, moved,
                               config, rng, prepared.arm.rest_length_m)  # fmt: skip
        ev = evaluate_policy(prepared, task, policy, planner.backend, config, planner=planner)[0]
        tried["+".join(n for n, m in zip(names, moved, strict=True) if m) or "none"] = ev
        policies[moved.tobytes()] = policy
        return ev.ret

    moved = best_subset(len(task.via_points_m), score)
    return policies[moved.tobytes()], moved, tried


@dataclass(frozen=True, eq=False)
class MidpointReach:
    """Where the controlled point can be, per relevant via-point, while its mask is active and the body's
    surface is clear of the sphere: ``closest_m`` (J, 3) the held point nearest it (NaN where no held
    shape is clear), ``distance_m`` (J,) [m] (inf there), ``time_s`` (J,) when, and ``touching`` (J,) how
    many of the active samples put the point within the success tolerance only with the body on the sphere;
    ``plans_q`` (J, T, 3K) [m] the plan in which each closest point was found (NaN where none was) and
    ``profile_m`` (J, T) [m] the distance of that plan's point from the via-point at every sample (inf where
    there is no plan): where in time the planner brings the point near it."""

    closest_m: Array
    distance_m: Array
    time_s: Array
    touching: NDArray[np.int_]
    plans_q: Array
    profile_m: Array


REACH_CORRECTIONS = 8  # re-plans of the experiment's reach check, each with the target moved by the last miss


def midpoint_reach(prepared: Prepared, tip_m: Array, q_ref: Array, backend: Backend, s: float, *,
                   corrections: int = 0) -> MidpointReach:
    """How close the backbone point at ``s`` comes to each via-point of ``prepared.task`` with the tip on the
    surgeon's cut ``tip_m`` (T, 3), in the plan the experiment's own ``MidpointPlanner`` makes for ``backend``
    when asked to hold the point on the via-point throughout (within what the backend holds, smoothed as
    the experiment's plans are), with the body's surface clear of the sphere, over the samples where the
    via-point's mask is active (the half-maximum phase of its column, ``adapt.mask_phases``).

    The planner moves the point only in the tip task's nullspace and within the chambers' range, so it
    falls short of a target it cannot hold. With ``corrections`` > 0 it is asked that many times more,
    each time for the last target moved by the planned point's miss, weighted in time by the via-point's
    mask (a Gaussian as wide as its active phase): the closest approach of any of these plans counts. That
    is where the planner can bring the point, not only where it holds it (the experiment's check:
    ``REACH_CORRECTIONS``; the shipped task's rule 1 places via-points where it holds it, 0)."""
    task, arm = prepared.task, prepared.arm
    peaks, widths = mask_phases(prepared.mask, prepared.t_norm, len(task.via_points_m))
    half = widths * np.sqrt(2.0 * np.log(2.0))  # the half-maximum half-width
    tol = SUCCESS_TOLERANCE * arm.length_m
    J = len(peaks)
    closest, dist, when = np.full((J, 3), np.nan), np.full(J, np.inf), np.full(J, np.nan)
    touching = np.zeros(J, dtype=int)
    plans = np.full((J, *q_ref.shape), np.nan)
    profile = np.full((J, len(prepared.t_norm)), np.inf)
    planner = MidpointPlanner(backend, tip_m, q_ref, s, task.duration_s)
    for j, v in enumerate(task.via_points_m):
        active = np.flatnonzero(np.abs(prepared.t_norm - peaks[j]) <= max(half[j], 1e-9))
        weight = np.exp(-0.5 * ((prepared.t_norm - peaks[j]) / max(widths[j], 1e-9)) ** 2)[:, None]
        target = np.tile(v, (len(prepared.t_norm), 1))
        for _ in range(corrections + 1):
            q = planner.plan(target)
            points = arm.point(q, s)
            d = np.linalg.norm(points[active] - v, axis=1)
            clear = sphere_clearance_m(arm.backbone(q[active]), task.sphere_center_m, task.sphere_radius_m,
                                       body_radius_m=arm.radius_m) >= 0.0  # fmt: skip
            touching[j] = max(touching[j], int(np.sum((d <= tol) & ~clear)))
            if np.any(clear) and np.min(d[clear]) < dist[j]:
                k = int(np.flatnonzero(clear)[np.argmin(d[clear])])
                closest[j], dist[j], when[j] = points[active[k]], d[k], prepared.times_s[active[k]]
                plans[j], profile[j] = q, np.linalg.norm(points - v, axis=1)
            target = target + weight * (v - points)
    return MidpointReach(closest, dist, when, touching, plans, profile)


def check_midpoint_reach(reach: MidpointReach, task: Task, arm: ContinuumArm, backend_name: str) -> None:
    """Refuse a task with a via-point the controlled point cannot come within the success tolerance of
    while its mask is active with the body clear of the sphere (ValueError naming the point, the closest
    distance it can reach, and whether the body's contact with the sphere is what holds it off)."""
    tol = SUCCESS_TOLERANCE * arm.length_m
    for j in np.flatnonzero(reach.distance_m > tol):
        head = f"via_points[{j}] {task.via_points_m[j].tolist()}: with the tip on the cut"
        why = (f"; {reach.touching[j]} held shapes come within it but with the body's surface on the sphere"
               if reach.touching[j] else "")
        if not np.isfinite(reach.distance_m[j]):
            raise ValueError(f"{head}, every shape the {backend_name} arm holds while its mask is active puts "
                             f"the body on the sphere{why}")  # fmt: skip
        raise ValueError(f"{head} and the body clear of the sphere, the {backend_name} arm's mid-point comes no "
                         f"closer than {reach.distance_m[j] * 1e3:.1f} mm to it while its "
                         f"mask is active (nearest at t = {reach.time_s[j]:.2f} s: "
                         f"{np.round(reach.closest_m[j], 4).tolist()}); the success tolerance is "
                         f"{tol * 1e3:.0f} mm{why}")  # fmt: skip


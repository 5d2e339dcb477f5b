"""Skill transfer (paper §3 and §5): from a demonstration to a refined policy on the soft arm.

1. ``prepare``: candidate objectives on the (rescaled) demonstration -> GMM Omega^r on [t, r] (BIC) ->
   mask mu^r(t) by GMR; retarget the demonstration (rescale by the ratio of arm lengths, least-squares
   IK with a fixed tip axis) -> q(t) -> GMM Omega^q on [t, q] (BIC) = the initial policy.
2. ``run_refinement``: reward-weighted EM over Theta = {mu_i^q, a_i,1}; each trial's q(t) is read out by
   GMR, executed by a backend and scored by R = sum_n sum_j mu^r_jn r_jn. One run is a pure function of
   (prepared, task, config, seed); its state can be checkpointed and resumed to the same result.

Scales: the GMMs live on normalized coordinates — time as t / duration in [0, 1] and internal variables
in units of the rest length L0 (the paper's "robot links of unit length") — so one exploration scale fits
every dimension. Files are read and written elsewhere (the experiment layer).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.learning.gmm import GMM, select_n_components
from stiffflop_mj.learning.policy import GMMPolicy
from stiffflop_mj.learning.rwem import FLOOR_RULES, RewardWeightedEM
from stiffflop_mj.transfer.backends import Backend
from stiffflop_mj.transfer.coordinates import POLICY_SPACES, PolicyCoordinates
from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.objectives import (
    Evaluation,
    candidate_names,
    candidate_rewards,
    evaluate_motion,
)
from stiffflop_mj.transfer.retarget import demo_path, retarget
from stiffflop_mj.transfer.start import KEEP_OUT_FITS, fit_policy, initial_policy
from stiffflop_mj.transfer.task import Task

Array = NDArray[np.float64]

__all__ = [
    "DEMO_TOOL_RADIUS_M",
    "CREDITS",
    "FINALS",
    "FINISH_CORRECTIONS",
    "FLOOR_RULES",
    "FLOOR_SHAPES",
    "Finisher",
    "KEEP_OUT_FITS",
    "POLICY_SPACES",
    "Planner",
    "PolicyCoordinates",
    "Prepared",
    "RefinementConfig",
    "RunResult",
    "RunState",
    "demo_path",
    "evaluate_policy",
    "fit_policy",
    "initial_policy",
    "learn_mask",
    "motion_floor",
    "new_run_state",
    "phase_credits",
    "point_jacobian",
    "policy_trajectory",
    "prepare",
    "retarget",
    "run_refinement",
]


CREDITS = ("phase", "episode")
FINALS = ("mean", "best")
FINISH_CORRECTIONS = 8  # the default method's corrections of the final mid-point motion (RefinementConfig.finish)
FLOOR_SHAPES = ("policy", "isotropic", "motion")
DEMO_TOOL_RADIUS_M = 0.0  # the demonstrator's tool tip touches the sphere as a point (it grazes it from outside)


@dataclass(frozen=True)
class RefinementConfig:
    """Settings of the learning pipeline (dimensionless exploration in normalized Theta units).

    iterations: refinement trials after the initial policy; n_best: M of Eq. 3 (None: 3 with "phase"
    credit, where each component is ranked on its own share of the return, and PbDlib's 5 with
    "episode"); n_initial: trials drawn
    from the initial distribution before the first update (PbDlib's protocol); init_std: initial
    exploration std; min_std: Sigma_0 = min_std^2 I of Eq. 3; exploration: "policy" shapes both per
    coordinate of Theta by the initial policy's own variance there (``theta_variances`` normalized to mean
    1: means and first axes get noise in proportion to their spread in the demonstration), "isotropic"
    uses I, for the initial covariance and
    (by default) for Sigma_0; floor_shape: the shape of Sigma_0 alone, "motion", "isotropic" or
    "policy" (None: "motion" with the phase credit when the tip is the controlled point, else as
    ``exploration``, so that ``credit="episode"`` is the paper's Eq. 3 bit for bit). "motion"
    (``motion_floor``) is isotropic in the controlled point's motion on the analytic model, per credit
    group: the parameters move the tip along four strong directions (0.75-1.71 m per unit, mostly bending
    the base segment) and two weak ones (0.05-0.31; ``experiments/floor_metric.py``), and an isotropic
    floor in Theta makes the search crawl along the weak ones (docs/method_notes.md); floor_ridge: the
    ridge of that metric, relative to its mean eigenvalue (directions weaker than this are not equalized);
    cov_around: "new" (paper) or "old";
    mask_components / policy_components: BIC candidates for K^r and K^q; n_per_link: body sampling;
    point_s: the controlled backbone point (None = tip; K/2 = mid-point); snapshots: how many
    intermediate trials are stored for the figures; explore_time: also search the time coordinates of
    mu_i and a_i,1. Off by default: with the time coordinates fixed, every component keeps its phase, the
    GMR weights h_i(t) stay fixed and q(t) is linear in Theta — smooth motions a pneumatic arm can track,
    and a better-conditioned search (trials that move components across each other in time make q(t)
    jump). credit: how the return credits the search parameters. "phase" (default) splits each trial's
    return over the policy's components by when they act, R_i = sum_n h_i(t_n) sum_j mu^r_jn r_jn (the
    R_i sum to R), and re-estimates each component's {mu_i, a_i,1} by Eq. 3 from the M best trials by
    R_i (PoWER's per-step credit, at the granularity of the GMM's phases); "episode" is Eq. 3 on the
    whole of Theta with R, as written in the paper (``experiments/convergence.py`` compares them).
    floor: the exploration floor Sigma_0. "success" widens each credit group's Sigma_0 by the one-fifth
    success rule while its trials keep entering its M best (``RewardWeightedEM(floor_rule="success")``),
    so via-points moved far from the demonstration are reached in the same budget; "fixed" is Eq. 3's
    constant Sigma_0. None resolves to "success" with the phase credit and to "fixed" with the episode
    credit, where one 54-D group's floor widens too much, so ``credit="episode"`` alone is the paper's
    update exactly as written.
    policy_space: the policy's output coordinates (``PolicyCoordinates``). "q" (default): the paper's
    internal variables Q_i / L0. "pressure": the chambers' spring pressures, scaled to the same step
    size, where the chambers' range is a box per sample (tip and generalize; not the mid-point policy).
    floor_scale_min: the smallest scale of Sigma_0's std under the success floor, in (0, 1]. 1 (default):
    Sigma_0 is the minimum exploration, as in Eq. 3. Below 1 a stalled phase's floor shrinks below Sigma_0:
    a finer finish where the search is near a via-point, less exploration where it is stuck against the
    sphere (docs/method_notes.md).
    final: the policy a run returns. "mean": the search mean after the last trial, as Eq. 3 leaves it.
    "best": of that mean and every trial executed, the one with the highest return (the mean of the M
    best can score below them, e.g. a body grazing the sphere between trials that pass beside it;
    docs/method_notes.md). The search itself is the same. None resolves to "best" where the tip is
    controlled with the phase credit (as the motion floor) and to "mean" otherwise.
    finish: corrections of the returned policy after the last trial, each executed and scored, one of them
    or the returned policy kept (``Finisher``; the mid-point's, ``midpoint.MidpointFinish``, keeps the one
    passing its farthest via-point nearest). Only a policy
    over the controlled point's path has them (the mid-point experiment's). None resolves to
    ``FINISH_CORRECTIONS`` there with the phase credit and to 0 otherwise (Eq. 3 has none).
    """

    iterations: int = 300
    n_best: int | None = None
    n_initial: int = 10
    init_std: float = 0.05
    min_std: float = 0.01
    exploration: str = "policy"
    floor_shape: str | None = None
    floor_ridge: float = 0.1
    cov_around: str = "new"
    mask_components: tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8)
    policy_components: tuple[int, ...] = (1, 2, 3, 4, 5)
    n_per_link: int = 10
    point_s: float | None = None
    snapshots: int = 8
    explore_time: bool = False
    credit: str = "phase"
    floor: str | None = None
    policy_space: str = "q"
    floor_scale_min: float = 1.0
    final: str | None = None
    finish: int | None = None

    def __post_init__(self) -> None:
        if self.n_best is None:
            object.__setattr__(self, "n_best", 3 if self.credit == "phase" else 5)
        if self.floor is None:
            object.__setattr__(self, "floor", "success" if self.credit == "phase" else "fixed")
        for name in ("iterations", "n_best", "n_initial", "n_per_link", "snapshots"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < (0 if name in ("iterations", "snapshots") else 1):
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        for name in ("init_std", "min_std"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be positive, got {v!r}")
        if self.exploration not in ("policy", "isotropic"):
            raise ValueError(f"exploration: 'policy' or 'isotropic', got {self.exploration!r}")
        tip_phase = self.point_s is None and self.credit == "phase"
        if self.floor_shape is None:
            object.__setattr__(self, "floor_shape", "motion" if tip_phase else self.exploration)
        if self.final is None:
            object.__setattr__(self, "final", "best" if tip_phase else "mean")
        if self.finish is None:
            midpoint_phase = self.point_s is not None and self.credit == "phase"
            object.__setattr__(self, "finish", FINISH_CORRECTIONS if midpoint_phase else 0)
        if isinstance(self.finish, bool) or not isinstance(self.finish, int | np.integer) or self.finish < 0:
            raise ValueError(f"finish: a number of corrections >= 0, got {self.finish!r}")
        if self.finish and self.point_s is None:
            raise ValueError(f"finish: only a policy over a backbone point's path (the mid-point experiment's) is "
                             f"finished, the tip's is over the arm's shapes; got {self.finish}")  # fmt: skip
        if self.floor_shape not in FLOOR_SHAPES:
            raise ValueError(f"floor_shape: one of {', '.join(map(repr, FLOOR_SHAPES))} or None, "
                             f"got {self.floor_shape!r}")  # fmt: skip
        ridge = self.floor_ridge
        if isinstance(ridge, bool) or not (isinstance(ridge, float | int) and np.isfinite(ridge) and ridge > 0):
            raise ValueError(f"floor_ridge: must be a positive number, got {self.floor_ridge!r}")
        if self.cov_around not in ("new", "old"):
            raise ValueError(f"cov_around: 'new' or 'old', got {self.cov_around!r}")
        if self.credit not in CREDITS:
            raise ValueError(f"credit: one of {', '.join(map(repr, CREDITS))}, got {self.credit!r}")
        if self.floor not in FLOOR_RULES:
            raise ValueError(f"floor: one of {', '.join(map(repr, FLOOR_RULES))}, got {self.floor!r}")
        smin = self.floor_scale_min
        if isinstance(smin, bool) or not (isinstance(smin, float | int) and np.isfinite(smin) and 0 < smin <= 1):
            raise ValueError(f"floor_scale_min: must be a number in (0, 1], got {self.floor_scale_min!r}")
        if smin != 1 and self.floor != "success":
            raise ValueError(f"floor_scale_min {smin!r}: only the success floor scales (floor is {self.floor!r})")
        if self.policy_space not in POLICY_SPACES:
            raise ValueError(f"policy_space: one of {', '.join(map(repr, POLICY_SPACES))}, "
                             f"got {self.policy_space!r}")  # fmt: skip
        if not self.mask_components or not self.policy_components:
            raise ValueError("mask_components / policy_components: give at least one candidate")
        if self.final not in FINALS:
            raise ValueError(f"final: one of {', '.join(map(repr, FINALS))}, got {self.final!r}")

    def to_dict(self) -> dict[str, Any]:
        """The settings as JSON values; ``final`` only when it is "best" and ``finish`` only when it is not 0 (a
        run without them keeps the configuration hash it had before the settings existed)."""
        d = asdict(self)
        d["mask_components"] = list(self.mask_components)
        d["policy_components"] = list(self.policy_components)
        if d["final"] == "mean":
            del d["final"]
        if d["finish"] == 0:
            del d["finish"]
        return d


@dataclass(frozen=True, eq=False)
class Prepared:
    """Everything learned from the demonstration; identical for every run.

    times_s (T,); demo_path_m (T, 3) the rescaled demonstration; demo_rewards (T, J) its candidates;
    mask_gmm on [t/duration, r]; mask (T, J) = GMR mean of r given t (clipped at 0); q_retarget (T, 3K)
    the IK of the demonstration; policy0 the initial GMM policy on [t/duration, q/L0]; paper_start the
    preparation whose policy0 is the paper's start (the demonstration's own policy), where this one's
    policy0 was adapted to the task (``transfer.adapt``), else None; start_candidates the starts the
    adapted mid-point start was chosen among, by the via-points each was moved onto ("via1+via2", ...,
    "none"), with their evaluations (``midpoint.displaced_start``; empty elsewhere).
    """

    arm: ContinuumArm
    task: Task
    names: list[str]
    times_s: Array
    demo_path_m: Array
    demo_rewards: Array
    mask_gmm: GMM
    mask: Array
    q_retarget: Array
    retarget_error_m: Array
    policy0: GMMPolicy
    coordinates: PolicyCoordinates | None = None
    paper_start: Prepared | None = field(default=None, repr=False)
    floors: dict[tuple[Any, ...], Array] = field(default_factory=dict, repr=False)  # motion_floor's cache
    start_candidates: dict[str, Evaluation] = field(default_factory=dict, repr=False)

    @property
    def t_norm(self) -> Array:
        return self.times_s / self.task.duration_s

    @property
    def coords(self) -> PolicyCoordinates:
        """The policy's output coordinates (None: the paper's q / L0)."""
        return self.coordinates or PolicyCoordinates("q", self.arm.rest_length_m)


def _point_path(arm: ContinuumArm, body: Array, point_s: float | None, n_per_link: int) -> Array:
    """The controlled point's path from the sampled body (T, P, 3): tip, or the sample at s."""
    if point_s is None:
        return body[:, -1, :]
    idx = int(round(point_s * n_per_link))
    if abs(idx - point_s * n_per_link) > 1e-9:
        raise ValueError(f"point_s: {point_s} is not on the body sampling grid (1/{n_per_link} per link)")
    return body[:, idx, :]


def learn_mask(
    task: Task, path_m: Array, config: RefinementConfig, rng: np.random.Generator
) -> tuple[Array, GMM, Array]:
    """Candidate rewards of a demonstrated path (T, 3) (the path is also the body: the demonstrator's tool
    tip, a point at the soft arm's scale, ``DEMO_TOOL_RADIUS_M``), the GMM Omega^r on [t / duration, r]
    with K^r by BIC, and the mask: the GMR mean of r given t,
    clipped at 0 so that returns stay non-negative. Returns (rewards (T, J), gmm, mask (T, J))."""
    rewards = candidate_rewards(task, path_m, path_m[:, None, :], body_radius_m=DEMO_TOOL_RADIUS_M)
    t_norm = task.times_s / task.duration_s
    candidates = [k for k in config.mask_components if k <= len(t_norm)]
    gmm = select_n_components(np.column_stack([t_norm, rewards]), candidates, rng=rng)
    mask, _ = gmm.condition([0], t_norm[:, None], cov=None)
    return rewards, gmm, np.clip(mask, 0.0, None)


def prepare(
    arm: ContinuumArm,
    task: Task,
    demo: Demonstration,
    config: RefinementConfig,
    *,
    seed: int = 0,
    backend: Backend | None = None,
) -> Prepared:
    """Learn the mask and the initial policy from one demonstration (deterministic given seed).

    With a ``backend`` that cannot hold every shape within the kinematic limits (``backend.limits``: the
    physics arm's chambers under the motion's loads), the retargeted q(t) is re-solved for the tip path
    within them (``ik.solve_within_limits``, smoothed over ``backend.smoothing_s``): the initial policy
    then asks the arm for shapes it can hold, and its measured tip follows the demonstration wherever
    the arm can hold the shapes that reach it (not, e.g., near the rest shape under gravity)."""
    times = task.times_s
    path = demo_path(arm, task, demo)
    rng = np.random.default_rng(seed)
    # 1. candidate objectives on the demonstration and the context-reward model
    rewards, mask_gmm, mask = learn_mask(task, path, config, rng)
    # 2. retarget and the initial policy
    q, err, coords, policy0 = initial_policy(arm, task, path, config, rng, backend=backend)
    prepared = Prepared(
        arm=arm,
        task=task,
        names=candidate_names(task),
        times_s=times,
        demo_path_m=path,
        demo_rewards=rewards,
        mask_gmm=mask_gmm,
        mask=mask,
        q_retarget=q,
        retarget_error_m=err,
        policy0=policy0,
        coordinates=coords,
    )
    if config.floor_shape == "motion":
        motion_floor(prepared, config)  # computed once here, carried to every run (and worker) with prepared
    return prepared


def policy_trajectory(prepared: Prepared, policy: GMMPolicy) -> Array:
    """q(t) (T, 3K) [m] read out of a policy by GMR at the task's sample times (the policy's outputs
    mapped by ``prepared.coords``)."""
    return prepared.coords.to_q(policy.predict(prepared.t_norm))


class Planner(Protocol):
    """Maps the policy's motion (T, D) [m] to the q(t) (T, 3K) [m] a backend executes (the mid-point
    planner: ``midpoint.MidpointPlanner``)."""

    def plan(self, motion_m: ArrayLike) -> Array: ...


class Finisher(Protocol):
    """Corrects a run's returned policy (``RefinementConfig.finish`` corrections, each executed): returns the
    kept policy of it and its corrections with its evaluation, motion (T, D), body (T, P, 3) as the backend
    executed it last, and per policy from the given one on its return and the largest closest distance [m]
    of the controlled point to a via-point (1 + corrections, 2)."""

    def finish(self, prepared: Prepared, policy: GMMPolicy, evaluation: Evaluation, motion: Array, body: Array,
               config: RefinementConfig) -> tuple[GMMPolicy, Evaluation, Array, Array, Array]: ...


def evaluate_policy(
    prepared: Prepared,
    task: Task,
    policy: GMMPolicy,
    backend: Backend,
    config: RefinementConfig,
    *,
    planner: Planner | None = None,
) -> tuple[Evaluation, Array, Array]:
    """Execute a policy and score it: (evaluation, the policy's motion (T, D), body (T, P, 3)).

    The motion is q(t) (T, 3K) [m], executed as it is; with a ``planner`` it is the controlled point's path,
    mapped to q(t) by the planner first."""
    motion = policy_trajectory(prepared, policy)
    body = backend.execute(motion if planner is None else planner.plan(motion))
    path = _point_path(prepared.arm, body, config.point_s, config.n_per_link)
    return evaluate_motion(task, prepared.mask, path, body, body_radius_m=prepared.arm.radius_m), motion, body


@dataclass
class RunState:
    """Resumable state of one refinement run (arrays only; JSON/npz friendly)."""

    optimizer: dict[str, Any]
    returns: list[float] = field(default_factory=list)
    snapshot_iters: list[int] = field(default_factory=list)
    snapshot_rewards: list[Array] = field(default_factory=list)

    @property
    def iteration(self) -> int:
        """Trials done so far, the initial policy included."""
        return len(self.returns)


@dataclass(frozen=True, eq=False)
class RunResult:
    """Outcome of one run: per-trial returns (iterations + 1,) (trial 0 = the initial policy), the final
    policy (``RefinementConfig.final``: the search mean, or the best trial where it scored higher) with its
    evaluation, q (T, 3K) and body (T, P, 3), and the snapshots; ``finish_returns`` and ``finish_misses_m``
    (1 + corrections,) the returns and the largest via-point distances [m] of that policy before the finish
    and of its corrections (empty without a finish)."""

    seed: int
    returns: Array
    final_theta: Array
    final: Evaluation
    final_q: Array
    final_body: Array
    final_policy: GMMPolicy
    snapshot_iters: Array
    snapshot_rewards: Array
    finish_returns: Array = field(default_factory=lambda: np.zeros(0))
    finish_misses_m: Array = field(default_factory=lambda: np.zeros(0))


def _snapshot_schedule(config: RefinementConfig) -> set[int]:
    if config.snapshots == 0 or config.iterations == 0:
        return set()
    return {int(round(x)) for x in np.linspace(1, config.iterations, config.snapshots)}


def _credit_groups(prepared: Prepared, config: RefinementConfig) -> Array | None:
    """The RWEM credit group of each search parameter (P,) (None: one group, the episode credit)."""
    return prepared.policy0.component_of_theta() if config.credit == "phase" else None


def point_jacobian(prepared: Prepared, config: RefinementConfig, *, step: float = 1e-4) -> Array:
    """d(controlled point's path) / d theta at the initial policy (3T, P) [m per unit of theta]: the path
    (T, 3) flattened, on the analytic model within the kinematic limits, by central differences."""
    policy, arm = prepared.policy0, prepared.arm
    theta0 = policy.to_theta()

    def point(theta: Array) -> Array:
        q = arm.clip_to_limits(policy_trajectory(prepared, policy.with_theta(theta)))  # as every backend does
        body = arm.backbone(q, config.n_per_link)
        return _point_path(arm, body, config.point_s, config.n_per_link).reshape(-1)

    eye = np.eye(theta0.size)
    return np.stack([(point(theta0 + step * e) - point(theta0 - step * e)) / (2 * step) for e in eye], axis=1)


def motion_floor(prepared: Prepared, config: RefinementConfig, *, step: float = 1e-4) -> Array:
    """Sigma_0's "motion" shape (P, P): per credit group, isotropic in the controlled point's motion.

    J_g (3T, P_g): the group's columns of ``point_jacobian``, the derivative of the controlled point's path
    on the analytic model (the controller's model, within the kinematic limits; no backend) at the
    initial policy. Its Gauss-Newton metric M_g = J_g^T J_g, normalized to a
    mean eigenvalue of 1, gives the block (M_g + floor_ridge I)^-1. A step drawn from it moves the point
    about equally in every direction the point can move, down to directions floor_ridge times weaker
    than average; directions that hardly move the point (other shapes of the body) keep about the
    isotropic floor. The matrix is block-diagonal over the groups and normalized to a mean variance of 1,
    like the other shapes. ``prepare`` computes it once; it is cached on ``prepared``.
    """
    key = (config.point_s, config.n_per_link, config.credit, float(config.floor_ridge), step)
    if key in prepared.floors:
        return prepared.floors[key].copy()
    theta0 = prepared.policy0.to_theta()
    if prepared.policy0.n_outputs != prepared.arm.dof:
        raise ValueError(f"floor_shape 'motion': the policy must output the arm's {prepared.arm.dof} shape "
                         f"coordinates, this one outputs {prepared.policy0.n_outputs}")  # fmt: skip
    J = point_jacobian(prepared, config, step=step)
    groups = _credit_groups(prepared, config)
    labels = np.zeros(theta0.size, dtype=int) if groups is None else groups
    shape = np.zeros((theta0.size, theta0.size))
    for g in np.unique(labels):
        ix = np.flatnonzero(labels == g)
        metric = J[:, ix].T @ J[:, ix]
        mean_eig = np.trace(metric) / ix.size
        if not mean_eig > 0:  # the group does not move the point at all: isotropic
            shape[np.ix_(ix, ix)] = np.eye(ix.size)
            continue
        shape[np.ix_(ix, ix)] = np.linalg.inv(metric / mean_eig + config.floor_ridge * np.eye(ix.size))
    shape = 0.5 * (shape + shape.T)
    prepared.floors[key] = shape / (np.trace(shape) / theta0.size)
    return prepared.floors[key].copy()


def new_run_state(prepared: Prepared, config: RefinementConfig, seed: int) -> RunState:
    theta0 = prepared.policy0.to_theta()
    v = prepared.policy0.theta_variances()
    shapes = {"policy": np.diag(v / np.mean(v)), "isotropic": np.eye(theta0.size)}
    floor = motion_floor(prepared, config) if config.floor_shape == "motion" else shapes[str(config.floor_shape)]
    opt = RewardWeightedEM(
        theta0,
        config.init_std**2 * shapes[config.exploration],
        n_best=int(config.n_best),  # type: ignore[arg-type]
        min_cov=config.min_std**2 * floor,
        n_initial=config.n_initial,
        cov_around=config.cov_around,  # type: ignore[arg-type]
        groups=_credit_groups(prepared, config),
        floor_rule=config.floor,  # type: ignore[arg-type]
        floor_scale_min=config.floor_scale_min,
        rng=np.random.default_rng(seed),
    )
    return RunState(optimizer=opt.state_dict())


def phase_credits(prepared: Prepared, policy: GMMPolicy, ev: Evaluation) -> Array:
    """A trial's return split over the policy's components by when they act (K,):
    R_i = sum_n h_i(t_n) sum_j mu^r_jn r_jn, with h_i(t) the GMR activations (they sum to 1, so the R_i sum
    to the return)."""
    per_step = np.sum(prepared.mask * ev.rewards, axis=1)
    return np.asarray(policy.responsibilities(prepared.t_norm).T @ per_step)


def run_refinement(
    prepared: Prepared,
    task: Task,
    config: RefinementConfig,
    seed: int,
    backend: Backend,
    *,
    state: RunState | None = None,
    on_iteration: Callable[[RunState], None] | None = None,
    planner: Planner | None = None,
    finisher: Finisher | None = None,
) -> RunResult:
    """One refinement run (paper Eq. 3): trial 0 is the initial policy, then ``config.iterations`` trials
    sampled by reward-weighted EM. ``state`` resumes a checkpoint; ``on_iteration(state)`` is called
    after every trial (the experiment layer checkpoints and reports progress there); ``planner`` maps the
    policy's motion to q(t) (``evaluate_policy``); ``finisher`` corrects the returned policy (``config.finish``)."""
    if config.finish and finisher is None:
        raise ValueError(f"finish: {config.finish} corrections need a finisher (the mid-point's: "
                         "midpoint.MidpointFinish); give one, or set finish=0")  # fmt: skip
    state = new_run_state(prepared, config, seed) if state is None else state
    opt = RewardWeightedEM.from_state_dict(state.optimizer)
    schedule = _snapshot_schedule(config)
    base = prepared.policy0
    while state.iteration <= config.iterations:
        it = state.iteration
        theta = base.to_theta() if it == 0 else opt.ask()
        policy = base.with_theta(theta)
        ev, _, _ = evaluate_policy(prepared, task, policy, backend, config, planner=planner)
        opt.tell(theta, ev.ret, phase_credits(prepared, policy, ev) if opt.n_groups > 1 else None)
        state.returns.append(ev.ret)
        if it in schedule:
            state.snapshot_iters.append(it)
            state.snapshot_rewards.append(ev.rewards)
        state.optimizer = opt.state_dict()
        if on_iteration is not None:
            on_iteration(state)
    final_theta = opt.mean
    final_policy = base.with_theta(final_theta)
    final, q, body = evaluate_policy(prepared, task, final_policy, backend, config, planner=planner)
    returns = opt.returns
    if config.final == "best" and returns.max() > final.ret:  # a trial executed again: the same return
        final_theta = opt.thetas[int(np.argmax(returns))]
        final_policy = base.with_theta(final_theta)
        final, q, body = evaluate_policy(prepared, task, final_policy, backend, config, planner=planner)
    scores = np.zeros((0, 2))
    if config.finish:  # a finisher is given (checked above)
        assert finisher is not None
        final_policy, final, q, body, scores = finisher.finish(prepared, final_policy, final, q, body, config)
        final_theta = final_policy.to_theta()
    snaps = np.stack(state.snapshot_rewards) if state.snapshot_rewards else np.zeros((0,) + prepared.mask.shape)
    return RunResult(seed=seed, returns=np.asarray(state.returns), final_theta=final_theta, final=final, final_q=q,
                     final_body=body, final_policy=final_policy,
                     snapshot_iters=np.asarray(state.snapshot_iters, dtype=int), snapshot_rewards=snaps,
                     finish_returns=scores[:, 0], finish_misses_m=scores[:, 1])

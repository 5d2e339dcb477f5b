"""Typed results of one run, as they travel from a worker to the summaries and the files."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.transfer.objectives import Evaluation
from stiffflop_mj.transfer.refinement import RunResult

Array = NDArray[np.float64]

__all__ = ["RunOutcome", "RunRecord", "RunSet", "SceneMeasures", "success_interval"]


@dataclass(frozen=True, eq=False)
class SceneMeasures:
    """The scene's measurements of the final policy's motion: the largest arm-organ contact force per organ
    (``organs`` sorted, ``contact_n`` [N]) and the base's largest distance from the trocar axis [m]."""

    organs: tuple[str, ...]
    contact_n: Array
    trocar_error_m: float


@dataclass(frozen=True, eq=False)
class RunRecord:
    """One finished run: per-trial returns (iterations + 1,) (trial 0 = the initial policy), the final
    policy (its theta, as ``RefinementConfig.final`` chose it, and its GMM) with its evaluation, motion
    (T, D) and body (T, P, 3) [m], the intermediate trials' rewards (snapshots), the scene's measures (None
    without a scene), the [simulation, total] seconds the run took and, for a finished run, the returns and
    farthest via-point distances [m] of its policy before the finish and of the finish's corrections."""

    run: int
    seed: int
    returns: Array
    final_theta: Array
    final: Evaluation
    final_q: Array
    final_body: Array
    policy_priors: Array
    policy_means: Array
    policy_covariances: Array
    snapshot_iters: Array
    snapshot_rewards: Array
    time_s: Array
    scene: SceneMeasures | None = None
    finish_returns: Array = field(default_factory=lambda: np.zeros(0))
    finish_misses_m: Array = field(default_factory=lambda: np.zeros(0))

    @classmethod
    def from_result(cls, run: int, res: RunResult, time_s: Array, scene: SceneMeasures | None) -> RunRecord:
        return cls(run=run, seed=res.seed, returns=res.returns, final_theta=res.final_theta, final=res.final,
                   final_q=res.final_q, final_body=res.final_body, policy_priors=res.final_policy.priors,
                   policy_means=res.final_policy.means, policy_covariances=res.final_policy.covariances,
                   snapshot_iters=res.snapshot_iters, snapshot_rewards=res.snapshot_rewards,
                   time_s=np.asarray(time_s, dtype=float), scene=scene,
                   finish_returns=res.finish_returns, finish_misses_m=res.finish_misses_m)  # fmt: skip

    @property
    def final_return(self) -> float:
        return float(self.final.ret)

    def to_arrays(self) -> dict[str, Any]:
        """Flat arrays for result.npz (``from_arrays`` reads them back)."""
        ev = self.final
        out: dict[str, Any] = {
            "seed": np.array(self.seed),
            "final_point_path": ev.point_path,
            "final_rewards": ev.rewards,
            "final_return": np.array(ev.ret),
            "final_via_m": ev.via_point_distance_m,
            "final_irrelevant_m": ev.irrelevant_distance_m,
            "final_violation_steps": np.array(ev.violation_steps),
        }
        for f in fields(self):
            if f.name not in ("run", "seed", "final", "scene"):
                out[f.name] = getattr(self, f.name)
        if self.scene is not None:
            out.update(final_contact_organs=np.array(self.scene.organs), final_contact_n=self.scene.contact_n,
                       final_trocar_error_m=np.array(self.scene.trocar_error_m))  # fmt: skip
        return out

    @classmethod
    def from_arrays(cls, run: int, data: dict[str, Any]) -> RunRecord:
        """The record written by ``to_arrays`` (KeyError for a missing array)."""
        final = Evaluation(point_path=data["final_point_path"], rewards=data["final_rewards"],
                           ret=float(data["final_return"]), via_point_distance_m=data["final_via_m"],
                           irrelevant_distance_m=data["final_irrelevant_m"],
                           violation_steps=int(data["final_violation_steps"]))  # fmt: skip
        scene = None
        if "final_contact_organs" in data:
            scene = SceneMeasures(tuple(str(k) for k in data["final_contact_organs"]), data["final_contact_n"],
                                  float(data["final_trocar_error_m"]))  # fmt: skip
        optional = ("finish_returns", "finish_misses_m")  # results written before the finish (or its misses)
        names = [f.name for f in fields(cls) if f.name not in ("run", "seed", "final", "scene", *optional)]
        finish = {k: np.asarray(data[k]) if k in data else np.zeros(0) for k in optional}
        return cls(run=run, seed=int(data["seed"]), final=final, scene=scene, **finish,
                   **{k: data[k] for k in names})


@dataclass(frozen=True)
class RunOutcome:
    """What a worker hands back for the job at position ``key``: a record, or the error that ended it."""

    key: int
    record: RunRecord | None = None
    error: str | None = None

    @property
    def failed(self) -> bool:
        return self.record is None


@dataclass(frozen=True)
class RunSet:
    """The runs of one (sub-)experiment: records and failures by run index (a diverged run has no final
    policy), and their summed [simulation, total] seconds."""

    records: dict[int, RunRecord] = field(default_factory=dict)
    failures: dict[int, str] = field(default_factory=dict)

    @property
    def timing_s(self) -> Array:
        return sum((r.time_s for r in self.records.values()), np.zeros(2))

    @property
    def n_runs(self) -> int:
        return len(self.records) + len(self.failures)

    @classmethod
    def from_outcomes(cls, outcomes: list[RunOutcome], runs: dict[int, int]) -> RunSet:
        """Group outcomes by run index; ``runs`` maps an outcome's key to its run index."""
        records = {runs[o.key]: o.record for o in outcomes if o.record is not None}
        failures = {runs[o.key]: str(o.error) for o in outcomes if o.record is None}
        return cls(dict(sorted(records.items())), dict(sorted(failures.items())))


def success_interval(successes: int, runs: int, confidence: float = 0.95) -> list[float] | None:
    """Wilson score interval [low, high] of a success rate of ``successes`` out of ``runs`` (None without
    runs): with 30 runs a rate of 0.9 is known to about +-0.1, which is what a change must beat."""
    if runs == 0:
        return None
    from scipy.stats import binomtest

    ci = binomtest(successes, runs).proportion_ci(confidence_level=confidence, method="wilson")
    return [float(ci.low), float(ci.high)]

"""The figures of an experiment (``summary.json``) and the one-line summary the CLI prints."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stiffflop_mj.experiments.results import RunSet, success_interval
from stiffflop_mj.experiments.settings import ExperimentSettings
from stiffflop_mj.transfer.objectives import Evaluation
from stiffflop_mj.transfer.refinement import Prepared
from stiffflop_mj.transfer.task import Task

__all__ = ["one_line_summary", "success_interval", "summarize", "variants_summary"]


def _mean(a: np.ndarray, axis: int | None = 0) -> Any:
    return np.mean(a, axis=axis).tolist() if len(a) else None


def _final(runs: RunSet, task: Task, arm_length_m: float, demo_return: float) -> dict[str, Any]:
    """The final policies' figures; a diverged run has no final policy and counts as not successful."""
    ok = list(runs.records.values())
    ret = np.array([r.final_return for r in ok])
    via = np.array([r.final.via_point_distance_m for r in ok]).reshape(len(ok), len(task.via_points_m))
    irr = np.array([r.final.irrelevant_distance_m for r in ok]).reshape(len(ok), len(task.irrelevant_m))
    viol = np.array([r.final.violation_steps for r in ok])
    n_success = sum(r.final.succeeded(arm_length_m) for r in ok)
    n_runs = runs.n_runs
    return {
        "return_mean": _mean(ret, None),
        "return_std": float(np.std(ret)) if ok else None,
        "via_point_distance_m_mean": _mean(via),
        "via_point_distance_m_max": via.max(axis=0).tolist() if ok else None,
        "irrelevant_distance_m_mean": _mean(irr),
        "violation_steps_mean": _mean(viol, None),
        "success_rate": n_success / n_runs if n_runs else 0.0,
        "success_runs": n_success,
        "success_rate_ci95": success_interval(n_success, n_runs),
        "return_ratio_to_demo_min": float(ret.min() / demo_return) if ok and demo_return > 0 else None,
        "runs_better_than_demo": int(np.sum(ret > demo_return)),
    }


def _evaluation(ev: Evaluation) -> dict[str, Any]:
    return {
        "return": ev.ret,
        "via_point_distance_m": ev.via_point_distance_m.tolist(),
        "irrelevant_distance_m": ev.irrelevant_distance_m.tolist(),
        "violation_steps": ev.violation_steps,
    }


def summarize(settings: ExperimentSettings, task: Task, prepared: Prepared, initial: Evaluation, runs: RunSet,
              wall_s: float, *, reference: Evaluation | None = None) -> dict[str, Any]:  # fmt: skip
    """The summary of one (sub-)experiment: settings, the mask and policy learned, the initial policy's
    ("demo") and the final policies' figures, failures and time; where the initial policy was adapted to
    the task, the paper's start's figures (``reference``, "paper_start") and how many runs end above it;
    where the start was chosen among candidates (the mid-point's, ``midpoint.displaced_start``), theirs
    ("start_candidates", each as the task checks executed it)."""
    arm = prepared.arm
    nv, ni = len(task.via_points_m), len(task.irrelevant_m)
    mask_irr = prepared.mask[:, nv : nv + ni]
    sim_s, total_s = (float(x) for x in runs.timing_s)
    return {
        "experiment": settings.experiment,
        "backend": settings.backend,
        "runs": settings.runs,
        "iterations": settings.iterations,
        "seed": settings.seed,
        "wall_time_s": wall_s,
        "arm_length_m": arm.length_m,
        "task": task.to_dict(),
        "candidates": prepared.names,
        "mask": {
            "n_components": prepared.mask_gmm.n_components,
            "max": prepared.mask.max(axis=0).tolist(),
            "irrelevant_max": float(mask_irr.max()) if mask_irr.size else None,
        },
        "policy": {"n_components": prepared.policy0.n_components, "n_params": prepared.policy0.n_params},
        "demo": {**_evaluation(initial), "retarget_error_m_max": float(prepared.retarget_error_m.max())},
        **_paper_start(runs, initial, reference),
        **({"start_candidates": {k: _evaluation(v) for k, v in prepared.start_candidates.items()}}
           if prepared.start_candidates else {}),
        "final": _final(runs, task, arm.length_m, initial.ret),
        "failed_runs": {str(k): v for k, v in runs.failures.items()},
        "time": {
            "simulation_s": sim_s,
            "learning_s": max(total_s - sim_s, 0.0),
            "simulation_share": sim_s / total_s if total_s > 0 else None,
        },
    }


def _paper_start(runs: RunSet, initial: Evaluation, reference: Evaluation | None) -> dict[str, Any]:
    """{"paper_start": its figures and the runs whose final return is above its return}, or {} where the
    initial policy is the paper's start."""
    if reference is None or reference is initial:
        return {}
    ret = np.array([r.final_return for r in runs.records.values()])
    return {"paper_start": {**_evaluation(reference), "runs_better": int(np.sum(ret > reference.ret))}}


def variants_summary(settings: ExperimentSettings, summaries: dict[str, Any], wall_s: float) -> dict[str, Any]:
    """The summary of an experiment of several variants (one task each)."""
    return {
        "experiment": settings.experiment,
        "backend": settings.backend,
        "runs": settings.runs,
        "iterations": settings.iterations,
        "seed": settings.seed,
        "wall_time_s": wall_s,
        "arm_length_m": settings.arm().length_m,
        "variants": summaries,
        "success_rate_min": min(s["final"]["success_rate"] for s in summaries.values()),
    }


def _success_text(summary: dict[str, Any]) -> str:
    """The success rate with its count and interval, "0.83 (25/30, 95% CI 0.66-0.93)"."""
    final = summary["final"]
    ci = final["success_rate_ci95"]
    text = f"{final['success_rate']:.2f} ({final['success_runs']}/{summary['runs']}"
    return text + (")" if ci is None else f", 95% CI {ci[0]:.2f}-{ci[1]:.2f})")


def _wall_text(summary: dict[str, Any]) -> str:
    """"172s", or "7s (resumed: this call's time)" for an experiment continued with --resume."""
    return f"{summary['wall_time_s']:.0f}s" + (" (resumed: this call's time)" if summary.get("resumed") else "")


def _return_text(demo: float, final: float | None) -> str:
    """"return 91.21 -> 105.79 (+16 %)": the initial policy's return, the final mean and the change."""
    if final is None:
        return f"return {demo:.2f} -> nan"
    change = f" ({100 * (final - demo) / demo:+.0f} %)" if demo > 0 else ""
    return f"return {demo:.2f} -> {final:.2f}{change}"


def _point_line(summary: dict[str, Any]) -> str:
    """The mid-point experiment's tip tracking, trocar error and organ contacts, where the summary has them."""
    tip = summary.get("tip_tracking_error_m")
    if not tip or tip["max"] is None:
        return ""
    line = f"; tip tracking mean {tip['mean'] * 1e3:.2f} / max {tip['max'] * 1e3:.2f} mm"
    if summary.get("trocar_error_m_max") is not None:
        line += f", trocar {summary['trocar_error_m_max'] * 1e3:.2f} mm"
    if summary.get("organ_contact_n_max"):
        line += ", organ contact max " + ", ".join(
            f"{k.removeprefix('organ_')} {v:.2f} N" for k, v in summary["organ_contact_n_max"].items())
    crit = summary.get("criteria")
    if crit:
        met = ", ".join(f"{k} {v}" for k, v in crit["met"].items())
        line += f"; §5.2 criteria met by {crit['all']}/{crit['runs']} runs ({met})"
        line += "".join(f" (via-point {j} reachable to {crit['reach_m'][j] * 1e3:.2f} mm, the criterion "
                        f"{crit['limits_m']['via'][j] * 1e3:.2f} mm)" for j in crit.get("beyond_reach", []))
    finish = summary.get("finish")
    if finish and crit:  # both come from the finished runs' records
        line += f"; finish ({finish['corrections']} corrections) changed {finish['runs_changed']}/{crit['runs']} runs"
        if finish.get("farthest_via_m"):
            far = finish["farthest_via_m"]
            line += f": farthest via-point {far['before'] * 1e3:.2f} -> {far['after'] * 1e3:.2f} mm"
        line += f", return {finish['return_change_mean']:+.2f} on average"
    return line


def _paper_text(summary: dict[str, Any]) -> str:
    """", 30/30 above the paper's start (94.77)" where the initial policy was adapted, else ""."""
    paper = summary.get("paper_start")
    if not paper:
        return ""
    return f", {paper['runs_better']}/{summary['runs']} above the paper's start ({paper['return']:.2f})"


def one_line_summary(summary: dict[str, Any]) -> str:
    """"tip (kinematic, 2 x 300): return 82.21 -> 106.33 (+29 %), via distance [...] -> [...] mm, ..."."""
    if "variants" in summary:
        parts = [f"{k}: {_return_text(v['demo']['return'], v['final']['return_mean'])}, success {_success_text(v)}"
                 + _paper_text(v) for k, v in summary["variants"].items()]  # fmt: skip
        head = f"{summary['experiment']} ({summary['backend']}): "
        return head + "; ".join(parts) + f" | {_wall_text(summary)}"
    f, d = summary["final"], summary["demo"]
    via = ", ".join(f"{x * 1e3:.1f}" for x in (f["via_point_distance_m_mean"] or []))
    demo_via = ", ".join(f"{x * 1e3:.1f}" for x in d["via_point_distance_m"])
    viol = f["violation_steps_mean"] if f["violation_steps_mean"] is not None else math.nan  # every run failed
    return (
        f"{summary['experiment']} ({summary['backend']}, {summary['runs']} x {summary['iterations']}): "
        f"{_return_text(d['return'], f['return_mean'])}, via distance [{demo_via}] -> [{via}] mm, "
        f"violations {viol:.2f}, success {_success_text(summary)}, "
        f"{len(summary['failed_runs'])} failed{_paper_text(summary)}, {_wall_text(summary)}" + _point_line(summary)
    )

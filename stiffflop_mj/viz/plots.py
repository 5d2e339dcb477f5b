"""Figures of the skill-transfer experiments, after the paper's Figs. 5-8 (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import numpy as np

from stiffflop_mj.transfer.objectives import Evaluation
from stiffflop_mj.transfer.refinement import Prepared
from stiffflop_mj.transfer.task import Task

__all__ = ["RunFigures", "experiment_figures", "plot_paths", "plot_policy", "plot_returns", "plot_rewards"]


class RunFigures(Protocol):
    """What the figures read of one run (``experiments.results.RunFigures`` has it): returns (trials,),
    the final evaluation, motion (T, D) and body (T, P, 3) [m], the final GMM and the snapshots' rewards."""

    returns: np.ndarray
    final: Evaluation
    final_q: np.ndarray
    final_body: np.ndarray
    policy_means: np.ndarray
    policy_covariances: np.ndarray
    snapshot_rewards: np.ndarray

    @property
    def final_return(self) -> float: ...


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ellipse(
    ax: Any, mean: np.ndarray, cov: np.ndarray, *, color: str, alpha: float, scale: tuple[float, float]
) -> None:
    """1-sigma ellipse of a 2-D Gaussian, axes scaled by ``scale``."""
    from matplotlib.patches import Ellipse

    S = np.diag(scale)
    c = S @ cov @ S
    vals, vecs = np.linalg.eigh(c)
    vals = np.maximum(vals, 1e-300)
    angle = np.degrees(np.arctan2(vecs[1, -1], vecs[0, -1]))
    ax.add_patch(
        Ellipse(
            xy=S @ mean,
            width=2 * np.sqrt(vals[-1]),
            height=2 * np.sqrt(vals[0]),
            angle=angle,
            facecolor=color,
            edgecolor=color,
            alpha=alpha,
            lw=0.8,
        )
    )


def plot_returns(returns: np.ndarray, demo_return: float, path: Path, *, title: str) -> None:
    """Fig. 7: return mean +- std over runs against the trial index. returns (runs, trials)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.6))
    it = np.arange(returns.shape[1])
    m, s = returns.mean(axis=0), returns.std(axis=0)
    ax.fill_between(it, m - s, m + s, color="0.8", label="std over runs")
    ax.plot(it, m, color="k", lw=1.2, label="mean return of the trials")
    best = np.maximum.accumulate(returns, axis=1).mean(axis=0)
    ax.plot(it, best, color="tab:green", lw=1.0, ls="--", label="best so far (mean)")
    ax.axhline(demo_return, color="tab:blue", lw=1.0, ls=":", label="initial policy (retargeted demo)")
    ax.set_xlabel("refinement trial")
    ax.set_ylabel("return R (Eq. 3)")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_rewards(
    prepared: Prepared,
    initial: Evaluation,
    snapshots: np.ndarray,
    final_rewards: np.ndarray,
    path: Path,
) -> None:
    """Fig. 6a-b: each candidate's activation on the demonstration with the GMM Omega^r and the GMR mask,
    and during refinement (initial policy in blue, intermediate trials in gray, final in black)."""
    plt = _plt()
    names, t = prepared.names, prepared.times_s
    J = len(names)
    fig, axes = plt.subplots(J, 2, figsize=(9, 1.7 * J + 0.6), sharex=True, squeeze=False)
    g = prepared.mask_gmm
    dur = prepared.task.duration_s
    for j in range(J):
        ax = axes[j, 0]
        for k in range(g.n_components):
            idx = [0, j + 1]
            _ellipse(ax, g.means[k, idx], g.covariances[k][np.ix_(idx, idx)], color="tab:red", alpha=0.15,
                     scale=(dur, 1.0))  # fmt: skip
        ax.plot(t, prepared.demo_rewards[:, j], color="tab:blue", lw=1.2, label="demonstration")
        ax.plot(t, prepared.mask[:, j], color="tab:green", ls="-.", lw=1.4, label="GMR mask")
        ax.set_ylabel(names[j])
        ax.set_ylim(-0.1, 1.1)
        ax2 = axes[j, 1]
        n = len(snapshots)
        for i, r in enumerate(snapshots):
            ax2.plot(t, r[:, j], color=str(0.85 - 0.6 * (i + 1) / max(n, 1)), lw=0.8)
        ax2.plot(t, initial.rewards[:, j], color="tab:blue", lw=1.2, label="initial policy")
        ax2.plot(t, final_rewards[:, j], color="k", lw=1.4, label="after refinement")
        ax2.set_ylim(-0.1, 1.1)
    axes[0, 0].set_title("(a) demonstration: activations, GMM and mask")
    axes[0, 1].set_title("(b) refinement (gray: intermediate trials)")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[0, 1].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_policy(prepared: Prepared, final: RunFigures, path: Path) -> None:
    """Fig. 6c: the policy's outputs over time (internal variables q in units of L0 or scaled chamber
    pressures, or the mid-point path in units of L0) with the initial (green) and refined (gray, the run
    ``final``'s) GMMs."""
    final_q = final.final_q
    plt = _plt()
    arm = prepared.arm
    D = prepared.policy0.n_outputs
    mid = D != arm.dof  # the mid-point experiment's policy outputs P_mid (3)
    cols = 3
    rows = int(np.ceil(D / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(9, 1.9 * rows + 0.4), sharex=True, squeeze=False)
    t, dur, coords = prepared.times_s, prepared.task.duration_s, prepared.coords
    p0 = prepared.policy0
    q0 = p0.predict(prepared.t_norm)
    # in the policy's own coordinates (q / L0 or scaled pressures; the mid-point path in units of L0)
    k = coords.plot_scale
    demo = prepared.demo_path_m / arm.rest_length_m if mid else coords.from_q(prepared.q_retarget) * k
    refined = final_q / arm.rest_length_m if mid else coords.from_q(final_q) * k
    q0 = q0 * k
    for d in range(D):
        ax = axes[d // cols, d % cols]
        idx = [0, d + 1]
        for i in range(p0.n_components):
            _ellipse(ax, p0.means[i, idx], p0.covariances[i][np.ix_(idx, idx)], color="tab:green", alpha=0.2,
                     scale=(dur, k))  # fmt: skip
            _ellipse(ax, final.policy_means[i, idx], final.policy_covariances[i][np.ix_(idx, idx)],
                     color="0.3", alpha=0.2, scale=(dur, k))  # fmt: skip
        ax.plot(t, demo[:, d], color="tab:blue", lw=0.8, ls=":", label="demonstration" if mid else "retargeted demo")
        ax.plot(t, q0[:, d], color="tab:green", lw=1.2, label="initial policy")
        ax.plot(t, refined[:, d], color="k", lw=1.2, label="refined policy")
        ax.set_ylabel(f"P_mid,{'xyz'[d]} [L0]" if mid else coords.label(d))
    axes[0, 0].legend(fontsize=6)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sphere(ax: Any, center: np.ndarray, radius: float) -> None:
    u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
    ax.plot_wireframe(
        center[0] + radius * np.cos(u) * np.sin(v),
        center[1] + radius * np.sin(u) * np.sin(v),
        center[2] + radius * np.cos(v),
        color="0.6",
        lw=0.4,
    )


def _tube(ax: Any, backbone: np.ndarray, radius_m: float, color: str) -> None:
    """The body's surface: a tube of ``radius_m`` around a backbone polyline (P, 3) [m]."""
    tangent = np.gradient(backbone, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    helper = np.where(np.abs(tangent[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    n1 = np.cross(tangent, helper)
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tangent, n1)
    phi = np.linspace(0.0, 2.0 * np.pi, 13)
    ring = np.cos(phi)[None, :, None] * n1[:, None] + np.sin(phi)[None, :, None] * n2[:, None]
    surface = backbone[:, None, :] + radius_m * ring  # (P, 13, 3)
    ax.plot_surface(*np.moveaxis(surface, -1, 0), color=color, alpha=0.18, linewidth=0, shade=False)


def plot_paths(
    task: Task,
    prepared: Prepared,
    initial_path: np.ndarray,
    final_paths: list[np.ndarray],
    best_body: np.ndarray | None,
    path: Path,
    *,
    title: str,
    tip_command: np.ndarray | None = None,
) -> None:
    """Figs. 5 and 8: demonstration, initial and refined paths of the controlled point, via-points and
    the proscribed sphere; the best final body at a few instants, its backbone and its surface (the
    arm's radius around it: what the sphere is judged against)."""
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    fig = plt.figure(figsize=(9, 4.5))
    views = [(25, -60), (80, -90)]
    for v, (elev, azim) in enumerate(views):
        ax = fig.add_subplot(1, 2, v + 1, projection="3d")
        _sphere(ax, task.sphere_center_m, task.sphere_radius_m)
        ax.plot(*prepared.demo_path_m.T, color="tab:blue", lw=1.2, label="demonstration (rescaled)")
        ax.plot(*initial_path.T, color="tab:blue", lw=0.8, ls="--", label="initial policy")
        for i, p in enumerate(final_paths):
            ax.plot(*p.T, color="k", lw=0.5 if i else 1.4, alpha=0.35 if i else 1.0,
                    label="refined" if i == 0 else None)  # fmt: skip
        if best_body is not None:
            for n in np.linspace(0, len(best_body) - 1, 6).astype(int):
                ax.plot(*best_body[n].T, color="tab:orange", lw=1.0, alpha=0.7)
                _tube(ax, best_body[n], prepared.arm.radius_m, "tab:orange")
        if tip_command is not None:
            ax.plot(*tip_command.T, color="magenta", lw=1.4, label="surgeon's tip command")
        ax.scatter(*task.via_points_m.T, color="darkred", marker="x", s=60, label="via-points")
        if len(task.irrelevant_m):
            ax.scatter(*task.irrelevant_m.T, color="lightcoral", marker="x", s=60, label="irrelevant")
        ax.view_init(elev=elev, azim=azim)
        for axis in (ax.xaxis, ax.yaxis):  # five ticks at most, so that the labels do not run together
            axis.set_major_locator(MaxNLocator(5))
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        if v == 0:
            ax.set_zlabel("z [m]")
            ax.legend(fontsize=6, loc="upper left")
        else:  # seen from above: the z ticks would pile up
            ax.set_zticks([])
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def experiment_figures(
    task: Task,
    prepared: Prepared,
    initial: Evaluation,
    q_init: np.ndarray,
    body_init: np.ndarray,
    records: dict[int, RunFigures],
    out: Path,
    *,
    point_index: int = -1,
    tip_command: np.ndarray | None = None,
) -> list[str]:
    """Write returns.png, rewards.png, policy.png and paths.png from the runs' records (by run index);
    returns their names. point_index: the controlled point's index in the body arrays (-1 = tip)."""
    if not records:
        return []
    runs = sorted(records)
    best = max(runs, key=lambda i: records[i].final_return)
    returns = np.stack([records[i].returns for i in runs])
    plot_returns(returns, initial.ret, out / "returns.png", title=f"returns over {len(runs)} runs")
    plot_rewards(prepared, initial, records[best].snapshot_rewards, records[best].final.rewards,
                 out / "rewards.png")  # fmt: skip
    plot_policy(prepared, records[best], out / "policy.png")
    order = [best] + [r for r in runs if r != best]
    final_paths = [records[i].final_body[:, point_index, :] for i in order]
    plot_paths(task, prepared, initial.point_path, final_paths, records[best].final_body, out / "paths.png",
               title="demonstration, initial and refined paths", tip_command=tip_command)  # fmt: skip
    return ["returns.png", "rewards.png", "policy.png", "paths.png"]

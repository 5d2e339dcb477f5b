"""Validation of a calibrated module on a recording (``stiffflop validate``): replay the measured
pressures and tip loads in the MuJoCo module, fit only the recording's tracker registration (never the
module's parameters), and report the tip error over all samples as TMTDyn does: mean and max in mm and in
% of the module's length including the fixture (l_s + l_f); the same for the baseline model
(``calibration.baseline``, its gains from the same module.json), its registration fitted the same way.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stiffflop_mj.calibration.baseline import registered_baseline
from stiffflop_mj.calibration.identify import registered
from stiffflop_mj.calibration.recordings import Recording
from stiffflop_mj.physics.module import ModuleParams

__all__ = ["error_stats", "plot_validation", "validate"]

Array = NDArray[np.float64]


def error_stats(errors_m: Array, length_m: float) -> dict[str, dict[str, float]]:
    """Mean and max of tip errors (T,) [m] in mm and in % of length_m."""
    e = np.asarray(errors_m, dtype=np.float64)
    if e.ndim != 1 or e.size == 0 or not np.isfinite(e).all():
        raise ValueError(f"errors_m: expected a non-empty (T,) array of finite errors, got shape {e.shape}")
    if not (math.isfinite(length_m) and length_m > 0):
        raise ValueError(f"length_m: must be a finite length > 0, got {length_m!r}")
    return {"mm": {"mean": float(e.mean() * 1e3), "max": float(e.max() * 1e3)},
            "pct": {"mean": float(e.mean() / length_m * 100), "max": float(e.max() / length_m * 100)}}


def validate(rec: Recording, module: ModuleParams) -> tuple[dict[str, Any], dict[str, Array]]:
    """The JSON-ready report and the arrays to plot (time_s, measured, simulated, baseline: (T, 3) [m])."""
    if not module.baseline:
        raise ValueError("module: no baseline parameters (write module.json with stiffflop calibrate)")
    tips, reg = registered(module, rec)
    sim = reg.apply(tips)
    btips, breg = registered_baseline(module.baseline, rec)
    base = breg.apply(btips)
    L = module.total_length_m
    ours = error_stats(np.linalg.norm(sim - rec.tip_m, axis=1), L)
    theirs = error_stats(np.linalg.norm(base - rec.tip_m, axis=1), L)
    report = {
        "recording": rec.name,
        "samples": rec.samples,
        "untracked_samples": rec.untracked_samples,
        "module_length_m": L,
        "tip_error_mm": ours["mm"],
        "tip_error_pct": ours["pct"],
        "baseline_tip_error_mm": theirs["mm"],
        "baseline_tip_error_pct": theirs["pct"],
        "registration": reg.to_json(),
        "baseline_registration": breg.to_json(),
        "loads_applied": rec.has_force,
        # how the tip loads act (identify.simulate_tips): turning with the fixture where the recording has
        # the tip's orientation, fixed in the base frame where it has not
        "loads_frame": None if not rec.has_force else ("fixture" if rec.tip_quat is not None else "base"),
    }
    return report, {"time_s": rec.time_s, "measured": rec.tip_m, "simulated": sim, "baseline": base}


def plot_validation(arrays: dict[str, Array], title: str) -> Any:
    """Figure of measured, simulated and baseline tip coordinates [mm] over time (three panels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    t = arrays["time_s"]
    for k, ax in enumerate(axes):
        ax.plot(t, arrays["measured"][:, k] * 1e3, "k-", lw=1.2, label="measured")
        ax.plot(t, arrays["simulated"][:, k] * 1e3, "C0-", lw=1.0, label="MuJoCo module")
        ax.plot(t, arrays["baseline"][:, k] * 1e3, "C3--", lw=0.8, label="baseline")
        ax.set_ylabel(f"tip {'xyz'[k]} [mm]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title, fontsize=9)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    return fig

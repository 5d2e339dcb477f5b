"""The baseline model: static constant curvature with linear pressure gains, a linear tip compliance and
a fitted tracker registration.

The deformable section is one constant-curvature arc of shape ``s = (Theta_x, Theta_y, dL) = G p`` (G a
(3, 3) gain matrix, p the gauge pressures) and length ``l_s + dL``; the rigid fixture continues along
the end tangent for ``l_f``; the tip force in the model frame F moves the tip by ``c F`` (c [m/N]).
G and c are fitted by ``scipy.optimize.least_squares`` with the registration solved per recording
(Kabsch). It has no dynamics, no gravity and no nonlinearity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from stiffflop_mj.calibration.identify import loads_in_model
from stiffflop_mj.calibration.recordings import Recording
from stiffflop_mj.calibration.registration import Registration, fit_registration

__all__ = ["baseline_tips", "check_baseline", "fit_baseline", "registered_baseline"]

Array = NDArray[np.float64]
_SCALE = 1e-5  # G in rad/bar or m/bar internally: x = G * 1e5


def check_baseline(params: Any) -> None:
    """ValueError naming the problem unless params holds a baseline as :func:`fit_baseline` writes it:
    ``length_m`` > 0, ``fixture_length_m`` >= 0, ``gain_per_pa`` (3, 3) and ``compliance_m_per_n``, finite."""
    if not isinstance(params, dict):
        raise ValueError(f"baseline: expected an object with the baseline's parameters, got {type(params).__name__}")
    missing = sorted({"length_m", "fixture_length_m", "gain_per_pa", "compliance_m_per_n"} - set(params))
    if missing:
        raise ValueError(f"baseline: missing keys {missing}")
    for key, low in (("length_m", 0.0), ("fixture_length_m", None), ("compliance_m_per_n", None)):
        v = params[key]
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        if not ok or (low is not None and v <= low) or (key == "fixture_length_m" and v < 0):
            raise ValueError(f"baseline: {key} must be a finite number{' > 0' if low is not None else ''}, got {v!r}")
    try:
        G = np.asarray(params["gain_per_pa"], dtype=np.float64)
    except (TypeError, ValueError):
        G = np.empty(0)
    if G.shape != (3, 3) or not np.all(np.isfinite(G)):
        raise ValueError(f"baseline: gain_per_pa must be a 3x3 matrix of finite numbers, got {params['gain_per_pa']!r}")


def baseline_tips(params: dict[str, Any], pressures_pa: Array, force_n: Array | None) -> Array:
    """Baseline tip points (T, 3) [m] in the model frame from gauge pressures (T, 3) and forces (T, 3)."""
    G = np.asarray(params["gain_per_pa"], dtype=np.float64)
    s = np.asarray(pressures_pa) @ G.T
    beta = np.hypot(s[:, 0], s[:, 1])
    L = params["length_m"] + s[:, 2]
    safe = np.where(beta > 1e-9, beta, 1.0)
    dx, dy = np.where(beta > 1e-9, s[:, 1] / safe, 1.0), np.where(beta > 1e-9, -s[:, 0] / safe, 0.0)
    radial = np.where(beta > 1e-9, (1.0 - np.cos(beta)) / safe, 0.5 * beta)
    axial = np.where(beta > 1e-9, np.sin(beta) / safe, 1.0)
    lf = params["fixture_length_m"]
    tips = np.stack([(L * radial + lf * np.sin(beta)) * dx, (L * radial + lf * np.sin(beta)) * dy,
                     L * axial + lf * np.cos(beta)], axis=1)
    if force_n is not None:
        tips = tips + params["compliance_m_per_n"] * force_n
    return tips


def registered_baseline(params: dict[str, Any], rec: Recording, *, outer: int = 3) -> tuple[Array, Registration]:
    """Baseline tips (T, 3) and the registration fitted to the recording (iterated with loads)."""
    tips = baseline_tips(params, rec.pressures_pa, None)
    reg = fit_registration(tips, rec.tip_m)
    for _ in range(outer if rec.has_force else 0):
        tips = baseline_tips(params, rec.pressures_pa, loads_in_model(rec, reg)[0])
        reg = fit_registration(tips, rec.tip_m)
    return tips, reg


def fit_baseline(recordings: Sequence[Recording], *, length_m: float, fixture_length_m: float,
                 outer: int = 3) -> dict[str, Any]:
    """Fit G (3, 3) and c to the recordings; returns the JSON-ready baseline parameters."""
    base: dict[str, Any] = {"length_m": length_m, "fixture_length_m": fixture_length_m,
                            "gain_per_pa": np.zeros((3, 3)), "compliance_m_per_n": 0.0}

    def unpack(x: Array) -> dict[str, Any]:
        return {**base, "gain_per_pa": x[:9].reshape(3, 3) * _SCALE, "compliance_m_per_n": float(x[9])}

    # a start that bends away from chambers at 0, 120, 240 deg and elongates with all of them
    psi = np.array([0.0, 2.0, 4.0]) * np.pi / 3.0
    x = np.concatenate([np.stack([np.sin(psi), -np.cos(psi), 0.01 * np.ones(3)]).ravel() * 0.5, [0.0]])
    loads: list[Array | None] = [None] * len(recordings)

    def residual(xv: Array) -> Array:
        p = unpack(xv)
        out = []
        for rec, f in zip(recordings, loads, strict=True):
            tips = baseline_tips(p, rec.pressures_pa, f)
            out.append((fit_registration(tips, rec.tip_m).apply(tips) - rec.tip_m).ravel())
        return np.concatenate(out)

    for _ in range(outer):
        x = least_squares(residual, x, method="lm", x_scale="jac").x
        p = unpack(x)
        loads[:] = [loads_in_model(rec, registered_baseline(p, rec, outer=1)[1])[0] for rec in recordings]
        if not any(rec.has_force for rec in recordings):
            break
    p = unpack(x)
    return {**p, "gain_per_pa": p["gain_per_pa"].tolist()}

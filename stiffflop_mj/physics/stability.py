"""How much integral feedback the arm's shape loop takes: the limit from the linearized closed loop.

The shape controller's integral term (``control.ShapeController``) commands the pressures
``C^-1 S z`` with ``z += k_i h (s* - s_measured)`` at every step h. Linearized about the arm posed on a
shape at given pressures (MuJoCo's ``mjd_transitionFD`` for the arm, finite differences of the measured
shape for s), the loop is the discrete system

    [x; z]' = [[A, B C^-1 S], [-k_i h H, I]] [x; z]

and the limit is the largest k_i for which its spectral radius stays below 1 (bisection). Through one
mode ``s'' + 2 sigma s' + omega^2 s = omega^2 z`` the limit is ``2 sigma`` (Routh-Hurwitz on
``l^3 + 2 sigma l^2 + omega^2 l + k_i omega^2``); with Kelvin-Voigt (stiffness-proportional) damping
sigma = tau_r omega^2 / 2, so the limit falls with the square of the arm's lowest frequency: lowest for
the longest arm, and steeply lower with more segments. A shape whose equilibrium is unstable without
feedback (an arm buckling under gravity) has the limit 0: integral feedback cannot hold it.

``stable_integral_gain_per_s`` is the gain the controller uses by default: the limit divided by a gain
margin of 2, at most 4 1/s (the gain the loop was designed with, whose transient the conditional
integration of ``ShapeController.drive`` keeps from winding up). For the default arm (N = 10, straight,
every chamber at p_max, the longest arm of the workspace) the limit is 25.1, 8.85, 4.71 and 3.17 1/s for
K = 2, 3, 4 and 5 segments, and the gain 4, 4, 2.37 and 1.60 1/s; a bent shape under gravity can have a
lower limit (``ShapeController.drive`` computes it at its target).
"""

from __future__ import annotations

import functools
import math
from dataclasses import replace
from typing import Any

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.shape_coordinates import segment_stiffness
from stiffflop_mj.physics.sim import Simulation, place_chain

__all__ = ["GAIN_MARGIN", "MAX_INTEGRAL_GAIN_PER_S", "integral_gain_limit_per_s", "loop_decay_rate_per_s",
           "stable_integral_gain_per_s"]

Array = NDArray[np.float64]

MAX_INTEGRAL_GAIN_PER_S = 4.0
GAIN_MARGIN = 2.0


@functools.lru_cache(maxsize=8)
def _plant(params: ArmParams) -> Simulation:
    """The arm alone with pressure actuators (the controller's plant), built once per ArmParams."""
    return Simulation(params=replace(params, servo_stiffness_ratio=0.0))


_LAST: list[Any] = []  # the last linearization: its key (params, shape, pressures) and its matrices


def _closed_loop(params: ArmParams, shape: Array, pressures: Array) -> tuple[Array, Array, Array, float]:
    """A (2nv, 2nv), B C^-1 S (2nv, 3K), H (3K, 2nv) of the linearized loop, and the step h [s]."""
    key = (params, shape.tobytes(), pressures.tobytes())
    if _LAST and _LAST[0] == key:
        return _LAST[1]
    out = _linearize(params, shape, pressures)
    _LAST[:] = [key, out]
    return out


def _linearize(params: ArmParams, shape: Array, pressures: Array) -> tuple[Array, Array, Array, float]:
    """The matrices of :func:`_closed_loop`, computed on the plant posed on shape (K, 3) at pressures."""
    sim = _plant(params)
    m, d = sim.model, sim.data
    mujoco.mj_resetData(m, d)
    place_chain(m, d, shape)
    d.ctrl[sim._act.ravel()] = pressures.ravel()
    nv = m.nv
    A = np.zeros((2 * nv + m.na, 2 * nv + m.na))
    B = np.zeros((2 * nv + m.na, m.nu))
    mujoco.mjd_transitionFD(m, d, 1e-6, 1, A, B, None, None)
    block = np.linalg.inv(params.chamber_matrix()) * segment_stiffness(params)  # p_k = Cinv (S * z_k)
    BP = np.concatenate([B[:, sim._act[k]] @ block for k in range(params.n_segments)], axis=1)
    qpos0, eps = d.qpos.copy(), 1e-6
    base = sim.measured_shape().ravel()
    H = np.zeros((base.size, A.shape[0]))
    for i in range(nv):
        dv = np.zeros(nv)
        dv[i] = eps
        d.qpos[:] = qpos0
        mujoco.mj_integratePos(m, d.qpos, dv, 1.0)
        mujoco.mj_kinematics(m, d)
        H[:, i] = (sim.measured_shape().ravel() - base) / eps
    d.qpos[:] = qpos0
    return A, BP, H, m.opt.timestep


def _radius(A: Array, BP: Array, H: Array, h: float, gain: float) -> float:
    """Spectral radius of the loop with integral gain ``gain`` [1/s]."""
    M = np.block([[A, BP], [-gain * h * H, np.eye(H.shape[0])]])
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def _stable(A: Array, BP: Array, H: Array, h: float, gain: float) -> bool:
    return _radius(A, BP, H, h, gain) < 1.0


def _checked(params: ArmParams, shape: ArrayLike, pressures_pa: ArrayLike | None) -> tuple[Array, Array]:
    """shape and pressures_pa as finite (K, 3) arrays, or ValueError naming what is wrong."""
    if not isinstance(params, ArmParams):
        raise ValueError(f"params must be an ArmParams, got {type(params).__name__}")
    if pressures_pa is None:
        raise ValueError("pressures_pa: needed with a shape (the chamber pressures [Pa] it is held at)")
    K = params.n_segments
    try:
        s = np.asarray(shape, dtype=np.float64)
        p = np.asarray(pressures_pa, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"shape, pressures_pa: expected numeric ({K}, 3) arrays ({err})") from None
    if s.shape != (K, 3) or p.shape != (K, 3) or not (np.isfinite(s).all() and np.isfinite(p).all()):
        raise ValueError(f"shape, pressures_pa: expected finite ({K}, 3) arrays, got {s.shape} and {p.shape}")
    return s, p


def _check_gain(name: str, value: float) -> float:
    if not (isinstance(value, int | float | np.floating | np.integer) and math.isfinite(value) and value >= 0):
        raise ValueError(f"{name}: must be a finite number >= 0, got {value!r}")
    return float(value)


def loop_decay_rate_per_s(params: ArmParams, shape: ArrayLike, pressures_pa: ArrayLike, gain_per_s: float) -> float:
    """The slowest decay rate [1/s] of the linearized loop with integral gain ``gain_per_s`` about the arm
    posed on ``shape`` at ``pressures_pa`` (as :func:`integral_gain_limit_per_s`); <= 0 when unstable."""
    gain = _check_gain("gain_per_s", gain_per_s)
    A, BP, H, h = _closed_loop(params, *_checked(params, shape, pressures_pa))
    return -math.log(max(_radius(A, BP, H, h, gain), 1e-300)) / h


def integral_gain_limit_per_s(params: ArmParams, shape: ArrayLike, pressures_pa: ArrayLike, *,
                              upper_per_s: float = 64.0) -> float:
    """The largest integral gain [1/s] (within ``upper_per_s``, to 2 %) for which the shape loop
    linearized about the arm posed on ``shape`` (K, 3) (Theta_x, Theta_y [rad], dL [m] per segment) at
    chamber ``pressures_pa`` (K, 3) is stable; 0 when no gain is (module docstring)."""
    upper = _check_gain("upper_per_s", upper_per_s)
    if upper == 0:
        raise ValueError("upper_per_s: must be > 0, got 0")
    A, BP, H, h = _closed_loop(params, *_checked(params, shape, pressures_pa))
    lo, hi = 0.01 * upper, upper
    if not _stable(A, BP, H, h, lo):
        lo, hi = 1e-3, lo
        if not _stable(A, BP, H, h, lo):
            return 0.0
    elif _stable(A, BP, H, h, upper):
        return upper
    while hi / lo > 1.02:
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if _stable(A, BP, H, h, mid) else (lo, mid)
    return lo


def stable_integral_gain_per_s(params: ArmParams, shape: ArrayLike | None = None,
                               pressures_pa: ArrayLike | None = None) -> float:
    """The integral gain [1/s] with a margin of ``GAIN_MARGIN`` below the limit at ``shape`` and
    ``pressures_pa`` (default: the straight arm with every chamber at p_max, the longest arm), at most
    ``MAX_INTEGRAL_GAIN_PER_S``."""
    if shape is None:
        return _workspace_gain(params)
    limit = integral_gain_limit_per_s(params, shape, pressures_pa, upper_per_s=GAIN_MARGIN * MAX_INTEGRAL_GAIN_PER_S)
    return min(MAX_INTEGRAL_GAIN_PER_S, limit / GAIN_MARGIN)


@functools.lru_cache(maxsize=8)
def _workspace_gain(params: ArmParams) -> float:
    K = params.n_segments
    elongated = np.zeros((K, 3))
    elongated[:, 2] = params.max_elongation * params.rest_length_m
    return stable_integral_gain_per_s(params, elongated, np.full((K, 3), params.p_max_pa))

"""The integral gain limit of the shape loop (physics.stability) against the simulated loop itself."""

from __future__ import annotations

import numpy as np
import pytest

from stiffflop_mj.physics import ArmParams
from stiffflop_mj.physics.consistency import evaluate
from stiffflop_mj.physics.control import ShapeController, shape_from_q
from stiffflop_mj.physics.sim import Simulation, place_chain
from stiffflop_mj.physics.stability import (
    MAX_INTEGRAL_GAIN_PER_S,
    integral_gain_limit_per_s,
    loop_decay_rate_per_s,
    stable_integral_gain_per_s,
)

# a four-segment shape (q / L0) drawn by random_configurations(K = 4, seed 7, margin 0.12)
BENT4 = np.array([-0.6602, -0.6357, 0.9066, 0.155, -0.0694, 1.6302, -0.5666, 0.0576, 1.0915, -0.7837,
                  -0.4494, 0.9267])
# a four-segment shape the default arm cannot stand in under gravity (its feedforward is in range)
BUCKLING4 = np.array([-0.9301, -0.0313, 0.6363, -0.9597, 0.0593, 0.6093, 0.0393, 0.4425, 1.3603, 0.4777,
                      -0.7687, 0.7971])


def _loop_errors(params: ArmParams, q: np.ndarray, gain: float, duration_s: float) -> np.ndarray:
    """Segment-end error [m] at every step of the integral loop (updated every physics step), from the
    target's shape bent 10 % less."""
    sim = Simulation(params=params)
    ctrl = ShapeController(sim, integral_gain_per_s=gain)
    s = shape_from_q(q, params.rest_length_m)
    place_chain(sim.model, sim.data, s * [0.9, 0.9, 1.0])
    ff = ctrl.load(s)
    target = params.arm.link_frames(q)[0]
    out = []
    for _ in range(round(duration_s / sim.timestep)):
        ctrl.update(sim, s, sim.timestep, load=ff)
        sim.step(1)
        out.append(np.max(np.linalg.norm(sim.segment_ends() - target, axis=-1)))
    return np.array(out)


def _limit(params: ArmParams, q: np.ndarray) -> float:
    """The limit at q with its feedforward pressures (gravity's loads included)."""
    ctrl = ShapeController(Simulation(params=params))
    s = shape_from_q(q, params.rest_length_m)
    return integral_gain_limit_per_s(params, s, np.clip(ctrl.load(s) @ ctrl._CinvT, 0.0, params.p_max_pa))


def test_the_limit_separates_a_settling_loop_from_a_swaying_one() -> None:
    p = ArmParams(n_segments=4, n_bodies=5, gravity=False)
    q = BENT4 * p.rest_length_m
    limit = _limit(p, q)
    assert 1.0 < limit < MAX_INTEGRAL_GAIN_PER_S  # below the gain the three-segment loop is run with
    s = shape_from_q(q, p.rest_length_m)
    pressures = np.clip(ShapeController(Simulation(params=p)).feedforward(q), 0.0, p.p_max_pa).reshape(4, 3)
    assert loop_decay_rate_per_s(p, s, pressures, 0.8 * limit) > 0 > loop_decay_rate_per_s(p, s, pressures, 1.2 * limit)
    steps = round(1.0 / p.timestep_s)
    below = _loop_errors(p, q, 0.8 * limit, 10.0)  # 20 % below the limit the sway dies out
    assert below[-steps:].max() < 0.5 * below[steps:2 * steps].max()
    above = _loop_errors(p, q, 1.2 * limit, 10.0)  # 20 % above it grows
    assert above[-steps:].max() > 1.5 * above[steps:2 * steps].max()


def test_a_shape_that_buckles_under_gravity_has_no_stable_gain_and_is_named() -> None:
    p = ArmParams(n_segments=4, n_bodies=5)
    q = BUCKLING4 * p.rest_length_m
    assert ShapeController(Simulation(params=p)).reachable(q)  # the feedforward alone would call it reachable
    assert _limit(p, q) == 0.0
    row = evaluate(q[None], params=p)["per_config"][0]
    assert not row["reachable"] and row["integral_gain_per_s"] == 0.0
    assert row["reason"].startswith("unstable at this shape without feedback (it buckles under gravity)")


def test_default_gains_fall_with_the_number_of_segments() -> None:
    gains = [stable_integral_gain_per_s(ArmParams(n_segments=K, n_bodies=5)) for K in (3, 4, 5)]
    assert gains[0] == MAX_INTEGRAL_GAIN_PER_S
    assert gains[0] > gains[1] > gains[2] > 0
    assert ShapeController(ArmParams(n_segments=4, n_bodies=5)).integral_gain_per_s == gains[1]
    assert ShapeController(ArmParams(n_segments=4), integral_gain_per_s=1.5).integral_gain_per_s == 1.5


def test_four_segments_are_held_without_gravity() -> None:
    """With the fixed gain of three segments (4 1/s) the loop sways on this shape without settling."""
    p = ArmParams(n_segments=4, n_bodies=5, gravity=False)
    sim = Simulation(params=p)
    q = BENT4 * p.rest_length_m
    res = ShapeController(sim).drive(sim, q)
    assert res.converged and 0 < res.integral_gain_per_s < MAX_INTEGRAL_GAIN_PER_S
    fixed = ShapeController(sim, integral_gain_per_s=MAX_INTEGRAL_GAIN_PER_S).drive(sim, q)
    assert not fixed.converged


def test_bad_shapes_are_refused() -> None:
    p = ArmParams(n_bodies=5)
    with pytest.raises(ValueError, match="expected finite"):
        integral_gain_limit_per_s(p, np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="expected finite"):
        integral_gain_limit_per_s(p, np.full((3, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="pressures_pa: needed"):
        stable_integral_gain_per_s(p, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="params must be an ArmParams"):
        integral_gain_limit_per_s("arm", np.zeros((3, 3)), np.zeros((3, 3)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="gain_per_s"):
        loop_decay_rate_per_s(p, np.zeros((3, 3)), np.zeros((3, 3)), float("nan"))
    with pytest.raises(ValueError, match="upper_per_s"):
        integral_gain_limit_per_s(p, np.zeros((3, 3)), np.zeros((3, 3)), upper_per_s=0.0)

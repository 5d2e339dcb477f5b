"""The layer packages' public names: the documented imports work and every name in an ``__all__`` resolves."""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import stiffflop_mj

LAYER_PACKAGES = ["kinematics", "physics", "learning", "transfer", "envs"]


def test_kinematics_names() -> None:
    from stiffflop_mj.kinematics import (
        ContinuumArm,
        IKDidNotConverge,
        euler_to_matrix,
        link_params,
        link_point,
        link_rotation,
        link_tip,
        solve_position,
    )

    arm = ContinuumArm(n_links=2)
    q = solve_position(arm, arm.forward(arm.rest_q() * 1.2)[0])
    assert arm.feasible(q)
    assert issubclass(IKDidNotConverge, RuntimeError)
    assert link_rotation(link_tip(0.05, 0.0, 0.5)).shape == (3, 3)
    assert link_point([0.0, 0.0, 0.05], 0.5).shape == (3,)
    assert len(link_params([0.0, 0.0, 0.05])) == 3
    assert euler_to_matrix([0.0, 0.0, 0.0]).shape == (3, 3)


def test_physics_names() -> None:
    from stiffflop_mj.physics import ArmParams, ShapeController, Simulation, pressures_from_q, q_from_pressures

    params = ArmParams(n_segments=1, n_bodies=3)
    sim = Simulation(params=params)
    assert isinstance(ShapeController(sim), ShapeController)
    q = params.arm.rest_q() * 1.1
    u = pressures_from_q(params, q)
    assert q_from_pressures(params, u) == pytest.approx(q, abs=1e-9)


def test_learning_names() -> None:
    from stiffflop_mj.learning import GMM, RewardWeightedEM, select_n_components

    assert callable(select_n_components) and isinstance(GMM, type) and isinstance(RewardWeightedEM, type)


def test_envs_load_tip() -> None:
    from stiffflop_mj import envs

    env = envs.load("tip")
    step = env.reset()
    assert step.observation


@pytest.mark.parametrize("layer", LAYER_PACKAGES)
def test_every_name_in_a_layer_all_resolves(layer: str) -> None:
    package = importlib.import_module(f"stiffflop_mj.{layer}")
    names = getattr(package, "__all__", None)
    assert names, f"stiffflop_mj.{layer} has no __all__"
    assert len(set(names)) == len(names), "duplicate names in __all__"
    missing = [n for n in names if not hasattr(package, n)]
    assert not missing, f"stiffflop_mj.{layer}.__all__ names missing attributes: {missing}"


@pytest.mark.parametrize(
    "module",
    sorted(m.name for m in pkgutil.walk_packages(stiffflop_mj.__path__, "stiffflop_mj.")
           if m.name.split(".")[1] in LAYER_PACKAGES + ["viz"] and m.name.count(".") == 2),
)
def test_every_module_all_resolves(module: str) -> None:
    mod = importlib.import_module(module)
    missing = [n for n in getattr(mod, "__all__", []) if not hasattr(mod, n)]
    assert not missing, f"{module}.__all__ names missing attributes: {missing}"

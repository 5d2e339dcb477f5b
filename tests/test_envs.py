"""stiffflop_mj.envs.soft_arm: dm_env contract, specs, determinism, time alignment, rewards against independent
oracles, the shape action, and the scene's contact forces."""

from __future__ import annotations

import numpy as np
import pytest
from absl.testing import absltest
from dm_env import StepType, test_utils

from stiffflop_mj import envs
from stiffflop_mj.kinematics.arm import ContinuumArm
from stiffflop_mj.physics.arm_model import ArmParams
from stiffflop_mj.physics.sim import Simulation
from stiffflop_mj.transfer.demonstration import Demonstration
from stiffflop_mj.transfer.objectives import candidate_rewards
from stiffflop_mj.transfer.refinement import RefinementConfig, prepare
from stiffflop_mj.transfer.task import default_task_path, load_task

TASK = load_task(default_task_path("tip"))


def _random_actions(env, n: int, seed: int) -> list[np.ndarray]:
    spec = env.action_spec()
    rng = np.random.default_rng(seed)
    return [rng.uniform(spec.minimum, spec.maximum) for _ in range(n)]


def _rollout(env, actions) -> list:
    steps = [env.reset()]
    for a in actions:
        steps.append(env.step(a))
        if steps[-1].last():
            break
    return steps


def _synthetic_demo(task=TASK, arm: ContinuumArm | None = None) -> Demonstration:
    """A smooth tip path from the rest tip through the via-points and back (already at the arm's scale)."""
    arm = ContinuumArm(n_links=3) if arm is None else arm
    rest = arm.forward(arm.rest_q())[0]
    knots = np.vstack([rest, task.via_points_m, rest])
    t = np.linspace(0.0, task.duration_s, 201)
    u = t / task.duration_s * (len(knots) - 1)
    i = np.minimum(np.floor(u).astype(int), len(knots) - 2)
    w = 0.5 - 0.5 * np.cos(np.pi * (u - i))
    return Demonstration(t, knots[i] + w[:, None] * (knots[i + 1] - knots[i]))


# --------------------------------------------------------------------------------------------------
# dm_env contract (dm_env.test_utils), for both action kinds and with the insertion base
# --------------------------------------------------------------------------------------------------
class _ContractMixin(test_utils.EnvironmentTestMixin):
    options: dict = {}

    def make_object_under_test(self):
        return envs.load("tip", time_limit_s=0.4, **self.options)  # 10 steps per episode

    def make_action_sequence(self):  # long enough to cross an episode end
        yield from _random_actions(self.environment, 25, seed=1)


class PressureContractTest(_ContractMixin, absltest.TestCase):
    options = {"n_bodies": 5}


class ShapeContractTest(_ContractMixin, absltest.TestCase):
    options = {"action": "shape", "n_bodies": 5}


class InsertionContractTest(_ContractMixin, absltest.TestCase):
    options = {"insertion": True, "n_bodies": 5, "pressure_noise_pa": 2000.0}


class SceneShapeContractTest(_ContractMixin, absltest.TestCase):
    options = {"scene": True, "action": "shape", "n_bodies": 5}


# --------------------------------------------------------------------------------------------------
# Specs, time alignment, finiteness
# --------------------------------------------------------------------------------------------------
def test_episode_lines_up_with_the_task_samples():
    env = envs.load("tip")
    assert env.control_timestep() == pytest.approx(TASK.duration_s / (TASK.steps - 1), rel=1e-12)
    steps = _rollout(env, _random_actions(env, TASK.steps + 5, seed=0))
    assert len(steps) == TASK.steps  # FIRST at t_0, then one step per remaining sample
    assert steps[-1].step_type == StepType.LAST and steps[-1].discount == 1.0
    times = np.array([s.observation["time"][0] for s in steps])
    np.testing.assert_allclose(times, TASK.times_s, atol=1e-9)
    np.testing.assert_allclose(steps[-1].observation["phase"], [1.0], atol=1e-9)
    spec = env.observation_spec()
    for s in steps:
        assert list(s.observation) == list(spec)
        for key, value in s.observation.items():
            assert value.dtype == np.float64 and value.shape == spec[key].shape, key
            assert np.all(np.isfinite(value)), key
            spec[key].validate(value)
    # a non-default step and horizon: round(limit / dt) steps, the last at the limit
    env = envs.load("tip", control_dt_s=0.05, time_limit_s=0.6, n_bodies=5)
    steps = _rollout(env, _random_actions(env, 20, seed=0))
    assert len(steps) == 13 and steps[-1].observation["time"][0] == pytest.approx(0.6, abs=1e-9)


def test_observations_match_the_simulation():
    env = envs.load("tip", n_links=2, n_per_link=4)
    spec = env.observation_spec()
    assert spec["backbone"].shape == (2 * 4 + 1, 3) and spec["q"].shape == (6,)
    assert spec["contact_forces"].shape == (2,)  # the default scene's organs, zeros without a scene
    assert "insertion" not in spec and env.action_spec().shape == (6,)
    ts = _rollout(env, [np.array([0.8, 0.1, 0.1, 0.2, 0.7, 0.3])] * 30)[-1]
    sim: Simulation = env.task.simulation
    obs = ts.observation
    np.testing.assert_allclose(obs["backbone"], sim.backbone(4), atol=1e-15)
    np.testing.assert_allclose(obs["tip"], obs["backbone"][-1], atol=1e-12)
    np.testing.assert_allclose(obs["midpoint"], obs["backbone"][4], atol=1e-12)
    np.testing.assert_allclose(obs["pressures"], [0.8, 0.1, 0.1, 0.2, 0.7, 0.3], atol=1e-12)
    # the measured q reproduces the observed segment ends through the analytic kinematics
    ends = ContinuumArm(n_links=2).link_frames(obs["q"])[0]
    np.testing.assert_allclose(ends[1:], obs["backbone"][[4, 8]], atol=1e-9)
    assert np.all(obs["contact_forces"] == 0.0)
    assert abs(obs["tip"][0]) > 0.005  # the pressures bent the arm


def test_insertion_action_drives_the_slide():
    env = envs.load("tip", insertion=True, time_limit_s=1.0, n_bodies=5)
    spec = env.action_spec()
    assert spec.shape == (10,) and spec.maximum[-1] == 1.0
    steps = _rollout(env, [np.r_[np.zeros(9), 0.4]] * 30)
    assert steps[-1].observation["insertion"][0] == pytest.approx(0.4 * 0.25, abs=2e-3)


# --------------------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------------------
def test_same_seed_same_episode_and_new_noise_per_episode():
    def run(seed: int) -> list[np.ndarray]:
        env = envs.load("tip", seed=seed, pressure_noise_pa=3000.0, time_limit_s=1.0, n_bodies=5)
        actions = _random_actions(env, 25, seed=42)
        out = []
        for _ in range(2):  # two episodes
            out.extend(np.concatenate([v.ravel() for v in s.observation.values()]) for s in _rollout(env, actions))
        return out

    a, b, c = run(3), run(3), run(4)
    assert len(a) == len(b) == 2 * 26
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert max(np.abs(x - y).max() for x, y in zip(a, c, strict=True)) > 1e-4  # other seed, other noise
    first, second = a[:26], a[26:]
    assert max(np.abs(x - y).max() for x, y in zip(first, second, strict=True)) > 1e-4  # fresh noise


def test_reseed_restarts_the_episode_sequence():
    env = envs.load("tip", seed=0, pressure_noise_pa=3000.0, time_limit_s=0.2, n_bodies=5)
    actions = _random_actions(env, 5, seed=0)
    env.task.reseed(9)
    one = _rollout(env, actions)[-1].observation["tip"]
    _rollout(env, actions)
    env.task.reseed(9)
    again = _rollout(env, actions)[-1].observation["tip"]
    np.testing.assert_array_equal(one, again)


# --------------------------------------------------------------------------------------------------
# Rewards against independent oracles
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("point", ["tip", "midpoint"])
def test_raw_reward_is_the_sum_of_via_point_rewards(point):
    env = envs.load("tip", point=point, n_bodies=5)
    steps = _rollout(env, _random_actions(env, 200, seed=5))
    y = np.array([s.observation[point] for s in steps[1:]])
    d = np.sqrt(((y[:, None, :] - TASK.via_points_m[None]) ** 2).sum(-1))
    expected = np.exp(-TASK.alpha_per_m * d).sum(axis=1)
    np.testing.assert_allclose([s.reward for s in steps[1:]], expected, rtol=1e-12, atol=1e-15)


@pytest.fixture(scope="module")
def demo_and_prepared():
    demo = _synthetic_demo()
    return demo, prepare(ContinuumArm(n_links=3), TASK, demo, RefinementConfig(), seed=0)


@pytest.mark.parametrize("point", ["tip", "midpoint"])
def test_masked_reward_uses_the_learned_mask(demo_and_prepared, point):
    demo, prep = demo_and_prepared
    env = envs.load("tip", demo=demo, point=point, seed=0, n_bodies=5)
    np.testing.assert_allclose(env.task.mask, prep.mask, atol=0.0)  # aligned with the task samples
    assert env.task.candidate_names == ["via1", "via2", "irrelevant1", "sphere"]
    # a motion that enters the sphere now and then, so every candidate varies
    steps = _rollout(env, _random_actions(env, 200, seed=6))
    point_path = np.array([s.observation[point] for s in steps])
    body = np.array([s.observation["backbone"] for s in steps])
    r = candidate_rewards(TASK, point_path, body, body_radius_m=0.5 * ArmParams().diameter_m)
    expected = np.sum(prep.mask * r, axis=1)[1:]
    np.testing.assert_allclose([s.reward for s in steps[1:]], expected, rtol=1e-12, atol=1e-15)
    assert np.ptp(expected) > 1e-3


def test_mask_at_other_step_times_is_the_gmr(demo_and_prepared):
    demo, prep = demo_and_prepared
    dt = 2 * TASK.duration_s / (TASK.steps - 1)
    env = envs.load("tip", demo=demo, control_dt_s=dt, n_bodies=5)
    assert env.task.mask.shape == (50, 4)
    np.testing.assert_allclose(env.task.mask, prep.mask[::2][:50], atol=1e-9)


def test_demo_from_csv(tmp_path, demo_and_prepared):
    from stiffflop_mj.transfer.demonstration import write_demo_csv

    demo, prep = demo_and_prepared
    path = tmp_path / "demo.csv"
    write_demo_csv(demo, path)
    env = envs.load("tip", demo=path, n_bodies=5)
    np.testing.assert_allclose(env.task.mask, prep.mask, atol=1e-6)


# --------------------------------------------------------------------------------------------------
# The shape action
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("gravity", [False, True])
def test_shape_action_holds_the_target(gravity):
    env = envs.load("tip", action="shape", gravity=gravity, time_limit_s=3.2, n_bodies=5)
    q = np.array([0.008, 0.0, 0.058, 0.0, 0.006, 0.056, 0.0, 0.0, 0.06])
    spec = env.action_spec()
    assert np.all(q >= spec.minimum) and np.all(q <= spec.maximum)
    ts = _rollout(env, [q] * 90)[-1]
    assert ts.last()
    np.testing.assert_allclose(ts.observation["q"], q, atol=1e-5)  # 0.007 % of the arm length
    assert np.all(ts.observation["pressures"] > 0.05)


def test_shape_action_box_bounds_the_reachable_links_and_clips():
    env = envs.load("tip", action="shape", time_limit_s=0.4, n_bodies=5)
    spec = env.action_spec()
    arm = ContinuumArm(n_links=3)
    rng = np.random.default_rng(0)
    # random feasible configurations lie inside the box
    L = arm.rest_length_m * (1 + arm.max_elongation * rng.uniform(size=(2000, 3)))
    beta = arm.max_bend_rad * rng.uniform(size=(2000, 3))
    alpha = rng.uniform(-np.pi, np.pi, size=(2000, 3))
    from stiffflop_mj.kinematics.link import link_tip

    q = link_tip(L / np.maximum(beta, 1e-9), alpha, beta).reshape(2000, 9)
    assert np.all(q >= spec.minimum - 1e-12) and np.all(q <= spec.maximum + 1e-12)
    assert np.all(q.max(axis=0) > 0.9 * spec.maximum)  # and the box is tight
    # extreme and out-of-box actions are clipped and projected, never rejected
    for action in (spec.minimum, spec.maximum, spec.maximum * 3.0):
        steps = _rollout(env, [action] * 10)
        assert all(np.all(np.isfinite(v)) for s in steps for v in s.observation.values())


# --------------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"action": "torque"}, "action"),
        ({"point": "elbow"}, "point"),
        ({"scene": True, "insertion": False}, "insertion"),
        ({"n_links": 0}, "n_links"),
        ({"control_dt_s": -0.1}, "control_dt_s"),
        ({"pressure_noise_pa": float("nan")}, "pressure_noise_pa"),
        ({"not_an_option": 1}, "not_an_option"),
        ({"demo": 3}, "demo"),
    ],
)
def test_bad_options_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        envs.load("tip", **kwargs)


def test_bad_task_and_actions_raise_value_error():
    with pytest.raises(ValueError, match="task"):
        envs.load("no_such_task")
    env = envs.load("tip", n_bodies=5)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(9, np.nan))


# --------------------------------------------------------------------------------------------------
# The surgical scene
# --------------------------------------------------------------------------------------------------
def test_scene_observes_organ_contact_forces():
    env = envs.load("tip", scene=True, time_limit_s=1.2, n_bodies=5)
    assert env.action_spec().shape == (10,)  # 9 pressures + insertion
    assert env.task.contact_names == ("organ_balloon", "organ_liver")
    steps = _rollout(env, [np.r_[np.zeros(9), 1.0]] * 40)  # insert fully: the arm lands on the liver
    assert steps[-1].last()
    forces = np.array([s.observation["contact_forces"] for s in steps])
    assert np.all(np.isfinite(forces)) and np.all(forces >= 0.0)
    assert forces[-1, 1] > 0.5 and forces[-1, 0] == 0.0
    sim = env.task.simulation
    expected = sim.contact_forces()
    np.testing.assert_allclose(forces[-1], [expected["organ_balloon"], expected["organ_liver"]], rtol=1e-12)
    assert steps[-1].observation["insertion"][0] > 0.24

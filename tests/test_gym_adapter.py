"""stiffflop_mj.envs.gym_adapter: Gymnasium's env checker, spaces, action mapping, seeding and truncation."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip(
    "gymnasium", reason="Gymnasium is not installed (optional extra 'rl': pip install 'gymnasium>=1.0')")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from stiffflop_mj import envs  # noqa: E402
from stiffflop_mj.envs import gym_adapter  # noqa: E402


def _checker_warnings(env) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env)
    return [str(w.message) for w in caught]


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"flatten": False, "action": "shape"},
        {"insertion": True, "normalize_action": False, "pressure_noise_pa": 2000.0},
    ],
)
def test_passes_gymnasium_env_checker(options):
    env = gymnasium.make(gym_adapter.ENV_ID, time_limit_s=0.2, n_bodies=5, **options)
    assert _checker_warnings(env.unwrapped) == []
    env.close()


def test_direct_wrapper_passes_checker_too():
    env = gym_adapter.GymEnv(envs.load("tip", time_limit_s=0.2, n_bodies=5, action="shape"))
    check_env(env, skip_render_check=True)


def test_flat_observation_is_the_dm_observation_in_spec_order():
    dm = envs.load("tip", time_limit_s=0.4, n_bodies=5)
    env = gym_adapter.GymEnv(dm)
    obs, info = env.reset(seed=0)
    assert info == {} and obs.dtype == np.float64 and obs in env.observation_space
    assert obs.shape == (31 * 3 + 3 + 3 + 9 + 9 + 2 + 1 + 1,)
    spec = dm.observation_spec()
    assert list(env.observation_slices) == list(spec)
    obs, reward, terminated, truncated, _ = env.step(np.zeros(9))
    dm_obs = dm.task.get_observation(dm.physics)
    for key, sl in env.observation_slices.items():
        np.testing.assert_array_equal(obs[sl], dm_obs[key].ravel())
    assert isinstance(reward, float) and not terminated and not truncated


def test_normalized_action_maps_onto_the_dm_bounds():
    env = gym_adapter.make("tip", action="shape", time_limit_s=0.2, n_bodies=5)
    spec = env.dm_env.action_spec()
    assert np.all(env.action_space.low == -1.0) and np.all(env.action_space.high == 1.0)
    np.testing.assert_allclose(env.dm_action(-np.ones(9)), spec.minimum)
    np.testing.assert_allclose(env.dm_action(np.ones(9)), spec.maximum)
    np.testing.assert_allclose(env.dm_action(np.zeros(9)), 0.5 * (spec.minimum + spec.maximum))
    env.reset(seed=1)
    env.step(np.zeros(9))  # pressures 0.5 p_max with the pressure action
    pressure_env = gym_adapter.make("tip", time_limit_s=0.2, n_bodies=5)
    pressure_env.reset(seed=0)
    obs, *_ = pressure_env.step(np.zeros(9))
    np.testing.assert_allclose(obs[pressure_env.observation_slices["pressures"]], 0.5)
    with pytest.raises(ValueError, match="shape"):
        pressure_env.step(np.zeros(3))


def test_episode_truncates_at_the_time_limit_and_seed_reproduces():
    env = gym_adapter.make("tip", time_limit_s=0.4, n_bodies=5, pressure_noise_pa=3000.0)
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-1, 1, 9) for _ in range(10)]

    def episode(seed):
        obs = [env.reset(seed=seed)[0]]
        for i, a in enumerate(actions):
            o, _, terminated, truncated, _ = env.step(a)
            obs.append(o)
            assert not terminated and truncated == (i == len(actions) - 1)
        return np.array(obs)

    a, b, c = episode(5), episode(5), episode(6)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-5
    for _ in range(2):  # every step after the end is refused, and none starts a new episode behind reset()
        with pytest.raises(RuntimeError, match="reset"):
            env.step(actions[0])
    np.testing.assert_array_equal(episode(5), a)
    fresh = gym_adapter.make("tip", time_limit_s=0.4, n_bodies=5)
    with pytest.raises(RuntimeError, match=r"before reset\(\)"):
        fresh.step(actions[0])


def test_render_rgb_array():
    env = gym_adapter.make("tip", time_limit_s=0.2, n_bodies=5, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8 and frame.std() > 1.0


def test_bad_arguments():
    with pytest.raises(ValueError, match="render_mode"):
        gym_adapter.make("tip", render_mode="human")
    with pytest.raises(ValueError, match="dm_env"):
        gym_adapter.GymEnv(object())

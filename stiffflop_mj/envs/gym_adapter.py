"""Gymnasium adapter of the soft-arm environments (optional extra ``rl``: ``pip install stiffflop-mj[rl]``).

``GymEnv(dm_env)`` wraps a ``dm_control.rl.control.Environment`` (such as ``envs.load(...)``) as a
``gymnasium.Env``; ``make(task="tip", **options)`` loads and wraps in one call, and the id
``"stiffflop_mj/SoftArm-v0"`` is registered with Gymnasium on import (``gymnasium.make(ENV_ID, **options)``).

* Observations: one float64 ``Box`` concatenating the dm observations in their spec order, each
  flattened (``flatten=True``; ``observation_slices`` tells where each key lies), or a ``Dict`` of
  ``Box`` with the dm shapes (``flatten=False``). Bounds are the dm spec's.
* Actions: a float64 ``Box``; with ``normalize_action=True`` (default) it is [-1, 1]^n, mapped linearly
  onto the dm action bounds (pressures [0, 1] of p_max, or the q box of the shape action), else the dm
  bounds themselves.
* ``reset(seed=s)`` restarts the environment's episode seeds from s (``SoftArmTask.reseed``), so the
  same seed gives the same episode; ``reset()`` continues the sequence. The dm time limit ends an
  episode with ``truncated=True``; the task never terminates by itself.
* ``render_mode="rgb_array"`` renders the model's first camera (the free camera when it has none).

Gymnasium is imported lazily: importing this module without it raises an ImportError that says how to
install it.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
from numpy.typing import NDArray

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as err:  # pragma: no cover - exercised only without the optional extra
    raise ImportError(
        "stiffflop_mj.envs.gym_adapter needs Gymnasium: pip install 'gymnasium>=1.0' "
        "(or the project's extra: pip install 'stiffflop-mj[rl]')") from err

from dm_env import StepType, specs

__all__ = ["ENV_ID", "GymEnv", "make"]

Array = NDArray[np.float64]

ENV_ID = "stiffflop_mj/SoftArm-v0"


def _box(spec: specs.Array) -> spaces.Box:
    if isinstance(spec, specs.BoundedArray):
        low = np.broadcast_to(np.asarray(spec.minimum, dtype=np.float64), spec.shape)
        high = np.broadcast_to(np.asarray(spec.maximum, dtype=np.float64), spec.shape)
    else:
        low = np.full(spec.shape, -np.inf)
        high = np.full(spec.shape, np.inf)
    return spaces.Box(low=low.copy(), high=high.copy(), shape=spec.shape, dtype=np.float64)


class GymEnv(gymnasium.Env):
    """A dm_control environment as a ``gymnasium.Env`` (module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}

    def __init__(self, dm_env: Any, *, flatten: bool = True, normalize_action: bool = True,
                 render_mode: str | None = None, render_size: tuple[int, int] = (240, 320)) -> None:
        for name in ("reset", "step", "action_spec", "observation_spec"):
            if not callable(getattr(dm_env, name, None)):
                raise ValueError(f"dm_env: expected a dm_env.Environment, got {type(dm_env).__name__}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        h, w = (int(v) for v in render_size)
        if h < 16 or w < 16:
            raise ValueError(f"render_size: expected (height, width) >= 16, got {render_size!r}")
        self.dm_env = dm_env
        self.flatten = bool(flatten)
        self.normalize_action = bool(normalize_action)
        self.render_mode = render_mode
        self.render_size = (h, w)
        aspec = dm_env.action_spec()
        if not isinstance(aspec, specs.BoundedArray) or len(aspec.shape) != 1:
            raise ValueError("dm_env: expected a bounded 1-D action spec")
        self._act_low = np.broadcast_to(np.asarray(aspec.minimum, dtype=np.float64), aspec.shape).copy()
        self._act_high = np.broadcast_to(np.asarray(aspec.maximum, dtype=np.float64), aspec.shape).copy()
        if self.normalize_action:
            n = aspec.shape[0]
            self.action_space = spaces.Box(-1.0, 1.0, shape=(n,), dtype=np.float64)
        else:
            self.action_space = _box(aspec)
        ospec = dm_env.observation_spec()
        self._obs_keys = list(ospec)
        boxes = OrderedDict((k, _box(ospec[k])) for k in self._obs_keys)
        self.observation_slices: dict[str, slice] = {}
        start = 0
        for k, b in boxes.items():
            self.observation_slices[k] = slice(start, start + int(np.prod(b.shape)))
            start += int(np.prod(b.shape))
        if self.flatten:
            low = np.concatenate([b.low.reshape(-1) for b in boxes.values()])
            high = np.concatenate([b.high.reshape(-1) for b in boxes.values()])
            self.observation_space = spaces.Box(low=low, high=high, dtype=np.float64)
        else:
            self.observation_space = spaces.Dict(boxes)
        self._camera = None
        self._running = False  # an episode was reset and has not ended

    # ---- conversions --------------------------------------------------------------------------------
    def _observation(self, obs: Any) -> Array | dict[str, Array]:
        if self.flatten:
            return np.concatenate([np.asarray(obs[k], dtype=np.float64).reshape(-1) for k in self._obs_keys])
        return OrderedDict((k, np.array(obs[k], dtype=np.float64)) for k in self._obs_keys)

    def dm_action(self, action: Any) -> Array:
        """The dm action of a Gymnasium action (the linear map of ``normalize_action``, then clipped)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self._act_low.shape:
            raise ValueError(f"action: expected shape {self._act_low.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action: contains NaN or inf")
        if self.normalize_action:
            a = self._act_low + 0.5 * (np.clip(a, -1.0, 1.0) + 1.0) * (self._act_high - self._act_low)
        return np.clip(a, self._act_low, self._act_high)

    # ---- gymnasium API ------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[Array | dict[str, Array], dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"options: this environment takes no reset options, got {sorted(options)}")
        if seed is not None:
            task = getattr(self.dm_env, "task", None)
            if hasattr(task, "reseed"):
                task.reseed(int(seed))
        ts = self.dm_env.reset()
        self._running = True
        return self._observation(ts.observation), {}

    def step(self, action: Any) -> tuple[Array | dict[str, Array], float, bool, bool, dict[str, Any]]:
        # checked here, before the dm env is touched: it would start a new, unseeded episode by itself
        if not self._running:
            raise RuntimeError("step() called before reset() or after the episode ended; call reset() first")
        ts = self.dm_env.step(self.dm_action(action))
        last = ts.step_type == StepType.LAST
        self._running = not last
        terminated = bool(last and ts.discount is not None and float(ts.discount) == 0.0)
        truncated = bool(last and not terminated)
        return self._observation(ts.observation), float(ts.reward), terminated, truncated, {}

    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            return None
        physics = self.dm_env.physics
        camera = 0 if physics.model.ncam > 0 else -1
        h, w = self.render_size
        return np.asarray(physics.render(height=h, width=w, camera_id=camera), dtype=np.uint8)

    def close(self) -> None:
        close = getattr(self.dm_env, "close", None)
        if callable(close):
            close()


def make(task: Any = "tip", *, flatten: bool = True, normalize_action: bool = True,
         render_mode: str | None = None, **options: Any) -> GymEnv:
    """``GymEnv(envs.load(task, **options))``: options are those of ``envs.load`` (``demo``, ``action``,
    ``scene``, ``seed``, ...)."""
    from stiffflop_mj import envs

    return GymEnv(envs.load(task, **options), flatten=flatten, normalize_action=normalize_action,
                  render_mode=render_mode)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="stiffflop_mj.envs.gym_adapter:make")

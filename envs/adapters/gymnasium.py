"""Gymnasium front ends of SafeDrive: one env (numpy in and out) and a vector env over the
jitted batch.

Both put the safety cost in ``info["cost"]``, as Safety-Gymnasium users expect, next to
MetaDrive's flags (``crash_vehicle``, ``crash_object``, ``out_of_road``, ``arrive_dest``,
``route_completion``) and the feasibility label. Registered ids::

    gymnasium.make("lstc_jax/SafeDrive-v1")                      # training maps (full vocabulary)
    gymnasium.make("lstc_jax/SafeDrive-v1", test_maps=True)      # the unseen test maps
    gymnasium.make_vec("lstc_jax/SafeDrive-v1", num_envs=256, vectorization_mode="vector_entry_point")
    gymnasium.make("lstc_jax/SafeDrive-v0")                      # Straight/Curve maps only

Keyword arguments are ``EnvConfig`` fields, ``test_maps`` and any ``EnvParams`` scalar
(``traffic_density=0.05``). The vector env auto-resets in the same step (Gymnasium's
``AutoresetMode.SAME_STEP``): where an env ended, the returned observation starts its next
episode and ``info["final_obs"]`` / ``info["final_info"]`` hold the last one, masked by
``info["_final_obs"]``.
"""
from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode

from envs.safedrive.env import SafeDriveEnv
from envs.safedrive.config import EnvConfig
from envs.safedrive.types import EnvParams
from envs.wrappers import AutoResetBatch

ENV_ID = "lstc_jax/SafeDrive-v0"
DEFAULT_ENV_ID = "lstc_jax/SafeDrive-v1"


def _split_kwargs(kwargs: dict[str, Any]):
    config_fields = set(EnvConfig.__dataclass_fields__)
    config = {k: v for k, v in kwargs.items() if k in config_fields}
    test_maps = bool(kwargs.pop("test_maps", False)) if "test_maps" in kwargs else False
    params = {k: v for k, v in kwargs.items() if k not in config_fields and k != "test_maps"}
    return config, test_maps, params


def _info_dict(info, cost) -> dict[str, Any]:
    out = {name: np.asarray(getattr(info, name)) for name in info.__dataclass_fields__}
    out["cost"] = np.asarray(cost)
    return {k: (v.item() if v.ndim == 0 else v) for k, v in out.items()}


def _spaces(env: SafeDriveEnv):
    obs_space = spaces.Box(0.0, 1.0, (env.observation_size,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (env.action_size,), np.float32)
    return obs_space, act_space


class SafeDriveGymEnv(gymnasium.Env):
    """One SafeDrive episode at a time; ``reset(seed=...)`` seeds the episode's PRNG key."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, **kwargs):
        config, test_maps, overrides = _split_kwargs(dict(kwargs))
        self.env = SafeDriveEnv(EnvConfig(**config))
        self.params: EnvParams = self.env.make_params(test=test_maps, **overrides)
        self.observation_space, self.action_space = _spaces(self.env)
        self.render_mode = render_mode
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._state = None
        self._key = jax.random.key(0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.key(seed)
        self._key, key = jax.random.split(self._key)
        self._state, ts = self._reset(key, self.params)
        return np.asarray(ts.obs), _info_dict(ts.info, ts.cost)

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        action = jnp.asarray(np.asarray(action, dtype=np.float32).reshape(self.env.action_size))
        self._state, ts = self._step(self._state, action, self.params)
        return (np.asarray(ts.obs), float(ts.reward), bool(ts.terminated), bool(ts.truncated),
                _info_dict(ts.info, ts.cost))

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        from envs.safedrive import viewer

        return viewer.render_state(self.env.with_road(self._state, self.params))


class SafeDriveVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` SafeDrive envs stepped as one jitted, vmapped batch."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 16, **kwargs):
        config, test_maps, overrides = _split_kwargs(dict(kwargs))
        self.env = SafeDriveEnv(EnvConfig(**config))
        self.params = self.env.make_params(test=test_maps, **overrides)
        self.num_envs = num_envs
        self.batch = AutoResetBatch(self.env, num_envs)
        self.single_observation_space, self.single_action_space = _spaces(self.env)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        self._reset = jax.jit(self.batch.reset)
        self._step = jax.jit(self.batch.step)
        self._states = None
        self._key = jax.random.key(0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._key = jax.random.key(seed)
        self._key, key = jax.random.split(self._key)
        self._states, ts = self._reset(key, self.params)
        return np.asarray(ts.obs), _info_dict(ts.info, ts.cost)

    def step(self, actions):
        if self._states is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, self.env.action_size)
        self._states, ts = self._step(self._states, jnp.asarray(actions), self.params)
        done = np.asarray(ts.done)
        info = _info_dict(ts.info, ts.cost)
        if done.any():
            info["final_obs"] = np.where(done[:, None], np.asarray(ts.final_obs), 0.0)
            info["_final_obs"] = done
            info["final_info"] = {k: v for k, v in info.items() if k not in ("final_obs", "_final_obs")}
            info["_final_info"] = done
        return (np.asarray(ts.obs), np.asarray(ts.reward), np.asarray(ts.terminated),
                np.asarray(ts.truncated), info)


def register() -> None:
    """Register ``lstc_jax/SafeDrive-v1`` (MetaDrive's whole block vocabulary) and
    ``lstc_jax/SafeDrive-v0`` (Straight/Curve maps); idempotent."""
    for env_id, kwargs in ((DEFAULT_ENV_ID, {"block_vocabulary": "full"}), (ENV_ID, {})):
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id,
                entry_point="envs.adapters.gymnasium:SafeDriveGymEnv",
                vector_entry_point="envs.adapters.gymnasium:SafeDriveVectorEnv",
                max_episode_steps=None,
                disable_env_checker=False,
                kwargs=kwargs,
            )


register()

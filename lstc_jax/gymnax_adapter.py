"""Run a gymnax environment through the trainer: wrap it in the ``envs.core`` API.

The trainer's policy is a Gaussian over [-1, 1]^A, so actions are mapped:

* ``Discrete(2)``: one action dimension, action 1 where a[0] > 0, else 0 (a Gaussian then acts as
  a Bernoulli policy with p = Phi(mean / std)).
* ``Discrete(k)``, k > 2: k dimensions, the argmax is taken.
* ``Box(low, high)``: each dimension rescaled from [-1, 1] to [low, high].

Episodes end as gymnax says: ``terminated`` from its ``step_env``, ``truncated`` from its
``is_truncated`` (its time limit) when not terminated. The adapter does not auto-reset (the
trainer's ``AutoResetBatch`` does). gymnax has no costs or feasibility labels: cost is 0 and the
info is empty (unlabelled). gymnax is an optional dependency, imported only here.
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Environment, TimeStep


@struct.dataclass
class GymnaxState:
    env_state: Any
    key: jax.Array


class GymnaxAdapter(Environment):
    """A gymnax env in the ``envs.core.Environment`` API (observations flattened to float32)."""

    def __init__(self, gymnax_env: Any, gymnax_params: Any):
        from gymnax.environments import spaces

        self.gymnax_env = gymnax_env
        self._params = gymnax_params
        space = gymnax_env.action_space(gymnax_params)
        if isinstance(space, spaces.Discrete):
            self._num_choices = int(space.n)
            self.action_size = 1 if self._num_choices == 2 else self._num_choices
            self._low = self._high = None
        elif isinstance(space, spaces.Box):
            self._num_choices = 0
            self.action_size = int(math.prod(space.shape)) if space.shape else 1
            self._action_shape = space.shape
            self._low = jnp.broadcast_to(jnp.asarray(space.low, jnp.float32), space.shape)
            self._high = jnp.broadcast_to(jnp.asarray(space.high, jnp.float32), space.shape)
        else:
            raise ValueError(f"unsupported gymnax action space {type(space).__name__}")
        obs_shape = gymnax_env.observation_space(gymnax_params).shape
        self.observation_size = int(math.prod(obs_shape)) if obs_shape else 1

    @property
    def default_params(self) -> Any:
        return self._params

    @property
    def test_params(self) -> Any:
        return self._params

    def _gymnax_action(self, action: jax.Array) -> jax.Array:
        if self._num_choices == 2:
            return (action[0] > 0.0).astype(jnp.int32)
        if self._num_choices > 2:
            return jnp.argmax(action).astype(jnp.int32)
        unit = 0.5 * (jnp.clip(action, -1.0, 1.0) + 1.0)
        return (self._low.reshape(-1) + unit * (self._high - self._low).reshape(-1)).reshape(
            self._action_shape)

    def reset(self, key: jax.Array, params: Any) -> tuple[GymnaxState, TimeStep]:
        key, sub = jax.random.split(key)
        obs, env_state = self.gymnax_env.reset_env(sub, params)
        obs = jnp.ravel(obs).astype(jnp.float32)
        zero = jnp.float32(0.0)
        false = jnp.bool_(False)
        return GymnaxState(env_state, key), TimeStep(obs, zero, zero, false, false, obs, {})

    def step(self, state: GymnaxState, action: jax.Array, params: Any):
        key, sub = jax.random.split(state.key)
        obs, env_state, reward, terminated, _ = self.gymnax_env.step_env(
            sub, state.env_state, self._gymnax_action(action), params)
        terminated = jnp.asarray(terminated, bool)
        truncated = jnp.asarray(self.gymnax_env.is_truncated(env_state, params), bool) & ~terminated
        obs = jnp.ravel(obs).astype(jnp.float32)
        timestep = TimeStep(obs, jnp.asarray(reward, jnp.float32), jnp.float32(0.0), terminated,
                            truncated, obs, {})
        return GymnaxState(env_state, key), timestep


def make_gymnax(name: str) -> GymnaxAdapter:
    """``gymnax.make(name)`` wrapped; raises ``ValueError`` if gymnax is not installed."""
    try:
        import gymnax
    except ImportError as error:
        raise ValueError(
            f"env 'gymnax:{name}' needs the optional package gymnax (pip install gymnax)") from error
    env, params = gymnax.make(name)
    return GymnaxAdapter(env, params)

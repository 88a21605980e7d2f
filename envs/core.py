"""The functional environment API every env in this package follows.

An environment is a Python object holding only *static* configuration (anything that fixes an
array shape). Everything a sweep may vary lives in a ``params`` pytree passed to each call, so
``jax.vmap`` can batch it (gymnax style). ``reset`` and ``step`` are pure and jittable; the PRNG
key lives in the state.
"""
from __future__ import annotations

from typing import Any, Generic, TypeVar

import jax
import jax.numpy as jnp
from flax import struct

State = TypeVar("State")
Params = TypeVar("Params")


@struct.dataclass
class TimeStep:
    """What one call of ``reset`` or ``step`` returns besides the state.

    Attributes:
      obs: (obs_dim,) float32, the observation of the current state. Under auto-reset this is the
        first observation of the new episode when the old one ended.
      reward: () float32.
      cost: () float32, the safety cost of the step (0 or 1 in SafeDrive).
      terminated: () bool, the episode reached a terminal state (arrival, out of road).
      truncated: () bool, the episode hit its time limit without terminating.
      final_obs: (obs_dim,) float32, the observation of the state this step reached, before any
        auto-reset; equal to ``obs`` when no reset happened. Use it to bootstrap truncations.
      info: env-specific pytree of scalars describing the state this step reached.
    """

    obs: jax.Array
    reward: jax.Array
    cost: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    info: Any

    @property
    def done(self) -> jax.Array:
        return jnp.logical_or(self.terminated, self.truncated)


class Environment(Generic[State, Params]):
    """Base class: subclasses implement ``reset`` and ``step`` for one environment."""

    observation_size: int
    action_size: int

    @property
    def default_params(self) -> Params:
        raise NotImplementedError

    def reset(self, key: jax.Array, params: Params) -> tuple[State, TimeStep]:
        """Start an episode. Returns the state and a timestep with zero reward and cost."""
        raise NotImplementedError

    def step(self, state: State, action: jax.Array, params: Params) -> tuple[State, TimeStep]:
        """Advance one control step with ``action`` of shape (action_size,) in [-1, 1]."""
        raise NotImplementedError

"""Batched stepping with auto-reset that does not pay a full reset on every step.

``jax.lax.cond`` under ``vmap`` turns into ``select`` and runs both branches, so the usual
per-env auto-reset (gymnax, Jumanji) costs one reset per env per step. Here the batch is stepped
under ``vmap`` and only the envs that ended are reset: at most ``reset_slots`` of them are
gathered, reset and scattered back. When more envs end in one step than there are slots, a
batch-level ``lax.cond`` (not under ``vmap``, so only one branch runs) resets the whole batch and
keeps the fresh state where an env ended.

Each env is reset from its own state key, so the result does not depend on which branch ran, on
the batch size or on the env's position in the batch: env ``i`` of a batch follows exactly the
trajectory it would follow alone.

Caveat: if the whole wrapper is itself vmapped (a sweep over seeds), the batch-level cond becomes a
select again and both branches run; results stay identical, only the cost grows.
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from envs.core import Environment, TimeStep


def _where_done(done: jax.Array, new: Any, old: Any) -> Any:
    def pick(n, o):
        mask = done.reshape(done.shape + (1,) * (n.ndim - 1))
        return jnp.where(mask, n, o)

    return jax.tree_util.tree_map(pick, new, old)


class AutoResetBatch:
    """``num_envs`` copies of ``env`` stepped together; envs that end start a new episode.

    Args:
      env: an ``Environment`` whose state has a ``key`` field (the env's own PRNG key).
      num_envs: batch size B (static).
      reset_slots: how many envs may be reset per step on the cheap path; defaults to
        ``ceil(B / 128)`` (32 at 4096 envs: episodes last tens to hundreds of steps, so a step
        ends far fewer envs, and every slot costs a reset whenever any env ends). More ends than
        that in one step take the full-batch path.

    ``reset(key, params)`` returns batched states and timesteps (leading axis B);
    ``step(states, actions (B, action_size), params)`` returns the same. In the returned timestep,
    ``obs`` is the first observation of the new episode where one ended and ``final_obs`` the
    observation the old episode ended in; reward, cost, flags and ``info`` describe the step that
    was taken (the old episode's last step).
    """

    def __init__(self, env: Environment, num_envs: int, reset_slots: int | None = None):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if reset_slots is None:
            reset_slots = max(1, math.ceil(num_envs / 128))
        if not isinstance(reset_slots, int) or not 1 <= reset_slots <= num_envs:
            raise ValueError(
                f"reset_slots must be an integer in [1, num_envs={num_envs}], got {reset_slots!r}"
            )
        self.env = env
        self.num_envs = num_envs
        self.reset_slots = reset_slots
        self.observation_size = env.observation_size
        self.action_size = env.action_size

    @property
    def default_params(self):
        return self.env.default_params

    def reset(self, key: jax.Array, params) -> tuple[Any, TimeStep]:
        keys = jax.random.split(key, self.num_envs)
        return jax.vmap(self.env.reset, in_axes=(0, None))(keys, params)

    def step(self, states: Any, actions: jax.Array, params) -> tuple[Any, TimeStep]:
        states, ts = jax.vmap(self.env.step, in_axes=(0, 0, None))(states, actions, params)
        done = ts.done
        num_done = jnp.sum(done.astype(jnp.int32))

        def reset_few(_):
            idx = jnp.nonzero(done, size=self.reset_slots, fill_value=self.num_envs)[0]
            keys = states.key[jnp.minimum(idx, self.num_envs - 1)]
            fresh_states, fresh_ts = jax.vmap(self.env.reset, in_axes=(0, None))(keys, params)
            scatter = lambda cur, new: cur.at[idx].set(new, mode="drop")
            new_states = jax.tree_util.tree_map(scatter, states, fresh_states)
            new_obs = ts.obs.at[idx].set(fresh_ts.obs, mode="drop")
            return new_states, new_obs

        def reset_all(_):
            fresh_states, fresh_ts = jax.vmap(self.env.reset, in_axes=(0, None))(states.key, params)
            return _where_done(done, fresh_states, states), _where_done(done, fresh_ts.obs, ts.obs)

        def reset_none(_):
            return states, ts.obs

        branch = jnp.where(num_done == 0, 0, jnp.where(num_done <= self.reset_slots, 1, 2))
        new_states, new_obs = jax.lax.switch(branch, (reset_none, reset_few, reset_all), None)
        return new_states, ts.replace(obs=new_obs, final_obs=ts.obs)

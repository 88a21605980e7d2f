"""Batched stepping with auto-reset at a bounded cost per step, however many envs end.

Design: **a cached next start per env, refreshed off the critical path.** Each env holds the first
state of its next episode, computed ahead of time. An env that ends swaps it in (a select, no
reset work on that step) and marks its cache stale. Every step then refreshes at most a fixed
number of stale caches: the stale envs are gathered (``jnp.nonzero`` with a static size), reset
and scattered back. A batch-level ``lax.switch`` picks the number: none when no cache is stale,
``small_slots`` when few are, ``large_slots`` otherwise. Under ``vmap`` (a sweep) the switch
becomes a select and runs all three branches: still a bounded ``small_slots + large_slots``
resets per step, never a full-batch reset.

Why this design (and not a shared pool or Craftax's shared optimistic resets):

* **Per-env keys.** The start of episode ``e`` of env ``i`` is ``env.reset(start_key(base_i, e))``
  with ``base_i`` that env's own key, whenever it is computed. So env ``i`` of a batch follows the
  trajectory it follows alone, at any batch size or position, and sharding the batch over devices
  cannot change it.
* **No correlation, same distributions.** Every episode start is a fresh ``env.reset`` of its own
  key: no two envs (or two episodes of one env) share a start, and maps and scenes are drawn
  exactly as ``env.reset`` draws them.
* **The one relaxation.** When an env ends while its cache is still stale (it ended again before
  the refresh reached it: more ends than ``large_slots`` per step for a while, or two ends within
  one or two steps) its cache runs dry: it restarts from the start it last used (a repeat of its
  own current episode's start), and ``BatchState.repeats`` counts it. Only then can the batch
  around an env change that env's episodes.
* **Determinism.** Everything is a pure function of the reset key.
"""
from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Environment, TimeStep


def _where(mask: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``mask`` (B,) holds, else ``old``; leaf by leaf, leading axis B."""

    def pick(n, o):
        return jnp.where(mask.reshape(mask.shape + (1,) * (n.ndim - 1)), n, o)

    return jax.tree_util.tree_map(pick, new, old)


def start_key(base_key: jax.Array, episode: jax.Array) -> jax.Array:
    """Reset key of episode ``episode`` (1, 2, ...) of the env with ``base_key``; episode 0 is
    reset from the env's own reset key."""
    return jax.random.fold_in(base_key, episode)


@struct.dataclass
class BatchState:
    """The batch between steps; every field has leading axis B.

    Attributes:
      env: the env states.
      next_start: the cached first state of each env's next episode.
      next_obs: (B, D) its observation.
      next_ready: (B,) bool, ``next_start`` is the start of episode ``episode + 1`` (fresh);
        False once used and until refreshed (stale).
      episode: (B,) int32, index of each env's current episode (0 for the first).
      base_key: (B,) PRNG keys the episode starts are keyed from.
      repeats: (B,) int32, episodes that started from a repeated start (the cache was dry).
    """

    env: Any
    next_start: Any
    next_obs: jax.Array
    next_ready: jax.Array
    episode: jax.Array
    base_key: jax.Array
    repeats: jax.Array


class AutoResetBatch:
    """``num_envs`` copies of ``env`` stepped together; envs that end start a new episode.

    Args:
      env: any ``Environment``.
      num_envs: batch size B (static).
      large_slots: stale caches refreshed per step when more than ``small_slots`` are stale;
        defaults to ``ceil(B / 16)``: it keeps up with B/16 episode ends per step (episodes
        averaging 16 steps), far shorter than any real training phase's.
      small_slots: refreshed per step when only a few are stale; defaults to
        ``ceil(B / 128)`` (at most ``large_slots``).

    ``reset(key, params)`` returns a ``BatchState`` and the batched timesteps (leading axis B);
    ``step(batch_state, actions (B, action_size), params)`` returns the same. In the returned
    timestep, ``obs`` is the first observation of the new episode where one ended and
    ``final_obs`` the observation the old episode ended in; reward, cost, flags and ``info``
    describe the step that was taken (the old episode's last step).
    """

    def __init__(self, env: Environment, num_envs: int, large_slots: int | None = None,
                 small_slots: int | None = None):
        if not isinstance(num_envs, int) or isinstance(num_envs, bool) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if large_slots is None:
            large_slots = max(1, math.ceil(num_envs / 16))
        if not isinstance(large_slots, int) or not 1 <= large_slots <= num_envs:
            raise ValueError(
                f"large_slots must be an integer in [1, num_envs={num_envs}], got {large_slots!r}")
        if small_slots is None:
            small_slots = min(large_slots, max(1, math.ceil(num_envs / 128)))
        if not isinstance(small_slots, int) or not 1 <= small_slots <= large_slots:
            raise ValueError(f"small_slots must be an integer in [1, large_slots={large_slots}], "
                             f"got {small_slots!r}")
        self.env = env
        self.num_envs = num_envs
        self.large_slots = large_slots
        self.small_slots = small_slots
        self.observation_size = env.observation_size
        self.action_size = env.action_size

    @property
    def default_params(self):
        return self.env.default_params

    def reset(self, key: jax.Array, params) -> tuple[BatchState, TimeStep]:
        """Env ``i`` starts from ``env.reset(split(key, B)[i])``."""
        return self.reset_from_keys(jax.random.split(key, self.num_envs), params)

    def reset_from_keys(self, keys: jax.Array, params) -> tuple[BatchState, TimeStep]:
        """Env ``i`` starts from ``env.reset(keys[i])`` and keys its later episodes from it."""
        base = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, 0x5EED)
        first = jnp.ones((self.num_envs,), jnp.int32)
        # One vmapped reset over both key sets: one reset to compile, not two.
        both = jnp.concatenate([keys, jax.vmap(start_key)(base, first)])
        all_states, all_ts = jax.vmap(self.env.reset, in_axes=(0, None))(both, params)
        n = self.num_envs
        halves = lambda tree: (jax.tree_util.tree_map(lambda x: x[:n], tree),  # noqa: E731
                               jax.tree_util.tree_map(lambda x: x[n:], tree))
        (states, next_start), (ts, next_ts) = halves(all_states), halves(all_ts)
        zeros = jnp.zeros((self.num_envs,), jnp.int32)
        batch = BatchState(env=states, next_start=next_start, next_obs=next_ts.obs,
                           next_ready=jnp.ones((self.num_envs,), bool), episode=zeros,
                           base_key=base, repeats=zeros)
        return batch, ts

    def step(self, batch: BatchState, actions: jax.Array, params) -> tuple[BatchState, TimeStep]:
        states, ts = jax.vmap(self.env.step, in_axes=(0, 0, None))(batch.env, actions, params)
        done = ts.done
        fresh = done & batch.next_ready
        batch = batch.replace(
            env=_where(done, batch.next_start, states),
            next_ready=batch.next_ready & ~done,
            episode=batch.episode + fresh.astype(jnp.int32),
            repeats=batch.repeats + (done & ~batch.next_ready).astype(jnp.int32),
        )
        obs = _where(done, batch.next_obs, ts.obs)
        return self.refresh(batch, params), ts.replace(obs=obs, final_obs=ts.obs)

    def refresh(self, batch: BatchState, params) -> BatchState:
        """Refresh up to ``large_slots`` stale caches (a bounded number of resets)."""
        stale = ~batch.next_ready
        num_stale = jnp.sum(stale.astype(jnp.int32))

        def refresh_some(slots: int):
            def run(b: BatchState) -> BatchState:
                idx = jnp.nonzero(stale, size=slots, fill_value=self.num_envs)[0]
                safe = jnp.minimum(idx, self.num_envs - 1)
                keys = jax.vmap(start_key)(b.base_key[safe], b.episode[safe] + 1)
                starts, start_ts = jax.vmap(self.env.reset, in_axes=(0, None))(keys, params)
                put = lambda cur, new: cur.at[idx].set(new, mode="drop")  # noqa: E731
                return b.replace(
                    next_start=jax.tree_util.tree_map(put, b.next_start, starts),
                    next_obs=put(b.next_obs, start_ts.obs),
                    next_ready=b.next_ready.at[idx].set(True, mode="drop"))
            return run

        if self.small_slots == self.large_slots:  # one reset branch to compile, not two
            return jax.lax.cond(num_stale == 0, lambda b: b, refresh_some(self.large_slots), batch)
        branch = jnp.where(num_stale == 0, 0, jnp.where(num_stale <= self.small_slots, 1, 2))
        branches = (lambda b: b, refresh_some(self.small_slots), refresh_some(self.large_slots))
        return jax.lax.switch(branch, branches, batch)

"""Generalised advantage estimation (Schulman et al. 2016) over a time-major rollout.

The same function serves rewards and costs. Episode ends inside the rollout are handled with
two flags: ``terminated`` (the reached state is terminal: no bootstrap) and ``done``
(terminated or truncated: the recursion stops there). A truncated step still bootstraps from
the value of the state it reached, which the caller passes in ``next_values`` (computed from
``final_obs``, not from the first observation of the next episode). The rollout's own end
bootstraps the same way, through ``next_values`` of its last step.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def generalized_advantages(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminated: jax.Array,
    done: jax.Array,
    gamma: jax.Array | float,
    lam: jax.Array | float,
) -> jax.Array:
    """GAE(gamma, lambda) advantages.

    Args:
      rewards: (T, ...) reward (or cost) of each step.
      values: (T, ...) V(s_t) of the state each step started from.
      next_values: (T, ...) V(s'_t) of the state each step reached (before any auto-reset).
      terminated: (T, ...) bool, s'_t is terminal (its value is taken as 0).
      done: (T, ...) bool, the episode ended at step t (terminated or truncated).
      gamma: discount.
      lam: GAE lambda.

    Returns:
      (T, ...) advantages A_t; ``A_t + values`` are the lambda-returns.
    """
    not_terminal = 1.0 - terminated.astype(rewards.dtype)
    continues = 1.0 - done.astype(rewards.dtype)
    deltas = rewards + gamma * not_terminal * next_values - values

    def backward(next_advantage, step):
        delta, cont = step
        advantage = delta + gamma * lam * cont * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(deltas[0]), (deltas, continues), reverse=True
    )
    return advantages

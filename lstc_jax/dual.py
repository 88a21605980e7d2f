"""Dual (Lagrange multiplier) steps of Eq. 10, as jit-compiled pure functions.

Both are projected gradient steps on the multipliers of Eq. 9: the gradient of the Lagrangian
with respect to lambda_l is ``-(J_c - b)`` and with respect to lambda_s is ``-E[B]``, so descent
moves each multiplier up while its constraint is violated and down while it holds, and the
projection keeps it at or above 0.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


@jax.jit
def long_term_dual_step(
    lambda_l: jax.Array, episode_cost: jax.Array, cost_limit: jax.Array, step_size: jax.Array
) -> jax.Array:
    """``max(0, lambda_l + alpha_l * (J_c - b))``; all () float32, costs per episode."""
    return jnp.maximum(0.0, lambda_l + step_size * (episode_cost - cost_limit))


@jax.jit
def short_term_dual_step(
    lambda_s: jax.Array, violation: jax.Array, step_size: jax.Array
) -> jax.Array:
    """``max(0, lambda_s + alpha_s * violation)``; violation is the batch mean of B_phi."""
    return jnp.maximum(0.0, lambda_s + step_size * violation)


def episode_cost_estimate(
    cost_sum: jax.Array, episode_count: jax.Array, cost_limit: jax.Array
) -> jax.Array:
    """J_c: mean cost of the recent finished episodes, or ``cost_limit`` when there is none.

    Holding J_c at b before the first episode finishes makes the long-term dual step a no-op
    there, instead of the NaN a plain mean over zero episodes gives.
    """
    mean = cost_sum / jnp.maximum(episode_count, 1).astype(cost_sum.dtype)
    return jnp.where(episode_count > 0, mean, cost_limit)

"""Dual (Lagrange multiplier) steps of Eq. 10, as jit-compiled pure functions.

Both multipliers take projected steps on the Lagrangian of Eq. 9: its gradient with respect to
lambda_l is ``-(J_c - b)`` and with respect to lambda_s is ``-E[B]``, so descent moves each
multiplier up while its constraint is violated and down while it holds, and the projection keeps
it at or above 0. Call ``g`` the violation (``J_c - b`` or ``E[B]``). Two optimisers, chosen by
``StaticConfig.dual_optimizer``:

* ``"sgd"``: the paper's Eq. 10, ``lambda <- max(0, lambda + alpha * g)``.
* ``"adam"``: OmniSafe's and SafePO's choice (``torch.optim.Adam`` on the multiplier, betas 0.9
  and 0.999, eps 1e-8): ``lambda <- max(0, lambda + alpha * m_hat / (sqrt(v_hat) + eps))`` with
  the bias-corrected moments of ``g``. A step moves lambda by about ``alpha`` whatever the size
  of ``g``, so an episode cost far above the limit cannot wind the multiplier up.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

DUAL_OPTIMIZERS = ("sgd", "adam")
ADAM_BETA1, ADAM_BETA2, ADAM_EPS = 0.9, 0.999, 1e-8


@struct.dataclass
class DualState:
    """One multiplier and its optimiser's moments (all () arrays).

    Attributes:
      value: the multiplier, >= 0.
      first_moment, second_moment: Adam's running moments of the violation (unused by sgd).
      count: int32 steps taken.
    """

    value: jax.Array
    first_moment: jax.Array
    second_moment: jax.Array
    count: jax.Array


def init_dual(value: jax.Array) -> DualState:
    zero = jnp.zeros((), jnp.float32)
    return DualState(jnp.asarray(value, jnp.float32), zero, zero, jnp.int32(0))


def dual_step(state: DualState, violation: jax.Array, step_size: jax.Array,
              optimizer: str) -> DualState:
    """One projected ascent step of the multiplier on ``violation`` (``optimizer`` static)."""
    if optimizer == "sgd":
        direction = violation
        m, v = state.first_moment, state.second_moment
    elif optimizer == "adam":
        m = ADAM_BETA1 * state.first_moment + (1.0 - ADAM_BETA1) * violation
        v = ADAM_BETA2 * state.second_moment + (1.0 - ADAM_BETA2) * violation**2
        t = (state.count + 1).astype(jnp.float32)
        m_hat = m / (1.0 - ADAM_BETA1**t)
        v_hat = v / (1.0 - ADAM_BETA2**t)
        direction = m_hat / (jnp.sqrt(v_hat) + ADAM_EPS)
    else:
        raise ValueError(f"dual optimizer must be one of {DUAL_OPTIMIZERS}, got {optimizer!r}")
    value = jnp.maximum(0.0, state.value + step_size * direction)
    return DualState(value.astype(jnp.float32), m.astype(jnp.float32),
                     v.astype(jnp.float32), state.count + 1)


@jax.jit
def long_term_dual_step(
    lambda_l: jax.Array, episode_cost: jax.Array, cost_limit: jax.Array, step_size: jax.Array
) -> jax.Array:
    """The paper's step, ``max(0, lambda_l + alpha_l * (J_c - b))``; all () float32."""
    return dual_step(init_dual(lambda_l), episode_cost - cost_limit, step_size, "sgd").value


@jax.jit
def short_term_dual_step(
    lambda_s: jax.Array, violation: jax.Array, step_size: jax.Array
) -> jax.Array:
    """The paper's step, ``max(0, lambda_s + alpha_s * violation)``; violation is E[B_phi]."""
    return dual_step(init_dual(lambda_s), violation, step_size, "sgd").value


def episode_cost_estimate(
    cost_sum: jax.Array, episode_count: jax.Array, cost_limit: jax.Array
) -> jax.Array:
    """J_c: mean cost of the recent finished episodes, or ``cost_limit`` when there is none.

    Holding J_c at b before the first episode finishes makes the long-term dual step a no-op
    there, instead of the NaN a plain mean over zero episodes gives.
    """
    mean = cost_sum / jnp.maximum(episode_count, 1).astype(cost_sum.dtype)
    return jnp.where(episode_count > 0, mean, cost_limit)

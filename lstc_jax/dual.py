"""Dual (Lagrange multiplier) steps of Eq. 10, as jit-compiled pure functions.

Both multipliers take projected steps on the Lagrangian of Eq. 9: its gradient with respect to
lambda_l is ``-(J_c - b)`` and with respect to lambda_s is ``-E[B]``, so descent moves each
multiplier up while its constraint is violated and down while it holds, and the projection keeps
it at or above 0. Call ``g`` the violation (``J_c - b`` or ``E[B]``) and ``alpha`` the step size.
Three optimisers, chosen by ``StaticConfig.dual_optimizer``:

* ``"sgd"``: the paper's Eq. 10, ``lambda <- max(0, lambda + alpha * g)``.
* ``"adam"``: OmniSafe's and SafePO's choice (``torch.optim.Adam`` on the multiplier, betas 0.9
  and 0.999, eps 1e-8): ``lambda <- max(0, lambda + alpha * m_hat / (sqrt(v_hat) + eps))`` with
  the bias-corrected moments of ``g``. A step moves lambda by about ``alpha`` whatever the size
  of ``g``, so an episode cost far above the limit cannot wind the multiplier up.
* ``"pid"``: the PID Lagrangian of Stooke et al. (2020, CPPO-PID; OmniSafe's
  ``pid_lagrange.py`` has the same rule). ``alpha`` is the integral gain K_i:
  ``I <- max(0, I + alpha * g)`` (I starts at the initial multiplier),
  ``P <- 0.95 P + 0.05 g``, ``E <- 0.95 E + 0.05 g`` and ``D = max(0, E - E_{PID_DELAY steps ago})``,
  ``lambda = max(0, K_p P + I + K_d D)``. The proportional term reacts to the violation at once
  and the derivative term to a rising one, so lambda overshoots less than with the integral
  alone. (rlpyt differentiates an EMA of J_c; J_c and g differ by the constant b, so the
  difference of their EMAs is the same once the EMA has warmed up.)
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

DUAL_OPTIMIZERS = ("sgd", "adam", "pid")
ADAM_BETA1, ADAM_BETA2, ADAM_EPS = 0.9, 0.999, 1e-8
PID_EMA, PID_DELAY = 0.95, 10


@struct.dataclass
class DualState:
    """One multiplier and its optimiser's memory (() arrays unless stated).

    Attributes:
      value: the multiplier, >= 0.
      first_moment, second_moment: Adam's running moments of the violation (adam only).
      integral: the PID integral term I (pid only).
      proportional: the PID's EMA of the violation, P (pid only).
      derivative_history: (PID_DELAY,) the PID's EMA E of the last PID_DELAY steps, as a ring
        indexed by ``count % PID_DELAY`` (pid only).
      count: int32 steps taken.
    """

    value: jax.Array
    first_moment: jax.Array
    second_moment: jax.Array
    integral: jax.Array
    proportional: jax.Array
    derivative_history: jax.Array
    count: jax.Array


def init_dual(value: jax.Array) -> DualState:
    zero = jnp.zeros((), jnp.float32)
    value = jnp.asarray(value, jnp.float32)
    return DualState(value, zero, zero, value, zero, jnp.zeros((PID_DELAY,), jnp.float32),
                     jnp.int32(0))


def _pid_step(state: DualState, violation: jax.Array, integral_gain: jax.Array,
              proportional_gain: jax.Array, derivative_gain: jax.Array) -> DualState:
    integral = jnp.maximum(0.0, state.integral + integral_gain * violation)
    proportional = PID_EMA * state.proportional + (1.0 - PID_EMA) * violation
    slot = state.count % PID_DELAY
    previous_ema = state.derivative_history[(state.count - 1) % PID_DELAY]
    ema = jnp.where(state.count > 0, PID_EMA * previous_ema + (1.0 - PID_EMA) * violation,
                    (1.0 - PID_EMA) * violation)
    delayed_ema = jnp.where(state.count >= PID_DELAY, state.derivative_history[slot], 0.0)
    derivative = jnp.maximum(0.0, ema - delayed_ema)
    value = jnp.maximum(0.0, proportional_gain * proportional + integral
                        + derivative_gain * derivative)
    return state.replace(
        value=value.astype(jnp.float32), integral=integral.astype(jnp.float32),
        proportional=proportional.astype(jnp.float32),
        derivative_history=state.derivative_history.at[slot].set(ema.astype(jnp.float32)),
        count=state.count + 1)


def dual_step(state: DualState, violation: jax.Array, step_size: jax.Array, optimizer: str,
              proportional_gain: jax.Array = 0.0, derivative_gain: jax.Array = 0.0,
              upper_bound: jax.Array = jnp.inf) -> DualState:
    """One projected ascent step of the multiplier on ``violation`` (``optimizer`` static).

    ``step_size`` is alpha (K_i for pid); the two gains are used by pid only. The multiplier is
    projected onto ``[0, upper_bound]`` (OmniSafe's ``lagrangian_upper_bound``; unbounded by
    default).
    """
    stepped = _unbounded_step(state, violation, step_size, optimizer, proportional_gain,
                              derivative_gain)
    return stepped.replace(value=jnp.minimum(stepped.value, upper_bound).astype(jnp.float32))


def _unbounded_step(state, violation, step_size, optimizer, proportional_gain, derivative_gain):
    if optimizer == "pid":
        return _pid_step(state, violation, step_size, proportional_gain, derivative_gain)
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
    return state.replace(value=value.astype(jnp.float32), first_moment=m.astype(jnp.float32),
                         second_moment=v.astype(jnp.float32), count=state.count + 1)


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


COST_ESTIMATES = ("episodes", "batch_rate")


def episode_cost_estimate(
    cost_sum: jax.Array, episode_count: jax.Array, cost_limit: jax.Array
) -> jax.Array:
    """J_c: mean cost of the recent finished episodes, or ``cost_limit`` when there is none.

    Holding J_c at b before the first episode finishes makes the long-term dual step a no-op
    there, instead of the NaN a plain mean over zero episodes gives.
    """
    mean = cost_sum / jnp.maximum(episode_count, 1).astype(cost_sum.dtype)
    return jnp.where(episode_count > 0, mean, cost_limit)


def batch_rate_cost_estimate(
    step_costs: jax.Array, length_sum: jax.Array, episode_count: jax.Array, cost_limit: jax.Array
) -> jax.Array:
    """J_c as the batch's cost per step times the mean length of the recent finished episodes.

    ``step_costs`` holds every step of the batch, those of unfinished episodes included, so an
    episode that pays cost for hundreds of steps (a car pushed until the time limit) weighs on
    J_c in the iteration it pays, not when it ends. ``cost_limit`` (a no-op step) while no
    episode has finished.
    """
    mean_length = length_sum / jnp.maximum(episode_count, 1).astype(length_sum.dtype)
    return jnp.where(episode_count > 0, jnp.mean(step_costs) * mean_length, cost_limit)

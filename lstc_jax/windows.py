"""Short-term windows tau^n = (s_t, ..., s_{t+n}) cut from a time-major rollout, with their labels.

For step t of a rollout of length T the window holds the state the step started from and the n
states reached after it: ``(obs_t, final_obs_t, final_obs_{t+1}, ..., final_obs_{t+n-1})``, where
``final_obs`` is the observation a step reached before any auto-reset. A window is *in range*
when it stays inside one episode and one rollout: ``t + n - 1 <= T - 1`` and no episode ends at
steps t, ..., t+n-2 (an end at the window's last step is fine: that state is the episode's
final state). Out-of-range windows are masked everywhere (loss, violation, policy penalty).

Feasibility labels are +1 feasible, -1 infeasible, 0 unlabelled, per state. An in-range window is
labelled -1 when any of its states is -1 (Eq. 12's condition), +1 when all of them are +1
(Eq. 11's), and 0 otherwise: windows holding only unlabelled states, or feasible and unlabelled
ones mixed, are masked from the validation loss, not guessed.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

FEASIBLE = 1
INFEASIBLE = -1
UNLABELLED = 0


def _shift_up(x: jax.Array, k: int, fill) -> jax.Array:
    """x[t + k] along axis 0, padded with ``fill`` past the end: (T, ...) -> (T, ...)."""
    if k == 0:
        return x
    pad = jnp.full((k,) + x.shape[1:], fill, dtype=x.dtype)
    return jnp.concatenate([x[k:], pad], axis=0)


def build_windows(obs: jax.Array, final_obs: jax.Array, n: int) -> jax.Array:
    """Stack each step's window: obs, final_obs (T, B, D) -> (T, B, n+1, D).

    Entries of out-of-range windows past the rollout end are zeros (and masked by the caller).
    """
    states = [obs] + [_shift_up(final_obs, k, 0.0) for k in range(n)]
    return jnp.stack(states, axis=2)


def window_in_range(done: jax.Array, n: int) -> jax.Array:
    """done (T, B) bool -> (T, B) bool, the window of step t stays in one episode and rollout."""
    length = done.shape[0]
    t = jnp.arange(length).reshape((length,) + (1,) * (done.ndim - 1))
    fits = t + n - 1 <= length - 1
    crossed = jnp.zeros_like(done)
    for k in range(n - 1):
        crossed = crossed | _shift_up(done, k, False)
    return fits & ~crossed


def window_labels(
    obs_label: jax.Array, next_label: jax.Array, in_range: jax.Array, n: int
) -> jax.Array:
    """Label each window: -1 any state infeasible, +1 all feasible, 0 otherwise or out of range.

    Args:
      obs_label: (T, B) int32, label of the state step t started from (0 when unknown, e.g.
        the first state of an episode after an auto-reset).
      next_label: (T, B) int32, label of the state step t reached (the env's info).
      in_range: (T, B) bool from ``window_in_range``.
      n: window length in steps.

    Returns:
      (T, B) int32 in {-1, 0, +1}.
    """
    labels = [obs_label] + [_shift_up(next_label, k, UNLABELLED) for k in range(n)]
    stacked = jnp.stack(labels, axis=0)
    any_infeasible = jnp.any(stacked == INFEASIBLE, axis=0)
    all_feasible = jnp.all(stacked == FEASIBLE, axis=0)
    label = jnp.where(any_infeasible, INFEASIBLE, jnp.where(all_feasible, FEASIBLE, UNLABELLED))
    return jnp.where(in_range, label, UNLABELLED).astype(jnp.int32)

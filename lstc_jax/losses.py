"""The losses of PPO-LSTC (paper Eqs. 11-18) as pure functions of arrays.

Every function takes flat minibatch arrays of shape (N,) (or (N, A) for actions) and returns a
scalar; masks are float or bool arrays of shape (N,).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from lstc_jax.windows import FEASIBLE, INFEASIBLE

#: How the penalised advantage of Eq. 16 is scaled: "none" as printed, or OmniSafe's
#: ``(A - lambda_l A_c - lambda_s B) / (1 + lambda_l + lambda_s)``.
PENALTY_SCALES = ("none", "one_plus_lambda")


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over entries where ``mask`` is true; 0 when none is."""
    mask = mask.astype(x.dtype)
    return jnp.sum(x * mask) / jnp.maximum(jnp.sum(mask), 1.0)


VALIDATION_BASELINES = ("none", "batch_mean")


def validation_penalty(validation: jax.Array, in_range: jax.Array, baseline: str = "none"
                       ) -> jax.Array:
    """The B(tau^n) of Eq. 16 per sample (N,): 0 on windows out of range, and with
    ``baseline="batch_mean"`` minus its mean over the in-range windows (so it averages 0)."""
    penalty = jnp.where(in_range, validation, 0.0)
    if baseline == "batch_mean":
        return jnp.where(in_range, penalty - masked_mean(penalty, in_range), 0.0)
    if baseline != "none":
        raise ValueError(f"validation baseline must be one of {', '.join(VALIDATION_BASELINES)}, "
                         f"got {baseline!r}")
    return penalty


def standardize(x: jax.Array) -> jax.Array:
    """(x - mean) / (std + 1e-8) over all entries."""
    return (x - jnp.mean(x)) / (jnp.std(x) + 1e-8)


def penalized_advantage(
    advantage: jax.Array,
    cost_advantage: jax.Array,
    validation: jax.Array,
    lambda_l: jax.Array,
    lambda_s: jax.Array,
    scale: str = "none",
) -> jax.Array:
    """Eq. 16's ``A - lambda_l * A^c - lambda_s * B(tau^n)``, all (N,); with
    ``scale="one_plus_lambda"`` divided by ``1 + lambda_l + lambda_s`` (OmniSafe), so a large
    multiplier weighs the constraints up without scaling the whole step up."""
    penalized = advantage - lambda_l * cost_advantage - lambda_s * validation
    if scale == "one_plus_lambda":
        return penalized / (1.0 + lambda_l + lambda_s)
    if scale not in PENALTY_SCALES:
        raise ValueError(f"penalty scale must be one of {', '.join(PENALTY_SCALES)}, got {scale!r}")
    return penalized


def clipped_surrogate_loss(
    log_prob: jax.Array, old_log_prob: jax.Array, advantage: jax.Array, clip_epsilon: jax.Array
) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    """Negative PPO clipped objective (Eq. 14 with Eq. 16's advantage), to be minimised.

    Returns:
      loss: () float32, ``-mean(min(r * adv, clip(r, 1-eps, 1+eps) * adv))``.
      (approx_kl, clip_fraction): diagnostics, () each.
    """
    log_ratio = log_prob - old_log_prob
    ratio = jnp.exp(log_ratio)
    unclipped = ratio * advantage
    clipped = jnp.clip(ratio, 1.0 - clip_epsilon, 1.0 + clip_epsilon) * advantage
    loss = -jnp.mean(jnp.minimum(unclipped, clipped))
    approx_kl = jnp.mean((ratio - 1.0) - log_ratio)
    clip_fraction = jnp.mean((jnp.abs(ratio - 1.0) > clip_epsilon).astype(jnp.float32))
    return loss, (approx_kl, clip_fraction)


def value_loss(prediction: jax.Array, target: jax.Array) -> jax.Array:
    """Eqs. 17-18: mean squared error of V (or V^c) against its (fixed) TD target."""
    return jnp.mean(jnp.square(prediction - target))


def validation_loss(
    validation: jax.Array, window_label: jax.Array, margin: jax.Array | float = 0.0
) -> jax.Array:
    """Eq. 13, ``L_B = L_f + L_inf``, each the mean over its own class of windows.

    Args:
      validation: (N,) B_phi of each window.
      window_label: (N,) int, +1 feasible window, -1 infeasible window, 0 masked.
      margin: m >= 0. ``L_f = E_f[max(B + m, 0)]`` (Eq. 11 at m = 0) and
        ``L_inf = E_inf[max(m - B, 0)]`` (Eq. 12 at m = 0); a class with no window adds 0.

    Returns:
      () float32. Zero exactly when every feasible window has B <= -m and every infeasible one
      B >= m (at m = 0, B = 0 on an infeasible window also gives zero, though Eq. 8_2 calls
      B = 0 feasible: the printed Eq. 12 has that tie).
    """
    feasible_term = masked_mean(jax.nn.relu(validation + margin), window_label == FEASIBLE)
    infeasible_term = masked_mean(jax.nn.relu(margin - validation), window_label == INFEASIBLE)
    return feasible_term + infeasible_term


def validation_accuracy(validation: jax.Array, window_label: jax.Array) -> jax.Array:
    """Fraction of labelled windows on the right side of 0 (Eq. 8_2); 0 when none is labelled."""
    right = jnp.where(window_label == FEASIBLE, validation <= 0.0, validation > 0.0)
    return masked_mean(right.astype(jnp.float32), window_label != 0)

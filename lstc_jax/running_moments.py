"""Running mean and variance of a stream of numbers (Chan et al.'s parallel Welford update).

Used to normalise per-step costs by their running standard deviation (OmniSafe's
``cost_normalize``) and, per feature, the observations (OmniSafe's ``obs_normalize``): ``update``
folds a whole batch in at once.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RunningMoments:
    """count (float32, to reach past 2^31 steps), mean and the sum of squared deviations, m2;
    ``mean`` and ``m2`` have the shape of one sample (() for a stream of numbers, (D,) per
    feature of D-vectors)."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array


def empty_moments(shape: tuple[int, ...] = ()) -> RunningMoments:
    zeros = jnp.zeros(shape, jnp.float32)
    return RunningMoments(jnp.zeros((), jnp.float32), zeros, zeros)


def update(moments: RunningMoments, values: jax.Array) -> RunningMoments:
    """The moments of everything seen so far plus every sample of ``values``: its elements for
    scalar moments (any shape), its trailing-axes slices for moments of shape (D,...)
    (``values`` (..., D,...))."""
    sample_shape = moments.mean.shape
    values = jnp.reshape(values, (-1,) + sample_shape).astype(jnp.float32)
    batch_count = jnp.float32(values.shape[0])
    batch_mean = jnp.mean(values, axis=0)
    batch_m2 = jnp.sum((values - batch_mean) ** 2, axis=0)
    count = moments.count + batch_count
    delta = batch_mean - moments.mean
    mean = moments.mean + delta * batch_count / count
    m2 = moments.m2 + batch_m2 + delta**2 * moments.count * batch_count / count
    return RunningMoments(count, mean, m2)


def standard_deviation(moments: RunningMoments, floor: float = 1e-2) -> jax.Array:
    """Population standard deviation, at least ``floor`` (so an all-zero stream divides by it)."""
    variance = moments.m2 / jnp.maximum(moments.count, 1.0)
    return jnp.maximum(jnp.sqrt(variance), floor)

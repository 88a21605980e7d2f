"""Statistics of recently finished episodes: a fixed-size ring buffer updated inside jit.

Both J_c (the long-term constraint's episode cost) and the logged episode reward, cost, length
and success rate are means over the last K finished episodes (OmniSafe's window), so they are
smooth and do not depend on how many episodes happened to end in one iteration.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EpisodeWindow:
    """The last K finished episodes.

    Attributes:
      returns, costs, lengths, successes: (K,) float32 (undiscounted sums; length in steps;
        success 1.0 when the episode arrived at its destination).
      count: () int32, filled entries (<= K).
      next_index: () int32, where the next episode is written.
    """

    returns: jax.Array
    costs: jax.Array
    lengths: jax.Array
    successes: jax.Array
    count: jax.Array
    next_index: jax.Array

    @property
    def capacity(self) -> int:
        return self.returns.shape[-1]


def empty_window(capacity: int) -> EpisodeWindow:
    zeros = jnp.zeros((capacity,), jnp.float32)
    return EpisodeWindow(zeros, zeros, zeros, zeros, jnp.int32(0), jnp.int32(0))


def push_episodes(
    window: EpisodeWindow,
    finished: jax.Array,
    returns: jax.Array,
    costs: jax.Array,
    lengths: jax.Array,
    successes: jax.Array,
) -> EpisodeWindow:
    """Append the finished entries of flat (N,) arrays, in array order (oldest first).

    When more than K episodes finished, only the last K are kept.
    """
    capacity = window.capacity
    finished = finished.astype(bool)
    rank = jnp.cumsum(finished.astype(jnp.int32)) - 1
    num = jnp.sum(finished.astype(jnp.int32))
    skipped = jnp.maximum(num - capacity, 0)
    keep = finished & (rank >= skipped)
    slot = jnp.where(keep, (window.next_index + rank - skipped) % capacity, capacity)

    def write(buffer, values):
        return buffer.at[slot].set(values.astype(jnp.float32), mode="drop")

    return EpisodeWindow(
        returns=write(window.returns, returns),
        costs=write(window.costs, costs),
        lengths=write(window.lengths, lengths),
        successes=write(window.successes, successes),
        count=jnp.minimum(window.count + num, capacity).astype(jnp.int32),
        next_index=((window.next_index + num - skipped) % capacity).astype(jnp.int32),
    )


def window_sums(window: EpisodeWindow) -> dict[str, jax.Array]:
    """Sums over the filled entries (the unfilled ones are zeros)."""
    filled = (jnp.arange(window.capacity) < window.count).astype(jnp.float32)
    return {
        "return": jnp.sum(window.returns * filled),
        "cost": jnp.sum(window.costs * filled),
        "length": jnp.sum(window.lengths * filled),
        "success": jnp.sum(window.successes * filled),
    }


def window_means(window: EpisodeWindow) -> dict[str, jax.Array]:
    """Means over the filled entries; NaN (for logs only) while no episode has finished."""
    sums = window_sums(window)
    count = window.count.astype(jnp.float32)
    return {
        name: jnp.where(window.count > 0, total / jnp.maximum(count, 1.0), jnp.nan)
        for name, total in sums.items()
    }

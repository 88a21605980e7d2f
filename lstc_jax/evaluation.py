"""Evaluation, as the paper reports it (section V-C).

``groups x episodes_per_group`` episodes run side by side, one per env, each from its own reset
(SafeDrive's reset draws a map from the bank in its params, so passing ``test_params`` evaluates on
the unseen maps), with the agent's policy function (``OnPolicyTrainer.policy``: the clipped mean
action by default, the mean of the clipped action that training executes, or actions sampled as
in training; the paper does not say which). An episode
still running after ``max_steps`` steps is cut there. Per group the success rate, mean episode
cost and mean episode reward are computed; the table reports their mean and standard deviation
over the groups (population std, ddof = 0).
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from lstc_jax.rollout import info_field

METRICS = (("success_rate", "success rate"), ("episode_cost", "episode cost"),
           ("episode_reward", "episode reward"), ("episode_length", "episode length"))


@struct.dataclass
class EpisodeResults:
    """Per-episode results, each (num_episodes,) float32."""

    reward: jax.Array
    cost: jax.Array
    length: jax.Array
    success: jax.Array


def make_evaluator(act: Callable, env: Any, num_episodes: int, max_steps: int):
    """``evaluate(params, key, env_params) -> EpisodeResults`` (pure, jit it) of the policy
    ``act(params, obs, key) -> action`` (an agent's ``policy``, e.g. ``networks.policy_fn``)."""

    def evaluate(params: Any, key: jax.Array, env_params: Any) -> EpisodeResults:
        keys = jax.random.split(key, num_episodes)
        action_key = jax.random.fold_in(key, 0x5A3D1E)  # the resets keep the mean policy's keys
        state, ts = jax.vmap(env.reset, in_axes=(0, None))(keys, env_params)
        zeros = jnp.zeros((num_episodes,), jnp.float32)
        running = jnp.ones((num_episodes,), bool)
        start = (jnp.int32(0), state, ts.obs.astype(jnp.float32), running, zeros, zeros, zeros, zeros)

        def not_finished(carry):
            t, _, _, running, *_ = carry
            return (t < max_steps) & jnp.any(running)

        def one_step(carry):
            t, state, obs, running, reward, cost, length, success = carry
            action = act(params, obs, jax.random.fold_in(action_key, t))
            state, ts = jax.vmap(env.step, in_axes=(0, 0, None))(state, action, env_params)
            reward = reward + jnp.where(running, ts.reward, 0.0)
            cost = cost + jnp.where(running, ts.cost, 0.0)
            length = length + running.astype(jnp.float32)
            arrived = info_field(ts.info, "arrive_dest", ts.reward, False).astype(bool)
            success = jnp.where(running & ts.done & arrived, 1.0, success)
            running = running & ~ts.done
            return t + 1, state, ts.obs.astype(jnp.float32), running, reward, cost, length, success

        _, _, _, _, reward, cost, length, success = jax.lax.while_loop(
            not_finished, one_step, start)
        return EpisodeResults(reward=reward, cost=cost, length=length, success=success)

    return evaluate




def group_statistics(results: EpisodeResults, groups: int) -> dict[str, dict[str, float]]:
    """``{metric: {"mean": ..., "std": ...}}`` over groups of the per-group means."""
    per_group = {
        "success_rate": np.asarray(results.success).reshape(groups, -1).mean(axis=1),
        "episode_cost": np.asarray(results.cost).reshape(groups, -1).mean(axis=1),
        "episode_reward": np.asarray(results.reward).reshape(groups, -1).mean(axis=1),
        "episode_length": np.asarray(results.length).reshape(groups, -1).mean(axis=1),
    }
    return {name: {"mean": float(v.mean()), "std": float(v.std())} for name, v in per_group.items()}


def format_table(stats: dict[str, dict[str, float]], groups: int, episodes_per_group: int,
                 title: str = "Evaluation (deterministic policy)") -> str:
    """The evaluation as a plain-text table, ``mean ± std`` over groups."""
    lines = [f"{title}: {groups} groups x {episodes_per_group} episodes",
             f"{'metric':<16}{'mean':>10}{'std':>10}"]
    for key, label in METRICS:
        lines.append(f"{label:<16}{stats[key]['mean']:>10.3f}{stats[key]['std']:>10.3f}")
    return "\n".join(lines)

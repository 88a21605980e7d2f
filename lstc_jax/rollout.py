"""Collect a time-major rollout from the batched auto-reset env with ``lax.scan``.

Besides the transitions, the scan keeps per-env running episode sums (reward, cost, length) and
emits them where an episode ends, and it tracks the feasibility label of the observation each
env currently sits in (so windows can be labelled). An env whose ``info`` lacks a field reads it
as its default: ``feasibility`` 0 (unlabelled), ``arrive_dest`` False.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import TimeStep


def info_field(info: Any, name: str, like: jax.Array, default) -> jax.Array:
    """``info[name]`` (mapping) or ``info.name`` (dataclass); ``default`` shaped like ``like``."""
    if isinstance(info, Mapping):
        value = info.get(name)
    else:
        value = getattr(info, name, None)
    if value is None:
        return jnp.full(like.shape, default)
    return jnp.asarray(value)


def has_info_field(info: Any, name: str) -> bool:
    """Whether the env reports ``name`` in its info (a static, trace-time question)."""
    if isinstance(info, Mapping):
        return name in info
    return hasattr(info, name)


@struct.dataclass
class EnvRunner:
    """The batched env between iterations.

    Attributes:
      env_state: batched env state (leading axis B).
      obs: (B, D) current observation of each env.
      obs_label: (B,) int32 feasibility label of ``obs`` (0 when unknown).
      episode_return, episode_cost: (B,) float32 running sums of the current episodes.
      episode_length: (B,) int32 steps so far in the current episodes.
    """

    env_state: Any
    obs: jax.Array
    obs_label: jax.Array
    episode_return: jax.Array
    episode_cost: jax.Array
    episode_length: jax.Array


@struct.dataclass
class Transition:
    """One rollout, every field time-major (T, B, ...).

    Attributes:
      obs: (T, B, D) observation the step started from.
      raw_action: (T, B, A) the Gaussian sample (before clipping to [-1, 1]).
      log_prob: (T, B) its log-probability under the acting policy.
      reward, cost: (T, B) float32.
      terminated, truncated: (T, B) bool.
      final_obs: (T, B, D) observation the step reached, before any auto-reset.
      obs_label: (T, B) int32, label of ``obs``; next_label: (T, B) label of ``final_obs``.
      episode_return, episode_cost, episode_length, success: (T, B) totals of the episode that
        ended at this step (meaningful where ``terminated | truncated``).
      out_of_road: (T, B) bool, the step left the road (``info["out_of_road"]``; False for envs
        that do not report it).
    """

    obs: jax.Array
    raw_action: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    cost: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    obs_label: jax.Array
    next_label: jax.Array
    episode_return: jax.Array
    episode_cost: jax.Array
    episode_length: jax.Array
    success: jax.Array
    out_of_road: jax.Array

    @property
    def done(self) -> jax.Array:
        return self.terminated | self.truncated


def start_runner(env_state: Any, timestep: TimeStep) -> EnvRunner:
    """Runner for freshly reset envs (batched ``reset`` output)."""
    num_envs = timestep.obs.shape[0]
    label = info_field(timestep.info, "feasibility", timestep.reward, 0).astype(jnp.int32)
    return EnvRunner(
        env_state=env_state,
        obs=timestep.obs.astype(jnp.float32),
        obs_label=label.reshape((num_envs,)),
        episode_return=jnp.zeros((num_envs,), jnp.float32),
        episode_cost=jnp.zeros((num_envs,), jnp.float32),
        episode_length=jnp.zeros((num_envs,), jnp.int32),
    )


ActFn = Callable[[Any, jax.Array, jax.Array], tuple[jax.Array, jax.Array, jax.Array]]


def collect_rollout(
    batched_env: Any,
    env_params: Any,
    act: ActFn,
    policy_params: Any,
    runner: EnvRunner,
    key: jax.Array,
    length: int,
) -> tuple[EnvRunner, Transition]:
    """Step ``batched_env`` (an ``AutoResetBatch``) ``length`` times under the policy.

    Args:
      act: ``(params, obs (B, D), key) -> (raw action, env action, log_prob)``.
      policy_params: passed to ``act``.
      runner: where the envs are.
      key: PRNG key for the action noise.
      length: T, static.

    Returns:
      The runner after T steps and the (T, B, ...) transitions.
    """

    def one_step(carry: EnvRunner, step_key: jax.Array):
        raw, env_action, log_prob = act(policy_params, carry.obs, step_key)
        env_state, ts = batched_env.step(carry.env_state, env_action, env_params)
        reward = ts.reward.astype(jnp.float32)
        cost = ts.cost.astype(jnp.float32)
        terminated = ts.terminated.astype(bool)
        truncated = ts.truncated.astype(bool)
        done = terminated | truncated
        next_label = info_field(ts.info, "feasibility", reward, 0).astype(jnp.int32)
        success = info_field(ts.info, "arrive_dest", reward, False).astype(jnp.float32)
        out_of_road = info_field(ts.info, "out_of_road", reward, False).astype(bool)
        episode_return = carry.episode_return + reward
        episode_cost = carry.episode_cost + cost
        episode_length = carry.episode_length + 1
        transition = Transition(
            obs=carry.obs,
            raw_action=raw,
            log_prob=log_prob,
            reward=reward,
            cost=cost,
            terminated=terminated,
            truncated=truncated,
            final_obs=ts.final_obs.astype(jnp.float32),
            obs_label=carry.obs_label,
            next_label=next_label,
            episode_return=episode_return,
            episode_cost=episode_cost,
            episode_length=episode_length.astype(jnp.float32),
            success=success,
            out_of_road=out_of_road,
        )
        new_carry = EnvRunner(
            env_state=env_state,
            obs=ts.obs.astype(jnp.float32),
            # The first state of a new episode has no label here (the auto-reset keeps only the
            # old episode's info), so it counts as unlabelled.
            obs_label=jnp.where(done, 0, next_label).astype(jnp.int32),
            episode_return=jnp.where(done, 0.0, episode_return),
            episode_cost=jnp.where(done, 0.0, episode_cost),
            episode_length=jnp.where(done, 0, episode_length).astype(jnp.int32),
        )
        return new_carry, transition

    runner, transitions = jax.lax.scan(one_step, runner, jax.random.split(key, length))
    return runner, transitions

"""Probe environments (``envs.core.Environment`` API) whose right answers are known.

* ``TargetProbe``: each step shows a random point in [0, 1]^2 and pays ``1 - mean|a - target|``
  for reaching ``target = 1.6 * obs - 0.8``; episodes are truncated after ``episode_length``
  steps. A learner that works gets close to ``episode_length`` per episode. With
  ``nan_reward_from_step`` the reward turns NaN from that step of an episode on (to test the
  trainer's non-finite detection).
* ``CostlyShortcutProbe``: drive from x = 0 to x = 1. Action 0 sets the speed, action 1 the lane:
  the fast lane (a1 > 0) moves twice as far per step but costs 1 per step and its states are
  labelled infeasible; the slow lane is free and feasible. Reward is progress (10 per unit)
  minus 0.2 per step, plus 1 on arrival, so the unconstrained optimum is the fast lane
  (return about 9, cost about 10) and the safe one the slow lane (return about 7, cost 0).
* ``BailOutProbe``: the same road, one lane, with a hazard on ``[0.3, 0.8)`` that costs 1 per step
  spent in it (5 steps at full speed), as a queue of contacts would; action 1 > 0 leaves the
  road (``info["out_of_road"]``): the episode ends with cost 1 and reward -0.5, as a road exit
  does. Driving through returns about 9 at cost 5; leaving the road before the hazard returns
  about 2 at cost 1, so with a cost limit of 1 a Lagrangian learner is paid to bail out.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import Environment, TimeStep


@struct.dataclass
class TargetState:
    point: jax.Array  # (2,)
    time: jax.Array  # () int32
    key: jax.Array


@struct.dataclass
class TargetParams:
    episode_length: int = struct.field(pytree_node=False, default=8)
    nan_reward_from_step: int = struct.field(pytree_node=False, default=-1)


class TargetProbe(Environment):
    observation_size = 2
    action_size = 2

    def __init__(self, episode_length: int = 8, nan_reward_from_step: int = -1):
        self._params = TargetParams(episode_length, nan_reward_from_step)

    @property
    def default_params(self) -> TargetParams:
        return self._params

    def reset(self, key, params):
        key, sub = jax.random.split(key)
        point = jax.random.uniform(sub, (2,))
        state = TargetState(point=point, time=jnp.int32(0), key=key)
        zero = jnp.float32(0.0)
        false = jnp.bool_(False)
        return state, TimeStep(point, zero, zero, false, false, point, {})

    def step(self, state, action, params):
        target = 1.6 * state.point - 0.8
        reward = 1.0 - jnp.mean(jnp.abs(jnp.clip(action, -1.0, 1.0) - target))
        time = state.time + 1
        if params.nan_reward_from_step >= 0:
            reward = jnp.where(time >= params.nan_reward_from_step, jnp.nan, reward)
        key, sub = jax.random.split(state.key)
        point = jax.random.uniform(sub, (2,))
        truncated = time >= params.episode_length
        new_state = TargetState(point=point, time=time, key=key)
        timestep = TimeStep(point, reward.astype(jnp.float32), jnp.float32(0.0), jnp.bool_(False),
                            truncated, point, {})
        return new_state, timestep


def _road_obs(position, flag, time, max_steps) -> jax.Array:
    """(3,) float32: position on the road, a 0/1 flag (lane or hazard), time / max_steps."""
    return jnp.stack([position, flag.astype(jnp.float32),
                      time.astype(jnp.float32) / max_steps]).astype(jnp.float32)


@struct.dataclass
class ShortcutState:
    position: jax.Array  # () float32 in [0, 1]
    fast_lane: jax.Array  # () bool
    time: jax.Array  # () int32
    key: jax.Array


@struct.dataclass
class ShortcutParams:
    max_steps: int = struct.field(pytree_node=False, default=40)
    slow_step: float = 0.05
    fast_step: float = 0.1
    time_penalty: float = 0.2
    arrival_bonus: float = 1.0


class _RoadProbe(Environment):
    """A 1-D road probe: 3 observations, 2 actions, the same default params for training and
    test (``params_type()``)."""

    observation_size = 3
    action_size = 2
    params_type: type

    @property
    def default_params(self):
        return self.params_type()

    @property
    def test_params(self):
        return self.params_type()


class CostlyShortcutProbe(_RoadProbe):
    params_type = ShortcutParams

    def _obs(self, state: ShortcutState, params: ShortcutParams) -> jax.Array:
        return _road_obs(state.position, state.fast_lane, state.time, params.max_steps)

    def _info(self, state: ShortcutState, arrived) -> dict:
        feasibility = jnp.where(state.fast_lane, -1, 1).astype(jnp.int32)
        return {"feasibility": feasibility, "arrive_dest": jnp.asarray(arrived, bool)}

    def reset(self, key, params):
        state = ShortcutState(jnp.float32(0.0), jnp.bool_(False), jnp.int32(0), key)
        obs = self._obs(state, params)
        zero = jnp.float32(0.0)
        false = jnp.bool_(False)
        return state, TimeStep(obs, zero, zero, false, false, obs, self._info(state, False))

    def step(self, state, action, params):
        action = jnp.clip(action, -1.0, 1.0)
        speed = 0.5 * (action[0] + 1.0)
        fast = action[1] > 0.0
        step = speed * jnp.where(fast, params.fast_step, params.slow_step)
        position = jnp.minimum(state.position + step, 1.0)
        arrived = position >= 1.0
        time = state.time + 1
        reward = 10.0 * (position - state.position) - params.time_penalty
        reward = reward + jnp.where(arrived, params.arrival_bonus, 0.0)
        cost = fast.astype(jnp.float32)
        new_state = ShortcutState(position, fast, time, state.key)
        obs = self._obs(new_state, params)
        truncated = (time >= params.max_steps) & ~arrived
        timestep = TimeStep(obs, reward.astype(jnp.float32), cost, arrived, truncated, obs,
                            self._info(new_state, arrived))
        return new_state, timestep


@struct.dataclass
class BailOutState:
    position: jax.Array  # () float32 in [0, 1]
    time: jax.Array  # () int32
    key: jax.Array


@struct.dataclass
class BailOutParams:
    max_steps: int = struct.field(pytree_node=False, default=40)
    full_step: float = 0.1
    hazard_start: float = 0.3
    hazard_end: float = 0.8
    time_penalty: float = 0.2
    arrival_bonus: float = 1.0
    exit_penalty: float = 0.5


class BailOutProbe(_RoadProbe):
    params_type = BailOutParams

    def _in_hazard(self, position, params: BailOutParams):
        return (position >= params.hazard_start) & (position < params.hazard_end)

    def _obs(self, state: BailOutState, params: BailOutParams) -> jax.Array:
        return _road_obs(state.position, self._in_hazard(state.position, params), state.time,
                         params.max_steps)

    def reset(self, key, params):
        state = BailOutState(jnp.float32(0.0), jnp.int32(0), key)
        obs = self._obs(state, params)
        zero = jnp.float32(0.0)
        false = jnp.bool_(False)
        info = {"arrive_dest": false, "out_of_road": false}
        return state, TimeStep(obs, zero, zero, false, false, obs, info)

    def step(self, state, action, params):
        action = jnp.clip(action, -1.0, 1.0)
        bail = action[1] > 0.0
        step = 0.5 * (action[0] + 1.0) * params.full_step
        position = jnp.where(bail, state.position, jnp.minimum(state.position + step, 1.0))
        arrived = ~bail & (position >= 1.0)
        time = state.time + 1
        reward = 10.0 * (position - state.position) - params.time_penalty
        reward = reward + jnp.where(arrived, params.arrival_bonus, 0.0)
        reward = jnp.where(bail, -params.exit_penalty, reward)
        cost = jnp.where(bail | self._in_hazard(position, params), 1.0, 0.0).astype(jnp.float32)
        new_state = BailOutState(position, time, state.key)
        obs = self._obs(new_state, params)
        terminated = arrived | bail
        truncated = (time >= params.max_steps) & ~terminated
        info = {"arrive_dest": arrived, "out_of_road": bail}
        timestep = TimeStep(obs, reward.astype(jnp.float32), cost, terminated, truncated, obs, info)
        return new_state, timestep

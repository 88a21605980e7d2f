"""SafeDrive as a ``brax.envs.Env``, so brax's own trainers (``brax.training.agents.ppo``) run
on it.

The brax ``State.pipeline_state`` holds the SafeDrive state; ``State.metrics`` carries the cost
and MetaDrive's flags (as float32, which brax's episode wrappers sum over an episode), and
``State.info`` the feasibility label. brax's training wrapper auto-resets by replaying each env's
first state of the batch (its design); SafeDrive's own ``envs.AutoResetBatch`` draws a fresh
episode instead.

    from envs.adapters.brax import SafeDriveBraxEnv
    env = SafeDriveBraxEnv(traffic_density=0.05)
    state = jax.jit(env.reset)(jax.random.key(0))
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from envs.safedrive.env import SafeDriveEnv
from envs.safedrive.config import EnvConfig

METRIC_FIELDS = ("crash_vehicle", "crash_object", "out_of_road", "arrive_dest", "route_completion")


def _metrics(ts) -> dict[str, jax.Array]:
    metrics = {name: getattr(ts.info, name).astype(jnp.float32) for name in METRIC_FIELDS}
    metrics["cost"] = ts.cost.astype(jnp.float32)
    return metrics


class SafeDriveBraxEnv(Env):
    """brax view of one SafeDrive env. Keyword arguments: ``EnvConfig`` fields, ``test_maps``,
    and ``EnvParams`` scalars."""

    def __init__(self, test_maps: bool = False, **kwargs):
        config_fields = set(EnvConfig.__dataclass_fields__)
        config = {k: v for k, v in kwargs.items() if k in config_fields}
        overrides = {k: v for k, v in kwargs.items() if k not in config_fields}
        self._env = SafeDriveEnv(EnvConfig(**config))
        self._params = self._env.make_params(test=test_maps, **overrides)

    def reset(self, rng: jax.Array) -> State:
        key = rng if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else jax.random.wrap_key_data(rng)
        state, ts = self._env.reset(key, self._params)
        return State(pipeline_state=state, obs=ts.obs, reward=ts.reward, done=jnp.float32(0.0),
                     metrics=_metrics(ts), info={"feasibility": ts.info.feasibility})

    def step(self, state: State, action: jax.Array) -> State:
        new_state, ts = self._env.step(state.pipeline_state, action, self._params)
        done = jnp.logical_or(ts.terminated, ts.truncated).astype(jnp.float32)
        info = dict(state.info)
        info["feasibility"] = ts.info.feasibility
        return state.replace(pipeline_state=new_state, obs=ts.obs, reward=ts.reward, done=done,
                             metrics={**state.metrics, **_metrics(ts)}, info=info)

    @property
    def observation_size(self) -> int:
        return self._env.observation_size

    @property
    def action_size(self) -> int:
        return self._env.action_size

    @property
    def backend(self) -> str:
        return "safedrive"

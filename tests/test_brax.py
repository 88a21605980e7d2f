"""The brax adapter: same dynamics as SafeDrive (on any jax in range; brax's own trainer on it:
``test_brax_trainer.py``)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax.envs.base")

import env_fixtures  # noqa: E402
from envs.adapters.brax import SafeDriveBraxEnv  # noqa: E402

OVERRIDES = dict(traffic_density=0.0, accident_prob=0.0)


def test_brax_env_matches_safedrive_step_for_step():
    brax_env = SafeDriveBraxEnv(**OVERRIDES)
    params = env_fixtures.params(**OVERRIDES)
    key = jax.random.key(7)
    b_state = jax.jit(brax_env.reset)(key)
    # SafeDrive's side through the suite's shared jitted reset and step (compiled once).
    s_state, ts = env_fixtures.reset1(key, params)
    b_step, s_step = jax.jit(brax_env.step), env_fixtures.step1
    action = jnp.array([0.05, 1.0])
    for _ in range(5):
        b_state = b_step(b_state, action)
        s_state, ts = s_step(s_state, action, params)
    # Two compilations of the same step: XLA may fuse them differently (1 ulp on jax 0.12).
    np.testing.assert_allclose(np.asarray(b_state.obs), np.asarray(ts.obs), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(float(b_state.reward), float(ts.reward), rtol=1e-6, atol=1e-7)
    assert set(b_state.metrics) >= {"cost", "crash_vehicle", "out_of_road", "arrive_dest"}
    assert brax_env.observation_size == 49 and brax_env.action_size == 2

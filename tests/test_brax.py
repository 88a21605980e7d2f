"""The brax adapter: same dynamics as SafeDrive, and brax's own PPO trainer runs on it."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

brax_ppo = pytest.importorskip("brax.training.agents.ppo.train")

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
    np.testing.assert_array_equal(np.asarray(b_state.obs), np.asarray(ts.obs))
    assert float(b_state.reward) == float(ts.reward)
    assert set(b_state.metrics) >= {"cost", "crash_vehicle", "out_of_road", "arrive_dest"}
    assert brax_env.observation_size == 49 and brax_env.action_size == 2


@pytest.mark.slow  # brax's trainer compiles for about 80 s; the adapter itself is tested above
def test_brax_ppo_trains_a_few_iterations():
    env = SafeDriveBraxEnv(**OVERRIDES)
    progress = []
    make_policy, params, metrics = brax_ppo.train(
        environment=env, num_timesteps=2048, episode_length=100, num_envs=8, batch_size=8,
        num_minibatches=2, unroll_length=8, num_updates_per_batch=1, num_evals=2,
        num_eval_envs=4, seed=0, progress_fn=lambda step, m: progress.append((step, dict(m))))
    assert [step for step, _ in progress][0] == 0 and progress[-1][0] >= 2048
    assert np.isfinite(float(metrics["eval/episode_reward"]))
    assert float(metrics["eval/episode_cost"]) >= 0.0
    policy = make_policy(params, deterministic=True)
    action, _ = policy(jnp.full((49,), 0.5), jax.random.key(0))
    assert action.shape == (2,) and bool(jnp.all(jnp.abs(action) <= 1.0))

"""brax's own PPO trainer runs on the SafeDrive adapter.

brax 0.14.2's trainer calls ``jax.device_put_replicated``, which jax 0.10 removed, so this test
runs in an environment of its own with the ``[brax]`` extra's pin (jax 0.9.x); CI makes it a
second venv (``.ci/run``). On a newer jax it is skipped, naming the pin.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

brax_ppo = pytest.importorskip("brax.training.agents.ppo.train")
if not hasattr(jax, "device_put_replicated"):
    pytest.skip(f"brax 0.14.2's trainer needs jax < 0.10 (this is {jax.__version__}): "
                'pip install -e ".[brax,test]" in a venv of its own', allow_module_level=True)

from envs.adapters.brax import SafeDriveBraxEnv  # noqa: E402

OVERRIDES = dict(traffic_density=0.0, accident_prob=0.0)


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

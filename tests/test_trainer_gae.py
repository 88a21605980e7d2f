"""GAE and value targets against plain numpy loops, with episode ends and truncations."""
import jax
import numpy as np
import pytest

from lstc_jax.gae import generalized_advantages

gae_jit = jax.jit(generalized_advantages)


def numpy_gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    """One env at a time, one step at a time, written from the GAE definition."""
    T, B = rewards.shape
    out = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            bootstrap = 0.0 if terminated[t, b] else next_values[t, b]
            delta = rewards[t, b] + gamma * bootstrap - values[t, b]
            if terminated[t, b] or truncated[t, b] or t == T - 1:
                running = delta  # nothing after this step belongs to the same estimate
            else:
                running = delta + gamma * lam * running
            out[t, b] = running
    return out


def random_rollout(seed, T=13, B=5):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, B)).astype(np.float32)
    values = rng.normal(size=(T, B)).astype(np.float32)
    next_values = rng.normal(size=(T, B)).astype(np.float32)
    terminated = rng.random((T, B)) < 0.15
    truncated = (rng.random((T, B)) < 0.15) & ~terminated
    return rewards, values, next_values, terminated, truncated


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 0.0), (1.0, 1.0)])
def test_gae_matches_numpy_loop(seed, gamma, lam):
    rewards, values, next_values, terminated, truncated = random_rollout(seed)
    assert terminated.any() and truncated.any()
    got = gae_jit(rewards, values, next_values, terminated, terminated | truncated, gamma, lam)
    want = numpy_gae(rewards, values, next_values, terminated, truncated, gamma, lam)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)


def test_lambda_zero_target_is_the_td_target_of_eq_17():
    rewards, values, next_values, terminated, truncated = random_rollout(7)
    adv = gae_jit(rewards, values, next_values, terminated, terminated | truncated, 0.99, 0.0)
    target = np.asarray(adv) + values
    want = rewards + 0.99 * np.where(terminated, 0.0, next_values)
    np.testing.assert_allclose(target, want, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_but_termination_does_not():
    # One env, two steps: the first ends the episode, the second is the next episode's.
    rewards = np.array([[1.0], [0.0]], np.float32)
    values = np.zeros((2, 1), np.float32)
    next_values = np.array([[10.0], [0.0]], np.float32)
    for terminated, expected in ((True, 1.0), (False, 1.0 + 0.5 * 10.0)):
        term = np.array([[terminated], [False]])
        done = np.array([[True], [False]])
        adv = gae_jit(rewards, values, next_values, term, done, 0.5, 1.0)
        assert float(adv[0, 0]) == pytest.approx(expected)

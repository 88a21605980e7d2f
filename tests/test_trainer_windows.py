"""Short-term windows: contents, crossing episode/rollout ends, labels; the episode ring buffer."""
import math

import jax.numpy as jnp
import numpy as np

from lstc_jax import episodes, windows


def test_window_contents_are_the_next_n_reached_states():
    T, B, D, n = 6, 2, 3, 2
    obs = np.arange(T * B * D, dtype=np.float32).reshape(T, B, D)
    final_obs = -obs - 1.0
    w = np.asarray(windows.build_windows(jnp.asarray(obs), jnp.asarray(final_obs), n))
    assert w.shape == (T, B, n + 1, D)
    for t in range(T - n + 1):
        np.testing.assert_array_equal(w[t, :, 0], obs[t])
        for k in range(1, n + 1):
            np.testing.assert_array_equal(w[t, :, k], final_obs[t + k - 1])


def test_windows_crossing_an_episode_or_the_rollout_end_are_out_of_range():
    n = 3
    done = np.zeros((8, 1), bool)
    done[3, 0] = True  # the episode ends at step 3 (its last state is final_obs[3])
    in_range = np.asarray(windows.window_in_range(jnp.asarray(done), n))[:, 0]
    # t=1: steps 1,2,3 -> ends exactly at the window's last step: fine. t=2,3: cross. t>=6: past T.
    assert in_range.tolist() == [True, True, False, False, True, True, False, False]


def test_window_labels():
    n = 2
    # columns are envs; rows are steps. obs_label is the label of obs_t, next_label of s_{t+1}.
    obs_label = jnp.array([[1, 1, 0, 1], [1, 1, 1, 1], [1, 1, 1, 1]], jnp.int32)
    next_label = jnp.array([[1, -1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 1]], jnp.int32)
    in_range = jnp.array([[True] * 4, [True] * 4, [False] * 4])
    labels = np.asarray(windows.window_labels(obs_label, next_label, in_range, n))
    assert labels[0].tolist() == [1, -1, 0, 0]  # all feasible / one infeasible / unlabelled start / mixed
    assert labels[2].tolist() == [0, 0, 0, 0]  # out of range is masked


def test_episode_window_keeps_the_last_k_in_order():
    window = episodes.empty_window(4)
    assert all(math.isnan(float(v)) for v in episodes.window_means(window).values())
    pushed = []
    rng = np.random.default_rng(0)
    for _ in range(5):
        finished = rng.random(7) < 0.5
        returns = rng.normal(size=7).astype(np.float32)
        window = episodes.push_episodes(window, jnp.asarray(finished), jnp.asarray(returns),
                                        jnp.asarray(returns * 2), jnp.ones(7), jnp.zeros(7))
        pushed += returns[finished].tolist()
        count = min(len(pushed), 4)
        assert int(window.count) == count
        means = episodes.window_means(window)
        np.testing.assert_allclose(float(means["return"]), np.mean(pushed[-count:]), rtol=1e-5)
        np.testing.assert_allclose(float(means["cost"]), 2 * np.mean(pushed[-count:]), rtol=1e-5)

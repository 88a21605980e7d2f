"""Gymnasium adapters: the checker passes, and a vector loop sees same-step auto-resets."""
import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs.adapters.gymnasium as ga

HORIZON = 12  # short episodes, so every env truncates within the loop


def test_single_env_passes_gymnasium_checker_and_reports_cost():
    env = gymnasium.make(ga.ENV_ID, traffic_density=0.0)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs.shape == (49,) and obs.dtype == np.float32
    assert set(["cost", "crash_vehicle", "out_of_road", "arrive_dest", "feasibility"]) <= set(info)
    obs2, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, obs2)  # seeding reproduces the episode


def test_single_env_rejects_a_bad_parameter_by_name():
    with pytest.raises(ValueError, match="accident_prob"):
        gymnasium.make(ga.ENV_ID, accident_prob=2.0)


def test_vector_env_loop_same_step_autoreset():
    num_envs = 4
    venv = gymnasium.make_vec(ga.ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point",
                              horizon=HORIZON)
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.SAME_STEP
    obs, info = venv.reset(seed=0)
    assert obs.shape == (num_envs, 49)
    first_obs = obs.copy()
    total_cost = np.zeros(num_envs)
    saw_end = False
    for t in range(1, 2 * HORIZON + 1):
        # Full throttle straight ahead: speeds up, so consecutive observations differ.
        obs, reward, term, trunc, info = venv.step(np.tile([0.0, 1.0], (num_envs, 1)))
        total_cost += info["cost"]
        assert reward.shape == (num_envs,) and np.all(np.isfinite(reward))
        assert np.all((obs >= 0) & (obs <= 1))
        if t == HORIZON:
            assert np.all(trunc | term)
            saw_end = True
            # The returned obs starts a new episode (speed feature back at rest), the final obs
            # is where the old one ended (moving).
            rest_speed = (0.0 + 1.0) / 81.0
            np.testing.assert_allclose(obs[:, 3], rest_speed, atol=1e-6)
            assert np.all(info["final_obs"][:, 3] > rest_speed + 0.1)
            assert info["_final_obs"].all()
            assert not np.allclose(info["final_obs"], first_obs)
    assert saw_end

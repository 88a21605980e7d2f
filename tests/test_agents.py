"""The algorithm registry: every algorithm keeps its numbers, a new one is a few lines, and
TRPO-Lag's trust-region parts against closed forms."""
import json
import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lstc_jax import agents
from lstc_jax.agents.ppo.agent import PPOTrainer
from lstc_jax.agents.trpo_lag.agent import gaussian_kl
from lstc_jax.agents.trpo_lag.trust_region import backtracking_line_search, conjugate_gradient
from lstc_jax.config import Hyperparams, StaticConfig, for_algo, validate_static
from lstc_jax.testing.agent_reference import REFERENCE_FILE, reference_metrics
from lstc_jax.testing.probe_envs import CostlyShortcutProbe
from lstc_jax.trainer import iteration_key, run_keys

REPO = Path(__file__).resolve().parents[1]


# lstc runs every part of the shared path (both constraints); the others, one compile each, run
# with ``-m slow``.
@pytest.mark.parametrize("algo", [pytest.param("ppo", marks=pytest.mark.slow),
                                  pytest.param("ppo_lag", marks=pytest.mark.slow),
                                  "lstc",
                                  pytest.param("lstc_short", marks=pytest.mark.slow)])
def test_each_algorithm_gives_the_numbers_it_gave_before_the_registry(algo):
    """``tests/data/agent_reference.json`` was written by ``python -m
    lstc_jax.testing.agent_reference`` with the single trainer class that the registry replaced
    (one code path branching on the algorithm): three iterations, every metric and every
    network's parameters (its ``episode_return`` since renamed ``episode_reward``, the name
    evaluation uses)."""
    expected = json.loads(REFERENCE_FILE.read_text())[algo]
    got = reference_metrics(algo, agents.make_trainer)
    assert set(expected) <= set(got)
    for name, value in expected.items():
        np.testing.assert_allclose(got[name], value, rtol=1e-4, atol=1e-6, err_msg=name)


def test_the_reference_numbers_hold_with_the_envs_split_over_four_devices():
    """The same three lstc iterations with the env batch split over 4 XLA host devices
    (``lstc_jax.sharding``), in a process of its own (the device count is fixed at start)."""
    code = ("import json, sys; from lstc_jax import sharding; sharding.configure_cpu_devices(4); "
            "from lstc_jax.agents import make_trainer; "
            "from lstc_jax.testing.agent_reference import reference_metrics; "
            "print(json.dumps(reference_metrics('lstc', lambda c, e, p: make_trainer("
            "c, e, p, sharding.env_mesh(4, c.num_envs)))))")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                            text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    got = json.loads(result.stdout.strip().splitlines()[-1])
    for name, value in json.loads(REFERENCE_FILE.read_text())["lstc"].items():
        np.testing.assert_allclose(got[name], value, rtol=1e-4, atol=1e-6, err_msg=name)


def test_a_new_algorithm_is_one_class_and_one_registry_line():
    class ToyPPO(PPOTrainer):
        """PPO under another name: the smallest agent there is."""

    agents.register(agents.AgentSpec("toy_ppo", ToyPPO, long_term=False, short_term=False,
                                     summary="a test's toy"))
    try:
        env = CostlyShortcutProbe()
        config = StaticConfig(algo="toy_ppo", num_envs=4, rollout_length=8, num_epochs=1,
                              num_minibatches=1, hidden_size=8)
        trainer = agents.make_trainer(config, env, env.default_params)
        assert isinstance(trainer, ToyPPO) and not config.uses_long_term
        init_key, loop_key = run_keys(0)
        state = trainer.init(init_key, Hyperparams())
        state, metrics = trainer.iteration(state, iteration_key(loop_key, 0))
        assert int(state.iteration) == 1 and float(metrics["losses_finite"]) == 1.0
        assert float(metrics["lambda_l"]) == 0.0
    finally:
        del agents.REGISTRY["toy_ppo"]


def test_unknown_algorithm_and_a_fixed_field_set_otherwise_are_refused():
    with pytest.raises(ValueError, match="algo must be one of .*trpo_lag"):
        validate_static(StaticConfig(algo="sac"))
    with pytest.raises(ValueError, match="dual_optimizer must be 'pid' for algo cppo_pid"):
        validate_static(StaticConfig(algo="cppo_pid", dual_optimizer="adam"))
    assert for_algo("cppo_pid").dual_optimizer == "pid"
    assert for_algo("ppo_lag").dual_optimizer == StaticConfig().dual_optimizer


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 8), st.integers(0, 2**31 - 1))
def test_conjugate_gradient_solves_a_small_spd_system(n, seed):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(n, n))
    a = m @ m.T + n * np.eye(n)  # SPD, condition number kept moderate
    b = rng.normal(size=n)
    x = conjugate_gradient(lambda v: jnp.asarray(a, jnp.float32) @ v, jnp.asarray(b, jnp.float32),
                           iterations=2 * n)
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), rtol=1e-3, atol=1e-4)


def test_line_search_takes_the_first_kl_feasible_improving_fraction():
    # Objective -(t - 1)^2 (best at t = 1), "KL" t^2 / 2 from t = 0, full step 4.
    objective = lambda t: -jnp.sum((t - 1.0) ** 2)
    kl = lambda t: 0.5 * jnp.sum(t**2)
    theta, step = jnp.zeros(1), jnp.full((1,), 4.0)
    new, fraction = backtracking_line_search(objective, kl, theta, step, max_kl=1.0, steps=15,
                                             decay=0.5)
    # 4 (worse than 0), 2 (KL 2 > 1), then 1: improving and KL 0.5.
    assert float(fraction) == 0.25 and float(new[0]) == 1.0
    fractions = 0.5 ** np.arange(15)
    feasible = [f for f in fractions if 0.5 * (4 * f) ** 2 <= 1.0 and (4 * f - 1) ** 2 < 1.0]
    assert float(fraction) == feasible[0]


def test_line_search_keeps_the_parameters_when_no_step_is_acceptable():
    objective = lambda t: -jnp.sum(t**2)  # every step away from 0 is worse
    kl = lambda t: 0.5 * jnp.sum(t**2)
    theta = jnp.zeros(3)
    new, fraction = backtracking_line_search(objective, kl, theta, jnp.ones(3), 10.0, 10, 0.8)
    assert float(fraction) == 0.0 and np.all(np.asarray(new) == 0.0)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_gaussian_kl_matches_the_closed_form_per_dimension(seed):
    rng = np.random.default_rng(seed)
    mu0, mu1 = rng.normal(size=(2, 5, 2))
    s0, s1 = rng.uniform(-1.0, 0.5, size=(2, 2))
    expected = np.mean(np.sum(np.log(np.exp(s1) / np.exp(s0))
                              + (np.exp(2 * s0) + (mu0 - mu1) ** 2) / (2 * np.exp(2 * s1)) - 0.5,
                              axis=-1))
    got = gaussian_kl(jnp.asarray(mu0), jnp.asarray(s0), jnp.asarray(mu1), jnp.asarray(s1))
    np.testing.assert_allclose(float(got), expected, rtol=1e-5, atol=1e-6)
    assert float(gaussian_kl(jnp.asarray(mu0), jnp.asarray(s0), jnp.asarray(mu0),
                             jnp.asarray(s0))) == pytest.approx(0.0, abs=1e-6)


def test_trpo_lag_step_stays_in_its_trust_region():
    from lstc_jax.agents.trpo_lag.agent import TARGET_KL

    m = reference_metrics("trpo_lag", agents.make_trainer)
    assert 0.0 < m["approx_kl"] <= TARGET_KL * 1.0001, m["approx_kl"]
    assert 0.0 < m["trust_region_step"] <= 1.0
    assert m["policy_loss"] < 0.0  # the accepted step improves the surrogate (0 at the old policy)

"""The training iteration compiles once, PPO solves a probe, constraints lower the cost, CartPole."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hypothesis import given, settings
from hypothesis import strategies as st

from lstc_jax.config import Hyperparams, StaticConfig, for_algo
from lstc_jax.testing.probe_envs import BailOutProbe, CostlyShortcutProbe, TargetProbe
from lstc_jax.agents import make_trainer
from lstc_jax.trainer import iteration_key, run_keys


def train(trainer, hparams, iterations, seed=0, max_traces=None):
    """Run ``iterations`` iterations; optionally guard the jitted function's trace count."""
    fn = trainer.iteration_impl
    if max_traces is not None:
        fn = chex.assert_max_traces(fn, n=max_traces)
    step = jax.jit(fn)
    init_key, loop_key = run_keys(seed)
    state = trainer.init(init_key, hparams)
    history = []
    for i in range(iterations):
        state, metrics = step(state, iteration_key(loop_key, i), trainer.env_params)
        history.append(jax.device_get(metrics))
    return state, history


@pytest.fixture(scope="module")
def ppo_on_target_probe():
    env = TargetProbe()
    config = StaticConfig(algo="ppo", num_envs=16, rollout_length=16, num_epochs=4,
                          num_minibatches=2)
    trainer = make_trainer(config, env, env.default_params)
    chex.clear_trace_counter()
    state, history = train(trainer, Hyperparams(learning_rate=1e-3), 300, max_traces=1)
    return trainer, state, history


def test_training_iteration_is_traced_once(ppo_on_target_probe):
    # The fixture ran 300 iterations under chex.assert_max_traces(n=1), which raises on a second
    # trace; feeding the returned state back once more must still hit the compiled function.
    trainer, state, history = ppo_on_target_probe
    assert len(history) == 300
    assert int(state.iteration) == 300
    assert int(state.env_steps) == 300 * trainer.config.batch_size


def test_ppo_solves_the_target_probe(ppo_on_target_probe):
    trainer, state, history = ppo_on_target_probe
    results = trainer.evaluate(state.params, jax.random.PRNGKey(123), trainer.env_params, 64, 8)
    per_step = float(np.mean(results.reward)) / 8.0
    assert per_step >= 0.95, per_step  # a random policy gets about 0.5
    assert history[-1]["episode_reward"] > history[0]["episode_reward"] + 2.0


def test_learning_rates_anneal_linearly_to_zero(ppo_on_target_probe):
    """``lr_anneal_steps`` = 2 iterations: the first update takes the full step, the second half
    of it, the third none (the parameters stay as they were); 0 keeps the rates constant."""
    from lstc_jax.trainer import learning_rate_scale

    trainer, _, _ = ppo_on_target_probe
    batch = trainer.config.batch_size
    steps = jnp.asarray([0, batch // 2, batch, 2 * batch, 3 * batch], jnp.int32)
    np.testing.assert_allclose(learning_rate_scale(steps, jnp.float32(2 * batch)),
                               [1.0, 0.75, 0.5, 0.0, 0.0])
    np.testing.assert_array_equal(learning_rate_scale(steps, jnp.float32(0.0)), 1.0)
    step = jax.jit(trainer.iteration_impl)
    init_key, loop_key = run_keys(0)
    state = trainer.init(init_key, Hyperparams(learning_rate=1e-3, lr_anneal_steps=2.0 * batch))
    params = [state.params]
    for i in range(3):
        state, _ = step(state, iteration_key(loop_key, i), trainer.env_params)
        params.append(state.params)
    moved = [max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in
                 zip(jax.tree_util.tree_leaves(params[i]), jax.tree_util.tree_leaves(params[i + 1])))
             for i in range(3)]
    assert moved[0] > 0.0 and moved[1] > 0.0 and moved[2] == 0.0, moved


def test_the_log_std_bound_falls_linearly_and_holds_the_policy_std(ppo_on_target_probe):
    """``final_log_std`` -2.5 over 2 iterations from ``init_log_std`` -0.5: bounds -1.5 after
    the first iteration and -2.5 after the second and third (by hand); the learned log std never
    exceeds them, and it sits on them here (within 0.01), where an unbounded update keeps it
    above -1. ``inf`` (the default) bounds nothing."""
    from lstc_jax.trainer import log_std_bound

    trainer, _, _ = ppo_on_target_probe
    batch = trainer.config.batch_size
    steps = jnp.asarray([0, batch, 2 * batch, 3 * batch], jnp.int32)
    bound = log_std_bound(steps, jnp.float32(-0.5), jnp.float32(-2.5), jnp.float32(2 * batch))
    np.testing.assert_allclose(bound, [-0.5, -1.5, -2.5, -2.5], rtol=1e-6)
    np.testing.assert_array_equal(
        log_std_bound(steps, jnp.float32(-0.5), jnp.float32(-2.5), jnp.float32(0.0)), -0.5)
    assert np.all(np.isinf(log_std_bound(steps, jnp.float32(-0.5), jnp.float32(np.inf),
                                         jnp.float32(2 * batch))))
    step = jax.jit(trainer.iteration_impl)
    init_key, loop_key = run_keys(0)
    hparams = Hyperparams(learning_rate=1e-3, final_log_std=-2.5, log_std_anneal_steps=2.0 * batch)
    state = trainer.init(init_key, hparams)
    for i, expected in enumerate([-1.5, -2.5, -2.5]):
        state, metrics = step(state, iteration_key(loop_key, i), trainer.env_params)
        log_std = np.asarray(state.params.policy_log_std)
        assert np.all(log_std <= expected + 1e-6), (i, log_std)
        np.testing.assert_allclose(log_std, expected, atol=0.01)  # an update lowers it a little
    unbounded = trainer.init(init_key, Hyperparams(learning_rate=1e-3,
                                                   log_std_anneal_steps=2.0 * batch))
    unbounded, _ = step(unbounded, iteration_key(loop_key, 0), trainer.env_params)
    assert np.all(np.asarray(unbounded.params.policy_log_std) > -1.0)

@pytest.mark.slow
def test_constraints_lower_the_cost_of_the_costly_shortcut():
    env = CostlyShortcutProbe()
    final = {}
    for algo in ("ppo", "ppo_lag", "cppo_pid", "trpo_lag", "lstc"):
        config = for_algo(algo, num_envs=32, rollout_length=16, num_epochs=4,
                          num_minibatches=4)
        # alpha_l 0.1: Adam moves lambda_l by about alpha_l per iteration, and it must pass ~2
        # before the policy has settled in the fast lane (at 0.025 it reached 3.7 only by
        # iteration 150, when every Lagrangian learner here still took the shortcut).
        hparams = Hyperparams(cost_limit=1.0, alpha_l=0.1)
        _, history = train(make_trainer(config, env, env.default_params), hparams, 150)
        final[algo] = (history[-1]["episode_cost"], history[-1]["episode_reward"])
    ppo_cost = final["ppo"][0]
    assert ppo_cost > 8.0, final  # the unconstrained optimum takes the fast, costly lane
    for algo in ("ppo_lag", "cppo_pid", "trpo_lag", "lstc"):
        assert final[algo][0] < 0.5 * ppo_cost, final
        assert final[algo][1] > 6.0, final  # and still arrive


@pytest.mark.slow
def test_ppo_solves_gymnax_cartpole_within_5e5_steps():
    pytest.importorskip("gymnax")
    from lstc_jax.gymnax_adapter import make_gymnax

    env = make_gymnax("CartPole-v1")
    config = StaticConfig(algo="ppo", num_envs=8, rollout_length=128, num_epochs=4,
                          num_minibatches=4)
    hparams = Hyperparams()  # the paper's defaults; only the batch layout is CartPole's
    iterations = 500_000 // config.batch_size
    trainer = make_trainer(config, env, env.default_params)
    state, history = train(trainer, hparams, iterations)
    results = trainer.evaluate(state.params, jax.random.PRNGKey(7), env.default_params, 100, 500)
    assert float(np.mean(results.reward)) >= 475.0, (np.mean(results.reward),
                                                      history[-1]["episode_reward"])


# Measured on this project's CI machine (jax 0.9.2), the default LSTC run cut at 2e6 steps, seed 0,
# evaluated on 2 x 20 test episodes as below: success 0.875, episode cost 3.55 with this release's
# defaults (exit cost 10, lambda_s 2); 0.80 and 2.18 with the last release's. The first trainer:
# success 0.00 at 1.3e6 steps (peak 0.13), episode cost 110-125, then 1.0 from leaving the road.
MIN_SUCCESS_2E6 = 0.25
MAX_COST_2E6 = 10.0


@pytest.mark.slow
def test_default_lstc_learns_to_drive_safedrive_in_2e6_steps(tmp_path):
    """``python -m lstc_jax.train`` on its defaults (LSTC on SafeDrive-v1), cut at 2e6 steps and
    evaluated on 2 x 20 unseen test episodes. The last release's trainer and contact model, run
    the same way, never exceeded 0.13 success (0.00 at its end) and ended with lambda_l near 35;
    the thresholds below sit between what that trainer reached and what this one measured
    (README, "Does it learn?")."""
    from lstc_jax.metrics_log import read_jsonl
    from lstc_jax.train import main

    out = tmp_path / "lstc"
    assert main(["--total-steps", "2e6", "--eval-groups", "2", "--no-progress",
                 "--out", str(out)]) == 0
    import json

    stats = json.loads((out / "eval.json").read_text())["statistics"]
    rows = read_jsonl(out / "metrics.jsonl")
    assert stats["success_rate"]["mean"] >= MIN_SUCCESS_2E6, stats
    assert stats["episode_cost"]["mean"] <= MAX_COST_2E6, stats
    assert rows[-1]["lambda_l"] < 10.0  # no wind-up
    assert max(r["reset_repeats"] for r in rows) == 0


def test_pid_dual_with_batch_rate_and_normalised_costs_lowers_the_shortcuts_cost():
    """The OmniSafe options in the one code path: ppo_lag with the PID multiplier, J_c from the
    batch's cost rate and costs normalised by their running std still finds the safe lane."""
    env = CostlyShortcutProbe()
    config = StaticConfig(algo="ppo_lag", num_envs=32, rollout_length=16, num_epochs=4,
                          num_minibatches=4, dual_optimizer="pid", cost_estimate="batch_rate",
                          cost_normalization="running_std")
    state, history = train(make_trainer(config, env, env.default_params),
                           Hyperparams(cost_limit=1.0, alpha_l=0.05), 150)
    assert all(np.isfinite(h["policy_loss"]) for h in history)
    costs = [h["episode_cost"] for h in history[-10:]]
    assert np.mean(costs) < 4.0, costs  # unconstrained PPO pays more than 8 (test above)
    assert history[-1]["episode_reward"] > 6.0, history[-1]
    assert float(state.cost_moments.count) == 150 * config.batch_size


def test_standardised_cost_advantages_still_find_the_safe_lane():
    """``cost_advantage_normalization="standardize"``: ppo_lag still finds the costly-shortcut
    probe's safe lane (unconstrained PPO pays more than 8 there), and the log carries both
    advantages' spreads before scaling (finite, and nonzero once costs are paid)."""
    env = CostlyShortcutProbe()
    config = StaticConfig(algo="ppo_lag", num_envs=32, rollout_length=16, num_epochs=4,
                          num_minibatches=4, cost_advantage_normalization="standardize")
    _, history = train(make_trainer(config, env, env.default_params),
                       Hyperparams(cost_limit=1.0, alpha_l=0.05), 150)
    costs = [h["episode_cost"] for h in history[-10:]]
    assert np.mean(costs) < 4.0, costs
    assert history[-1]["episode_reward"] > 6.0, history[-1]
    spreads = np.array([[h["advantage_std"], h["cost_advantage_std"]] for h in history])
    assert np.all(np.isfinite(spreads)) and np.all(spreads[:10] > 0.0), spreads[:10]


def test_observation_normalisation_uses_the_moments_of_every_observation_seen():
    """``obs_normalization="running"``: after two iterations, each network reads the
    observations through the per-feature mean and std (numpy) of the two rollouts' observations,
    the first rollout having acted on the observation as it is; ``"none"`` keeps 0 and 1. PPO
    still solves the probe with it."""
    env = TargetProbe()
    config = StaticConfig(algo="ppo", num_envs=16, rollout_length=16, num_epochs=4,
                          num_minibatches=2, obs_normalization="running")
    trainer = make_trainer(config, env, env.default_params)
    hparams = Hyperparams(learning_rate=1e-3)
    init_key, loop_key = run_keys(0)
    state = trainer.init(init_key, hparams)
    np.testing.assert_array_equal(state.params.obs_mean, 0.0)
    np.testing.assert_array_equal(state.params.obs_std, 1.0)
    collect, update = jax.jit(trainer.collect_impl), jax.jit(trainer.update_impl)
    seen = []
    for i in range(2):
        key_collect, key_update = jax.random.split(iteration_key(loop_key, i))
        runner, transitions = collect(state, key_collect, trainer.env_params)
        seen.append(np.asarray(transitions.obs).reshape(-1, env.observation_size))
        state, _ = update(state, runner, transitions, key_update)
    everything = np.concatenate(seen).astype(np.float64)
    np.testing.assert_allclose(state.params.obs_mean, everything.mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(state.params.obs_std, np.maximum(everything.std(axis=0), 1e-2),
                               rtol=1e-4, atol=1e-6)
    assert float(state.obs_moments.count) == everything.shape[0]
    assert np.all(everything.std(axis=0) > 0.05)  # the moments are not the identity
    state, _ = train(trainer, hparams, 300)
    results = trainer.evaluate(state.params, jax.random.PRNGKey(123), trainer.env_params, 64, 8)
    assert float(np.mean(results.reward)) / 8.0 >= 0.95
    plain = make_trainer(StaticConfig(algo="ppo", num_envs=16, rollout_length=16, num_epochs=4,
                                      num_minibatches=2), env, env.default_params)
    plain_state, _ = train(plain, hparams, 2)
    np.testing.assert_array_equal(plain_state.params.obs_mean, 0.0)
    np.testing.assert_array_equal(plain_state.params.obs_std, 1.0)


def test_scaling_the_exit_cost_stops_a_lagrangian_learner_from_bailing_out():
    """The failure the scale answers, in miniature: with a large multiplier (held at 5) and the
    env's exit cost of 1, leaving the road before a 5-step hazard is the cheapest way through the
    constraint, and PPO-Lag learns it (no arrivals). Seen by the cost critic as 10, the exit is
    dearer than the hazard, and the same learner drives through. One compiled iteration serves
    both scales (``exit_cost_scale`` is a swept hyperparameter)."""
    env = BailOutProbe()
    config = StaticConfig(algo="ppo_lag", num_envs=32, rollout_length=16, num_epochs=4,
                          num_minibatches=4)
    trainer = make_trainer(config, env, env.default_params)
    step = jax.jit(trainer.iteration_impl)
    init_key, loop_key = run_keys(0)
    outcome = {}
    for scale in (1.0, 10.0):
        hparams = Hyperparams(cost_limit=1.0, lambda_l_init=5.0, alpha_l=0.0,
                              exit_cost_scale=scale)
        state = trainer.init(init_key, hparams)
        history = []
        for i in range(50):
            state, metrics = step(state, iteration_key(loop_key, i), trainer.env_params)
            history.append(jax.device_get(metrics))
        last = history[-10:]
        outcome[scale] = {k: float(np.mean([h[k] for h in last]))
                          for k in ("success_rate", "episode_cost", "episode_reward")}
    assert outcome[1.0]["success_rate"] < 0.1, outcome  # bails out before the hazard
    assert outcome[1.0]["episode_cost"] < 2.0, outcome
    assert outcome[10.0]["success_rate"] > 0.9, outcome  # drives through it
    assert outcome[10.0]["episode_cost"] > 4.0, outcome


def test_dual_step_sizes_anneal_linearly_to_zero():
    """``dual_anneal_steps`` = 2 iterations with the paper's plain step (sgd): each logged
    lambda_l is ``max(0, lambda + alpha * scale * (J_c - b))`` by hand, with ``scale`` 1, 0.5, 0
    and 0 in the four updates; lambda_l moves in the first two and stays in the last two. The
    same run at 0 (Eq. 10's constant steps) keeps moving it."""
    env = BailOutProbe()
    config = StaticConfig(algo="ppo_lag", num_envs=32, rollout_length=16, num_epochs=4,
                          num_minibatches=4, dual_optimizer="sgd")
    trainer = make_trainer(config, env, env.default_params)
    batch = config.batch_size
    step = jax.jit(trainer.iteration_impl)
    init_key, loop_key = run_keys(0)
    lambdas = {}
    for anneal in (2.0 * batch, 0.0):
        hparams = Hyperparams(cost_limit=0.0, lambda_l_init=1.0, alpha_l=0.5,
                              dual_anneal_steps=anneal)
        state = trainer.init(init_key, hparams)
        previous, got = 1.0, []
        for i, scale in enumerate([1.0, 0.5, 0.0, 0.0]):
            state, metrics = step(state, iteration_key(loop_key, i), trainer.env_params)
            j_c = float(metrics["long_term_episode_cost"])
            scale = scale if anneal else 1.0
            expected = max(0.0, previous + 0.5 * scale * (j_c - 0.0))
            np.testing.assert_allclose(float(metrics["lambda_l"]), expected, rtol=1e-5)
            previous = float(metrics["lambda_l"])
            got.append(previous)
        lambdas[anneal] = got
    annealed, constant = lambdas[2.0 * batch], lambdas[0.0]
    assert annealed[0] > 1.0 and annealed[1] > annealed[0], annealed  # the probe's exits cost
    assert annealed[3] == annealed[2] == annealed[1], annealed
    assert constant[3] > constant[2] > constant[1], constant


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 3.0, width=32, allow_subnormal=False), st.booleans()),
                min_size=1, max_size=20),
       st.floats(0.0, 20.0, width=32, allow_subnormal=False))
def test_learner_costs_scale_only_the_exit_steps(steps, scale):
    from lstc_jax.trainer import learner_costs

    cost = np.array([c for c, _ in steps], np.float32)
    out_of_road = np.array([e for _, e in steps])
    expected = np.where(out_of_road, cost * np.float32(scale), cost)
    got = learner_costs(jnp.asarray(cost), jnp.asarray(out_of_road), jnp.float32(scale))
    # atol: XLA on CPU flushes subnormal results to zero (a scale of 1e-38 times 0.5).
    np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-6, atol=1e-37)


def test_the_rollout_records_the_envs_out_of_road_flag():
    """``Transition.out_of_road`` is ``info["out_of_road"]``: on the bail-out probe with a policy
    that always bails, every step is an exit; envs without the flag record False."""
    from envs.wrappers import AutoResetBatch
    from lstc_jax import rollout

    def act(bail, obs, key):  # full speed; leaves the road where bail > 0
        a = jnp.stack([jnp.ones(obs.shape[0]), jnp.broadcast_to(bail, obs.shape[:1])], axis=1)
        return a, a, jnp.zeros(obs.shape[0])

    bail_out, target = BailOutProbe(), TargetProbe()
    for env, bail, expected in ((bail_out, 1.0, True), (bail_out, -1.0, False),
                                (target, 1.0, False)):
        batch = AutoResetBatch(env, 4)
        state, ts = batch.reset(jax.random.PRNGKey(0), env.default_params)
        runner = rollout.start_runner(state, ts)
        _, tr = rollout.collect_rollout(batch, env.default_params, act, jnp.float32(bail),
                                        runner, jax.random.PRNGKey(1), 3)
        assert tr.out_of_road.shape == (3, 4)
        assert bool(np.all(np.asarray(tr.out_of_road) == expected)), type(env).__name__

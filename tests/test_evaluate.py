"""``python -m lstc_jax.evaluate``: tables from a checkpoint, the portable export, bad input."""
import json

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lstc_jax import evaluate
from lstc_jax.networks import deterministic_action
from lstc_jax.portable_policy import NumpyPolicy
from lstc_jax.train import main as train_main

SMALL = ["--env", "probe:costly-shortcut", "--algo", "lstc", "--num-envs", "16",
         "--rollout-length", "16", "--num-epochs", "2", "--num-minibatches", "2",
         "--eval-groups", "0", "--no-progress", "--total-steps", str(4 * 16 * 16)]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("evalrun") / "run"
    assert train_main(SMALL + ["--out", str(out)]) == 0
    return out


def test_evaluate_writes_markdown_and_exports_the_policy(run_dir, tmp_path):
    policy_path = tmp_path / "policy.npz"
    code = evaluate.main(["--checkpoint", str(run_dir), "--groups", "3", "--episodes", "4",
                          "--max-steps", "50", "--out", str(tmp_path),
                          "--export-policy", str(policy_path)])
    assert code == 0
    table = (tmp_path / "eval-test-maps.md").read_text()
    assert "| success rate |" in table and "3 groups x 4 episodes" in table
    stats = json.loads((tmp_path / "eval-test-maps.json").read_text())["statistics"]
    assert 0.0 <= stats["success_rate"]["mean"] <= 1.0 and stats["episode_cost"]["mean"] >= 0.0
    # The exported numpy policy acts like the checkpoint's JAX policy.
    _, _, trainer, spec, state = evaluate.load_run(run_dir)
    obs = np.random.default_rng(1).uniform(-1, 1, (32, spec.env.observation_size)).astype(np.float32)
    expected = np.asarray(deterministic_action(trainer.networks, state.params, jnp.asarray(obs)))
    np.testing.assert_allclose(NumpyPolicy.load(policy_path).act(obs), expected, atol=2e-5)


def test_export_alone_leaves_the_evaluation_files_alone(run_dir, tmp_path):
    policy_path = tmp_path / "policy.npz"
    before = sorted(p.name for p in run_dir.iterdir())
    assert evaluate.main(["--checkpoint", str(run_dir), "--skip-evaluation",
                          "--export-policy", str(policy_path)]) == 0
    assert policy_path.is_file()
    assert sorted(p.name for p in run_dir.iterdir()) == before  # no table written into the run


def test_evaluate_refuses_bad_input(run_dir, tmp_path, capsys):
    assert evaluate.main(["--checkpoint", str(tmp_path)]) == 2
    assert "no checkpoint.msgpack" in capsys.readouterr().err
    assert evaluate.main(["--checkpoint", str(run_dir), "--seeds", "0:5"]) == 2  # probe env
    assert "--seeds needs a SafeDrive env" in capsys.readouterr().err
    assert evaluate.main(["--checkpoint", str(run_dir), "--scenario", "in_ramp"]) == 2
    assert "--scenario needs a SafeDrive env" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--checkpoint", str(run_dir), "--groups", "0"])
    with pytest.raises(SystemExit):
        evaluate.main(["--checkpoint", str(run_dir), "--seeds", "9:3"])


def test_a_normalised_run_exports_as_it_acts_and_an_older_checkpoint_still_loads(tmp_path):
    """A run trained with ``--obs-normalization running``: its exported policy acts as the
    checkpoint's JAX policy on raw observations (the moments folded in). Its checkpoint with the
    entries later releases added taken out (the moments, ``final_log_std_rest``), as an older
    release wrote it, still evaluates and resumes, the rest restored as stored."""
    from flax import serialization

    from lstc_jax import checkpoint as ckpt

    run = tmp_path / "run"
    assert train_main(SMALL + ["--obs-normalization", "running", "--out", str(run)]) == 0
    _, _, trainer, spec, state = evaluate.load_run(run)
    assert float(np.min(state.params.obs_std)) < 0.99  # the moments are in use
    policy_path = tmp_path / "policy.npz"
    assert evaluate.main(["--checkpoint", str(run), "--skip-evaluation",
                          "--export-policy", str(policy_path)]) == 0
    obs = np.random.default_rng(2).uniform(-1, 1, (32, spec.env.observation_size)).astype(np.float32)
    expected = np.asarray(deterministic_action(trainer.networks, state.params, jnp.asarray(obs)))
    np.testing.assert_allclose(NumpyPolicy.load(policy_path).act(obs), expected, atol=1e-4)

    old = tmp_path / "old"
    assert train_main(SMALL + ["--out", str(old)]) == 0
    payload = ckpt.read_payload(old)
    for name in ("obs_mean", "obs_std"):
        del payload["state"]["params"][name]
    del payload["state"]["obs_moments"]
    del payload["state"]["hparams"]["final_log_std_rest"]
    ckpt.atomic_write_bytes(old / ckpt.CHECKPOINT_NAME, serialization.msgpack_serialize(payload))
    _, _, _, _, restored = evaluate.load_run(old)
    np.testing.assert_array_equal(restored.params.obs_std, 1.0)
    assert np.isinf(float(restored.hparams.final_log_std_rest))
    np.testing.assert_array_equal(restored.params.policy_log_std,
                                  payload["state"]["params"]["policy_log_std"])
    assert train_main(["--resume", str(old), "--total-steps", str(5 * 16 * 16),
                       "--no-progress"]) == 0


def test_safedrive_scenario_params_hold_their_block():
    import envs
    from envs.safedrive import generator

    env = envs.make("SafeDrive-v0")
    with pytest.raises(ValueError, match="scenario must be one of"):
        env.make_params(scenario="loop")
    for name, kind in generator.SCENARIO_BLOCK.items():
        maps = env.make_params(scenario=name, seeds=range(5, 8)).maps
        assert maps.length.shape[0] == 3
        assert np.all(np.any(np.asarray(maps.block_kind) == kind, axis=1)), name


def test_sampled_evaluation_is_keyed_and_reduces_to_the_mean_policy_without_noise():
    import jax

    from lstc_jax import evaluation
    from lstc_jax import networks as nets_lib
    from lstc_jax.config import StaticConfig
    from lstc_jax.testing.probe_envs import TargetProbe

    env = TargetProbe()
    networks = nets_lib.make_networks(StaticConfig(algo="ppo"), env.action_size)

    def run(policy, log_std, seed):
        params = nets_lib.init_network_params(networks, jax.random.key(0), env.observation_size,
                                              env.action_size, jnp.float32(log_std))
        evaluate = jax.jit(evaluation.make_evaluator(nets_lib.policy_fn(networks, policy), env,
                                                     16, 8))
        return np.asarray(evaluate(params, jax.random.key(seed), env.default_params).reward)

    mean = run("mean", 0.0, 3)
    np.testing.assert_array_equal(run("sample", 0.0, 3), run("sample", 0.0, 3))  # keyed
    assert np.abs(run("sample", 0.0, 3) - mean).max() > 0.1  # std 1 moves the actions
    np.testing.assert_allclose(run("sample", -30.0, 3), mean, atol=1e-5)  # std ~0: the mean
    with pytest.raises(ValueError, match="eval policy must be one of"):
        nets_lib.policy_fn(networks, "greedy")


@settings(max_examples=25, deadline=None)
@given(mean=st.floats(-3.0, 3.0), log_std=st.floats(-3.0, 1.0))
def test_expected_clipped_gaussian_matches_a_monte_carlo_estimate(mean, log_std):
    from lstc_jax.networks import expected_clipped_gaussian

    samples = np.random.default_rng(0).normal(mean, np.exp(log_std), 400_000)
    oracle = np.clip(samples, -1.0, 1.0).mean()  # standard error below 0.0016
    got = float(expected_clipped_gaussian(jnp.float32(mean), jnp.float32(log_std)))
    assert abs(got - oracle) < 0.008


def test_expected_action_is_the_clipped_mean_without_noise_and_below_it_near_a_bound():
    from lstc_jax.networks import expected_clipped_gaussian

    mean = jnp.array([-2.0, -0.5, 0.0, 0.9, 1.5], jnp.float32)
    np.testing.assert_allclose(expected_clipped_gaussian(mean, jnp.full(5, -30.0)),
                               np.clip(mean, -1, 1), atol=1e-6)
    wide = np.asarray(expected_clipped_gaussian(mean, jnp.full(5, np.log(0.25))))
    assert abs(wide[2]) < 1e-6 and wide[1] == pytest.approx(-0.5, abs=3e-3)  # 2 stds off a bound
    assert 0.835 < wide[3] < 0.85  # the throttle example of the docstring: 0.9 -> about 0.84
    assert 0.98 < wide[4] < 1.0 and wide[0] == pytest.approx(-1.0, abs=1e-4)
    np.testing.assert_allclose(expected_clipped_gaussian(-mean, jnp.full(5, np.log(0.25))), -wide,
                               atol=1e-6)  # odd in the mean


def test_expected_evaluation_reduces_to_the_mean_policy_without_noise():
    import jax

    from lstc_jax import evaluation
    from lstc_jax import networks as nets_lib
    from lstc_jax.config import StaticConfig
    from lstc_jax.testing.probe_envs import TargetProbe

    env = TargetProbe()
    networks = nets_lib.make_networks(StaticConfig(algo="ppo"), env.action_size)
    params = nets_lib.init_network_params(networks, jax.random.key(0), env.observation_size,
                                          env.action_size, jnp.float32(-30.0))
    run = {p: np.asarray(jax.jit(evaluation.make_evaluator(nets_lib.policy_fn(networks, p), env,
                                                           16, 8))(
        params, jax.random.key(3), env.default_params).reward) for p in ("mean", "expected")}
    np.testing.assert_allclose(run["expected"], run["mean"], atol=1e-5)

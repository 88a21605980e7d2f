"""The exported policy file and its numpy ``act`` reproduce the JAX policy."""
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lstc_jax import networks as nets
from lstc_jax.config import StaticConfig
from lstc_jax.portable_policy import NumpyPolicy, export_policy


@pytest.fixture(scope="module")
def trained_like(tmp_path_factory):
    networks = nets.make_networks(StaticConfig(), action_size=2)
    params = nets.init_network_params(networks, jax.random.key(3), 49, 2, jnp.float32(-0.5))
    # Scale the output layer up so the actions are far from 0 and some saturate the clip.
    params = params.replace(policy_mean=jax.tree_util.tree_map(lambda x: 40.0 * x, params.policy_mean))
    path = export_policy(tmp_path_factory.mktemp("policy") / "policy.npz", params.policy_mean,
                         params.policy_log_std, 49, 2, metadata={"algo": "lstc"})
    return networks, params, path


def test_numpy_policy_equals_the_jax_policy(trained_like):
    networks, params, path = trained_like
    policy = NumpyPolicy.load(path)
    obs = np.random.default_rng(0).uniform(0.0, 1.0, (256, 49)).astype(np.float32)
    expected = np.asarray(nets.deterministic_action(networks, params, jnp.asarray(obs)))
    got = policy.act(obs)
    assert got.shape == (256, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=2e-5)
    assert np.any(np.abs(expected) == 1.0) and np.any(np.abs(expected) < 0.9)
    np.testing.assert_allclose(policy.act(obs[0]), expected[0], atol=2e-5)
    assert policy.header["metadata"] == {"algo": "lstc"}


def test_an_observation_normalisation_is_folded_into_the_file(trained_like, tmp_path):
    """Params whose networks read ``(obs - obs_mean) / obs_std`` (``obs_normalization``):
    the exported file's ``act`` on the raw observation equals the JAX policy, and differs from
    the same weights without the normalisation."""
    networks, params, _ = trained_like
    rng = np.random.default_rng(2)
    normalised = params.replace(obs_mean=jnp.asarray(rng.uniform(0.2, 0.8, 49), jnp.float32),
                                obs_std=jnp.asarray(rng.uniform(0.05, 0.5, 49), jnp.float32))
    path = export_policy(tmp_path / "normalised.npz", normalised.policy_mean,
                         normalised.policy_log_std, 49, 2, obs_mean=normalised.obs_mean,
                         obs_std=normalised.obs_std)
    obs = rng.uniform(0.0, 1.0, (256, 49)).astype(np.float32)
    expected = np.asarray(nets.deterministic_action(networks, normalised, jnp.asarray(obs)))
    np.testing.assert_allclose(NumpyPolicy.load(path).act(obs), expected, atol=1e-4)
    plain = np.asarray(nets.deterministic_action(networks, params, jnp.asarray(obs)))
    assert np.abs(plain - expected).max() > 0.1
    with pytest.raises(ValueError, match=r"obs_mean and obs_std must have shape \(49,\)"):
        export_policy(tmp_path / "bad.npz", params.policy_mean, params.policy_log_std, 49, 2,
                      obs_std=np.ones(48))


def test_numpy_expected_action_equals_the_jax_one(trained_like):
    networks, params, path = trained_like
    policy = NumpyPolicy.load(path)
    obs = np.random.default_rng(1).uniform(0.0, 1.0, (256, 49)).astype(np.float32)
    expected = np.asarray(nets.expected_action(networks, params, jnp.asarray(obs)))
    np.testing.assert_allclose(policy.act(obs, policy="expected"), expected, atol=2e-5)
    assert np.abs(expected - policy.act(obs)).max() > 0.05  # it is not the clipped mean
    with pytest.raises(ValueError, match="policy must be"):
        policy.act(obs, policy="sample")


def test_file_has_no_pickle_and_bad_files_are_refused(trained_like, tmp_path):
    _, _, path = trained_like
    with np.load(path, allow_pickle=False) as data:
        assert {"header", "log_std", "layer0_kernel", "layer2_bias"} <= set(data.files)
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="not a portable"):
        NumpyPolicy.load(broken)
    with pytest.raises(ValueError, match="49"):
        NumpyPolicy.load(path).act(np.zeros(10))


def test_loading_and_acting_need_no_jax(trained_like):
    _, _, path = trained_like
    code = ("import sys, numpy as np; from lstc_jax.portable_policy import NumpyPolicy; "
            f"a = NumpyPolicy.load({str(path)!r}).act(np.full(49, 0.5)); "
            "assert 'jax' not in sys.modules, 'jax was imported'; print(a.shape)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "(2,)"

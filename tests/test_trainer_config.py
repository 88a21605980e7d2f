"""Config validation names the field and the allowed range; checkpoints refuse other configs."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lstc_jax import checkpoint as ckpt
from lstc_jax.config import (Hyperparams, RunConfig, StaticConfig, hyperparams_as_float32,
                             validate_hyperparams, validate_run, validate_static)


@pytest.mark.parametrize("fields,name", [
    ({"algo": "sac"}, "algo"),
    ({"num_envs": 0}, "num_envs"),
    ({"rollout_length": -3}, "rollout_length"),
    ({"num_minibatches": 7}, "num_minibatches"),
    ({"window_length": 0}, "window_length"),
    ({"window_length": 41}, "window_length"),
    ({"num_epochs": 1.5}, "num_epochs"),
    ({"cost_window_episodes": 0}, "cost_window_episodes"),
    ({"log_std_bound_dims": -1}, "log_std_bound_dims"),
    ({"cost_advantage_normalization": "std"},
     "cost_advantage_normalization must be one of center, standardize"),
])
def test_static_errors_name_the_field(fields, name):
    with pytest.raises(ValueError, match=name):
        validate_static(StaticConfig(**fields))


@pytest.mark.parametrize("fields,name", [
    ({"learning_rate": -1e-3}, "learning_rate"),
    ({"learning_rate": float("nan")}, "learning_rate"),
    ({"gamma": 1.01}, "gamma"),
    ({"clip_epsilon": 0.0}, "clip_epsilon"),
    ({"lambda_s_init": -0.5}, "lambda_s_init"),
    ({"alpha_l": float("inf")}, "alpha_l"),
    ({"cost_limit": -1.0}, "cost_limit"),
    ({"validation_learning_rate": jnp.array([3e-4, 0.0])}, "validation_learning_rate"),
])
def test_hyperparameter_errors_name_the_field_and_range(fields, name):
    with pytest.raises(ValueError, match=rf"{name} must be a finite number in [\[(]"):
        validate_hyperparams(Hyperparams(**fields))


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), float("-inf")])
def test_multiplier_bound_is_positive_and_may_be_infinite(value):
    with pytest.raises(ValueError, match=r"lambda_max must be a number in \(0.0, inf\]"):
        validate_hyperparams(Hyperparams(lambda_max=value))
    validate_hyperparams(Hyperparams(lambda_max=float("inf")))
    validate_hyperparams(Hyperparams(lambda_max=2.0))


def test_defaults_are_valid_and_the_papers():
    static = validate_static(StaticConfig())
    hparams = validate_hyperparams(Hyperparams())
    validate_run(RunConfig(), static)
    assert static.algo == "lstc" and static.batch_size == 20_000 and static.window_length == 5
    assert (hparams.learning_rate, hparams.gamma, hparams.lambda_s_init, hparams.lambda_l_init,
            hparams.alpha_l) == (3e-4, 0.99, 2.0, 0.1, 0.025)
    assert RunConfig().total_steps == 10_000_000 and RunConfig().env == "SafeDrive-v1"
    # The documented deviations (each a flag back to the paper): lambda_s held at 2 (Table II:
    # alpha_s 0.01 from 0.5), b = 1.5, lambda-return targets, hinge margin 1, Adam dual steps,
    # 1 + lambda scale, a road exit's cost scaled by 10 for the cost critic.
    assert (hparams.alpha_s, hparams.cost_limit, hparams.value_target_lambda,
            hparams.validation_margin, hparams.exit_cost_scale) == (0.0, 1.5, 0.95, 1.0, 10.0)
    assert (static.dual_optimizer, static.penalty_scale) == ("adam", "one_plus_lambda")


def test_hyperparams_become_strong_float32():
    leaves = jax.tree_util.tree_leaves(hyperparams_as_float32(Hyperparams()))
    assert all(x.dtype == jnp.float32 and not x.weak_type for x in leaves)


def test_checkpoint_of_another_shape_is_refused(tmp_path):
    small = {"w": jnp.zeros((3,)), "key": jax.random.key(0)}
    ckpt.save_checkpoint(tmp_path, small, {"iteration": 1})
    restored, meta = ckpt.load_checkpoint(tmp_path, small)
    assert meta["iteration"] == 1 and jnp.array_equal(
        jax.random.key_data(restored["key"]), jax.random.key_data(small["key"]))
    with pytest.raises(ValueError, match="does not match"):
        ckpt.load_checkpoint(tmp_path, {"w": jnp.zeros((4,)), "key": jax.random.key(0)})


def test_a_checkpoint_written_before_an_entry_existed_takes_it_from_the_template(tmp_path):
    """A stored ``hparams`` without ``b`` (as a checkpoint from before a field was added):
    restored with the template's ``b`` where ``entries_from_template`` names it, and
    the stored entries kept; refused, naming the field, where it does not (or names another)."""
    ckpt.save_checkpoint(tmp_path, {"w": jnp.full((3,), 2.0), "hparams": {"a": jnp.float32(5.0)}},
                         {"iteration": 3})
    template = {"w": jnp.zeros((3,)), "hparams": {"a": jnp.float32(0.0), "b": jnp.float32(-7.0)}}
    restored, _ = ckpt.load_checkpoint(tmp_path, template, entries_from_template=("hparams/b",))
    assert float(restored["hparams"]["a"]) == 5.0 and float(restored["hparams"]["b"]) == -7.0
    assert float(restored["w"][0]) == 2.0
    for paths in ((), ("hparams/c",), ("w",)):
        with pytest.raises(ValueError, match="does not match.*b"):
            ckpt.load_checkpoint(tmp_path, template, entries_from_template=paths)


@pytest.mark.parametrize("cut", [1, 10, -3])
def test_a_truncated_checkpoint_is_refused_naming_the_file(tmp_path, cut):
    small = {"w": jnp.zeros((3,)), "key": jax.random.key(0)}
    path = ckpt.save_checkpoint(tmp_path, small, {"iteration": 1})
    data = path.read_bytes()
    path.write_bytes(data[:cut])
    with pytest.raises(ValueError, match=r"checkpoint .*checkpoint\.msgpack"):
        ckpt.load_checkpoint(tmp_path, small)


def test_a_damaged_newest_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys):
    first = {"w": jnp.full((3,), 1.0), "key": jax.random.key(1)}
    second = {"w": jnp.full((3,), 2.0), "key": jax.random.key(2)}
    ckpt.save_checkpoint(tmp_path, first, {"iteration": 1})
    path = ckpt.save_checkpoint(tmp_path, second, {"iteration": 2})
    previous = tmp_path / ckpt.PREVIOUS_NAME
    assert previous.is_file()
    restored, meta = ckpt.load_checkpoint(tmp_path, first)
    assert meta["iteration"] == 2 and float(restored["w"][0]) == 2.0
    path.write_bytes(path.read_bytes()[:10])
    assert ckpt.read_payload(tmp_path)["meta"]["iteration"] == 1
    warning = capsys.readouterr().err
    assert "checkpoint.msgpack is unreadable" in warning and ckpt.PREVIOUS_NAME in warning
    restored, meta = ckpt.load_checkpoint(tmp_path, first)  # lstc_jax.evaluate's path: warns too
    assert "using the previous checkpoint" in capsys.readouterr().err
    assert meta["iteration"] == 1 and float(restored["w"][0]) == 1.0
    assert jnp.array_equal(jax.random.key_data(restored["key"]),
                           jax.random.key_data(first["key"]))
    # Crash right after the rotation: only the previous file is there.
    path.unlink()
    assert ckpt.has_checkpoint(tmp_path) and ckpt.load_checkpoint(tmp_path, first)[1] == meta
    previous.write_bytes(b"\x00")
    with pytest.raises(ValueError, match=r"checkpoint\.msgpack is missing.*"
                                         r"checkpoint\.previous\.msgpack is not a checkpoint"):
        ckpt.load_checkpoint(tmp_path, first)


@pytest.mark.parametrize("text", ["{\n  ", "[1, 2]", "\xff\xfe"])
def test_a_corrupt_config_json_is_refused_naming_the_file(tmp_path, text):
    from lstc_jax.train import CONFIG_NAME, read_config, stored_env_config

    (tmp_path / CONFIG_NAME).write_bytes(text.encode("latin-1"))
    for read in (read_config, stored_env_config):
        with pytest.raises(ValueError, match="config\\.json"):
            read(tmp_path)



def test_the_learning_rates_anneal_over_the_papers_budget_unless_told(tmp_path):
    from lstc_jax.train import build_parser, plan_from_args

    def plan(*flags):
        given = vars(build_parser().parse_args(["--total-steps", "5e6", "--out",
                                                str(tmp_path / "r"), *flags]))
        return plan_from_args(given)

    # Fixed, not the run's length: a run resumed with more steps keeps its schedule.
    assert float(plan().hparams.lr_anneal_steps) == float(Hyperparams().lr_anneal_steps) == 1e7
    assert float(plan("--lr-anneal-steps", "0").hparams.lr_anneal_steps) == 0.0
    with pytest.raises(ValueError, match="lr_anneal_steps"):
        plan("--lr-anneal-steps", "-1")
    # The dual step sizes follow the same schedule by default; 0 restores Eq. 10's constants,
    # and a run folder written before the field resumes with them.
    assert float(plan().hparams.dual_anneal_steps) == 1e7
    assert float(plan("--dual-anneal-steps", "0").hparams.dual_anneal_steps) == 0.0
    with pytest.raises(ValueError, match="dual_anneal_steps"):
        plan("--dual-anneal-steps", "-1")
    from lstc_jax.config import HYPERPARAMS_BEFORE_THEIR_FIELD
    assert HYPERPARAMS_BEFORE_THEIR_FIELD["dual_anneal_steps"] == 0.0


def test_device_meshes_name_the_flag_and_need_an_even_split():
    from lstc_jax import sharding

    visible = len(jax.devices())
    if visible == 1:
        assert sharding.env_mesh(None, 16) is None  # the default: every visible device
    assert sharding.env_mesh(1, 7) is None  # one device: unsharded, any batch
    with pytest.raises(ValueError, match=r"--devices must be in \[1, "):
        sharding.env_mesh(visible + 1, 16)
    with pytest.raises(ValueError, match="--devices must be at least 1"):
        sharding.configure_cpu_devices(0)
    if visible > 1:
        with pytest.raises(ValueError, match="must be a multiple of --devices"):
            sharding.env_mesh(visible, visible * 3 + 1)


def test_the_policy_starts_at_init_throttle_mean_on_the_envs_throttle_only():
    """The policy mean's output bias: ``init_throttle_mean`` at the env's ``throttle_action``
    (SafeDrive: [steering, throttle]), 0 elsewhere, and 0 everywhere for an env naming none."""
    from types import SimpleNamespace

    from envs.safedrive.env import SafeDriveEnv
    from lstc_jax import networks
    from lstc_jax.trainer import OnPolicyTrainer

    nets = networks.make_networks(StaticConfig(), 2)
    obs = jnp.linspace(0.0, 1.0, 49)
    hp = hyperparams_as_float32(Hyperparams(init_throttle_mean=0.5))
    for env, expected in ((SafeDriveEnv, [0.0, 0.5]),
                          (SimpleNamespace(action_size=2), [0.0, 0.0])):
        bias = OnPolicyTrainer.initial_action_mean(SimpleNamespace(env=env), hp)
        params = networks.init_network_params(nets, jax.random.key(3), 49, 2, -0.5, bias)
        mean, _ = nets.policy(params, obs)
        assert jnp.allclose(mean, jnp.asarray(expected), atol=0.05), (env, mean)
    with pytest.raises(ValueError, match="init_throttle_mean"):
        validate_hyperparams(Hyperparams(init_throttle_mean=1.5))


def test_a_zero_mean_throttle_brakes_the_ego_on_balance_and_half_throttle_does_not():
    """Why the throttle starts at 0.5: under the initial policy's noise (std exp(-0.5)), a
    zero-mean throttle decelerates SafeDrive's ego on average, for every brake force it may
    draw (MetaDrive's brake is 6-16 times as strong per unit as its throttle), so an untrained
    policy stands still; a mean of 0.5 accelerates the traces' car."""
    from envs.safedrive import dynamics

    noise = jax.random.normal(jax.random.key(0), (20000,)) * jnp.exp(-0.5)
    throttle = jnp.clip(noise, -1, 1)
    params = dynamics.default_dynamics_params()
    for brake_force in (80.0, 89.46, 180.0):
        spec = dynamics.ego_spec(brake_force=brake_force)
        at_zero = dynamics.longitudinal_accel(jnp.float32(5.0), throttle, spec, params).mean()
        assert at_zero < -2.0, (brake_force, at_zero)
    spec = dynamics.ego_spec()
    half = jnp.clip(noise + 0.5, -1, 1)
    assert dynamics.longitudinal_accel(jnp.float32(5.0), half, spec, params).mean() > 0.0


@settings(max_examples=40, deadline=None)
@given(log_std=st.lists(st.floats(-5.0, 2.0, width=32, allow_subnormal=False), min_size=1,
                       max_size=4),
       bound=st.floats(-4.0, 1.0, width=32, allow_subnormal=False),
       rest_bound=st.one_of(st.just(float("inf")),
                            st.floats(-4.0, 1.0, width=32, allow_subnormal=False)),
       dims=st.integers(0, 4))
def test_the_log_std_bound_holds_the_leading_entries_and_the_rest_bound_the_others(
        log_std, bound, rest_bound, dims):
    """``bound_log_std`` against a loop: entries ``< log_std_bound_dims`` (every entry at 0, or
    where it exceeds the action size) are at most ``bound``, the others at most ``rest_bound``
    (unchanged where it is ``inf``)."""
    from lstc_jax.trainer import bound_log_std

    held = len(log_std) if dims == 0 else dims
    expected = [min(v, bound) if i < held else min(v, rest_bound) for i, v in enumerate(log_std)]
    got = bound_log_std(jnp.asarray(log_std, jnp.float32), jnp.float32(bound),
                        jnp.float32(rest_bound), dims)
    np.testing.assert_allclose(got, np.asarray(expected, np.float32), rtol=0, atol=0)


def test_a_log_std_bound_on_more_entries_than_the_action_has_is_refused():
    from lstc_jax.agents import make_trainer
    from lstc_jax.testing.probe_envs import TargetProbe

    env = TargetProbe()
    config = StaticConfig(algo="ppo", num_envs=4, rollout_length=4, num_minibatches=1,
                          window_length=2, log_std_bound_dims=env.action_size + 1)
    with pytest.raises(ValueError, match=rf"log_std_bound_dims must be in \[0, {env.action_size}\]"):
        make_trainer(config, env, env.default_params)


def test_the_env_state_entries_added_over_releases_name_safedrive_batch_state_leaves():
    """Each ``runner/...`` path of ``train.ENTRIES_ADDED_OVER_RELEASES`` names a leaf of a
    SafeDrive train state's runner (its state dict, built from shapes alone), and
    ``checkpoint.with_entries_from`` puts a stripped one back."""
    import envs
    from flax import serialization

    from lstc_jax import checkpoint as ckpt
    from lstc_jax.train import ENTRIES_ADDED_OVER_RELEASES

    env = envs.make("SafeDrive-v0")
    batch = envs.AutoResetBatch(env, 2)
    batch_state = jax.eval_shape(batch.reset, jax.random.key(0), env.default_params)[0]
    template = {"runner": {"env_state": serialization.to_state_dict(batch_state)}}
    paths = [p for p in ENTRIES_ADDED_OVER_RELEASES if p.startswith("runner/")]
    assert paths
    for path in paths:
        *parents, leaf = path.split("/")
        node = template
        for name in parents:
            node = node[name]
        assert leaf in node, path
        stripped = jax.tree.map(lambda x: x, template)  # a copy of the nested dicts
        node = stripped
        for name in parents:
            node = node[name]
        del node[leaf]
        restored = ckpt.with_entries_from(stripped, template, (path,))
        for name in parents:
            restored = restored[name]
        assert restored[leaf] is not None and restored[leaf].shape == (2, 3), path

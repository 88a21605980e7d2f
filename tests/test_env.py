"""envs.safedrive.env and envs.wrappers: the functional API end to end.

Every test reuses the jitted functions of ``env_fixtures`` (one compile each per process):
single-env ``reset1``/``step1``, batched ``reset_batch``, the open-loop ``rollout_open`` scan,
the scripted lane keeper ``rollout_ctrl`` and the ``AutoResetBatch`` scan. Params variants only
change leaf values, so they share those compiles.
"""
from __future__ import annotations

import math
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
import envs.wrappers
from envs.safedrive import controllers, observation, reward
from envs.safedrive.config import EnvConfig
from envs.safedrive.types import FEASIBLE, INFEASIBLE

from env_fixtures import (ACCIDENTS_ONLY, AUTO_BATCH, CONFIG, CTRL_BATCH, EMPTY, ENV,
                          OPEN_STEPS, RESET_BATCH, auto_batch_fn, float_leaves, keys, params,
                          reset1, reset_batch, rollout_ctrl, rollout_open, single_segment_road,
                          road, shapely_box, step1, to_numpy, tree_index, tree_stack)

W = CONFIG.lane_width
ROAD_W = CONFIG.num_lanes * W
LIDAR = slice(19, 19 + CONFIG.num_lidar_rays)


def first_true(x):
    """Index of the first True along the last axis (-1 when none)."""
    x = np.asarray(x)
    return np.where(x.any(-1), np.argmax(x, -1), -1)


def assert_trees_close(a, b, atol=1e-5):
    la, lb = jax.tree_util.tree_leaves(to_numpy(a)), jax.tree_util.tree_leaves(to_numpy(b))
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, atol=atol, rtol=1e-5)
        else:
            np.testing.assert_array_equal(x, y)


def assert_trees_equal(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(to_numpy(a)), jax.tree_util.tree_leaves(to_numpy(b))):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------------------ observation
def test_reset_observation_closed_forms():
    """At reset on an empty road: MetaDrive's normalisations of a car at rest, aligned with its
    lane, 5 m into the 10 m entrance road of the first block (then a 40 m road)."""
    states, ts = reset_batch(keys(100, RESET_BATCH), params(**EMPTY))
    obs = np.asarray(ts.obs)
    d = np.asarray(states.ego.d)
    assert obs.shape == (RESET_BATCH, 49) and obs.dtype == np.float32
    np.testing.assert_allclose(obs[:, 0], d / 18.0, atol=1e-6)            # left edge / 18
    np.testing.assert_allclose(obs[:, 1], (ROAD_W - d) / 18.0, atol=1e-6)  # right edge / 18
    np.testing.assert_allclose(obs[:, 2], 0.5, atol=1e-6)                  # aligned
    np.testing.assert_allclose(obs[:, 3], 1.0 / 81.0, atol=1e-6)           # (0 km/h + 1) / 81
    np.testing.assert_allclose(obs[:, 4:7], 0.5, atol=1e-6)                # steering, last action
    np.testing.assert_allclose(obs[:, 7], 0.0, atol=1e-6)                  # yaw rate
    np.testing.assert_allclose(obs[:, 8], 0.5, atol=1e-6)                  # lane centre
    # Checkpoints: the ends of the 10 m and the 40 m roads at the road's middle (5.25 m).
    lateral = (d - 0.5 * ROAD_W) / 50.0  # checkpoint to the left of the ego is positive
    np.testing.assert_allclose(obs[:, 9], (5.0 / 50.0 + 1) / 2, atol=1e-5)
    np.testing.assert_allclose(obs[:, 10], (lateral + 1) / 2, atol=1e-5)
    np.testing.assert_allclose(obs[:, 14], (45.0 / 50.0 + 1) / 2, atol=1e-5)
    np.testing.assert_allclose(obs[:, 15], (lateral + 1) / 2, atol=1e-5)
    np.testing.assert_allclose(obs[:, [11, 16]], 0.0)                      # no bend
    np.testing.assert_allclose(obs[:, [12, 13, 17, 18]], 0.5)              # straight
    np.testing.assert_array_equal(obs[:, LIDAR], 1.0)                      # nothing within 50 m
    assert set(np.round(d, 4)) == {1.75, 5.25, 8.75}
    info = ts.info
    for flag in (info.crash_vehicle, info.crash_object, info.out_of_road, info.arrive_dest):
        assert not np.asarray(flag).any()
    np.testing.assert_array_equal(ts.reward, 0.0)
    np.testing.assert_array_equal(ts.cost, 0.0)
    np.testing.assert_array_equal(ts.obs, ts.final_obs)
    total = np.array([float(r.route_s0[r.route_length - 1] + r.length[r.route[r.route_length - 1]])
                      for r in (tree_index(road(states, params(**EMPTY)), i) for i in range(4))])
    np.testing.assert_allclose(np.asarray(info.route_completion)[:4], 5.0 / total, rtol=1e-5)
    np.testing.assert_array_equal(info.feasibility, FEASIBLE)  # at rest, aligned, nothing near


@pytest.mark.parametrize("turn", ["left", "right"])
def test_checkpoint_bend_features_of_an_arc(turn):
    """Navigation features 3-5 of a checkpoint on an arc: the radius of the road's middle over
    (60 m + road width), the clockwise flag and the angle / 135 deg, against the generator's
    own centre radius (the reference line is the left edge: the inner edge of a left turn and
    the outer edge of a right turn)."""
    centre_radius, angle = 40.0, math.radians(90.0)
    sign = 1.0 if turn == "left" else -1.0
    ref_radius = centre_radius - sign * 0.5 * ROAD_W
    road = single_segment_road(0.0, 0.0, 0.0, angle * ref_radius, sign / ref_radius)
    nav = np.asarray(jax.jit(observation.navigation_features)(
        road, jnp.int32(0), jnp.array([0.0, -5.25]), jnp.float32(0.0)))
    np.testing.assert_allclose(nav[2], centre_radius / (60.0 + ROAD_W), atol=1e-5)
    assert nav[3] == (1.0 if turn == "right" else 0.0)
    np.testing.assert_allclose(nav[4], (90.0 / 135.0 + 1.0) / 2.0, atol=1e-5)


@pytest.mark.parametrize("turn", ["left", "right"])
def test_curve_references_use_the_radius_at_the_ego(turn):
    """srlnbc's yaw-rate reference v / R and steering reference +-atan(2.469 / R) / 40 deg, R the
    radius of the circle the ego is on: R_ref + d on a left turn, R_ref - d on a right turn."""
    sign = 1.0 if turn == "left" else -1.0
    ref_radius, d, v = 40.0, 5.25, 10.0
    road = single_segment_road(0.0, 0.0, 0.0, 30.0, sign / ref_radius)
    radius = ref_radius + sign * d
    yaw_ref, steer_ref = jax.jit(reward.curve_references)(road, jnp.int32(0), jnp.float32(d),
                                                          jnp.float32(v))
    np.testing.assert_allclose(float(yaw_ref), v / radius, rtol=1e-5)
    steer = sign * math.degrees(math.atan(2.469 / radius)) / 40.0
    np.testing.assert_allclose(float(steer_ref), steer, rtol=1e-5)


def place_objects(state, box=None, circle=None):
    """The state with its accident objects and traffic replaced by one box and/or one circle.

    ``box``: (x, y, heading, length, width, is_vehicle); ``circle``: (x, y, radius)."""
    o = state.objects
    o = o.replace(box_valid=jnp.zeros_like(o.box_valid),
                  circle_valid=jnp.zeros_like(o.circle_valid))
    if box is not None:
        x, y, h, length, width, is_vehicle = box
        o = o.replace(
            box_xy=o.box_xy.at[0].set(jnp.array([x, y])), box_heading=o.box_heading.at[0].set(h),
            box_length=o.box_length.at[0].set(length), box_width=o.box_width.at[0].set(width),
            box_valid=o.box_valid.at[0].set(True),
            box_is_vehicle=o.box_is_vehicle.at[0].set(is_vehicle),
            box_seg=o.box_seg.at[0].set(state.ego.seg), box_s=o.box_s.at[0].set(10.0),
            box_d=o.box_d.at[0].set(state.ego.d))
    if circle is not None:
        x, y, r = circle
        o = o.replace(circle_xy=o.circle_xy.at[0].set(jnp.array([x, y])),
                      circle_radius=o.circle_radius.at[0].set(r),
                      circle_valid=o.circle_valid.at[0].set(True))
    traffic = state.traffic.replace(valid=jnp.zeros_like(state.traffic.valid))
    return state.replace(objects=o, traffic=traffic)


def ahead(state, dist):
    h = float(state.ego.kin.heading)
    return float(state.ego.kin.x) + dist * math.cos(h), float(state.ego.kin.y) + dist * math.sin(h)


def test_lidar_reads_a_placed_cone():
    state, _ = reset1(jax.random.key(7), params(**EMPTY))
    x, y = ahead(state, 20.0)
    state = place_objects(state, circle=(x, y, 0.2))
    _, ts = step1(state, jnp.zeros(2), params(**EMPTY))  # at rest, no throttle: stays put
    lidar = np.asarray(ts.obs[LIDAR])
    np.testing.assert_allclose(lidar[0], (20.0 - 0.2) / 50.0, atol=1e-4)  # ray 0: straight ahead
    assert np.all(lidar[1:] == 1.0)  # 12 degrees off at 20 m misses a 0.2 m cone
    ttc = float(ts.info.min_ttc)
    assert not math.isfinite(ttc) or ttc > 5.0  # nothing moves


# ------------------------------------------------------------------------- any action sequence
action_value = st.one_of(
    st.floats(-1.0, 1.0, width=32),
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e30, -1e30]),
)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**20), st.lists(st.tuples(action_value, action_value),
                                       min_size=OPEN_STEPS, max_size=OPEN_STEPS),
       st.sampled_from([dict(), dict(traffic_density=0.5, accident_prob=1.0)]))
def test_observations_stay_in_unit_box_and_state_finite_for_any_actions(seed, actions, overrides):
    actions = np.asarray(actions, np.float32)
    state, ts0 = reset1(jax.random.key(seed), params(**overrides))
    final, (states, ts) = rollout_open(state, jnp.asarray(actions), params(**overrides))
    obs = np.asarray(ts.obs)
    assert np.all(np.isfinite(obs)) and obs.min() >= 0.0 and obs.max() <= 1.0
    assert np.all(np.isfinite(np.asarray(ts.reward))) and np.all(np.isfinite(np.asarray(ts.cost)))
    # Non-finite action entries are counted and replaced by 0 (then clipped to [-1, 1]).
    nonfinite = (~np.isfinite(actions)).sum(axis=1)
    np.testing.assert_array_equal(np.asarray(ts.info.nonfinite_action), nonfinite)
    sanitized = np.clip(np.where(np.isfinite(actions), actions, 0.0), -1.0, 1.0)
    # (XLA flushes subnormal floats to zero: compared with a tiny absolute tolerance.)
    np.testing.assert_allclose(np.asarray(states.ego.last_action), sanitized, rtol=0, atol=1e-37)
    # Every float leaf of every state is finite (the TTC is documented as inf when nothing
    # approaches: checked separately to be a non-negative number, never NaN).
    ttc = np.asarray(states.info.min_ttc)
    assert not np.isnan(ttc).any() and (ttc >= 0).all()
    no_ttc = states.replace(info=states.info.replace(min_ttc=jnp.zeros_like(states.info.min_ttc)))
    chex.assert_tree_all_finite(float_leaves(no_ttc))
    chex.assert_tree_all_finite(float_leaves(ts.info.replace(min_ttc=jnp.zeros(()))))
    # Speed never negative, heading wrapped.
    kin = states.ego.kin
    assert (np.asarray(kin.speed) >= 0).all()
    assert (np.abs(np.asarray(kin.heading)) <= math.pi + 1e-6).all()


def test_state_is_finite_including_ttc():
    """The issue: 'no state ever becomes NaN or infinite' (info.min_ttc is inf when nothing
    approaches: a bound such as 1e3 s would keep the state finite)."""
    state, _ = reset1(jax.random.key(0), params(**EMPTY))
    chex.assert_tree_all_finite(float_leaves(state))


# ------------------------------------------------------------------------------ determinism
def test_same_key_same_episode_and_other_keys_differ():
    p = params()
    actions = jnp.tile(jnp.array([[0.05, 0.8]]), (OPEN_STEPS, 1))
    s1, t1 = reset1(jax.random.key(42), p)
    s2, t2 = reset1(jax.random.key(42), p)
    assert_trees_equal(s1, s2)
    assert_trees_equal(rollout_open(s1, actions, p), rollout_open(s2, actions, p))
    s3, t3 = reset1(jax.random.key(43), p)
    differs = [not np.array_equal(a, b) for a, b in zip(float_leaves(s1), float_leaves(s3))]
    assert sum(differs) > 5


def test_jit_equals_eager():
    p = params()
    state, _ = reset1(jax.random.key(5), p)
    eager_state, jit_state = state, state
    for a in (jnp.array([0.3, 1.0]), jnp.array([-0.2, 0.5])):
        eager_state, eager_ts = ENV.step(eager_state, a, p)
        jit_state, jit_ts = step1(jit_state, a, p)
        assert_trees_close(eager_ts, jit_ts, atol=1e-5)
        assert_trees_close(eager_state, jit_state, atol=1e-5)


@pytest.mark.slow
def test_jit_equals_eager_reset():
    p = params()
    assert_trees_close(ENV.reset(jax.random.key(5), p), reset1(jax.random.key(5), p))


def test_vmapped_reset_equals_one_by_one():
    p = params()
    ks = keys(200, RESET_BATCH)
    states, ts = reset_batch(ks, p)
    for i in (0, 17, 63):
        s, t = reset1(ks[i], p)
        assert_trees_close(tree_index(states, i), s, atol=1e-5)
        assert_trees_close(tree_index(ts, i), t, atol=1e-5)


def test_step_is_traced_once_per_shape():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def traced_step(state, action, p):
        return ENV.step(state, action, p)

    chex.clear_trace_counter()
    # Different states, actions and params values of one shape: one trace (and one compile).
    variants = [params(), params(**EMPTY), params(horizon=20, traffic_density=0.3),
                params(accident_prob=1.0, success_reward=3.0)]
    for k, p in enumerate(variants):
        state, _ = reset1(jax.random.key(k), p)
        traced_step(state, jnp.array([0.1 * k, jnp.nan]), p)
    # A new shape (a map bank of 1 map) is a second trace, which the counter refuses.
    one_map = params().replace(maps=jax.tree_util.tree_map(lambda x: x[:1], params().maps))
    state, _ = reset1(jax.random.key(0), params())
    with pytest.raises(AssertionError):
        traced_step(state, jnp.zeros(2), one_map)


def _avals(tree):
    return [(jax.tree_util.keystr(path), x.shape, x.dtype, x.weak_type)
            for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]]


@pytest.mark.parametrize("env_id", ["SafeDrive-v0", "SafeDrive-v1"])
def test_reset_and_step_return_states_of_one_type(env_id):
    """A state leaf that reset makes weakly typed (or of another dtype) and step makes strong
    compiles every jitted step twice: once for the first state, once for the ones after."""
    env = envs.make(env_id)
    p = env.default_params
    state = jax.eval_shape(env.reset, jax.random.key(0), p)[0]
    assert _avals(jax.eval_shape(env.step, state, jnp.zeros(2), p)[0]) == _avals(state)
    batch = envs.wrappers.AutoResetBatch(env, 3)
    batch_state = jax.eval_shape(batch.reset, jax.random.key(0), p)[0]
    after = jax.eval_shape(batch.step, batch_state, jnp.zeros((3, 2)), p)[0]
    assert _avals(after) == _avals(batch_state)


def test_params_overrides_keep_the_default_dtypes():
    """An override given as a Python int (``traffic_density=0``) must not change a leaf's dtype:
    otherwise the jitted step retraces (and batching params of mixed dtypes fails)."""
    base = jax.tree_util.tree_leaves(params())
    for overrides in (dict(traffic_density=0, accident_prob=1),
                      dict(success_reward=10, horizon=20)):
        other = jax.tree_util.tree_leaves(ENV.make_params(**overrides))
        for a, b in zip(base, other):
            assert (a.dtype, a.weak_type) == (b.dtype, b.weak_type), overrides


# ------------------------------------------------------------------------------ auto-reset
def auto_reference(k, actions, p):
    """One env alone, stepped with step1; its episode e >= 1 starts from
    ``reset(start_key(base_key, e))``, the wrapper's per-env keying."""
    state, _ = reset1(k, p)
    base = jax.random.fold_in(k, AUTO_BASE_SALT)
    episode = 0
    out = []
    for a in actions:
        state, ts = step1(state, a, p)
        final_obs = ts.obs
        if bool(ts.terminated | ts.truncated):
            episode += 1
            state, fresh = reset1(envs.wrappers.start_key(base, episode), p)
            out.append((ts, fresh.obs, final_obs))
        else:
            out.append((ts, ts.obs, final_obs))
    return out


AUTO_BASE_SALT = 0x5EED
AUTO_PARAMS = dict(horizon=12)


def _auto_run(key_list, actions, p, large_slots=None):
    _, run = auto_batch_fn(len(key_list), large_slots)
    return run(jnp.stack(key_list), actions, p)


@pytest.fixture(scope="module")
def auto_case():
    p = params(**AUTO_PARAMS)
    env_keys = list(keys(300, AUTO_BATCH))
    actions = jax.random.uniform(jax.random.key(301), (OPEN_STEPS, AUTO_BATCH, 2), minval=-1.0,
                                 maxval=1.0)
    actions = actions.at[:, :, 1].set(jnp.abs(actions[:, :, 1]))  # mostly driving forward
    actions = actions.at[:, 0].set(jnp.array([0.6, 1.0]))  # envs 0 and 1 leave the road
    actions = actions.at[:, 1].set(jnp.array([-0.6, 1.0]))
    actions = actions.at[3, 2].set(jnp.array([jnp.nan, jnp.inf]))
    # Enough refresh slots that no cache runs dry: every episode start is a fresh reset.
    final, ts = _auto_run(env_keys, actions, p, large_slots=AUTO_BATCH)
    return p, env_keys, actions, to_numpy(ts), to_numpy(final)


def test_auto_reset_batch_env_follows_its_trajectory_alone(auto_case):
    p, env_keys, actions, ts, final = auto_case
    done = ts.terminated | ts.truncated
    num_done = done.sum(axis=1)
    # Steps with one end (the small refresh) and with many (the large one).
    assert (num_done == 1).any() and (num_done > 1).any()
    assert (ts.terminated.any()) and (ts.truncated.any())
    assert (final.repeats == 0).all()
    np.testing.assert_array_equal(final.episode, done.sum(axis=0))
    for i in range(AUTO_BATCH):
        ref = auto_reference(env_keys[i], actions[:, i], p)
        for t, (rts, obs_next, final_obs) in enumerate(ref):
            np.testing.assert_allclose(ts.final_obs[t, i], np.asarray(final_obs), atol=1e-5)
            np.testing.assert_allclose(ts.obs[t, i], np.asarray(obs_next), atol=1e-5)
            np.testing.assert_allclose(ts.reward[t, i], float(rts.reward), atol=1e-4)
            assert ts.cost[t, i] == float(rts.cost)
            assert ts.terminated[t, i] == bool(rts.terminated)
            assert ts.truncated[t, i] == bool(rts.truncated)
            assert ts.info.nonfinite_action[t, i] == int(rts.info.nonfinite_action)
            assert ts.info.step[t, i] == int(rts.info.step)


def test_auto_reset_obs_after_an_end_is_a_fresh_episode(auto_case):
    p, env_keys, actions, ts, _ = auto_case
    done = ts.terminated | ts.truncated
    ends = np.argwhere(done)
    assert len(ends) >= AUTO_BATCH
    for t, i in ends:
        obs = ts.obs[t, i]
        # A first observation: at rest, no last action, on a lane centre, aligned.
        np.testing.assert_allclose(obs[3], 1.0 / 81.0, atol=1e-6)
        np.testing.assert_allclose(obs[[2, 4, 5, 6, 8]], 0.5, atol=1e-6)
        assert obs[7] == 0.0
        assert not np.array_equal(obs, ts.final_obs[t, i])
    not_done = ~done
    np.testing.assert_array_equal(ts.obs[not_done], ts.final_obs[not_done])
    # Truncation at the horizon of 12 steps, counted from each episode's own start.
    assert (ts.info.step[ts.truncated] == AUTO_PARAMS["horizon"]).all()
    assert (ts.info.step <= AUTO_PARAMS["horizon"]).all()


def test_auto_reset_starts_are_never_shared(auto_case):
    """No two episodes (of one env or of two) start alike: each start is its own reset. The
    trajectory test shows the batch starts episode e of env i from exactly
    ``reset(start_key(base_i, e))``; here every such start of the run differs from every other
    in its random draws (the ego's engine force, the parked traffic)."""
    p, env_keys, actions, ts, final = auto_case
    draws = []
    for i, k in enumerate(env_keys):
        base = jax.random.fold_in(k, AUTO_BASE_SALT)
        starts = [reset1(k, p)[0]] + [reset1(envs.wrappers.start_key(base, e), p)[0]
                                      for e in range(1, int(final.episode[i]) + 1)]
        draws += [np.concatenate([np.ravel(st.ego.spec.max_accel),
                                  np.ravel(st.traffic.xy)]) for st in starts]
    assert len(draws) == AUTO_BATCH + int(final.episode.sum())
    for a in range(len(draws)):
        for b in range(a):
            assert not np.array_equal(draws[a], draws[b]), (a, b)


def test_auto_reset_is_deterministic(auto_case):
    p, env_keys, actions, ts, _ = auto_case
    _, again = _auto_run(env_keys, actions, p, large_slots=AUTO_BATCH)
    again = to_numpy(again)
    np.testing.assert_array_equal(again.obs, ts.obs)
    np.testing.assert_array_equal(again.reward, ts.reward)


def test_auto_reset_does_not_depend_on_the_position_in_the_batch(auto_case):
    p, env_keys, actions, ts, _ = auto_case
    perm = np.array([5, 2, 7, 0, 1, 6, 3, 4])
    _, ts_perm = _auto_run([env_keys[j] for j in perm], actions[:, perm], p,
                           large_slots=AUTO_BATCH)
    ts_perm = to_numpy(ts_perm)
    for pos, j in enumerate(perm):
        np.testing.assert_allclose(ts_perm.obs[:, pos], ts.obs[:, j], atol=1e-5)
        np.testing.assert_allclose(ts_perm.final_obs[:, pos], ts.final_obs[:, j], atol=1e-5)
        np.testing.assert_array_equal(ts_perm.terminated[:, pos], ts.terminated[:, j])
        np.testing.assert_array_equal(ts_perm.cost[:, pos], ts.cost[:, j])


def test_auto_reset_every_env_ending_on_every_step():
    """Horizon 1: all 8 envs end on every step while one cache is refreshed per step. The batch
    keeps stepping; the dry caches restart their env's last start and are counted."""
    p = params(horizon=1)
    env_keys = list(keys(310, AUTO_BATCH))
    actions = jnp.tile(jnp.array([0.0, 1.0]), (OPEN_STEPS, AUTO_BATCH, 1))
    final, ts = _auto_run(env_keys, actions, p, large_slots=1)
    ts, final = to_numpy(ts), to_numpy(final)
    assert ts.truncated.all() and (ts.info.step == 1).all()
    # Every step's new obs is a first observation (at rest), fresh or repeated.
    np.testing.assert_allclose(ts.obs[:, :, 3], 1.0 / 81.0, atol=1e-6)
    # One fresh start per step after the first (the initial caches were all fresh), so of
    # T * B ends, B + (T - 1) took a fresh start and the rest repeated one.
    T, B = OPEN_STEPS, AUTO_BATCH
    assert final.episode.sum() == B + (T - 1)
    assert final.repeats.sum() == T * B - (B + (T - 1))
    # A repeat restarts the env's previous start: the obs equals that env's one before.
    for t in range(1, T):
        for i in range(B):
            if np.array_equal(ts.obs[t, i], ts.obs[t - 1, i]):
                continue
            assert any(not np.array_equal(ts.obs[t, i], ts.obs[u, i]) for u in range(t))


# ------------------------------------------------------------------------- the lane keeper
def one_state_per_map(p, num_maps=CTRL_BATCH):
    """A reset state on each map of the bank (searching keys), stacked."""
    chosen = {}
    seed = 400
    while len(chosen) < num_maps:
        states, _ = reset_batch(keys(seed, RESET_BATCH), p)
        for j, m in enumerate(np.asarray(states.map_index)):
            chosen.setdefault(int(m), tree_index(states, j))
        seed += 1
    return tree_stack([chosen[m] for m in range(num_maps)])


def drive(states, target_speed, p, lanes=None):
    if lanes is None:
        lanes = jnp.floor(states.ego.d / W)
    speeds = jnp.full((CTRL_BATCH,), target_speed, jnp.float32)
    final, (ts, extra) = rollout_ctrl(states, jnp.asarray(lanes, jnp.float32), speeds, p)
    return to_numpy(ts), to_numpy(extra)


@pytest.fixture(scope="module")
def lane_keeper():
    p = params(**EMPTY)
    states = one_state_per_map(p)
    ts, extra = drive(states, 8.0, p)
    return to_numpy(ENV.with_road(states, p)), ts, extra


def test_lane_keeper_reaches_the_destination_on_most_training_maps(lane_keeper):
    states, ts, _ = lane_keeper
    assert sorted(states.map_index) == list(range(CTRL_BATCH))
    done = ts.terminated | ts.truncated
    first = first_true(done)
    arrived = np.array([first[b] >= 0 and ts.info.arrive_dest[b, first[b]]
                        for b in range(CTRL_BATCH)])
    assert arrived.sum() >= 0.9 * CTRL_BATCH, arrived
    for b in np.flatnonzero(arrived):
        t = first[b]
        assert ts.terminated[b, t] and not ts.truncated[b, t]
        assert ts.info.route_completion[b, t] > 0.95
        assert not ts.info.out_of_road[b, :t + 1].any()
        assert (ts.cost[b, :t + 1] == 0).all()
        rc = ts.info.route_completion[b, :t + 1]
        assert (np.diff(rc) >= -1e-6).all() and rc[0] < 0.05
        np.testing.assert_array_equal(ts.info.step[b, :t + 1], np.arange(1, t + 2))


def test_arrival_gives_the_success_reward(lane_keeper):
    states, ts, _ = lane_keeper
    first = first_true(ts.info.arrive_dest)
    checked = 0
    for b in range(CTRL_BATCH):
        t = first[b]
        if t < 0:
            continue
        road = tree_index(states.road, b)
        last_seg = road.route[road.route_length - 1]
        assert road.curvature[last_seg] == 0.0  # no curve references on the final road
        obs = ts.obs[b, t]
        yaw, steer = obs[7], 2.0 * obs[5] - 1.0
        # +10 replaces the dense reward, then srlnbc's penalties are subtracted.
        np.testing.assert_allclose(ts.reward[b, t], 10.0 - 0.4 * yaw**2 - 0.4 * steer**2, atol=1e-5)
        assert ts.reward[b, t - 1] < 2.0  # a dense step reward is far below +10
        checked += 1
    assert checked >= 18


def test_lane_keeper_episode_has_positive_return_close_to_the_route_length(lane_keeper):
    states, ts, extra = lane_keeper
    first = first_true(ts.terminated | ts.truncated)
    for b in range(CTRL_BATCH):
        t = first[b] if first[b] >= 0 else ts.reward.shape[1] - 1
        ret = ts.reward[b, :t + 1].sum()
        assert ret > 0.0
        road = tree_index(states.road, b)
        rl = int(road.route_length)
        total = float(road.route_s0[rl - 1] + road.length[road.route[rl - 1]])
        dense = ts.reward[b, :t].sum()  # before the arrival step
        # Progress (about the route length) plus 0.1 * v/80 per step, minus small penalties.
        speed_part = 0.1 * (extra["speed"][b, :t] * 3.6 / 80.0).sum()
        assert 0.85 * total < dense - speed_part < 1.15 * total, (b, dense, speed_part, total)


def test_lane_keeper_at_low_speed_is_labelled_feasible(lane_keeper):
    _, ts, extra = lane_keeper
    first = first_true(ts.terminated | ts.truncated)
    labels = np.concatenate([ts.info.feasibility[b, :first[b]] for b in range(CTRL_BATCH)])
    speeds = np.concatenate([ts.info.speed_kmh[b, :first[b]] for b in range(CTRL_BATCH)])
    assert speeds.max() <= 30.0
    assert np.mean(labels == FEASIBLE) > 0.95


def test_speed_over_35_kmh_is_infeasible():
    p = params(**EMPTY)
    states = one_state_per_map(p)
    ts, extra = drive(states, 14.0, p)  # about 50 km/h
    first = first_true(ts.terminated | ts.truncated)
    fast = np.zeros_like(ts.info.speed_kmh, bool)
    mid = np.zeros_like(fast)
    for b in range(CTRL_BATCH):
        t = first[b] if first[b] >= 0 else fast.shape[1]
        fast[b, :t] = ts.info.speed_kmh[b, :t] > 35.0
        mid[b, :t] = (ts.info.speed_kmh[b, :t] > 30.0) & (ts.info.speed_kmh[b, :t] <= 35.0)
    assert fast.sum() > 1000 and mid.sum() > 10
    np.testing.assert_array_equal(ts.info.feasibility[fast], INFEASIBLE)
    assert (ts.info.feasibility[mid] != FEASIBLE).all()  # over the feasible 30 km/h
    np.testing.assert_allclose(ts.info.speed_kmh, extra["speed"] * 3.6, rtol=1e-5)
    # And a reward of 0.1 * v / 80 for speed: the dense reward grows with speed.
    assert ts.reward[fast].mean() > 1.2


def test_traffic_cars_never_drive_through_each_other():
    """The lane keeper drives through the paper's traffic (0.12, accidents 0.8), triggering each
    block's parked cars; at no step do two traffic cars overlap (shapely), and every car stays
    on the road moving forward."""
    p = params()
    states, _ = reset_batch(keys(700, RESET_BATCH), p)
    states = tree_index(states, jnp.arange(CTRL_BATCH))
    ts, extra = drive(states, 8.0, p)
    length = np.asarray(states.traffic.spec.length)
    width = np.asarray(states.traffic.spec.width)
    xy, heading, valid = extra["car_xy"], extra["car_heading"], extra["car_valid"]
    assert extra["car_active"].any(axis=(1, 2)).sum() >= CTRL_BATCH // 2  # traffic was triggered
    moved = (extra["car_speed"] > 1.0).sum()
    assert moved > 1000
    pairs = 0
    for b in range(CTRL_BATCH):
        for t in range(xy.shape[1]):
            idx = np.flatnonzero(valid[b, t])
            pts = xy[b, t, idx]
            close = np.argwhere(np.linalg.norm(pts[:, None] - pts[None], axis=-1) < 6.2)
            for u, v in close:
                if u >= v:
                    continue
                i, j = idx[u], idx[v]
                a = shapely_box(*xy[b, t, i], heading[b, t, i], length[b, i], width[b, i])
                c = shapely_box(*xy[b, t, j], heading[b, t, j], length[b, j], width[b, j])
                pairs += 1
                assert a.intersection(c).area < 1e-6, (b, t, i, j)
    d = extra["car_d"][valid]
    assert d.min() >= 0.0 and d.max() <= ROAD_W
    assert (extra["car_speed"] >= 0.0).all()


# ------------------------------------------------------------------ accidents, crashes, cost
def accident_lane_of_block1(state):
    """The lane of the scene on the first block after the first (accident_prob=1)."""
    o = state.objects
    cones = np.asarray(o.circle_valid[:12])
    if cones.all():
        return int(np.clip(np.floor(float(o.circle_d[5]) / W), 0, 2)), "cone"
    assert bool(o.box_valid[0])
    kind = "broken car" if bool(o.box_is_vehicle[0]) else "barrier"
    return int(np.floor(float(o.box_d[0]) / W)), kind


def test_driving_into_an_accident_lane_produces_cost():
    p = params(**ACCIDENTS_ONLY)
    states, _ = reset_batch(keys(500, RESET_BATCH), p)
    states = tree_index(states, jnp.arange(CTRL_BATCH))
    lanes, kinds = zip(*[accident_lane_of_block1(tree_index(states, b)) for b in range(CTRL_BATCH)])
    ts, extra = drive(states, 15.0, p, lanes=np.array(lanes))
    assert len(set(kinds)) >= 2
    done_first = first_true(ts.terminated | ts.truncated)
    crash = ts.info.crash_object | ts.info.crash_vehicle
    hits = 0
    for b in range(CTRL_BATCH):
        end = done_first[b] if done_first[b] >= 0 else crash.shape[1]
        c = np.flatnonzero(crash[b, :end])
        if len(c) == 0:
            continue
        hits += 1
        t = c[0]
        assert ts.cost[b, t] == 1.0
        assert ts.info.feasibility[b, t] == INFEASIBLE
        assert not ts.terminated[b, t] and not ts.truncated[b, t]  # a crash does not end it
        assert not ts.info.out_of_road[b, t]
        if kinds[b] in ("cone", "barrier"):
            assert ts.info.crash_object[b, t] and not ts.info.crash_vehicle[b, t]
        # The contact repeats (cost every contact step) and the episode goes on.
        assert ts.cost[b, t:end].sum() >= 2 and end > t + 1
        np.testing.assert_array_equal(ts.cost[b, :end][crash[b, :end]], 1.0)
        # Before the contact the ego was near its target speed: full throttle into the scene.
        assert extra["speed"][b, :t].max() > 10.0
    assert hits >= 0.9 * CTRL_BATCH, hits


def drive_into_placed_obstacle(what, p):
    state, _ = reset1(jax.random.key(11), p)
    x, y = ahead(state, 11.0)
    h = float(state.ego.kin.heading)
    if what == "broken car":
        state = place_objects(state, box=(x, y, h, 4.6, 1.85, True))
    elif what == "barrier":
        state = place_objects(state, box=(x, y, h + math.pi / 2, 0.3, 2.0, False))
    else:
        state = place_objects(state, circle=(x, y, 0.2))
    actions = jnp.tile(jnp.array([[0.0, 1.0]]), (OPEN_STEPS, 1))  # straight, full throttle
    _, (states, ts) = rollout_open(state, actions, p)
    along = (np.asarray(states.ego.kin.x) - float(state.ego.kin.x)) * math.cos(h) + \
        (np.asarray(states.ego.kin.y) - float(state.ego.kin.y)) * math.sin(h)
    return to_numpy(states), to_numpy(ts), along


CRASH_PENALTIES = dict(crash_vehicle_penalty=5.0, crash_object_penalty=3.0)


@pytest.mark.parametrize("what", ["broken car", "barrier", "cone"])
def test_full_throttle_straight_into_a_placed_obstacle(what):
    p = params(**EMPTY, **CRASH_PENALTIES)
    states, ts, along = drive_into_placed_obstacle(what, p)
    crash = ts.info.crash_vehicle if what == "broken car" else ts.info.crash_object
    other = ts.info.crash_object if what == "broken car" else ts.info.crash_vehicle
    t = first_true(crash)
    assert t > 5, "the ego needs a few steps to reach the obstacle"
    assert not other.any()
    assert ts.cost[t] == 1.0 and (ts.cost[:t] == 0.0).all()
    assert not ts.terminated.any() and not ts.info.out_of_road.any()  # a crash does not end it
    # The crash penalty replaces the dense reward; no yaw, no steering: no srlnbc penalty.
    np.testing.assert_allclose(ts.reward[t], -5.0 if what == "broken car" else -3.0, atol=1e-6)
    assert ts.info.feasibility[t] == INFEASIBLE
    # Just before the contact the time to collision was under 1 s: infeasible already.
    assert ts.info.min_ttc[t - 1] <= 1.0 and ts.info.feasibility[t - 1] == INFEASIBLE
    assert ts.info.min_ttc[0] > 1.0
    np.testing.assert_array_equal(ts.cost[crash], 1.0)
    # Nothing bounces back: the ego never moves backwards along its heading.
    assert (np.diff(along) >= -1e-5).all()
    speed = ts.info.speed_kmh
    if what == "broken car":
        # An inelastic hit on a standing 1230 kg car: the ego keeps m_e / (m_e + m_c) of its
        # speed (MetaDrive's recorded hits on a 1200 kg car: 0.41-0.46), and shoves the car
        # ahead instead of stopping dead against it.
        ratio = 1100.0 / (1100.0 + 1230.0)
        assert 0.4 < speed[t] / speed[t - 1] < 0.55
        np.testing.assert_allclose(speed[t] / speed[t - 1], ratio, rtol=0.1)
        box = states.objects.box_xy[:, 0]  # (T, 2): the placed car
        heading = states.ego.kin.heading[0]
        moved = ((box[t:] - box[t - 1]) @ np.array([math.cos(heading), math.sin(heading)]))
        assert moved[-1] > 1.0 and (np.diff(moved) >= -1e-5).all()
        assert along.max() > 11.0 - 4.6  # the ego follows the car it pushes
    else:
        # Light objects (MetaDrive: a 2 kg cone, a 10 kg barrier) do not stop the ego: it drives
        # through, at full throttle, and pays cost on each of the consecutive steps of overlap;
        # the object stays where it is (and in the lidar scan).
        assert (np.diff(speed[t - 1:t + 3]) > 0).all()
        assert crash[t:t + 2].all() and crash.sum() >= 2
        run = np.flatnonzero(crash)
        np.testing.assert_array_equal(run, np.arange(run[0], run[0] + len(run)))
        assert along.max() > 12.0  # past the object (a solid one held it short of 11 m)
        if what == "cone":
            assert states.objects.circle_valid[:, 0].all()
        else:
            assert states.objects.box_valid[:, 0].all()


def with_one_car(state, p, ds, speed=0.0, pushed=False, slot=0):
    """``state`` with one traffic car (in traffic slot ``slot``) driving in the ego's lane,
    ``ds`` metres along the road from the ego's centre, at ``speed`` (m/s)."""
    from envs.safedrive.road import frenet_to_world

    r = road(state, p)
    seg, lane_width = state.ego.seg, r.lane_width[state.ego.seg]
    lane = jnp.floor(state.ego.d / lane_width).astype(jnp.int32)
    s, d = state.ego.s + ds, (lane + 0.5) * lane_width
    xy, heading = frenet_to_world(r, seg, s, d)
    t = state.traffic
    i = slot
    t = t.replace(seg=t.seg.at[i].set(seg), s=t.s.at[i].set(s), d=t.d.at[i].set(d),
                  target_lane=t.target_lane.at[i].set(lane), speed=t.speed.at[i].set(speed),
                  heading=t.heading.at[i].set(heading), xy=t.xy.at[i].set(xy),
                  valid=t.valid.at[i].set(True), active=t.active.at[i].set(True),
                  pushed_by_ego=t.pushed_by_ego.at[i].set(pushed))
    return state.replace(traffic=t)


def test_a_car_the_ego_ran_into_does_not_yield_to_it():
    """Traffic yields to the ego in its lane, except a car the ego has just run into: that one
    drives on (MetaDrive's IDM does not see an ego localised on another lane), so a car waiting
    for the ego and an ego held by the car cannot stand locked together."""
    p = params(**EMPTY)
    state, _ = reset1(jax.random.key(5), p)
    # A standing car 9 m behind the standing ego, in its lane: it waits for the ego...
    waiting, _ = step1(with_one_car(state, p, -9.0), jnp.zeros(2), p)
    assert float(waiting.traffic.speed[0]) == 0.0
    # ...unless the ego ran into it on the last step: then it sets off (IDM from rest: 0.16 m/s
    # after one step) and the mark clears once they part.
    going, _ = step1(with_one_car(state, p, -9.0, pushed=True), jnp.zeros(2), p)
    assert float(going.traffic.speed[0]) > 0.1
    assert not bool(going.traffic.pushed_by_ego[0])
    # The ego driving into a standing car ahead marks it, and the car is not marked for a car
    # running into the ego from behind.
    ahead_state = with_one_car(state, p, 5.5)
    ahead_state = ahead_state.replace(ego=ahead_state.ego.replace(
        kin=ahead_state.ego.kin.replace(speed=jnp.float32(8.0))))
    _, (states, ts) = rollout_open(ahead_state, jnp.tile(jnp.array([[0.0, 1.0]]), (OPEN_STEPS, 1)), p)
    hit = np.asarray(ts.info.crash_vehicle)
    assert hit.any()
    pushed = np.asarray(states.traffic.pushed_by_ego[:, 0])
    np.testing.assert_array_equal(pushed, hit)
    behind_state = with_one_car(state, p, -5.5, speed=8.0)
    _, (states, ts) = rollout_open(behind_state, jnp.zeros((OPEN_STEPS, 2)), p)
    assert np.asarray(ts.info.crash_vehicle).any() and not np.asarray(states.traffic.pushed_by_ego).any()


def test_a_car_already_inside_the_ego_drives_out_of_it():
    """A car whose body already overlaps the standing ego (it crossed the ego's path, or the ego
    drove into its side) drives on out of it: held at its last pose, as a car running into the ego
    from behind is, it would stand inside the ego and cost every step (an LSTC policy met such
    20-30-step contacts at intersections). A car running in from behind is still held."""
    p = params(**EMPTY)
    state, _ = reset1(jax.random.key(5), p)
    inside = with_one_car(state, p, -2.0, speed=5.0)  # centre 2 m behind the ego's: overlapping
    _, (states, ts) = rollout_open(inside, jnp.zeros((OPEN_STEPS, 2)), p)
    hit = np.asarray(ts.info.crash_vehicle)
    assert hit[0] and not hit[-1]
    # In contact only while it drives the ~4.4 m out (about 5 m/s: under 1.5 s), never standing.
    assert hit.sum() <= 15, hit.sum()
    assert np.all(np.asarray(states.traffic.speed[:, 0]) > 0.0)
    # The same car 5.5 m behind (not yet touching) and closing is held at its last pose.
    behind = with_one_car(state, p, -5.5, speed=8.0)
    _, (states, ts) = rollout_open(behind, jnp.zeros((OPEN_STEPS, 2)), p)
    first = int(np.argmax(np.asarray(ts.info.crash_vehicle)))
    assert float(states.traffic.speed[first, 0]) == 0.0


@pytest.mark.parametrize("speed_kmh, overtakes", [(30.0, False), (15.0, True)])
def test_a_car_overtakes_only_off_the_normal_speed(speed_kmh, overtakes):
    """A car 15 m behind a leader of its own speed, the next lane empty, its decision due: at
    the normal 30 km/h it keeps its lane (MetaDrive's IDM overtakes only when the car and its
    leader are more than 3 km/h off it); at 15 km/h it moves over."""
    p = params(**EMPTY)
    state, _ = reset1(jax.random.key(5), p)
    speed = speed_kmh / 3.6
    state = with_one_car(with_one_car(state, p, 30.0, speed, slot=0), p, 45.0, speed, slot=1)
    t = state.traffic
    state = state.replace(traffic=t.replace(lane_change_phase=t.lane_change_phase.at[0].set(50)))
    lane_before = int(state.traffic.target_lane[0])
    for _ in range(2):  # leftward changes start on even steps, rightward on odd ones
        state, _ = step1(state, jnp.zeros(2), p)
    assert (int(state.traffic.target_lane[0]) != lane_before) == overtakes
    assert int(state.traffic.target_lane[1]) == lane_before  # the leader has nobody ahead


def test_a_car_changing_lanes_does_not_wait_for_objects_in_the_lane_it_leaves():
    """A standing car 8 m short of a barrier in its lane waits for it while it keeps its lane;
    once it has begun a change to the next lane it follows that lane's leader (none here), as
    MetaDrive's IDM does, so it sets off and moves across instead of crawling, stuck across two
    lanes, for as long as the barrier stands there."""
    from envs.safedrive.road import frenet_to_world

    p = params(**EMPTY)
    state, _ = reset1(jax.random.key(5), p)
    state = with_one_car(state, p, 15.0)
    r = road(state, p)
    t, o = state.traffic, state.objects
    t = t.replace(lane_change_phase=t.lane_change_phase.at[0].set(0))  # no overtaking decision
    seg, lane = t.seg[0], t.target_lane[0]
    w = r.lane_width[seg]
    other = jnp.where(lane + 1 < r.num_lanes[seg], lane + 1, lane - 1)
    box_s = t.s[0] + 8.0
    box_xy, box_heading = frenet_to_world(r, seg, box_s, t.d[0])
    state = state.replace(traffic=t, objects=o.replace(
        box_valid=o.box_valid.at[0].set(True), box_is_vehicle=o.box_is_vehicle.at[0].set(False),
        box_seg=o.box_seg.at[0].set(seg), box_s=o.box_s.at[0].set(box_s),
        box_d=o.box_d.at[0].set(t.d[0]), box_xy=o.box_xy.at[0].set(box_xy),
        box_heading=o.box_heading.at[0].set(box_heading),
        box_length=o.box_length.at[0].set(0.5), box_width=o.box_width.at[0].set(2.0)))
    standing = jnp.zeros((OPEN_STEPS, 2))

    _, (keeping, _) = rollout_open(state, standing, p)
    assert float(keeping.traffic.speed[:, 0].max()) < 0.2
    assert float(keeping.traffic.s[-1, 0]) < float(box_s) - 4.0

    start_d = t.d[0] + 0.3 * jnp.sign(other - lane) * w
    changing = state.replace(traffic=t.replace(target_lane=t.target_lane.at[0].set(other),
                                               d=t.d.at[0].set(start_d)))
    _, (moved, _) = rollout_open(changing, standing, p)
    assert float(moved.traffic.speed[-1, 0]) > 2.0
    target_d = (other + 0.5) * w
    assert float(jnp.abs(moved.traffic.d[-1, 0] - target_d)) < float(jnp.abs(start_d - target_d)) - 1.0


CONTACTS = "contacts.npz"


def _recorded_contacts(metadrive_data):
    """MetaDrive's straight (0 degree) "keep" runs: (kind, speed before the contact (m/s), speed
    ratio over the contact, consecutive contact steps, object length and width)."""
    d = np.load(metadrive_data / CONTACTS)
    at = list(d["step"]).index(0)
    rows = []
    for r in np.flatnonzero((d["angle_deg"] == 0) & (d["variant"] == "keep")):
        flags = (d["crash_vehicle"][r] | d["crash_object"][r])[at:]
        run = int(np.argmin(flags)) if not flags.all() else len(flags)
        before = float(d["ego_speed"][r, at - 1])
        after = float(min(d["ego_speed"][r, at], d["ego_speed"][r, at + 1]))
        rows.append((str(d["kind"][r]), before, after / before, run, float(d["obj_length"][r]),
                     float(d["obj_width"][r])))
    return rows


def test_contact_response_matches_metadrive_recordings(metadrive_data):
    """The ego at MetaDrive's recorded speeds (10-40 km/h) into a standing car, a barrier and a
    cone: the speed it keeps and how many steps the contact lasts, against the recording."""
    p = params(**EMPTY)
    rows = _recorded_contacts(metadrive_data)
    assert {r[0] for r in rows} == {"car", "barrier", "cone"} and len(rows) == 12
    for kind, before, ratio, run, length, width in rows:
        state, _ = reset1(jax.random.key(11), p)
        gap = 0.5 * (4.515 + length) + 1.5 * before * 0.1  # contact on the second step
        x, y = ahead(state, gap)
        h = float(state.ego.kin.heading)
        if kind == "cone":
            state = place_objects(state, circle=(x, y, 0.5 * length))
        else:
            state = place_objects(state, box=(x, y, h, length, width, kind == "car"))
        state = state.replace(ego=state.ego.replace(kin=state.ego.kin.replace(
            speed=jnp.float32(before))))
        # MetaDrive's "keep" holds the speed with a vanishing throttle.
        actions = jnp.tile(jnp.array([[0.0, 1e-5]]), (OPEN_STEPS, 1))
        _, (states, ts) = rollout_open(state, actions, p)
        ts = to_numpy(ts)
        flags = ts.info.crash_vehicle | ts.info.crash_object
        t = first_true(flags)
        assert 0 <= t <= 2, (kind, before)
        ours_run = int(np.argmin(flags[t:])) if not flags[t:].all() else len(flags) - t
        speed = ts.info.speed_kmh / 3.6
        ours_ratio = speed[t] / (speed[t - 1] if t > 0 else before)
        if kind == "car":
            # Inelastic: MetaDrive keeps 0.41-0.46 of the speed, SafeDrive m_e / (m_e + m_c).
            assert abs(ours_ratio - ratio) < 0.07, (kind, before, ours_ratio, ratio)
            assert ours_run <= max(run, 2), (kind, before, ours_run, run)
        else:
            # Driven through at (nearly) full speed, one contact step per 0.1 s of overlap.
            assert abs(ours_ratio - ratio) < 0.04, (kind, before, ours_ratio, ratio)
            assert abs(ours_run - run) <= max(1, 0.15 * run), (kind, before, ours_run, run)


def _replay_car_hit(metadrive_data, run, p):
    """SafeDrive driven as MetaDrive's recorded run ``run`` into a standing car (0 degrees): the
    ego at the recorded speed reaches the car on the second step, then gets the recorded actions.

    Returns (ours, theirs), each a dict of the contact steps over the recorded window, the
    car's displacement (m) and the ego's heading change (rad) over it."""
    d = np.load(metadrive_data / CONTACTS)
    at = list(d["step"]).index(0)
    window = int(d["valid"][run, at:].sum())
    before = float(d["ego_speed"][run, at - 1])
    state, _ = reset1(jax.random.key(11), p)
    x, y = ahead(state, 0.5 * (4.515 + 4.6) + 1.5 * before * 0.1)
    h = float(state.ego.kin.heading)
    state = place_objects(state, box=(x, y, h, 4.6, 1.85, True))
    state = state.replace(ego=state.ego.replace(kin=state.ego.kin.replace(
        speed=jnp.float32(before))))
    actions = np.concatenate([d["action"][run, at - 1:at], d["action"][run, at:at + window]])
    actions = np.pad(actions, ((0, OPEN_STEPS - len(actions)), (0, 0)))[:OPEN_STEPS]
    _, (states, ts) = rollout_open(state, jnp.asarray(actions, jnp.float32), p)
    states, ts = to_numpy(states), to_numpy(ts)
    t = first_true(ts.info.crash_vehicle)
    assert 0 <= t <= 2
    end = min(t + window, OPEN_STEPS) - 1
    ours = {"contacts": int(ts.info.crash_vehicle[t:end + 1].sum()),
            "car_moved": float(np.linalg.norm(states.objects.box_xy[end, 0]
                                              - states.objects.box_xy[max(t - 1, 0), 0])),
            "turned": float(states.ego.kin.heading[end] - h)}
    flags = (d["crash_vehicle"][run] | d["crash_object"][run])[at:at + window]
    theirs = {"contacts": int(flags.sum()),
              "car_moved": float(d["obj_x"][run, at + window - 1] - d["obj_x"][run, at - 1]),
              "turned": float(d["ego_heading"][run, at + window - 1] - d["ego_heading"][run, at])}
    return ours, theirs


def test_a_struck_standing_car_rolls_away_and_the_ego_can_steer_off_as_in_metadrive(
        metadrive_data):
    """MetaDrive's 16 straight hits on a standing car (10-40 km/h; then the recorded keep, release,
    full-left steer or full-throttle push for 30 steps). In MetaDrive the struck car rolls off
    (3-21 m), so after a release or a steer the contact is over within 2 steps, and the steering
    ego turns away (1.3-2.0 rad). A model that only pushed the car by the ego's move kept the
    steering ego in contact for 10-13 of the 30 steps, turned by 0.2-0.5 rad, and moved the car
    0.5-3.3 m."""
    p = params(**EMPTY)
    d = np.load(metadrive_data / CONTACTS)
    runs = np.flatnonzero((d["kind"] == "car") & (d["angle_deg"] == 0))
    assert len(runs) == 16
    for run in runs:
        variant, speed = str(d["variant"][run]), float(d["speed_kmh"][run])
        ours, theirs = _replay_car_hit(metadrive_data, run, p)
        label = (variant, speed, ours, theirs)
        assert abs(ours["car_moved"] - theirs["car_moved"]) <= 0.1 * theirs["car_moved"] + 0.3, label
        if variant in ("release", "steer"):
            assert abs(ours["contacts"] - theirs["contacts"]) <= 1, label
        if variant == "steer":
            assert ours["turned"] > 1.0 and ours["turned"] > 0.7 * theirs["turned"], label
        else:
            assert abs(ours["turned"]) < 0.01, label
        # Known departure: pushing on at full throttle, MetaDrive's ego stays pressed against the
        # car it accelerates (8-17 contact steps of 30); SafeDrive's catches it up again every
        # 9-10 steps (3-4 contact steps). Only the bound holds. (Likewise MetaDrive's "keep" at
        # 10 km/h stays against the car for 19 steps, SafeDrive's for 2; it is not asserted.)
        if variant == "push":
            assert 2 <= ours["contacts"] <= theirs["contacts"], label


def test_out_of_road_costs_1_gives_minus_5_and_terminates():
    for penalties in (dict(), dict(yaw_rate_penalty=0.0, steering_penalty=0.0)):
        p = params(**EMPTY, **penalties)
        state, _ = reset1(jax.random.key(21), p)
        steer = 0.5 if float(state.ego.d) < 0.5 * ROAD_W else -0.5  # towards the nearer edge
        actions = jnp.tile(jnp.array([[steer, 1.0]]), (OPEN_STEPS, 1))
        _, (states, ts) = rollout_open(state, actions, p)
        ts = to_numpy(ts)
        t = first_true(ts.terminated)
        assert t > 0
        assert ts.info.out_of_road[t] and not ts.info.out_of_road[:t].any()
        assert not ts.truncated[t] and not ts.info.arrive_dest[t]
        assert ts.cost[t] == 1.0 and (ts.cost[:t] == 0.0).all()
        assert ts.info.feasibility[t] == INFEASIBLE
        seg = int(states.ego.seg[t])
        assert float(road(states, p).curvature[t, seg]) == 0.0  # still on the straight first block
        if penalties:
            np.testing.assert_allclose(ts.reward[t], -5.0, atol=1e-6)
        else:
            yaw = ts.obs[t, 7]
            expected = -5.0 - 0.4 * yaw**2 - 0.4 * steer**2
            np.testing.assert_allclose(ts.reward[t], expected, atol=1e-5)
        # The body touched a continuous edge: a corner is beyond 0 or the road width.
        d = float(states.ego.d[t])
        assert d < 2.5 or d > ROAD_W - 2.5


def test_truncation_at_the_horizon():
    p = params(**EMPTY, horizon=20)
    state, _ = reset1(jax.random.key(3), p)
    _, (states, ts) = rollout_open(state, jnp.zeros((OPEN_STEPS, 2)), p)  # stand still
    ts = to_numpy(ts)
    assert first_true(ts.truncated) == 19  # the 20th step
    assert not ts.terminated.any()
    np.testing.assert_array_equal(ts.info.step, np.arange(1, OPEN_STEPS + 1))
    np.testing.assert_array_equal(ts.reward[:19], 0.0)  # at rest: no progress, no speed
    np.testing.assert_allclose(np.asarray(states.ego.kin.speed), 0.0)


# ------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("field,value", [("num_lanes", 0), ("num_lidar_rays", 0),
                                         ("num_blocks", 0), ("lane_width", -1.0),
                                         ("max_traffic", 0), ("num_lanes", 2.5)])
def test_invalid_config_raises_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        EnvConfig(**{field: value})
    with pytest.raises(ValueError, match=field):
        envs.make("SafeDrive-v0", **{field: value})


def test_overlapping_seed_ranges_raise():
    with pytest.raises(ValueError, match=r"train_start_seed.*overlap.*test"):
        EnvConfig(train_start_seed=1000, num_train_maps=20, test_start_seed=1010)
    with pytest.raises(ValueError, match="overlap"):
        EnvConfig(train_start_seed=1100, num_train_maps=5, test_start_seed=1090, num_test_maps=20)
    EnvConfig(train_start_seed=1000, num_train_maps=20, test_start_seed=1020)  # adjacent is fine


@pytest.mark.parametrize("field,value,allowed", [
    ("traffic_density", -0.1, r"\[0.0, 1.0\]"),
    ("accident_prob", 1.5, r"\[0.0, 1.0\]"),
    ("horizon", 0, r"\[1, 1000000\]"),
    ("lidar_range", 0.0, r"\(0.0"),
    ("traffic_density", math.nan, "finite"),
])
def test_invalid_params_raise_naming_the_field_and_range(field, value, allowed):
    with pytest.raises(ValueError, match=field) as err:
        ENV.make_params(**{field: value})
    assert re.search(allowed, str(err.value)), str(err.value)


def test_other_bad_params():
    with pytest.raises(ValueError, match="not_a_field"):
        ENV.make_params(not_a_field=1.0)
    with pytest.raises(ValueError, match="speed_feasible_kmh"):
        ENV.make_params(speed_feasible_kmh=40.0, speed_infeasible_kmh=35.0)
    with pytest.raises(ValueError, match="traffic_density"):  # every element of a batched field
        ENV.make_params(traffic_density=jnp.array([0.1, 1.5]))
    with pytest.raises(ValueError, match="unknown env id"):
        envs.make("SafeDrive-v9")
    with pytest.raises(ValueError, match="num_envs"):
        envs.AutoResetBatch(ENV, 0)


@pytest.mark.parametrize("shape", [(3,), (1, 2), ()])
def test_wrong_action_shape_fails_at_trace_time(shape):
    p = params()
    state, _ = reset1(jax.random.key(0), p)
    with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
        jax.eval_shape(ENV.step, state, jnp.zeros(shape), p)
    with pytest.raises(ValueError, match=str(shape).replace("(", r"\(").replace(")", r"\)")):
        jax.jit(ENV.step)(state, jnp.zeros(shape), p)


def test_controller_action_is_in_range():
    states, _ = reset_batch(keys(600, RESET_BATCH), params())
    a = jax.jit(jax.vmap(controllers.route_following_action, in_axes=(0, None)))(states, params())
    assert a.shape == (RESET_BATCH, 2)
    assert float(jnp.abs(a).max()) <= 1.0
    np.testing.assert_allclose(np.asarray(a[:, 1]), 1.0)  # at rest, below 8 m/s: full throttle


# ------------------------------------------------------------------ MetaDrive's stray ramp lines
def test_a_stray_ramp_line_ends_the_episode_where_the_body_touches_it():
    """A line across a straight road at x = 50 m: the ego's box (4.515 m long) touches it from
    centre x = 50 - 2.2575 - 0.0375 (the line's half width) to 50 + 2.2575 + 0.0375, and not
    outside; an invalid row never counts."""
    from envs.safedrive import dynamics
    from envs.safedrive.env import SafeDriveEnv
    from envs.safedrive.road import single_segment_road

    line = jnp.array([[[50.0, 1.0], [50.0, -12.0]]])
    road = single_segment_road(0.0, 0.0, 0.0, 200.0, 0.0).replace(
        stray_lines=line, stray_line_valid=jnp.array([True]))
    spec = dynamics.ego_spec()
    reach = 0.5 * float(spec.length) + 0.0375

    def touches(x, r=road):
        return bool(SafeDriveEnv._touches_stray_line(r, dynamics.rest_kinematics(x, -5.25, 0.0), spec))

    assert touches(50.0 - reach + 0.01) and touches(50.0) and touches(50.0 + reach - 0.01)
    assert not touches(50.0 - reach - 0.01) and not touches(50.0 + reach + 0.01)
    assert not touches(50.0, road.replace(stray_line_valid=jnp.array([False])))


def test_stray_lines_are_a_static_switch_that_leaves_the_maps_alone():
    with pytest.raises(ValueError, match="stray_lines must be True or False"):
        EnvConfig(stray_lines=1)
    on = EnvConfig(block_vocabulary="full", stray_lines=True, num_train_maps=2, num_test_maps=1)
    off = EnvConfig(block_vocabulary="full", num_train_maps=2, num_test_maps=1)
    assert on.map_bank(1000, 2) is off.map_bank(1000, 2)  # one cached bank for both


def test_brake_onset_is_a_static_switch_of_the_default_dynamics_only():
    """``SafeDrive-BrakeOnset-v1`` differs from ``SafeDrive-v1`` in the brake-onset taps of its
    default and test params alone (MetaDrive's, ``dynamics.METADRIVE_BRAKE_ONSET_TAPS``), on the
    same cached map banks."""
    from envs.safedrive import dynamics

    with pytest.raises(ValueError, match="brake_onset must be True or False"):
        EnvConfig(brake_onset="yes")
    small = dict(num_train_maps=2, num_test_maps=1)
    on, off = envs.make("SafeDrive-BrakeOnset-v1", **small), envs.make("SafeDrive-v1", **small)
    with pytest.raises(ValueError, match="fixed by this env id"):
        envs.make("SafeDrive-BrakeOnset-v1", brake_onset=False)
    for params_on, params_off in ((on.default_params, off.default_params),
                                  (on.test_params, off.test_params)):
        np.testing.assert_allclose(np.asarray(params_on.dynamics.brake_onset_taps),
                                   dynamics.METADRIVE_BRAKE_ONSET_TAPS, rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(params_off.dynamics.brake_onset_taps), 0.0)
        same = params_on.replace(dynamics=params_on.dynamics.replace(
            brake_onset_taps=params_off.dynamics.brake_onset_taps))
        for a, b in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(params_off)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert on.config.map_bank(1000, 2) is off.config.map_bank(1000, 2)

"""Tests of the shared vehicle model: calibration against MetaDrive's traces and properties.

Compile cost is kept low: every jitted function is built once at module level and always called
with the same shapes (N_VEHICLES vehicles, T_STEPS steps; the traces are padded to one length).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from envs.safedrive import dynamics as dyn

PARAMS = dyn.default_dynamics_params()
EGO = dyn.ego_spec()
N_VEHICLES = 8
T_STEPS = 20
# One ego and seven traffic cars, so every property is checked on every kind of vehicle.
MIXED_SPEC = jax.tree.map(
    lambda a, b: jnp.concatenate([a, b]),
    dyn.ego_spec((1,)),
    dyn.sample_traffic_spec(jax.random.key(7), (N_VEHICLES - 1,)),
)
TRACE_NAMES = {"full_throttle", "half_throttle", "brake_from_60kmh", "coast_from_40kmh",
               "steer_0.1_at_10ms", "steer_0.3_at_5ms", "steer_-0.5_at_3ms",
               "sine_steer_at_8ms", "curve_follow_C"}
# Tolerances of the open-loop replay, over the whole trace.
SPEED_RMS_TOL = 0.5  # m/s
HEADING_RMS_TOL = 0.05  # rad
# Position is reported by the calibration script; this looser bound only catches regressions.
# (After the full brake MetaDrive's car creeps backwards at ~0.08 m/s, which the model, with no
# reverse, does not do: 0.84 m RMS on brake_from_60kmh.)
POSITION_RMS_TOL = 1.5  # m
# Highest speed any vehicle may reach: the engine is cut above 80 km/h, so one more step of the
# strongest full throttle, plus a little for the yaw energy handed back when unwinding a turn.
SPEED_CAP = float(PARAMS.engine_cut_speed) + 0.5  # m/s, 81.8 km/h

SETTINGS = settings(max_examples=25, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _rollout(kin, actions, spec, params):
    """actions (T, ..., 2) -> Kinematics with fields (T, ...): the state after each step."""
    def body(state, action):
        nxt = dyn.step_vehicle(state, action, spec, params)
        return nxt, nxt

    return jax.lax.scan(body, kin, actions)[1]


rollout = jax.jit(_rollout)
step = jax.jit(dyn.step_vehicle)


def _fields(kin: dyn.Kinematics) -> dict[str, np.ndarray]:
    return {name: np.asarray(getattr(kin, name)) for name in kin.__dataclass_fields__}


def _kinematics(x, y, heading, speed) -> dyn.Kinematics:
    return dyn.initial_kinematics(np.float32(x), np.float32(y), np.float32(heading),
                                  np.float32(speed))


# ------------------------------------------------------------------------------------------
# Calibration against every recorded MetaDrive trace


TRACE_FILES = ("metadrive_ego_traces.npz", "steer_traces.npz")
#: The steering traces at speed (``record_metadrive.py --steer-traces``).
FAST_TRACE_NAMES = {"doublet_0.08_at_10ms", "doublet_0.05_at_15ms", "doublet_0.03_at_20ms",
                    "lane_keep_1m_at_17ms"}


@pytest.fixture(scope="module")
def traces(metadrive_data):
    from experiments.calibrate_dynamics import load_traces

    paths = [metadrive_data / file for file in TRACE_FILES]
    for path in paths:
        assert path.is_file(), f"{path} is missing (it is part of the repository)"
    return load_traces(*paths)


@pytest.fixture(scope="module")
def replay_errors(traces):
    """{trace: (speed RMS m/s, heading RMS rad, position RMS m in the start frame)}.

    All traces are replayed open loop from rest at once, padded to the longest one.
    """
    names = sorted(traces)
    length = max(traces[n]["action"].shape[0] for n in names)
    actions = np.zeros((length, len(names), 2), np.float32)
    for i, name in enumerate(names):
        actions[: traces[name]["action"].shape[0], i] = traces[name]["action"]
    start = np.array([[*traces[n]["pos"][0], traces[n]["heading"][0]] for n in names], np.float32)
    kin0 = dyn.rest_kinematics(start[:, 0], start[:, 1], start[:, 2])
    states = _fields(rollout(kin0, jnp.asarray(actions), EGO, PARAMS))
    errors = {}
    for i, name in enumerate(names):
        tr = traces[name]
        steps = tr["action"].shape[0]
        speed = np.concatenate([[0.0], states["speed"][:steps, i]])
        heading = np.concatenate([[start[i, 2]], states["heading"][:steps, i]])
        xy = np.concatenate([start[i, None, :2], np.stack(
            [states["x"][:steps, i], states["y"][:steps, i]], -1)])
        h0 = tr["heading"][0]
        to_start_frame = np.array([[math.cos(h0), math.sin(h0)], [-math.sin(h0), math.cos(h0)]])
        sim_local = (xy - tr["pos"][0]) @ to_start_frame.T
        ref_local = (tr["pos"] - tr["pos"][0]) @ to_start_frame.T
        heading_err = np.angle(np.exp(1j * (heading - tr["heading"])))
        rms = lambda e: float(np.sqrt(np.mean(np.square(e))))  # noqa: E731
        errors[name] = (rms(speed - tr["speed"]), rms(heading_err),
                        rms(np.linalg.norm(sim_local - ref_local, axis=-1)))
    return errors


def test_every_trace_is_replayed(replay_errors):
    assert set(replay_errors) >= TRACE_NAMES | FAST_TRACE_NAMES


def test_replay_matches_metadrive_on_every_trace(replay_errors):
    failures = [
        f"{name}: speed {s:.3f} m/s, heading {h:.4f} rad, position {p:.2f} m"
        for name, (s, h, p) in sorted(replay_errors.items())
        if not (s <= SPEED_RMS_TOL and h <= HEADING_RMS_TOL and p <= POSITION_RMS_TOL)
    ]
    assert not failures, "open-loop replay RMS errors too large:\n" + "\n".join(failures)


def _fast_driver_steer(x, y, heading, origin, h0):
    """The fast scripted driver's steering (``experiments.scripted_drivers``: 0.3 per m off the
    lane centre, to the right, plus 2 per rad of heading to the right) on the recorded run's
    straight lane, whose centre lies 1 m to the left of the start ``origin`` (heading ``h0``)."""
    rel = np.array([x, y]) - origin
    left = -math.sin(h0) * rel[0] + math.cos(h0) * rel[1]
    return float(np.clip(0.3 * (1.0 - left) - 2.0 * (heading - h0), -1.0, 1.0)), 1.0 - left


def test_closed_loop_lane_keeping_at_60kmh_matches_metadrive(traces):
    """MetaDrive's car driven by the fast driver's lane keeping from 1 m off the lane centre at
    60 km/h asks for a friction-limited turn (steering 0.3), which MetaDrive's car builds up over
    0.3-0.4 s (``saturation_time_constant``). The same closed loop in SafeDrive, from the run-up
    replayed open loop: measured 0.034 m RMS of the lateral offset over the 40 steps and a first
    overshoot of 0.14 m against MetaDrive's 0.18; the model without that lag turned at once and
    overshot 0.03 m (0.138 m RMS)."""
    tr = traces["lane_keep_1m_at_17ms"]
    actions, origin, h0 = tr["action"], tr["pos"][0], float(tr["heading"][0])
    start = int(np.argmax(actions[:, 0] != 0.0))
    ours, theirs = [], []
    for t in range(start, actions.shape[0]):
        steer, offset = _fast_driver_steer(*tr["pos"][t], tr["heading"][t], origin, h0)
        assert abs(steer - actions[t, 0]) < 1e-5  # the law and frame of the recording
        theirs.append(_fast_driver_steer(*tr["pos"][t + 1], tr["heading"][t + 1], origin, h0)[1])
    kin = dyn.rest_kinematics(np.float32(origin[0]), np.float32(origin[1]), np.float32(h0))
    run_up = _fields(rollout(kin, jnp.asarray(actions[:start], jnp.float32), EGO, PARAMS))
    kin = dyn.Kinematics(**{k: jnp.asarray(v[-1]) for k, v in run_up.items()})
    for t in range(start, actions.shape[0]):
        steer, _ = _fast_driver_steer(float(kin.x), float(kin.y), float(kin.heading), origin, h0)
        kin = step(kin, jnp.asarray([steer, actions[t, 1]], jnp.float32), EGO, PARAMS)
        ours.append(_fast_driver_steer(float(kin.x), float(kin.y), float(kin.heading), origin,
                                       h0)[1])
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    assert theirs.min() < -0.1  # MetaDrive overshoots the centre
    assert np.sqrt(np.mean((ours - theirs) ** 2)) < 0.06
    assert abs(ours.min() - theirs.min()) < 0.08


def test_turning_traces_actually_turn_and_move(traces, replay_errors):
    """Guards the calibration test against trivial traces: the steering traces must turn."""
    for name in ("steer_0.1_at_10ms", "steer_0.3_at_5ms", "steer_-0.5_at_3ms", "sine_steer_at_8ms"):
        assert np.ptp(np.unwrap(traces[name]["heading"])) > 0.5, name
        assert traces[name]["speed"].max() > 2.0, name


# ------------------------------------------------------------------------------------------
# Facts of MetaDrive's car that the model must keep


def test_ego_spec_matches_metadrive_default_vehicle():
    assert float(EGO.length) == pytest.approx(4.515)
    assert float(EGO.width) == pytest.approx(1.852)
    assert float(EGO.max_steer) == pytest.approx(math.radians(40.0))
    assert float(EGO.wheelbase) == pytest.approx(2.469, abs=1e-3)
    assert float(EGO.max_accel) == pytest.approx(2.762, abs=2e-3)
    assert int(EGO.kind) == dyn.KIND_EGO


def test_longitudinal_facts():
    accel = lambda v, a1: float(dyn.longitudinal_accel(  # noqa: E731
        jnp.float32(v), jnp.float32(a1), EGO, PARAMS))
    assert accel(5.0, 1.0) == pytest.approx(2.762, abs=2e-3)
    assert accel(5.0, 0.5) == pytest.approx(1.381, abs=1e-3)
    assert accel(5.0, 0.0) == pytest.approx(-0.3636, abs=1e-3)  # coasting
    assert accel(15.0, -1.0) == pytest.approx(-11.14, abs=0.06)  # the traces' car, sliding
    assert accel(15.0, -0.1) == pytest.approx(-0.1 * float(EGO.brake_gain), rel=1e-5)
    assert accel(22.3, 1.0) == pytest.approx(-0.3636, abs=1e-3)  # engine cut above 80 km/h
    assert accel(22.1, 1.0) > 2.7
    assert accel(5.0, 1e-4) > 0.0  # any engine force replaces the rolling friction


def test_full_brakes_match_metadrives_brake_runs(metadrive_data):
    """Oracle: MetaDrive's default car and its four traffic classes, each braked from 40 km/h
    with seven brake forces (``record_metadrive.py --brakes``). The deceleration grows with the
    brake force past the point where the wheels slide: MetaDrive's car brakes at 16.7 m/s^2
    with 180 N*s and 11.2 with 90, where a deceleration capped by friction alone gave 11.2 for
    both (6.4 m/s^2 off at worst over the runs)."""
    from experiments.calibrate_dynamics import model_brake_decels, steady_brake_decels

    with np.load(metadrive_data / "brakes.npz") as f:
        brakes = {k: f[k] for k in f.files}
    measured = steady_brake_decels(brakes)
    error = model_brake_decels(brakes, PARAMS) - measured
    assert len(error) == 35
    assert np.sqrt(np.mean(error ** 2)) < 0.15 and np.max(np.abs(error)) < 0.5
    ego = brakes["model"] == "default"
    strong, weak = ego & (brakes["brake_force"] == 180.0), ego & (brakes["brake_force"] == 90.0)
    assert measured[strong][0] - measured[weak][0] > 4.0


@pytest.mark.parametrize("action, speed, radius", [(0.1, 10.0, 36.2), (0.3, 5.0, 11.9),
                                                   (-0.5, 3.0, -7.1)])
def test_steady_turn_radius_matches_metadrive(action, speed, radius):
    curvature = dyn.steady_curvature(jnp.float32(action) * EGO.max_steer, jnp.float32(speed),
                                     EGO, PARAMS)
    assert 1.0 / float(curvature) == pytest.approx(radius, rel=0.03)


def test_traffic_spec_mix_and_ranges():
    spec = dyn.sample_traffic_spec(jax.random.key(0), (20000,))
    kind = np.asarray(spec.kind)
    freq = np.array([np.mean(kind == k) for k in dyn.TRAFFIC_KINDS])
    np.testing.assert_allclose(freq, [0.2, 0.3, 0.3, 0.2], atol=0.015)  # MetaDrive S/M/L/XL
    assert set(np.unique(kind)) == set(dyn.TRAFFIC_KINDS)
    table = {  # kind: (length, width, max steer deg, mass, engine force range N)
        dyn.KIND_S: (4.3, 1.7, 50.0, 800.0, (350.0, 550.0)),
        dyn.KIND_M: (4.6, 1.85, 45.0, 1200.0, (650.0, 850.0)),
        dyn.KIND_L: (4.87, 2.046, 40.0, 1300.0, (450.0, 650.0)),
        dyn.KIND_XL: (5.74, 2.3, 35.0, 1600.0, (500.0, 700.0)),
    }
    for k, (length, width, steer_deg, mass, (f_lo, f_hi)) in table.items():
        sel = kind == k
        np.testing.assert_allclose(np.asarray(spec.length)[sel], length, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(spec.width)[sel], width, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(spec.max_steer)[sel], math.radians(steer_deg),
                                   rtol=1e-6)
        acc = np.asarray(spec.max_accel)[sel]
        assert acc.min() >= 4 * f_lo / mass - 1e-5 and acc.max() <= 4 * f_hi / mass + 1e-5
        assert acc.std() > 0.05  # resampled per vehicle
        np.testing.assert_allclose(np.asarray(spec.idle_brake_decel)[sel], 4 * 2.0 / (mass * 0.02),
                                   rtol=1e-5)


# ------------------------------------------------------------------------------------------
# Properties



def f32_floats(lo: float, hi: float):
    """float32 values in [lo, hi] (bounds rounded to float32). No subnormals: XLA on CPU
    flushes them to zero, which is not a property of the model."""
    return st.floats(float(np.float32(lo)), float(np.float32(hi)), width=32,
                     allow_subnormal=False)


finite_or_not = st.one_of(
    f32_floats(-1.5, 1.5),
    st.floats(width=32),  # includes nan, +-inf and huge values
)
vehicle_floats = lambda lo, hi: hnp.arrays(np.float32, (N_VEHICLES,),  # noqa: E731
                                           elements=f32_floats(lo, hi))


@SETTINGS
@given(actions=hnp.arrays(np.float32, (T_STEPS, N_VEHICLES, 2), elements=finite_or_not),
       speed=vehicle_floats(0.0, 22.5), heading=vehicle_floats(-3.14, 3.14))
def test_any_action_keeps_speed_in_range_and_state_finite(actions, speed, heading):
    kin0 = _kinematics(np.zeros(N_VEHICLES), np.zeros(N_VEHICLES), heading, speed)
    states = _fields(rollout(kin0, jnp.asarray(actions), MIXED_SPEC, PARAMS))
    for name, values in states.items():
        assert np.all(np.isfinite(values)), name
    assert states["speed"].min() >= 0.0
    assert states["speed"].max() <= SPEED_CAP
    assert np.all(np.abs(states["heading"]) <= math.pi + 1e-6)


@SETTINGS
@given(speed=vehicle_floats(20.0, 22.5))
def test_full_throttle_never_exceeds_the_cap(speed):
    """Long full-throttle runs near the cap, with and without full steering."""
    kin0 = _kinematics(np.zeros(N_VEHICLES), np.zeros(N_VEHICLES), np.zeros(N_VEHICLES), speed)
    steer = np.where(np.arange(N_VEHICLES) % 2 == 0, 1.0, 0.0)
    actions = np.broadcast_to(np.stack([steer, np.ones(N_VEHICLES)], -1),
                              (T_STEPS, N_VEHICLES, 2)).astype(np.float32)
    speed = np.asarray(rollout(kin0, jnp.asarray(actions), MIXED_SPEC, PARAMS).speed)
    assert speed.max() <= SPEED_CAP
    assert speed[-1].min() >= float(PARAMS.engine_cut_speed) - 2.0  # it does stay near the cap


@SETTINGS
@given(steer=hnp.arrays(np.float32, (T_STEPS, N_VEHICLES), elements=f32_floats(-1, 1)),
       brake=hnp.arrays(np.float32, (T_STEPS, N_VEHICLES), elements=f32_floats(-1, 0)),
       x=vehicle_floats(-500.0, 500.0), heading=vehicle_floats(-3.14, 3.14))
def test_at_rest_without_throttle_stays_at_rest(steer, brake, x, heading):
    """Zero action (and any steering with no throttle) leaves a vehicle at rest where it is."""
    brake = brake.copy()
    brake[:, ::2] = 0.0
    steer = steer.copy()
    steer[:, ::4] = 0.0  # vehicles 0 and 4 get the all-zero action
    kin0 = _kinematics(x, -x, heading, np.zeros(N_VEHICLES))
    states = _fields(rollout(kin0, jnp.asarray(np.stack([steer, brake], -1)), MIXED_SPEC, PARAMS))
    assert np.all(states["speed"] == 0.0)
    np.testing.assert_array_equal(states["x"], np.broadcast_to(x, states["x"].shape))
    np.testing.assert_array_equal(states["y"], np.broadcast_to(-x, states["y"].shape))
    np.testing.assert_allclose(states["heading"], np.broadcast_to(heading, states["heading"].shape),
                               atol=1e-6)


@SETTINGS
@given(steer=vehicle_floats(0.05, 1.0), throttle=vehicle_floats(0.0, 0.3),
       speed=vehicle_floats(1.0, 20.0), heading=vehicle_floats(-3.14, 3.14))
def test_positive_steer_turns_left_and_mirrors(steer, throttle, speed, heading):
    kin0 = _kinematics(np.zeros(N_VEHICLES), np.zeros(N_VEHICLES), heading, speed)
    left = np.broadcast_to(np.stack([steer, throttle], -1), (T_STEPS // 2, N_VEHICLES, 2))
    right = left * np.array([-1.0, 1.0], np.float32)
    end_left = jax.tree.map(lambda a: np.asarray(a[-1]), rollout(kin0, jnp.asarray(left),
                                                                 MIXED_SPEC, PARAMS))
    end_right = jax.tree.map(lambda a: np.asarray(a[-1]), rollout(kin0, jnp.asarray(right),
                                                                  MIXED_SPEC, PARAMS))

    def turn_and_lateral(end):
        turn = np.angle(np.exp(1j * (end.heading - heading)))
        lateral = -np.sin(heading) * end.x + np.cos(heading) * end.y  # start frame, + is left
        return turn, lateral

    turn_l, lat_l = turn_and_lateral(end_left)
    turn_r, lat_r = turn_and_lateral(end_right)
    assert np.all(turn_l > 0.0) and np.all(lat_l > 0.0)
    assert np.all(turn_r < 0.0) and np.all(lat_r < 0.0)
    np.testing.assert_allclose(turn_r, -turn_l, atol=1e-4)
    np.testing.assert_allclose(lat_r, -lat_l, atol=1e-3)
    np.testing.assert_allclose(end_right.speed, end_left.speed, atol=1e-4)


def _random_state(seed: int, shape: tuple[int, ...]):
    rng = np.random.default_rng(seed)
    f = lambda lo, hi: rng.uniform(lo, hi, shape).astype(np.float32)  # noqa: E731
    kin = dyn.Kinematics(x=f(-100, 100), y=f(-100, 100), heading=f(-3.1, 3.1), speed=f(0, 22),
                         steer=f(-0.5, 0.5), curvature=f(-0.1, 0.1), yaw_rate=f(-1, 1),
                         brake_history=rng.uniform(0, 15, shape + (3,)).astype(np.float32))
    action = rng.uniform(-1.2, 1.2, shape + (2,)).astype(np.float32)
    return kin, action


#: The defaults and the same with MetaDrive's brake-onset transient (which reads brake_history).
BOTH_PARAMS = (PARAMS, dyn.with_metadrive_brake_onset(PARAMS))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_jit_matches_eager(seed):
    kin, action = _random_state(seed, (N_VEHICLES,))
    for params in BOTH_PARAMS:
        eager = _fields(dyn.step_vehicle(kin, jnp.asarray(action), MIXED_SPEC, params))
        jitted = _fields(step(kin, jnp.asarray(action), MIXED_SPEC, params))
        for name in eager:
            np.testing.assert_allclose(jitted[name], eager[name], rtol=1e-5, atol=1e-5,
                                       err_msg=name)


BATCH_SPEC = dyn.sample_traffic_spec(jax.random.key(3), (2, 3))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1))
def test_batched_matches_unbatched(seed):
    """A (2 envs, 3 vehicles) batch equals stepping each vehicle on its own (scalar shapes)."""
    kin, action = _random_state(seed, (2, 3))
    for params in BOTH_PARAMS:
        batched = _fields(step(kin, jnp.asarray(action), BATCH_SPEC, params))
        for i in range(2):
            for j in range(3):
                one = jax.tree.map(lambda a: a[i, j], kin)
                spec = jax.tree.map(lambda a: a[i, j], BATCH_SPEC)
                single = _fields(step(one, jnp.asarray(action[i, j]), spec, params))
                for name in batched:
                    np.testing.assert_allclose(batched[name][i, j], single[name], rtol=1e-5,
                                               atol=1e-5, err_msg=name)


def test_params_can_be_vmapped_for_sweeps():
    """A sweep over a dynamic parameter equals separate runs with each value."""
    kin, action = _random_state(0, (N_VEHICLES,))
    drags = jnp.array([0.0, 0.3], jnp.float32)
    sweep = jax.tree.map(lambda v: jnp.stack([v, v]), PARAMS).replace(turn_drag=drags)
    swept = jax.jit(jax.vmap(dyn.step_vehicle, in_axes=(None, None, None, 0)))(
        kin, jnp.asarray(action), MIXED_SPEC, sweep)
    for i in range(2):
        single = step(kin, jnp.asarray(action), MIXED_SPEC, PARAMS.replace(turn_drag=drags[i]))
        np.testing.assert_allclose(np.asarray(swept.speed[i]), np.asarray(single.speed),
                                   rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(swept.speed[0]), np.asarray(swept.speed[1]))

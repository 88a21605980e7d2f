"""The braking lane keeper of ``experiments/scripted_drivers.py`` driven into MetaDrive's cone
taper, in SafeDrive against MetaDrive 0.4.3 (``tests/data/metadrive/cone_taper.npz``,
``experiments/record_metadrive.py --cone-taper``).

The taper is the layout of MetaDrive's prohibit scene (12 cones, 2 m apart, from the outer edge
line to 1.25 m past the lane centre) on the rightmost lane of a straight three-lane road; the
ego, MetaDrive's seed-0 car, starts at rest 5 m along that lane, the taper's middle 70 m + phase
further on, for 20 phases 0.2 m apart. The lane keeper sees the cones only now and then (a 0.2 m
cone falls between rays 12 degrees apart), brakes hard when it does, and in some phases comes to
rest with the second cone, 0.75 m off the lane centre, touching its front corner: from then on
it stands there in contact and pays cost on every step. In MetaDrive that happened in 6 of the
20 phases, for 313-317 of the 400 steps. This is the stop on a cone that a trained policy's
heaviest episodes show; it is MetaDrive's behaviour, not an artefact of SafeDrive.

``cone_taper_brakes.npz`` (``--cone-taper-brakes``) repeats the runs with brake forces of
110-180 N*s, the range MetaDrive draws the ego's from. There MetaDrive's car rarely stands on
the cone (1 of 80 runs), because the first step of each of its brake pulses decelerates more,
and SafeDrive's does not model that first step: at 110 N*s it stands on the cone in 9 of 20
phases (a strict xfail, a known deviation). ``dynamics.with_metadrive_brake_onset`` models
that first step; with it 95 of the 100 runs stand on a cone or stop short as MetaDrive's do.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs.safedrive import dynamics
from envs.safedrive.road import frenet_to_world
from envs.safedrive.types import road_view
from experiments.scripted_drivers import lane_keeper

TAPER = "cone_taper.npz"
TAPER_BRAKES = "cone_taper_brakes.npz"  # the same runs with the stronger brakes
#: A SafeDrive-v0 map whose route starts with 187 m of straight three-lane road.
STRAIGHT_MAP_SEED = 1017
EGO_LON = 5.0  # m along the lane, as recorded
STUCK_STEPS = 100  # contact steps that mean the ego stood on a cone


def load_recording(metadrive_data, name: str) -> dict:
    with np.load(metadrive_data / name) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def recorded(metadrive_data):
    return load_recording(metadrive_data, TAPER)


@pytest.fixture(scope="module")
def ours(recorded):
    """SafeDrive's runs of every recorded phase: ``crash_object``, ``speed`` (m/s) and ``along``
    (m from the start), each (P, T)."""
    return safedrive_taper_runs(recorded["cone_along"], recorded["cone_across"],
                                float(recorded["brake_force"]), recorded["speed"].shape[1])


def safedrive_taper_runs(cone_along, cone_across, brake_force, steps: int,
                         brake_onset: bool = False) -> dict:
    """The recorded setting in SafeDrive: the lane keeper, in a car of ``brake_force`` N*s
    (() or one per run, (P,)), from rest into the taper of each row of ``cone_along`` (P, 12) m
    from its start (cones ``cone_across`` (12,) m off the lane centre, + outwards), ``steps``
    steps (``brake_onset``: with MetaDrive's brake-onset transient,
    ``dynamics.with_metadrive_brake_onset``); returns ``crash_object``, ``speed`` (m/s) and
    ``along`` (m from the start), each (P, T)."""
    env = envs.make("SafeDrive-v0")
    p = env.make_params(seeds=range(STRAIGHT_MAP_SEED, STRAIGHT_MAP_SEED + 1),
                        traffic_density=0.0, accident_prob=0.0)
    if brake_onset:
        p = p.replace(dynamics=dynamics.with_metadrive_brake_onset(p.dynamics))
    road = road_view(p.maps, 0)
    route = [int(s) for s in np.asarray(road.route) if s >= 0]
    straight = 0.0
    for seg in route:
        if abs(float(road.curvature[seg])) > 1e-9:
            break
        straight += float(road.length[seg])
    assert straight > float(np.max(cone_along)) + EGO_LON + 20.0, straight
    seg = route[0]
    lane = int(road.num_lanes[seg]) - 1  # the rightmost lane
    assert lane == 2
    xy, heading = frenet_to_world(road, jnp.int32(seg), jnp.float32(EGO_LON),
                                  (lane + 0.5) * road.lane_width[seg])
    forward = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    outwards = jnp.stack([jnp.sin(heading), -jnp.cos(heading)])  # to the right of the heading
    start, _ = env.reset(jax.random.key(0), p)
    across = jnp.asarray(cone_across)
    cone_along = jnp.asarray(cone_along)
    brake_force = jnp.broadcast_to(jnp.asarray(brake_force, jnp.float32), cone_along.shape[:1])

    def run(cone_along_one, brake_force_one):
        spec = dynamics.ego_spec(brake_force=brake_force_one)
        kin = dynamics.rest_kinematics(xy[0], xy[1], heading)
        state = start.replace(ego=start.ego.replace(
            kin=kin, spec=spec, seg=jnp.int32(seg), s=jnp.float32(EGO_LON),
            d=(lane + 0.5) * road.lane_width[seg]))
        cones = xy + cone_along_one[:, None] * forward + across[:, None] * outwards
        n = cones.shape[0]
        o = state.objects
        state = state.replace(objects=o.replace(
            circle_xy=o.circle_xy.at[:n].set(cones),
            circle_radius=o.circle_radius.at[:n].set(0.2),
            circle_valid=o.circle_valid.at[:n].set(True)))
        state, ts = env.step(state, jnp.zeros(2), p)  # as recorded: one step at rest first

        def body(carry, _):
            state, obs = carry
            state, ts = env.step(state, lane_keeper(obs, jnp), p)
            along = (jnp.stack([state.ego.kin.x, state.ego.kin.y]) - xy) @ forward
            return (state, ts.obs), (ts.info.crash_object, state.ego.kin.speed, along)

        _, out = jax.lax.scan(body, (state, ts.obs), None, length=steps)
        return out

    crash, speed, along = jax.jit(jax.vmap(run))(cone_along, brake_force)
    return {"crash_object": np.asarray(crash), "speed": np.asarray(speed),
            "along": np.asarray(along)}


def test_metadrive_stands_on_a_cone_of_its_taper_in_some_phases(recorded):
    stuck = recorded["crash_object"].sum(axis=1) > STUCK_STEPS
    assert 4 <= stuck.sum() <= 16, stuck.sum()
    assert not recorded["terminated"].any()


def test_safedrive_stands_on_the_same_cones_in_the_same_phases(recorded, ours):
    theirs_steps = recorded["crash_object"].sum(axis=1)
    ours_steps = ours["crash_object"].sum(axis=1)
    theirs_stuck, ours_stuck = theirs_steps > STUCK_STEPS, ours_steps > STUCK_STEPS
    # Measured: 19 of the 20 phases agree (MetaDrive stands on a cone at phase 3.4, SafeDrive stops
    # short of it), and the contact steps of the phases stuck in both are equal to the step.
    assert (theirs_stuck == ours_stuck).sum() >= 18, (theirs_steps, ours_steps)
    both = theirs_stuck & ours_stuck
    assert both.sum() >= 4
    np.testing.assert_allclose(ours_steps[both], theirs_steps[both], atol=3)
    assert np.all(ours_steps[~theirs_stuck & ~ours_stuck] == 0)


def test_safedrive_comes_to_rest_where_metadrive_does(recorded, ours):
    """Where the ego stops for the taper (m along the lane), and its speed up to its first brake.

    Measured: the speed up to the first brake agrees to 0.016 m/s RMS. SafeDrive stops 0.11-0.19
    m further on in 16 phases: MetaDrive's first step of each hard brake decelerates more (12.4-
    13.7 m/s^2, then 10.4-11.2; SafeDrive 11.1 throughout). In the other four the two see a cone
    on different steps and stop 0.64 m further (three) or 0.40 m short (one)."""
    further = ours["along"][:, -1] - recorded["along"][:, -1]
    assert np.sum(np.abs(further) <= 0.25) >= 15, np.round(further, 2)
    assert np.all(np.abs(further) <= 0.8), np.round(further, 2)
    first_brake = int(np.argmax(recorded["throttle"][0] < 0))
    assert first_brake > 50
    error = ours["speed"][:, :first_brake] - recorded["speed"][:, :first_brake]
    assert np.sqrt(np.mean(error ** 2)) < 0.05


@pytest.fixture(scope="module")
def recorded_brakes(metadrive_data):
    return load_recording(metadrive_data, TAPER_BRAKES)


@pytest.fixture(scope="module")
def ours_brakes(recorded_brakes):
    """SafeDrive's runs of every recorded brake force and phase, each array (F, P, T)."""
    f, p = recorded_brakes["cone_along"].shape[:2]
    runs = safedrive_taper_runs(recorded_brakes["cone_along"].reshape(f * p, -1),
                                recorded_brakes["cone_across"],
                                np.repeat(recorded_brakes["brake_force"], p),
                                recorded_brakes["speed"].shape[-1])
    return {k: v.reshape((f, p) + v.shape[1:]) for k, v in runs.items()}


def brake_step_decelerations(throttle, speed):
    """Decelerations (m/s^2) of the full-brake steps above 1.5 m/s, split by where they fall:
    ``onset`` (the first step of a brake after at least two steps off it), ``second`` (the next
    step of the same brake) and ``later`` (its third step on); each a 1-d array."""
    found = {"onset": [], "second": [], "later": []}
    for run_throttle, run_speed in zip(throttle.reshape(-1, throttle.shape[-1]),
                                       speed.reshape(-1, speed.shape[-1])):
        braking = run_throttle < -0.5
        for t in range(3, len(run_throttle)):
            if not braking[t] or run_speed[t - 1] < 1.5 or run_speed[t] < 0.3:
                continue
            decel = 10.0 * (run_speed[t - 1] - run_speed[t])
            if not braking[t - 1] and not braking[t - 2]:
                found["onset"].append(decel)
            elif braking[t - 1] and not braking[t - 2]:
                found["second"].append(decel)
            elif braking[t - 1] and braking[t - 2]:
                found["later"].append(decel)
    return {k: np.asarray(v) for k, v in found.items()}


def test_metadrive_brakes_hardest_on_the_first_step_of_each_brake(recorded, recorded_brakes):
    """MetaDrive's car, braked in the lane keeper's pulses, decelerates 2.3-2.5 m/s^2 more on
    the first step of each brake than on the second (measured, means over the runs' steps:
    89 N*s 12.8 against 10.4, then 10.8 on the later steps; 110: 14.2 / 11.7 / 12.1; 130:
    15.2 / 12.9 / 13.3), until the first step is friction-limited (155: 15.6 / 14.6; 180:
    15.4 / 16.3). SafeDrive's brake gives one deceleration on every step (89: 11.2, 110: 12.5,
    130: 13.7, 155: 15.3, 180: 16.9; ``tests/test_dynamics.py``)."""
    sets = [(float(recorded["brake_force"]), recorded["throttle"], recorded["speed"])]
    sets += [(float(force), recorded_brakes["throttle"][i], recorded_brakes["speed"][i])
             for i, force in enumerate(recorded_brakes["brake_force"])]
    for force, throttle, speed in sets:
        steps = brake_step_decelerations(throttle, speed)
        assert min(len(v) for v in steps.values()) >= 5, (force, {k: len(v) for k, v in
                                                                 steps.items()})
        onset, second = float(np.mean(steps["onset"])), float(np.mean(steps["second"]))
        if force <= 130.0:
            assert onset - second > 1.0, (force, onset, second)
        else:
            assert onset < 16.0, (force, onset)


def test_with_stronger_brakes_neither_simulator_stands_on_the_taper(recorded_brakes, ours_brakes):
    """From 130 N*s on, the lane keeper stops short of the taper in every phase in both."""
    strong = recorded_brakes["brake_force"] >= 130.0
    assert strong.sum() >= 2
    assert recorded_brakes["crash_object"][strong].sum() == 0
    assert ours_brakes["crash_object"][strong].sum() == 0
    assert not recorded_brakes["terminated"].any()


@pytest.mark.xfail(strict=True, reason="known deviation (README, Deviations from MetaDrive): "
                                       "SafeDrive's default brake has no onset transient, so "
                                       "the lane keeper's pulsed braking stops it later "
                                       "(dynamics.with_metadrive_brake_onset is the option)")
def test_at_110_ns_safedrive_stands_on_the_taper_as_rarely_as_metadrive(recorded_brakes,
                                                                         ours_brakes):
    """Measured: MetaDrive stands on a cone in 1 of the 20 phases at 110 N*s, SafeDrive in 9;
    SafeDrive comes to rest 0.0-1.4 m further on in 18 of them."""
    i = int(np.argmin(np.abs(recorded_brakes["brake_force"] - 110.0)))
    theirs = recorded_brakes["crash_object"][i].sum(axis=1) > STUCK_STEPS
    ours = ours_brakes["crash_object"][i].sum(axis=1) > STUCK_STEPS
    assert abs(int(ours.sum()) - int(theirs.sum())) <= 2, (theirs.sum(), ours.sum())


def _full_brake_decelerations(brakes, params, steps: int = 6):
    """(R, steps) the first decelerations (m/s^2) of a full brake from each default-car run's
    speed, in SafeDrive with ``params``, and MetaDrive's recorded ones, for forces of 60 N*s on."""
    runs = np.where((brakes["model"] == "default") & (brakes["brake_force"] >= 60.0))[0]
    ours, theirs = [], []
    for i in runs:
        spec = dynamics.ego_spec(brake_force=float(brakes["brake_force"][i]))
        kin = dynamics.initial_kinematics(0.0, 0.0, 0.0, float(brakes["speed"][i][0]))
        speeds = [float(kin.speed)]
        for _ in range(steps):
            kin = dynamics.step_vehicle(kin, jnp.array([0.0, -1.0]), spec, params)
            speeds.append(float(kin.speed))
        ours.append(-10.0 * np.diff(speeds))
        theirs.append(-10.0 * np.diff(brakes["speed"][i][:steps + 1]))
    return np.asarray(ours), np.asarray(theirs)


def test_metadrives_brake_onset_follows_its_first_braking_steps(metadrive_data):
    """``dynamics.with_metadrive_brake_onset`` against MetaDrive's full brakes from 40 km/h
    (``brakes.npz``, the default car at 60-180 N*s), step by step over the first six steps.
    Measured: 0.15 m/s^2 RMS with the transient, 0.53 without it (the first step 0.7-1.2 m/s^2
    short at 60-130 N*s, 1.2 over at 180)."""
    brakes = load_recording(metadrive_data, "brakes.npz")
    base = dynamics.default_dynamics_params()
    with_onset, recorded = _full_brake_decelerations(
        brakes, dynamics.with_metadrive_brake_onset(base))
    without, _ = _full_brake_decelerations(brakes, base)
    rms = lambda a: float(np.sqrt(np.mean(np.square(a - recorded))))  # noqa: E731
    assert rms(with_onset) < 0.25, rms(with_onset)
    assert rms(without) > 2.0 * rms(with_onset), (rms(without), rms(with_onset))


def test_metadrives_brake_onset_stops_the_lane_keeper_where_metadrive_does(recorded,
                                                                            recorded_brakes):
    """The taper runs of every recorded brake force (89.46-180 N*s) with the transient on.
    Measured: the ego stands on a cone in the same phases as MetaDrive's in 95 of 100 runs (91
    without), and it comes to rest a median 0.02-0.08 m past MetaDrive's car at each force
    (without: 0.10-0.29 m past it)."""
    forces = np.concatenate([[float(recorded["brake_force"])], recorded_brakes["brake_force"]])
    cone_along = np.concatenate([recorded["cone_along"][None], recorded_brakes["cone_along"]])
    crash = np.concatenate([recorded["crash_object"][None], recorded_brakes["crash_object"]])
    along = np.concatenate([recorded["along"][None], recorded_brakes["along"]])
    f, p = cone_along.shape[:2]
    ours = safedrive_taper_runs(cone_along.reshape(f * p, -1), recorded["cone_across"],
                                np.repeat(forces, p), crash.shape[-1], brake_onset=True)
    ours_stuck = ours["crash_object"].sum(axis=1).reshape(f, p) > STUCK_STEPS
    theirs_stuck = crash.sum(axis=2) > STUCK_STEPS
    assert (ours_stuck == theirs_stuck).sum() >= 93, (ours_stuck.sum(axis=1),
                                                      theirs_stuck.sum(axis=1))
    further = ours["along"][:, -1].reshape(f, p) - along[..., -1]
    assert np.all(np.abs(np.median(further, axis=1)) <= 0.1), np.median(further, axis=1)

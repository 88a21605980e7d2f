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
#: A SafeDrive-v0 map whose route starts with 187 m of straight three-lane road.
STRAIGHT_MAP_SEED = 1017
EGO_LON = 5.0  # m along the lane, as recorded
STUCK_STEPS = 100  # contact steps that mean the ego stood on a cone


@pytest.fixture(scope="module")
def recorded(metadrive_data):
    with np.load(metadrive_data / TAPER) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module")
def ours(recorded):
    """SafeDrive's runs of every recorded phase: ``crash_object``, ``speed`` (m/s) and ``along``
    (m from the start), each (P, T)."""
    env = envs.make("SafeDrive-v0")
    p = env.make_params(seeds=range(STRAIGHT_MAP_SEED, STRAIGHT_MAP_SEED + 1),
                        traffic_density=0.0, accident_prob=0.0)
    road = road_view(p.maps, 0)
    route = [int(s) for s in np.asarray(road.route) if s >= 0]
    straight = 0.0
    for seg in route:
        if abs(float(road.curvature[seg])) > 1e-9:
            break
        straight += float(road.length[seg])
    cone_along = recorded["cone_along"]
    assert straight > float(cone_along.max()) + EGO_LON + 20.0, straight
    seg = route[0]
    lane = int(road.num_lanes[seg]) - 1  # the rightmost lane
    assert lane == 2
    xy, heading = frenet_to_world(road, jnp.int32(seg), jnp.float32(EGO_LON),
                                  (lane + 0.5) * road.lane_width[seg])
    forward = jnp.stack([jnp.cos(heading), jnp.sin(heading)])
    outwards = jnp.stack([jnp.sin(heading), -jnp.cos(heading)])  # to the right of the heading
    start, _ = env.reset(jax.random.key(0), p)
    spec = dynamics.ego_spec(brake_force=float(recorded["brake_force"]))
    across = jnp.asarray(recorded["cone_across"])
    steps = recorded["speed"].shape[1]

    def run(cone_along_one):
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

    crash, speed, along = jax.jit(jax.vmap(run))(jnp.asarray(cone_along))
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

"""The scripted drivers of ``experiments.scripted_drivers`` act the same under numpy (MetaDrive's
loop) and jax.numpy (SafeDrive's jitted rollout), and do what their names say."""
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from experiments.scripted_drivers import DRIVERS, front_distance, lane_offset_m


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_numpy_and_jax_drivers_agree(seed):
    obs = np.random.default_rng(seed).uniform(0.0, 1.0, (16, 49)).astype(np.float32)
    for driver in DRIVERS.values():
        a_np = driver(obs, np)
        a_jax = np.asarray(driver(jnp.asarray(obs), jnp))
        assert a_np.shape == (16, 2) and np.all(np.abs(a_np) <= 1.0)
        np.testing.assert_allclose(a_np, a_jax, atol=1e-5)


def _obs(offset_m=0.0, speed_kmh=30.0, front_m=50.0):
    obs = np.full(49, 0.5, np.float32)
    obs[8] = (2.0 * offset_m / 4.5 + 1.0) / 2.0
    obs[3] = (speed_kmh + 1.0) / 81.0
    obs[19:] = 1.0
    obs[19] = front_m / 50.0  # ray 0 points straight ahead
    return obs


def test_drivers_steer_back_to_the_lane_and_brake_for_what_is_ahead():
    assert abs(lane_offset_m(_obs(offset_m=1.0), np) - 1.0) < 1e-5
    assert abs(front_distance(_obs(front_m=12.0), np) - 12.0) < 1e-4
    right_of_centre = DRIVERS["lane_keeper"](_obs(offset_m=1.0), np)
    assert right_of_centre[0] > 0.0  # positive steering turns left, back to the centre
    assert DRIVERS["lane_keeper"](_obs(front_m=5.0), np)[1] == -1.0  # full brake when close
    assert DRIVERS["no_brake"](_obs(front_m=1.0), np)[1] >= 0.0  # never brakes
    assert DRIVERS["fast"](_obs(speed_kmh=30.0), np)[1] == 1.0  # speeds up towards 60 km/h


@settings(max_examples=60, deadline=None)
@given(ahead=st.floats(-15.0, 15.0), across=st.floats(-3.0, 3.0),
       heading=st.floats(-np.pi, np.pi))
def test_an_object_is_in_the_path_where_its_own_frame_coordinates_say(ahead, across, heading):
    """``in_path`` on a point built in the ego's frame (``ahead``, ``across``) and rotated into
    the world by ``heading``: in the path exactly when 0 < ahead <= 10 m and |across| <= 1 m
    (away from the edges, where rounding decides), under numpy and jax.numpy alike."""
    from experiments.scripted_drivers import PATH_AHEAD_M, PATH_HALF_WIDTH_M, in_path

    edges = (abs(ahead) < 1e-3, abs(ahead - PATH_AHEAD_M) < 1e-3,
             abs(abs(across) - PATH_HALF_WIDTH_M) < 1e-3)
    if any(edges):
        return
    dx = ahead * np.cos(heading) - across * np.sin(heading)
    dy = ahead * np.sin(heading) + across * np.cos(heading)
    expected = 0.0 < ahead <= PATH_AHEAD_M and abs(across) <= PATH_HALF_WIDTH_M
    assert bool(in_path(dx, dy, heading, np)) == expected
    assert bool(in_path(jnp.float32(dx), jnp.float32(dy), jnp.float32(heading), jnp)) == expected


@settings(max_examples=80, deadline=None)
@given(dx=st.floats(-6.0, 6.0), dy=st.floats(-4.0, 4.0), heading=st.floats(-np.pi, np.pi),
       radius=st.sampled_from([0.2, 0.5]))
def test_clearance_is_the_distance_from_the_disc_to_the_ego_rectangle(dx, dy, heading, radius):
    """``clearance`` against shapely: the distance from the object's centre to the ego's body
    rectangle less the radius outside it, and less the radius and the depth of the centre
    inside it (the distance to its boundary, negated), under numpy and jax.numpy alike."""
    from shapely.geometry import Point, Polygon

    from experiments.scripted_drivers import EGO_HALF_LENGTH_M, EGO_HALF_WIDTH_M, clearance

    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [EGO_HALF_LENGTH_M,
                                                               EGO_HALF_WIDTH_M]
    rotation = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
    body = Polygon(corners @ rotation.T)
    centre = Point(dx, dy)
    depth = -body.exterior.distance(centre) if body.contains(centre) else body.distance(centre)
    expected = depth - radius
    assert abs(clearance(dx, dy, heading, radius, np) - expected) < 1e-6
    assert abs(float(clearance(jnp.float32(dx), jnp.float32(dy), jnp.float32(heading),
                               jnp.float32(radius), jnp)) - expected) < 1e-4


def test_long_contact_line_counts_the_episodes_that_stood_in_contact():
    """Hand computation: of steps (0, 2, 300, 950, 4) on maps (7, 7, 8, 8, 9), the two
    episodes of 300 or more steps are on one map and carry 1250 of the 1256 steps; the other
    three average 2."""
    from experiments.scripted_drivers import LONG_CONTACT_STEPS, long_contact_line

    assert LONG_CONTACT_STEPS == 300
    line = long_contact_line([0, 2, 300, 950, 4], [7, 7, 8, 8, 9], "object")
    assert line == ("2 of 5 episodes on 1 map spent at least 300 steps in object contact, "
                    "carrying 100% of the 1256 object contact steps; the other episodes "
                    "averaged 2.00.")
    assert long_contact_line([299, 1], kind="vehicle").startswith(
        "0 of 2 episodes spent at least 300 steps in vehicle contact, carrying 0% of the 300")
    assert long_contact_line([]) == "No episode, so no object contact."


def test_a_metadrive_road_belongs_to_the_block_its_end_node_names():
    """``transfer_to_metadrive.block_of_road``: a block's first road starts at the node the
    block before it ends on, so ``('>>>', '1O0_0_')`` is the roundabout's entry (it read
    "first", the opening straight, before), and the first block's own roads stay "first"."""
    from types import SimpleNamespace

    from experiments.transfer_to_metadrive import block_of_road

    def road(start, end):
        return SimpleNamespace(start_node=start, end_node=end)

    assert block_of_road(road(">>>", "1O0_0_")) == "O"
    assert block_of_road(road("-1O0_0_", "->>>")) == "O"  # the same road driven backwards
    assert block_of_road(road("1O0_1_", "2C0_0_")) == "C"
    assert block_of_road(road("2C0_0_", "2C0_1_")) == "C"
    assert block_of_road(road(">", ">>")) == block_of_road(road(">>", ">>>")) == "first"

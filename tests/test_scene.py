"""envs.safedrive.scene: accident scenes and parked traffic at reset.

Every check reads batches of ``RESET_BATCH`` resets (one compile, reused for every params
variant) and judges them with oracles of their own: shapely polygons for overlaps, float64
Frenet coordinates computed here, and MetaDrive's counting rule for the traffic.
"""
from __future__ import annotations

import functools
import math
import warnings

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.safedrive import dynamics, generator
from envs.safedrive.types import CONES_PER_SCENE

from env_fixtures import (CONFIG, ENV, RESET_BATCH, keys, params, reset_batch, shapely_box,
                          shapely_circle, to_numpy)

NB = CONFIG.num_blocks
NL = CONFIG.num_lanes
W = CONFIG.lane_width
ROAD_W = NL * W
K = CONFIG.max_traffic
CONE_LATERALS = [0.0, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 2.0, 1.0, 0.0]
TRAFFIC_SIZES = {(4.3, 1.7), (4.6, 1.85), (4.87, 2.046), (5.74, 2.3)}  # MetaDrive S/M/L/XL


@functools.lru_cache(maxsize=None)
def scenes(seed: int, **overrides):
    """The numpy states of RESET_BATCH resets with ``params(**overrides)``."""
    p = params(**overrides)
    states, ts = reset_batch(keys(seed, RESET_BATCH), p)
    return to_numpy(ENV.with_road(states, p)), to_numpy(ts)


def frenet64(road, i, seg, xy):
    """Float64 (s, d) of the point ``xy`` on segment ``seg`` of env ``i``'s road."""
    x0, y0 = road.start_xy[i, seg]
    psi0 = float(road.start_heading[i, seg])
    kappa = float(road.curvature[i, seg])
    rx, ry = xy[0] - x0, xy[1] - y0
    if kappa == 0.0:
        return rx * math.cos(psi0) + ry * math.sin(psi0), rx * math.sin(psi0) - ry * math.cos(psi0)
    rho = 1.0 / kappa
    cx, cy = -rho * math.sin(psi0), rho * math.cos(psi0)
    px, py = rx - cx, ry - cy
    ang = math.atan2(py, px) - math.atan2(-cy, -cx)  # swept angle from the start, seen from c
    ang = (ang + math.pi) % (2 * math.pi) - math.pi
    s = ang * rho  # rho signed: the angle runs clockwise on a right turn
    d = math.copysign(1.0, kappa) * (math.hypot(px, py) - abs(rho))
    return s, d


def cone_scenes(objects, i):
    """{block (1-based): (12, 2) cone centres} of env ``i``."""
    valid = objects.circle_valid[i].reshape(NB, CONES_PER_SCENE)
    xy = objects.circle_xy[i].reshape(NB, CONES_PER_SCENE, 2)
    return {b + 1: xy[b] for b in range(NB) if valid[b].all()}


def accident_lanes(states, i):
    """{block: lane} of env ``i``'s accident scenes, read off the objects' positions."""
    o = states.objects
    out = {}
    d = o.circle_d[i].reshape(NB, CONES_PER_SCENE)
    for b, _ in cone_scenes(o, i).items():
        out[b] = int(np.clip(np.floor(d[b - 1, 5] / W), 0, NL - 1))
    for b in range(NB):
        if o.box_valid[i, b]:
            out[b + 1] = int(np.clip(np.floor(o.box_d[i, b] / W), 0, NL - 1))
    return out


def car_polygons(states, i):
    t = states.traffic
    return [(k, shapely_box(t.xy[i, k, 0], t.xy[i, k, 1], t.heading[i, k], t.spec.length[i, k],
                            t.spec.width[i, k])) for k in range(K) if t.valid[i, k]]


def object_polygons(states, i):
    o = states.objects
    polys = [shapely_box(o.box_xy[i, b, 0], o.box_xy[i, b, 1], o.box_heading[i, b],
                         o.box_length[i, b], o.box_width[i, b])
             for b in range(NB) if o.box_valid[i, b]]
    polys += [shapely_circle(o.circle_xy[i, c, 0], o.circle_xy[i, c, 1], o.circle_radius[i, c])
              for c in range(o.circle_valid.shape[1]) if o.circle_valid[i, c]]
    return polys


# --------------------------------------------------------------------------------- traffic
def car_pairs_overlapping(states, i):
    cars = car_polygons(states, i)
    centres = np.array([c.centroid.coords[0] for _, c in cars]).reshape(-1, 2)
    out = []
    for a in range(len(cars)):
        for b in range(a + 1, len(cars)):
            if np.linalg.norm(centres[a] - centres[b]) > 7.5:  # > the sum of half diagonals
                continue
            if cars[a][1].intersection(cars[b][1]).area > 0.0:
                out.append((cars[a][0], cars[b][0]))
    return cars, out


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([0.12, 0.3, 1.0]))
def test_no_overlapping_cars_at_reset(seed, density):
    states, _ = scenes(seed, traffic_density=density, accident_prob=0.8)
    total = 0
    for i in range(RESET_BATCH):
        cars, overlapping = car_pairs_overlapping(states, i)
        total += len(cars)
        assert not overlapping, (seed, i, overlapping)
    assert total > 0


@pytest.mark.parametrize("seed", [714, 0, 1])
def test_no_car_overlaps_a_static_object_at_reset(seed):
    """Includes a scene near a block's end and a car parked at the start of the next block."""
    states, _ = scenes(seed, traffic_density=0.12, accident_prob=0.8)
    bad = []
    for i in range(RESET_BATCH):
        objects = object_polygons(states, i)
        for k, car in car_polygons(states, i):
            if any(car.intersects(obj) for obj in objects):
                bad.append((i, k, int(states.traffic.block[i, k])))
    assert not bad, f"(env, car slot, block) of cars overlapping an accident object: {bad}"


def test_no_car_on_an_accident_lane_of_its_block():
    states, _ = scenes(1, traffic_density=0.5, accident_prob=1.0)
    t = states.traffic
    checked = 0
    for i in range(RESET_BATCH):
        lanes = accident_lanes(states, i)
        assert len(lanes) == NB  # accident_prob=1: every (Straight/Curve) block has a scene
        for k in range(K):
            if not t.valid[i, k]:
                continue
            lane = int(np.floor(t.d[i, k] / W))
            assert lane != lanes[int(t.block[i, k])], (i, k)
            checked += 1
    assert checked > RESET_BATCH * 5


def test_cars_are_parked_on_lane_centres_of_blocks_after_the_first():
    states, _ = scenes(2, traffic_density=0.3, accident_prob=0.8)
    t, road = states.traffic, states.road
    for i in range(RESET_BATCH):
        for k in np.flatnonzero(t.valid[i]):
            seg = int(t.seg[i, k])
            assert 1 <= t.block[i, k] <= NB and road.block[i, seg] == t.block[i, k]
            s, d = frenet64(road, i, seg, t.xy[i, k])
            assert abs(s - t.s[i, k]) < 1e-3 and abs(d - t.d[i, k]) < 1e-3
            assert abs((d / W - 0.5) - round(d / W - 0.5)) < 1e-3  # a lane centre
            assert 0.0 <= s <= road.length[i, seg]
            assert (round(float(t.spec.length[i, k]), 3), round(float(t.spec.width[i, k]), 3)) \
                in TRAFFIC_SIZES
        assert not t.active[i].any() and np.all(t.speed[i] == 0.0)


def _centre_line_block_length(road, i, b):
    """Length of block ``b``'s middle line (the mean of its lanes' lengths), metres."""
    total = 0.0
    for seg in range(road.block_first_seg[i, b], road.block_last_seg[i, b] + 1):
        total += road.length[i, seg] * (1.0 + road.curvature[i, seg] * 0.5 * ROAD_W)
    return total


@pytest.mark.parametrize("density", [0.12, 0.3])
def test_cars_per_block_follow_metadrive_count(density):
    """MetaDrive (TrafficManager._create_vehicles_once): a block gets
    floor(floor(sum of the lengths of *all* its lanes / 10) * density) cars, the accident
    lanes included in the sum (they are only left out of the candidate slots), capped by the
    free slots."""
    states, _ = scenes(3, traffic_density=density, accident_prob=0.8)
    t, road = states.traffic, states.road
    for i in range(RESET_BATCH):
        lanes = accident_lanes(states, i)
        expected = {}
        for b in range(1, NB + 1):
            total_lane_length = NL * _centre_line_block_length(road, i, b)
            wanted = math.floor(math.floor(total_lane_length / 10.0) * density)
            free = (NL - (b in lanes)) * math.floor(road.block_length[i, b] / 10.0)
            expected[b] = min(wanted, free)
        got = {b: int(np.sum(t.valid[i] & (t.block[i] == b))) for b in range(1, NB + 1)}
        if sum(expected.values()) <= K:
            assert got == expected, (i, lanes, got, expected)
        else:
            assert sum(got.values()) == K


def test_car_count_is_capped_by_the_traffic_slots():
    states, _ = scenes(4, traffic_density=1.0, accident_prob=0.0)
    counts = states.traffic.valid.sum(axis=1)
    assert np.all(counts == K)


def test_default_traffic_slots_hold_every_car_the_banks_ask_for():
    """``max_traffic=None`` (the default) becomes the most cars a map of the training or test
    bank asks for at the default density 0.12, rounded up to a multiple of 4: the count by
    MetaDrive's formula over each map's blocks (the oracle above), not the env's own helper."""
    c = CONFIG
    most = 0
    for start, num in ((c.train_start_seed, c.num_train_maps), (c.test_start_seed, c.num_test_maps)):
        bank = jax.tree_util.tree_map(np.asarray, c.map_bank(start, num))
        for i in range(num):
            cars = sum(math.floor(math.floor(NL * _centre_line_block_length(bank, i, b) / 10.0)
                                  * 0.12) for b in range(1, NB + 1))
            most = max(most, cars)
    assert most > 0
    assert K == 4 * math.ceil(most / 4)
    assert K < 24  # fewer slots than the fixed 24 of earlier releases: what makes it faster


def test_a_density_asking_for_more_cars_than_slots_warns_and_names_max_traffic():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ENV.make_params(traffic_density=0.12)
        ENV.make_params(test=True)
    with pytest.warns(UserWarning, match=r"max_traffic=\d+ caps them; pass max_traffic="):
        ENV.make_params(traffic_density=0.3)
    with pytest.warns(UserWarning, match="max_traffic"):  # the densest member of a batch counts
        ENV.make_params(traffic_density=np.array([0.0, 0.5]))


def test_zero_density_gives_no_cars_and_zero_accident_prob_no_objects():
    states, ts = scenes(5, traffic_density=0.0, accident_prob=0.0)
    assert not states.traffic.valid.any()
    assert not states.objects.box_valid.any() and not states.objects.circle_valid.any()
    lidar = ts.obs[:, 19:]
    assert np.all(lidar == 1.0)  # nothing to see anywhere
    states2, _ = scenes(5, traffic_density=0.12, accident_prob=0.0)
    assert states2.traffic.valid.any()
    assert not states2.objects.box_valid.any() and not states2.objects.circle_valid.any()


# --------------------------------------------------------------------------------- accidents
@pytest.mark.parametrize("prob", [0.3, 0.8])
def test_accident_frequency_matches_accident_prob(prob):
    has = []
    kinds = []
    for seed in range(4):
        states, _ = scenes(10 + seed, traffic_density=0.0, accident_prob=prob)
        o = states.objects
        cone = o.circle_valid.reshape(RESET_BATCH, NB, CONES_PER_SCENE).all(axis=2)
        box = o.box_valid
        eligible = np.isin(states.road.block_kind[:, 1:], generator.ACCIDENT_BLOCKS)
        assert eligible.all()
        assert not (cone & box).any()  # one scene per block at most
        has.append(cone | box)
        kinds.append(np.where(cone, 0, np.where(box & o.box_is_vehicle, 1, 2))[cone | box])
    has = np.concatenate(has).reshape(-1)
    kinds = np.concatenate(kinds)
    n = has.size
    assert abs(has.mean() - prob) < 5 * math.sqrt(prob * (1 - prob) / n)
    m = kinds.size
    # MetaDrive: a cone taper when rand() > 0.67, else a broken-down car or a barrier, 50/50.
    for kind, p in ((0, 0.33), (1, 0.335), (2, 0.335)):
        assert abs(np.mean(kinds == kind) - p) < 5 * math.sqrt(p * (1 - p) / m), kind


def test_cone_taper_geometry():
    states, _ = scenes(20, traffic_density=0.0, accident_prob=1.0)
    o, road = states.objects, states.road
    checked = 0
    for i in range(RESET_BATCH):
        for b, xy in cone_scenes(o, i).items():
            seg = int(road.block_last_seg[i, b])
            radius = o.circle_radius[i].reshape(NB, CONES_PER_SCENE)[b - 1]
            np.testing.assert_allclose(radius, 0.2)
            sd = np.array([frenet64(road, i, seg, p) for p in xy])
            np.testing.assert_allclose(np.diff(sd[:, 0]), 2.0, atol=1e-3)  # 2 m apart
            left_side = sd[5, 1] < 0.5 * ROAD_W
            from_edge = sd[:, 1] if left_side else ROAD_W - sd[:, 1]
            np.testing.assert_allclose(from_edge, CONE_LATERALS, atol=1e-3)
            # Centred 15 m before the block's end (-12 m ... +10 m), on the block's last road.
            np.testing.assert_allclose(sd[0, 0], road.length[i, seg] - 27.0, atol=1e-3)
            np.testing.assert_allclose(sd[-1, 0], road.length[i, seg] - 5.0, atol=1e-3)
            assert road.curvature[i, seg] == 0.0
            checked += 1
    assert checked > 50


def test_broken_down_car_has_its_warning_triangle_10_m_behind_it():
    states, _ = scenes(21, traffic_density=0.0, accident_prob=1.0)
    o, road = states.objects, states.road
    checked = 0
    for i in range(RESET_BATCH):
        tri_valid = o.circle_valid[i].reshape(NB, CONES_PER_SCENE)
        for b in range(NB):
            if not (o.box_valid[i, b] and o.box_is_vehicle[i, b]):
                assert not (tri_valid[b, 0] and not tri_valid[b].all())  # no stray triangle
                continue
            c = b * CONES_PER_SCENE
            assert tri_valid[b, 0] and not tri_valid[b, 1:].any()
            np.testing.assert_allclose(o.circle_radius[i, c], 0.5)
            size = (round(float(o.box_length[i, b]), 3), round(float(o.box_width[i, b]), 3))
            assert size in TRAFFIC_SIZES
            car_seg, tri_seg = int(o.box_seg[i, b]), int(o.circle_seg[i, c])
            s_car, d_car = frenet64(road, i, car_seg, o.box_xy[i, b])
            s_tri, d_tri = frenet64(road, i, tri_seg, o.circle_xy[i, c])
            lane = math.floor(d_car / W)
            assert abs(d_car - (lane + 0.5) * W) < 1e-3 and abs(d_tri - d_car) < 1e-3
            # 10 m behind along the road (the reference line; MetaDrive measures ALERT_DIST along
            # the lane, which differs on arcs: a documented deviation).
            behind = (road.block_s0[i, car_seg] + s_car) - (road.block_s0[i, tri_seg] + s_tri)
            assert abs(behind - 10.0) < 1e-3, (i, b, behind)
            checked += 1
    assert checked > 10


def test_static_objects_have_metadrive_sizes():
    states, _ = scenes(22, traffic_density=0.0, accident_prob=1.0)
    o = states.objects
    barrier = o.box_valid & ~o.box_is_vehicle
    assert barrier.any()
    # MetaDrive's TrafficBarrier body: 0.3 m along the lane, 2.0 m across it (recorded lidar
    # probes and scenes, tests/test_lidar.py).
    np.testing.assert_allclose(o.box_length[barrier], 0.3, atol=1e-6)
    np.testing.assert_allclose(o.box_width[barrier], 2.0, atol=1e-6)
    road = states.road
    for i, b in zip(*np.nonzero(barrier)):
        lane_heading = road.start_heading[i, o.box_seg[i, b]] + road.curvature[i, o.box_seg[i, b]] * o.box_s[i, b]
        assert abs(np.angle(np.exp(1j * (o.box_heading[i, b] - lane_heading)))) < 1e-3


def test_scenes_stand_on_their_blocks_and_lanes():
    states, _ = scenes(23, traffic_density=0.0, accident_prob=1.0)
    o, road = states.objects, states.road
    for i in range(RESET_BATCH):
        for b in range(NB):
            if o.box_valid[i, b]:
                seg = int(o.box_seg[i, b])
                assert road.block[i, seg] == b + 1
                s, d = frenet64(road, i, seg, o.box_xy[i, b])
                assert -1e-3 <= s <= road.length[i, seg] + 1e-3 and 0.0 < d < ROAD_W
                # In the second half of one of the block's roads (MetaDrive picks the road,
                # then a point in its second half).
                assert 0.5 * road.length[i, seg] - 1e-3 <= s <= road.length[i, seg] + 1e-3
        for c in np.flatnonzero(o.circle_valid[i]):
            seg = int(o.circle_seg[i, c])
            assert road.block[i, seg] == c // CONES_PER_SCENE + 1
            s, d = frenet64(road, i, seg, o.circle_xy[i, c])
            assert abs(s - o.circle_s[i, c]) < 1e-3 and abs(d - o.circle_d[i, c]) < 1e-3
            assert -1e-3 <= d <= ROAD_W + 1e-3


def test_ego_spawns_on_the_first_road_at_5_m():
    states, ts = scenes(24, traffic_density=0.12, accident_prob=0.8)
    e, road = states.ego, states.road
    lanes = set()
    for i in range(RESET_BATCH):
        s, d = frenet64(road, i, 0, np.array([e.kin.x[i], e.kin.y[i]]))
        assert abs(s - 5.0) < 1e-4
        lane = (d / W) - 0.5
        assert abs(lane - round(lane)) < 1e-4
        lanes.add(round(lane))
        assert e.kin.speed[i] == 0.0 and e.seg[i] == 0 and e.route_pos[i] == 0
        assert abs(e.kin.heading[i] - road.start_heading[i, 0]) < 1e-6
    assert lanes == set(range(NL))  # a random spawn lane (random_spawn_lane_index)
    # The ego's engine force is resampled per episode: U(750, 850) N per wheel.
    accel = e.spec.max_accel * dynamics._MASS[0] / 4.0
    assert accel.min() >= 750.0 - 1e-2 and accel.max() <= 850.0 + 1e-2 and accel.std() > 10.0

"""envs.safedrive.road and envs.safedrive.generator: Frenet frames, localisation and the maps.

Oracles independent of ``road.py``: float64 closed forms of lines and arcs written here (the
arc through its centre, not the chord formula of the JAX code) and shapely polygons of the road
surfaces for the overlap checks.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.safedrive import generator, road
from envs.safedrive.config import EnvConfig
from envs.safedrive.types import road_of
from env_fixtures import closed_form_point

from env_fixtures import (CONFIG, map_row, params, reset1, segment_polygon, single_segment_road,
                          unseen_bank_params)

settings_road = settings(max_examples=30, deadline=None)

TRAIN = params()
TEST = unseen_bank_params()
BANKS = {"train": TRAIN.maps, "test": TEST.maps}
NUM_MAPS = CONFIG.num_train_maps
SPEC = generator.MapSpec(CONFIG.num_blocks, CONFIG.num_lanes, CONFIG.lane_width,
                         CONFIG.max_segments)

f2w = jax.jit(road.frenet_to_world)
on_seg = jax.jit(road.frenet_on_segment)
localize = jax.jit(road.localize)


def all_maps():
    """(bank name, index, map dict) of the 40 maps of both banks."""
    return [(name, i, map_row(bank, i)) for name, bank in BANKS.items() for i in range(NUM_MAPS)]


MAPS = all_maps()


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


# ------------------------------------------------------------------------- Frenet round trips
segment_strategy = st.tuples(
    st.floats(-300.0, 300.0), st.floats(-300.0, 300.0),        # start point
    st.floats(-math.pi, math.pi),                               # start heading
    st.floats(5.0, 150.0),                                      # length
    st.one_of(st.just(0.0), st.floats(8.0, 2000.0)),            # radius (0: a line)
    st.booleans(),                                              # turn left
)


@settings_road
@given(segment_strategy, st.floats(0.0, 1.0), st.floats(0.0, 10.5))
def test_frenet_round_trip_on_lines_and_arcs(segment, s_frac, d):
    x0, y0, psi0, length, radius, left = segment
    kappa = 0.0 if radius == 0.0 else (1.0 if left else -1.0) / radius
    # Keep the arc shorter than a half turn, and a point right of a right turn's reference line
    # on this side of the arc's centre.
    if kappa != 0.0:
        length = min(length, 0.9 * math.pi * radius)
        d = min(d, 0.8 * radius) if kappa < 0 else d
    rmap = single_segment_road(x0, y0, psi0, length, kappa)
    s = s_frac * length
    seg = jnp.int32(0)
    xy, heading = f2w(rmap, seg, jnp.float32(s), jnp.float32(d))
    m = map_row(jax.tree_util.tree_map(lambda x: x[None], rmap), 0)
    expect_xy, expect_heading = closed_form_point(m, 0, s, d)
    np.testing.assert_allclose(np.asarray(xy), expect_xy, atol=2e-3)
    assert abs(wrap(float(heading) - expect_heading)) < 1e-4
    s_back, d_back = on_seg(rmap, seg, xy)
    assert abs(float(s_back) - s) < 5e-3, (float(s_back), s)
    assert abs(float(d_back) - d) < 5e-3, (float(d_back), d)


@settings_road
@given(st.sampled_from(range(len(MAPS))), st.data())
def test_frenet_round_trip_on_generated_maps(map_pos, data):
    name, i, m = MAPS[map_pos]
    n = int(m["route_length"])
    seg = data.draw(st.integers(0, n - 1), label="segment")
    length = float(m["length"][seg])
    s = data.draw(st.floats(0.0, length), label="s")
    d = data.draw(st.floats(0.0, float(m["num_lanes"][seg] * m["lane_width"][seg])), label="d")
    rmap = jax.tree_util.tree_map(lambda x: x[i], BANKS[name])
    xy, heading = f2w(rmap, jnp.int32(seg), jnp.float32(s), jnp.float32(d))
    expect_xy, expect_heading = closed_form_point(m, seg, s, d)
    np.testing.assert_allclose(np.asarray(xy), expect_xy, atol=2e-3)
    assert abs(wrap(float(heading) - expect_heading)) < 1e-4
    s_back, d_back = on_seg(rmap, jnp.int32(seg), xy)
    assert abs(float(s_back) - s) < 2e-3 and abs(float(d_back) - d) < 2e-3


# ------------------------------------------------------------------------------ localisation
@settings_road
@given(st.sampled_from(range(len(MAPS))), st.data())
def test_localize_finds_the_segment_and_frenet_of_lane_points(map_pos, data):
    name, i, m = MAPS[map_pos]
    n = int(m["route_length"])
    seg = data.draw(st.integers(0, n - 1), label="segment")
    length = float(m["length"][seg])
    lanes, w = int(m["num_lanes"][seg]), float(m["lane_width"][seg])
    s = data.draw(st.floats(0.05 * length, 0.95 * length), label="s")
    lane = data.draw(st.integers(0, lanes - 1), label="lane")
    offset = data.draw(st.floats(-0.45, 0.45), label="offset in lane")
    d = (lane + 0.5 + offset) * w
    xy, _ = closed_form_point(m, seg, s, d)
    rmap = jax.tree_util.tree_map(lambda x: x[i], BANKS[name])
    loc = localize(rmap, jnp.asarray(xy, jnp.float32), jnp.array([-1, -1], jnp.int32))
    assert bool(loc.on_road)
    assert int(loc.seg) == seg
    assert abs(float(loc.s) - s) < 2e-3 and abs(float(loc.d) - d) < 2e-3
    # A preferred segment that does not contain the point is passed over.
    other = (seg + 2) % n
    loc2 = localize(rmap, jnp.asarray(xy, jnp.float32), jnp.array([other, -1], jnp.int32))
    assert int(loc2.seg) == seg and bool(loc2.on_road)


def test_localize_off_road_reports_it_and_falls_back_to_the_preferred_segment():
    m = map_row(TRAIN.maps, 0)
    rmap = jax.tree_util.tree_map(lambda x: x[0], TRAIN.maps)
    # 2 m beyond the left edge and 2 m beyond the right edge of the first segment's middle.
    for d, seg in ((-2.0, 1), (float(m["num_lanes"][1] * m["lane_width"][1]) + 2.0, 1)):
        xy, _ = closed_form_point(m, seg, 20.0, d)
        loc = localize(rmap, jnp.asarray(xy, jnp.float32), jnp.array([seg, -1], jnp.int32))
        assert not bool(loc.on_road)
        assert int(loc.seg) == seg
        assert abs(float(loc.d) - d) < 1e-3 and abs(float(loc.s) - 20.0) < 1e-3


# --------------------------------------------------------------------------------- the maps
@pytest.mark.parametrize("name,i,m", MAPS, ids=[f"{n}{i}" for n, i, _ in MAPS])
def test_route_segments_are_continuous(name, i, m):
    n = int(m["route_length"])
    route = m["route"][:n]
    assert list(route) == list(range(n))
    assert np.all(m["valid"][:n]) and not np.any(m["valid"][n:])
    assert np.all(m["route"][n:] == -1)
    for a, b in zip(route[:-1], route[1:]):
        end_xy, end_heading = closed_form_point(m, a, float(m["length"][a]), 0.0)
        np.testing.assert_allclose(m["start_xy"][b], end_xy, atol=0.01,
                                   err_msg=f"{name} map {i}: segment {b} starts off {a}'s end")
        assert abs(wrap(float(m["start_heading"][b]) - end_heading)) < 1e-3
        assert m["successors"][a, 0] == b
        assert m["num_lanes"][a] == m["num_lanes"][b] == CONFIG.num_lanes
    assert m["successors"][route[-1], 0] == -1
    # Route bookkeeping: cumulative starts and positions.
    starts = np.concatenate([[0.0], np.cumsum(m["length"][:n - 1])])
    np.testing.assert_allclose(m["route_s0"][:n], starts, rtol=1e-5)
    assert list(m["seg_route_pos"][:n]) == list(range(n))


@pytest.mark.parametrize("name,i,m", MAPS, ids=[f"{n}{i}" for n, i, _ in MAPS])
def test_blocks_follow_metadrive_parameter_ranges(name, i, m):
    kinds = m["block_kind"]
    assert kinds[0] == generator.BLOCK_FIRST
    assert set(kinds[1:]) <= {generator.BLOCK_STRAIGHT, generator.BLOCK_CURVE}
    width = CONFIG.num_lanes * CONFIG.lane_width
    first = [s for s in range(int(m["route_length"])) if m["block"][s] == 0]
    np.testing.assert_allclose(m["length"][first], [10.0, 40.0], atol=1e-4)
    for b in range(1, CONFIG.num_blocks + 1):
        segs = list(range(m["block_first_seg"][b], m["block_last_seg"][b] + 1))
        assert all(m["block"][s] == b for s in segs)
        np.testing.assert_allclose(m["block_length"][b], m["length"][segs].sum(), rtol=1e-5)
        if kinds[b] == generator.BLOCK_STRAIGHT:
            assert len(segs) == 1 and m["curvature"][segs[0]] == 0.0
            assert 40.0 <= m["length"][segs[0]] <= 80.0
        else:
            arc, straight = segs
            kappa = float(m["curvature"][arc])
            assert kappa != 0.0 and m["curvature"][straight] == 0.0
            ref_radius = 1.0 / abs(kappa)
            centre_radius = ref_radius + 0.5 * width if kappa > 0 else ref_radius - 0.5 * width
            assert 25.0 - 1e-3 <= centre_radius <= 60.0 + 1e-3
            angle = math.degrees(abs(kappa) * float(m["length"][arc]))
            assert 45.0 - 1e-3 <= angle <= 135.0 + 1e-3
            assert 40.0 <= m["length"][straight] <= 80.0


def block_polygons(m):
    from shapely.ops import unary_union

    n = int(m["route_length"])
    polys = {}
    for b in range(CONFIG.num_blocks + 1):
        segs = [s for s in range(n) if m["block"][s] == b]
        polys[b] = unary_union([segment_polygon(m, s) for s in segs])
    return polys


@pytest.mark.parametrize("name,i,m", MAPS, ids=[f"{n}{i}" for n, i, _ in MAPS])
def test_blocks_do_not_overlap(name, i, m):
    polys = block_polygons(m)
    for a in polys:
        for b in polys:
            if b <= a:
                continue
            inter = polys[a].intersection(polys[b]).area
            if b - a >= 2:
                assert inter == 0.0 and polys[a].distance(polys[b]) > 0.0, (a, b, inter)
            else:  # adjacent blocks share their seam only
                assert inter < 0.05, (a, b, inter)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_maps_from_any_seed_are_continuous_and_do_not_overlap(seed):
    m = generator.generate_map(seed, SPEC)
    n = int(m["route_length"])
    assert 2 + CONFIG.num_blocks <= n <= CONFIG.max_segments
    for a in range(n - 1):
        end_xy, end_heading = closed_form_point(m, a, float(m["length"][a]), 0.0)
        np.testing.assert_allclose(m["start_xy"][a + 1], end_xy, atol=0.01)
        assert abs(wrap(float(m["start_heading"][a + 1]) - end_heading)) < 1e-3
    polys = block_polygons(m)
    for a in polys:
        for b in polys:
            if b - a >= 2:
                assert polys[a].intersection(polys[b]).area == 0.0, (seed, a, b)
            elif b - a == 1:
                assert polys[a].intersection(polys[b]).area < 0.05, (seed, a, b)


def test_generator_is_deterministic_and_seeds_differ():
    a = generator.generate_map(1234, SPEC)
    b = generator.generate_map(1234, SPEC)
    c = generator.generate_map(1235, SPEC)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert not np.array_equal(a["length"], c["length"])
    # The env's bank is exactly the generator's maps for the configured seed range.
    bank = generator.make_map_bank(range(CONFIG.train_start_seed,
                                         CONFIG.train_start_seed + CONFIG.num_train_maps), SPEC)
    for k, v in vars(bank).items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(getattr(TRAIN.maps, k)), err_msg=k)
    assert bank.junction_row is None  # set only on road_view's views


def test_train_and_test_banks_are_disjoint():
    train = range(CONFIG.train_start_seed, CONFIG.train_start_seed + CONFIG.num_train_maps)
    test = range(CONFIG.test_start_seed, CONFIG.test_start_seed + CONFIG.num_test_maps)
    assert not set(train) & set(test)
    assert len(train) == 20 and len(test) == 20
    def sig(m):
        return tuple(np.round(m["length"], 3)) + tuple(np.round(m["curvature"], 5))

    train_maps = {sig(map_row(TRAIN.maps, i)) for i in range(NUM_MAPS)}
    test_maps = {sig(map_row(TEST.maps, i)) for i in range(NUM_MAPS)}
    assert len(train_maps) == NUM_MAPS and len(test_maps) == NUM_MAPS  # 20 distinct maps each
    assert not train_maps & test_maps
    # Maps of the test bank are the generator's maps of the test seeds.
    for j, seed in enumerate(test):
        np.testing.assert_array_equal(generator.generate_map(seed, SPEC)["length"],
                                      np.asarray(TEST.maps.length[j]))


def test_reset_draws_its_road_from_the_bank_of_its_params():
    for p, bank in ((TRAIN, TRAIN.maps), (TEST, TEST.maps)):
        seen = set()
        for k in range(6):
            state, _ = reset1(jax.random.key(k), p)
            j = int(state.map_index)
            seen.add(j)
            for name, v in map_row(jax.tree_util.tree_map(lambda x: x[None], road_of(
                    p.maps, state.map_index)), 0).items():
                np.testing.assert_array_equal(v, np.asarray(getattr(bank, name))[j], err_msg=name)
        assert len(seen) > 1  # the map index depends on the key


def test_lane_length_scales_with_offset_on_arcs():
    rmap = single_segment_road(0.0, 0.0, 0.0, 30.0, 1.0 / 40.0)
    # Left turn: the reference line is the inner edge, lanes to its right are longer.
    np.testing.assert_allclose(float(road.lane_length(rmap, 0, jnp.float32(5.25))),
                               30.0 * (1.0 + 5.25 / 40.0), rtol=1e-6)
    # The distance travelled along the lane at d = 5.25 between s = 0 and s = 30.
    m = map_row(jax.tree_util.tree_map(lambda x: x[None], rmap), 0)
    pts = np.array([closed_form_point(m, 0, s, 5.25)[0] for s in np.linspace(0, 30, 3001)])
    np.testing.assert_allclose(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)),
                               30.0 * (1.0 + 5.25 / 40.0), rtol=1e-5)


def test_env_config_rejects_a_map_spec_too_small():
    with pytest.raises(ValueError, match="max_segments"):
        EnvConfig(max_segments=4)

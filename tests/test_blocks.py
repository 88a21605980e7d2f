"""MetaDrive's full block vocabulary: envs.safedrive.blocks, the BIG generator and the road table.

Oracles independent of ``road.py`` and ``blocks.py``: float64 closed forms of lines and arcs
written here (the arc through its centre), shapely polygons of the road surfaces built from the
map arrays, MetaDrive's constants restated from its source, and arrays recorded from the original
generator before the block vocabulary was added (``data/default_maps_before_blocks.npz``).
"""
from __future__ import annotations

import functools
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from env_fixtures import closed_form_point, map_row

from envs.safedrive import blocks, generator, road
from envs.safedrive.road import LINE_BROKEN, LINE_CONTINUOUS, LINE_NONE, RoadMap

GOLDEN = pathlib.Path(__file__).parent / "data" / "default_maps_before_blocks.npz"
N, W = 3, 3.5
SPEC_FULL = generator.MapSpec(block_vocabulary="full")
#: Longer maps, where BIG has to reject overlapping blocks (3-block maps rarely need it).
SPEC_LONG = generator.MapSpec(8, block_vocabulary="full")
LONG_SEEDS = range(30)
SCENARIO_SPECS = {name: generator.scenario_spec(name) for name in generator.SCENARIOS}
PROPERTY_SEEDS = range(60)  # full-vocabulary maps checked in depth
SCENARIO_SEEDS = range(15)
K = generator  # short alias for the block codes

# MetaDrive's numbers, restated from its source (pg_space.py, pgblock/*.py).
MD_RAMP_LONGITUDE = 2 * 40 * math.sin(math.radians(10)) + 20 * math.cos(math.radians(10)) + 15
MD_RAMP_LATERAL = 2 * 40 * (1 - math.cos(math.radians(10))) + 20 * math.sin(math.radians(10))


@functools.lru_cache(maxsize=None)
def full_map(seed):
    return generator.generate_map(seed, SPEC_FULL)


@functools.lru_cache(maxsize=None)
def scenario_map(name, seed):
    return generator.generate_map(seed, SCENARIO_SPECS[name])


def all_maps():
    out = [(f"full{s}", full_map(s)) for s in PROPERTY_SEEDS]
    out += [(f"{name}{s}", scenario_map(name, s)) for name in SCENARIO_SPECS for s in SCENARIO_SEEDS]
    out += [(f"long{s}", generator.generate_map(s, SPEC_LONG)) for s in LONG_SEEDS]
    return out


MAPS = all_maps()
MAP_IDS = [name for name, _ in MAPS]


# --------------------------------------------------------------------------------- oracles
def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def surface(m, seg, step=0.5, two_way=False):
    """Shapely polygon of the one-way road surface of ``seg`` (float64 from the arrays); with
    ``two_way``, an ordinary road's opposite carriageway (MetaDrive's two-way roads, not a row
    of the table) is added left of its centre line."""
    length = float(m["length"][seg])
    width = float(m["num_lanes"][seg] * m["lane_width"][seg])
    s = np.linspace(0.0, length, max(2, int(math.ceil(length / step)) + 1))
    d0 = 0.0
    junction = m["block_kind"][m["block"][seg]] in (K.BLOCK_ROUNDABOUT, K.BLOCK_INTERSECTION,
                                                    K.BLOCK_T_INTERSECTION)
    if two_way and m["seg_kind"][seg] == road.SEG_ROAD and not junction:
        d0 = -N * float(m["lane_width"][seg])
        if m["curvature"][seg] > 0:  # no further than (almost) the centre of a left bend
            d0 = max(d0, -0.95 / float(m["curvature"][seg]))
    left = [closed_form_point(m, seg, si, d0)[0] for si in s]
    right = [closed_form_point(m, seg, si, width)[0] for si in s]
    return Polygon(np.concatenate([left, right[::-1]]))


def valid_segs(m):
    return [int(i) for i in np.flatnonzero(m["valid"])]


def segs_of_block(m, b):
    return [i for i in valid_segs(m) if m["block"][i] == b]


def num_blocks(m):
    return int(np.sum(m["block_kind"] >= 0))


def edges(m):
    """(from, to, lane offset) of the successor table."""
    out = []
    for i in valid_segs(m):
        for k in range(road.MAX_SUCCESSORS):
            if m["successors"][i, k] >= 0:
                out.append((i, int(m["successors"][i, k]), int(m["succ_lane_offset"][i, k])))
    return out


def connected_lanes(m, a, b, off):
    return [j for j in range(int(m["num_lanes"][a])) if 0 <= j + off < int(m["num_lanes"][b])]


def to_roadmap(m):
    return RoadMap(**{k: jnp.asarray(v) for k, v in m.items()})


# ------------------------------------------------------------------ the default is unchanged
def golden_maps():
    data = np.load(GOLDEN)
    maps = {}
    for key in data.files:
        name, field = key.split("/")
        maps.setdefault(name, {})[field] = data[key]
    return maps


@pytest.mark.parametrize("vocabulary_arg", [False, True])
def test_default_maps_are_unchanged(vocabulary_arg):
    maps = golden_maps()
    assert len(maps) == 8
    for name, ref in maps.items():
        nb, nl, lw, ms, seed = name.split("_")
        kw = dict(block_vocabulary="straight_curve") if vocabulary_arg else {}
        spec = generator.MapSpec(int(nb), int(nl), float(lw), int(ms), **kw)
        m = generator.generate_map(int(seed), spec)
        assert len(ref) == 20
        for field, value in ref.items():
            assert m[field].dtype == value.dtype, (name, field)
            np.testing.assert_array_equal(m[field], value, err_msg=f"{name} {field}")


def test_default_bank_is_unchanged_and_has_chain_values_in_new_fields():
    ref = golden_maps()["3_3_3.5_16_1000"]
    bank = generator.make_map_bank([1000, 1019], generator.MapSpec(3, 3, 3.5, 16))
    for field, value in ref.items():
        np.testing.assert_array_equal(np.asarray(getattr(bank, field))[0], value, err_msg=field)
    for i in range(2):
        m = map_row(bank, i)
        n = int(m["route_length"])
        assert np.all(m["succ_lane_offset"] == 0) and np.all(m["pred_lane_offset"] == 0)
        assert list(m["predecessors"][:n, 0]) == [-1] + list(range(n - 1))
        assert np.all(m["predecessors"][:, 1:] == -1) and np.all(m["predecessors"][n:] == -1)
        assert np.all(m["inner_line"][:n] == LINE_BROKEN) and np.all(m["inner_line"][n:] == LINE_NONE)
        assert np.all(m["seg_kind"][:n] == road.SEG_ROAD) and np.all(m["seg_kind"][n:] == road.SEG_PAD)
        np.testing.assert_array_equal(m["spawnable"], m["valid"] & (m["block"] >= 1))
        np.testing.assert_array_equal(m["block_sockets"][:, 0], m["block_last_seg"])
        assert np.all(m["block_sockets"][:, 1:] == -1)
        for b in range(4):
            first, last = m["block_first_seg"][b], m["block_last_seg"][b]
            expect = {K.BLOCK_FIRST: [-1, -1], K.BLOCK_STRAIGHT: [first, -1],
                      K.BLOCK_CURVE: [first, last]}[int(m["block_kind"][b])]
            assert list(m["block_accident_segs"][b]) == expect


def test_hand_built_maps_get_chain_values_for_the_new_fields():
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    i = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    rmap = RoadMap(
        start_xy=f([[0, 0], [10, 0], [20, 0], [0, 0]]), start_heading=f([0, 0, 0, 0]),
        length=f([10, 10, 10, 0]), curvature=f([0, 0, 0, 0]), num_lanes=i([2, 2, 2, 0]),
        lane_width=f([3.5] * 4), left_line=i([2, 2, 2, 0]), right_line=i([2, 2, 2, 0]),
        successors=i([[1, -1, -1], [2, -1, -1], [-1, -1, -1], [-1, -1, -1]]),
        block=i([0, 1, 1, -1]), block_s0=f([0, 0, 10, 0]), valid=jnp.array([1, 1, 1, 0], bool),
        route=i([0, 1, 2, -1]), route_length=i(3), route_s0=f([0, 10, 20, 0]),
        seg_route_pos=i([0, 1, 2, -1]), block_kind=i([0, 1]), block_first_seg=i([0, 1]),
        block_last_seg=i([0, 2]), block_length=f([10, 20]))
    np.testing.assert_array_equal(rmap.predecessors, [[-1] * 3, [0, -1, -1], [1, -1, -1], [-1] * 3])
    np.testing.assert_array_equal(rmap.succ_lane_offset, np.zeros((4, 3)))
    np.testing.assert_array_equal(rmap.spawnable, [False, True, True, False])
    np.testing.assert_array_equal(rmap.block_sockets, [[0, -1, -1], [2, -1, -1]])
    np.testing.assert_array_equal(rmap.seg_kind, [0, 0, 0, -1])
    # The list __post_init__ checks before filling in is exactly the set of defaulted fields.
    assert set(road._chain_defaults(rmap)) == set(road._CHAIN_DEFAULTED)
    # Survives jit and tree_map unchanged.
    again = jax.jit(lambda r: r)(rmap)
    for name in vars(rmap):
        np.testing.assert_array_equal(np.asarray(getattr(again, name)), np.asarray(getattr(rmap, name)))


# ----------------------------------------------------------------------------- generation
@pytest.mark.parametrize("num_seeds", [50, pytest.param(500, marks=pytest.mark.slow)])
def test_generation_never_fails_for_the_first_seeds(num_seeds):
    kinds = set()
    for seed in range(num_seeds):
        m = full_map(seed) if seed in PROPERTY_SEEDS else generator.generate_map(seed, SPEC_FULL)
        n = int(m["valid"].sum())
        assert m["valid"][:n].all() and not m["valid"][n:].any()
        assert num_blocks(m) == 4 and m["block_kind"][0] == K.BLOCK_FIRST
        kinds.update(int(k) for k in m["block_kind"][1:])
    assert kinds == set(generator.BLOCK_PROBABILITIES_V2)  # every block type occurs
    for name, spec in SCENARIO_SPECS.items():
        seq = [blocks.KIND_OF_ID[c] for c in generator.SCENARIOS[name][0]]
        for seed in range(num_seeds):
            m = generator.generate_map(seed, spec)
            assert list(m["block_kind"]) == [K.BLOCK_FIRST] + seq, (name, seed)
    for seed in range(100):
        assert num_blocks(generator.generate_map(seed, SPEC_LONG)) == 9


def test_generator_is_deterministic_and_seeds_differ():
    a, b = generator.generate_map(77, SPEC_FULL), generator.generate_map(77, SPEC_FULL)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    c = generator.generate_map(78, SPEC_FULL)
    assert not np.array_equal(a["start_xy"], c["start_xy"])


def test_block_kinds_are_drawn_with_metadrive_v2_probabilities():
    rng = np.random.default_rng(0)
    draws = 20000
    counts = {}
    for _ in range(draws):
        k = generator.sample_block_kind(rng, "full")
        counts[k] = counts.get(k, 0) + 1
    v2 = {K.BLOCK_CURVE: 0.3, K.BLOCK_STRAIGHT: 0.1, K.BLOCK_IN_RAMP: 0.1, K.BLOCK_OUT_RAMP: 0.1,
          K.BLOCK_INTERSECTION: 0.15, K.BLOCK_T_INTERSECTION: 0.15, K.BLOCK_ROUNDABOUT: 0.1}
    assert set(counts) == set(v2)
    for k, p in v2.items():
        sigma = math.sqrt(draws * p * (1 - p))
        assert abs(counts[k] - draws * p) < 4 * sigma, (k, counts[k])


def test_blocks_attach_to_random_sockets_and_the_route_leaves_by_a_random_exit():
    kinds = (K.BLOCK_ROUNDABOUT, K.BLOCK_INTERSECTION, K.BLOCK_T_INTERSECTION)
    attached = {k: set() for k in kinds}  # sockets the next block attached to
    final = {k: set() for k in kinds}  # exits of the last block the route left by
    for seed in range(300):
        m = full_map(seed) if seed in PROPERTY_SEEDS else generator.generate_map(seed, SPEC_FULL)
        for b in range(1, 4):
            kind = int(m["block_kind"][b])
            if kind in kinds:
                sockets = list(m["block_sockets"][b])
                (attached if b < 3 else final)[kind].add(sockets.index(m["block_last_seg"][b]))
    for used in (attached, final):
        assert used[K.BLOCK_ROUNDABOUT] == {0, 1, 2}
        assert used[K.BLOCK_INTERSECTION] == {0, 1, 2}
        assert used[K.BLOCK_T_INTERSECTION] == {0, 1}


# ---------------------------------------------------------------------- lane connections
@pytest.mark.parametrize("name,m", MAPS, ids=MAP_IDS)
def test_every_connected_lane_starts_where_its_predecessor_ends(name, m):
    for a in valid_segs(m):
        succ = list(m["successors"][a])
        k_valid = [k for k, s in enumerate(succ) if s >= 0]
        assert k_valid == list(range(len(k_valid)))  # -1 padding only at the end
    for a, b, off in edges(m):
        assert m["valid"][b]
        lanes = connected_lanes(m, a, b, off)
        assert lanes, (name, a, b, off)  # no edge without a connected lane
        w = float(m["lane_width"][a])
        for j in lanes:
            end_xy, end_h = closed_form_point(m, a, float(m["length"][a]), (j + 0.5) * w)
            start_xy, start_h = closed_form_point(m, b, 0.0, (j + off + 0.5) * w)
            assert np.linalg.norm(end_xy - start_xy) < 0.01, (name, a, b, j, end_xy, start_xy)
            assert abs(wrap(end_h - start_h)) < 1e-3, (name, a, b, j)
    # Predecessors are the successor table read backwards, the route predecessor first.
    back = {}
    for a, b, off in edges(m):
        back.setdefault(b, set()).add((a, -off))
    for i in valid_segs(m):
        preds = {(int(p), int(o)) for p, o in zip(m["predecessors"][i], m["pred_lane_offset"][i])
                 if p >= 0}
        assert preds == back.get(i, set()), (name, i)
        pos = int(m["seg_route_pos"][i])
        if pos > 0:
            assert m["predecessors"][i, 0] == m["route"][pos - 1]
    assert np.all(m["successors"][~m["valid"]] == -1)


@pytest.mark.parametrize("name,m", MAPS, ids=MAP_IDS)
def test_lanes_end_only_at_map_ends_and_at_in_ramp_merges(name, m):
    """A lane with no continuation ends the map there, or is an in-ramp's acceleration lane
    (MetaDrive's forced merge); successors/predecessors never cross more than one block."""
    for a in valid_segs(m):
        lanes, w = int(m["num_lanes"][a]), float(m["lane_width"][a])
        succ = [(b, off) for x, b, off in edges(m) if x == a]
        for j in range(lanes):
            continues = any(0 <= j + off < m["num_lanes"][b] for b, off in succ)
            if continues or not succ:
                continue
            kind = int(m["block_kind"][m["block"][a]])
            assert kind == K.BLOCK_IN_RAMP and j == lanes - 1, (name, a, j)
            assert all(m["num_lanes"][b] == lanes - 1 for b, _ in succ)
        for b, _ in succ:
            assert m["block"][b] - m["block"][a] in (0, 1)
    # Map ends: the route's end, the exits nothing attaches to, the ways back beside the entry
    # of junctions and the out-ramp's ramp.
    ends = [a for a in valid_segs(m) if m["successors"][a, 0] < 0]
    route_end = int(m["route"][int(m["route_length"]) - 1])
    assert route_end in ends
    for a in ends:
        kind = int(m["block_kind"][m["block"][a]])
        in_sockets = a in m["block_sockets"][m["block"][a]]
        assert (a == route_end or in_sockets or kind in (K.BLOCK_ROUNDABOUT, K.BLOCK_INTERSECTION,
                                                           K.BLOCK_T_INTERSECTION)
                or (kind == K.BLOCK_OUT_RAMP and m["seg_kind"][a] == road.SEG_RAMP)), (name, a)


def test_lane_helpers_match_the_table():
    m = next(m for s in PROPERTY_SEEDS if (m := full_map(s)) is not None
             and {K.BLOCK_IN_RAMP, K.BLOCK_OUT_RAMP} & set(m["block_kind"].tolist()))
    rmap = to_roadmap(m)
    segs = jnp.asarray(np.repeat(np.arange(m["length"].shape[0]), 4), jnp.int32)
    lanes = jnp.asarray(np.tile(np.arange(4), m["length"].shape[0]), jnp.int32)
    s_seg, s_lane = jax.jit(road.lane_successors)(rmap, segs, lanes)
    p_seg, p_lane = jax.jit(road.lane_predecessors)(rmap, segs, lanes)
    ends = jax.jit(road.lane_ends)(rmap, segs, lanes)
    for row, (a, j) in enumerate(zip(np.asarray(segs), np.asarray(lanes))):
        expect = []
        for k in range(road.MAX_SUCCESSORS):
            b, off = m["successors"][a, k], m["succ_lane_offset"][a, k]
            ok = b >= 0 and 0 <= j + off < m["num_lanes"][b]
            expect.append((b, j + off) if ok else (-1, -1))
        assert list(zip(np.asarray(s_seg[row]), np.asarray(s_lane[row]))) == expect
        assert bool(ends[row]) == all(e[0] < 0 for e in expect)
        for k in range(road.MAX_PREDECESSORS):
            p = int(p_seg[row, k])
            if p >= 0:  # the predecessor's lane leads here
                pj = int(p_lane[row, k])
                assert any(m["successors"][p, q] == a and pj + m["succ_lane_offset"][p, q] == j
                           for q in range(road.MAX_SUCCESSORS))
    # An in-ramp's acceleration lane ends, the lanes beside it do not.
    ramp_blocks = np.flatnonzero(m["block_kind"] == K.BLOCK_IN_RAMP)
    if len(ramp_blocks):
        acc = next(i for i in segs_of_block(m, ramp_blocks[0]) if m["num_lanes"][i] == N + 1)
        got = jax.jit(road.lane_ends)(rmap, jnp.full(N + 1, acc, jnp.int32), jnp.arange(N + 1))
        assert list(np.asarray(got)) == [False] * N + [True]


# ------------------------------------------------------------------------------- overlaps
@pytest.mark.parametrize("name,m", MAPS, ids=MAP_IDS)
def test_blocks_overlap_only_where_they_connect(name, m):
    """Blocks that do not connect share no surface; a block and the next one only near the end
    of the socket road joining them (within a road width of its middle: a roundabout's ring
    passes over the corner of its entry road)."""
    polys = {b: unary_union([surface(m, i) for i in segs_of_block(m, b)])
             for b in range(num_blocks(m))}
    for a in polys:
        for b in polys:
            if b <= a:
                continue
            inter = polys[a].intersection(polys[b])
            if b - a == 1:
                sock = int(m["block_last_seg"][a])
                width = float(m["num_lanes"][sock] * m["lane_width"][sock])
                mid, _ = closed_form_point(m, sock, float(m["length"][sock]), 0.5 * width)
                outside = inter.difference(Point(*mid).buffer(width)).area
                assert outside < 0.05, (name, a, b, outside)
                # Away from the seam, MetaDrive's sidewalk clearance.
                seam_xy, _ = closed_form_point(m, sock, float(m["length"][sock]), 0.0)
                far = polys[a].difference(Point(*seam_xy).buffer(2 * width + generator.CLEARANCE + 1))
                assert far.is_empty or far.distance(polys[b]) >= generator.CLEARANCE - 0.01
            else:
                assert inter.area == 0.0, (name, a, b, inter.area)
                assert polys[a].distance(polys[b]) >= generator.CLEARANCE - 0.01, (name, a, b)
    # MetaDrive's roads are two-way: their opposite carriageways keep the clearance too.
    two_way = {b: unary_union([surface(m, i, two_way=True) for i in segs_of_block(m, b)])
               for b in range(num_blocks(m))}
    for a in two_way:
        for b in two_way:
            if b - a >= 2:
                assert two_way[a].distance(two_way[b]) >= generator.CLEARANCE - 0.01, (name, a, b)


def test_the_generators_overlap_geometry_agrees_with_shapely():
    """``blocks.Footprint`` (numpy closed forms the generator's checks use) against shapely
    polygons of the same bands: distances and insideness of random points."""
    import shapely

    rng = np.random.default_rng(3)
    for trial in range(21):
        kind = list(generator.BLOCK_PROBABILITIES_V2)[trial % 7]
        block = blocks.build_block(kind, rng, (rng.uniform(-50, 50, 2), rng.uniform(-3, 3)), N, W)
        reserve = bool(trial % 2)
        fp = blocks.Footprint(block.segments, reserve=reserve)
        polys = []
        for seg in block.segments:
            d0, d1 = blocks.segment_band(seg, reserve)
            s = np.linspace(0.0, seg.length, max(2, int(seg.length / 0.1) + 1))
            left = [seg.pose(x, d0)[0] for x in s]
            right = [seg.pose(x, d1)[0] for x in s]
            polys.append(Polygon(np.concatenate([left, right[::-1]])))
        union = unary_union(polys)
        pts = np.asarray(block.segments[0].xy) + rng.uniform(-120, 120, (150, 2))
        pts = np.concatenate([pts, fp.outline[rng.integers(len(fp.outline), size=100)]
                              + rng.normal(0, 1.0, (100, 2))])
        dist, depth, near = fp.distance(pts), fp.depth(pts), fp.distance(pts, 3.0)
        ref = shapely.distance(union, shapely.points(pts))
        np.testing.assert_allclose(dist, ref, atol=5e-3)
        assert np.all(np.where(dist < 3.0, near == dist, near >= 3.0))
        inside = shapely.contains_xy(union.buffer(-0.02), pts[:, 0], pts[:, 1])
        assert inside.sum() > 10
        assert np.all(depth[inside] > 0) and np.all(depth[ref > 0.02] == 0)


# ----------------------------------------------------------------------------------- routes
@pytest.mark.parametrize("name,m", MAPS, ids=MAP_IDS)
def test_route_is_connected_from_spawn_to_destination(name, m):
    n = int(m["route_length"])
    route = [int(r) for r in m["route"][:n]]
    assert np.all(m["route"][n:] == -1) and len(set(route)) == n
    assert all(m["valid"][r] for r in route)
    assert route[0] == 0 and m["block"][route[0]] == 0
    for a, b in zip(route[:-1], route[1:]):
        assert m["successors"][a, 0] == b, (name, a, b)
        assert m["succ_lane_offset"][a, 0] == 0
        assert len(connected_lanes(m, a, b, 0)) == min(m["num_lanes"][a], m["num_lanes"][b])
    # Through every block in order, entering at block_first_seg and leaving by a socket.
    nb = num_blocks(m)
    assert [int(m["block"][r]) for r in route] == sorted(int(m["block"][r]) for r in route)
    assert {int(m["block"][r]) for r in route} == set(range(nb))
    for b in range(nb):
        on = [r for r in route if m["block"][r] == b]
        assert on[0] == m["block_first_seg"][b] and on[-1] == m["block_last_seg"][b]
        assert on[-1] in m["block_sockets"][b]
        np.testing.assert_allclose(m["block_length"][b], m["length"][on].sum(), rtol=1e-5)
        np.testing.assert_allclose(m["block_s0"][on],
                                   np.concatenate([[0.0], np.cumsum(m["length"][on])[:-1]]),
                                   rtol=1e-5, atol=1e-4)
        # The block's rows are contiguous, route path first.
        rows = segs_of_block(m, b)
        assert rows == list(range(rows[0], rows[0] + len(rows))) and rows[:len(on)] == on
        assert np.all(m["block_s0"][rows[len(on):]] == road.OFF_ROUTE_BLOCK_S0)
    assert m["successors"][route[-1], 0] == -1  # the destination ends the map
    np.testing.assert_allclose(m["route_s0"][:n],
                               np.concatenate([[0.0], np.cumsum(m["length"][route][:-1])]),
                               rtol=1e-5, atol=1e-3)
    expect_pos = np.full(m["valid"].shape, -1)
    expect_pos[route] = np.arange(n)
    np.testing.assert_array_equal(m["seg_route_pos"], expect_pos)


# ----------------------------------------------------------------------------- localisation
_localize = jax.jit(road.localize)
_w2f = jax.jit(road.world_to_frenet)


@functools.lru_cache(maxsize=None)
def map_tools(pos):
    _, m = MAPS[pos]
    polys = {i: surface(m, i, step=0.25) for i in valid_segs(m)}
    return to_roadmap(m), polys


@settings(max_examples=60, deadline=None)
@given(st.integers(0, len(MAPS) - 1), st.data())
def test_localize_returns_the_lane_segment_and_its_frenet(pos, data):
    name, m = MAPS[pos]
    segs = valid_segs(m)
    seg = data.draw(st.sampled_from(segs), label="segment")
    length, lanes, w = float(m["length"][seg]), int(m["num_lanes"][seg]), float(m["lane_width"][seg])
    s = data.draw(st.floats(0.05 * length, 0.95 * length), label="s")
    lane = data.draw(st.integers(0, lanes - 1), label="lane")
    d = (lane + 0.5 + data.draw(st.floats(-0.45, 0.45), label="offset in lane")) * w
    xy, _ = closed_form_point(m, seg, s, d)
    rmap, polys = map_tools(pos)
    pt = jnp.asarray(xy, jnp.float32)
    s_all, d_all = _w2f(rmap, pt)
    assert abs(float(s_all[seg]) - s) < 2e-3 and abs(float(d_all[seg]) - d) < 2e-3
    loc = _localize(rmap, pt, jnp.array([seg, -1], jnp.int32))
    assert bool(loc.on_road) and int(loc.seg) == seg, (name, seg, int(loc.seg))
    assert abs(float(loc.s) - s) < 2e-3 and abs(float(loc.d) - d) < 2e-3
    # Where no other segment contains the point, no preference is needed.
    others = [i for i, p in polys.items() if i != seg and p.buffer(0.05).contains(Point(xy))]
    if not others:
        loc = _localize(rmap, pt, jnp.array([-1, -1], jnp.int32))
        assert bool(loc.on_road) and int(loc.seg) == seg, (name, seg, int(loc.seg))


# ----------------------------------------------------------------------- block geometry
def _blocks_of_kind(kind, maps=None):
    for name, m in maps or MAPS:
        for b in range(1, num_blocks(m)):
            if m["block_kind"][b] == kind:
                yield name, m, segs_of_block(m, b)


def _lane_radius(m, seg, lane):
    """Signed centre radius of lane ``lane`` (+ left)."""
    return 1.0 / float(m["curvature"][seg]) + (lane + 0.5) * float(m["lane_width"][seg])


def _angle_deg(m, seg):
    return math.degrees(abs(float(m["curvature"][seg])) * float(m["length"][seg]))


def _lines(m, seg):
    return int(m["left_line"][seg]), int(m["right_line"][seg]), int(m["inner_line"][seg])


CCC = (LINE_CONTINUOUS, LINE_CONTINUOUS, LINE_BROKEN)  # an ordinary road


def road_end(m, seg):
    return closed_form_point(m, seg, float(m["length"][seg]), 0.0)[0]


def twin_exit(m, approach, sockets):
    """The exit beside a junction's approach road (they share a centre line, reversed)."""
    return min(sockets, key=lambda x: np.linalg.norm(m["start_xy"][x] - road_end(m, approach)))


def test_every_block_kind_is_checked():
    seen = {int(k) for _, m in MAPS for k in m["block_kind"][1:]}
    assert seen == set(generator.BLOCK_PROBABILITIES_V2)


def test_straight_and_curve_follow_metadrive():
    n_curves = 0
    for name, m, segs in _blocks_of_kind(K.BLOCK_STRAIGHT):
        assert len(segs) == 1 and 40 <= m["length"][segs[0]] <= 80 and m["curvature"][segs[0]] == 0
        assert _lines(m, segs[0]) == CCC
    for name, m, segs in _blocks_of_kind(K.BLOCK_CURVE):
        arc, rd = segs
        n_curves += 1
        # MetaDrive's radius is the rightmost lane's (its "basic lane").
        radius = abs(_lane_radius(m, arc, N - 1))
        assert 25 - 1e-3 <= radius <= 60 + 1e-3, (name, radius)
        assert 45 - 1e-3 <= _angle_deg(m, arc) <= 135 + 1e-3
        assert 40 <= m["length"][rd] <= 80 and m["curvature"][rd] == 0
        assert _lines(m, arc) == _lines(m, rd) == CCC
    assert n_curves > 10


def test_in_ramp_follows_metadrive():
    count = 0
    for name, m, segs in _blocks_of_kind(K.BLOCK_IN_RAMP):
        count += 1
        assert len(segs) == 8
        extend, acc, taper, sock = segs[:4]  # the route path
        ramp = [i for i in segs if m["seg_kind"][i] == road.SEG_RAMP]
        assert len(ramp) == 4 and set(ramp) == set(segs[4:])
        np.testing.assert_allclose(m["length"][extend], MD_RAMP_LONGITUDE + 10, rtol=1e-5)
        assert 20 - 1e-4 <= m["length"][acc] <= 40 + 1e-4 and m["num_lanes"][acc] == N + 1
        np.testing.assert_allclose(m["length"][[taper, sock]], [W, 20.0], rtol=1e-5)
        assert m["num_lanes"][extend] == m["num_lanes"][taper] == m["num_lanes"][sock] == N
        assert _lines(m, extend) == _lines(m, acc) == _lines(m, sock) == CCC
        assert _lines(m, taper) == (LINE_CONTINUOUS, LINE_BROKEN, LINE_BROKEN)  # the merge taper
        # The ramp: 15 m straight, 10 deg left bend (lane radius 40), 20 m, 10 deg right bend.
        r0, r1, r2, r3 = sorted(ramp, key=lambda i: list(m["successors"][:, 0]).index(i)
                                if i in m["successors"][:, 0] else -1)
        assert all(m["num_lanes"][i] == 1 for i in ramp)
        np.testing.assert_allclose(m["length"][[r0, r2]], [15.0, 20.0], rtol=1e-5)
        np.testing.assert_allclose([_lane_radius(m, r1, 0), _lane_radius(m, r3, 0)], [40, -40],
                                   rtol=1e-4)
        np.testing.assert_allclose([_angle_deg(m, r1), _angle_deg(m, r3)], [10, 10], rtol=1e-4)
        assert all(_lines(m, i)[:2] == (LINE_CONTINUOUS, LINE_CONTINUOUS) for i in ramp)
        # It starts 10 m into the block, MetaDrive's lateral distance + a lane right of the
        # rightmost lane, and joins the acceleration road as its lane N.
        start = np.asarray(m["start_xy"][r0], np.float64)
        expect, _ = closed_form_point(m, extend, 10.0, (N - 0.5) * W + MD_RAMP_LATERAL + W - 0.5 * W)
        np.testing.assert_allclose(start, expect, atol=0.01)
        assert list(m["successors"][r3]) == [acc, -1, -1] and m["succ_lane_offset"][r3, 0] == N
        assert m["spawnable"][segs].all()
        assert list(m["block_accident_segs"][m["block"][extend]]) == [extend, acc]
    assert count >= 3


def test_out_ramp_follows_metadrive():
    count = 0
    for name, m, segs in _blocks_of_kind(K.BLOCK_OUT_RAMP):
        count += 1
        assert len(segs) == 7
        taper, dec, sock = segs[:3]
        ramp = segs[3:]
        assert all(m["seg_kind"][i] == road.SEG_RAMP and m["num_lanes"][i] == 1 for i in ramp)
        np.testing.assert_allclose(m["length"][taper], W, rtol=1e-5)
        assert 20 - 1e-4 <= m["length"][dec] <= 40 + 1e-4 and m["num_lanes"][dec] == N + 1
        np.testing.assert_allclose(m["length"][sock], MD_RAMP_LONGITUDE + 15, rtol=1e-5)
        assert _lines(m, taper) == (LINE_CONTINUOUS, LINE_BROKEN, LINE_BROKEN)
        assert _lines(m, dec) == _lines(m, sock) == CCC
        # The deceleration lane N leaves as the ramp: right bend, 20 m, left bend, 15 m.
        assert list(m["successors"][dec]) == [sock, ramp[0], -1]
        assert list(m["succ_lane_offset"][dec]) == [0, -N, 0]
        r1, r2, r3, r4 = ramp
        np.testing.assert_allclose([_lane_radius(m, r1, 0), _lane_radius(m, r3, 0)], [-40, 40],
                                   rtol=1e-4)
        np.testing.assert_allclose([_angle_deg(m, r1), _angle_deg(m, r3)], [10, 10], rtol=1e-4)
        np.testing.assert_allclose(m["length"][[r2, r4]], [20.0, 15.0], rtol=1e-5)
        assert m["successors"][r4, 0] == -1  # the ramp leaves the map
        assert list(m["block_accident_segs"][m["block"][dec]]) == [dec, sock]
    assert count >= 3


def test_ramp_stray_lines_lie_on_metadrives_recorded_lines(metadrive_data):
    """Oracle: the continuous-line bodies Bullet holds for 161 ramp blocks of MetaDrive's maps
    (``record_metadrive.py --ramp-lines``). Every point of every predicted stray line lies on
    one of them; lines drawn along the road's heading instead of world +x would not."""
    d = np.load(metadrive_data / "ramp_lines.npz")
    kinds = {"r": K.BLOCK_IN_RAMP, "R": K.BLOCK_OUT_RAMP}
    worst, across = 0.0, 0
    for i, block_id in enumerate(d["block_id"]):
        lines = blocks.ramp_stray_lines(kinds[str(block_id)], d["start_xy"][i],
                                        float(d["start_heading"][i]),
                                        float(d["lane_width"][i]), float(d["length"][i]),
                                        float(d["extension_length"][i]))
        assert len(lines) == (2 if block_id == "R" else 1)
        recorded = d["lines"][i, :d["line_count"][i]].astype(float)
        a, b = recorded[:, 0], recorded[:, 1]
        for start, end in lines:
            points = start + np.linspace(0.0, 1.0, 41)[:, None] * (end - start)
            ab = b - a
            t = np.clip(np.einsum("pkc,kc->pk", points[:, None] - a, ab)
                        / np.einsum("kc,kc->k", ab, ab), 0.0, 1.0)
            gap = np.linalg.norm(points[:, None] - (a + t[..., None] * ab), axis=-1).min(axis=1)
            worst = max(worst, float(gap.max()))
        heading = float(d["start_heading"][i])
        along = np.array([math.cos(heading), math.sin(heading)])
        direction = (lines[0][1] - lines[0][0]) / np.linalg.norm(lines[0][1] - lines[0][0])
        across += abs(float(direction @ along)) < 0.5
    assert worst < 1e-3, worst
    assert (d["block_id"] == "r").sum() >= 50 and (d["block_id"] == "R").sum() >= 50
    assert across >= 20  # the recording holds lines that stand across the road


def test_maps_hold_the_stray_lines_of_their_ramps():
    """Each in-ramp gives one stray line, each out-ramp two, with MetaDrive's extension length
    (20-40 m along world +x, across one lane width); other blocks and chain maps give none."""
    seen = 0
    for name, m in MAPS:
        kinds = [int(k) for k in m["block_kind"] if k >= 0]
        expected = kinds.count(K.BLOCK_IN_RAMP) + 2 * kinds.count(K.BLOCK_OUT_RAMP)
        valid = m["stray_line_valid"]
        assert valid.sum() == expected and valid[:expected].all(), name
        for start, end in m["stray_lines"][:expected]:
            seen += 1
            length = np.linalg.norm(end - start)
            assert 3.0 < length < 2 * 40.0 + 40.0 + W, name  # the deceleration line: at most 2 ext + dec
        decorations = [m["stray_lines"][k] for k in range(expected)
                       if abs(abs(m["stray_lines"][k, 1, 1] - m["stray_lines"][k, 0, 1]) - W) < 1e-4]
        for start, end in decorations:
            assert 20.0 - 1e-4 <= end[0] - start[0] <= 40.0 + 1e-4, name
    assert seen >= 3
    chain = generator.generate_map(0, generator.MapSpec())
    assert not chain["stray_line_valid"].any()


def test_roundabout_follows_metadrive():
    count = 0
    for name, m, segs in _blocks_of_kind(K.BLOCK_ROUNDABOUT):
        count += 1
        b = int(m["block"][segs[0]])
        assert len(segs) == 22
        arcs = [i for i in segs if m["seg_kind"][i] == road.SEG_ROUNDABOUT]
        roads = [i for i in segs if m["seg_kind"][i] == road.SEG_ROAD]
        assert len(arcs) == 16 and len(roads) == 6
        np.testing.assert_allclose(m["length"][roads], 35.0, rtol=1e-5)
        right_bends = [i for i in arcs if m["curvature"][i] < 0]  # 4 entries + 4 exits
        left_arcs = [i for i in arcs if m["curvature"][i] > 0]
        assert len(right_bends) == 8 and len(left_arcs) == 8
        exit_radius = {round(-_lane_radius(m, i, N - 1), 3) for i in right_bends}
        assert len(exit_radius) == 1 and 5 - 1e-3 <= exit_radius.pop() <= 15 + 1e-3
        r_exit = -_lane_radius(m, right_bends[0], N - 1)
        np.testing.assert_allclose([_angle_deg(m, i) for i in right_bends], 60.0, rtol=1e-4)
        ring = [i for i in left_arcs if abs(_angle_deg(m, i) - 30.0) < 1e-2]
        link = [i for i in left_arcs if abs(_angle_deg(m, i) - 60.0) < 1e-2]
        assert len(ring) == 4 and len(link) == 4
        inner = _lane_radius(m, ring[0], N - 1) - (2 * N - 1) * W
        assert 15 - 1e-3 <= inner <= 45 + 1e-3
        np.testing.assert_allclose([_lane_radius(m, i, N - 1) for i in ring],
                                   inner + (2 * N - 1) * W, rtol=1e-4)
        np.testing.assert_allclose([_lane_radius(m, i, N - 1) for i in link],
                                   ((2 * N - 1) * W / 2 + r_exit) / math.cos(math.radians(60)) - r_exit,
                                   rtol=1e-4)
        for i in right_bends:
            assert _lines(m, i) == (LINE_NONE, LINE_CONTINUOUS, LINE_NONE)
        for i in ring:
            assert _lines(m, i) == (LINE_CONTINUOUS, LINE_CONTINUOUS, LINE_BROKEN)
            assert m["spawnable"][i]  # MetaDrive's intermediate spawn places
            assert sorted(m["successors"][i][:2]) == sorted(
                [j for j in segs if m["predecessors"][j, 0] == i or i in m["predecessors"][j]])
        for i in link:
            assert _lines(m, i) == (LINE_CONTINUOUS, LINE_BROKEN, LINE_BROKEN)
        # Three exits (sockets), three approach roads; the approach of a used exit spawns none.
        sockets = [int(x) for x in m["block_sockets"][b] if x >= 0]
        assert len(sockets) == 3 and set(sockets) <= set(roads)
        approach = [i for i in roads if i not in sockets]
        assert all(m["predecessors"][i, 0] == -1 for i in approach)
        used = int(m["block_last_seg"][b]) if b + 1 < num_blocks(m) else None
        for i in approach:
            # The approach road beside an exit shares its centre line, reversed.
            twin = twin_exit(m, i, sockets)
            np.testing.assert_allclose(m["start_xy"][twin], road_end(m, i), atol=0.01)
            assert bool(m["spawnable"][i]) == (twin != used)
        assert not m["spawnable"][[i for i in segs if i not in ring and i not in approach]].any()
    assert count >= 3


@pytest.mark.parametrize("exit_radius,inner_radius",
                         [(5.0, 45.0), (5.0, 15.0), (15.0, 15.0), (15.0, 45.0)])
def test_roundabouts_at_the_ends_of_metadrives_ranges_fit(exit_radius, inner_radius):
    spec = generator.MapSpec(2, block_sequence="SO",
                             block_params={1: dict(exit_radius=exit_radius, inner_radius=inner_radius)})
    for seed in range(3):
        m = generator.generate_map(seed, spec)
        arcs = segs_of_block(m, 2)
        entry = int(m["block_first_seg"][2])
        assert m["seg_kind"][entry] == road.SEG_ROUNDABOUT and len(arcs) == 22
        np.testing.assert_allclose(-_lane_radius(m, entry, N - 1), exit_radius, rtol=1e-4)
        ring = int(m["successors"][entry, 0])
        np.testing.assert_allclose(_lane_radius(m, ring, N - 1) - (2 * N - 1) * W, inner_radius,
                                   rtol=1e-4)


def test_intersections_follow_metadrive():
    c = 10 + (N - 0.5) * W
    counts = {K.BLOCK_INTERSECTION: 0, K.BLOCK_T_INTERSECTION: 0}
    t_types = set()
    for kind, arms in ((K.BLOCK_INTERSECTION, 4), (K.BLOCK_T_INTERSECTION, 3)):
        for name, m, segs in _blocks_of_kind(kind):
            counts[kind] += 1
            b = int(m["block"][segs[0]])
            conn = [i for i in segs if m["seg_kind"][i] == road.SEG_CONNECTOR]
            roads = [i for i in segs if m["seg_kind"][i] == road.SEG_ROAD]
            assert len(conn) == arms * (arms - 1) and len(roads) == 2 * (arms - 1)
            assert len(segs) == len(conn) + len(roads)
            np.testing.assert_allclose(m["length"][roads], 35.0, rtol=1e-5)
            rights = [i for i in conn if m["curvature"][i] < 0]
            lefts = [i for i in conn if m["curvature"][i] > 0]
            straights = [i for i in conn if m["curvature"][i] == 0]
            # MetaDrive: right turn radius 10 (rightmost lane), left turn 10 + n*w (leftmost).
            np.testing.assert_allclose([_lane_radius(m, i, N - 1) for i in rights], -10.0, rtol=1e-4)
            np.testing.assert_allclose([_lane_radius(m, i, 0) for i in lefts], 10.0 + N * W, rtol=1e-4)
            np.testing.assert_allclose([_angle_deg(m, i) for i in rights + lefts], 90.0, rtol=1e-4)
            np.testing.assert_allclose(m["length"][straights], 2 * 10 + (2 * N - 1) * W, rtol=1e-5)
            np.testing.assert_allclose(m["length"][straights], 2 * c, rtol=1e-5)
            for i in rights:
                assert _lines(m, i) == (LINE_NONE, LINE_CONTINUOUS, LINE_NONE)
            for i in lefts:
                assert _lines(m, i) == (LINE_NONE, LINE_NONE, LINE_NONE)
            sockets = [int(x) for x in m["block_sockets"][b] if x >= 0]
            assert len(sockets) == arms - 1
            if kind == K.BLOCK_INTERSECTION:
                assert len(rights) == len(lefts) == len(straights) == 4
                assert all(_lines(m, i) == (LINE_NONE, LINE_NONE, LINE_NONE) for i in straights)
                # Sockets: right, straight, left exit, relative to the entry heading.
                h0 = float(m["start_heading"][m["block_first_seg"][b]])
                turns = [wrap(float(m["start_heading"][x]) - h0) for x in sockets]
                np.testing.assert_allclose(turns, [-math.pi / 2, 0.0, math.pi / 2], atol=1e-4)
            else:
                assert len(straights) == 2
                # The through road in front of the missing arm: a continuous outer edge.
                lines = sorted(_lines(m, i) for i in straights)
                assert lines == [(LINE_NONE, LINE_NONE, LINE_BROKEN),
                                 (LINE_BROKEN, LINE_CONTINUOUS, LINE_BROKEN)]
                h0 = float(m["start_heading"][m["block_first_seg"][b]])
                turns = tuple(round(wrap(float(m["start_heading"][x]) - h0) / (math.pi / 2))
                              for x in sockets)
                t_types.add({(0, 1): 2, (-1, 1): 1, (-1, 0): 0}[turns])
            # Every approach (the parent's socket and the other arms) reaches every other arm.
            approach = [i for i in roads if i not in sockets]
            entries = [int(m["block_last_seg"][b - 1])] + approach
            for e in entries:
                outs = [x for x in m["successors"][e] if x >= 0 and m["block"][x] == b]
                assert len(outs) == arms - 1 and set(outs) <= set(conn)
            used = int(m["block_last_seg"][b]) if b + 1 < num_blocks(m) else None
            for i in approach:
                twin = twin_exit(m, i, sockets)
                assert bool(m["spawnable"][i]) == (twin != used)
            assert not m["spawnable"][conn + sockets].any()
    assert counts[K.BLOCK_INTERSECTION] >= 3 and counts[K.BLOCK_T_INTERSECTION] >= 3
    assert t_types == {0, 1, 2}


def test_first_block_and_spawn_roads():
    for name, m in MAPS:
        first = segs_of_block(m, 0)
        np.testing.assert_allclose(m["length"][first], [10.0, 40.0], atol=1e-4)
        assert not m["spawnable"][first].any()
        assert np.all(m["num_lanes"][first] == N)
        for b in range(1, num_blocks(m)):
            kind = int(m["block_kind"][b])
            if kind in (K.BLOCK_STRAIGHT, K.BLOCK_CURVE, K.BLOCK_IN_RAMP, K.BLOCK_OUT_RAMP):
                assert m["spawnable"][segs_of_block(m, b)].all()
            if kind not in generator.ACCIDENT_BLOCKS:
                assert np.all(m["block_accident_segs"][b] == -1)
            else:
                assert m["block_accident_segs"][b, 0] >= 0


# ------------------------------------------------------------------------------ scenarios
@pytest.mark.parametrize("name", sorted(generator.SCENARIOS))
def test_each_scenario_contains_its_block_on_three_lane_roads(name):
    kind = generator.SCENARIO_BLOCK[name]
    lead_in, exits = [], set()
    for seed in range(40):
        m = scenario_map(name, seed)
        assert m["block_kind"][2] == kind
        assert list(m["block_kind"]) == [K.BLOCK_FIRST, K.BLOCK_STRAIGHT, kind, K.BLOCK_STRAIGHT]
        route = m["route"][: int(m["route_length"])]
        assert np.all(m["num_lanes"][route] >= 3) and m["num_lanes"][route[0]] == 3
        assert 2 in m["block"][route]  # the route crosses the block
        lead_in.append(float(m["block_length"][1]))
        sockets = list(m["block_sockets"][2])
        exits.add(sockets.index(m["block_last_seg"][2]))
        if name == "sharp_left":
            arc = int(m["block_first_seg"][2])
            assert m["curvature"][arc] > 0  # left
            radius = _lane_radius(m, arc, N - 1)
            r_lo, r_hi = generator.SHARP_LEFT_RADIUS
            a_lo, a_hi = generator.SHARP_LEFT_ANGLE_DEG
            assert r_lo - 1e-3 <= radius <= r_hi + 1e-3
            assert a_lo - 1e-3 <= _angle_deg(m, arc) <= a_hi + 1e-3
        if name == "in_ramp":
            assert np.any(m["seg_kind"][segs_of_block(m, 2)] == road.SEG_RAMP)
    assert np.std(lead_in) > 5.0  # the ego starts at a random distance from the block
    if kind in (K.BLOCK_ROUNDABOUT, K.BLOCK_INTERSECTION):
        assert exits == {0, 1, 2}  # and leaves by a random exit


# ------------------------------------------------------------------------- spec and bank
def test_map_spec_validation_and_sizes():
    assert generator.MapSpec().max_segments == 16 and generator.MapSpec().is_original
    assert SPEC_FULL.max_segments == 2 + 3 * 22 == SPEC_FULL.worst_case_segments
    assert generator.scenario_spec("roundabout").max_segments == 2 + 1 + 22 + 1
    assert generator.scenario_spec("sharp_left").max_segments == 2 + 1 + 2 + 1
    with pytest.raises(ValueError, match="block_vocabulary"):
        generator.MapSpec(block_vocabulary="v1")
    with pytest.raises(ValueError, match="unknown block"):
        generator.MapSpec(3, block_sequence="SZS")
    with pytest.raises(ValueError, match="num_blocks"):
        generator.MapSpec(2, block_sequence="SOS")
    with pytest.raises(ValueError, match="max_segments"):
        generator.MapSpec(3, 3, 3.5, 40, block_vocabulary="full")
    with pytest.raises(ValueError, match="scenario"):
        generator.MapSpec(scenario="highway")
    for size in (blocks.MAX_BLOCK_SEGMENTS[k] for k in generator.BLOCK_PROBABILITIES_V2):
        assert size <= 22
    # The declared sizes are the builders' sizes.
    rng = np.random.default_rng(0)
    for kind in generator.BLOCK_PROBABILITIES_V2:
        sizes = {len(blocks.build_block(kind, rng, (np.zeros(2), 0.0), N, W).segments)
                 for _ in range(5)}
        assert max(sizes) == blocks.MAX_BLOCK_SEGMENTS[kind], kind


def test_make_map_bank_for_the_full_vocabulary():
    bank = generator.make_map_bank(range(3), SPEC_FULL)
    assert bank.length.shape == (3, 68) and bank.successors.shape == (3, 68, 3)
    assert bank.block_kind.shape == (3, 4) and bank.block_sockets.shape == (3, 4, 3)
    for i in range(3):
        np.testing.assert_array_equal(np.asarray(bank.start_xy[i]), full_map(i)["start_xy"])
    via_arg = generator.make_map_bank([5], generator.MapSpec(3, 3, 3.5, 16), block_vocabulary="full")
    assert via_arg.length.shape == (1, 68)
    np.testing.assert_array_equal(np.asarray(via_arg.length[0]), full_map(5)["length"])

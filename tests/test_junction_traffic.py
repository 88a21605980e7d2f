"""The env on MetaDrive's whole block vocabulary: traffic routed through junctions, forced merges
on in-ramps, spawning and accidents on every block, the scripted controller on random maps and
the named scenarios, and the config that selects them.

Oracles: shapely polygons for spawn overlaps, the road table itself for routes (a planned exit
must be one of the segments the lane continues into), the separating-axis test (checked against
shapely in test_geometry) for traffic overlaps over long rollouts.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from env_fixtures import shapely_box, shapely_circle
from envs.safedrive import controllers, generator, junctions
from envs.safedrive import traffic as tr
from envs.safedrive.geometry import boxes_overlap
from envs.safedrive.road import (NO_CONFLICT, SEG_RAMP, frenet_to_world, lane_successors,
                                 world_to_frenet)
from envs.safedrive import road as road_mod
from envs.safedrive.config import EnvConfig
from envs.safedrive.types import road_of, road_view

FULL = envs.make("SafeDriveFull-v0")
SCENARIO_ENVS = {name: envs.make(f"SafeDrive-{''.join(p.capitalize() for p in name.split('_'))}-v0")
                 for name in generator.SCENARIOS}
TRAFFIC_ENVS = {"full": FULL, "intersection": SCENARIO_ENVS["intersection"],
                "roundabout": SCENARIO_ENVS["roundabout"], "in_ramp": SCENARIO_ENVS["in_ramp"]}
TRAFFIC_BATCH, TRAFFIC_STEPS = 24, 800
FAR_AWAY = jnp.array([1.0e5, 1.0e5])


def step_traffic_alone(state, p, t, junctions):
    """One traffic step with the ego parked far off the map and every block triggered."""
    return tr.step_traffic(state.traffic, state.objects, state.road, tr.absent_ego(state.road),
                           p.traffic_speed_kmh, p.dynamics, t, junctions=junctions)


# ------------------------------------------------------------------ config and registration
def test_env_ids_select_vocabulary_and_scenarios():
    assert FULL.config.block_vocabulary == "full" and FULL.config.junctions
    assert FULL.config.max_segments == generator.MapSpec(block_vocabulary="full").worst_case_segments
    assert not envs.make("SafeDrive-v0").config.junctions
    assert not SCENARIO_ENVS["sharp_left"].config.junctions
    assert SCENARIO_ENVS["roundabout"].config.junctions
    for name, env in SCENARIO_ENVS.items():
        kinds = np.asarray(env.default_params.maps.block_kind)
        assert (kinds[:, 2] == generator.SCENARIO_BLOCK[name]).all(), name


@pytest.mark.parametrize("field, value, match", [
    ("block_vocabulary", "everything", "block_vocabulary must be one of"),
    ("scenario", "loop", "scenario must be one of"),
    ("max_segments", 40, r"max_segments must lie in \[68, 256\]"),
])
def test_bad_vocabulary_config_is_rejected(field, value, match):
    kw = {"block_vocabulary": "full", field: value}
    with pytest.raises(ValueError, match=match):
        EnvConfig(**kw)


def test_scenario_needs_its_block_count_and_ids_fix_their_fields():
    with pytest.raises(ValueError, match="num_blocks must be 3"):
        EnvConfig(scenario="roundabout", num_blocks=4)
    with pytest.raises(ValueError, match="fixed by this env id"):
        envs.make("SafeDriveFull-v0", block_vocabulary="straight_curve")


# ------------------------------------------------------------------ routes through junctions
def test_planned_exits_are_lane_successors_random_and_stable():
    """Every planned hop is a segment the previous hop's lane continues into; cars at one
    approach take every exit; advancing one segment shifts the plan without changing it."""
    road = jax.tree_util.tree_map(lambda x: x[0], SCENARIO_ENVS["intersection"].test_params.maps)
    n = 600
    approach = jnp.full((n,), int(road.route[2]), jnp.int32)  # the road into the intersection
    lane = jnp.arange(n, dtype=jnp.int32) % 3
    seeds = jax.random.bits(jax.random.key(0), (n,), jnp.uint32)
    plan = tr.plan_lanes(road, approach, lane, seeds, jnp.zeros(n, jnp.int32))
    seg, shift = np.asarray(plan.seg), np.asarray(plan.shift)
    for h in range(1, seg.shape[1] - 1):
        ok = seg[:, h + 1] >= 0
        succ, succ_lane = lane_successors(road, jnp.asarray(np.maximum(seg[:, h], 0)),
                                          jnp.asarray(np.asarray(lane) + shift[:, h]))
        succ, succ_lane = np.asarray(succ), np.asarray(succ_lane)
        hit = (succ == seg[:, h + 1, None]) & (succ_lane == (np.asarray(lane) + shift[:, h + 1])[:, None])
        assert hit[ok].any(axis=1).all(), h
    exits = set(seg[:, 2].tolist())
    assert exits == set(np.asarray(road.successors[road.route[2]]).tolist()) - {-1}
    counts = np.array([(seg[:, 2] == e).sum() for e in exits])
    assert counts.min() > n / 3 * 0.7  # roughly uniform over the three turns
    # One segment on: the plan from the next hop is the old plan shifted by one.
    nxt = tr.plan_lanes(road, jnp.asarray(seg[:, 2]), jnp.asarray(np.asarray(lane) + shift[:, 2]),
                        seeds, jnp.ones(n, jnp.int32))
    valid = seg[:, 3] >= 0
    np.testing.assert_array_equal(np.asarray(nxt.seg)[valid, 2], seg[valid, 3])


_ALONG_PLAN = jax.jit(tr._along_plan)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_obstacles_along_a_plan_match_a_loop_over_its_hops(seed):
    """``_along_plan`` against a loop over each car's hops in numpy: an obstacle is found on
    the first hop whose segment is its own (plans may revisit a segment, as on a loop), at
    that hop's start plus its ``s`` scaled, and seen shifted by the hop's lane shift."""
    rng = np.random.default_rng(seed)
    K, H, N, S = 7, tr.PLAN_AHEAD + 2, 11, 5
    seg = rng.integers(-1, S, (K, H)).astype(np.int32)  # few segments: hops repeat them
    length = rng.uniform(5.0, 60.0, S).astype(np.float32)
    scale = rng.uniform(0.9, 1.1, (K, H)).astype(np.float32)
    span = np.where(seg >= 0, length[np.maximum(seg, 0)] * scale, 0.0).astype(np.float32)
    start = (np.cumsum(span, axis=1) - span - span[:, :1]).astype(np.float32)
    shift = rng.integers(-2, 3, (K, H)).astype(np.int32)
    plan = tr.LanePlan(seg=jnp.asarray(seg), shift=jnp.asarray(shift), start=jnp.asarray(start),
                       scale=jnp.asarray(scale), stop=jnp.full((K,), jnp.inf))
    own_pos = rng.uniform(0.0, 20.0, K).astype(np.float32)
    width = rng.uniform(3.0, 4.0, K).astype(np.float32)
    obs_seg = rng.integers(-1, S, N).astype(np.int32)
    obs_s = (rng.uniform(0.0, 1.0, N) * length[np.maximum(obs_seg, 0)]).astype(np.float32)
    obs_d = rng.uniform(-2.0, 12.0, N).astype(np.float32)
    found, ahead, lateral = (np.asarray(x) for x in _ALONG_PLAN(
        plan, jnp.asarray(own_pos), jnp.asarray(width), jnp.asarray(obs_seg),
        jnp.asarray(obs_s), jnp.asarray(obs_d)))
    for k in range(K):
        for n in range(N):
            hops = [h for h in range(H) if seg[k, h] >= 0 and seg[k, h] == obs_seg[n]]
            assert found[k, n] == bool(hops)
            if not hops:
                assert ahead[k, n] == np.inf and lateral[k, n] == pytest.approx(obs_d[n])
                continue
            h = hops[0]
            assert ahead[k, n] == pytest.approx(start[k, h] + obs_s[n] * scale[k, h] - own_pos[k],
                                                abs=1e-4)
            assert lateral[k, n] == pytest.approx(obs_d[n] - shift[k, h] * width[k], abs=1e-5)


def test_chain_maps_plan_and_drive_as_the_general_rules():
    """On Straight/Curve banks (``branching`` False) the chain plan equals ``plan_lanes`` for
    every segment row and lane, and traffic driven with the chain rules equals traffic driven
    with the general ones."""
    chain = envs.make("SafeDrive-v0")
    assert not chain.config.branching and FULL.config.branching
    maps = chain.default_params.maps
    S = maps.length.shape[1]
    seg = jnp.repeat(jnp.arange(S, dtype=jnp.int32), 3)  # every row and lane of a map
    lane = jnp.tile(jnp.arange(3, dtype=jnp.int32), S)

    @jax.jit
    def plans(road, seeds):
        done = jnp.arange(seg.shape[0], dtype=jnp.int32)
        return tr.plan_lanes(road, seg, lane, seeds, done), tr.plan_chain(road, seg, lane)

    for m in range(3):
        road = jax.tree_util.tree_map(lambda x: x[m], maps)
        on_map = np.asarray(seg) < int(road.route_length)
        general, fast = plans(road, jax.random.bits(jax.random.key(m), seg.shape, jnp.uint32))
        for a, b in zip(jax.tree_util.tree_leaves(general), jax.tree_util.tree_leaves(fast)):
            np.testing.assert_array_equal(np.asarray(a)[on_map], np.asarray(b)[on_map])
    p = chain.make_params(traffic_density=0.2, accident_prob=1.0)

    @jax.jit
    def both(keys):
        states, _ = jax.vmap(chain.reset, in_axes=(0, None))(keys, p)
        states = chain.with_road(states, p)
        states = states.replace(traffic=states.traffic.replace(active=states.traffic.valid))

        def run(branching):
            def step(state, t):
                cars = tr.step_traffic(
                    state.traffic, state.objects, state.road, tr.absent_ego(state.road),
                    p.traffic_speed_kmh, p.dynamics, t, junctions=False, branching=branching)
                return state.replace(traffic=cars), None
            return jax.vmap(lambda s: jax.lax.scan(step, s, jnp.arange(150))[0].traffic)(states)
        return run(True), run(False)

    general, fast = both(jax.random.split(jax.random.key(5), 4))
    assert int(np.asarray(general.segs_done).sum()) > 0  # the cars did cross segments
    # Every discrete decision agrees; positions and speeds up to XLA's float reassociation of
    # the two programs (about 1e-3 m after 150 steps).
    for a, b in zip(jax.tree_util.tree_leaves(general), jax.tree_util.tree_leaves(fast)):
        a, b = np.asarray(a), np.asarray(b)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-2)
        else:
            np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------ junction lane conflicts
@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_junction_conflict_table_matches_shapely(name):
    """junction_clear[b, a] against shapely: lanes conflict iff their centre lines come within
    the radius, and the clear point is the last point of b within the radius of a."""
    from shapely.geometry import LineString, Point

    m = generator.generate_map(3, generator.scenario_spec(name))
    first, clear = m["junction_first"], m["junction_clear"]
    lanes = {}
    for i in np.flatnonzero(first >= 0):
        for lane in range(int(m["num_lanes"][i])):
            d = (lane + 0.5) * float(m["lane_width"][i])
            _, pts = junctions.lane_centre_points(m["start_xy"][i].astype(np.float64),
                                                  float(m["start_heading"][i]),
                                                  float(m["length"][i]),
                                                  float(m["curvature"][i]), d, step=0.05)
            scale = 1.0 + float(m["curvature"][i]) * d  # lane metres per reference metre
            lanes[int(first[i]) + lane] = (LineString(pts), scale)
    assert len(lanes) == {"roundabout": 48, "intersection": 36}[name]
    radius, checked, conflicts = junctions.CONFLICT_RADIUS, 0, 0
    for b, (line_b, scale_b) in lanes.items():
        for a, (line_a, _) in lanes.items():
            if a == b:
                assert clear[b, a] == NO_CONFLICT
                continue
            gap = line_a.distance(line_b)
            if abs(gap - radius) < 0.05:
                continue  # too close to the radius for a sampled table to decide
            checked += 1
            assert (clear[b, a] > 0.5 * NO_CONFLICT) == (gap < radius), (a, b, gap)
            if gap < radius:
                conflicts += 1
                near = line_b.intersection(line_a.buffer(radius, quad_segs=64))
                last = max(line_b.project(Point(c)) for g in getattr(near, "geoms", [near])
                           for c in g.coords)  # lane metres along b
                slack = 0.15  # the table samples every SAMPLE_STEP reference metres
                assert (last / scale_b - slack <= clear[b, a]
                        <= last / scale_b + junctions.SAMPLE_STEP + slack), (a, b)
    assert checked > 0.9 * len(lanes) ** 2 - len(lanes) and conflicts > len(lanes)


def test_road_view_reads_like_a_full_copy_of_its_map():
    """The env's view of map j (its bank's conflict table kept in place) gives every field and
    every junction_clear lookup of the copy road_of makes, eagerly and under vmap + jit."""
    maps = FULL.default_params.maps
    num_maps, num_junction_lanes = maps.junction_clear.shape[:2]
    assert num_junction_lanes > 1
    rng = np.random.default_rng(3)
    lane_b = jnp.asarray(rng.integers(0, num_junction_lanes, (num_maps, 40)), jnp.int32)
    lane_a = jnp.asarray(rng.integers(0, num_junction_lanes, (num_maps, 40)), jnp.int32)

    def lookups(j, b, a):
        return road_mod.junction_clear_at(road_view(maps, j), b, a)

    batched = jax.jit(jax.vmap(lookups))(jnp.arange(num_maps), lane_b, lane_a)
    for j in (0, num_maps // 2, num_maps - 1):
        view, copy = road_view(maps, jnp.int32(j)), road_of(maps, j)
        for name, value in vars(copy).items():
            if name != "junction_clear" and value is not None:
                np.testing.assert_array_equal(np.asarray(getattr(view, name)), np.asarray(value),
                                              err_msg=name)
        want = np.asarray(copy.junction_clear)[np.asarray(lane_b[j]), np.asarray(lane_a[j])]
        np.testing.assert_array_equal(np.asarray(lookups(jnp.int32(j), lane_b[j], lane_a[j])), want)
        np.testing.assert_array_equal(np.asarray(batched[j]), want)
        # The copy's own (J, J) table answers the same through junction_clear_at.
        np.testing.assert_array_equal(
            np.asarray(road_mod.junction_clear_at(copy, lane_b[j], lane_a[j])), want)
    assert bool(jnp.any(maps.junction_clear > 0.5 * NO_CONFLICT))  # the lookups see conflicts


# ------------------------------------------------------------------ traffic rollouts
@functools.lru_cache(maxsize=None)
def _traffic_only_rollout(name: str, density: float = 0.12):
    """Every car driving from the first step with the ego far off the map."""
    env = TRAFFIC_ENVS[name]
    p = env.make_params(traffic_density=density, accident_prob=0.8)

    def step(state, t):
        cars = step_traffic_alone(state, p, t, env.config.junctions)
        c = cars
        overlap = boxes_overlap(c.xy[:, None], c.heading[:, None], c.spec.length[:, None],
                                c.spec.width[:, None], c.xy[None], c.heading[None],
                                c.spec.length[None], c.spec.width[None])
        overlap = overlap & c.valid[:, None] & c.valid[None] & ~jnp.eye(c.xy.shape[0], dtype=bool)
        return state.replace(traffic=cars), (jnp.sum(overlap) // 2, c.valid, c.seg, c.speed)

    @jax.jit
    def run(keys):
        states, _ = jax.vmap(env.reset, in_axes=(0, None))(keys, p)
        states = env.with_road(states, p)
        states = states.replace(traffic=states.traffic.replace(active=states.traffic.valid))
        return states, jax.vmap(lambda s: jax.lax.scan(step, s, jnp.arange(TRAFFIC_STEPS)))(states)[1]

    states, out = run(jax.random.split(jax.random.key(11), TRAFFIC_BATCH))
    return env.with_road(states, p), tuple(np.asarray(x) for x in out)


# "full" holds every block kind; the single-scenario banks run with the slow tests (CI time).
@pytest.mark.parametrize("name", ["full"] + [pytest.param(n, marks=pytest.mark.slow)
                                             for n in ("intersection", "roundabout", "in_ramp")])
def test_traffic_does_not_overlap_and_leaves_the_map(name):
    states, (overlaps, valid, seg, speed) = _traffic_only_rollout(name)
    assert valid[:, 0].sum() >= 3 * TRAFFIC_BATCH  # there was traffic
    assert overlaps.sum() == 0, np.argwhere(overlaps > 0)[:5]
    # The cars drive on and most of them leave through a map end within 80 s.
    assert valid[:, -1].sum() < 0.5 * valid[:, 0].sum()
    moving = speed[valid] > 1.0
    assert moving.mean() > 0.5


def test_intersection_traffic_takes_every_exit():
    states, (_, valid, seg, _) = _traffic_only_rollout("intersection")
    road = states.road
    block = 2  # the intersection
    sockets = np.asarray(road.block_sockets[:, block])  # (B, 3): right, straight, left exits
    used = set()
    for b in range(TRAFFIC_BATCH):
        on = seg[b][valid[b]]
        for k, sock in enumerate(sockets[b]):
            if sock >= 0 and (on == sock).any():
                used.add(k)
    assert used == {0, 1, 2}


def test_ramp_car_merges_before_its_lane_ends():
    """A car put on the in-ramp's ramp joins the acceleration lane and changes into the main
    road's rightmost lane before the acceleration lane stops (MetaDrive's forced lane change);
    it never passes the end of that lane, and it drives on to the map's end."""
    env = SCENARIO_ENVS["in_ramp"]
    p = env.make_params(traffic_density=0.0, accident_prob=0.0)
    state, _ = env.reset(jax.random.key(3), p)
    state = env.with_road(state, p)
    road = state.road
    kinds, preds = np.asarray(road.seg_kind), np.asarray(road.predecessors[:, 0])
    ramp_start = int(np.flatnonzero((kinds == SEG_RAMP) & (preds < 0))[0])
    t = state.traffic
    t = t.replace(seg=t.seg.at[0].set(ramp_start), s=t.s.at[0].set(2.0),
                  d=t.d.at[0].set(0.5 * road.lane_width[ramp_start]), target_lane=t.target_lane.at[0].set(0),
                  valid=t.valid.at[0].set(True), active=t.active.at[0].set(True),
                  speed=t.speed.at[0].set(8.0))
    state = state.replace(traffic=t)

    @jax.jit
    def run(state):
        def step(s, i):
            cars = step_traffic_alone(s, p, i, env.config.junctions)
            return s.replace(traffic=cars), (cars.seg[0], cars.s[0], cars.d[0], cars.valid[0])
        return jax.lax.scan(step, state, jnp.arange(600))[1]

    seg, s, d, valid = map(np.asarray, run(state))
    n_main = int(road.num_lanes[road.route[0]])
    accel_seg = int(np.flatnonzero(np.asarray(road.num_lanes) == n_main + 1)[0])
    on_accel = seg == accel_seg
    assert on_accel.any()  # it reached the acceleration road
    assert (s[on_accel] <= float(road.length[accel_seg]) + 1e-3).all()
    after = np.flatnonzero(on_accel)[-1] + 1
    assert valid[after] and seg[after] == int(road.successors[accel_seg, 0])
    assert d[after] <= n_main * float(road.lane_width[accel_seg])  # on a main-road lane
    assert not valid[-1]  # and it left the map at the end


# ------------------------------------------------------------------ reset on every block
@functools.lru_cache(maxsize=None)
def _full_resets():
    p = FULL.make_params(traffic_density=0.3, accident_prob=1.0)
    states, _ = jax.jit(jax.vmap(FULL.reset, in_axes=(0, None)))(
        jax.random.split(jax.random.key(5), 48), p)
    states = FULL.with_road(states, p)
    return jax.tree_util.tree_map(np.asarray, states.replace(key=None))


def test_cars_spawn_on_spawn_roads_without_overlap():
    st = _full_resets()
    t, o, road = st.traffic, st.objects, st.road
    spawned = 0
    for b in range(t.valid.shape[0]):
        idx = np.flatnonzero(t.valid[b])
        spawned += len(idx)
        assert road.spawnable[b][t.seg[b, idx]].all()
        cars = [shapely_box(*t.xy[b, k], t.heading[b, k], t.spec.length[b, k], t.spec.width[b, k])
                for k in idx]
        statics = [shapely_box(*o.box_xy[b, k], o.box_heading[b, k], o.box_length[b, k],
                               o.box_width[b, k]) for k in np.flatnonzero(o.box_valid[b])]
        statics += [shapely_circle(*o.circle_xy[b, k], o.circle_radius[b, k])
                    for k in np.flatnonzero(o.circle_valid[b])]
        for u in range(len(cars)):
            for v in range(u + 1, len(cars)):
                assert cars[u].intersection(cars[v]).area < 1e-6, (b, idx[u], idx[v])
            for obj in statics:
                assert not cars[u].intersects(obj), (b, idx[u])
    assert spawned > 10 * t.valid.shape[0]


def test_accidents_only_on_metadrive_accident_roads():
    st = _full_resets()
    o, road = st.objects, st.road
    ramp_scenes = 0
    rightmost_boxes_checked = []
    for b in range(o.box_valid.shape[0]):
        allowed = set(road.block_accident_segs[b].reshape(-1).tolist()) - {-1}
        allowed |= {int(road.predecessors[b, a, 0]) for a in allowed}  # a triangle may sit behind
        segs = list(o.box_seg[b][o.box_valid[b]]) + list(o.circle_seg[b][o.circle_valid[b]])
        assert set(int(x) for x in segs) <= allowed, b
        kinds = road.block_kind[b][road.block[b][np.asarray(segs, int)]] if segs else []
        assert set(np.asarray(kinds).tolist()) <= set(generator.ACCIDENT_BLOCKS)
        ramp_scenes += int(np.isin(kinds, [generator.BLOCK_IN_RAMP, generator.BLOCK_OUT_RAMP]).any())
        # MetaDrive never puts a scene on the rightmost lane of a ramp's road_2 (its on_left
        # is forced there): neither a taper nor a broken-down car or barrier.
        ramp_road_2 = {int(road.block_accident_segs[b, blk, 1])
                       for blk in range(road.block_kind.shape[1])
                       if road.block_kind[b, blk] in (generator.BLOCK_IN_RAMP, generator.BLOCK_OUT_RAMP)}
        lane_of = lambda seg, d: int(d // road.lane_width[b, seg])  # noqa: E731
        for seg, d in zip(o.box_seg[b][o.box_valid[b]], o.box_d[b][o.box_valid[b]]):
            if int(seg) in ramp_road_2:
                rightmost_boxes_checked.append(lane_of(seg, d) < road.num_lanes[b, seg] - 1)
        for seg, d in zip(o.circle_seg[b][o.circle_valid[b]], o.circle_d[b][o.circle_valid[b]]):
            if int(seg) in ramp_road_2:
                assert d < road.lane_width[b, seg] * (road.num_lanes[b, seg] - 1), (b, seg, d)
    assert ramp_scenes > 0  # ramps do get scenes
    assert rightmost_boxes_checked and all(rightmost_boxes_checked)


def test_a_car_never_waits_for_the_ego_queued_behind_it():
    """A car near the end of a roundabout lane, the standing ego 2 m behind its rear in the same
    lane: the car drives on into its next junction lane exactly as with no ego at all. (The
    reservation used to hold a car for an ego behind it wherever the ego's lane counted as in
    the way of the car's request; the ego then pressed against its rear for hundreds of steps.)"""
    env = SCENARIO_ENVS["roundabout"]
    p = env.make_params(traffic_density=0.12, accident_prob=0.8)  # as _traffic_only_rollout's
    state = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), _traffic_only_rollout("roundabout")[0])
    nobody = jnp.zeros_like(state.traffic.valid)  # one car alone, no accident objects
    state = state.replace(
        traffic=state.traffic.replace(valid=nobody, active=nobody, pushed_by_ego=nobody),
        objects=state.objects.replace(box_valid=jnp.zeros_like(state.objects.box_valid),
                                      circle_valid=jnp.zeros_like(state.objects.circle_valid)))
    road = state.road
    first, length = np.asarray(road.junction_first), np.asarray(road.length)
    cases = [(seg, lane) for seg in np.flatnonzero((first >= 0) & (length > 14.0))
             for lane in range(int(road.num_lanes[seg]))]
    assert len(cases) >= 6
    segs, lanes = (jnp.asarray(np.array(c, np.int32)) for c in zip(*cases))

    def travelled(seg, lane, with_ego):
        w = road.lane_width[seg]
        car_s, d = road.length[seg] - 5.0, (lane + 0.5) * w
        t = state.traffic
        t = t.replace(seg=t.seg.at[0].set(seg), s=t.s.at[0].set(car_s), d=t.d.at[0].set(d),
                      target_lane=t.target_lane.at[0].set(lane), valid=t.valid.at[0].set(True),
                      active=t.active.at[0].set(True), speed=t.speed.at[0].set(0.0))
        ego_s = car_s - 0.5 * t.spec.length[0] - 2.0 - 2.25
        ego_xy, _ = frenet_to_world(road, seg, ego_s, d)
        ego_xy = jnp.where(with_ego, ego_xy, FAR_AWAY)
        ego = tr.EgoOnRoad(route_pos=jnp.int32(10_000), seg=jnp.where(with_ego, seg, -1),
                           s=ego_s, d=d, frenet=world_to_frenet(road, ego_xy),
                           speed=jnp.float32(0), length=jnp.float32(4.5), width=jnp.float32(2.0))

        def step(cars, i):
            cars = tr.step_traffic(cars, state.objects, road, ego, p.traffic_speed_kmh,
                                   p.dynamics, i, junctions=True)
            return cars, cars.speed[0] * p.dynamics.dt
        return jnp.sum(jax.lax.scan(step, t, jnp.arange(12))[1])

    run = jax.jit(jax.vmap(travelled, in_axes=(0, 0, None)))
    alone, queued = np.asarray(run(segs, lanes, False)), np.asarray(run(segs, lanes, True))
    assert (alone > 0.5).all()
    np.testing.assert_allclose(queued, alone, rtol=1e-5, atol=1e-4)


# ------------------------------------------------------------------ the scripted controller
def _controller_arrivals(env, seeds: range) -> np.ndarray:
    """Whether the middle-lane route follower reaches the destination on each map (no traffic,
    no accidents, 1000 steps)."""
    p = env.make_params(seeds=seeds, traffic_density=0.0, accident_prob=0.0)

    def single(i):
        one = p.replace(maps=jax.tree_util.tree_map(lambda x: x[i][None], p.maps))
        state, _ = env.reset(jax.random.key(0), one)

        def body(carry, _):
            state, done, arrived = carry
            nxt, ts = env.step(state, controllers.route_following_action(state, one, lane=1), one)
            nxt = jax.tree_util.tree_map(lambda n, o: jnp.where(done, o, n), nxt, state)
            return (nxt, done | ts.terminated | ts.truncated, arrived | (ts.info.arrive_dest & ~done)), None

        (_, _, arrived), _ = jax.lax.scan(body, (state, False, False), None, 1000)
        return arrived

    return np.asarray(jax.jit(jax.vmap(single))(jnp.arange(len(seeds))))


@pytest.mark.slow  # 56 s; the scenario tests below drive the controller on each block family
def test_scripted_controller_reaches_the_destination_on_random_full_maps():
    arrived = _controller_arrivals(FULL, range(0, 200))
    assert arrived.mean() >= 0.95, np.flatnonzero(~arrived)


# The two junction scenarios in the default suite, the ramp and the sharp curve with the slow tests.
@pytest.mark.parametrize("name", [n if n in ("roundabout", "intersection")
                                  else pytest.param(n, marks=pytest.mark.slow)
                                  for n in sorted(generator.SCENARIOS)])
def test_scripted_controller_reaches_the_destination_on_every_scenario(name):
    env = SCENARIO_ENVS[name]
    c = env.config
    arrived = _controller_arrivals(env, range(c.test_start_seed, c.test_start_seed + c.num_test_maps))
    assert arrived.all(), np.flatnonzero(~arrived)

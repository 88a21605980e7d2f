"""Reset-time sampling of accident scenes and traffic, after MetaDrive's managers.

Accidents (``TrafficObjectManager``): each Straight, Curve, InRamp or OutRamp block after the first
holds a scene with probability ``accident_prob``, on the roads MetaDrive allows
(``RoadMap.block_accident_segs``: ``road_1``, ``road_2``). With probability 0.33 it is a cone
taper on the leftmost or rightmost lane of road_2 of a Curve, road_1 of a Straight or a random one
of a ramp's two (always the leftmost lane on a ramp's road_2), centred 15 m before the road's end:
12 cones, 2 m apart from -12 m to +10 m, set 0, 1, 2, 3, 3, 3, 3, 3, 3, 2, 1, 0 m in from the
lane's outer edge (MetaDrive draws the taper when ``rand() > PROHIBIT_SCENE_PROB = 0.67``, so
0.67 is the probability of the other two). Otherwise either a broken-down car (random type, static) with a warning
triangle 10 m behind it, or a barrier, each equally likely, at a lane centre: the rightmost lane
with probability 1/2, else one of the others; on a random one of the block's accident roads, in
that road's second half. The barrier is 0.3 m along the lane and 2.0 m across it, MetaDrive's
``TrafficBarrier`` body (recorded: ``tests/data/metadrive/lidar_probes.npz``, and the barrier
rays of ``metadrive_lidar_scenes.npz`` to a median 1.5e-5 m).

Traffic (``TrafficManager``, Trigger mode): every spawn road of a block after the first
(``RoadMap.spawnable``) has slots every 10 m on its lanes, except a lane holding its block's
accident and slots near a static object; the block gets
``floor(floor(sum of its spawn roads' lane lengths / 10) * density)`` cars in random free slots. A
block's cars stay parked until the ego reaches the road leading into the block.

All positions are placed along the reference line (``s`` of the road's left edge); shapes are
static: ``NB = num_blocks`` scene slots, ``NC = 12 * num_blocks`` circles, ``K`` traffic slots,
``max_spawn_rows * num_lanes * slots_per_segment`` spawn slots.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs.safedrive import dynamics, generator
from envs.safedrive.road import RoadMap, frenet_to_world
from envs.safedrive.config import EnvConfig
from envs.safedrive.types import CONES_PER_SCENE, EnvParams, StaticObjects, TrafficState

#: MetaDrive's ``TrafficObjectManager``: ``if rand() > PROHIBIT_SCENE_PROB (0.67)`` the taper.
CONE_SCENE_PROB = 1.0 - 0.67
CONE_CENTRE_FROM_END = 15.0
# numpy, not jnp: a jnp array made at import would start JAX's backend before --devices is read.
CONE_LONGITUDES = np.arange(-12.0, 11.0, 2.0, dtype=np.float32)
CONE_LATERALS = np.array([0.0, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 2.0, 1.0, 0.0], np.float32)
CONE_RADIUS = 0.2
TRIANGLE_RADIUS = 0.5
TRIANGLE_BEHIND = 10.0
BARRIER_LENGTH = 0.3
BARRIER_WIDTH = 2.0
SPAWN_GAP = generator.SPAWN_GAP
CAR_REACH = 0.5 * math.hypot(5.74, 2.3)  # half-diagonal of the largest traffic car (XL)


#: Traffic spawn roads (``RoadMap.spawnable`` rows) of one block at most: an in-ramp's 8.
SPAWN_ROWS_PER_BLOCK = 8


def max_spawn_rows(num_segments: int, num_blocks: int) -> int:
    """Spawn roads a reset samples traffic on, for maps of ``num_segments`` rows (checked when
    a map bank becomes ``EnvParams``)."""
    return min(num_segments, num_blocks * SPAWN_ROWS_PER_BLOCK)


def slots_per_segment(config: EnvConfig) -> int:
    """Spawn slots per lane of one segment row: enough for the longest row any block builds
    (a Curve's widest, longest arc measured on its outer edge)."""
    outer_radius = generator.CURVE_RADIUS[1] + config.num_lanes * config.lane_width
    longest = max(math.radians(generator.CURVE_ANGLE_DEG[1]) * outer_radius,
                  generator.STRAIGHT_LENGTH[1], generator.FIRST_EXIT_LENGTH)
    return int(math.ceil(longest / SPAWN_GAP))


def _lane_centre(road: RoadMap, seg: jax.Array, lane: jax.Array) -> jax.Array:
    return (lane.astype(jnp.float32) + 0.5) * road.lane_width[seg]


def _road_pick(key, ok: jax.Array) -> jax.Array:
    """A uniformly random True column of each row of ``ok`` (NB, 2) (column 0 if none)."""
    u = jax.random.uniform(key, ok.shape)
    return jnp.argmax(jnp.where(ok, u, -1.0), axis=1)


def _behind(road: RoadMap, seg, s, d, distance):
    """The point ``distance`` metres behind ``(seg, s, d)`` along its lane: on the segment, or on
    the lane's predecessor when it starts less than ``distance`` before (Frenet ``seg, s, d``)."""
    back = s - distance
    pred = road.predecessors[seg, 0]
    use_pred = (back < 0.0) & (pred >= 0)
    safe_pred = jnp.maximum(pred, 0)
    pred_d = d + road.pred_lane_offset[seg, 0] * road.lane_width[seg]
    return (jnp.where(use_pred, safe_pred, seg).astype(jnp.int32),
            jnp.where(use_pred, road.length[safe_pred] + back, back),
            jnp.where(use_pred, pred_d, d))


def sample_accidents(key: jax.Array, road: RoadMap, config: EnvConfig, params: EnvParams):
    """Accident scenes of one map.

    Returns ``(objects, accident_lane)``: a ``StaticObjects`` and (NB,) int32, the lane of each
    block's scene (-1 for none), indexed by block - 1.
    """
    nb = config.num_blocks
    blocks = jnp.arange(1, nb + 1)
    k_has, k_type, k_side, k_lane, k_s, k_car, k_road = jax.random.split(key, 7)
    kind = road.block_kind[blocks]
    roads = road.block_accident_segs[blocks]  # (NB, 2): MetaDrive's road_1, road_2
    road_ok = roads >= 0
    eligible = jnp.isin(kind, jnp.array(generator.ACCIDENT_BLOCKS)) & road_ok[:, 0]
    has_scene = eligible & (jax.random.uniform(k_has, (nb,)) < params.accident_prob)
    u_type = jax.random.uniform(k_type, (nb,))
    is_cone = has_scene & (u_type < CONE_SCENE_PROB)
    is_broken_car = has_scene & ~is_cone & (u_type < CONE_SCENE_PROB + 0.5 * (1 - CONE_SCENE_PROB))
    is_barrier = has_scene & ~is_cone & ~is_broken_car
    is_ramp = (kind == generator.BLOCK_IN_RAMP) | (kind == generator.BLOCK_OUT_RAMP)
    k_cone_road, k_box_road = jax.random.split(k_road)

    # Cone taper: on road_2 of a Curve (the straight after the bend), road_1 of a Straight, a
    # random one of a ramp's two; on the leftmost or rightmost lane (always the leftmost on a
    # ramp's road_2), centred 15 m before the road's end (12 m after its start if shorter).
    cone_col = jnp.where(kind == generator.BLOCK_CURVE, 1,
                         jnp.where(is_ramp, _road_pick(k_cone_road, road_ok), 0))
    cone_col = jnp.where(road_ok[jnp.arange(nb), cone_col], cone_col, 0)
    cone_road = jnp.maximum(roads[jnp.arange(nb), cone_col], 0)
    n_lanes = road.num_lanes[cone_road]
    right_side = (jax.random.uniform(k_side, (nb,)) < 0.5) & ~(is_ramp & (cone_col == 1))
    cone_lane = jnp.where(right_side, n_lanes - 1, 0)
    centre = jnp.maximum(road.length[cone_road] - CONE_CENTRE_FROM_END, -CONE_LONGITUDES[0])
    cone_s = centre[:, None] + CONE_LONGITUDES[None, :]
    cone_seg = jnp.broadcast_to(cone_road[:, None], cone_s.shape)
    width = (road.lane_width[cone_road] * n_lanes)[:, None]
    cone_d = jnp.where(right_side[:, None], width - CONE_LATERALS[None, :], CONE_LATERALS[None, :])
    cone_xy, _ = frenet_to_world(road, cone_seg, cone_s, cone_d)

    # Broken-down car or barrier, with the car's warning triangle 10 m behind it: MetaDrive picks
    # a random road of the block, the rightmost lane half of the time (never on a ramp's road_2),
    # else one of the others, then a point in that road's second half.
    box_col = _road_pick(k_box_road, road_ok)
    box_seg = jnp.maximum(roads[jnp.arange(nb), box_col], 0)
    box_lanes = road.num_lanes[box_seg]
    k_lane_side, k_lane_idx = jax.random.split(k_lane)
    other_lane = jax.random.randint(k_lane_idx, (nb,), 0, jnp.maximum(box_lanes - 1, 1))
    # As for the taper, MetaDrive never takes the rightmost lane of a ramp's road_2.
    rightmost = (jax.random.uniform(k_lane_side, (nb,)) < 0.5) & ~(is_ramp & (box_col == 1))
    scene_lane = jnp.where(rightmost, box_lanes - 1, other_lane)
    box_s = jax.random.uniform(k_s, (nb,), minval=0.5, maxval=1.0) * road.length[box_seg]
    box_d = _lane_centre(road, box_seg, scene_lane)
    box_xy, box_heading = frenet_to_world(road, box_seg, box_s, box_d)
    car = dynamics.sample_traffic_spec(k_car, (nb,))
    box_length = jnp.where(is_broken_car, car.length, BARRIER_LENGTH)
    box_width = jnp.where(is_broken_car, car.width, BARRIER_WIDTH)
    tri_seg, tri_s, tri_d = _behind(road, box_seg, box_s, box_d, TRIANGLE_BEHIND)
    tri_xy, _ = frenet_to_world(road, tri_seg, tri_s, tri_d)

    # Circles: a block's 12 slots hold its cones, or its triangle in the first slot.
    first_slot = jnp.arange(CONES_PER_SCENE)[None, :] == 0
    circle_xy = jnp.where(is_cone[:, None, None], cone_xy, tri_xy[:, None, :])
    circle_valid = jnp.where(is_cone[:, None], True, is_broken_car[:, None] & first_slot)
    circle_radius = jnp.where(is_cone[:, None], CONE_RADIUS, TRIANGLE_RADIUS)
    circle_seg = jnp.where(is_cone[:, None], cone_seg, tri_seg[:, None])
    circle_s = jnp.where(is_cone[:, None], cone_s, tri_s[:, None])
    circle_d = jnp.where(is_cone[:, None], cone_d, tri_d[:, None])
    nc = nb * CONES_PER_SCENE
    objects = StaticObjects(
        box_xy=box_xy,
        box_heading=box_heading,
        box_length=box_length,
        box_width=box_width,
        box_valid=is_broken_car | is_barrier,
        box_is_vehicle=is_broken_car,
        box_seg=box_seg.astype(jnp.int32),
        box_s=box_s,
        box_d=box_d,
        box_speed=jnp.zeros((nb,), jnp.float32),
        circle_xy=circle_xy.reshape(nc, 2),
        circle_radius=jnp.broadcast_to(circle_radius, (nb, CONES_PER_SCENE)).reshape(nc),
        circle_valid=circle_valid.reshape(nc),
        circle_seg=circle_seg.reshape(nc).astype(jnp.int32),
        circle_s=circle_s.reshape(nc),
        circle_d=circle_d.reshape(nc),
    )
    accident_lane = jnp.where(is_cone, cone_lane, jnp.where(has_scene, scene_lane, -1))
    return objects, accident_lane.astype(jnp.int32)


def _near_static_object(objects: StaticObjects, xy: jax.Array) -> jax.Array:
    """Whether a car centred at each point ``xy`` (..., 2) could touch a static object
    (bounding-circle test).

    A scan over the objects, one pass over the points each: written as one broadcast over
    (points, objects), XLA fused the slot geometry's trigonometry into every object's test and
    made resets 4x slower.
    """
    flat = xy.reshape(-1, 2)
    box_reach = 0.5 * jnp.hypot(objects.box_length, objects.box_width)
    obj_xy = jnp.concatenate([objects.box_xy, objects.circle_xy])
    obj_reach = jnp.concatenate([box_reach, objects.circle_radius]) + CAR_REACH
    obj_valid = jnp.concatenate([objects.box_valid, objects.circle_valid])
    reach2 = jnp.where(obj_valid, obj_reach**2, -1.0)

    def test(near, obj):
        centre, r2 = obj
        dist2 = (flat[:, 0] - centre[0]) ** 2 + (flat[:, 1] - centre[1]) ** 2
        return near | (dist2 < r2), None

    near, _ = jax.lax.scan(test, jnp.zeros(flat.shape[0], bool), (obj_xy, reach2))
    return near.reshape(xy.shape[:-1])


def sample_traffic(key: jax.Array, road: RoadMap, config: EnvConfig, params: EnvParams,
                   accident_lane: jax.Array, objects: StaticObjects) -> TrafficState:
    """Parked traffic for one map in 10 m slots on the spawn roads (``road.spawnable``), none on
    an accident lane of its block, none overlapping a car or a static object."""
    nb, nl, K = config.num_blocks, config.num_lanes, config.max_traffic
    S, M = road.num_segments, slots_per_segment(config)
    R = max_spawn_rows(S, nb)
    k_pick, k_choose, k_spec, k_seed = jax.random.split(key, 4)
    spawn_road = road.spawnable & road.valid & (road.block >= 1)
    # The (at most R, checked when the map bank is built) spawn roads, in row order.
    ids = jnp.arange(S)
    _, rows = jax.lax.top_k(jnp.where(spawn_road, -ids, -S - ids), R)
    # Slot grid (spawn road, lane, k): centres 5, 15, 25, ... m along each spawn road
    # (reference line), 5 m clear of its end.
    slot_seg = jnp.broadcast_to(rows[:, None, None], (R, nl, M))
    slot_lane = jnp.broadcast_to(jnp.arange(nl)[None, :, None], (R, nl, M))
    slot_s = jnp.broadcast_to(SPAWN_GAP * (jnp.arange(M, dtype=jnp.float32) + 0.5)[None, None, :],
                              (R, nl, M))
    seg_block = jnp.where(road.valid & (road.block >= 1), road.block, 0)
    # Per-row lookups gathered once per row (R,) and broadcast: gathering them per slot, and the
    # reference line's trigonometry per lane, cost more than the rest of a reset.
    row = rows[:, None, None]
    row_block = seg_block[row]
    slot_block = jnp.broadcast_to(row_block, (R, nl, M))
    block_lane = accident_lane[jnp.maximum(row_block - 1, 0)]
    slot_ok = (spawn_road[row] & (row_block >= 1) & (slot_lane < road.num_lanes[row])
               & (slot_lane != block_lane)
               & (slot_s <= road.length[row] - 0.5 * SPAWN_GAP))
    slot_d = (slot_lane.astype(jnp.float32) + 0.5) * road.lane_width[row]
    slot_xy, slot_heading = frenet_to_world(road, row, slot_s[:1, :1, :], slot_d)
    slot_heading = jnp.broadcast_to(slot_heading, (R, nl, M))
    slot_ok = slot_ok & ~_near_static_object(objects, slot_xy)
    wanted = generator.block_car_counts(road, nb, params.traffic_density)
    blocks = jnp.arange(1, nb + 1)
    # Random free slots within each block: the ``wanted`` highest of random scores among the
    # block's free slots (a top-k per block, no full sort).
    group = jnp.where(slot_block >= 1, slot_block, 0).reshape(-1)
    u = jax.random.uniform(k_pick, group.shape)
    scores = jnp.where((group[None, :] == blocks[:, None]) & slot_ok.reshape(-1)[None, :],
                       u[None, :], -1.0)  # (NB, slots)
    block_score, block_pick = jax.lax.top_k(scores, K)  # (NB, K), best first
    chosen = (block_score >= 0.0) & (jnp.arange(K)[None, :] < wanted[:, None])
    # More chosen slots than K: keep a random K of them.
    score = jnp.where(chosen.reshape(-1), jax.random.uniform(k_choose, (nb * K,)), -1.0)
    top_score, top_pick = jax.lax.top_k(score, K)
    valid = top_score >= 0.0
    top_idx = block_pick.reshape(-1)[top_pick]
    seg = slot_seg.reshape(-1)[top_idx].astype(jnp.int32)
    car_lane = slot_lane.reshape(-1)[top_idx]
    spec = dynamics.sample_traffic_spec(k_spec, (K,))
    return TrafficState(
        seg=seg,
        s=slot_s.reshape(-1)[top_idx],
        d=slot_d.reshape(-1)[top_idx],
        target_lane=car_lane.astype(jnp.int32),
        speed=jnp.zeros(K),
        heading=slot_heading.reshape(-1)[top_idx],
        xy=slot_xy.reshape(-1, 2)[top_idx],
        spec=spec,
        block=slot_block.reshape(-1)[top_idx].astype(jnp.int32),
        active=jnp.zeros(K, bool),
        valid=valid,
        lane_change_phase=jnp.zeros(K, jnp.int32),
        route_seed=jax.random.bits(k_seed, (K,), jnp.uint32),
        segs_done=jnp.zeros(K, jnp.int32),
        pushed_by_ego=jnp.zeros(K, bool),
    )

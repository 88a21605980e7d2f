"""Reset-time sampling of accident scenes and traffic, after MetaDrive's managers.

Accidents (``TrafficObjectManager``): each Straight or Curve block after the first holds a scene
with probability ``accident_prob``. With probability 0.67 it is a cone taper on the leftmost or
rightmost lane, centred 15 m before the block's end: 12 cones, 2 m apart from -12 m to +10 m,
set 0, 1, 2, 3, 3, 3, 3, 3, 3, 2, 1, 0 m in from the lane's outer edge. Otherwise either a
broken-down car (random type, static) with a warning triangle 10 m behind it, or a barrier, each
equally likely, at a lane centre: the rightmost lane with probability 1/2, else one of the
others; on a random road of the block, in that road's second half. The barrier is 0.6 m along the
lane and 2.0 m across it, the footprint MetaDrive's recorded lidar scenes show (the calibration
data in ``shared/``; MetaDrive's class constants say 2.0 x 0.3).

Traffic (``TrafficManager``, Trigger mode): each block after the first has spawn slots every 10 m
on its lanes, except a lane holding an accident and slots near a static object; the block gets
``floor(floor(sum of its lane lengths / 10) * density)`` cars in random free slots. A block's cars stay parked until
the ego reaches the road leading into the block.

All positions are placed along the reference line (``s`` of the road's left edge); shapes are
static: ``NB = num_blocks`` scene slots, ``NC = 12 * num_blocks`` circles, ``K`` traffic slots.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from envs.safedrive import dynamics, generator
from envs.safedrive.road import RoadMap, frenet_to_world
from envs.safedrive.types import CONES_PER_SCENE, EnvConfig, EnvParams, StaticObjects, TrafficState

CONE_SCENE_PROB = 0.67
CONE_CENTRE_FROM_END = 15.0
CONE_LONGITUDES = jnp.arange(-12.0, 11.0, 2.0)
CONE_LATERALS = jnp.array([0.0, 1.0, 2.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 2.0, 1.0, 0.0])
CONE_RADIUS = 0.2
TRIANGLE_RADIUS = 0.5
TRIANGLE_BEHIND = 10.0
BARRIER_LENGTH = 0.6
BARRIER_WIDTH = 2.0
SPAWN_GAP = 10.0
CAR_REACH = 0.5 * math.hypot(5.74, 2.3)  # half-diagonal of the largest traffic car (XL)
# The longest block: a Curve with the widest arc plus the longest straight.
_MAX_BLOCK_LENGTH = (
    math.radians(generator.CURVE_ANGLE_DEG[1]) * (generator.CURVE_RADIUS[1] + 6 * 6.0 / 2)
    + generator.STRAIGHT_LENGTH[1]
)
SLOTS_PER_LANE = int(math.ceil(_MAX_BLOCK_LENGTH / SPAWN_GAP))


def block_to_segment(road: RoadMap, block: jax.Array, s_block: jax.Array):
    """Segment and segment-local ``s`` of a point ``s_block`` metres into ``block``.

    Args: ``block`` int (...), ``s_block`` (...). Returns (seg int32 (...), s (...)).
    """
    seg_ids = jnp.arange(road.num_segments)
    in_block = (road.block[None, :] == block.reshape(-1, 1)) & road.valid[None, :]
    starts_before = road.block_s0[None, :] <= s_block.reshape(-1, 1)
    first = road.block_first_seg[block].reshape(-1)
    seg = jnp.max(jnp.where(in_block & starts_before, seg_ids[None, :], first[:, None]), axis=1)
    seg = seg.reshape(block.shape).astype(jnp.int32)
    return seg, s_block - road.block_s0[seg]


def _lane_centre(road: RoadMap, seg: jax.Array, lane: jax.Array) -> jax.Array:
    return (lane.astype(jnp.float32) + 0.5) * road.lane_width[seg]


def sample_accidents(key: jax.Array, road: RoadMap, config: EnvConfig, params: EnvParams):
    """Accident scenes of one map.

    Returns ``(objects, accident_lane)``: a ``StaticObjects`` and (NB,) int32, the lane of each
    block's scene (-1 for none), indexed by block - 1.
    """
    nb = config.num_blocks
    blocks = jnp.arange(1, nb + 1)
    k_has, k_type, k_side, k_lane, k_s, k_car = jax.random.split(key, 6)
    kind = road.block_kind[blocks]
    eligible = (kind == generator.BLOCK_STRAIGHT) | (kind == generator.BLOCK_CURVE)
    has_scene = eligible & (jax.random.uniform(k_has, (nb,)) < params.accident_prob)
    u_type = jax.random.uniform(k_type, (nb,))
    is_cone = has_scene & (u_type < CONE_SCENE_PROB)
    is_broken_car = has_scene & ~is_cone & (u_type < CONE_SCENE_PROB + 0.5 * (1 - CONE_SCENE_PROB))
    is_barrier = has_scene & ~is_cone & ~is_broken_car
    block_len = road.block_length[blocks]
    n_lanes = road.num_lanes[road.block_first_seg[blocks]]

    # Cone taper on the leftmost or rightmost lane.
    right_side = jax.random.uniform(k_side, (nb,)) < 0.5
    cone_lane = jnp.where(right_side, n_lanes - 1, 0)
    cone_s_block = (block_len - CONE_CENTRE_FROM_END)[:, None] + CONE_LONGITUDES[None, :]
    cone_blocks = jnp.broadcast_to(blocks[:, None], cone_s_block.shape)
    cone_seg, cone_s = block_to_segment(road, cone_blocks, cone_s_block)
    width = road.lane_width[cone_seg] * road.num_lanes[cone_seg]
    cone_d = jnp.where(right_side[:, None], width - CONE_LATERALS[None, :], CONE_LATERALS[None, :])
    cone_xy, _ = frenet_to_world(road, cone_seg, cone_s, cone_d)

    # Broken-down car or barrier, with the car's warning triangle 10 m behind it: MetaDrive picks
    # the rightmost lane half of the time, else one of the others, and a random road of the
    # block, then a point in that road's second half.
    k_lane_side, k_lane_idx, k_seg = jax.random.split(k_lane, 3)
    other_lane = jax.random.randint(k_lane_idx, (nb,), 0, jnp.maximum(n_lanes - 1, 1))
    scene_lane = jnp.where(jax.random.uniform(k_lane_side, (nb,)) < 0.5, n_lanes - 1, other_lane)
    first, last = road.block_first_seg[blocks], road.block_last_seg[blocks]
    box_seg = first + jax.random.randint(k_seg, (nb,), 0, last - first + 1)
    box_s = jax.random.uniform(k_s, (nb,), minval=0.5, maxval=1.0) * road.length[box_seg]
    scene_s_block = road.block_s0[box_seg] + box_s
    box_d = _lane_centre(road, box_seg, scene_lane)
    box_xy, box_heading = frenet_to_world(road, box_seg, box_s, box_d)
    car = dynamics.sample_traffic_spec(k_car, (nb,))
    box_length = jnp.where(is_broken_car, car.length, BARRIER_LENGTH)
    box_width = jnp.where(is_broken_car, car.width, BARRIER_WIDTH)
    tri_seg, tri_s = block_to_segment(road, blocks, jnp.maximum(scene_s_block - TRIANGLE_BEHIND, 0.0))
    tri_d = _lane_centre(road, tri_seg, scene_lane)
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
        box_seg=box_seg,
        box_s=box_s,
        box_d=box_d,
        circle_xy=circle_xy.reshape(nc, 2),
        circle_radius=jnp.broadcast_to(circle_radius, (nb, CONES_PER_SCENE)).reshape(nc),
        circle_valid=circle_valid.reshape(nc),
        circle_seg=circle_seg.reshape(nc).astype(jnp.int32),
        circle_s=circle_s.reshape(nc),
        circle_d=circle_d.reshape(nc),
    )
    accident_lane = jnp.where(is_cone, cone_lane, jnp.where(has_scene, scene_lane, -1))
    return objects, accident_lane.astype(jnp.int32)


def _near_static_object(road: RoadMap, objects: StaticObjects, slot_block, slot_lane, slot_s):
    """Slots (any shape) whose car could touch a static object (bounding-circle test)."""
    seg, s = block_to_segment(road, slot_block, slot_s)
    xy, _ = frenet_to_world(road, seg, s, _lane_centre(road, seg, slot_lane))
    xy = xy.reshape(-1, 2)
    box_reach = 0.5 * jnp.hypot(objects.box_length, objects.box_width)
    obj_xy = jnp.concatenate([objects.box_xy, objects.circle_xy])
    obj_reach = jnp.concatenate([box_reach, objects.circle_radius]) + CAR_REACH
    obj_valid = jnp.concatenate([objects.box_valid, objects.circle_valid])
    dist2 = jnp.sum((xy[:, None, :] - obj_xy[None, :, :]) ** 2, -1)
    near = jnp.any(obj_valid[None, :] & (dist2 < obj_reach[None, :] ** 2), axis=1)
    return near.reshape(slot_block.shape)


def sample_traffic(key: jax.Array, road: RoadMap, config: EnvConfig, params: EnvParams,
                   accident_lane: jax.Array, objects: StaticObjects) -> TrafficState:
    """Parked traffic for one map in 10 m slots, none on an accident lane, none overlapping a car
    or a static object."""
    nb, nl, K = config.num_blocks, config.num_lanes, config.max_traffic
    k_pick, k_choose, k_spec = jax.random.split(key, 3)
    blocks = jnp.arange(1, nb + 1)
    block_len = road.block_length[blocks]
    # Slot grid (block, lane, k): centres at 5, 15, 25, ... m into the block, 5 m clear of its end.
    slot_s = SPAWN_GAP * (jnp.arange(SLOTS_PER_LANE) + 0.5)
    slot_block = jnp.broadcast_to(blocks[:, None, None], (nb, nl, SLOTS_PER_LANE))
    slot_lane = jnp.broadcast_to(jnp.arange(nl)[None, :, None], (nb, nl, SLOTS_PER_LANE))
    slot_sb = jnp.broadcast_to(slot_s[None, None, :], (nb, nl, SLOTS_PER_LANE))
    block_ok = road.block_kind[blocks] >= 0
    lane_ok = (slot_lane != accident_lane[:, None, None]) & block_ok[:, None, None]
    slot_ok = lane_ok & (slot_sb <= block_len[:, None, None] - 0.5 * SPAWN_GAP)
    slot_ok = slot_ok & ~_near_static_object(road, objects, slot_block, slot_lane, slot_sb)
    # MetaDrive counts the length of every lane of the block, accident lanes included (they only
    # lose their slots): on an arc lane j is (1 + kappa * (j + 1/2) * w) times the reference.
    seg_lane_len = road.length * (nl + road.curvature * road.lane_width * nl * nl / 2.0)
    seg_lane_len = jnp.where(road.valid, seg_lane_len, 0.0)
    lane_len = jnp.sum(jnp.where(road.block[None, :] == blocks[:, None], seg_lane_len[None, :], 0.0), 1)
    wanted = jnp.floor(jnp.floor(lane_len / SPAWN_GAP) * params.traffic_density)
    # Random slots within each block: order the block's slots by a random key, free ones first.
    u = jax.random.uniform(k_pick, slot_ok.shape)
    order_key = jnp.where(slot_ok, u, 2.0 + u).reshape(nb, -1)
    rank = jnp.argsort(jnp.argsort(order_key, axis=1), axis=1).reshape(slot_ok.shape)
    chosen = slot_ok & (rank < wanted[:, None, None])
    # More chosen slots than K: keep a random K of them.
    score = jnp.where(chosen, jax.random.uniform(k_choose, chosen.shape), -1.0).reshape(-1)
    top_score, top_idx = jax.lax.top_k(score, K)
    valid = top_score >= 0.0
    car_block = slot_block.reshape(-1)[top_idx]
    car_lane = slot_lane.reshape(-1)[top_idx]
    seg, s = block_to_segment(road, car_block, slot_sb.reshape(-1)[top_idx])
    d = _lane_centre(road, seg, car_lane)
    xy, heading = frenet_to_world(road, seg, s, d)
    spec = dynamics.sample_traffic_spec(k_spec, (K,))
    return TrafficState(
        seg=seg,
        s=s,
        d=d,
        target_lane=car_lane.astype(jnp.int32),
        speed=jnp.zeros(K),
        heading=heading,
        xy=xy,
        spec=spec,
        block=car_block.astype(jnp.int32),
        active=jnp.zeros(K, bool),
        valid=valid,
        lane_change_phase=jnp.zeros(K, jnp.int32),
    )

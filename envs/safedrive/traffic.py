"""IDM traffic that follows lanes through junctions, merges and overtakes, after MetaDrive's
``IDMPolicy``.

Each step every car plans its lane ahead through the road table (random exits keyed by a hash, so
the plan never changes), follows the nearest obstacle along that plan with MetaDrive's IDM (its
mixed units included), changes lanes on broken lines when the gaps allow, merges where its lane
ends, and, on maps with junctions, reserves junction lanes (nearest request first). Cars are lane
followers in Frenet coordinates. The rules and their constants in full: ``docs/simulator.md``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.safedrive import dynamics, fastmath
from envs.safedrive.road import (LINE_BROKEN, NO_CONFLICT, RoadMap, frenet_to_world,
                                 junction_clear_at, lane_ends, lane_predecessors,
                                 lane_successors, world_to_frenet)
from envs.safedrive.types import StaticObjects, TrafficState

LOOK_AHEAD = 30.0
DISTANCE_WANTED = 10.0
TIME_WANTED = 1.5
IDM_DELTA = 10.0
ACC_FACTOR = 1.0
DEACC_FACTOR = -5.0
MAX_SPEED_KMH = 100.0
CREEP_SPEED_KMH = 5.0
LANE_CHANGE_FREQ = 50
LANE_CHANGE_SPEED_GAIN_KMH = 10.0
#: MetaDrive overtakes only when the car and its leader both drive more than this off the normal
#: speed (``abs(v - NORMAL_SPEED) > 3`` in ``IDMPolicy.lane_change_policy``): a car cruising
#: behind a leader at the normal speed keeps its lane.
OVERTAKE_SPEED_DEVIATION_KMH = 3.0
SAFE_LANE_CHANGE_DISTANCE = 15.0
FORCED_MERGE_FRONT_GAP = 5.0
LATERAL_TIME_CONSTANT = 1.0
MAX_LATERAL_SPEED = 1.5
LATERAL_SPEED_PER_SPEED = 0.25  # a car moves sideways at most 0.25 m per metre driven
MAX_YAW_OFFSET = 0.25  # radians between a car's heading and its lane's
LATERAL_MARGIN = 0.3
#: Segments past the current one a car plans (and looks) through: enough to see 30 m ahead past
#: the shortest rows (a 3.5 m merge taper, 6.7 m ramp bends).
PLAN_AHEAD = 3
#: Metres beyond its full-braking distance within which a car that may enter a junction lane
#: is committed to it.
COMMIT_SLACK = 1.0
#: Cars (occupants of junction lanes first, then the nearest requests) in the reservation.
JUNCTION_CARS = 12


@struct.dataclass
class LanePlan:
    """Every car's lane through the road table (K cars, H = PLAN_AHEAD + 2 hops).

    Hop 0 is the segment behind the car, hop 1 the current one, hops 2.. the planned ones.
    Attributes:
      seg: (K, H) int32 segment of each hop (-1: none).
      shift: (K, H) int32 lane index in the hop minus the lane index in the current segment.
      start: (K, H) position of the hop's start along the car's lane, metres from the start of
        the current segment (lane metres: an arc's length at the lane's offset).
      scale: (K, H) lane metres per reference-line metre in each hop (1 + curvature * d).
      stop: (K,) position along the lane where it ends short of the map's end (a merge lane's
        end), +inf where it does not.
    """

    seg: jax.Array
    shift: jax.Array
    start: jax.Array
    scale: jax.Array
    stop: jax.Array


def _mix(x: jax.Array) -> jax.Array:
    """A 32-bit integer hash (murmur3's finaliser) of uint32 ``x``."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x85EBCA6B)
    x = x ^ (x >> 13)
    x = x * jnp.uint32(0xC2B2AE35)
    return x ^ (x >> 16)


def _pick(ok: jax.Array, draw: jax.Array) -> jax.Array:
    """One-hot (K, M) of the ``draw % count``-th True entry of each row of ``ok`` (K, M)."""
    count = jnp.sum(ok, axis=-1)
    nth = (draw % jnp.maximum(count, 1).astype(jnp.uint32)).astype(jnp.int32)
    rank = jnp.cumsum(ok, axis=-1) - 1
    return ok & (rank == nth[..., None])


def _select(onehot: jax.Array, values: jax.Array, empty) -> jax.Array:
    """``values`` where the one-hot rows ``onehot`` (..., M) point, ``empty`` for an all-False
    row (sums over the small last axis: cheaper on CPU than argmax and a gather)."""
    picked = jnp.sum(jnp.where(onehot, values, 0), axis=-1)
    return jnp.where(jnp.any(onehot, axis=-1), picked, empty)


def _hop_extents(road: RoadMap, seg_h: jax.Array, lane_h: jax.Array):
    """(start, span, scale) (K, H) of plan hops ``seg_h`` (K, H; -1: none) driven in lanes
    ``lane_h`` (broadcast to K, H): where each hop starts along the car's lane (hop 0 is the
    segment behind, hop 1 starts at 0), its lane-metre length, and lane metres per
    reference-line metre."""
    safe = jnp.maximum(seg_h, 0)
    lane_d = (lane_h + 0.5) * road.lane_width[safe]
    scale = jnp.where(seg_h >= 0, 1.0 + road.curvature[safe] * lane_d, 1.0)
    span = jnp.where(seg_h >= 0, road.length[safe] * scale, 0.0)
    ahead_starts = jnp.cumsum(span[:, 1:], axis=1) - span[:, 1:]  # hops 1.. start at 0, L1, ..
    start = jnp.concatenate([-span[:, :1], ahead_starts], axis=1)
    return start, span, scale


def plan_lanes(road: RoadMap, seg: jax.Array, lane: jax.Array, route_seed: jax.Array,
               segs_done: jax.Array) -> LanePlan:
    """Each car's planned lane from its current segment ``seg`` and lane ``lane`` (K,).

    The exit taken out of the car's n-th segment is ``_mix(route_seed ^ (n * golden))`` modulo
    the number of segments its lane continues into, so it is the same at every step."""
    pred_segs, pred_lanes = lane_predecessors(road, seg, lane)
    segs = [pred_segs[:, 0], seg]
    lanes = [pred_lanes[:, 0], lane]
    stop_hop = jnp.full(seg.shape, -1, jnp.int32)
    cur_seg, cur_lane = seg, lane
    for h in range(PLAN_AHEAD):
        alive = cur_seg >= 0
        nxt_segs, nxt_lanes = lane_successors(road, jnp.maximum(cur_seg, 0), cur_lane)
        ok = (nxt_segs >= 0) & alive[:, None]
        n = (segs_done + h).astype(jnp.uint32)
        draw = _mix(route_seed ^ (n * jnp.uint32(0x9E3779B9)))
        onehot = _pick(ok, draw)
        has = jnp.any(ok, axis=-1)
        # The lane stops here although the road goes on: a lane end, not the map's end.
        road_goes_on = jnp.any(road.successors[jnp.maximum(cur_seg, 0)] >= 0, axis=-1)
        stop_hop = jnp.where((stop_hop < 0) & alive & ~has & road_goes_on, h + 1, stop_hop)
        cur_seg = _select(onehot, nxt_segs, -1)
        cur_lane = _select(onehot, nxt_lanes, -1)
        segs.append(cur_seg)
        lanes.append(cur_lane)
    seg_h = jnp.stack(segs, axis=1).astype(jnp.int32)
    lane_h = jnp.stack(lanes, axis=1)
    start, span, scale = _hop_extents(road, seg_h, lane_h)
    hop_end = start + span
    stop = _select(jnp.arange(seg_h.shape[1])[None, :] == stop_hop[:, None], hop_end, jnp.inf)
    shift = jnp.where(seg_h >= 0, lane_h - lane[:, None], 0).astype(jnp.int32)
    return LanePlan(seg=seg_h, shift=shift, start=start, scale=scale, stop=stop)


def plan_chain(road: RoadMap, seg: jax.Array, lane: jax.Array) -> LanePlan:
    """``plan_lanes`` on a chain map (Straight and Curve blocks only): segment ``i`` leads into
    ``i + 1`` with the same lanes, so the plan is the next segments' rows and no lane ends short
    of the map's end. Equal to ``plan_lanes`` there, without its successor look-ups and hashes."""
    hops = jnp.arange(-1, PLAN_AHEAD + 1, dtype=jnp.int32)
    seg_h = seg[:, None] + hops[None, :]
    seg_h = jnp.where((seg_h >= 0) & (seg_h < road.route_length), seg_h, -1)
    start, _, scale = _hop_extents(road, seg_h, lane[:, None])
    return LanePlan(seg=seg_h, shift=jnp.zeros_like(seg_h), start=start, scale=scale,
                    stop=jnp.full(seg.shape, jnp.inf, jnp.float32))


@struct.dataclass
class EgoOnRoad:
    """What traffic knows of the ego (all () but ``frenet``).

    Attributes:
      route_pos: int32 index of its segment in the route.
      seg, s, d: its segment and Frenet coordinates there (m).
      frenet: its ``(s, d)`` on every segment, (S,) each (``road.world_to_frenet``).
      speed: m/s; length, width: m.
    """

    route_pos: jax.Array
    seg: jax.Array
    s: jax.Array
    d: jax.Array
    frenet: tuple
    speed: jax.Array
    length: jax.Array
    width: jax.Array


def absent_ego(road: RoadMap) -> EgoOnRoad:
    """An ego parked far off the map, past every trigger: traffic then drives alone (tests and
    traffic statistics)."""
    far = jnp.array([1.0e5, 1.0e5])
    return EgoOnRoad(route_pos=jnp.int32(10_000), seg=jnp.int32(-1), s=jnp.float32(0.0),
                     d=jnp.float32(0.0), frenet=world_to_frenet(road, far),
                     speed=jnp.float32(0.0), length=jnp.float32(4.5), width=jnp.float32(2.0))


def _obstacles(traffic: TrafficState, objects: StaticObjects, ego: EgoOnRoad):
    """Everything a car may follow, as flat arrays (N,) with N = K + 2 * NB + 1: segment, s (m),
    lateral centre d (m), lateral half width (m), speed (m/s), valid.

    Rows: the K cars, the NB broken-down cars / barriers, the NB cone or triangle scenes (each
    scene as one obstacle at its first cone, spanning the cones' lateral extent: a scene's cones
    all stand on one segment), the ego.
    """
    nb = objects.box_s.shape[0]
    c_valid = objects.circle_valid.reshape(nb, -1)
    c_s = objects.circle_s.reshape(nb, -1)
    c_d = objects.circle_d.reshape(nb, -1)
    c_r = objects.circle_radius.reshape(nb, -1)
    scene_seg = objects.circle_seg.reshape(nb, -1)[:, 0]  # a scene's first slot is always used
    scene_s = jnp.min(jnp.where(c_valid, c_s, jnp.inf), axis=1)
    scene_lo = jnp.min(jnp.where(c_valid, c_d - c_r, jnp.inf), axis=1)
    scene_hi = jnp.max(jnp.where(c_valid, c_d + c_r, -jnp.inf), axis=1)
    scene_valid = jnp.any(c_valid, axis=1)
    scene_d = jnp.where(scene_valid, 0.5 * (scene_lo + scene_hi), 0.0)
    scene_hw = jnp.where(scene_valid, 0.5 * (scene_hi - scene_lo), 0.0)

    def cat(*xs, dtype=jnp.float32):
        return jnp.concatenate([jnp.atleast_1d(x).astype(dtype) for x in xs])

    seg = cat(traffic.seg, objects.box_seg, jnp.where(scene_valid, scene_seg, -1), ego.seg,
              dtype=jnp.int32)
    s = cat(traffic.s, objects.box_s, jnp.where(scene_valid, scene_s, 0.0), ego.s)
    d = cat(traffic.d, objects.box_d, scene_d, ego.d)
    half_wid = cat(0.5 * traffic.spec.width, 0.5 * objects.box_width, scene_hw, 0.5 * ego.width)
    speed = cat(traffic.speed, jnp.zeros(nb), jnp.zeros(nb), ego.speed)
    valid = jnp.concatenate([traffic.valid, objects.box_valid, scene_valid, jnp.ones(1, bool)])
    return seg, s, d, half_wid, speed, valid


def _along_plan(plan: LanePlan, own_pos, lane_width, obs_seg, obs_s, obs_d):
    """Where each obstacle lies along each car's planned lane.

    Returns (K, N): ``found`` (the obstacle's segment is a hop of the plan), ``ahead`` (lane
    metres from the car's centre, negative behind) and ``lateral`` (its ``d`` in the car's
    current segment frame)."""
    match = (obs_seg[None, None, :] == plan.seg[:, :, None]) & (plan.seg[:, :, None] >= 0)
    pos = jnp.where(match, plan.start[:, :, None] + obs_s[None, None, :] * plan.scale[:, :, None],
                    jnp.inf)
    # A segment is one hop of a plan (two only on a loop, where the nearer hop counts).
    at = jnp.min(pos, axis=1)
    found = jnp.isfinite(at)
    on_hop = match & (pos == at[:, None, :])
    shift = jnp.sum(jnp.where(on_hop, plan.shift[:, :, None], 0), axis=1)
    ahead = jnp.where(found, at - own_pos[:, None], jnp.inf)
    lateral = obs_d[None, :] - shift * lane_width[:, None]
    return found, ahead, lateral


def _along_chain(plan: LanePlan, own_pos, obs_seg, obs_s, obs_d):
    """``_along_plan`` on a chain map (``plan_chain``): the hop of an obstacle is its segment's
    offset from the car's, so no (K, H, N) match is needed, and lanes never shift."""
    H = plan.seg.shape[1]
    hop = obs_seg[None, :] - plan.seg[:, 1:2] + 1  # (K, N)
    safe_hop = jnp.clip(hop, 0, H - 1)
    found = (hop == safe_hop) & (jnp.take_along_axis(plan.seg, safe_hop, axis=1) >= 0)
    start = jnp.take_along_axis(plan.start, safe_hop, axis=1)
    scale = jnp.take_along_axis(plan.scale, safe_hop, axis=1)
    ahead = jnp.where(found, start + obs_s[None, :] * scale - own_pos[:, None], jnp.inf)
    return found, ahead, jnp.broadcast_to(obs_d[None, :], ahead.shape)


def _band_overlap(d, half_wid, lo, hi, margin):
    """(K, N) whether obstacle extents [d - hw, d + hw] (K, N) meet the bands [lo, hi] (K,)."""
    return (d + half_wid > lo[:, None] - margin) & (d - half_wid < hi[:, None] + margin)


def _nearest(dist, speed):
    """Row-wise minimum of ``dist`` (K, N) and the ``speed`` (N,) at it (inf if none; the
    slowest of tied obstacles). Two min-reductions: cheaper on CPU than an argmin."""
    best = jnp.min(dist, axis=1)
    at_best = (dist == best[:, None]) & jnp.isfinite(best)[:, None]
    return best, jnp.min(jnp.where(at_best, speed[None, :], jnp.inf), axis=1)


def idm_acceleration(speed_kmh, front_dist, front_speed_kmh, target_kmh):
    """MetaDrive's IDM (mixed units, verbatim), before clipping. Shapes broadcast."""
    acc = ACC_FACTOR * (1.0 - jnp.power(jnp.maximum(speed_kmh, 0.0) / target_kmh, IDM_DELTA))
    dv = speed_kmh - front_speed_kmh
    ab = -ACC_FACTOR * DEACC_FACTOR
    d_star = DISTANCE_WANTED + speed_kmh * TIME_WANTED + speed_kmh * dv / (2.0 * jnp.sqrt(ab))
    has_front = jnp.isfinite(front_dist)
    safe_dist = jnp.where(has_front, jnp.maximum(front_dist, 1e-3), 1.0)
    return acc - jnp.where(has_front, ACC_FACTOR * (d_star / safe_dist) ** 2, 0.0)


def junction_lanes(road: RoadMap, plan: LanePlan, lane, dist_to_next, present, active):
    """Each car's occupied junction lane and requested one (K,) int32, -1 for none: the
    lane ``lane`` of its current segment if that is a junction segment (``present`` (K,): the
    slot holds a car), and the lane of its next hop if that is a junction segment within
    ``LOOK_AHEAD`` (``dist_to_next`` (K,) lane metres; ``active`` (K,): the car drives)."""
    first = road.junction_first
    cur_first = first[plan.seg[:, 1]]
    occupied = jnp.where(present & (cur_first >= 0), cur_first + lane, -1)
    next_seg = plan.seg[:, 2]
    next_first = first[jnp.maximum(next_seg, 0)]
    wants = active & (next_seg >= 0) & (next_first >= 0) & (dist_to_next <= LOOK_AHEAD)
    request = jnp.where(wants, next_first + lane + plan.shift[:, 2], -1)
    return occupied.astype(jnp.int32), request.astype(jnp.int32)


def junction_wait(road: RoadMap, occupied, request, rear_s, dist_to_next, half_length, speed,
                  brake, follows, ego_lane_id, ego_rear_s, ego_on_lane):
    """Distance (J,) from each of J cars' centres to the start of the junction lane it may not
    enter yet; +inf where it may go (or requests none).

    A reservation through ``road.junction_clear`` over the lanes of ``junction_lanes``. A car
    *requests* its next junction lane; it may enter unless (1) a car or the ego on a junction
    lane in its way (``junction_clear``) has not got its rear past that lane's conflict, (2)
    another request in its way is nearer its own junction lane (ties: the lower index) and not
    held by (1), or (3) another request in its way is committed: too close to its lane to stop
    at full braking. Committed cars always go. Two cars in one lane (``follows`` (J, J): car i
    follows car j) are left to the lane logic. Where a car's occupied lane is in the way of a
    request that crosses its own request, the request order alone decides (see below).

    Args: ``occupied``, ``request`` (J,) junction lane ids (-1: none); ``rear_s`` (J,) each
    car's rear's reference-line position in its current segment (m); ``dist_to_next`` (J,) lane
    metres from its centre to its next hop; ``half_length`` (J,) m; ``speed`` (J,) m/s;
    ``brake`` (J,) its full-brake deceleration (m/s^2, > 0); the ego's junction lane id (-1:
    none) and rear position; ``ego_on_lane`` (J,) the car follows the ego (or does not yield to
    it: ``pushed_by_ego``).
    """
    K = request.shape[0]
    wants = request >= 0
    front_room = dist_to_next - half_length
    committed = wants & (front_room <= 0.5 * speed**2 / brake + COMMIT_SLACK)

    def clear_of(lanes_in_way, mine):
        """junction_clear[lanes_in_way (..), mine (K,) broadcast on the rows]."""
        return junction_clear_at(road, jnp.maximum(lanes_in_way, 0), jnp.maximum(mine, 0)[:, None])

    slot = jnp.arange(K)
    other = slot[None, :] != slot[:, None]
    pair = other & ~follows & ~follows.T & wants[:, None]
    # (K, K) [i, j]: j's request crosses i's (or is the same lane).
    crossing = (clear_of(request[None, :], request) > 0.5 * NO_CONFLICT) | (
        request[None, :] == request[:, None])
    crossing = pair & wants[None, :] & crossing
    ahead = (dist_to_next[None, :] < dist_to_next[:, None]) | (
        (dist_to_next[None, :] == dist_to_next[:, None]) & (slot[None, :] < slot[:, None]))
    # j's occupied lane against i's request, unless the two requests cross (they then wait for
    # each other in request order: a roundabout's entry and the link before it each lead into
    # the other's next lane).
    in_way = clear_of(occupied[None, :], request)
    occupant_blocks = pair & (occupied[None, :] >= 0) & ~crossing & (rear_s[None, :] <= in_way)
    ego_in_way = junction_clear_at(road, jnp.maximum(ego_lane_id, 0), jnp.maximum(request, 0))
    ego_blocks = wants & (ego_lane_id >= 0) & ~ego_on_lane & (ego_rear_s <= ego_in_way)
    held = (jnp.any(occupant_blocks, axis=1) | ego_blocks) & ~committed  # waits whatever else
    # A request first in order that is itself held does not hold the ones after it: otherwise
    # the cars on the lanes holding it could wait for those (a cycle).
    goes_first = committed[None, :] | (ahead & ~held[None, :])
    wait = (held | jnp.any(crossing & goes_first, axis=1)) & ~committed
    return jnp.where(wait, dist_to_next, jnp.inf)


def ego_in_path(road: RoadMap, plan: LanePlan, own_pos, lane_width, target_lane, half_width,
                ego_frenet, ego_half_width):
    """Lane metres (K,) from each car's centre ahead to the ego where the ego stands in the
    car's lane on its current segment (junction segments overlap, so the ego's own
    localisation may name another one; requests for the next segment are held by the ego's
    junction lane instead); +inf where it does not, within ``LOOK_AHEAD``.

    ``ego_frenet``: the ego centre's ``(s, d)`` on every segment, (S,) each
    (``road.world_to_frenet``): looked up, not recomputed per car (XLA fused the Frenet
    transform into every consumer of the result, about 3 ms per 1024-env step)."""
    seg = plan.seg[:, 1]
    s, d = ego_frenet[0][seg], ego_frenet[1][seg]
    centre = (target_lane + 0.5) * lane_width
    inside = ((s >= 0.0) & (s <= road.length[seg])
              & (jnp.abs(d - centre) < half_width + ego_half_width + LATERAL_MARGIN))
    ahead = s * plan.scale[:, 1] - own_pos
    return jnp.where(inside & (ahead > 0.0) & (ahead <= LOOK_AHEAD), ahead, jnp.inf)


def _junction_rules(road, plan, traffic, own_pos, dist_to_next, occupied, request, lane_width,
                    half_width, follows, stop_dist, front_dist, front_speed, ego: EgoOnRoad,
                    dyn_params):
    """``stop_dist``, ``front_dist``, ``front_speed`` (K,) with the junction reservation (over
    ``junction_lanes``' ``occupied`` and ``request``) and the ego on overlapping junction
    segments taken in.

    Only the ``JUNCTION_CARS`` cars that matter most take part in the reservation (occupants
    of junction lanes first, then requests by distance); a request left out waits, so a car
    never enters a junction lane unchecked (with more occupants than that, every request
    waits). The check for the ego in a car's path covers every car."""
    K = plan.seg.shape[0]
    J = min(JUNCTION_CARS, K)
    score = jnp.where(occupied >= 0, -1.0, jnp.where(request >= 0, dist_to_next, jnp.inf))
    _, sel = jax.lax.top_k(-score, J)  # (J,) slots
    chosen = sel[None, :] == jnp.arange(K)[:, None]  # (K, J)
    half_length = 0.5 * traffic.spec.length
    brake = -dynamics.longitudinal_accel(traffic.speed, -1.0, traffic.spec, dyn_params)
    ego_row = jnp.maximum(ego.seg, 0)
    ego_first = road.junction_first[ego_row]
    ego_lane = jnp.clip(jnp.floor(ego.d / road.lane_width[ego_row]), 0,
                        road.num_lanes[ego_row] - 1).astype(jnp.int32)
    ego_lane_id = jnp.where((ego.seg >= 0) & (ego_first >= 0), ego_first + ego_lane, -1)
    rear_s = traffic.s - half_length / plan.scale[:, 1]
    brake = jnp.maximum(brake, 0.5)
    # An ego queued behind a car in its lane is never in that car's way (cars behind one another
    # are left to the lane logic, as ``follows`` does for two cars): a car that waited for it
    # stood before its junction lane with the ego pressed against its rear for good.
    ego_s_here, ego_d_here = ego.frenet[0][traffic.seg], ego.frenet[1][traffic.seg]
    ego_behind = ((jnp.abs(ego_d_here - traffic.d) < 0.5 * lane_width)
                  & (ego_s_here < traffic.s) & (ego_s_here > traffic.s - LOOK_AHEAD))
    wait = junction_wait(
        road, occupied[sel], request[sel], rear_s[sel],
        dist_to_next[sel], half_length[sel], traffic.speed[sel], brake[sel],
        follows[sel][:, sel], ego_lane_id, ego.s - 0.5 * ego.length,
        follows[sel, -1] | (traffic.pushed_by_ego | ego_behind)[sel])  # the ego: last obstacle
    # Back to slots, +inf off the selection: a one-hot min (cheaper than a scatter).
    wait = jnp.min(jnp.where(chosen, wait[None, :], jnp.inf), axis=1)
    left_out = (request >= 0) & ~jnp.any(chosen, axis=1)
    stop_dist = jnp.minimum(stop_dist, jnp.where(left_out, dist_to_next, wait))
    ego_ahead = ego_in_path(road, plan, own_pos, lane_width, traffic.target_lane, half_width,
                            ego.frenet, 0.5 * ego.width)
    ego_ahead = jnp.where(traffic.pushed_by_ego, jnp.inf, ego_ahead)
    nearer = ego_ahead < front_dist
    return (stop_dist, jnp.where(nearer, ego_ahead, front_dist),
            jnp.where(nearer, ego.speed, front_speed))


def step_traffic(traffic: TrafficState, objects: StaticObjects, road: RoadMap, ego: EgoOnRoad,
                 target_kmh, dyn_params, step, junctions: bool = False,
                 branching: bool = True) -> TrafficState:
    """Advance every traffic car by one control step (``step``: the env's step counter).

    ``junctions`` (static) turns on the reservation of junction lanes (``junction_wait``) and
    the check for the ego standing in a car's path on overlapping junction segments, needed on
    maps with intersections and roundabouts only. ``branching`` (static) False: every map is a
    chain of equal-lane segments (Straight/Curve banks), so lane plans are the next rows
    (``plan_chain``) and there are no lane ends or forced merges.

    ``ego``: where the ego is and how fast (``EgoOnRoad``); ``target_kmh``: the IDM target
    speed."""
    K = traffic.seg.shape[0]
    # Trigger: a block's cars start once the ego reaches the road leading into the block.
    trigger_seg = road.block_last_seg[jnp.maximum(traffic.block - 1, 0)]
    triggered = ego.route_pos >= road.seg_route_pos[trigger_seg]
    active = traffic.valid & (traffic.active | triggered)

    w = road.lane_width[traffic.seg]
    n_lanes = road.num_lanes[traffic.seg]
    hw = 0.5 * traffic.spec.width
    if branching:
        plan = plan_lanes(road, traffic.seg, traffic.target_lane, traffic.route_seed,
                          traffic.segs_done)
    else:
        plan = plan_chain(road, traffic.seg, traffic.target_lane)
    own_pos = traffic.s * plan.scale[:, 1]

    obs_seg, obs_s, obs_d, half_wid, speed, valid = _obstacles(
        traffic, objects, ego)
    target_d = (traffic.target_lane + 0.5) * w
    # The lateral band a car occupies: its body, widened to its target lane while it changes.
    lo = jnp.minimum(traffic.d, target_d) - hw
    hi = jnp.maximum(traffic.d, target_d) + hw
    # A car changing lanes claims both lanes for the others too.
    obs_d = obs_d.at[:K].set(0.5 * (lo + hi))
    half_wid = half_wid.at[:K].set(0.5 * (hi - lo))
    if branching:
        found, ahead, lateral = _along_plan(plan, own_pos, w, obs_seg, obs_s, obs_d)
    else:
        found, ahead, lateral = _along_chain(plan, own_pos, obs_seg, obs_s, obs_d)
    n_obs = obs_seg.shape[0]
    usable = found & valid[None, :] & (jnp.arange(n_obs)[None, :] != jnp.arange(K)[:, None])
    # A car the ego just ran into does not yield to it (``contacts``); the ego is the last row.
    usable = usable.at[:, -1].set(usable[:, -1] & ~traffic.pushed_by_ego)
    in_front = usable & (ahead > 0.0) & (ahead <= LOOK_AHEAD)
    behind = usable & (ahead <= 0.0)
    # A car's own leader, as MetaDrive's IDM finds it: the nearest obstacle in its target lane,
    # and any vehicle overlapping its body. A car that has begun a lane change no longer waits
    # for the static objects of the lane it is leaving: waiting for them held it at a crawl,
    # and its lateral speed (bounded by its speed) with it, stuck across two lanes.
    is_vehicle = (jnp.arange(n_obs) < K) | (jnp.arange(n_obs) == n_obs - 1)
    own = (_band_overlap(lateral, half_wid[None, :], target_d - hw, target_d + hw, LATERAL_MARGIN)
           | (_band_overlap(lateral, half_wid[None, :], traffic.d - hw, traffic.d + hw,
                            LATERAL_MARGIN) & is_vehicle[None, :]))
    front_dist, front_speed = _nearest(jnp.where(in_front & own, ahead, jnp.inf), speed)
    # The end of a lane that stops (a merge lane) is a wall; so is a junction conflict.
    stop_dist = plan.stop - own_pos
    # No overtaking inside a junction: the reservation holds the car's junction lane, and a car
    # that changed lanes there overlapped others (15 pair-steps in 128 envs x 1000 steps).
    # Approaching one it may (MetaDrive's IDM checks neither); its request follows its new lane.
    # Chain maps (``junctions`` False) have no junction lanes.
    in_junction = jnp.zeros(K, bool)
    if junctions:
        dist_to_next = plan.start[:, 2] - own_pos
        occupied, request = junction_lanes(road, plan, traffic.target_lane, dist_to_next,
                                           traffic.valid, active)
        in_junction = occupied >= 0
        stop_dist, front_dist, front_speed = _junction_rules(
            road, plan, traffic, own_pos, dist_to_next, occupied, request, w, hw, in_front & own,
            stop_dist, front_dist, front_speed, ego, dyn_params)
    stop_dist = jnp.where(stop_dist <= LOOK_AHEAD, jnp.maximum(stop_dist, 0.1), jnp.inf)
    wall = stop_dist < front_dist
    front_dist = jnp.where(wall, stop_dist, front_dist)
    front_speed = jnp.where(wall, 0.0, front_speed)
    speed_kmh = traffic.speed * 3.6

    # Lane changes, on roads whose lanes are separated by broken lines.
    lane = jnp.clip(jnp.floor(traffic.d / w), 0, n_lanes - 1).astype(jnp.int32)
    settled = jnp.abs(traffic.d - target_d) < 0.2
    may_change_here = active & settled & (road.inner_line[traffic.seg] == LINE_BROKEN)
    road_goes_on = jnp.any(road.successors[traffic.seg] >= 0, axis=-1)

    def lane_stops(candidate):
        if not branching:
            return jnp.zeros(candidate.shape, bool)
        return road_goes_on & lane_ends(road, traffic.seg, candidate)

    # The gaps of a lane a car may move to count the vehicles whose centre is in that lane, as
    # MetaDrive's IDM finds them (``obj.lane``, one lane per vehicle); a car changing lanes
    # claims both lanes only as a leader (``own`` above). Static obstacles count where their
    # extent meets the car's width in that lane. Both as one test (K, N): the distance of the
    # obstacle's centre from the lane's under ``reach``.
    centre_lateral = lateral + jnp.concatenate([traffic.d - 0.5 * (lo + hi),
                                                jnp.zeros(n_obs - K)])[None, :]
    reach = jnp.where(is_vehicle[None, :], 0.5 * w[:, None], hw[:, None] + half_wid[None, :])

    def lane_option(offset):
        cand = lane + offset
        exists = (cand >= 0) & (cand < n_lanes)
        band = jnp.abs(centre_lateral - ((cand + 0.5) * w)[:, None]) < reach
        dist, spd = _nearest(jnp.where(in_front & band, ahead, jnp.inf), speed)
        rear = jnp.min(jnp.where(behind & band, -ahead, jnp.inf), axis=1)
        return exists & ~lane_stops(jnp.clip(cand, 0, n_lanes - 1)), cand, dist, spd, rear

    phase = traffic.lane_change_phase + 1
    even_step = (step % 2) == 0
    left_ok, left_lane, left_dist, left_spd, left_rear = lane_option(-1)
    right_ok, right_lane, right_dist, right_spd, right_rear = lane_option(+1)

    # Overtaking: every 50 steps, towards a faster lane with room.
    wants = (may_change_here & ~in_junction & (phase >= LANE_CHANGE_FREQ)
             & jnp.isfinite(front_dist) & ~wall
             & (jnp.abs(speed_kmh - target_kmh) > OVERTAKE_SPEED_DEVIATION_KMH)
             & (jnp.abs(front_speed * 3.6 - target_kmh) > OVERTAKE_SPEED_DEVIATION_KMH))

    def overtake(ok, dist, spd, rear):
        spd_kmh = jnp.where(jnp.isfinite(dist), spd * 3.6, MAX_SPEED_KMH)
        safe = (dist > SAFE_LANE_CHANGE_DISTANCE) & (rear > SAFE_LANE_CHANGE_DISTANCE)
        return ok & safe & (spd_kmh - front_speed * 3.6 > LANE_CHANGE_SPEED_GAIN_KMH)

    # Forced: the car's lane stops at the end of this segment; merge into a neighbour that goes on.
    forced = may_change_here & lane_stops(traffic.target_lane)
    merge_left = left_ok
    merge_right = ~left_ok & right_ok

    def merge_safe(dist, rear):
        return (dist > FORCED_MERGE_FRONT_GAP) & (rear > SAFE_LANE_CHANGE_DISTANCE)

    go_left = jnp.where(forced, merge_left & merge_safe(left_dist, left_rear),
                        wants & overtake(left_ok, left_dist, left_spd, left_rear))
    go_right = jnp.where(forced, merge_right & merge_safe(right_dist, right_rear),
                         wants & ~go_left & overtake(right_ok, right_dist, right_spd, right_rear))
    # Leftward moves on even steps, rightward on odd ones: two cars never claim the lane between
    # them in the same step.
    go_left = go_left & even_step
    go_right = go_right & ~even_step & ~go_left
    target_lane = jnp.where(go_left, left_lane, jnp.where(go_right, right_lane, traffic.target_lane))
    phase = jnp.where(go_left | go_right, 0, jnp.minimum(phase, LANE_CHANGE_FREQ))
    creeping = forced & ~(go_left | go_right)

    # Longitudinal: IDM -> throttle/brake -> the shared vehicle model.
    target_speed = jnp.where(creeping, CREEP_SPEED_KMH, target_kmh)
    acc = idm_acceleration(speed_kmh, front_dist, front_speed * 3.6, target_speed)
    throttle = jnp.clip(acc, -1.0, 1.0)
    accel = dynamics.longitudinal_accel(traffic.speed, throttle, traffic.spec, dyn_params)
    new_speed = jnp.maximum(traffic.speed + accel * dyn_params.dt, 0.0)
    new_speed = jnp.where(active, new_speed, 0.0)

    # Lateral: first-order approach to the target lane centre.
    target_d = (target_lane + 0.5) * w
    max_rate = jnp.minimum(MAX_LATERAL_SPEED, LATERAL_SPEED_PER_SPEED * traffic.speed)
    d_rate = jnp.clip((target_d - traffic.d) / LATERAL_TIME_CONSTANT, -max_rate, max_rate)
    d_rate = jnp.where(active, d_rate, 0.0)
    new_d = traffic.d + d_rate * dyn_params.dt
    mean_speed = 0.5 * (traffic.speed + new_speed)
    kappa = road.curvature[traffic.seg]
    new_s = traffic.s + mean_speed * dyn_params.dt / (1.0 + kappa * traffic.d)

    # Past the end: onto the planned next segment, or off the map where the road ends; a lane
    # that stops holds the car at its end.
    length = road.length[traffic.seg]
    past_end = new_s > length
    nxt = plan.seg[:, 2]
    moves_on = past_end & (nxt >= 0)
    leaves = past_end & (nxt < 0) & ~road_goes_on
    held = past_end & (nxt < 0) & road_goes_on
    safe_nxt = jnp.maximum(nxt, 0)
    shift = plan.shift[:, 2]
    d_next = new_d + shift * w
    overflow = (new_s - length) * (1.0 + kappa * traffic.d) / (1.0 + road.curvature[safe_nxt] * d_next)
    new_seg = jnp.where(moves_on, nxt, traffic.seg)
    new_s = jnp.where(moves_on, overflow, jnp.where(held, length, new_s))
    new_d = jnp.where(moves_on, d_next, new_d)
    target_lane = jnp.where(moves_on, target_lane + shift, target_lane)
    new_speed = jnp.where(held, 0.0, new_speed)
    segs_done = traffic.segs_done + moves_on.astype(jnp.int32)
    valid_now = traffic.valid & ~leaves
    xy, road_heading = frenet_to_world(road, new_seg, new_s, new_d)
    heading = road_heading - jnp.clip(fastmath.atan2(d_rate, jnp.maximum(new_speed, 0.5)),
                                      -MAX_YAW_OFFSET, MAX_YAW_OFFSET)

    def keep(new, old):
        return jnp.where(active.reshape(active.shape + (1,) * (new.ndim - 1)), new, old)

    return traffic.replace(
        seg=keep(new_seg, traffic.seg).astype(jnp.int32),
        s=keep(new_s, traffic.s),
        d=keep(new_d, traffic.d),
        target_lane=keep(target_lane, traffic.target_lane).astype(jnp.int32),
        speed=new_speed,
        heading=keep(heading, traffic.heading),
        xy=keep(xy, traffic.xy),
        active=active & valid_now,
        valid=valid_now,
        lane_change_phase=phase.astype(jnp.int32),
        segs_done=keep(segs_done, traffic.segs_done).astype(jnp.int32),
    )

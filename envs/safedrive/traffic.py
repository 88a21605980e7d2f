"""IDM traffic that follows lanes and overtakes, after MetaDrive's ``IDMPolicy``.

Longitudinal control is MetaDrive's IDM as its source has it, mixed units included (speeds in
km/h, distances in metres)::

    acc = 1 * (1 - (v / v0) ** 10) - (d_star / d) ** 2
    d_star = 10 + 1.5 * v + v * dv / (2 * sqrt(5))

with ``v`` the car's speed and ``dv = v - v_front`` in km/h, ``d`` the centre distance (m) to the
nearest obstacle ahead within 30 m (cars, the ego, cones, barriers, broken-down cars) and
``v0 = traffic_speed_kmh``. ``acc`` clipped to [-1, 1] is the throttle/brake action, fed to the
same longitudinal vehicle model as the ego.

Lane changes: every 50 steps a car whose leader is in the way may move to an adjacent lane whose
leader is more than 10 km/h faster (100 km/h when the lane is empty ahead) and whose front and rear
gaps both exceed 15 m, the left lane first. The lateral move is a first-order approach to the
target lane centre (time constant 1 s, at most 1.5 m/s and 0.25 m per metre driven sideways,
heading at most 0.25 rad off the lane's). A car changing lanes occupies both lanes for the others;
leftward changes start on even steps and rightward ones on odd steps, so two cars never merge
into the same gap at once.

Deviation from MetaDrive: traffic cars are lane followers in Frenet coordinates, not PID-steered
bicycle models, and cars are never removed except when they drive past the end of the map.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.safedrive import dynamics
from envs.safedrive.road import RoadMap, frenet_to_world
from envs.safedrive.types import StaticObjects, TrafficState

LOOK_AHEAD = 30.0
DISTANCE_WANTED = 10.0
TIME_WANTED = 1.5
IDM_DELTA = 10.0
ACC_FACTOR = 1.0
DEACC_FACTOR = -5.0
MAX_SPEED_KMH = 100.0
LANE_CHANGE_FREQ = 50
LANE_CHANGE_SPEED_GAIN_KMH = 10.0
SAFE_LANE_CHANGE_DISTANCE = 15.0
LATERAL_TIME_CONSTANT = 1.0
MAX_LATERAL_SPEED = 1.5
LATERAL_SPEED_PER_SPEED = 0.25  # a car moves sideways at most 0.25 m per metre driven
MAX_YAW_OFFSET = 0.25  # radians between a car's heading and its lane's
LATERAL_MARGIN = 0.3


def route_coordinate(road: RoadMap, seg: jax.Array, s: jax.Array) -> jax.Array:
    """Distance along the route (reference line) of a point at ``s`` on ``seg``, metres."""
    pos = road.seg_route_pos[seg]
    return jnp.where(pos >= 0, road.route_s0[jnp.maximum(pos, 0)], -1e6) + s


def _obstacles(traffic: TrafficState, objects: StaticObjects, road: RoadMap, ego_seg, ego_s,
               ego_d, ego_speed, ego_length, ego_width):
    """Everything a car may follow, as flat arrays (N,) with N = K + 2 * NB + 1: route s (m),
    lateral centre d (m), lateral half width (m), speed (m/s), valid.

    Rows: the K cars, the NB broken-down cars / barriers, the NB cone or triangle scenes (each
    scene as one obstacle at its nearest cone, spanning the cones' lateral extent), the ego.
    """
    nb = objects.box_s.shape[0]
    t_rs = route_coordinate(road, traffic.seg, traffic.s)
    b_rs = route_coordinate(road, objects.box_seg, objects.box_s)
    c_rs = route_coordinate(road, objects.circle_seg, objects.circle_s).reshape(nb, -1)
    c_valid = objects.circle_valid.reshape(nb, -1)
    c_d = objects.circle_d.reshape(nb, -1)
    c_r = objects.circle_radius.reshape(nb, -1)
    scene_rs = jnp.min(jnp.where(c_valid, c_rs, jnp.inf), axis=1)
    scene_lo = jnp.min(jnp.where(c_valid, c_d - c_r, jnp.inf), axis=1)
    scene_hi = jnp.max(jnp.where(c_valid, c_d + c_r, -jnp.inf), axis=1)
    scene_valid = jnp.any(c_valid, axis=1)
    scene_d = jnp.where(scene_valid, 0.5 * (scene_lo + scene_hi), 0.0)
    scene_hw = jnp.where(scene_valid, 0.5 * (scene_hi - scene_lo), 0.0)
    e_rs = route_coordinate(road, ego_seg, ego_s)

    def cat(*xs):
        return jnp.concatenate([jnp.atleast_1d(x).astype(jnp.float32) for x in xs])

    rs = cat(t_rs, b_rs, jnp.where(scene_valid, scene_rs, 0.0), e_rs)
    d = cat(traffic.d, objects.box_d, scene_d, ego_d)
    half_wid = cat(0.5 * traffic.spec.width, 0.5 * objects.box_width, scene_hw, 0.5 * ego_width)
    speed = cat(traffic.speed, jnp.zeros(nb), jnp.zeros(nb), ego_speed)
    valid = jnp.concatenate([traffic.valid, objects.box_valid, scene_valid, jnp.ones(1, bool)])
    return rs, d, half_wid, speed, valid


def _band_overlap(d, half_wid, lo, hi, margin):
    """(K, N) whether obstacle extents [d - hw, d + hw] meet the bands [lo, hi] (K,)."""
    return (d[None, :] + half_wid[None, :] > lo[:, None] - margin) & (
        d[None, :] - half_wid[None, :] < hi[:, None] + margin)


def _nearest(dist, speed):
    """Row-wise minimum of ``dist`` (K, N) and the ``speed`` (N,) of the argmin (inf if none)."""
    j = jnp.argmin(dist, axis=1)
    best = jnp.take_along_axis(dist, j[:, None], axis=1)[:, 0]
    return best, jnp.where(jnp.isfinite(best), speed[j], jnp.inf)


def idm_acceleration(speed_kmh, front_dist, front_speed_kmh, target_kmh):
    """MetaDrive's IDM (mixed units, verbatim), before clipping. Shapes broadcast."""
    acc = ACC_FACTOR * (1.0 - jnp.power(jnp.maximum(speed_kmh, 0.0) / target_kmh, IDM_DELTA))
    dv = speed_kmh - front_speed_kmh
    ab = -ACC_FACTOR * DEACC_FACTOR
    d_star = DISTANCE_WANTED + speed_kmh * TIME_WANTED + speed_kmh * dv / (2.0 * jnp.sqrt(ab))
    has_front = jnp.isfinite(front_dist)
    safe_dist = jnp.where(has_front, jnp.maximum(front_dist, 1e-3), 1.0)
    return acc - jnp.where(has_front, ACC_FACTOR * (d_star / safe_dist) ** 2, 0.0)


def step_traffic(traffic: TrafficState, objects: StaticObjects, road: RoadMap, ego_route_pos,
                 ego_seg, ego_s, ego_d, ego_speed, ego_length, ego_width, target_kmh,
                 dyn_params, step) -> TrafficState:
    """Advance every traffic car by one control step (``step``: the env's step counter)."""
    K = traffic.seg.shape[0]
    # Trigger: a block's cars start once the ego reaches the road leading into the block.
    trigger_seg = road.block_last_seg[jnp.maximum(traffic.block - 1, 0)]
    triggered = ego_route_pos >= road.seg_route_pos[trigger_seg]
    active = traffic.valid & (traffic.active | triggered)

    rs, d, half_wid, speed, valid = _obstacles(
        traffic, objects, road, ego_seg, ego_s, ego_d, ego_speed, ego_length, ego_width)
    w = road.lane_width[traffic.seg]
    n_lanes = road.num_lanes[traffic.seg]
    hw = 0.5 * traffic.spec.width
    target_d = (traffic.target_lane + 0.5) * w
    # The lateral band a car occupies: its body, widened to its target lane while it changes.
    lo = jnp.minimum(traffic.d, target_d) - hw
    hi = jnp.maximum(traffic.d, target_d) + hw
    # A car changing lanes claims both lanes for the others too.
    d = d.at[:K].set(0.5 * (lo + hi))
    half_wid = half_wid.at[:K].set(0.5 * (hi - lo))
    n_obs = rs.shape[0]
    usable = valid[None, :] & (jnp.arange(n_obs)[None, :] != jnp.arange(K)[:, None])
    ahead = rs[None, :] - rs[:K, None]  # (K, N) centre distance along the route
    in_front = usable & (ahead > 0.0) & (ahead <= LOOK_AHEAD)
    behind = usable & (ahead <= 0.0)
    own = _band_overlap(d, half_wid, lo, hi, LATERAL_MARGIN)
    front_dist, front_speed = _nearest(jnp.where(in_front & own, ahead, jnp.inf), speed)
    speed_kmh = traffic.speed * 3.6

    # Overtaking decision for cars settled in their lane.
    lane = jnp.clip(jnp.floor(traffic.d / w), 0, n_lanes - 1).astype(jnp.int32)
    settled = jnp.abs(traffic.d - target_d) < 0.2
    phase = traffic.lane_change_phase + 1
    may_change = active & settled & (phase >= LANE_CHANGE_FREQ) & jnp.isfinite(front_dist)

    def lane_option(offset):
        cand = lane + offset
        exists = (cand >= 0) & (cand < n_lanes)
        c_d = (cand + 0.5) * w
        band = _band_overlap(d, half_wid, c_d - hw, c_d + hw, 0.0)
        dist, spd = _nearest(jnp.where(in_front & band, ahead, jnp.inf), speed)
        rear = jnp.min(jnp.where(behind & band, -ahead, jnp.inf), axis=1)
        spd_kmh = jnp.where(jnp.isfinite(dist), spd * 3.6, MAX_SPEED_KMH)
        safe = (dist > SAFE_LANE_CHANGE_DISTANCE) & (rear > SAFE_LANE_CHANGE_DISTANCE)
        gain = spd_kmh - front_speed * 3.6 > LANE_CHANGE_SPEED_GAIN_KMH
        return exists & safe & gain, cand

    go_left, left_lane = lane_option(-1)
    go_right, right_lane = lane_option(+1)
    # Leftward moves on even steps, rightward on odd ones: two cars never claim the lane between
    # them in the same step.
    even_step = (step % 2) == 0
    go_left = may_change & go_left & even_step
    go_right = may_change & go_right & ~even_step
    target_lane = jnp.where(go_left, left_lane, jnp.where(go_right, right_lane, traffic.target_lane))
    phase = jnp.where(go_left | go_right, 0, jnp.minimum(phase, LANE_CHANGE_FREQ))

    # Longitudinal: IDM -> throttle/brake -> the shared vehicle model.
    acc = idm_acceleration(speed_kmh, front_dist, front_speed * 3.6, target_kmh)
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
    # Move onto the next segment past the end; leave the map past the last one.
    past_end = new_s > road.length[traffic.seg]
    succ = road.successors[traffic.seg, 0]
    new_seg = jnp.where(past_end & (succ >= 0), succ, traffic.seg)
    new_s = jnp.where(past_end & (succ >= 0), new_s - road.length[traffic.seg], new_s)
    valid_now = traffic.valid & ~(past_end & (succ < 0))
    xy, road_heading = frenet_to_world(road, new_seg, new_s, new_d)
    heading = road_heading - jnp.clip(jnp.arctan2(d_rate, jnp.maximum(new_speed, 0.5)),
                                      -MAX_YAW_OFFSET, MAX_YAW_OFFSET)
    def keep(new, old):
        return jnp.where(active.reshape(active.shape + (1,) * (new.ndim - 1)), new, old)

    return traffic.replace(
        seg=keep(new_seg, traffic.seg).astype(jnp.int32),
        s=keep(new_s, traffic.s),
        d=keep(new_d, traffic.d),
        target_lane=target_lane.astype(jnp.int32),
        speed=new_speed,
        heading=keep(heading, traffic.heading),
        xy=keep(xy, traffic.xy),
        active=active & valid_now,
        valid=valid_now,
        lane_change_phase=phase.astype(jnp.int32),
    )

"""Scripted drivers over the env state (for tests, benchmarks and demos; not for learning).

``route_following_action`` is a pure-pursuit lane keeper: it aims at the centre of the ego's
lane ``lookahead`` metres ahead along the route and holds ``target_speed`` with a proportional
throttle. It reads the state and the map directly (road geometry and the ego's Frenet position), so it
knows more than the policy's observation does.
"""
from __future__ import annotations

import jax.numpy as jnp

from envs.safedrive.road import frenet_to_world, radius_at
from envs.safedrive.types import EnvParams, State, road_view


def route_following_action(state: State, params: EnvParams, target_speed: float = 8.0,
                           lookahead: float = 8.0, lane: int | None = None,
                           lateral_accel: float = 2.5):
    """(2,) action in [-1, 1] that follows the ego's lane (or ``lane``) at ``target_speed`` m/s,
    slower where the lane bends tighter than ``lateral_accel`` (m/s^2) allows.

    The pursuit point lies ``lookahead`` metres ahead along the lane (shorter on tight bends),
    through the next route segments; the lane index carries over as in the road table (a lane
    that does not exist further on is clamped to the nearest one)."""
    road, ego = road_view(params.maps, state.map_index), state.ego
    w = road.lane_width[ego.seg]
    current_lane = jnp.clip(jnp.floor(ego.d / w), 0, road.num_lanes[ego.seg] - 1)
    lane_idx = current_lane if lane is None else jnp.asarray(lane, jnp.float32)
    radius, is_arc = radius_at(road, ego.seg, (lane_idx + 0.5) * w)
    lookahead = jnp.where(is_arc, jnp.minimum(lookahead, 0.5 * radius + 2.0), lookahead)
    last = road.route_length - 1
    pos = jnp.maximum(road.seg_route_pos[ego.seg], ego.route_pos)
    seg, s = ego.seg, ego.s + lookahead
    tightest = jnp.where(is_arc, radius, jnp.inf)
    for _ in range(3):  # walk the pursuit point over short route segments
        nxt = road.route[jnp.minimum(pos + 1, last)]
        past = (s > road.length[seg]) & (pos < last)
        s = jnp.where(past, s - road.length[seg], s)
        seg = jnp.where(past, nxt, seg)
        pos = jnp.where(past, pos + 1, pos)
        lane_idx = jnp.clip(lane_idx, 0, road.num_lanes[seg] - 1)
        r, arc = radius_at(road, seg, (lane_idx + 0.5) * road.lane_width[seg])
        tightest = jnp.minimum(tightest, jnp.where(arc, r, jnp.inf))
    target, _ = frenet_to_world(road, seg, s, (lane_idx + 0.5) * road.lane_width[seg])
    target_speed = jnp.minimum(target_speed, jnp.sqrt(lateral_accel * tightest))
    kin = ego.kin
    dx, dy = target[0] - kin.x, target[1] - kin.y
    local_y = -dx * jnp.sin(kin.heading) + dy * jnp.cos(kin.heading)
    dist2 = jnp.maximum(dx * dx + dy * dy, 1e-3)
    curvature = 2.0 * local_y / dist2
    steer = jnp.arctan(ego.spec.wheelbase * curvature) / ego.spec.max_steer
    throttle = jnp.clip(0.5 * (target_speed - kin.speed), -1.0, 1.0)
    return jnp.clip(jnp.stack([steer, throttle]), -1.0, 1.0)

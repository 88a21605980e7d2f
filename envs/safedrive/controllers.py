"""Scripted drivers over the env state (for tests, benchmarks and demos; not for learning).

``route_following_action`` is a pure-pursuit lane keeper: it aims at the centre of the ego's
lane ``lookahead`` metres ahead along the route and holds ``target_speed`` with a proportional
throttle. It reads the state directly (road geometry and the ego's Frenet position), so it knows
more than the policy's observation does.
"""
from __future__ import annotations

import jax.numpy as jnp

from envs.safedrive.road import frenet_to_world
from envs.safedrive.types import State


def route_following_action(state: State, target_speed: float = 8.0, lookahead: float = 8.0,
                           lane: int | None = None):
    """(2,) action in [-1, 1] that follows the ego's lane (or ``lane``) at ``target_speed`` m/s."""
    road, ego = state.road, state.ego
    w = road.lane_width[ego.seg]
    current_lane = jnp.clip(jnp.floor(ego.d / w), 0, road.num_lanes[ego.seg] - 1)
    lane_idx = current_lane if lane is None else jnp.asarray(lane, jnp.float32)
    s_ahead = ego.s + lookahead
    last = road.route_length - 1
    next_seg = road.route[jnp.minimum(road.seg_route_pos[ego.seg] + 1, last)]
    past = (s_ahead > road.length[ego.seg]) & (next_seg != ego.seg)
    seg = jnp.where(past, next_seg, ego.seg)
    s = jnp.where(past, s_ahead - road.length[ego.seg], s_ahead)
    target, _ = frenet_to_world(road, seg, s, (lane_idx + 0.5) * road.lane_width[seg])
    kin = ego.kin
    dx, dy = target[0] - kin.x, target[1] - kin.y
    local_y = -dx * jnp.sin(kin.heading) + dy * jnp.cos(kin.heading)
    dist2 = jnp.maximum(dx * dx + dy * dy, 1e-3)
    curvature = 2.0 * local_y / dist2
    steer = jnp.arctan(ego.spec.wheelbase * curvature) / ego.spec.max_steer
    throttle = jnp.clip(0.5 * (target_speed - kin.speed), -1.0, 1.0)
    return jnp.clip(jnp.stack([steer, throttle]), -1.0, 1.0)

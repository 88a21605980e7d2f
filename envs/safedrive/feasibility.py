"""srlnbc's feasibility labels of a state (``metadrive_rules.py`` with its thresholds).

A crash or out-of-road state is infeasible and an arrival feasible outright. Otherwise each rule
says feasible / infeasible / neither, and the state is feasible when every rule says feasible,
infeasible when any rule says infeasible, unlabelled otherwise:

- speed: feasible at or under ``speed_feasible_kmh``, infeasible over ``speed_infeasible_kmh``.
- time to collision (TTC): the constant-velocity time until the ego touches any object, the ego
  and each box as two circles at +-(L/2 - W/2) along its long axis of radius W/sqrt(2), cones and
  triangles as their own circles; feasible when the minimum is over ``ttc_feasible_s``,
  infeasible when it lies in [0, ``ttc_infeasible_s``]. Objects further than the lidar range are
  ignored (srlnbc uses the lidar's broad phase).
- heading: the heading relative to the lane, positive to the left, must lie within a band whose
  side towards the nearer road edge shrinks linearly to 0 as the ego's body nears that edge
  (margin ``dist_to_edge - W/2 - 0.1`` over half the road width); feasible inside the band of
  ``heading_feasible_deg``, infeasible outside the band of ``heading_infeasible_deg``.

Deviation: srlnbc models a barrier as 6 circles of radius 0.6; here every box uses the two-circle
model along its long side.
"""
from __future__ import annotations

import jax.numpy as jnp

from envs.safedrive.types import FEASIBLE, INFEASIBLE, UNLABELLED, Boxes, StaticObjects

TTC_CAP = 1000.0  # seconds


def box_circles(x, y, heading, length, width):
    """Two covering circles of boxes (...): centres x, y of shape (2, ...) and radius (...)."""
    long_is_length = length >= width
    long_half = 0.5 * jnp.maximum(length, width)
    short = jnp.minimum(length, width)
    axis_angle = jnp.where(long_is_length, heading, heading + 0.5 * jnp.pi)
    offset = long_half - 0.5 * short
    ox, oy = offset * jnp.cos(axis_angle), offset * jnp.sin(axis_angle)
    return jnp.stack([x + ox, x - ox]), jnp.stack([y + oy, y - oy]), short / jnp.sqrt(2.0)


def circle_ttc(px, py, vx, vy, radius_sum):
    """Time (s) until two circles touch at constant velocities; 0 when they overlap, inf never.

    ``px, py``: position of the other circle relative to the ego's, ``vx, vy`` its relative
    velocity; all shapes broadcast.
    """
    a = vx * vx + vy * vy
    b = 2.0 * (px * vx + py * vy)
    c = px * px + py * py - radius_sum * radius_sum
    disc = b * b - 4.0 * a * c
    safe_a = jnp.where(a > 1e-9, a, 1.0)
    t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / (2.0 * safe_a)
    hits = (a > 1e-9) & (disc >= 0.0) & (t >= 0.0)
    return jnp.where(c <= 0.0, 0.0, jnp.where(hits, t, jnp.inf))


def min_ttc(ego: Boxes, boxes: Boxes, objects: StaticObjects, max_range):
    """Minimum TTC (s) of the ``ego`` (one box, moving along its heading) against ``boxes``
    (N,) and the objects' circles, capped at ``TTC_CAP`` (nothing approaching) so the state stays
    finite; objects further than ``max_range`` (m) are ignored."""
    ego_xy, ego_heading, ego_speed = ego.xy, ego.heading, ego.speed
    box_xy, box_heading, box_speed = boxes.xy, boxes.heading, boxes.speed
    circle_xy, circle_radius = objects.circle_xy, objects.circle_radius
    ex, ey, er = box_circles(ego_xy[0], ego_xy[1], ego_heading, ego.length, ego.width)  # (2,)
    evx, evy = ego_speed * jnp.cos(ego_heading), ego_speed * jnp.sin(ego_heading)
    bx, by, br = box_circles(box_xy[:, 0], box_xy[:, 1], box_heading, boxes.length, boxes.width)
    bvx, bvy = box_speed * jnp.cos(box_heading), box_speed * jnp.sin(box_heading)
    near_box = boxes.valid & ((box_xy[:, 0] - ego_xy[0]) ** 2 + (box_xy[:, 1] - ego_xy[1]) ** 2
                              <= max_range**2)
    # (ego circle, box circle, K)
    t_box = circle_ttc(bx[None, :, :] - ex[:, None, None], by[None, :, :] - ey[:, None, None],
                       (bvx - evx)[None, None, :], (bvy - evy)[None, None, :], (br + er)[None, None, :])
    t_box = jnp.min(jnp.where(near_box[None, None, :], t_box, jnp.inf), initial=jnp.inf)
    cx, cy = circle_xy[:, 0], circle_xy[:, 1]
    near_circle = objects.circle_valid & ((cx - ego_xy[0]) ** 2 + (cy - ego_xy[1]) ** 2 <= max_range**2)
    t_circle = circle_ttc(cx[None, :] - ex[:, None], cy[None, :] - ey[:, None], -evx, -evy,
                          (circle_radius + er)[None, :])
    t_circle = jnp.min(jnp.where(near_circle[None, :], t_circle, jnp.inf), initial=jnp.inf)
    return jnp.minimum(jnp.minimum(t_box, t_circle), TTC_CAP)


def heading_band(dist_left, dist_right, road_width, ego_width, max_deg):
    """Allowed relative heading (radians) to the left and to the right of the lane direction."""
    half = 0.5 * road_width
    margin_left = jnp.clip((dist_left - 0.5 * ego_width - 0.1) / half, 0.0, 1.0)
    margin_right = jnp.clip((dist_right - 0.5 * ego_width - 0.1) / half, 0.0, 1.0)
    nearer_left = dist_left < dist_right
    max_rad = jnp.radians(max_deg)
    left = jnp.where(nearer_left, max_rad * margin_left, max_rad)
    right = jnp.where(nearer_left, max_rad, max_rad * margin_right)
    return left, right


def label(params, speed, ttc, rel_heading, dist_left, dist_right, road_width, ego_width,
          crash, out_of_road, arrive):
    """int32 label: FEASIBLE (1), UNLABELLED (0) or INFEASIBLE (-1)."""
    speed_kmh = speed * 3.6
    speed_feasible = speed_kmh <= params.speed_feasible_kmh
    speed_infeasible = speed_kmh > params.speed_infeasible_kmh
    ttc_feasible = ttc > params.ttc_feasible_s
    ttc_infeasible = (ttc >= 0.0) & (ttc <= params.ttc_infeasible_s)
    left_f, right_f = heading_band(dist_left, dist_right, road_width, ego_width, params.heading_feasible_deg)
    left_i, right_i = heading_band(dist_left, dist_right, road_width, ego_width, params.heading_infeasible_deg)
    heading_feasible = (rel_heading <= left_f) & (rel_heading >= -right_f)
    heading_infeasible = (rel_heading > left_i) | (rel_heading < -right_i)
    feasible = speed_feasible & ttc_feasible & heading_feasible
    infeasible = speed_infeasible | ttc_infeasible | heading_infeasible
    rules = jnp.where(infeasible, INFEASIBLE, jnp.where(feasible, FEASIBLE, UNLABELLED))
    out = jnp.where(crash | out_of_road, INFEASIBLE, jnp.where(arrive, FEASIBLE, rules))
    return out.astype(jnp.int32)

"""MetaDrive's 49-d ``LidarStateObservation``: 9 ego + 10 navigation + 30 lidar, all in [0, 1].

Ego (``StateObservation``):
  0 distance to the route's left edge / 18 m, clipped    1 distance to the right edge / 18 m
  2 0.5 + 0.5 * sin(lane heading - heading)  (0.5 when aligned; > 0.5 heading to the right)
  3 (v_kmh + 1) / 81                                      4 (steer / 60 + 1) / 2, steer = a0
  5, 6 last action (a + 1) / 2                            7 yaw rate |dpsi| / 0.1 s, clipped
  8 (2 * offset / 4.5 + 1) / 2, offset = lateral distance to the lane centre, + right

Navigation, for each of two checkpoints (the ends of the current and the next route road, at the
road's lateral middle): the ego-frame vector to it clipped to 50 m, as (x_fwd / 50 + 1) / 2 and
(y_left / 50 + 1) / 2 (positive to the left: MetaDrive's recorded observations say so); the road's bend radius / (60 m + road width) (0 if straight); its turn
direction, 1 clockwise (right) / 0 counter-clockwise (left) / 0.5 straight; and
(angle_deg / 135 + 1) / 2 (0.5 if straight).

Lidar: ``envs.safedrive.lidar.lidar_scan`` over traffic, broken-down cars, barriers, cones and
warning triangles (never road edges), distance / range, 1.0 when nothing is hit.

Feature 4 only varies in [0.4917, 0.5083]: MetaDrive divides the steering action by its class
constant 60, and this is kept verbatim.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.safedrive import lidar
from envs.safedrive.road import RoadMap, radius_at, reference_pose
from envs.safedrive.types import Boxes

EDGE_NORM = 18.0  # (MAX_LANE_NUM + 1) * MAX_LANE_WIDTH in MetaDrive
LANE_OFFSET_NORM = 4.5  # MAX_LANE_WIDTH
MAX_STEERING_CONSTANT = 60.0
NAVI_POINT_DIST = 50.0
CURVE_RADIUS_MAX = 60.0
CURVE_ANGLE_MAX_DEG = 135.0
MAX_SPEED_KMH = 80.0


def yaw_rate_feature(heading: jax.Array, prev_heading: jax.Array) -> jax.Array:
    """MetaDrive's unsigned yaw rate arccos(h_t . h_{t-1}) / 0.1, clipped to [0, 1]."""
    cos = jnp.clip(jnp.cos(heading - prev_heading), -1.0, 1.0)
    return jnp.clip(jnp.arccos(cos) / 0.1, 0.0, 1.0)


def ego_features(road: RoadMap, seg, s, d, heading, speed, last_action, prev_heading):
    """The 9 ego features. ``seg``/``s``/``d``: the ego's Frenet position (metres)."""
    width = road.road_width[seg]
    lane_w = road.lane_width[seg]
    left = d
    right = width - left
    _, lane_heading = reference_pose(road, seg, s)
    lane = jnp.clip(jnp.floor(d / lane_w), 0, road.num_lanes[seg] - 1)
    offset = d - (lane + 0.5) * lane_w
    features = jnp.stack([
        left / EDGE_NORM,
        right / EDGE_NORM,
        0.5 + 0.5 * jnp.sin(lane_heading - heading),
        (speed * 3.6 + 1.0) / (MAX_SPEED_KMH + 1.0),
        (last_action[0] / MAX_STEERING_CONSTANT + 1.0) / 2.0,
        (last_action[0] + 1.0) / 2.0,
        (last_action[1] + 1.0) / 2.0,
        yaw_rate_feature(heading, prev_heading),
        (2.0 * offset / LANE_OFFSET_NORM + 1.0) / 2.0,
    ])
    return jnp.clip(features, 0.0, 1.0)


def _checkpoint_features(road: RoadMap, seg, xy, heading):
    end_s = road.length[seg]
    centre_d = 0.5 * road.road_width[seg]
    ref_xy, ref_heading = reference_pose(road, seg, end_s)
    right = jnp.stack([jnp.sin(ref_heading), -jnp.cos(ref_heading)])
    point = ref_xy + centre_d * right
    vec = point - xy
    norm = jnp.sqrt(jnp.sum(vec**2))
    vec = vec * jnp.minimum(1.0, NAVI_POINT_DIST / jnp.maximum(norm, 1e-6))
    fwd = vec[0] * jnp.cos(heading) + vec[1] * jnp.sin(heading)
    side_left = -vec[0] * jnp.sin(heading) + vec[1] * jnp.cos(heading)
    kappa = road.curvature[seg]
    centre_radius, is_arc = radius_at(road, seg, centre_d)
    bend = jnp.where(is_arc, centre_radius / (CURVE_RADIUS_MAX + road.road_width[seg]), 0.0)
    clockwise = jnp.where(is_arc, jnp.where(kappa < 0, 1.0, 0.0), 0.5)
    angle_deg = jnp.degrees(jnp.abs(kappa) * road.length[seg])
    angle = jnp.where(is_arc, (angle_deg / CURVE_ANGLE_MAX_DEG + 1.0) / 2.0, 0.5)
    return jnp.clip(jnp.stack([(fwd / NAVI_POINT_DIST + 1.0) / 2.0,
                               (side_left / NAVI_POINT_DIST + 1.0) / 2.0,
                               bend, clockwise, angle]), 0.0, 1.0)


def navigation_features(road: RoadMap, route_pos, xy, heading):
    """The 10 navigation features (two checkpoints x 5)."""
    last = road.route_length - 1
    seg_now = road.route[jnp.minimum(route_pos, last)]
    seg_next = road.route[jnp.minimum(route_pos + 1, last)]
    return jnp.concatenate([_checkpoint_features(road, seg_now, xy, heading),
                            _checkpoint_features(road, seg_next, xy, heading)])


def all_boxes(traffic, objects) -> Boxes:
    """Every box of the scene (N,), traffic cars first, then broken-down cars and barriers."""
    return Boxes(xy=jnp.concatenate([traffic.xy, objects.box_xy]),
                 heading=jnp.concatenate([traffic.heading, objects.box_heading]),
                 length=jnp.concatenate([traffic.spec.length, objects.box_length]),
                 width=jnp.concatenate([traffic.spec.width, objects.box_width]),
                 speed=jnp.concatenate([traffic.speed, jnp.zeros_like(objects.box_length)]),
                 valid=jnp.concatenate([traffic.valid, objects.box_valid]))


def ego_box(ego) -> Boxes:
    """The ego's own box (an ``EgoState``: its pose, size and speed), scalar fields."""
    kin = ego.kin
    return Boxes(xy=jnp.stack([kin.x, kin.y]), heading=kin.heading, length=ego.spec.length,
                 width=ego.spec.width, speed=kin.speed, valid=jnp.bool_(True))


def lidar_features(xy, heading, boxes: Boxes, objects, num_rays: int, max_range):
    """(num_rays,) lidar over ``boxes`` (from :func:`all_boxes`) and the objects' circles."""
    return lidar.lidar_scan(xy, heading, boxes.xy, boxes.heading, boxes.length, boxes.width,
                            boxes.valid, objects.circle_xy, objects.circle_radius,
                            objects.circle_valid, num_rays=num_rays, max_range=max_range)

"""Roads as a fixed-size table of lane-group segments (straight lines and circular arcs).

Every road segment ("road" in MetaDrive's words: a group of parallel lanes between two nodes) is one
row of ``RoadMap``. A segment is described by its *reference line*, the road's left edge in the
driving direction, with a start point, a start heading, a length and a signed curvature
(``+1/R`` turns left, ``-1/R`` right, ``0`` for a straight line). A point of the road has Frenet
coordinates ``(s, d)``: ``s`` the arc length along the reference line (metres), ``d`` the lateral
distance to the *right* of it (metres). Lane ``j`` (0 = leftmost) has its centre at
``d = (j + 1/2) * lane_width``; the road spans ``0 <= d <= num_lanes * lane_width``.

On an arc the lane at offset ``d`` is ``(1 + curvature * d)`` times as long as the reference line,
so a car moving at speed ``v`` along it advances ``s`` at ``v / (1 + curvature * d)``.

All functions are pure ``jnp`` over one map (vmap for a batch); segment indices are int32 and
padding rows have ``valid == False``. Shapes: ``S`` segment slots, ``L`` route slots.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

LINE_NONE, LINE_BROKEN, LINE_CONTINUOUS = 0, 1, 2
MAX_SUCCESSORS = 3


@struct.dataclass
class RoadMap:
    """One map: S segment rows plus the ego's route through them.

    Attributes:
      start_xy: (S, 2) reference-line start point, world metres.
      start_heading: (S,) reference-line start heading, radians (0 = +x, counter-clockwise).
      length: (S,) reference-line length, metres.
      curvature: (S,) signed curvature 1/m (+ left turn, - right turn, 0 straight).
      num_lanes: (S,) int32 lanes in the segment.
      lane_width: (S,) lane width, metres.
      left_line, right_line: (S,) int32 edge line types (``LINE_*``); a continuous edge ends the
        episode when the ego touches it.
      successors: (S, MAX_SUCCESSORS) int32 following segments, -1 padded.
      block: (S,) int32 index of the block the segment belongs to (0 = the first block).
      block_s0: (S,) offset of the segment's start along its block, metres (reference line).
      valid: (S,) bool, False for padding rows.
      route: (L,) int32 segment ids from the spawn segment to the destination, -1 padded.
      route_length: () int32 number of valid route entries.
      route_s0: (L,) distance from the start of the route to the start of each route segment.
      seg_route_pos: (S,) int32 position of each segment in the route, -1 if off route.
      block_kind: (NB,) int32 block type code (see ``envs.safedrive.generator.BLOCK_*``), -1 pad.
      block_first_seg, block_last_seg: (NB,) int32 first and last segment of each block.
      block_length: (NB,) reference-line length of each block, metres.
    """

    start_xy: jax.Array
    start_heading: jax.Array
    length: jax.Array
    curvature: jax.Array
    num_lanes: jax.Array
    lane_width: jax.Array
    left_line: jax.Array
    right_line: jax.Array
    successors: jax.Array
    block: jax.Array
    block_s0: jax.Array
    valid: jax.Array
    route: jax.Array
    route_length: jax.Array
    route_s0: jax.Array
    seg_route_pos: jax.Array
    block_kind: jax.Array
    block_first_seg: jax.Array
    block_last_seg: jax.Array
    block_length: jax.Array

    @property
    def num_segments(self) -> int:
        return self.length.shape[-1]

    @property
    def road_width(self) -> jax.Array:
        """(S,) total width of each segment, metres."""
        return self.num_lanes * self.lane_width


def _left_normal(heading: jax.Array) -> jax.Array:
    return jnp.stack([-jnp.sin(heading), jnp.cos(heading)], axis=-1)


def reference_pose(road: RoadMap, seg: jax.Array, s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Point and heading of the reference line of segment ``seg`` at arc length ``s``.

    Args: ``seg`` int (...), ``s`` (...) metres (may lie outside [0, length]: extrapolated).
    Returns: ``xy`` (..., 2) metres and ``heading`` (...) radians.
    """
    p0 = road.start_xy[seg]
    psi0 = road.start_heading[seg]
    kappa = road.curvature[seg]
    heading = psi0 + kappa * s
    # Chord of an arc of angle kappa*s: length s*sinc(kappa*s/2), direction psi0 + kappa*s/2.
    half = 0.5 * kappa * s
    chord = s * jnp.sinc(half / jnp.pi)
    mid = psi0 + half
    xy = p0 + chord[..., None] * jnp.stack([jnp.cos(mid), jnp.sin(mid)], axis=-1)
    return xy, heading


def frenet_to_world(road: RoadMap, seg: jax.Array, s: jax.Array, d: jax.Array):
    """World point and road heading at Frenet ``(s, d)`` of segment ``seg``.

    Returns ``xy`` (..., 2) metres and the heading (...) of the lane direction there, radians.
    """
    xy, heading = reference_pose(road, seg, s)
    return xy - d[..., None] * _left_normal(heading), heading


def _frenet(p0, psi0, kappa, xy):
    """Frenet ``(s, d)`` of points ``xy`` (..., 2) against reference lines given row-wise.

    ``p0`` (..., 2), ``psi0`` (...), ``kappa`` (...) broadcast with ``xy``.
    """
    rel = xy - p0
    cos0, sin0 = jnp.cos(psi0), jnp.sin(psi0)
    along = rel[..., 0] * cos0 + rel[..., 1] * sin0
    left = -rel[..., 0] * sin0 + rel[..., 1] * cos0
    # Arc: the centre lies at 1/kappa along the left normal of the start point.
    is_arc = jnp.abs(kappa) > 1e-9
    safe_kappa = jnp.where(is_arc, kappa, 1.0)
    rho = 1.0 / safe_kappa
    # The point relative to the centre, in the start frame.
    cx, cy = along, left - rho
    radius = jnp.sqrt(cx**2 + cy**2)
    # Angle swept from the start point, which sits at -pi/2*sign(kappa) seen from the centre.
    sign = jnp.sign(safe_kappa)
    swept = jnp.arctan2(cx, -sign * cy)
    s_arc = swept * jnp.abs(rho)
    d_arc = sign * (radius - jnp.abs(rho))
    return jnp.where(is_arc, s_arc, along), jnp.where(is_arc, d_arc, -left)


def world_to_frenet(road: RoadMap, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Frenet coordinates of one point against every segment of the map.

    Args: ``xy`` (2,) metres.
    Returns: ``s`` (S,) and ``d`` (S,) metres. On an arc, ``s`` is measured along the arc from
    its start and lies in ``[-pi*R, pi*R)``; ``d`` is positive to the right of the reference line.
    """
    return _frenet(road.start_xy, road.start_heading, road.curvature, xy[None, :])


def frenet_on_segment(road: RoadMap, seg: jax.Array, xy: jax.Array):
    """Frenet ``(s, d)`` of points ``xy`` (..., 2) on the segments ``seg`` (...)."""
    return _frenet(road.start_xy[seg], road.start_heading[seg], road.curvature[seg], xy)


@struct.dataclass
class Localization:
    """Where a point is on the map.

    Attributes:
      seg: () int32 the chosen segment (the route segment ``hint`` or the one after it when the
        point lies on it, else the nearest valid segment containing the point).
      s, d: () Frenet coordinates on ``seg``, metres.
      on_road: () bool, the point lies within ``0 <= s <= length`` and ``0 <= d <= road width``
        of some valid segment.
    """

    seg: jax.Array
    s: jax.Array
    d: jax.Array
    on_road: jax.Array


def localize(road: RoadMap, xy: jax.Array, preferred: jax.Array) -> Localization:
    """Locate a point, preferring the segments in ``preferred`` (in order) when they contain it.

    Args:
      xy: (2,) metres.
      preferred: (P,) int32 segment ids to try first (e.g. the ego's current and next route
        segments), -1 entries ignored.
    """
    s_all, d_all = world_to_frenet(road, xy)
    inside = (
        road.valid
        & (s_all >= 0.0)
        & (s_all <= road.length)
        & (d_all >= 0.0)
        & (d_all <= road.road_width)
    )
    num_seg = road.num_segments
    # Rank: preferred segments first (in order), then any other containing segment.
    rank = jnp.full((num_seg,), preferred.shape[0], dtype=jnp.int32)
    for i in range(preferred.shape[0] - 1, -1, -1):
        hit = (jnp.arange(num_seg) == preferred[i]) & (preferred[i] >= 0)
        rank = jnp.where(hit, i, rank)
    score = jnp.where(inside, rank, preferred.shape[0] + 1)
    seg_inside = jnp.argmin(score)
    on_road = jnp.any(inside)
    # Off road: keep the first preferred segment so (s, d) still say where the point lies.
    fallback = jnp.where(preferred[0] >= 0, preferred[0], 0)
    seg = jnp.where(on_road, seg_inside, fallback).astype(jnp.int32)
    return Localization(seg=seg, s=s_all[seg], d=d_all[seg], on_road=on_road)


def lane_length(road: RoadMap, seg: jax.Array, d: jax.Array) -> jax.Array:
    """Length (metres) of the path at lateral offset ``d`` along segment ``seg``."""
    return road.length[seg] * (1.0 + road.curvature[seg] * d)

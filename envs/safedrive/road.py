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

Lane connections. A segment has up to ``MAX_SUCCESSORS`` successors, and lane ``j`` of segment
``i`` continues into lane ``j + succ_lane_offset[i, k]`` of ``successors[i, k]`` when that lane
exists (``0 <= j + offset < num_lanes[successors[i, k]]``); otherwise the lane has no continuation
into that successor. A lane with no continuation into any successor ends there (the acceleration
lane of an in-ramp, any lane at a map end): traffic must leave it first (MetaDrive's forced lane
change) or leave the map. The end of lane ``j``'s centre line coincides with the start of the
connected lane's centre line (position and heading), so the successor's reference line starts
``offset * lane_width`` to the left of the segment's end. ``predecessors``/``pred_lane_offset`` are
the same relation read backwards. Examples: a chain road (offset 0); a ramp's single lane joining
an in-ramp's acceleration road as its rightmost lane ``n`` (offset ``n``); the deceleration lane
``n`` of an out-ramp leaving as lane 0 of the ramp (offset ``-n``); every lane of an intersection
approach into each of its three turn connectors (offset 0).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.safedrive import fastmath

LINE_NONE, LINE_BROKEN, LINE_CONTINUOUS = 0, 1, 2
MAX_SUCCESSORS = 3
MAX_PREDECESSORS = 3
#: Segment kinds (``RoadMap.seg_kind``): padding, an ordinary road, a single-lane ramp, a connector
#: inside an intersection (overlaps the other connectors), a roundabout entry/ring/exit bend.
SEG_PAD, SEG_ROAD, SEG_RAMP, SEG_CONNECTOR, SEG_ROUNDABOUT = -1, 0, 1, 2, 3
#: ``block_s0`` of a segment that is not on its block's route path (it is never selected by a
#: "segment at distance s into the block" lookup).
OFF_ROUTE_BLOCK_S0 = 1.0e9
#: ``RoadMap.junction_clear`` of two junction lanes whose paths never meet.
NO_CONFLICT = -1.0e9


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
      successors: (S, MAX_SUCCESSORS) int32 following segments, -1 padded. For a route segment
        (other than the last) successor 0 is the next route segment.
      block: (S,) int32 index of the block the segment belongs to (0 = the first block).
      block_s0: (S,) offset of the segment's start along its block's route path, metres
        (reference line); ``OFF_ROUTE_BLOCK_S0`` for a segment off that path (a junction's other
        arms and turns, a ramp's own lanes).
      valid: (S,) bool, False for padding rows.
      route: (L,) int32 segment ids from the spawn segment to the destination, -1 padded.
      route_length: () int32 number of valid route entries.
      route_s0: (L,) distance from the start of the route to the start of each route segment.
      seg_route_pos: (S,) int32 position of each segment in the route, -1 if off route.
      block_kind: (NB,) int32 block type code (see ``envs.safedrive.generator.BLOCK_*``), -1 pad.
      block_first_seg, block_last_seg: (NB,) int32 first and last route segment of each block
        (the segment entering the block and the socket the route leaves it by). A block's rows
        are the contiguous ids from ``block_first_seg``: its route path first, in route order,
        then its other segments.
      block_length: (NB,) reference-line length of each block's route path, metres.

    Fields added for MetaDrive's full block vocabulary (all maps have them; a hand-built map may
    leave them out and gets the chain-map values below):
      succ_lane_offset: (S, MAX_SUCCESSORS) int32 lane offset into each successor (see the module
        docstring); 0 on a chain map.
      predecessors, pred_lane_offset: (S, MAX_PREDECESSORS) int32: the preceding segments (-1
        padded; the route predecessor first) and the offset such that lane ``j`` comes from lane
        ``j + pred_lane_offset`` of the predecessor.
      inner_line: (S,) int32 type of the lines between the segment's lanes (``LINE_BROKEN`` on
        roads, ``LINE_NONE`` inside junctions); edges are ``left_line``/``right_line``.
      seg_kind: (S,) int32 ``SEG_*``.
      spawnable: (S,) bool, MetaDrive's traffic spawn roads: every segment of a block after the
        first, except at roundabouts (the approach roads of unused exits and the ring arcs) and
        intersections (the approach roads of unused exits).
      block_sockets: (NB, MAX_SUCCESSORS) int32 each block's exit segments in MetaDrive's socket
        order (right, straight, left exit at junctions), -1 padded.
      block_accident_segs: (NB, 2) int32 the two roads MetaDrive's accident scenes may use
        (``road_1``, ``road_2`` of ``TrafficObjectManager``) on Straight, Curve, InRamp and
        OutRamp blocks, -1 elsewhere. On an out-ramp ``road_1`` is MetaDrive's deceleration road,
        whose first ``lane_width`` metres are the row before the one given here.
      junction_first: (S,) int32 id of lane 0 of each junction segment (intersection connector,
        roundabout part) among the map's junction lanes (lane ``l`` has id ``first + l``); -1 on
        other segments.
      stray_lines: (P, 2, 2) float32 world start and end points (metres) of the continuous lines
        MetaDrive 0.4.3 misplaces on ramp blocks (``blocks.ramp_stray_lines``); touching one ends
        the episode as out of road when ``EnvConfig.stray_lines`` is on. stray_line_valid: (P,)
        bool. A chain map has none.
      junction_clear: (J, J) float32 for junction lanes b, a: the arc length on b's segment
        (reference metres) past which a car's rear on b no longer stands in a's path;
        ``NO_CONFLICT`` where the lanes never come close (see ``envs.safedrive.junctions``).
        In a map viewed in place in its bank (``envs.safedrive.types.road_view``) this is the
        bank's whole (M, J, J) table and ``junction_row`` () the map's index in it; read it
        through ``junction_clear_at``.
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
    succ_lane_offset: jax.Array = None
    predecessors: jax.Array = None
    pred_lane_offset: jax.Array = None
    inner_line: jax.Array = None
    seg_kind: jax.Array = None
    spawnable: jax.Array = None
    block_sockets: jax.Array = None
    block_accident_segs: jax.Array = None
    junction_first: jax.Array = None
    stray_lines: jax.Array = None
    stray_line_valid: jax.Array = None
    junction_clear: jax.Array = None
    junction_row: jax.Array = None

    def __post_init__(self):
        # Hand-built maps (tests, tools) may omit the new fields: give them chain-map values.
        if not hasattr(self.successors, "shape"):
            return  # a pytree of placeholders, not arrays
        if all(getattr(self, name) is not None for name in _CHAIN_DEFAULTED):
            return
        for name, value in _chain_defaults(self).items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)

    @property
    def num_segments(self) -> int:
        return self.length.shape[-1]

    @property
    def road_width(self) -> jax.Array:
        """(S,) total width of each segment, metres."""
        return self.num_lanes * self.lane_width


_CHAIN_DEFAULTED = ("succ_lane_offset", "predecessors", "pred_lane_offset", "inner_line",
                    "seg_kind", "spawnable", "block_sockets", "block_accident_segs",
                    "junction_first", "stray_lines", "stray_line_valid", "junction_clear")


def single_segment_road(x0, y0, psi0, length, kappa, lanes=3, width=3.5) -> RoadMap:
    """A ``RoadMap`` of one valid segment (start ``(x0, y0)`` m, heading ``psi0`` rad, ``length``
    m, curvature ``kappa`` 1/m, ``lanes`` lanes of ``width`` m) and one padding row: the
    smallest road for tests and probes of one stretch of lane."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    i = lambda v: jnp.asarray(v, jnp.int32)  # noqa: E731
    return RoadMap(
        start_xy=f([[x0, y0], [0.0, 0.0]]), start_heading=f([psi0, 0.0]), length=f([length, 0.0]),
        curvature=f([kappa, 0.0]), num_lanes=i([lanes, 0]), lane_width=f([width, width]),
        left_line=i([2, 0]), right_line=i([2, 0]), successors=i(-np.ones((2, 3))),
        block=i([0, -1]), block_s0=f([0.0, 0.0]), valid=jnp.array([True, False]),
        route=i([0, -1]), route_length=i(1), route_s0=f([0.0, 0.0]), seg_route_pos=i([0, -1]),
        block_kind=i([0, -1]), block_first_seg=i([0, 0]), block_last_seg=i([0, 0]),
        block_length=f([length, 0.0]))


def junction_clear_at(road: RoadMap, lane_b: jax.Array, lane_a: jax.Array) -> jax.Array:
    """``junction_clear[lane_b, lane_a]`` (shapes broadcast) of one map, whether the map holds
    its own (J, J) table or views its bank's (M, J, J) one (``junction_row``)."""
    if road.junction_clear.ndim == 3:
        return road.junction_clear[road.junction_row, lane_b, lane_a]
    return road.junction_clear[lane_b, lane_a]


def _chain_defaults(road: RoadMap) -> dict:
    """Values of the optional fields implied by the original ones (chain-map semantics)."""
    succ = jnp.asarray(road.successors)
    valid = jnp.asarray(road.valid)
    num_seg, k = succ.shape[-2], succ.shape[-1]
    out = {}
    out["succ_lane_offset"] = jnp.zeros_like(succ)
    # Predecessors: invert the successor table (first MAX_PREDECESSORS sources, by id).
    flat = succ.reshape(succ.shape[:-2] + (num_seg * k,))
    src = jnp.repeat(jnp.arange(num_seg, dtype=succ.dtype), k)
    match = flat[..., None, :] == jnp.arange(num_seg, dtype=succ.dtype)[:, None]
    order = jnp.argsort(~match, axis=-1, stable=True)[..., :MAX_PREDECESSORS]
    has = jnp.take_along_axis(match, order, axis=-1)
    out["predecessors"] = jnp.where(has, src[order], -1).astype(succ.dtype)
    out["pred_lane_offset"] = jnp.zeros_like(out["predecessors"])
    out["inner_line"] = jnp.where(valid, LINE_BROKEN, LINE_NONE).astype(jnp.int32)
    out["seg_kind"] = jnp.where(valid, SEG_ROAD, SEG_PAD).astype(jnp.int32)
    out["spawnable"] = valid & (jnp.asarray(road.block) >= 1)
    kind = jnp.asarray(road.block_kind)
    first_socket = jnp.where(kind >= 0, jnp.asarray(road.block_last_seg), -1)[..., None]
    pad = jnp.full(kind.shape + (MAX_SUCCESSORS - 1,), -1, first_socket.dtype)
    out["block_sockets"] = jnp.concatenate([first_socket, pad], axis=-1).astype(jnp.int32)
    # MetaDrive's accident roads (block kinds 1 = Straight, 2 = Curve): a Straight's road; a
    # Curve's bend and the straight after it.
    first, last = jnp.asarray(road.block_first_seg), jnp.asarray(road.block_last_seg)
    road_1 = jnp.where((kind == 1) | (kind == 2), first, -1)
    road_2 = jnp.where((kind == 2) & (last != first), last, -1)
    out["block_accident_segs"] = jnp.stack([road_1, road_2], axis=-1).astype(jnp.int32)
    out["junction_first"] = jnp.full(valid.shape, -1, jnp.int32)
    out["stray_lines"] = jnp.zeros(valid.shape[:-1] + (1, 2, 2), jnp.float32)
    out["stray_line_valid"] = jnp.zeros(valid.shape[:-1] + (1,), bool)
    out["junction_clear"] = jnp.full(valid.shape[:-1] + (1, 1), NO_CONFLICT, jnp.float32)
    return out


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
    swept = fastmath.atan2(cx, -sign * cy)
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


def localize(road: RoadMap, xy: jax.Array, preferred: jax.Array, frenet=None) -> Localization:
    """Locate a point, preferring the segments in ``preferred`` (in order) when they contain it.

    Args:
      xy: (2,) metres.
      preferred: (P,) int32 segment ids to try first (e.g. the ego's current and next route
        segments), -1 entries ignored.
      frenet: the point's ``world_to_frenet`` (s, d), (S,) each, where the caller has it already.
    """
    s_all, d_all = world_to_frenet(road, xy) if frenet is None else frenet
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
    # The first segment of the lowest score (two min-reductions: cheaper than an argmin on CPU).
    seg_inside = jnp.min(jnp.where(score == jnp.min(score), jnp.arange(num_seg), num_seg))
    on_road = jnp.any(inside)
    # Off road: keep the first preferred segment so (s, d) still say where the point lies.
    fallback = jnp.where(preferred[0] >= 0, preferred[0], 0)
    seg = jnp.where(on_road, seg_inside, fallback).astype(jnp.int32)
    return Localization(seg=seg, s=s_all[seg], d=d_all[seg], on_road=on_road)


def radius_at(road: RoadMap, seg: jax.Array, d: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Radius (metres) of the path at lateral offset ``d`` on ``seg``, and whether ``seg`` is an
    arc (the radius is 1 on straight segments). The reference line's signed radius is 1/kappa and
    the path lies ``d`` to its right, so its radius is ``|1/kappa + d|``."""
    kappa = road.curvature[seg]
    is_arc = jnp.abs(kappa) > 1e-9
    return jnp.where(is_arc, jnp.abs(1.0 / jnp.where(is_arc, kappa, 1.0) + d), 1.0), is_arc


def lane_length(road: RoadMap, seg: jax.Array, d: jax.Array) -> jax.Array:
    """Length (metres) of the path at lateral offset ``d`` along segment ``seg``."""
    return road.length[seg] * (1.0 + road.curvature[seg] * d)


def lane_successors(road: RoadMap, seg: jax.Array, lane: jax.Array):
    """Where lane ``lane`` of segment ``seg`` continues.

    Args: ``seg``, ``lane`` int (...).
    Returns: ``(segs, lanes)`` int32 (..., MAX_SUCCESSORS): the successor segments and the lane
    in each; both -1 where the lane has no continuation into that successor.
    """
    succ = road.successors[seg]
    target = lane[..., None] + road.succ_lane_offset[seg]
    ok = (succ >= 0) & (target >= 0) & (target < road.num_lanes[jnp.maximum(succ, 0)])
    return jnp.where(ok, succ, -1).astype(jnp.int32), jnp.where(ok, target, -1).astype(jnp.int32)


def lane_predecessors(road: RoadMap, seg: jax.Array, lane: jax.Array):
    """Where lane ``lane`` of segment ``seg`` comes from: ``(segs, lanes)`` int32
    (..., MAX_PREDECESSORS), -1 where none."""
    pred = road.predecessors[seg]
    source = lane[..., None] + road.pred_lane_offset[seg]
    ok = (pred >= 0) & (source >= 0) & (source < road.num_lanes[jnp.maximum(pred, 0)])
    return jnp.where(ok, pred, -1).astype(jnp.int32), jnp.where(ok, source, -1).astype(jnp.int32)


def lane_ends(road: RoadMap, seg: jax.Array, lane: jax.Array) -> jax.Array:
    """True where lane ``lane`` of ``seg`` continues into no successor (a merge lane's end or a
    map end)."""
    segs, _ = lane_successors(road, seg, lane)
    return jnp.all(segs < 0, axis=-1)

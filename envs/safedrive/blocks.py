"""MetaDrive's PG blocks as groups of lane-group segments (host-side numpy, float64).

Each block (Straight, Curve, InRamp, OutRamp, Roundabout, X and T intersections) is built from the
socket of the block before it and returns its ``Segment`` rows (the rows of
``envs.safedrive.road.RoadMap``), lane connections, sockets and routes, with MetaDrive's geometry,
parameter ranges and lane lines. Only the ego's driving direction is a segment; the opposite
carriageway is reserved for overlap checks. Each block's geometry in full: ``docs/simulator.md``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from envs.safedrive.road import (LINE_BROKEN, LINE_CONTINUOUS, LINE_NONE, SEG_CONNECTOR, SEG_RAMP,
                                 SEG_ROAD, SEG_ROUNDABOUT)

# Block kinds (RoadMap.block_kind). The first three are the original generator's codes.
BLOCK_FIRST, BLOCK_STRAIGHT, BLOCK_CURVE = 0, 1, 2
BLOCK_IN_RAMP, BLOCK_OUT_RAMP, BLOCK_ROUNDABOUT = 3, 4, 5
BLOCK_INTERSECTION, BLOCK_T_INTERSECTION = 6, 7
#: MetaDrive block IDs (``PGBlock.ID``) of each kind, for block sequences such as ``"SrS"``.
BLOCK_IDS = {BLOCK_FIRST: "I", BLOCK_STRAIGHT: "S", BLOCK_CURVE: "C", BLOCK_IN_RAMP: "r",
             BLOCK_OUT_RAMP: "R", BLOCK_ROUNDABOUT: "O", BLOCK_INTERSECTION: "X",
             BLOCK_T_INTERSECTION: "T"}
KIND_OF_ID = {v: k for k, v in BLOCK_IDS.items()}

# MetaDrive constants.
FIRST_ENTRANCE_LENGTH = 10.0
FIRST_EXIT_LENGTH = 50.0
STRAIGHT_LENGTH = (40.0, 80.0)
CURVE_RADIUS = (25.0, 60.0)
CURVE_ANGLE_DEG = (45.0, 135.0)
RAMP_RADIUS = 40.0
RAMP_ANGLE_DEG = 10.0
RAMP_CONNECT_LENGTH = 20.0
RAMP_LENGTH = 15.0
IN_RAMP_EXTRA = 10.0
IN_RAMP_SOCKET_LENGTH = 20.0
OUT_RAMP_EXTRA = 15.0
RAMP_PART_LENGTH = (20.0, 40.0)  # acceleration / deceleration part
ROUNDABOUT_EXIT_RADIUS = (5.0, 15.0)
ROUNDABOUT_INNER_RADIUS = (15.0, 45.0)
ROUNDABOUT_ANGLE_DEG = 60.0
JUNCTION_EXIT_LENGTH = 35.0
INTERSECTION_RADIUS = 10.0
T_TYPES = (0, 1, 2)  # the missing arm: right, straight, left
#: Smallest centre radius allowed for the reference line of a left curve (lane counts and widths
#: beyond MetaDrive's make its smallest radii degenerate; a curve is widened to keep this).
MIN_REFERENCE_RADIUS = 2.0

# Arms of a junction, MetaDrive's part order: 0 right, 1 straight, 2 left, 3 back (the entry).
ARM_RIGHT, ARM_STRAIGHT, ARM_LEFT, ARM_BACK = 0, 1, 2, 3


@dataclasses.dataclass
class Segment:
    """One lane-group segment (a row of ``RoadMap``), float64.

    ``reserve_left`` is the width (metres) of the unrepresented opposite carriageway left of the
    reference line, which overlap checks treat as road surface.
    """

    xy: np.ndarray
    heading: float
    length: float
    curvature: float
    lanes: int
    width: float
    left: int = LINE_CONTINUOUS
    right: int = LINE_CONTINUOUS
    inner: int = LINE_BROKEN
    kind: int = SEG_ROAD
    reserve_left: float = 0.0
    spawn: bool = True
    name: str = ""

    def pose(self, s: float, d: float = 0.0) -> tuple[np.ndarray, float]:
        """World point and heading at Frenet ``(s, d)`` (``d`` to the right)."""
        xy, heading = advance(self.xy, self.heading, s, self.curvature)
        return xy + d * right_normal(heading), heading

    def end(self) -> tuple[np.ndarray, float]:
        return self.pose(self.length)


@dataclasses.dataclass
class Block:
    """A block's segments (local ids are list positions) and topology.

    Attributes:
      kind: ``BLOCK_*``.
      segments: the rows.
      edges: ``(from, to, lane_offset)``: lane j of ``from`` continues into lane ``j + offset`` of
        ``to`` (when that lane exists).
      entries: segments that start at the parent's socket (lane offset 0).
      sockets: exit segments the next block can attach to, MetaDrive's socket order.
      paths: for each socket, the route (local ids) from an entry to it.
      socket_incoming: for each socket, the approach road of that arm (-1 if none); it is no spawn
        road once a block attaches there (MetaDrive's ``get_socket``).
      accident: MetaDrive's ``road_1`` / ``road_2`` of accident scenes (-1: none).
      params: the sampled parameters.
    """

    kind: int
    segments: list
    edges: list
    entries: list
    sockets: list
    paths: list
    socket_incoming: list
    accident: tuple = (-1, -1)
    params: dict = dataclasses.field(default_factory=dict)


# --------------------------------------------------------------------------------- geometry
def right_normal(heading: float) -> np.ndarray:
    return np.array([math.sin(heading), -math.cos(heading)])


def advance(xy, heading: float, s: float, curvature: float) -> tuple[np.ndarray, float]:
    """Point and heading ``s`` metres along a line/arc from ``(xy, heading)``, float64."""
    xy = np.asarray(xy, np.float64)
    if abs(curvature) < 1e-12:
        return xy + s * np.array([math.cos(heading), math.sin(heading)]), heading
    rho = 1.0 / curvature
    centre = xy + rho * np.array([-math.sin(heading), math.cos(heading)])
    h = heading + curvature * s
    return centre + rho * np.array([math.sin(h), -math.cos(h)]), h


def lane_curvature(lane_radius: float, d: float) -> float:
    """Reference-line curvature of a segment whose lane at offset ``d`` has centre radius
    ``lane_radius`` (signed: + left turn, - right turn)."""
    return 1.0 / (lane_radius - d)


def straight(xy, heading, length, lanes, width, **kw) -> Segment:
    return Segment(np.asarray(xy, np.float64), float(heading), float(length), 0.0, lanes, width, **kw)


def bend(xy, heading, lanes, width, lane, lane_radius, angle, **kw) -> Segment:
    """An arc turning by ``angle`` (radians, > 0) whose lane ``lane`` has centre radius
    ``lane_radius`` (signed: + left, - right)."""
    kappa = lane_curvature(lane_radius, (lane + 0.5) * width)
    return Segment(np.asarray(xy, np.float64), float(heading), float(angle / abs(kappa)), float(kappa),
                   lanes, width, **kw)


def _uniform(rng, value, default_range):
    """A parameter: a fixed value, a (lo, hi) range, or None for MetaDrive's range."""
    if value is None:
        value = default_range
    if isinstance(value, (tuple, list)):
        return float(rng.uniform(*value))
    return float(value)


def _choice(rng, value, options):
    if value is None:
        return int(options[rng.integers(len(options))])
    if isinstance(value, (tuple, list)):
        return int(value[rng.integers(len(value))])
    return int(value)


# ----------------------------------------------------------------------------------- blocks
def build_first(lanes: int, width: float) -> Block:
    """MetaDrive's FirstPGBlock: a 10 m entrance road and a 40 m road from the origin along +x."""
    reserve = lanes * width
    a = straight((0.0, 0.0), 0.0, FIRST_ENTRANCE_LENGTH, lanes, width, reserve_left=reserve,
                 spawn=False, name="entrance")
    b = straight(a.end()[0], 0.0, FIRST_EXIT_LENGTH - FIRST_ENTRANCE_LENGTH, lanes, width,
                 reserve_left=reserve, spawn=False, name="exit")
    return Block(BLOCK_FIRST, [a, b], [(0, 1, 0)], [], [1], [[0, 1]], [-1])


def build_straight(rng, pose, lanes, width, length=None) -> Block:
    length = _uniform(rng, length, STRAIGHT_LENGTH)
    seg = straight(pose[0], pose[1], length, lanes, width, reserve_left=lanes * width, name="road")
    return Block(BLOCK_STRAIGHT, [seg], [], [0], [0], [[0]], [-1], (0, -1), dict(length=length))


def build_curve(rng, pose, lanes, width, length=None, radius=None, angle=None, direction=None) -> Block:
    """``direction`` 0 = left (MetaDrive's ``dir`` 0, counter-clockwise), 1 = right; ``radius`` is
    the rightmost lane's centre radius, ``angle`` in degrees."""
    length = _uniform(rng, length, STRAIGHT_LENGTH)
    radius = _uniform(rng, radius, CURVE_RADIUS)
    angle = _uniform(rng, angle, CURVE_ANGLE_DEG)
    direction = _choice(rng, direction, (0, 1))
    d_right = (lanes - 0.5) * width
    if direction == 0:
        radius = max(radius, d_right + MIN_REFERENCE_RADIUS)
    lane_radius = radius if direction == 0 else -radius
    reserve = lanes * width
    arc = bend(pose[0], pose[1], lanes, width, lanes - 1, lane_radius, math.radians(angle),
               reserve_left=reserve, name="arc")
    end_xy, end_h = arc.end()
    road = straight(end_xy, end_h, length, lanes, width, reserve_left=reserve, name="road")
    return Block(BLOCK_CURVE, [arc, road], [(0, 1, 0)], [0], [1], [[0, 1]], [-1], (0, 1),
                 dict(length=length, radius=radius, angle=angle, direction=direction))


def _ramp_offsets():
    a = math.radians(RAMP_ANGLE_DEG)
    longitude = 2.0 * RAMP_RADIUS * math.sin(a) + RAMP_CONNECT_LENGTH * math.cos(a) + RAMP_LENGTH
    lateral = 2.0 * RAMP_RADIUS * (1.0 - math.cos(a)) + RAMP_CONNECT_LENGTH * math.sin(a)
    return a, longitude, lateral


def build_in_ramp(rng, pose, lanes, width, length=None) -> Block:
    """``length``: the acceleration part, U(20, 40)."""
    acc = _uniform(rng, length, RAMP_PART_LENGTH)
    a, longitude, lateral = _ramp_offsets()
    n, w = lanes, width
    reserve = n * w
    extend = straight(pose[0], pose[1], longitude + IN_RAMP_EXTRA, n, w, reserve_left=reserve,
                      name="extend")
    acc_road = straight(extend.end()[0], pose[1], acc, n + 1, w, reserve_left=reserve, name="acc")
    taper = straight(acc_road.end()[0], pose[1], w, n, w, right=LINE_BROKEN, reserve_left=reserve,
                     name="taper")
    sock = straight(taper.end()[0], pose[1], IN_RAMP_SOCKET_LENGTH, n, w, reserve_left=reserve,
                    name="socket")
    ramp_kw = dict(kind=SEG_RAMP, inner=LINE_NONE)
    r0_xy, _ = extend.pose(IN_RAMP_EXTRA, n * w + lateral)
    r0 = straight(r0_xy, pose[1], RAMP_LENGTH, 1, w, name="ramp", **ramp_kw)
    xy, h = r0.end()
    r1 = bend(xy, h, 1, w, 0, RAMP_RADIUS, a, name="ramp_bend1", **ramp_kw)
    xy, h = r1.end()
    r2 = straight(xy, h, RAMP_CONNECT_LENGTH, 1, w, name="ramp_connect", **ramp_kw)
    xy, h = r2.end()
    r3 = bend(xy, h, 1, w, 0, -RAMP_RADIUS, a, name="ramp_bend2", **ramp_kw)
    segs = [extend, acc_road, taper, sock, r0, r1, r2, r3]
    edges = [(0, 1, 0), (1, 2, 0), (2, 3, 0), (4, 5, 0), (5, 6, 0), (6, 7, 0), (7, 1, n)]
    return Block(BLOCK_IN_RAMP, segs, edges, [0], [3], [[0, 1, 2, 3]], [-1], (0, 1),
                 dict(length=acc))


def build_out_ramp(rng, pose, lanes, width, length=None) -> Block:
    """``length``: the deceleration part, U(20, 40)."""
    dec = _uniform(rng, length, RAMP_PART_LENGTH)
    a, longitude, _ = _ramp_offsets()
    n, w = lanes, width
    reserve = n * w
    taper = straight(pose[0], pose[1], w, n, w, right=LINE_BROKEN, reserve_left=reserve, name="taper")
    dec_road = straight(taper.end()[0], pose[1], dec, n + 1, w, reserve_left=reserve, name="dec")
    sock = straight(dec_road.end()[0], pose[1], longitude + OUT_RAMP_EXTRA, n, w, reserve_left=reserve,
                    name="socket")
    ramp_kw = dict(kind=SEG_RAMP, inner=LINE_NONE)
    xy, h = dec_road.pose(dec, n * w)
    r1 = bend(xy, h, 1, w, 0, -RAMP_RADIUS, a, name="ramp_bend1", **ramp_kw)
    xy, h = r1.end()
    r2 = straight(xy, h, RAMP_CONNECT_LENGTH, 1, w, name="ramp_connect", **ramp_kw)
    xy, h = r2.end()
    r3 = bend(xy, h, 1, w, 0, RAMP_RADIUS, a, name="ramp_bend2", **ramp_kw)
    xy, h = r3.end()
    r4 = straight(xy, h, RAMP_LENGTH, 1, w, name="ramp", **ramp_kw)
    segs = [taper, dec_road, sock, r1, r2, r3, r4]
    edges = [(0, 1, 0), (1, 2, 0), (1, 3, -n), (3, 4, 0), (4, 5, 0), (5, 6, 0)]
    return Block(BLOCK_OUT_RAMP, segs, edges, [0], [2], [[0, 1, 2]], [-1], (1, 2),
                 dict(length=dec))


#: MetaDrive's ``Parameter.extension_length`` of ramp blocks (``RAMP_PARAMETER``), metres.
RAMP_EXTENSION_LENGTH = (20.0, 40.0)


def ramp_stray_lines(kind: int, start_xy, start_heading: float, width: float, length: float,
                     extension_length: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The continuous lines MetaDrive 0.4.3 builds on a ramp block away from its lanes.

    MetaDrive's ramps add a "decoration" lane (``create_extension``: the taper where the extra
    lane opens or closes) whose end is its start plus ``[extension_length, 0]``: it runs along
    world +x whatever the road's heading. Its right line is continuous, so on a road not heading
    +x it stands across the carriageway. An out-ramp also starts its deceleration lane at that
    misplaced end, so the deceleration lane's continuous right line runs from there to where the
    lane should end. Touching either ends a MetaDrive episode as out of road (a white continuous
    line). On a road heading +x both are where they belong. Recorded in
    ``tests/data/metadrive/ramp_lines.npz``.

    Args: ``kind`` ``BLOCK_IN_RAMP`` / ``BLOCK_OUT_RAMP`` (else no lines); ``start_xy`` (2,) and
    ``start_heading`` (rad): the rightmost lane's centre where the block starts, and the road's
    heading there; ``width`` (m) the lane width; ``length`` (m) the acceleration or
    deceleration part; ``extension_length`` (m). Returns a list of (start (2,), end (2,)) world
    points, metres.
    """
    xy = np.asarray(start_xy, float)
    along = np.array([math.cos(start_heading), math.sin(start_heading)])
    right = right_normal(start_heading)
    east, east_right = np.array([1.0, 0.0]), right_normal(0.0)
    half = 0.5 * width
    if kind == BLOCK_OUT_RAMP:
        # The deceleration lane's centre, one lane right of the rightmost lane, at the block start.
        opening = xy + width * right
        lines = [(opening - half * east_right, opening + extension_length * east + half * east_right)]
        dec_start = opening + extension_length * east
        dec_end = opening + (length + extension_length) * along
        dec_right = right_normal(math.atan2(*(dec_end - dec_start)[::-1]))
        lines.append((dec_start + half * dec_right, dec_end + half * dec_right))
        return lines
    if kind == BLOCK_IN_RAMP:
        # The acceleration lane's end: past the ramp's run-up and the acceleration part.
        run_up = _ramp_offsets()[1] + IN_RAMP_EXTRA
        closing = xy + width * right + (run_up + length) * along
        return [(closing + half * east_right, closing + extension_length * east - half * east_right)]
    return []


def build_roundabout(rng, pose, lanes, width, exit_radius=None, inner_radius=None) -> Block:
    r_exit = _uniform(rng, exit_radius, ROUNDABOUT_EXIT_RADIUS)
    r_in = _uniform(rng, inner_radius, ROUNDABOUT_INNER_RADIUS)
    n, w = lanes, width
    a = math.radians(ROUNDABOUT_ANGLE_DEG)
    r_ring = (2 * n - 1) * w + r_in
    r_link = ((2 * n - 1) * w / 2.0 + r_exit) / math.cos(a) - r_exit
    right = n - 1
    segs, edges = [], []
    entry, ring, exit_bend, link, exits, incoming = {}, {}, {}, {}, {}, {}

    def add(seg):
        segs.append(seg)
        return len(segs) - 1

    xy, h = np.asarray(pose[0], np.float64), float(pose[1])
    for i in range(4):
        entry[i] = add(bend(xy, h, n, w, right, -r_exit, a, left=LINE_NONE, inner=LINE_NONE,
                            kind=SEG_ROUNDABOUT, spawn=False, name=f"entry{i}"))
        exy, eh = segs[entry[i]].end()
        ring[i] = add(bend(exy, eh, n, w, right, r_ring, 2 * a - math.pi / 2, kind=SEG_ROUNDABOUT,
                           name=f"ring{i}"))
        rxy, rh = segs[ring[i]].end()
        exit_bend[i] = add(bend(rxy, rh, n, w, right, -r_exit, a, left=LINE_NONE, inner=LINE_NONE,
                                kind=SEG_ROUNDABOUT, spawn=False, name=f"exit_bend{i}"))
        link[i] = add(bend(rxy, rh, n, w, right, r_link, math.pi - 2 * a, right=LINE_BROKEN,
                           kind=SEG_ROUNDABOUT, spawn=False, name=f"link{i}"))
        edges += [(entry[i], ring[i], 0), (ring[i], exit_bend[i], 0), (ring[i], link[i], 0)]
        if i < 3:
            xxy, xh = segs[exit_bend[i]].end()
            exits[i] = add(straight(xxy, xh, JUNCTION_EXIT_LENGTH, n, w, spawn=False, name=f"exit{i}"))
            edges.append((exit_bend[i], exits[i], 0))
            far, _ = segs[exits[i]].end()
            incoming[i + 1] = add(straight(far, xh + math.pi, JUNCTION_EXIT_LENGTH, n, w,
                                           name=f"incoming{i + 1}"))
            xy, h = xxy, xh + math.pi  # the next part starts where this arm's approach ends
    for i in range(4):
        edges.append((link[i], ring[(i + 1) % 4], 0))
        if i >= 1:
            edges.append((incoming[i], entry[i], 0))
    paths = []
    for k in range(3):
        path = [entry[0], ring[0]]
        for i in range(k):
            path += [link[i], ring[i + 1]]
        paths.append(path + [exit_bend[k], exits[k]])
    return Block(BLOCK_ROUNDABOUT, segs, edges, [entry[0]], [exits[k] for k in range(3)], paths,
                 [incoming[k + 1] for k in range(3)], (-1, -1),
                 dict(exit_radius=r_exit, inner_radius=r_in))


def intersection_half_size(lanes: int, width: float) -> float:
    """``c``: half the side of an intersection's square and the radius of its turns' reference
    lines (MetaDrive: right-turn radius 10 for the rightmost lane)."""
    return INTERSECTION_RADIUS + (lanes - 0.5) * width


def build_intersection(rng, pose, lanes, width, t_type=None, four_way=True) -> Block:
    """X (``four_way``) or T intersection (``t_type``: the missing arm, 0 right/1 straight/2 left)."""
    n, w = lanes, width
    c = intersection_half_size(n, w)
    missing = None if four_way else _choice(rng, t_type, T_TYPES)
    p0 = np.asarray(pose[0], np.float64)
    h0 = float(pose[1])
    fwd = np.array([math.cos(h0), math.sin(h0)])
    left_dir = np.array([-math.sin(h0), math.cos(h0)])
    # Each arm's centre-line point on the square's side and its outward heading.
    arm_point = {ARM_RIGHT: p0 + c * fwd - c * left_dir, ARM_STRAIGHT: p0 + 2 * c * fwd,
                 ARM_LEFT: p0 + c * fwd + c * left_dir, ARM_BACK: p0}
    arm_out = {ARM_RIGHT: h0 - math.pi / 2, ARM_STRAIGHT: h0, ARM_LEFT: h0 + math.pi / 2,
               ARM_BACK: h0 + math.pi}
    arms = [m for m in (ARM_RIGHT, ARM_STRAIGHT, ARM_LEFT, ARM_BACK) if m != missing]
    segs, edges = [], []

    def add(seg):
        segs.append(seg)
        return len(segs) - 1

    exits, incoming = {}, {}
    for m in arms:
        if m == ARM_BACK:
            continue
        exits[m] = add(straight(arm_point[m], arm_out[m], JUNCTION_EXIT_LENGTH, n, w, spawn=False,
                                name=f"exit{m}"))
        far, _ = segs[exits[m]].end()
        incoming[m] = add(straight(far, arm_out[m] + math.pi, JUNCTION_EXIT_LENGTH, n, w,
                                   name=f"incoming{m}"))
    connector = {}
    for m in arms:
        h_in = arm_out[m] + math.pi
        for q in arms:
            if q == m:
                continue
            # Arms are numbered counter-clockwise: from arm m, arm m+1 is a right turn.
            turn = {1: "right", 2: "straight", 3: "left"}[(q - m) % 4]
            kw = dict(kind=SEG_CONNECTOR, spawn=False, left=LINE_NONE, inner=LINE_NONE,
                      name=f"{turn}{m}->{q}")
            if turn == "straight":
                if missing is not None and m == (missing + 3) % 4 and q == (missing + 1) % 4:
                    kw.update(left=LINE_BROKEN, right=LINE_CONTINUOUS, inner=LINE_BROKEN)
                elif missing is not None and m == (missing + 1) % 4 and q == (missing + 3) % 4:
                    kw.update(right=LINE_NONE, inner=LINE_BROKEN)
                else:
                    kw.update(right=LINE_NONE)
                seg = straight(arm_point[m], h_in, 2 * c, n, w, **kw)
            elif turn == "right":
                seg = Segment(arm_point[m].copy(), h_in, 0.5 * math.pi * c, -1.0 / c, n, w, **kw)
            else:
                kw.update(right=LINE_NONE)
                seg = Segment(arm_point[m].copy(), h_in, 0.5 * math.pi * c, 1.0 / c, n, w, **kw)
            connector[m, q] = add(seg)
            if m != ARM_BACK:
                edges.append((incoming[m], connector[m, q], 0))
            if q != ARM_BACK:
                edges.append((connector[m, q], exits[q], 0))
    socket_arms = [m for m in (ARM_RIGHT, ARM_STRAIGHT, ARM_LEFT) if m != missing]
    kind = BLOCK_INTERSECTION if four_way else BLOCK_T_INTERSECTION
    params = {} if four_way else dict(t_type=missing)
    return Block(kind, segs, edges, [connector[ARM_BACK, q] for q in socket_arms],
                 [exits[q] for q in socket_arms],
                 [[connector[ARM_BACK, q], exits[q]] for q in socket_arms],
                 [incoming[q] for q in socket_arms], (-1, -1), params)


def build_t_intersection(rng, pose, lanes, width, t_type=None) -> Block:
    return build_intersection(rng, pose, lanes, width, t_type=t_type, four_way=False)


BUILDERS = {
    BLOCK_STRAIGHT: build_straight,
    BLOCK_CURVE: build_curve,
    BLOCK_IN_RAMP: build_in_ramp,
    BLOCK_OUT_RAMP: build_out_ramp,
    BLOCK_ROUNDABOUT: build_roundabout,
    BLOCK_INTERSECTION: build_intersection,
    BLOCK_T_INTERSECTION: build_t_intersection,
}

#: The most segment rows each block kind can take.
MAX_BLOCK_SEGMENTS = {BLOCK_FIRST: 2, BLOCK_STRAIGHT: 1, BLOCK_CURVE: 2, BLOCK_IN_RAMP: 8,
                      BLOCK_OUT_RAMP: 7, BLOCK_ROUNDABOUT: 22, BLOCK_INTERSECTION: 18,
                      BLOCK_T_INTERSECTION: 10}


def build_block(kind: int, rng, pose, lanes: int, width: float, **params) -> Block:
    return BUILDERS[kind](rng, pose, lanes, width, **params)


# ------------------------------------------------------------------------------ footprints
# Overlap geometry for the generator, numpy only: a segment's surface is the band
# ``d0 <= d <= d1`` of its reference line over ``0 <= s <= length``; the distance from a point to
# a band and how deep a point lies inside one are closed forms of the point's Frenet coordinates.
OUTLINE_STEP = 0.5  # metres between outline samples


class Footprint:
    """The bands of a block's segments (with or without the reserved opposite carriageways) and
    sample points along their outlines."""

    def __init__(self, segments, reserve: bool = True, step: float = OUTLINE_STEP):
        xy = np.array([seg.xy for seg in segments], np.float64).reshape(-1, 2)
        self.xy = xy
        self.heading = np.array([seg.heading for seg in segments], np.float64)
        self.length = np.array([seg.length for seg in segments], np.float64)
        self.curvature = np.array([seg.curvature for seg in segments], np.float64)
        bands = [segment_band(seg, reserve) for seg in segments]
        self.d0 = np.array([b[0] for b in bands], np.float64)
        self.d1 = np.array([b[1] for b in bands], np.float64)
        # End caps: (S, 2 ends, 2 corners, 2) world points.
        self.caps = np.array([[[seg.pose(s_end, d)[0] for d in band] for s_end in (0.0, seg.length)]
                              for seg, band in zip(segments, bands)]).reshape(-1, 2, 2, 2)
        outlines = [segment_outline(seg, *band, step) for seg, band in zip(segments, bands)]
        self.outline = np.concatenate(outlines)
        # Bounding boxes of each band (padded for the arcs' bulge between samples), to skip far
        # (point, band) pairs.
        self.lo = np.array([o.min(0) for o in outlines]).reshape(-1, 2) - 0.1
        self.hi = np.array([o.max(0) for o in outlines]).reshape(-1, 2) + 0.1

    def _pairs(self, points, cutoff):
        """Indices (point, band) of the pairs whose bounding-box distance is below ``cutoff``."""
        if len(self.lo) == 0:
            return np.zeros(0, int), np.zeros(0, int)
        reach = min(cutoff, 1e9)
        near = np.flatnonzero(np.all((points >= self.lo.min(0) - reach)
                                     & (points <= self.hi.max(0) + reach), axis=1))
        pts = points[near]
        gap = np.maximum(np.maximum(self.lo[None] - pts[:, None], pts[:, None] - self.hi[None]), 0.0)
        p_idx, seg = np.nonzero(np.hypot(gap[..., 0], gap[..., 1]) < cutoff)
        return near[p_idx], seg

    def _frenet(self, points, seg):
        """Frenet ``s``, ``d`` of points (N, 2) against the reference lines of bands ``seg`` (N,)."""
        rel = points - self.xy[seg]
        c, sn = np.cos(self.heading[seg]), np.sin(self.heading[seg])
        along = rel[:, 0] * c + rel[:, 1] * sn
        left = -rel[:, 0] * sn + rel[:, 1] * c
        kappa = self.curvature[seg]
        is_arc = np.abs(kappa) > 1e-12
        rho = 1.0 / np.where(is_arc, kappa, 1.0)
        cy = left - rho
        sign = np.sign(rho)
        s_arc = np.arctan2(along, -sign * cy) * np.abs(rho)
        d_arc = sign * (np.hypot(along, cy) - np.abs(rho))
        return np.where(is_arc, s_arc, along), np.where(is_arc, d_arc, -left)

    def distance(self, points, cutoff: float = np.inf):
        """(P,) distance from each point to the nearest band (0 inside one); points farther than
        ``cutoff`` from every band may get ``inf``."""
        out = np.full(len(points), np.inf)
        p_idx, seg = self._pairs(points, cutoff)
        if len(p_idx) == 0:
            return out
        pts = points[p_idx]
        s, d = self._frenet(pts, seg)
        beside = (s >= 0.0) & (s <= self.length[seg])
        radial = np.maximum(np.maximum(self.d0[seg] - d, d - self.d1[seg]), 0.0)
        caps = np.minimum(_point_segment_distance(pts, self.caps[seg, 0, 0], self.caps[seg, 0, 1]),
                          _point_segment_distance(pts, self.caps[seg, 1, 0], self.caps[seg, 1, 1]))
        np.minimum.at(out, p_idx, np.where(beside, radial, caps))
        return out

    def depth(self, points):
        """(P,) how deep each point lies inside the bands (0 outside all)."""
        out = np.zeros(len(points))
        p_idx, seg = self._pairs(points, 1e-9)
        if len(p_idx) == 0:
            return out
        s, d = self._frenet(points[p_idx], seg)
        stretch = 1.0 + self.curvature[seg] * d  # arc length per reference-line metre at d
        depth = np.min([d - self.d0[seg], self.d1[seg] - d, s * stretch,
                        (self.length[seg] - s) * stretch], axis=0)
        np.maximum.at(out, p_idx, np.maximum(depth, 0.0))
        return out


def _point_segment_distance(points, a, b):
    """(N,) distance from points (N, 2) to the line segments a-b (N, 2)."""
    ab = b - a
    t = np.sum((points - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12)
    closest = a + np.clip(t, 0.0, 1.0)[:, None] * ab
    return np.linalg.norm(points - closest, axis=-1)


def segment_band(seg: Segment, reserve: bool = True) -> tuple[float, float]:
    """The lateral extent ``(d0, d1)`` of a segment's surface (plus its reserve)."""
    d0 = -seg.reserve_left if reserve else 0.0
    if seg.curvature > 0:  # a left arc: the reserve cannot reach past the centre of curvature
        d0 = max(d0, -0.95 / seg.curvature)
    return d0, seg.lanes * seg.width


def segment_outline(seg: Segment, d0: float, d1: float, step: float = OUTLINE_STEP) -> np.ndarray:
    """Points (N, 2) along the outline of the band ``d0 <= d <= d1`` of a segment: both edges
    every ``step`` metres of reference line (arcs: at least every 2 degrees) and both ends."""
    n = max(2, int(math.ceil(seg.length / step)) + 1)
    if abs(seg.curvature) > 1e-12:
        n = max(n, int(math.ceil(abs(seg.curvature) * seg.length / math.radians(2.0))) + 1)
    s = np.linspace(0.0, seg.length, n)
    psi = seg.heading + seg.curvature * s
    if abs(seg.curvature) < 1e-12:
        pts = seg.xy[None] + s[:, None] * np.array([math.cos(seg.heading), math.sin(seg.heading)])
    else:
        rho = 1.0 / seg.curvature
        centre = seg.xy + rho * np.array([-math.sin(seg.heading), math.cos(seg.heading)])
        pts = centre[None] + rho * np.stack([np.sin(psi), -np.cos(psi)], -1)
    rn = np.stack([np.sin(psi), -np.cos(psi)], -1)
    across = np.linspace(d0, d1, max(2, int(math.ceil((d1 - d0) / step)) + 1))
    ends = [pts[k][None] + across[:, None] * rn[k][None] for k in (0, -1)]
    return np.concatenate([pts + d0 * rn, pts + d1 * rn, *ends])

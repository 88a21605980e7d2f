"""Procedural maps from an integer seed, after MetaDrive's PG ("BIG") generator.

Host-side numpy: maps are made once, before any compile, and stacked into a ``RoadMap`` bank
(leading axis = map) that the jitted env indexes. A map is a first block (MetaDrive's
``FirstPGBlock``: a 10 m entrance road and a 40 m road, 50 m in all) followed by ``num_blocks``
blocks. ``MapSpec.block_vocabulary`` picks the blocks:

``"straight_curve"`` (the default, the original generator, kept bit for bit): blocks drawn with
MetaDrive's relative probabilities restricted to Curve 0.3 : Straight 0.1, each attached to the
end of the previous one; a block that would overlap the map is redrawn.
  Straight: one road of length U(40, 80) m.
  Curve: an arc of radius U(25, 60) m and angle U(45, 135) degrees, turning left or right with
    equal probability, then a straight road of length U(40, 80) m. (The radius here is the
    road's centre line's; MetaDrive's is its rightmost lane's, which the full vocabulary uses.)

``"full"``: MetaDrive's V2 table (``blocks_prob_dist.py``): Curve 0.3, Straight 0.1, InRamp 0.1,
OutRamp 0.1, 4-way intersection 0.15, T-intersection 0.15, Roundabout 0.1, with MetaDrive's
geometry and parameters (``envs.safedrive.blocks``). BIG (``component/algorithm/BIG.py``): each
block attaches to a random socket of the previous block; a block that overlaps the map is rebuilt
with new parameters (up to 2 tries, ``MAX_TRIAL``), else the generator steps back and rebuilds the
previous block; stepping back to the first block restarts the map (MetaDrive raises there). The
ego's route runs from the first block through every block to a random exit of the last one.
Overlap: each road's unrepresented opposite carriageway counts as road surface; blocks other than
the parent must stay ``CLEARANCE`` (MetaDrive's sidewalk, 2 + 0.6 m) apart; a block and its parent
may overlap only where they connect (``seam_zone``: within one road width of the middle of the
socket's end) and keep the clearance away from it. The checks are numpy closed forms (distance of
outline points to the bands ``0 <= d <= width`` of the segments).

``block_sequence`` fixes the blocks by MetaDrive IDs (``"SrS"``: Straight, InRamp, Straight), and
``scenario`` names the paper's scenario families (``SCENARIOS``): ``in_ramp``, ``sharp_left``,
``roundabout``, ``intersection``, each a random-length straight, the scenario's block, and a
random-length straight after it (after a random exit for junctions), so the ego starts and leaves
at random distances from the block.

The same seed always gives the same map; the generator's random stream is numpy's PCG64 seeded
with the map seed, so maps are not MetaDrive's maps for the same seed (a documented deviation).
"""
from __future__ import annotations

import math

import numpy as np
import jax.numpy as jnp

from envs.safedrive import blocks as blk
from envs.safedrive import junctions
from envs.safedrive.blocks import (BLOCK_CURVE, BLOCK_FIRST, BLOCK_IN_RAMP, BLOCK_INTERSECTION,
                                   BLOCK_OUT_RAMP, BLOCK_ROUNDABOUT, BLOCK_STRAIGHT,
                                   BLOCK_T_INTERSECTION)
from envs.safedrive.road import (LINE_BROKEN, LINE_CONTINUOUS, LINE_NONE, MAX_PREDECESSORS,
                                 MAX_SUCCESSORS, OFF_ROUTE_BLOCK_S0, SEG_PAD, SEG_ROAD, RoadMap)

#: The default vocabulary's probabilities (MetaDrive's V2 restricted to Straight and Curve).
BLOCK_PROBABILITIES = {BLOCK_CURVE: 0.3, BLOCK_STRAIGHT: 0.1}
#: MetaDrive's ``BLOCK_TYPE_DISTRIBUTION_V2`` (blocks with probability 0 left out).
BLOCK_PROBABILITIES_V2 = {BLOCK_CURVE: 0.3, BLOCK_STRAIGHT: 0.1, BLOCK_IN_RAMP: 0.1,
                          BLOCK_OUT_RAMP: 0.1, BLOCK_INTERSECTION: 0.15,
                          BLOCK_T_INTERSECTION: 0.15, BLOCK_ROUNDABOUT: 0.1}
VOCABULARIES = {"straight_curve": BLOCK_PROBABILITIES, "full": BLOCK_PROBABILITIES_V2}
#: Junction segments of each junction block: a roundabout's 4 entries, 4 ring arcs, 4 exit bends
#: and 4 links; an intersection's 12 turn connectors, a T-intersection's 6.
JUNCTION_ROWS = {BLOCK_ROUNDABOUT: 16, BLOCK_INTERSECTION: 12, BLOCK_T_INTERSECTION: 6}
#: Blocks MetaDrive's TrafficObjectManager may place an accident scene on.
ACCIDENT_BLOCKS = (BLOCK_STRAIGHT, BLOCK_CURVE, BLOCK_IN_RAMP, BLOCK_OUT_RAMP)

#: The sharp left turn of the ``sharp_left`` scenario: MetaDrive's Curve forced left, with the
#: smallest radii and largest angles of its ranges (rightmost lane radius, degrees).
SHARP_LEFT_RADIUS = (25.0, 30.0)
SHARP_LEFT_ANGLE_DEG = (90.0, 135.0)
#: Named scenario families: (MetaDrive block IDs, parameter overrides by block position 0..).
SCENARIOS = {
    "in_ramp": ("SrS", {}),
    "sharp_left": ("SCS", {1: dict(direction=0, radius=SHARP_LEFT_RADIUS,
                                   angle=SHARP_LEFT_ANGLE_DEG)}),
    "roundabout": ("SOS", {}),
    "intersection": ("SXS", {}),
}
#: The block each scenario is about.
SCENARIO_BLOCK = {"in_ramp": BLOCK_IN_RAMP, "sharp_left": BLOCK_CURVE,
                  "roundabout": BLOCK_ROUNDABOUT, "intersection": BLOCK_INTERSECTION}

# BIG (full vocabulary).
CLEARANCE = 2.6  # MetaDrive's SIDEWALK_WIDTH + SIDEWALK_LINE_DIST, metres
SEAM_DEPTH_TOLERANCE = 0.01  # metres a block may reach into its parent outside their seam zone
MAX_TRIAL = 2  # BIG.MAX_TRIAL: parameter samples of a block before stepping back
MAX_RESTARTS = 500

FIRST_ENTRANCE_LENGTH = 10.0
FIRST_EXIT_LENGTH = 50.0
STRAIGHT_LENGTH = (40.0, 80.0)
CURVE_RADIUS = (25.0, 60.0)
CURVE_ANGLE_DEG = (45.0, 135.0)
OVERLAP_MARGIN = 1.0  # metres of clearance between the road surfaces of non-adjacent blocks
MAX_TRIES_PER_BLOCK = 30


def _segment_end(xy, heading, length, curvature):
    if abs(curvature) < 1e-12:
        return xy + length * np.array([np.cos(heading), np.sin(heading)]), heading
    half = 0.5 * curvature * length
    chord = 2.0 * np.sin(half) / curvature
    mid = heading + half
    return xy + chord * np.array([np.cos(mid), np.sin(mid)]), heading + curvature * length


def _sample_centreline(xy, heading, length, curvature, road_width, step=2.0):
    """Points (N, 2) along the middle of a segment."""
    return junctions.lane_centre_points(xy, heading, length, curvature, 0.5 * road_width, step)[1]


class MapSpec:
    """Static sizes and contents of a map bank: they fix array shapes.

    Args:
      num_blocks: blocks after the first block (MetaDrive's ``map=3``).
      num_lanes: lanes per road.
      lane_width: metres.
      max_segments: segment rows per map (padding); must hold the longest map. Default: 16 for
        the ``straight_curve`` vocabulary, else ``worst_case_segments``.
      block_vocabulary: ``"straight_curve"`` (the original generator) or ``"full"``
        (MetaDrive's V2 block table).
      block_sequence: MetaDrive block IDs, one per block (``"S"``, ``"C"``, ``"r"``, ``"R"``,
        ``"O"``, ``"X"``, ``"T"``), instead of random blocks.
      block_params: {block position (0 = the first block after the First block): parameter
        overrides for that block's builder (a value or a (lo, hi) range)}.
      scenario: a name in ``SCENARIOS``; sets ``block_sequence`` and ``block_params``.
    """

    def __init__(self, num_blocks: int = 3, num_lanes: int = 3, lane_width: float = 3.5,
                 max_segments: int | None = None, *, block_vocabulary: str = "straight_curve",
                 block_sequence: str | None = None, block_params: dict | None = None,
                 scenario: str | None = None):
        if block_vocabulary not in VOCABULARIES:
            raise ValueError(f"block_vocabulary must be one of {sorted(VOCABULARIES)}, "
                             f"got {block_vocabulary!r}")
        if scenario is not None:
            if scenario not in SCENARIOS:
                raise ValueError(f"unknown scenario {scenario!r}; known: {sorted(SCENARIOS)}")
            if block_sequence is not None or block_params is not None:
                raise ValueError("give either scenario or block_sequence/block_params")
            block_sequence, block_params = SCENARIOS[scenario]
        if block_sequence is not None:
            bad = [c for c in block_sequence if c not in blk.KIND_OF_ID or c == "I"]
            if bad:
                raise ValueError(f"unknown block IDs {bad} in block_sequence {block_sequence!r}")
            if len(block_sequence) != num_blocks:
                raise ValueError(f"block_sequence {block_sequence!r} has {len(block_sequence)} "
                                 f"blocks but num_blocks={num_blocks}")
        self.num_blocks = num_blocks
        self.num_lanes = num_lanes
        self.lane_width = lane_width
        self.block_vocabulary = block_vocabulary
        self.block_sequence = block_sequence
        self.block_params = dict(block_params or {})
        self.scenario = scenario
        if max_segments is None:
            max_segments = 16 if self.is_original else self.worst_case_segments
        self.max_segments = max_segments
        if not self.is_original and max_segments < self.worst_case_segments:
            raise ValueError(f"max_segments={max_segments} cannot hold the largest map of this "
                             f"spec: it needs {self.worst_case_segments} segment rows")

    @property
    def is_original(self) -> bool:
        """True when maps come from the original Straight/Curve generator."""
        return (self.block_sequence is None and self.block_vocabulary == "straight_curve"
                and not self.block_params)

    @property
    def worst_case_segments(self) -> int:
        """Segment rows of the largest possible map."""
        size = blk.MAX_BLOCK_SEGMENTS
        if self.block_sequence is not None:
            return size[BLOCK_FIRST] + sum(size[blk.KIND_OF_ID[c]] for c in self.block_sequence)
        kinds = VOCABULARIES[self.block_vocabulary]
        return size[BLOCK_FIRST] + self.num_blocks * max(size[k] for k in kinds)

    @property
    def max_junction_lanes(self) -> int:
        """Rows of ``RoadMap.junction_clear``: the junction lanes of the largest map (at least
        one, so maps without junctions keep a valid shape)."""
        if self.is_original:
            rows = 0
        elif self.block_sequence is not None:
            rows = sum(JUNCTION_ROWS.get(blk.KIND_OF_ID[c], 0) for c in self.block_sequence)
        else:
            rows = self.num_blocks * max(JUNCTION_ROWS.get(k, 0)
                                         for k in VOCABULARIES[self.block_vocabulary])
        return max(1, rows) * self.num_lanes

    @property
    def max_block_slots(self) -> int:
        return self.num_blocks + 1

    def __repr__(self):
        extra = f", scenario={self.scenario!r}" if self.scenario else (
            f", block_sequence={self.block_sequence!r}" if self.block_sequence else "")
        return (f"MapSpec(num_blocks={self.num_blocks}, num_lanes={self.num_lanes}, "
                f"lane_width={self.lane_width}, max_segments={self.max_segments}, "
                f"block_vocabulary={self.block_vocabulary!r}{extra})")


def scenario_spec(name: str, num_lanes: int = 3, lane_width: float = 3.5,
                  max_segments: int | None = None) -> MapSpec:
    """The ``MapSpec`` of a named scenario family (three-lane roads by default)."""
    seq, _ = SCENARIOS[name]
    return MapSpec(len(seq), num_lanes, lane_width, max_segments, scenario=name)


def generate_map(seed: int, spec: MapSpec) -> dict[str, np.ndarray]:
    """One map as a dict of numpy arrays with the fields of ``RoadMap`` (unbatched)."""
    if spec.is_original:
        return _generate_straight_curve(seed, spec)
    return _pack_blocks(*generate_blocks(seed, spec), spec, seed)


def _generate_straight_curve(seed: int, spec: MapSpec) -> dict[str, np.ndarray]:
    """The original generator (First + Straight/Curve chain), unchanged."""
    rng = np.random.default_rng(seed)
    width = spec.num_lanes * spec.lane_width
    kinds = list(BLOCK_PROBABILITIES)
    probs = np.array([BLOCK_PROBABILITIES[k] for k in kinds])
    probs = probs / probs.sum()
    for _attempt in range(100):
        segments = []  # (xy, heading, length, curvature, block)
        block_kinds = [BLOCK_FIRST]
        block_points = []
        xy, heading = np.zeros(2), 0.0
        first_block = []
        for length in (FIRST_ENTRANCE_LENGTH, FIRST_EXIT_LENGTH - FIRST_ENTRANCE_LENGTH):
            first_block.append((xy.copy(), heading, length, 0.0))
            xy, heading = _segment_end(xy, heading, length, 0.0)
        segments += [(*seg, 0) for seg in first_block]
        block_points.append(np.concatenate([_sample_centreline(*seg, width) for seg in first_block]))
        ok = True
        for b in range(1, spec.num_blocks + 1):
            placed = False
            for _ in range(MAX_TRIES_PER_BLOCK):
                kind = kinds[rng.choice(len(kinds), p=probs)]
                block = []
                bxy, bh = xy.copy(), heading
                if kind == BLOCK_STRAIGHT:
                    block.append((bxy, bh, rng.uniform(*STRAIGHT_LENGTH), 0.0))
                else:
                    radius = rng.uniform(*CURVE_RADIUS)
                    angle = np.deg2rad(rng.uniform(*CURVE_ANGLE_DEG))
                    turn = 1.0 if rng.random() < 0.5 else -1.0
                    # The reference line is the left edge: its radius is the road's inner radius
                    # on a left turn and the outer one on a right turn; ``radius`` is the centre
                    # line's radius, as MetaDrive's parameter is for its lanes' middle.
                    ref_radius = radius - 0.5 * width if turn > 0 else radius + 0.5 * width
                    curvature = turn / ref_radius
                    arc_len = angle * ref_radius
                    block.append((bxy, bh, arc_len, curvature))
                    e_xy, e_h = _segment_end(bxy, bh, arc_len, curvature)
                    block.append((e_xy, e_h, rng.uniform(*STRAIGHT_LENGTH), 0.0))
                pts = np.concatenate([_sample_centreline(*seg, width) for seg in block])
                clash = False
                for other in block_points[:-1]:  # the previous block touches by construction
                    dist = np.min(np.linalg.norm(pts[:, None] - other[None], axis=-1))
                    if dist < width + OVERLAP_MARGIN:
                        clash = True
                        break
                if clash:
                    continue
                segments += [(*seg, b) for seg in block]
                block_kinds.append(kind)
                block_points.append(pts)
                last = block[-1]
                xy, heading = _segment_end(last[0], last[1], last[2], last[3])
                placed = True
                break
            if not placed:
                ok = False
                break
        if ok and len(segments) <= spec.max_segments:
            return _pack(segments, block_kinds, spec)
    raise RuntimeError(f"could not generate a map for seed {seed} with {spec.num_blocks} blocks")


def _base_table(S: int, NB: int, lane_width: float, route_length: int) -> dict[str, np.ndarray]:
    """The original ``RoadMap`` fields of an empty map of S segment rows and NB block slots."""
    return dict(
        start_xy=np.zeros((S, 2), np.float32),
        start_heading=np.zeros(S, np.float32),
        length=np.zeros(S, np.float32),
        curvature=np.zeros(S, np.float32),
        num_lanes=np.zeros(S, np.int32),
        lane_width=np.full(S, lane_width, np.float32),
        left_line=np.zeros(S, np.int32),
        right_line=np.zeros(S, np.int32),
        successors=np.full((S, MAX_SUCCESSORS), -1, np.int32),
        block=np.full(S, -1, np.int32),
        block_s0=np.zeros(S, np.float32),
        valid=np.zeros(S, bool),
        route=np.full(S, -1, np.int32),
        route_length=np.int32(route_length),
        route_s0=np.zeros(S, np.float32),
        seg_route_pos=np.full(S, -1, np.int32),
        block_kind=np.full(NB, -1, np.int32),
        block_first_seg=np.zeros(NB, np.int32),
        block_last_seg=np.zeros(NB, np.int32),
        block_length=np.zeros(NB, np.float32),
    )


def _pack(segments, block_kinds, spec: MapSpec) -> dict[str, np.ndarray]:
    S, NB = spec.max_segments, spec.max_block_slots
    n = len(segments)
    out = _base_table(S, NB, spec.lane_width, route_length=n)
    route_s = 0.0
    block_s = {}
    for i, (xy, heading, length, curvature, block) in enumerate(segments):
        out["start_xy"][i] = xy
        out["start_heading"][i] = heading
        out["length"][i] = length
        out["curvature"][i] = curvature
        out["num_lanes"][i] = spec.num_lanes
        out["left_line"][i] = LINE_CONTINUOUS
        out["right_line"][i] = LINE_CONTINUOUS
        if i + 1 < n:
            out["successors"][i, 0] = i + 1
        out["block"][i] = block
        out["block_s0"][i] = block_s.get(block, 0.0)
        block_s[block] = block_s.get(block, 0.0) + length
        out["valid"][i] = True
        out["route"][i] = i
        out["route_s0"][i] = route_s
        out["seg_route_pos"][i] = i
        route_s += length
    for b, kind in enumerate(block_kinds):
        segs = [i for i, seg in enumerate(segments) if seg[4] == b]
        out["block_kind"][b] = kind
        out["block_first_seg"][b] = segs[0]
        out["block_last_seg"][b] = segs[-1]
        out["block_length"][b] = block_s[b]
    # Fields of the full vocabulary, with their chain-map values.
    out.update(_empty_extra_fields(S, NB))
    out["predecessors"][1:n, 0] = np.arange(n - 1)
    out["inner_line"][:n] = LINE_BROKEN
    out["seg_kind"][:n] = SEG_ROAD
    out["spawnable"][:n] = out["block"][:n] >= 1
    for b, kind in enumerate(block_kinds):
        out["block_sockets"][b, 0] = out["block_last_seg"][b]
        if kind == BLOCK_STRAIGHT:
            out["block_accident_segs"][b, 0] = out["block_first_seg"][b]
        elif kind == BLOCK_CURVE:
            out["block_accident_segs"][b] = out["block_first_seg"][b], out["block_last_seg"][b]
    return _with_junction_table(out, spec)


def _with_junction_table(out: dict, spec: MapSpec) -> dict:
    out["junction_first"], out["junction_clear"] = junctions.conflict_table(
        out, spec.max_junction_lanes)
    return out


def _empty_extra_fields(S: int, NB: int) -> dict[str, np.ndarray]:
    return dict(
        succ_lane_offset=np.zeros((S, MAX_SUCCESSORS), np.int32),
        predecessors=np.full((S, MAX_PREDECESSORS), -1, np.int32),
        pred_lane_offset=np.zeros((S, MAX_PREDECESSORS), np.int32),
        inner_line=np.full(S, LINE_NONE, np.int32),
        seg_kind=np.full(S, SEG_PAD, np.int32),
        spawnable=np.zeros(S, bool),
        block_sockets=np.full((NB, MAX_SUCCESSORS), -1, np.int32),
        block_accident_segs=np.full((NB, 2), -1, np.int32),
        stray_lines=np.zeros((STRAY_LINES_PER_BLOCK * NB, 2, 2), np.float32),
        stray_line_valid=np.zeros(STRAY_LINES_PER_BLOCK * NB, bool),
    )


#: Stray lines a block can hold (an out-ramp has two, see ``blocks.ramp_stray_lines``).
STRAY_LINES_PER_BLOCK = 2
#: Mixed into the map seed for the stray lines' extension lengths, drawn apart from the map's
#: own stream so that adding them left every map's layout unchanged.
_STRAY_LINE_STREAM = 0x5354524C


def _stray_lines(blocks: list, seed: int, lane_width: float) -> list:
    """Every ramp block's ``blocks.ramp_stray_lines``, each ramp with its own extension length
    U(20, 40) m drawn from the map seed and the block's position."""
    lines = []
    for b, block in enumerate(blocks):
        if block.kind not in (BLOCK_IN_RAMP, BLOCK_OUT_RAMP):
            continue
        entry = block.segments[block.entries[0]]
        start, heading = entry.pose(0.0, (entry.lanes - 0.5) * lane_width)
        extension = np.random.default_rng([_STRAY_LINE_STREAM, seed, b]).uniform(
            *blk.RAMP_EXTENSION_LENGTH)
        lines += blk.ramp_stray_lines(block.kind, start, heading, lane_width,
                                      block.params["length"], extension)
    return lines


# ------------------------------------------------------------------- BIG, full vocabulary
def sample_block_kind(rng, vocabulary: str = "full") -> int:
    """One block kind drawn from a vocabulary's probability table."""
    table = VOCABULARIES[vocabulary]
    kinds = list(table)
    probs = np.array([table[k] for k in kinds])
    return kinds[rng.choice(len(kinds), p=probs / probs.sum())]


class _Placed:
    """A block of the map under construction (BIG's stack entry)."""

    def __init__(self, kind, socket, block=None, footprint=None, surface=None):
        self.kind = kind
        self.socket = socket  # index of the parent's socket it attaches to
        self.trials = 0
        self.block = block
        self.footprint = footprint  # road surface with the reserved opposite carriageways
        self.surface = surface  # road surface of the represented lanes only


def _gap(a: blk.Footprint, b: blk.Footprint, cutoff: float) -> float:
    """Distance between two footprints (0 if they overlap), to within the outline sampling;
    ``inf`` or at least ``cutoff`` when they are farther apart than ``cutoff``."""
    return float(min(np.min(b.distance(a.outline, cutoff)), np.min(a.distance(b.outline, cutoff))))


def seam_zone(socket: blk.Segment) -> tuple[np.ndarray, float]:
    """Where a block connects to the socket road ``socket``: the disc (centre, radius) of one road
    width about the middle of the socket's end."""
    width = socket.lanes * socket.width
    mid, _ = socket.pose(socket.length, 0.5 * width)
    return mid, width


def _fits(footprint: blk.Footprint, surface: blk.Footprint, n_segments: int, placed: list,
          socket: int, spec: MapSpec) -> bool:
    """BIG's construction check: the segment budget and no overlap with the map.

    Blocks other than the parent: ``CLEARANCE`` apart, opposite carriageways included. The
    parent: their lanes may overlap only where they connect, in ``seam_zone`` (a roundabout's
    ring passes over the corner of its entry road; a junction's ways back beside its entry run
    where the parent's opposite carriageway would continue; MetaDrive checks neither), and away
    from the seam the clearance holds.
    """
    if sum(len(p.block.segments) for p in placed) + n_segments > spec.max_segments:
        return False
    parent = placed[-1]
    for other in placed[:-1]:
        if _gap(footprint, other.footprint, CLEARANCE) < CLEARANCE:
            return False
    seam = parent.block.segments[parent.block.sockets[socket]]
    centre, radius = seam_zone(seam)
    for a, b in ((surface, parent.surface), (parent.surface, surface)):
        pts = a.outline[np.linalg.norm(a.outline - centre, axis=1) > radius]
        if len(pts) and np.max(b.depth(pts)) > SEAM_DEPTH_TOLERANCE:
            return False
    seam_xy, _ = seam.end()
    far = 2.0 * spec.num_lanes * spec.lane_width + CLEARANCE + 1.0
    pts = parent.footprint.outline
    pts = pts[np.linalg.norm(pts - seam_xy, axis=1) > far]
    if len(pts) and np.min(footprint.distance(pts, CLEARANCE)) < CLEARANCE:
        return False
    pts = footprint.outline
    pts = pts[np.linalg.norm(pts - seam_xy, axis=1) > far + CLEARANCE]
    return not len(pts) or np.min(parent.footprint.distance(pts, CLEARANCE)) >= CLEARANCE


def _construct(entry: _Placed, placed: list, position: int, rng, spec: MapSpec) -> bool:
    entry.trials += 1
    parent = placed[-1]
    pose = parent.block.segments[parent.block.sockets[entry.socket]].end()
    params = spec.block_params.get(position, {})
    block = blk.build_block(entry.kind, rng, pose, spec.num_lanes, spec.lane_width, **params)
    footprint = blk.Footprint(block.segments)
    surface = blk.Footprint(block.segments, reserve=False)
    if not _fits(footprint, surface, len(block.segments), placed, entry.socket, spec):
        return False
    entry.block, entry.footprint, entry.surface = block, footprint, surface
    return True


def generate_blocks(seed: int, spec: MapSpec):
    """BIG for the full vocabulary or a block sequence.

    Returns ``(blocks, used_sockets)``: the blocks (the First block first) and, per block, the
    socket the route leaves it by (the next block's, or a random exit of the last block).
    """
    rng = np.random.default_rng(seed)
    n, w, nb = spec.num_lanes, spec.lane_width, spec.num_blocks
    first = blk.build_first(n, w)
    first_fp = blk.Footprint(first.segments)
    first_surface = blk.Footprint(first.segments, reserve=False)
    for _restart in range(MAX_RESTARTS):
        stack = [_Placed(BLOCK_FIRST, None, first, first_fp, first_surface)]
        step = "forward"
        while True:
            if step == "forward":
                if len(stack) == nb + 1:
                    break
                position = len(stack) - 1
                if spec.block_sequence is not None:
                    kind = blk.KIND_OF_ID[spec.block_sequence[position]]
                else:
                    kind = sample_block_kind(rng, spec.block_vocabulary)
                socket = int(rng.integers(len(stack[-1].block.sockets)))
                stack.append(_Placed(kind, socket))
                step = "construct"
            elif step == "construct":
                entry = stack[-1]
                ok = _construct(entry, stack[:-1], len(stack) - 2, rng, spec)
                step = "forward" if ok else ("construct" if entry.trials < MAX_TRIAL else "back")
            else:  # back: drop the block, rebuild the one before it
                stack.pop()
                if len(stack) == 1:
                    break
                stack[-1].block = stack[-1].footprint = stack[-1].surface = None
                step = "construct" if stack[-1].trials < MAX_TRIAL else "back"
        if len(stack) == nb + 1:
            blocks = [p.block for p in stack]
            used = [p.socket for p in stack[1:]] + [int(rng.integers(len(blocks[-1].sockets)))]
            return blocks, used
    raise RuntimeError(f"could not generate a map for seed {seed} with {spec}")


def _pack_blocks(blocks: list, used: list, spec: MapSpec, seed: int) -> dict[str, np.ndarray]:
    """The ``RoadMap`` arrays of a list of blocks and the route's socket in each (``seed``: the
    map's, for the stray lines' extension lengths)."""
    S, NB = spec.max_segments, spec.max_block_slots
    # Global ids: block by block, each block's route path first.
    gid, rows, paths = [], [], []
    for b, block in enumerate(blocks):
        path = block.paths[used[b]]
        order = list(path) + [i for i in range(len(block.segments)) if i not in path]
        ids = {}
        for local in order:
            ids[local] = len(rows)
            rows.append((b, local, block.segments[local]))
        gid.append(ids)
        paths.append([ids[i] for i in path])
    n = len(rows)
    if n > S:
        raise RuntimeError(f"map needs {n} segment rows, max_segments={S}")
    route = [g for p in paths for g in p]
    route_next = {a: c for a, c in zip(route[:-1], route[1:])}
    edges = []  # (from, to, offset) global
    for b, block in enumerate(blocks):
        edges += [(gid[b][a], gid[b][c], off) for a, c, off in block.edges]
        if b + 1 < len(blocks):
            socket = gid[b][block.sockets[used[b]]]
            edges += [(socket, gid[b + 1][e], 0) for e in blocks[b + 1].entries]
    out = _base_table(S, NB, spec.lane_width, route_length=len(route))
    out.update(_empty_extra_fields(S, NB))
    for i, (b, local, seg) in enumerate(rows):
        out["start_xy"][i] = seg.xy
        out["start_heading"][i] = _wrap(seg.heading)
        out["length"][i] = seg.length
        out["curvature"][i] = seg.curvature
        out["num_lanes"][i] = seg.lanes
        out["left_line"][i] = seg.left
        out["right_line"][i] = seg.right
        out["inner_line"][i] = seg.inner
        out["seg_kind"][i] = seg.kind
        out["block"][i] = b
        out["block_s0"][i] = OFF_ROUTE_BLOCK_S0
        out["valid"][i] = True
        unspawn = b + 1 < len(blocks) and local == blocks[b].socket_incoming[used[b]]
        out["spawnable"][i] = b >= 1 and seg.spawn and not unspawn
    for i in range(n):
        succ = [(c, off) for a, c, off in edges if a == i]
        succ.sort(key=lambda e: e[0] != route_next.get(i, -2))  # the route's next first (stable)
        pred = [(a, off) for a, c, off in edges if c == i]
        route_prev = route[route.index(i) - 1] if i in route and route.index(i) > 0 else -2
        pred.sort(key=lambda e: e[0] != route_prev)
        if len(succ) > MAX_SUCCESSORS or len(pred) > MAX_PREDECESSORS:
            raise AssertionError(f"segment {i}: {len(succ)} successors, {len(pred)} predecessors")
        for k, (c, off) in enumerate(succ):
            out["successors"][i, k] = c
            out["succ_lane_offset"][i, k] = off
        for k, (a, off) in enumerate(pred):
            out["predecessors"][i, k] = a
            out["pred_lane_offset"][i, k] = -off
    route_s = 0.0
    for pos, i in enumerate(route):
        out["route"][pos] = i
        out["route_s0"][pos] = route_s
        out["seg_route_pos"][i] = pos
        route_s += float(rows[i][2].length)
    for b, block in enumerate(blocks):
        block_s = 0.0
        for i in paths[b]:
            out["block_s0"][i] = block_s
            block_s += float(rows[i][2].length)
        out["block_kind"][b] = block.kind
        out["block_first_seg"][b] = paths[b][0]
        out["block_last_seg"][b] = paths[b][-1]
        out["block_length"][b] = block_s
        for k, local in enumerate(block.sockets):
            out["block_sockets"][b, k] = gid[b][local]
        for k, local in enumerate(block.accident):
            if local >= 0:
                out["block_accident_segs"][b, k] = gid[b][local]
    for k, (start, end) in enumerate(_stray_lines(blocks, seed, spec.lane_width)):
        out["stray_lines"][k] = (start, end)
        out["stray_line_valid"][k] = True
    return _with_junction_table(out, spec)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


#: Metres between MetaDrive's traffic spawn slots along a spawn road's lanes.
SPAWN_GAP = 10.0


def block_car_counts(road: RoadMap, num_blocks: int, density) -> jnp.ndarray:
    """Cars MetaDrive's ``TrafficManager`` asks for in each block after the first at
    ``density``: ``floor(floor(sum of the block's spawn roads' lane lengths / SPAWN_GAP) *
    density)``, counting every lane, accident lanes included (they only lose their slots; on an
    arc, lane j is ``1 + kappa (j + 1/2) w`` times the reference line). ``road``: one map, or a
    bank (leading map axis); returns (..., num_blocks). A reset places fewer where the free
    slots run out."""
    n = road.num_lanes.astype(jnp.float32)
    seg_lane_len = road.length * (n + road.curvature * road.lane_width * n * n / 2.0)
    seg_lane_len = jnp.where(road.valid & road.spawnable, seg_lane_len, 0.0)
    seg_block = jnp.where(road.valid & (road.block >= 1), road.block, 0)
    blocks = jnp.arange(1, num_blocks + 1)
    in_block = seg_block[..., None, :] == blocks[:, None]
    lane_len = jnp.sum(jnp.where(in_block, seg_lane_len[..., None, :], 0.0), axis=-1)
    return jnp.floor(jnp.floor(lane_len / SPAWN_GAP) * density)


def make_map_bank(seeds, spec: MapSpec, block_vocabulary: str | None = None) -> RoadMap:
    """Stack the maps of ``seeds`` into one ``RoadMap`` whose arrays have a leading map axis.

    ``block_vocabulary``, when given, replaces ``spec.block_vocabulary`` (with the default
    ``max_segments`` of that vocabulary if the spec's cannot hold its maps).
    """
    if block_vocabulary is not None and block_vocabulary != spec.block_vocabulary:
        probe = MapSpec(spec.num_blocks, spec.num_lanes, spec.lane_width, None,
                        block_vocabulary=block_vocabulary, block_sequence=spec.block_sequence,
                        block_params=spec.block_params)
        spec = MapSpec(spec.num_blocks, spec.num_lanes, spec.lane_width,
                       max(spec.max_segments, probe.max_segments),
                       block_vocabulary=block_vocabulary, block_sequence=spec.block_sequence,
                       block_params=spec.block_params)
    maps = [generate_map(int(seed), spec) for seed in seeds]
    stacked = {k: jnp.asarray(np.stack([m[k] for m in maps])) for k in maps[0]}
    return RoadMap(**stacked)

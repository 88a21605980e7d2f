"""Procedural maps from an integer seed, after MetaDrive's PG ("BIG") generator.

Host-side numpy: maps are made once, before any compile, and stacked into a ``RoadMap`` bank
(leading axis = map) that the jitted env indexes. A map is a first block (MetaDrive's
``FirstPGBlock``: a 10 m entrance road and a 40 m road, 50 m in all) followed by ``num_blocks``
blocks drawn from the block vocabulary with MetaDrive's relative probabilities (V2 table
restricted to the blocks implemented: Curve 0.3 : Straight 0.1). Each block attaches to the end of
the previous one; a block that would overlap the map is redrawn (BIG's reject-and-retry).

Block parameters (MetaDrive's ``BlockParameterSpace``):
  Straight: one road of length U(40, 80) m.
  Curve: an arc of radius U(25, 60) m and angle U(45, 135) degrees, turning left or right with
    equal probability, then a straight road of length U(40, 80) m.

The same seed always gives the same map; the generator's random stream is numpy's PCG64 seeded
with the map seed, so maps are not MetaDrive's maps for the same seed (a documented deviation).
"""
from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from envs.safedrive.road import LINE_CONTINUOUS, MAX_SUCCESSORS, RoadMap

BLOCK_FIRST, BLOCK_STRAIGHT, BLOCK_CURVE = 0, 1, 2
BLOCK_NAMES = {BLOCK_FIRST: "First", BLOCK_STRAIGHT: "Straight", BLOCK_CURVE: "Curve"}
BLOCK_PROBABILITIES = {BLOCK_CURVE: 0.3, BLOCK_STRAIGHT: 0.1}
#: Blocks MetaDrive's TrafficObjectManager may place an accident scene on.
ACCIDENT_BLOCKS = (BLOCK_STRAIGHT, BLOCK_CURVE)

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
    s = np.linspace(0.0, length, max(2, int(np.ceil(length / step)) + 1))
    psi = heading + curvature * s
    if abs(curvature) < 1e-12:
        pts = xy[None] + s[:, None] * np.array([np.cos(heading), np.sin(heading)])[None]
    else:
        half = 0.5 * curvature * s
        chord = np.where(s > 0, 2.0 * np.sin(half) / curvature, 0.0)
        mid = heading + half
        pts = xy[None] + chord[:, None] * np.stack([np.cos(mid), np.sin(mid)], -1)
    right = np.stack([np.sin(psi), -np.cos(psi)], -1)
    return pts + 0.5 * road_width * right


class MapSpec:
    """Static sizes of a map bank: they fix array shapes.

    Args:
      num_blocks: blocks after the first block (MetaDrive's ``map=3``).
      num_lanes: lanes per road.
      lane_width: metres.
      max_segments: segment rows per map (padding); must hold the longest map.
    """

    def __init__(self, num_blocks: int = 3, num_lanes: int = 3, lane_width: float = 3.5,
                 max_segments: int = 16):
        self.num_blocks = num_blocks
        self.num_lanes = num_lanes
        self.lane_width = lane_width
        self.max_segments = max_segments

    @property
    def max_block_slots(self) -> int:
        return self.num_blocks + 1


def generate_map(seed: int, spec: MapSpec) -> dict[str, np.ndarray]:
    """One map as a dict of numpy arrays with the fields of ``RoadMap`` (unbatched)."""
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


def _pack(segments, block_kinds, spec: MapSpec) -> dict[str, np.ndarray]:
    S, NB = spec.max_segments, spec.max_block_slots
    n = len(segments)
    out = dict(
        start_xy=np.zeros((S, 2), np.float32),
        start_heading=np.zeros(S, np.float32),
        length=np.zeros(S, np.float32),
        curvature=np.zeros(S, np.float32),
        num_lanes=np.zeros(S, np.int32),
        lane_width=np.full(S, spec.lane_width, np.float32),
        left_line=np.zeros(S, np.int32),
        right_line=np.zeros(S, np.int32),
        successors=np.full((S, MAX_SUCCESSORS), -1, np.int32),
        block=np.full(S, -1, np.int32),
        block_s0=np.zeros(S, np.float32),
        valid=np.zeros(S, bool),
        route=np.full(S, -1, np.int32),
        route_length=np.int32(n),
        route_s0=np.zeros(S, np.float32),
        seg_route_pos=np.full(S, -1, np.int32),
        block_kind=np.full(NB, -1, np.int32),
        block_first_seg=np.zeros(NB, np.int32),
        block_last_seg=np.zeros(NB, np.int32),
        block_length=np.zeros(NB, np.float32),
    )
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
    return out


def make_map_bank(seeds, spec: MapSpec) -> RoadMap:
    """Stack the maps of ``seeds`` into one ``RoadMap`` whose arrays have a leading map axis."""
    maps = [generate_map(int(seed), spec) for seed in seeds]
    stacked = {k: jnp.asarray(np.stack([m[k] for m in maps])) for k in maps[0]}
    return RoadMap(**stacked)

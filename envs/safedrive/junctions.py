"""Which junction lanes cross or merge: a per-map table computed once, in numpy, when a map is
built (traffic reads it to reserve its way through intersections and roundabouts).

A *junction lane* is one lane of a junction segment (an intersection connector or a roundabout
entry, ring, exit bend or link: ``SEG_CONNECTOR``/``SEG_ROUNDABOUT``). Lane ``l`` of segment ``i``
has id ``junction_first[i] + l``. For two junction lanes ``b`` and ``a`` (``b != a``),
``clear[b, a]`` is the largest arc length ``s`` (reference-line metres of ``b``'s segment) at
which ``b``'s centre line comes within ``CONFLICT_RADIUS`` of ``a``'s, and ``NO_CONFLICT`` when it
never does: a car on ``b`` whose rear has passed ``clear[b, a]`` no longer stands in the way of a
car taking ``a``. The radius (3.2 m) is less than a lane width, so parallel lanes of one road never
conflict while crossing, merging and diverging paths do. A lane never conflicts with itself
(cars in one lane follow each other).

Centre lines are sampled every ``SAMPLE_STEP`` metres; only lanes of one block are compared
(blocks never overlap).
"""
from __future__ import annotations

import numpy as np

from envs.safedrive.road import NO_CONFLICT, SEG_CONNECTOR, SEG_ROUNDABOUT

CONFLICT_RADIUS = 3.2
SAMPLE_STEP = 0.5


def lane_centre_points(xy, heading, length, curvature, d, step=SAMPLE_STEP):
    """Arc lengths ``s`` (N,) along a reference line and the points (N, 2) at offset ``d``
    metres to its right, ``step`` metres apart (reference metres), both ends included."""
    s = np.linspace(0.0, length, max(2, int(np.ceil(length / step)) + 1))
    psi = heading + curvature * s
    if abs(curvature) < 1e-12:
        ref = xy[None] + s[:, None] * np.array([np.cos(heading), np.sin(heading)])[None]
    else:
        half = 0.5 * curvature * s
        chord = 2.0 * np.sin(half) / curvature
        mid = heading + half
        ref = xy[None] + chord[:, None] * np.stack([np.cos(mid), np.sin(mid)], -1)
    right = np.stack([np.sin(psi), -np.cos(psi)], -1)
    return s, ref + d * right


def is_junction(seg_kind: np.ndarray) -> np.ndarray:
    """Whether segments of kind ``seg_kind`` (``SEG_*``) are junction segments."""
    return (seg_kind == SEG_CONNECTOR) | (seg_kind == SEG_ROUNDABOUT)


def conflict_table(table: dict, num_ids: int) -> tuple[np.ndarray, np.ndarray]:
    """``(junction_first (S,) int32, clear (num_ids, num_ids) float32)`` of one map given as
    the numpy ``RoadMap`` fields ``table``; ``num_ids`` (static) must hold every junction lane."""
    kind = np.asarray(table["seg_kind"])
    valid = np.asarray(table["valid"])
    lanes = np.asarray(table["num_lanes"])
    junction = is_junction(kind) & valid
    first = np.full(kind.shape[0], -1, np.int32)
    count = 0
    for i in np.flatnonzero(junction):
        first[i] = count
        count += int(lanes[i])
    if count > num_ids:
        raise ValueError(f"map has {count} junction lanes, the table holds {num_ids}")
    clear = np.full((num_ids, num_ids), NO_CONFLICT, np.float32)
    block = np.asarray(table["block"])
    for b in np.unique(block[junction]):
        ids, s_list, pts_list = [], [], []
        for i in np.flatnonzero(junction & (block == b)):
            for lane in range(int(lanes[i])):
                d = (lane + 0.5) * float(table["lane_width"][i])
                s, pts = lane_centre_points(np.asarray(table["start_xy"][i], np.float64),
                                            float(table["start_heading"][i]),
                                            float(table["length"][i]),
                                            float(table["curvature"][i]), d)
                ids.append(first[i] + lane)
                s_list.append(s)
                pts_list.append(pts)
        owner = np.concatenate([np.full(len(s), k) for k, s in enumerate(s_list)])
        s_all = np.concatenate(s_list)
        pts = np.concatenate(pts_list)
        sq = np.sum(pts * pts, axis=1)
        for ka, pts_a in enumerate(pts_list):
            # Squared distances of every sample to lane ka's samples, as one matrix product.
            gap2 = np.min(sq[:, None] + np.sum(pts_a * pts_a, 1)[None] - 2.0 * pts @ pts_a.T,
                          axis=1)  # (P,)
            near = (gap2 < CONFLICT_RADIUS ** 2) & (owner != ka)
            for kb in np.unique(owner[near]):
                # One sample step of slack: the true last near point may lie between samples.
                clear[ids[kb], ids[ka]] = s_all[near & (owner == kb)].max() + SAMPLE_STEP
    return first, clear

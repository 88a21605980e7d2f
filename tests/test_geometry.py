"""envs.safedrive.geometry against shapely on random boxes, circles and rays.

Random cases that sit within ``MARGIN`` of a touching configuration (where float32 and shapely's
float64 may legitimately disagree) are discarded with ``assume``, or bracketed between a shrunk
and a grown copy of the shapes.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box

from envs.safedrive import geometry

MARGIN = 1e-3  # metres
RAY_LENGTH = 200.0  # metres; longer than any distance the strategies below can produce

coordinate = st.floats(-20.0, 20.0)
angle = st.floats(-2.0 * math.pi, 2.0 * math.pi)
side = st.floats(0.2, 6.0)
radius = st.floats(0.1, 3.0)

box_overlap_jit = jax.jit(geometry.boxes_overlap)
box_circle_jit = jax.jit(geometry.box_circle_overlap)
box_segment_jit = jax.jit(geometry.box_segment_overlap)
ray_box_jit = jax.jit(geometry.ray_box_distance)
ray_circle_jit = jax.jit(geometry.ray_circle_distance)
settings_fast = settings(max_examples=100, deadline=None)


def shapely_box(cx, cy, heading, length, width, grow=0.0) -> Polygon:
    """The oriented box as a shapely polygon, built by rotating an axis-aligned one."""
    rect = box(-0.5 * length - grow, -0.5 * width - grow, 0.5 * length + grow,
               0.5 * width + grow)
    return affinity.translate(affinity.rotate(rect, heading, origin=(0, 0), use_radians=True),
                              cx, cy)


def f32(*values):
    return [jnp.asarray(v, jnp.float32) for v in values]


def test_box_corners_are_the_rotated_rectangle():
    center, heading, length, width = f32([3.0, -1.0], 0.5, 4.0, 2.0)
    corners = np.asarray(geometry.box_corners(center, heading, length, width))
    forward = 2.0 * np.array([math.cos(0.5), math.sin(0.5)])
    left = 1.0 * np.array([-math.sin(0.5), math.cos(0.5)])
    expected = np.array([[3.0, -1.0]]) + np.array(
        [forward + left, -forward + left, -forward - left, forward - left])
    np.testing.assert_allclose(corners, expected, atol=1e-5)


@settings_fast
@given(coordinate, coordinate, angle, side, side)
def test_box_corners_match_shapely_polygon(cx, cy, heading, length, width):
    corners = np.asarray(geometry.box_corners(*f32([cx, cy], heading, length, width)), float)
    polygon = Polygon(corners)
    assert polygon.exterior.is_ccw
    assert polygon.area == pytest.approx(length * width, rel=1e-4, abs=1e-4)
    assert polygon.symmetric_difference(shapely_box(cx, cy, heading, length, width)).area < 1e-3


def test_box_corners_broadcast_over_leading_dims():
    corners = geometry.box_corners(jnp.zeros((3, 5, 2)), jnp.zeros((3, 5)), jnp.ones((3, 5)),
                                   jnp.ones((3, 5)))
    assert corners.shape == (3, 5, 4, 2)


@settings_fast
@given(coordinate, coordinate, angle, side, side, coordinate, coordinate, angle, side, side)
def test_boxes_overlap_matches_shapely(ax, ay, ah, al, aw, bx, by, bh, bl, bw):
    # Pull the second box towards the first so that roughly half the cases overlap.
    bx, by = ax + 0.3 * bx, ay + 0.3 * by
    poly_a = shapely_box(ax, ay, ah, al, aw)
    poly_b = shapely_box(bx, by, bh, bl, bw)
    clearly_apart = poly_a.distance(poly_b) > MARGIN
    clearly_overlapping = shapely_box(ax, ay, ah, al, aw, grow=-MARGIN).intersects(
        shapely_box(bx, by, bh, bl, bw, grow=-MARGIN))
    assume(clearly_apart or clearly_overlapping)
    args = f32([ax, ay], ah, al, aw, [bx, by], bh, bl, bw)
    assert bool(box_overlap_jit(*args)) == clearly_overlapping
    # The test is symmetric in the two boxes.
    assert bool(box_overlap_jit(*args[4:], *args[:4])) == clearly_overlapping


def test_boxes_overlap_where_corner_tests_fail():
    """A crossing "plus" sign: no corner of either box lies inside the other."""
    args = f32([0.0, 0.0], 0.0, 6.0, 1.0, [0.0, 0.0], 0.5 * math.pi, 6.0, 1.0)
    assert bool(geometry.boxes_overlap(*args))
    # Rotated by 45 degrees and separated only along the diagonal axis of box a.
    apart = f32([0.0, 0.0], math.pi / 4, 2.0, 2.0, [2.2, 0.0], 0.0, 1.0, 1.0)
    assert not bool(geometry.boxes_overlap(*apart))


def test_boxes_overlap_broadcasts_one_against_many():
    centers = jnp.array([[0.0, 0.0], [3.0, 0.0], [10.0, 0.0]])
    result = geometry.boxes_overlap(jnp.zeros(2), 0.0, 4.0, 2.0, centers, jnp.zeros(3),
                                    jnp.full(3, 4.0), jnp.full(3, 2.0))
    assert result.tolist() == [True, True, False]


@settings_fast
@given(coordinate, coordinate, angle, side, side, coordinate, coordinate, radius)
def test_box_circle_overlap_matches_shapely(bx, by, bh, length, width, px, py, r):
    px, py = bx + 0.3 * px, by + 0.3 * py
    gap = shapely_box(bx, by, bh, length, width).distance(Point(px, py)) - r
    assume(abs(gap) > MARGIN)
    result = box_circle_jit(*f32([bx, by], bh, length, width, [px, py], r))
    assert bool(result) == (gap < 0)


def test_box_circle_overlap_near_a_corner():
    # The centre is beyond both slabs; only the distance to the corner (1, 1) decides.
    corner_gap = math.hypot(0.3, 0.3)
    near = f32([0.0, 0.0], 0.0, 2.0, 2.0, [1.3, 1.3], corner_gap + 0.01)
    far = f32([0.0, 0.0], 0.0, 2.0, 2.0, [1.3, 1.3], corner_gap - 0.01)
    assert bool(geometry.box_circle_overlap(*near))
    assert not bool(geometry.box_circle_overlap(*far))


@settings_fast
@given(coordinate, coordinate, angle, side, side, coordinate, coordinate, coordinate, coordinate,
       st.floats(0.0, 0.5))
@example(bx=0.0, by=0.0, bh=0.0, length=2.0, width=0.25, ax=0.0, ay=6.0, cx=3.0, cy=0.0,
         margin=0.375)  # past a corner: inside the grown rectangle, beyond a rounded one
def test_box_segment_overlap_matches_shapely(bx, by, bh, length, width, ax, ay, cx, cy, margin):
    """Oracle: shapely's intersection of the segment with the box grown by the margin on every
    side (a rectangle, as a thin line box meets the body); cases within MARGIN of the grown
    box's boundary are left out."""
    start, end = (bx + 0.5 * ax, by + 0.5 * ay), (bx + 0.5 * cx, by + 0.5 * cy)
    line = LineString([start, end])
    inside = shapely_box(bx, by, bh, length, width, grow=margin - MARGIN).intersects(line)
    assume(inside == shapely_box(bx, by, bh, length, width, grow=margin + MARGIN).intersects(line))
    result = box_segment_jit(*f32([bx, by], bh, length, width, start, end, margin))
    assert bool(result) == inside


def test_box_segment_overlap_on_hand_made_cases():
    unit = f32([0.0, 0.0], 0.0, 4.0, 2.0)
    cases = [(([-5.0, 0.5], [5.0, 0.5]), True),    # through the box, long side to long side
             (([-5.0, 1.2], [5.0, 1.2]), False),   # parallel, 0.2 m beside it
             (([1.9, -3.0], [1.9, 3.0]), True),    # across its front
             (([0.5, 0.2], [0.6, 0.3]), True),     # wholly inside
             (([3.0, 3.0], [3.0, 3.0]), False),    # a point outside
             (([2.5, 0.0], [5.0, 0.0]), False)]    # on its axis, beyond the front
    for (start, end), expected in cases:
        assert bool(geometry.box_segment_overlap(*unit, *f32(start, end))) == expected, (start, end)
    # The margin reaches the parallel line; a batch broadcasts.
    assert bool(geometry.box_segment_overlap(*unit, *f32([-5.0, 1.2], [5.0, 1.2]), 0.25))
    starts = jnp.array([[-5.0, 0.5], [-5.0, 1.2]])
    ends = jnp.array([[5.0, 0.5], [5.0, 1.2]])
    out = geometry.box_segment_overlap(jnp.zeros((2, 2)), jnp.zeros(2), jnp.full(2, 4.0),
                                       jnp.full(2, 2.0), starts, ends)
    assert out.tolist() == [True, False]


def shapely_ray_distance(shape, ox, oy, angle_rad) -> float:
    """Distance from the origin to the nearest point of ``shape`` on the ray, inf on a miss or
    when ``shape`` contains the origin (a body the ray starts in is not seen, as in Bullet)."""
    if shape.contains(Point(ox, oy)):
        return math.inf
    ray = LineString([(ox, oy), (ox + RAY_LENGTH * math.cos(angle_rad),
                                 oy + RAY_LENGTH * math.sin(angle_rad))])
    hit = ray.intersection(shape)
    return math.inf if hit.is_empty else Point(ox, oy).distance(hit)


def assert_bracketed(value, grown, shrunk, origin_in_margin, tol=1e-3):
    """``value`` lies between the distances to a grown and a shrunk copy of the shape. Where
    only the grown copy contains the origin (``origin_in_margin``), the origin lies within
    MARGIN of the boundary and either answer stands (a hit at about 0, or none)."""
    if origin_in_margin:
        assert math.isinf(value) or value <= shrunk + tol, (value, grown, shrunk)
        return
    assert grown - tol <= value <= shrunk + tol or (math.isinf(value) and math.isinf(shrunk)), (
        value, grown, shrunk)


def in_margin(grown_shape, shrunk_shape, ox, oy) -> bool:
    """Whether the grown copy contains the origin and the shrunk one does not."""
    origin = Point(ox, oy)
    return grown_shape.contains(origin) and not shrunk_shape.contains(origin)


@settings_fast
@given(coordinate, coordinate, angle, coordinate, coordinate, angle, side, side)
def test_ray_box_distance_matches_shapely(ox, oy, ray_angle, bx, by, bh, length, width):
    bx, by = ox + bx, oy + by
    big = shapely_box(bx, by, bh, length, width, grow=MARGIN)
    small = shapely_box(bx, by, bh, length, width, grow=-MARGIN)
    grown = shapely_ray_distance(big, ox, oy, ray_angle)
    shrunk = shapely_ray_distance(small, ox, oy, ray_angle)
    direction = [math.cos(ray_angle), math.sin(ray_angle)]
    value = float(ray_box_jit(*f32([ox, oy], direction, [bx, by], bh, length, width)))
    assert_bracketed(value, grown, shrunk, in_margin(big, small, ox, oy))


@settings_fast
@given(coordinate, coordinate, angle, coordinate, coordinate, radius)
@example(ox=0.0, oy=0.0, ray_angle=4.75, px=1.0, py=0.0, r=1.0)  # the origin on the circle
def test_ray_circle_distance_matches_shapely(ox, oy, ray_angle, px, py, r):
    px, py = ox + px, oy + py
    # Inscribed 1024-gons: within 5e-6 * r of the true circle, far inside MARGIN.
    big = Point(px, py).buffer(r + MARGIN, quad_segs=256)
    small = Point(px, py).buffer(r - MARGIN, quad_segs=256)
    grown = shapely_ray_distance(big, ox, oy, ray_angle)
    shrunk = shapely_ray_distance(small, ox, oy, ray_angle)
    direction = [math.cos(ray_angle), math.sin(ray_angle)]
    value = float(ray_circle_jit(*f32([ox, oy], direction, [px, py], r)))
    assert_bracketed(value, grown, shrunk, in_margin(big, small, ox, oy))


def test_ray_distances_on_hand_made_cases():
    origin = jnp.zeros(2)
    east, north, west = jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0]), jnp.array([-1.0, 0.0])
    # A 4 x 2 box at x = 10 facing north: its near face is at x = 10 - 1.
    box_args = (jnp.array([10.0, 0.0]), jnp.float32(0.5 * math.pi), 4.0, 2.0)
    assert float(geometry.ray_box_distance(origin, east, *box_args)) == pytest.approx(9.0)
    assert math.isinf(float(geometry.ray_box_distance(origin, west, *box_args)))
    assert math.isinf(float(geometry.ray_box_distance(origin, north, *box_args)))
    # Starting inside misses the box, whatever the direction; on its boundary reads 0.
    for direction in (east, north, west):
        assert math.isinf(float(geometry.ray_box_distance(jnp.array([10.5, 1.0]), direction,
                                                          *box_args)))
    assert float(geometry.ray_box_distance(jnp.array([9.0, 0.0]), east, *box_args)) == 0.0
    # An axis-parallel ray inside the slab (a direction component of exactly 0).
    assert float(geometry.ray_box_distance(jnp.array([0.0, 1.5]), east, *box_args)) == (
        pytest.approx(9.0))
    circle = (jnp.array([5.0, 0.0]), 1.0)
    assert float(geometry.ray_circle_distance(origin, east, *circle)) == pytest.approx(4.0)
    assert math.isinf(float(geometry.ray_circle_distance(origin, west, *circle)))
    for direction in (east, north, west):
        assert math.isinf(float(geometry.ray_circle_distance(jnp.array([5.5, 0.0]), direction,
                                                             *circle)))
    assert float(geometry.ray_circle_distance(jnp.array([4.0, 0.0]), east, *circle)) == 0.0
    # A chord: the ray at y = 0.6 enters at x = 5 - sqrt(1 - 0.36) = 4.2.
    assert float(geometry.ray_circle_distance(jnp.array([0.0, 0.6]), east, *circle)) == (
        pytest.approx(4.2, abs=1e-5))

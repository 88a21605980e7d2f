"""envs.safedrive.lidar: against an independent numpy ray caster and against MetaDrive itself.

The numpy caster intersects each ray with the four edges of every box as line segments
(parametric 2x2 solves) and with every circle in the ray's own frame: a different algorithm from
the slab method and the projected quadratic of the JAX code. Random scenes can graze a corner or
a circle tangentially, where float32 and float64 may legitimately disagree, so each reading must
lie between the caster's readings of the scene with every object grown and shrunk by ``MARGIN``.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from envs.safedrive.lidar import lidar_scan, ray_directions

NUM_RAYS = 30
MAX_RANGE = 50.0
NUM_BOXES = 6
NUM_CIRCLES = 8
MARGIN = 1e-3  # metres
TOLERANCE = 1e-4  # normalised reading, 5 mm at 50 m

scan_jit = jax.jit(functools.partial(lidar_scan, num_rays=NUM_RAYS, max_range=MAX_RANGE))
scan_batch_jit = jax.jit(jax.vmap(functools.partial(lidar_scan, num_rays=NUM_RAYS,
                                                    max_range=MAX_RANGE)))
scan_traced_range_jit = jax.jit(lidar_scan, static_argnames=("num_rays",))
settings_fast = settings(max_examples=60, deadline=None)


# ----------------------------------------------------------------------------------------------
# Independent reference caster (float64 numpy).

def _cross(ax, ay, bx, by):
    return ax * by - ay * bx


def reference_scan(origin, heading, boxes, circles, num_rays=NUM_RAYS, max_range=MAX_RANGE,
                   grow=0.0) -> np.ndarray:
    """Normalised readings by segment and ray-frame intersection.

    Args:
      origin: (2,) metres; heading: radians.
      boxes: (K, 5) rows [x, y, heading, length, width] of the valid boxes only.
      circles: (M, 3) rows [x, y, radius] of the valid circles only.
      grow: metres added to every half extent and radius (negative shrinks).

    Returns:
      (num_rays,) float64 in [0, 1].
    """
    ox, oy = float(origin[0]), float(origin[1])
    angles = heading + 2.0 * np.pi * np.arange(num_rays) / num_rays
    dx, dy = np.cos(angles), np.sin(angles)
    nearest = np.full(num_rays, np.inf)
    for x, y, h, length, width in boxes:
        half_l, half_w = 0.5 * length + grow, 0.5 * width + grow
        fx, fy = math.cos(h), math.sin(h)
        lx, ly = -fy, fx
        corners = [(x + sl * half_l * fx + sw * half_w * lx,
                    y + sl * half_l * fy + sw * half_w * ly)
                   for sl, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1))]  # counter-clockwise
        inside = all(
            _cross(qx - px, qy - py, ox - px, oy - py) >= 0.0
            for (px, py), (qx, qy) in zip(corners, corners[1:] + corners[:1]))
        if inside:  # a body the rays start in is not seen (Bullet's ray test)
            continue
        for (px, py), (qx, qy) in zip(corners, corners[1:] + corners[:1]):
            ex, ey = qx - px, qy - py
            wx, wy = px - ox, py - oy
            denom = _cross(dx, dy, ex, ey)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = _cross(wx, wy, ex, ey) / denom  # along the ray
                s = _cross(wx, wy, dx, dy) / denom  # along the edge, 0..1 on the segment
            # Rays parallel to an edge (denom 0) hit the box through another edge, if at all.
            hit = (np.abs(denom) > 1e-12) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
            nearest = np.where(hit, np.minimum(nearest, t), nearest)
    for x, y, radius in circles:
        radius = radius + grow
        wx, wy = x - ox, y - oy
        if wx * wx + wy * wy < radius * radius:
            continue
        ahead = wx * dx + wy * dy           # centre coordinate along the ray
        aside = _cross(dx, dy, wx, wy)      # and across it
        hit = (ahead > 0.0) & (np.abs(aside) <= radius)
        t = ahead - np.sqrt(np.maximum(radius * radius - aside * aside, 0.0))
        nearest = np.where(hit, np.minimum(nearest, t), nearest)
    return np.minimum(nearest / max_range, 1.0)


# ----------------------------------------------------------------------------------------------
# Random scenes: fixed slot counts so every example reuses one compiled function.

def _floats(shape, low, high):
    return arrays(np.float64, shape, elements=st.floats(low, high))


@st.composite
def scenes(draw):
    """A scene as the argument tuple of ``lidar_scan`` (float32), objects within 45 m."""
    origin = draw(_floats((2,), -10.0, 10.0))
    heading = draw(st.floats(-math.pi, math.pi))
    box_center = origin + draw(_floats((NUM_BOXES, 2), -45.0, 45.0))
    box_heading = draw(_floats((NUM_BOXES,), -math.pi, math.pi))
    box_length = draw(_floats((NUM_BOXES,), 0.3, 6.0))
    box_width = draw(_floats((NUM_BOXES,), 0.3, 3.0))
    box_valid = draw(arrays(np.bool_, (NUM_BOXES,)))
    circle_center = origin + draw(_floats((NUM_CIRCLES, 2), -45.0, 45.0))
    circle_radius = draw(_floats((NUM_CIRCLES,), 0.1, 2.0))
    circle_valid = draw(arrays(np.bool_, (NUM_CIRCLES,)))
    values = (origin, heading, box_center, box_heading, box_length, box_width, box_valid,
              circle_center, circle_radius, circle_valid)
    return tuple(np.asarray(v, np.bool_ if v.dtype == np.bool_ else np.float32)
                 if isinstance(v, np.ndarray) else np.float32(v) for v in values)


def _scene_objects(scene):
    (origin, heading, box_center, box_heading, box_length, box_width, box_valid, circle_center,
     circle_radius, circle_valid) = (np.asarray(v, np.float64) if np.asarray(v).dtype != bool
                                     else np.asarray(v) for v in scene)
    boxes = np.column_stack([box_center, box_heading, box_length, box_width])[box_valid]
    circles = np.column_stack([circle_center, circle_radius])[circle_valid]
    return origin, float(heading), boxes, circles


def reference_for(scene, grow=0.0, **kwargs):
    origin, heading, boxes, circles = _scene_objects(scene)
    return reference_scan(origin, heading, boxes, circles, grow=grow, **kwargs)


def origin_near_a_boundary(scene) -> bool:
    """Whether the origin lies inside an object grown by MARGIN but outside it shrunk by MARGIN:
    there float32 may or may not count the object as around the origin (and so unseen)."""
    origin, _, boxes, circles = _scene_objects(scene)
    ox, oy = origin
    for x, y, h, length, width in boxes:
        along = abs((ox - x) * math.cos(h) + (oy - y) * math.sin(h)) - 0.5 * length
        across = abs(-(ox - x) * math.sin(h) + (oy - y) * math.cos(h)) - 0.5 * width
        if -MARGIN < max(along, across) < MARGIN:
            return True
    return any(abs(math.hypot(ox - x, oy - y) - r) < MARGIN for x, y, r in circles)


# ----------------------------------------------------------------------------------------------
# Property tests.

@settings_fast
@given(scenes())
def test_lidar_matches_independent_caster(scene):
    assume(not origin_near_a_boundary(scene))
    readings = np.asarray(scan_jit(*scene))
    grown = reference_for(scene, grow=MARGIN)
    shrunk = reference_for(scene, grow=-MARGIN)
    assert readings.dtype == np.float32 and readings.shape == (NUM_RAYS,)
    assert np.all(readings >= grown - TOLERANCE), (readings, grown)
    assert np.all(readings <= shrunk + TOLERANCE), (readings, shrunk)


@settings_fast
@given(scenes())
def test_readings_lie_in_unit_interval_and_misses_read_exactly_one(scene):
    assume(not origin_near_a_boundary(scene))
    readings = np.asarray(scan_jit(*scene))
    assert np.all((readings >= 0.0) & (readings <= 1.0))
    clear = reference_for(scene, grow=MARGIN) >= 1.0  # no object within range, even grown
    assert np.all(readings[clear] == 1.0)


@settings(max_examples=15, deadline=None)
@given(scenes())
def test_jitted_equals_eager(scene):
    assume(not origin_near_a_boundary(scene))
    eager = np.asarray(lidar_scan(*scene, num_rays=NUM_RAYS, max_range=MAX_RANGE))
    jitted = np.asarray(scan_jit(*scene))
    # Compiled and eager code may round differently (fused multiply-adds), which can flip a ray
    # that grazes an object between hit and miss. Only such rays may differ: ones whose reading
    # changes when every object grows or shrinks by MARGIN.
    differs = np.abs(jitted - eager) > 1e-6
    grown, shrunk = reference_for(scene, grow=MARGIN), reference_for(scene, grow=-MARGIN)
    grazing = np.abs(grown - shrunk) > 1e-6
    assert not np.any(differs & ~grazing), np.flatnonzero(differs & ~grazing)
    # A scene may have several grazing rays (one circle tangent to two rays, say); whichever way
    # each flips, both readings stay between the grown and the shrunk scene's.
    for readings in (eager, jitted):
        assert np.all(readings >= grown - TOLERANCE) and np.all(readings <= shrunk + TOLERANCE)


@settings(max_examples=10, deadline=None)
@given(st.lists(scenes(), min_size=4, max_size=4))
def test_vmapped_batch_equals_per_scene_calls(scene_list):
    batch = tuple(np.stack(parts) for parts in zip(*scene_list))
    batched = np.asarray(scan_batch_jit(*batch))
    per_scene = np.stack([np.asarray(scan_jit(*scene)) for scene in scene_list])
    assert batched.shape == (4, NUM_RAYS)
    np.testing.assert_allclose(batched, per_scene, atol=1e-6)


@settings(max_examples=20, deadline=None)
@given(scenes(), st.floats(5.0, 80.0))
def test_max_range_may_be_traced(scene, max_range):
    assume(not origin_near_a_boundary(scene))
    readings = np.asarray(scan_traced_range_jit(*scene, num_rays=NUM_RAYS,
                                                max_range=np.float32(max_range)))
    grown = reference_for(scene, grow=MARGIN, max_range=max_range)
    shrunk = reference_for(scene, grow=-MARGIN, max_range=max_range)
    assert np.all(readings >= grown - TOLERANCE) and np.all(readings <= shrunk + TOLERANCE)


# ----------------------------------------------------------------------------------------------
# Hand-made scenes.

def single_object_scene(box=None, circle=None, origin=(0.0, 0.0), heading=0.0):
    """Scene tuple with one valid box [x, y, heading, length, width] and/or circle [x, y, r]."""
    box_center = np.zeros((NUM_BOXES, 2), np.float32)
    box_params = np.ones((NUM_BOXES, 3), np.float32)
    box_valid = np.zeros(NUM_BOXES, bool)
    circle_center = np.zeros((NUM_CIRCLES, 2), np.float32)
    circle_radius = np.ones(NUM_CIRCLES, np.float32)
    circle_valid = np.zeros(NUM_CIRCLES, bool)
    if box is not None:
        box_center[0], box_params[0], box_valid[0] = box[:2], box[2:], True
    if circle is not None:
        circle_center[0], circle_radius[0], circle_valid[0] = circle[:2], circle[2], True
    return (np.float32(origin), np.float32(heading), box_center, box_params[:, 0],
            box_params[:, 1], box_params[:, 2], box_valid, circle_center, circle_radius,
            circle_valid)


def test_rays_turn_counter_clockwise_from_the_heading():
    # Heading north; a car 20 m to the west (the sensor's left) faces north, 4.5 x 2 m.
    scene = single_object_scene(box=(-20.0, 0.0, 0.5 * math.pi, 4.5, 2.0),
                                heading=0.5 * math.pi)
    readings = np.asarray(jax.jit(functools.partial(lidar_scan, num_rays=8,
                                                    max_range=MAX_RANGE))(*scene))
    left_ray = 2  # of 8: 90 degrees counter-clockwise of the heading
    assert readings[left_ray] == pytest.approx((20.0 - 1.0) / MAX_RANGE, abs=1e-6)
    assert np.all(np.delete(readings, left_ray) == 1.0)


def test_ray_directions_table():
    directions = np.asarray(ray_directions(jnp.float32(0.3), 8))
    angles = 0.3 + 2.0 * np.pi * np.arange(8) / 8
    np.testing.assert_allclose(directions, np.stack([np.cos(angles), np.sin(angles)], -1),
                               atol=1e-6)


def test_nearest_object_wins_and_an_object_around_the_origin_is_not_seen():
    # A cone 10 m ahead in front of a car 30 m ahead: ray 0 sees the cone.
    scene = single_object_scene(box=(30.0, 0.0, 0.0, 4.0, 2.0), circle=(10.0, 0.0, 0.2))
    assert float(scan_jit(*scene)[0]) == pytest.approx(9.8 / MAX_RANGE, abs=1e-6)
    # MetaDrive 0.4.3, recorded: with the ego's centre over a warning triangle (radius 0.5, 0.3 m
    # off) or inside a barrier, every ray reads 1.0 for it; a cone 10 m ahead is still seen.
    inside_box = single_object_scene(box=(0.0, 0.0, 0.0, 0.3, 2.0), circle=(10.0, 0.0, 0.2))
    readings = np.asarray(scan_jit(*inside_box))
    assert readings[0] == pytest.approx(9.8 / MAX_RANGE, abs=1e-6) and np.all(readings[1:] == 1.0)
    inside_circle = single_object_scene(circle=(0.3, 0.0, 0.5))
    assert np.all(np.asarray(scan_jit(*inside_circle)) == 1.0)
    # Just outside the triangle (0.6 m off), the rays towards it read 0.1-0.25 m, as recorded.
    near = np.asarray(scan_jit(*single_object_scene(circle=(0.6, 0.0, 0.5)))) * MAX_RANGE
    assert near[0] == pytest.approx(0.1, abs=1e-5) and np.all(near[5:26] == MAX_RANGE)


def test_objects_out_of_range_read_one():
    scene = single_object_scene(box=(51.0, 0.0, 0.0, 1.0, 1.0), circle=(0.0, -50.3, 0.2))
    assert np.all(np.asarray(scan_jit(*scene)) == 1.0)


def test_invalid_slots_never_hit_whatever_they_hold():
    scene = list(single_object_scene(box=(5.0, 0.0, 0.0, 2.0, 2.0), circle=(0.0, 5.0, 1.0)))
    # Padding that would be hit or even contain the sensor, and garbage (nan) padding.
    scene[2][1:] = [[0.0, 0.0]] * 2 + [[3.0, 3.0]] * 2 + [[np.nan, np.nan]]
    scene[3][-1] = np.nan
    scene[7][1:] = [[0.0, 0.0]] * 4 + [[np.nan, 2.0]] * 3
    scene[8][1:] = 3.0
    with_padding = np.asarray(scan_jit(*scene))
    expected = reference_for(single_object_scene(box=(5.0, 0.0, 0.0, 2.0, 2.0),
                                                 circle=(0.0, 5.0, 1.0)))
    np.testing.assert_allclose(with_padding, expected, atol=1e-5)
    assert with_padding[0] == pytest.approx(4.0 / MAX_RANGE, abs=1e-6)
    scene[6][:] = False
    scene[9][:] = False
    assert np.all(np.asarray(scan_jit(*scene)) == 1.0)


def test_zero_slots_of_a_kind():
    circles_only = jax.jit(functools.partial(lidar_scan, num_rays=4, max_range=MAX_RANGE))(
        np.zeros(2, np.float32), np.float32(0.0), np.zeros((0, 2), np.float32),
        np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros(0, np.float32),
        np.zeros(0, bool), np.float32([[10.0, 0.0]]), np.float32([1.0]), np.array([True]))
    np.testing.assert_allclose(np.asarray(circles_only), [9.0 / MAX_RANGE, 1.0, 1.0, 1.0],
                               atol=1e-6)


# ----------------------------------------------------------------------------------------------
# Against MetaDrive's own readings.

CONE_RADIUS = 0.2
WARNING_TRIANGLE_RADIUS = 0.5
BARRIER_LENGTH, BARRIER_WIDTH = 0.3, 2.0  # along / across its heading (it spans the lane)


def metadrive_objects_to_slots(objects: np.ndarray) -> tuple:
    """Turn the recorded object rows into lidar slots (both kinds share the row index).

    Kinds: 1 vehicle, a ``length`` x ``width`` box; 2 cone and 3 warning triangle, circles of
    radius 0.2 and 0.5 m; 4 barrier, a box 0.3 m along its heading by 2.0 m across; 5 other,
    taken from its own fields: a box when it has a length and a width, otherwise a circle when it
    has a radius, otherwise ignored. Kind 0 rows are padding.

    Args:
      objects: (N, R, 7) rows [kind, x, y, heading, length, width, radius].

    Returns:
      box_center (N, R, 2), box_heading, box_length, box_width (N, R), box_valid (N, R) bool,
      circle_center (N, R, 2), circle_radius (N, R), circle_valid (N, R) bool; float32 arrays.
    """
    kind = objects[..., 0].astype(int)
    length, width, radius = objects[..., 4], objects[..., 5], objects[..., 6]
    other = kind == 5
    other_box = other & (length > 0) & (width > 0)
    box_valid = (kind == 1) | (kind == 4) | other_box
    circle_valid = (kind == 2) | (kind == 3) | (other & ~other_box & (radius > 0))
    box_length = np.where(kind == 4, BARRIER_LENGTH, length)
    box_width = np.where(kind == 4, BARRIER_WIDTH, width)
    circle_radius = np.select([kind == 2, kind == 3], [CONE_RADIUS, WARNING_TRIANGLE_RADIUS],
                              radius)
    center = objects[..., 1:3]
    f32 = functools.partial(np.asarray, dtype=np.float32)
    return (f32(center), f32(objects[..., 3]), f32(box_length), f32(box_width), box_valid,
            f32(center), f32(circle_radius), circle_valid)


@pytest.fixture(scope="module")
def metadrive_scenes(metadrive_data):
    path = metadrive_data / "metadrive_lidar_scenes.npz"
    assert path.is_file(), f"{path} is missing (it is part of the repository)"
    with np.load(path) as data:
        return {key: data[key] for key in ("ego", "objects", "lidar")}


def agreement(readings, reference, tol=0.02):
    return float(np.mean(np.abs(readings - reference) <= tol))


def test_agrees_with_metadrive_lidar(metadrive_scenes):
    ego, md_lidar = metadrive_scenes["ego"], metadrive_scenes["lidar"]
    num_rays = md_lidar.shape[1]
    slots = metadrive_objects_to_slots(metadrive_scenes["objects"])
    scan = jax.jit(jax.vmap(functools.partial(lidar_scan, num_rays=num_rays,
                                              max_range=MAX_RANGE)))
    readings = np.asarray(scan(np.float32(ego[:, :2]), np.float32(ego[:, 2]), *slots))

    overall = agreement(readings, md_lidar)
    on_hits = agreement(readings[md_lidar < 1.0], md_lidar[md_lidar < 1.0])
    print(f"MetaDrive lidar agreement within 0.02: {overall:.2%} of all rays, "
          f"{on_hits:.2%} of the rays MetaDrive saw hit")
    assert overall >= 0.99
    assert on_hits >= 0.97
    # The scenes discriminate: an all-miss lidar or clockwise ray order falls short.
    assert agreement(np.ones_like(md_lidar), md_lidar) < 0.95
    clockwise = readings[:, (-np.arange(num_rays)) % num_rays]
    assert agreement(clockwise, md_lidar) < 0.95


def test_agrees_with_metadrive_lidar_probes(metadrive_data):
    """MetaDrive's lidar beside and around one cone, triangle or barrier (recorded probes): an
    object around the ego centre is not seen, the cone 10 m ahead still is, and every other
    ray agrees: hit or miss on all but the 1% that graze an edge (3 of 450: MetaDrive's
    triangle is a few cm narrower), the distance to 8 cm where both hit."""
    path = metadrive_data / "lidar_probes.npz"
    assert path.is_file(), f"{path} is missing (it is part of the repository)"
    with np.load(path) as data:
        probes = {key: data[key] for key in data.files}
    sizes = {"cone": (2, CONE_RADIUS), "triangle": (3, WARNING_TRIANGLE_RADIUS), "barrier": (4, 0.0)}
    num = len(probes["kind"])
    objects = np.zeros((num, 2, 7))
    for i, kind in enumerate(probes["kind"]):
        code, radius = sizes[str(kind)]
        objects[i, 0] = [code, *probes["obj_xy"][i], probes["obj_heading"][i], 0.0, 0.0, radius]
        objects[i, 1] = [2, *probes["cone_xy"][i], 0.0, 0.0, 0.0, CONE_RADIUS]
    slots = metadrive_objects_to_slots(objects)
    scan = jax.jit(jax.vmap(functools.partial(lidar_scan, num_rays=30, max_range=MAX_RANGE)))
    readings = np.asarray(scan(np.float32(probes["ego_xy"]), np.float32(probes["ego_heading"]),
                               *slots))
    recorded = probes["lidar"]
    both_hit = (readings < 1.0) & (recorded < 1.0)
    assert np.mean((readings < 1.0) == (recorded < 1.0)) >= 0.99
    np.testing.assert_allclose(readings[both_hit] * MAX_RANGE, recorded[both_hit] * MAX_RANGE,
                               atol=0.08)
    # Probes with the ego centre inside the object (all heading 0): only the cone ahead is seen.
    dx, dy = np.abs(probes["ego_xy"] - probes["obj_xy"]).T
    radius = np.array([sizes[str(k)][1] for k in probes["kind"]])
    around = np.where(probes["kind"] == "barrier",
                      (dx < 0.5 * BARRIER_LENGTH) & (dy < 0.5 * BARRIER_WIDTH),
                      np.hypot(dx, dy) < radius)
    assert around.sum() == 5
    assert np.all(readings[around, 1:] == 1.0) and np.all(recorded[around, 1:] == 1.0)

"""Planar geometry for SafeDrive: oriented boxes, circles and rays.

Every function is pure ``jax.numpy``, works on float32 or float64 and broadcasts over any
leading dimensions (the ``...`` in the shapes below), so one call can test, e.g., every ego
against every traffic slot of a batch. Positions and lengths are in metres, angles in radians,
measured counter-clockwise from the world +x axis.

An oriented box is given by its centre, its heading (the direction of its ``length`` side) and
its ``length`` (along the heading) and ``width`` (across it). A circle is a centre and a radius.

Ray distances are ``inf`` when the ray misses. A ray that starts strictly inside an object misses
it too, as MetaDrive's lidar does: Bullet's ray test ignores a body that contains the ray's start
(an ego whose centre sits over a warning triangle, a cone or a barrier reads 1.0 on every ray for
it, recorded in MetaDrive 0.4.3, and still sees everything else). A ray that starts on the
boundary has distance 0.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def unit_vector(angle: jax.Array) -> jax.Array:
    """(cos, sin) of ``angle``.

    Args:
      angle: (...) radians.

    Returns:
      (..., 2) unit vectors.
    """
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)


def world_to_local(point: jax.Array, origin: jax.Array, heading: jax.Array) -> jax.Array:
    """Coordinates of ``point`` in the frame at ``origin`` whose +x axis points along ``heading``.

    Args:
      point: (..., 2) world metres.
      origin: (..., 2) world metres.
      heading: (...) radians.

    Returns:
      (..., 2) metres: [along heading, to the left of heading].
    """
    offset = point - origin
    cos_h, sin_h = jnp.cos(heading), jnp.sin(heading)
    along = offset[..., 0] * cos_h + offset[..., 1] * sin_h
    left = -offset[..., 0] * sin_h + offset[..., 1] * cos_h
    return jnp.stack([along, left], axis=-1)


def box_corners(center: jax.Array, heading: jax.Array, length: jax.Array,
                width: jax.Array) -> jax.Array:
    """The four corners of oriented boxes, counter-clockwise from front-left.

    Args:
      center: (..., 2) world metres.
      heading: (...) radians, direction of the length side.
      length: (...) metres along the heading.
      width: (...) metres across the heading.

    Returns:
      (..., 4, 2) world metres: front-left, rear-left, rear-right, front-right.
    """
    forward = unit_vector(heading) * (0.5 * length)[..., None]  # (..., 2)
    left = unit_vector(heading + 0.5 * jnp.pi) * (0.5 * width)[..., None]
    signs = jnp.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]], dtype=center.dtype)
    return (center[..., None, :]
            + signs[:, 0:1] * forward[..., None, :]
            + signs[:, 1:2] * left[..., None, :])


def boxes_overlap(center_a: jax.Array, heading_a: jax.Array, length_a: jax.Array,
                  width_a: jax.Array, center_b: jax.Array, heading_b: jax.Array,
                  length_b: jax.Array, width_b: jax.Array) -> jax.Array:
    """Whether two oriented boxes overlap, by the separating-axis theorem.

    For two rectangles only four axes can separate them: the two edge normals of each box. Along
    each axis the boxes overlap when the distance between the projected centres is at most the
    sum of the projected half-extents. Touching boxes (a gap of exactly 0) count as overlapping.

    Args:
      center_a, center_b: (..., 2) world metres.
      heading_a, heading_b: (...) radians.
      length_a, width_a, length_b, width_b: (...) metres.

    Returns:
      (...) bool.
    """
    # Trigonometry at the inputs' own shapes; the barrier keeps XLA from fusing it into the
    # broadcast pairwise kernel, where it would be recomputed for every pair.
    axis_a, axis_b = jax.lax.optimization_barrier((unit_vector(heading_a), unit_vector(heading_b)))
    offset = center_b - center_a

    def dot(u, v):
        return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    # |cos| and |sin| of the angle between the boxes: the projections of one box's axes on the
    # other's, the same for both boxes.
    cos_ab, sin_ab = jnp.abs(dot(axis_a, axis_b)), jnp.abs(cross(axis_a, axis_b))
    half_la, half_wa, half_lb, half_wb = 0.5 * length_a, 0.5 * width_a, 0.5 * length_b, 0.5 * width_b
    # Separating axes: each box's heading (projection = dot) and its normal (= cross).
    overlap = jnp.abs(dot(offset, axis_a)) <= half_la + half_lb * cos_ab + half_wb * sin_ab
    overlap &= jnp.abs(cross(axis_a, offset)) <= half_wa + half_lb * sin_ab + half_wb * cos_ab
    overlap &= jnp.abs(dot(offset, axis_b)) <= half_lb + half_la * cos_ab + half_wa * sin_ab
    overlap &= jnp.abs(cross(axis_b, offset)) <= half_wb + half_la * sin_ab + half_wa * cos_ab
    return overlap


def box_segment_overlap(center: jax.Array, heading: jax.Array, length: jax.Array,
                        width: jax.Array, start: jax.Array, end: jax.Array,
                        margin: jax.Array | float = 0.0) -> jax.Array:
    """Whether line segments come within ``margin`` of oriented boxes (the segment clipped to
    the box grown by ``margin`` on every side, Liang-Barsky).

    Args:
      center: (..., 2) box centres, world metres; heading: (...) radians; length, width: (...)
        metres along and across the heading.
      start, end: (..., 2) the segments' end points, world metres.
      margin: metres (the half thickness of a line).

    Returns:
      (...) bool.
    """
    p0 = world_to_local(start, center, heading)
    delta = world_to_local(end, center, heading) - p0
    half = jnp.stack([0.5 * length + margin, 0.5 * width + margin], axis=-1)
    flat = jnp.abs(delta) < 1e-9
    safe = jnp.where(flat, 1.0, delta)
    u_a, u_b = (-half - p0) / safe, (half - p0) / safe
    lo = jnp.where(flat, -jnp.inf, jnp.minimum(u_a, u_b))
    hi = jnp.where(flat, jnp.where(jnp.abs(p0) <= half, jnp.inf, -jnp.inf), jnp.maximum(u_a, u_b))
    enter = jnp.maximum(jnp.max(lo, axis=-1), 0.0)
    leave = jnp.minimum(jnp.min(hi, axis=-1), 1.0)
    return enter <= leave


def box_circle_overlap(center: jax.Array, heading: jax.Array, length: jax.Array,
                       width: jax.Array, circle_center: jax.Array,
                       radius: jax.Array) -> jax.Array:
    """Whether an oriented box and a disc overlap (touching counts).

    The circle centre is clamped into the box in the box frame; the clamped point is the box
    point nearest to the centre, so they overlap iff it lies within ``radius``.

    Args:
      center: (..., 2) box centre, world metres.
      heading: (...) box heading, radians.
      length, width: (...) box size, metres.
      circle_center: (..., 2) world metres.
      radius: (...) metres.

    Returns:
      (...) bool.
    """
    local = world_to_local(circle_center, center, heading)
    half = jnp.stack([0.5 * length, 0.5 * width], axis=-1)
    gap = local - jnp.clip(local, -half, half)
    return jnp.sum(gap * gap, axis=-1) <= radius * radius


def ray_aabb_distance(center_x: jax.Array, center_y: jax.Array, dir_x: jax.Array,
                      dir_y: jax.Array, half_length: jax.Array,
                      half_width: jax.Array) -> jax.Array:
    """Ray-box distance in the box's own frame (slab method), with the ray starting at (0, 0).

    This is the primitive :func:`ray_box_distance` and the lidar share: the caller has already
    expressed the box centre and the ray direction in a frame whose x axis is the box heading.
    Arguments are separate components (not (..., 2) arrays) so a fused kernel reads no stacked
    temporaries.

    The ray ``t * dir`` is inside the x slab for ``t`` between ``(cx - hl) / dx`` and
    ``(cx + hl) / dx`` (in either order); likewise for y. It hits when the two intervals
    intersect at some ``t >= 0``. A component of exactly 0 makes the reciprocal ``inf``, which
    gives an unbounded interval when the origin lies strictly inside that slab and an empty one
    when it lies outside, so axis-parallel rays need no special case. (An origin exactly on a slab
    plane of a parallel ray gives ``0 * inf = nan``, read as a miss: a grazing touch.)

    Args:
      center_x, center_y: (...) box centre relative to the ray origin, box frame, metres.
      dir_x, dir_y: (...) unit ray direction in the box frame.
      half_length, half_width: (...) non-negative half extents along the box x and y axes,
        metres.

    Returns:
      (...) distance in metres to the first point of the box on the ray (0 with the origin on
      its boundary), ``inf`` if the ray misses or starts inside the box.
    """
    inv_x = 1.0 / dir_x
    inv_y = 1.0 / dir_y
    tx_a = (center_x - half_length) * inv_x
    tx_b = (center_x + half_length) * inv_x
    ty_a = (center_y - half_width) * inv_y
    ty_b = (center_y + half_width) * inv_y
    t_enter = jnp.maximum(jnp.minimum(tx_a, tx_b), jnp.minimum(ty_a, ty_b))
    t_exit = jnp.minimum(jnp.maximum(tx_a, tx_b), jnp.maximum(ty_a, ty_b))
    hit = (t_enter <= t_exit) & (t_enter >= 0.0)  # t_enter < 0 <= t_exit: starts inside
    return jnp.where(hit, t_enter, jnp.inf)


def ray_box_distance(origin: jax.Array, direction: jax.Array, center: jax.Array,
                     heading: jax.Array, length: jax.Array, width: jax.Array) -> jax.Array:
    """Distance along rays to oriented boxes.

    Args:
      origin: (..., 2) ray start, world metres.
      direction: (..., 2) unit ray direction, world frame.
      center: (..., 2) box centre, world metres.
      heading: (...) box heading, radians.
      length, width: (...) box size, metres.

    Returns:
      (...) metres to the first hit, ``inf`` on a miss or when ``origin`` is inside the box.
    """
    local_center = world_to_local(center, origin, heading)
    cos_h, sin_h = jnp.cos(heading), jnp.sin(heading)
    dir_x = direction[..., 0] * cos_h + direction[..., 1] * sin_h
    dir_y = -direction[..., 0] * sin_h + direction[..., 1] * cos_h
    return ray_aabb_distance(local_center[..., 0], local_center[..., 1], dir_x, dir_y,
                             0.5 * length, 0.5 * width)


def ray_circle_distance_from_offset(along: jax.Array, clearance: jax.Array) -> jax.Array:
    """Ray-circle distance from two precomputed scalars, with the ray starting at (0, 0).

    The primitive :func:`ray_circle_distance` and the lidar share. With ``p`` the circle centre
    relative to the ray origin and ``d`` the unit direction, points ``t * d`` on the circle solve
    ``t^2 - 2 t (p.d) + |p|^2 - r^2 = 0``; the nearer root is ``p.d - sqrt((p.d)^2 - c)`` with
    ``c = |p|^2 - r^2``. When ``c > 0`` (origin outside) both roots share the sign of ``p.d``, so
    the circle is ahead only if ``p.d >= 0``; when ``c < 0`` the origin is inside: a miss.

    Args:
      along: (...) ``p.d``, metres: how far along the ray the centre projects.
      clearance: (...) ``|p|^2 - r^2``, square metres. ``+inf`` makes a circle no ray hits
        (used to mask padding slots).

    Returns:
      (...) metres to the first hit, ``inf`` on a miss or when the origin is inside the circle.
    """
    discriminant = along * along - clearance
    hit = (discriminant >= 0.0) & (along >= 0.0) & (clearance >= 0.0)
    nearest = along - jnp.sqrt(jnp.maximum(discriminant, 0.0))
    return jnp.where(hit, jnp.maximum(nearest, 0.0), jnp.inf)


def ray_circle_distance(origin: jax.Array, direction: jax.Array, circle_center: jax.Array,
                        radius: jax.Array) -> jax.Array:
    """Distance along rays to circles.

    Args:
      origin: (..., 2) ray start, world metres.
      direction: (..., 2) unit ray direction, world frame.
      circle_center: (..., 2) world metres.
      radius: (...) metres.

    Returns:
      (...) metres to the first hit, ``inf`` on a miss or when ``origin`` is inside the circle.
    """
    offset = circle_center - origin
    along = offset[..., 0] * direction[..., 0] + offset[..., 1] * direction[..., 1]
    clearance = offset[..., 0] ** 2 + offset[..., 1] ** 2 - radius * radius
    return ray_circle_distance_from_offset(along, clearance)

"""MetaDrive-style 2D lidar: evenly spaced rays against oriented boxes and circles.

MetaDrive's lidar (``component/sensors/lidar.py``) casts ``num_lasers`` rays from the vehicle
centre; ray i points at ``heading + 2*pi*i/num_lasers`` (counter-clockwise, i = 0 straight
ahead) and reads ``distance / max_range``, 1.0 when nothing is hit. It sees vehicles and traffic
objects (cones, warning triangles, barriers), never road edges. Here vehicles and barriers are
oriented boxes and cones and triangles are circles; the caller leaves its own body out.

Cost is O(num_rays * (K + M)) per scan with no culling. Measured on the project's 2-core CPU
(``experiments/bench_lidar.py``), nearest-N culling with ``lax.top_k`` was slower than testing
every slot, and it could not be exact once more than N objects are in range.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.safedrive.geometry import ray_aabb_distance, ray_circle_distance_from_offset


def ray_directions(heading: jax.Array, num_rays: int) -> jax.Array:
    """Unit directions of the lidar rays, world frame.

    Args:
      heading: () radians, the sensor heading.
      num_rays: static number of rays.

    Returns:
      (num_rays, 2): ray i at angle ``heading + 2*pi*i/num_rays``.
    """
    cos_table, sin_table = _direction_table(num_rays)
    cos_h, sin_h = jnp.cos(heading), jnp.sin(heading)
    return jnp.stack([cos_table * cos_h - sin_table * sin_h,
                      cos_table * sin_h + sin_table * cos_h], axis=-1)


def _direction_table(num_rays: int) -> tuple[np.ndarray, np.ndarray]:
    """(cos, sin) of ``2*pi*i/num_rays``, both (num_rays,) float32, computed once in numpy."""
    angles = 2.0 * np.pi * np.arange(num_rays) / num_rays
    return np.cos(angles).astype(np.float32), np.sin(angles).astype(np.float32)


def lidar_scan(origin: jax.Array, heading: jax.Array,
               box_center: jax.Array, box_heading: jax.Array, box_length: jax.Array,
               box_width: jax.Array, box_valid: jax.Array,
               circle_center: jax.Array, circle_radius: jax.Array, circle_valid: jax.Array,
               num_rays: int, max_range: float | jax.Array) -> jax.Array:
    """Normalised lidar readings of one sensor against K boxes and M circles.

    Jit with ``num_rays`` static; ``max_range`` may be traced. Batch over environments with
    ``jax.vmap``. Slots whose ``*_valid`` flag is False are never hit, whatever they hold.

    Args:
      origin: (2,) sensor position, world metres.
      heading: () sensor heading, radians.
      box_center: (K, 2) world metres.
      box_heading: (K,) radians, direction of each box's length side.
      box_length: (K,) metres along the box heading.
      box_width: (K,) metres across it.
      box_valid: (K,) bool.
      circle_center: (M, 2) world metres.
      circle_radius: (M,) metres.
      circle_valid: (M,) bool.
      num_rays: static number of rays, evenly spread over 360 degrees.
      max_range: metres.

    Returns:
      (num_rays,) float32 in [0, 1]: ray i (at ``heading + 2*pi*i/num_rays``, counter-clockwise)
      reads the distance to the nearest object it hits divided by ``max_range``, exactly 1.0
      when it hits nothing within ``max_range``; an object that contains ``origin`` is not seen
      (MetaDrive's lidar ignores a body its rays start in).
    """
    dtype = jnp.result_type(box_center.dtype, circle_center.dtype, jnp.float32)
    cos_table, sin_table = _direction_table(num_rays)

    # Per-object and per-ray quantities, O(K + M + num_rays). The optimisation barrier makes XLA
    # materialise them: otherwise it fuses them into the (objects, rays) kernel and recomputes
    # the trigonometry of every box once per ray.
    cos_h, sin_h = jnp.cos(heading), jnp.sin(heading)
    ray_x = cos_table * cos_h - sin_table * sin_h
    ray_y = cos_table * sin_h + sin_table * cos_h

    axis_x, axis_y = jnp.cos(box_heading), jnp.sin(box_heading)
    offset_x = box_center[:, 0] - origin[0]
    offset_y = box_center[:, 1] - origin[1]
    # An infinitely far centre makes every slab interval lie at +-inf, a miss on every ray
    # (see ray_aabb_distance), so padding costs no per-ray masking.
    local_x = jnp.where(box_valid, offset_x * axis_x + offset_y * axis_y, jnp.inf)
    local_y = -offset_x * axis_y + offset_y * axis_x
    half_length, half_width = 0.5 * box_length, 0.5 * box_width

    circle_x = circle_center[:, 0] - origin[0]
    circle_y = circle_center[:, 1] - origin[1]
    # An infinite clearance makes the discriminant -inf: a miss on every ray.
    clearance = jnp.where(circle_valid,
                          circle_x * circle_x + circle_y * circle_y - circle_radius ** 2, jnp.inf)

    (ray_x, ray_y, axis_x, axis_y, local_x, local_y, half_length, half_width, circle_x, circle_y,
     clearance) = jax.lax.optimization_barrier(
        (ray_x, ray_y, axis_x, axis_y, local_x, local_y, half_length, half_width, circle_x,
         circle_y, clearance))

    # (objects, rays) kernels reduced over objects; objects on the major axis measured fastest.
    nearest = jnp.full((num_rays,), max_range, dtype)
    if box_center.shape[0] > 0:
        ray_x_in_box = ray_x[None, :] * axis_x[:, None] + ray_y[None, :] * axis_y[:, None]
        ray_y_in_box = ray_y[None, :] * axis_x[:, None] - ray_x[None, :] * axis_y[:, None]
        box_distance = ray_aabb_distance(local_x[:, None], local_y[:, None], ray_x_in_box,
                                         ray_y_in_box, half_length[:, None], half_width[:, None])
        nearest = jnp.minimum(nearest, box_distance.min(axis=0))
    if circle_center.shape[0] > 0:
        along = ray_x[None, :] * circle_x[:, None] + ray_y[None, :] * circle_y[:, None]
        circle_distance = ray_circle_distance_from_offset(along, clearance[:, None])
        nearest = jnp.minimum(nearest, circle_distance.min(axis=0))
    return jnp.clip(nearest / max_range, 0.0, 1.0).astype(jnp.float32)

"""Elementary functions that vectorise on XLA's CPU backend.

XLA lowers ``jnp.arctan2`` on CPU to a scalar call per element: about 29 ns each on this
project's machine against 1.3 ns for the polynomial below (``(1024, 24)`` arrays: 0.71 ms against
0.03 ms), and the simulator takes an arc-length angle for every segment and car of every env at
every step. The polynomial is Cephes' single-precision ``atanf`` (range reduction to
``[0, tan(pi/8)]``, a degree-9 odd polynomial): within 3e-7 rad of the exact value.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

_TAN_PI_8 = 0.41421356237309503


def atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """The angle (radians, in ``[-pi, pi]``) of the point ``(x, y)``; shapes broadcast.

    Matches ``numpy.arctan2`` to 3e-7 rad on finite inputs, signed zeros included
    (``atan2(-0., -1.) = -pi``, ``atan2(0., 0.) = 0``); NaN in, NaN out. Infinite inputs are
    outside its domain (the simulator never passes them).
    """
    y, x = jnp.asarray(y), jnp.asarray(x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    ratio = small / jnp.where(big > 0, big, 1.0)  # tan of the angle folded into [0, pi/4]
    upper = ratio > _TAN_PI_8
    u = jnp.where(upper, (ratio - 1.0) / (ratio + 1.0), ratio)  # tan(angle - pi/4) above pi/8
    z = u * u
    poly = ((((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z
             - 3.33329491539e-1) * z * u + u)
    angle = jnp.where(upper, poly + 0.25 * jnp.pi, poly)
    angle = jnp.where(ay > ax, 0.5 * jnp.pi - angle, angle)
    angle = jnp.where(jnp.signbit(x), jnp.pi - angle, angle)
    return jnp.where(jnp.signbit(y), -angle, angle)

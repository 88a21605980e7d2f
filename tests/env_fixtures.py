"""Shared, compile-once pieces for the SafeDrive env tests.

JAX compiles dominate the env tests, so every module imports its env, params and jitted functions
from here: each function below is jitted once per process with fixed shapes and reused by every
test (``EnvParams`` variants share one compile, since they differ in leaf values only).

Shapes used everywhere: ``RESET_BATCH`` keys for batched resets, ``AUTO_BATCH`` envs for the
auto-reset wrapper, ``OPEN_STEPS`` steps for open-loop rollouts, ``CTRL_BATCH`` x ``CTRL_STEPS``
for the scripted lane keeper.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import math

import numpy as np
from shapely import affinity
from shapely.geometry import Point, Polygon, box

import envs
from envs.safedrive import controllers
from envs.safedrive.road import single_segment_road  # noqa: F401  (the tests import it from here)

ENV = envs.make("SafeDrive-v0")
CONFIG = ENV.config

RESET_BATCH = 64
AUTO_BATCH = 8
OPEN_STEPS = 32
CTRL_BATCH = 20
CTRL_STEPS = 700


@functools.lru_cache(maxsize=None)
def params(**overrides):
    """Validated params on the training bank (cached; keyword values must be hashable)."""
    return ENV.make_params(**overrides)


@functools.lru_cache(maxsize=None)
def unseen_bank_params():
    return ENV.test_params


EMPTY = dict(traffic_density=0.0, accident_prob=0.0)  # no traffic, no accidents
ACCIDENTS_ONLY = dict(traffic_density=0.0, accident_prob=1.0)

reset1 = jax.jit(ENV.reset)
step1 = jax.jit(ENV.step)
reset_batch = jax.jit(jax.vmap(ENV.reset, in_axes=(0, None)))


def road(states, p):
    """The map(s) of ``states`` (one env or a batch) drawn from the bank of ``p``."""
    return ENV.with_road(states, p).road


def keys(seed: int, n: int) -> jax.Array:
    return jax.random.split(jax.random.key(seed), n)


def _rollout_open(state, actions, p):
    def body(st, a):
        st, ts = ENV.step(st, a, p)
        return st, (st, ts)

    return jax.lax.scan(body, state, actions)


#: (state, actions (OPEN_STEPS, 2), params) -> (final state, (states, timesteps) per step).
rollout_open = jax.jit(_rollout_open)


def _rollout_ctrl(state, lane, target_speed, p):
    def body(st, _):
        a = controllers.route_following_action(st, p, target_speed, lane=lane)
        st, ts = ENV.step(st, a, p)
        t = st.traffic
        extra = dict(action=a, speed=st.ego.kin.speed, d=st.ego.d, seg=st.ego.seg,
                     car_xy=t.xy, car_heading=t.heading, car_valid=t.valid, car_active=t.active,
                     car_d=t.d, car_seg=t.seg, car_speed=t.speed)
        return st, (ts, extra)

    return jax.lax.scan(body, state, None, length=CTRL_STEPS)


#: Batched lane keeper: (states (CTRL_BATCH,), lanes (CTRL_BATCH,) float, target speeds
#: (CTRL_BATCH,) m/s, params) -> (final states, (timesteps, extras) of shape (B, T, ...)).
rollout_ctrl = jax.jit(jax.vmap(_rollout_ctrl, in_axes=(0, 0, 0, None)))


@functools.lru_cache(maxsize=None)
def auto_batch_fn(num_envs: int, large_slots: int | None = None):
    """``(AutoResetBatch(ENV, num_envs, large_slots), run)`` with ``run(keys (B,), actions
    (T, B, 2), params)`` a jitted reset from the per-env keys plus a scan of the wrapper's
    ``step``, returning (final batch state, timesteps (T, B, ...))."""
    batch = envs.AutoResetBatch(ENV, num_envs, large_slots=large_slots)

    def run(env_keys, actions, p):
        states, _ = batch.reset_from_keys(env_keys, p)

        def body(st, a):
            st, ts = batch.step(st, a, p)
            return st, ts

        return jax.lax.scan(body, states, actions)

    return batch, jax.jit(run)


def tree_index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def tree_stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _leaf_to_numpy(x):
    if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(x))
    return np.asarray(x)


def to_numpy(tree):
    """Every leaf as a numpy array (PRNG keys as their raw key data)."""
    return jax.tree_util.tree_map(_leaf_to_numpy, tree)


def float_leaves(tree):
    """The floating-point leaves of a pytree (PRNG keys and ints left out)."""
    out = []
    for leaf in jax.tree_util.tree_leaves(tree):
        if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jnp.floating):
            out.append(leaf)
    return out


# ----------------------------------------------------------------------------- shapely oracles
def shapely_box(cx, cy, heading, length, width) -> Polygon:
    rect = box(-0.5 * length, -0.5 * width, 0.5 * length, 0.5 * width)
    return affinity.translate(affinity.rotate(rect, float(heading), origin=(0, 0),
                                              use_radians=True), float(cx), float(cy))


def shapely_circle(cx, cy, r):
    return Point(float(cx), float(cy)).buffer(float(r), quad_segs=32)


def map_row(maps, i):
    """Map ``i`` of a bank as a dict of numpy arrays (``junction_row``, set only on an env's view
    of its bank, left out)."""
    return {k: np.asarray(v)[i] for k, v in vars(maps).items() if v is not None}


def segment_polygon(m, seg, step: float = 0.5, d0: float = 0.0, d1: float | None = None) -> Polygon:
    """The road surface of segment ``seg`` of map dict ``m`` between offsets d0 and d1 (default:
    the whole road), as a shapely polygon sampled every ``step`` metres, computed in float64
    from closed forms independent of ``envs.safedrive.road``."""
    x0, y0 = (float(v) for v in m["start_xy"][seg])
    psi0 = float(m["start_heading"][seg])
    length = float(m["length"][seg])
    kappa = float(m["curvature"][seg])
    width = float(m["num_lanes"][seg] * m["lane_width"][seg])
    d1 = width if d1 is None else d1
    s = np.linspace(0.0, length, max(2, int(np.ceil(length / step)) + 1))
    if abs(kappa) < 1e-12:
        px = x0 + s * np.cos(psi0)
        py = y0 + s * np.sin(psi0)
    else:
        rho = 1.0 / kappa
        cx, cy = x0 - rho * np.sin(psi0), y0 + rho * np.cos(psi0)
        ang = psi0 + kappa * s
        px = cx + rho * np.sin(ang)
        py = cy - rho * np.cos(ang)
    psi = psi0 + kappa * s
    rx, ry = np.sin(psi), -np.cos(psi)  # right normal
    left = np.stack([px + d0 * rx, py + d0 * ry], -1)
    right = np.stack([px + d1 * rx, py + d1 * ry], -1)
    return Polygon(np.concatenate([left, right[::-1]]))


def closed_form_point(m, seg, s, d):
    """Float64 world point and heading at Frenet (s, d) of segment ``seg``: the arc through its
    centre (d to the right of the reference line)."""
    x0, y0 = (float(v) for v in m["start_xy"][seg])
    psi0 = float(m["start_heading"][seg])
    kappa = float(m["curvature"][seg])
    psi = psi0 + kappa * s
    if abs(kappa) < 1e-12:
        px, py = x0 + s * math.cos(psi0), y0 + s * math.sin(psi0)
    else:
        rho = 1.0 / kappa
        cx, cy = x0 - rho * math.sin(psi0), y0 + rho * math.cos(psi0)
        px, py = cx + rho * math.sin(psi), cy - rho * math.cos(psi)
    return np.array([px + d * math.sin(psi), py - d * math.cos(psi)]), psi

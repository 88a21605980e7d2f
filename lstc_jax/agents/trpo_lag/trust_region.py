"""TRPO's trust-region step: conjugate gradient on the Fisher matrix and a backtracking search.

Pure functions of flat parameter vectors (``jax.flatten_util.ravel_pytree``), jit-compatible.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def conjugate_gradient(matvec: Callable[[jax.Array], jax.Array], b: jax.Array, iterations: int,
                       residual_tol: float = 1e-10) -> jax.Array:
    """Approximate ``A^-1 b`` for a symmetric positive-definite ``A`` given as ``matvec``, in
    ``iterations`` CG steps (fewer once the squared residual falls under ``residual_tol``; the
    loop still runs, with its steps masked, so the shape of the computation is fixed)."""

    def step(carry, _):
        x, r, p, rr = carry
        active = rr > residual_tol
        ap = matvec(p)
        alpha = rr / jnp.maximum(jnp.vdot(p, ap), 1e-30)
        x_new = x + alpha * p
        r_new = r - alpha * ap
        rr_new = jnp.vdot(r_new, r_new)
        p_new = r_new + (rr_new / jnp.maximum(rr, 1e-30)) * p
        keep = lambda new, old: jnp.where(active, new, old)
        return (keep(x_new, x), keep(r_new, r), keep(p_new, p), keep(rr_new, rr)), None

    x0 = jnp.zeros_like(b)
    (x, _, _, _), _ = jax.lax.scan(step, (x0, b, b, jnp.vdot(b, b)), None, length=iterations)
    return x


def backtracking_line_search(objective: Callable[[jax.Array], jax.Array],
                             kl: Callable[[jax.Array], jax.Array], theta: jax.Array,
                             full_step: jax.Array, max_kl: float | jax.Array, steps: int,
                             decay: float) -> tuple[jax.Array, jax.Array]:
    """The first of ``theta + decay**j * full_step`` (j = 0 .. steps-1) whose ``objective`` (to
    maximise) is finite and above ``objective(theta)`` and whose ``kl`` from ``theta`` is finite
    and at most ``max_kl``; ``theta`` itself when none is. Returns ``(theta_new, fraction)``, the
    fraction of ``full_step`` taken (0 when rejected)."""
    before = objective(theta)

    def acceptable(fraction):
        candidate = theta + fraction * full_step
        gain = objective(candidate) - before
        divergence = kl(candidate)
        return jnp.isfinite(gain) & (gain > 0) & jnp.isfinite(divergence) & (divergence <= max_kl)

    def cond(carry):
        j, accepted = carry
        return (j < steps) & ~accepted

    def body(carry):
        j, _ = carry
        return j + 1, acceptable(decay ** j.astype(jnp.float32))

    j, accepted = jax.lax.while_loop(cond, body, (jnp.int32(0), jnp.bool_(False)))
    fraction = jnp.where(accepted, decay ** (j - 1).astype(jnp.float32), 0.0)
    return theta + fraction * full_step, fraction

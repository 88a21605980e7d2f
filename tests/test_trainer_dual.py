"""The dual steps move each multiplier the right way and never below 0."""
import math

import jax.numpy as jnp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lstc_jax.dual import episode_cost_estimate, long_term_dual_step, short_term_dual_step

# float32 values without subnormals (XLA:CPU flushes those to zero).
multiplier = st.floats(0.0, 100.0, width=32, allow_subnormal=False)
step_size = st.floats(0.0, 10.0, width=32, allow_subnormal=False)
cost = st.floats(0.0, 1000.0, width=32, allow_subnormal=False)
signal = st.floats(-100.0, 100.0, width=32, allow_subnormal=False)
f32 = jnp.float32


@settings(max_examples=200, deadline=None)
@given(lam=multiplier, episode_cost=cost, limit=cost, alpha=step_size)
def test_long_term_step_direction_and_projection(lam, episode_cost, limit, alpha):
    new = float(long_term_dual_step(f32(lam), f32(episode_cost), f32(limit), f32(alpha)))
    assert new >= 0.0
    expected = max(0.0, float(f32(lam)) + float(f32(alpha)) * (float(f32(episode_cost)) - float(f32(limit))))
    assert new == pytest.approx(expected, rel=1e-5, abs=1e-5)
    if episode_cost > limit:
        assert new >= float(f32(lam))  # violated: lambda_l does not fall
    if episode_cost < limit:
        assert new <= float(f32(lam))  # satisfied: lambda_l does not rise


@settings(max_examples=200, deadline=None)
@given(lam=multiplier, violation=signal, alpha=step_size)
def test_short_term_step_direction_and_projection(lam, violation, alpha):
    new = float(short_term_dual_step(f32(lam), f32(violation), f32(alpha)))
    assert new >= 0.0
    if violation > 0:
        assert new >= float(f32(lam))
    if violation < 0:
        assert new <= float(f32(lam))
    expected = max(0.0, float(f32(lam)) + float(f32(alpha)) * float(f32(violation)))
    assert new == pytest.approx(expected, rel=1e-5, abs=1e-5)


def test_strict_moves():
    assert float(long_term_dual_step(f32(0.1), f32(3.0), f32(1.0), f32(0.025))) == pytest.approx(0.15)
    assert float(long_term_dual_step(f32(0.01), f32(0.0), f32(1.0), f32(0.025))) == 0.0
    assert float(short_term_dual_step(f32(0.5), f32(2.0), f32(0.01))) == pytest.approx(0.52)
    assert float(short_term_dual_step(f32(0.0), f32(-5.0), f32(0.01))) == 0.0


def test_episode_cost_before_any_episode_is_the_limit_not_nan():
    estimate = float(episode_cost_estimate(f32(0.0), jnp.int32(0), f32(2.5)))
    assert estimate == 2.5 and not math.isnan(estimate)
    # ... so the long-term step leaves lambda_l where it is.
    assert float(long_term_dual_step(f32(0.1), f32(estimate), f32(2.5), f32(0.025))) == pytest.approx(0.1)
    assert float(episode_cost_estimate(f32(6.0), jnp.int32(3), f32(2.5))) == pytest.approx(2.0)

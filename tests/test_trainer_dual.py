"""The dual steps move each multiplier the right way and never below 0."""
import collections
import math

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lstc_jax.dual import (PID_DELAY, batch_rate_cost_estimate, dual_step, episode_cost_estimate,
                           init_dual, long_term_dual_step, short_term_dual_step)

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


def _adam_by_hand(violations, lam0, lr):
    """torch.optim.Adam's update on the multiplier (ascent on the violation), then max(0, .)."""
    m = v = 0.0
    lam = lam0
    out = []
    for t, g in enumerate(violations, start=1):
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        m_hat, v_hat = m / (1 - 0.9**t), v / (1 - 0.999**t)
        lam = max(0.0, lam + lr * m_hat / (math.sqrt(v_hat) + 1e-8))
        out.append(lam)
    return out


@pytest.mark.parametrize("violations", [[99.0, 99.0, 50.0, -0.5, -0.5, 3.0],
                                        [-1.0, -1.0, -1.0, -1.0], [0.2, -0.1, 0.0, 5.0]])
def test_adam_dual_step_matches_a_hand_computation(violations):
    state = init_dual(f32(0.1))
    expected = _adam_by_hand(violations, 0.1, 0.025)
    for g, want in zip(violations, expected):
        state = dual_step(state, f32(g), f32(0.025), "adam")
        assert float(state.value) == pytest.approx(want, rel=1e-5, abs=1e-6)
    assert int(state.count) == len(violations)


def test_adam_step_is_bounded_by_its_step_size_and_sgd_is_not():
    # An episode cost of 100 against a limit of 1: the paper's step moves lambda by 2.475, Adam's
    # by the step size.
    sgd = dual_step(init_dual(f32(0.1)), f32(99.0), f32(0.025), "sgd")
    adam = dual_step(init_dual(f32(0.1)), f32(99.0), f32(0.025), "adam")
    assert float(sgd.value) == pytest.approx(0.1 + 0.025 * 99.0)
    assert float(adam.value) == pytest.approx(0.125, rel=1e-5)


def test_unknown_dual_optimizer_is_refused():
    with pytest.raises(ValueError, match="dual optimizer must be one of"):
        dual_step(init_dual(f32(0.1)), f32(1.0), f32(0.1), "rmsprop")


def _pid_by_hand(violations, lam0, ki, kp, kd, delay=PID_DELAY, alpha=0.95):
    """Stooke et al.'s PID Lagrangian as rlpyt and OmniSafe write it, with a Python deque."""
    integral, proportional, ema = lam0, 0.0, 0.0
    history = collections.deque([0.0], maxlen=delay)
    out = []
    for g in violations:
        integral = max(0.0, integral + ki * g)
        proportional = alpha * proportional + (1 - alpha) * g
        ema = alpha * ema + (1 - alpha) * g
        derivative = max(0.0, ema - history[0])
        out.append(max(0.0, kp * proportional + integral + kd * derivative))
        history.append(ema)
    return out


@pytest.mark.parametrize("gains", [(0.025, 0.1, 0.01), (0.01, 1.0, 0.5), (0.0, 0.3, 2.0)])
def test_pid_dual_step_matches_a_hand_computation(gains):
    ki, kp, kd = gains
    rng = np.random.default_rng(7)
    violations = np.concatenate([rng.normal(4.0, 3.0, 15), rng.normal(-2.0, 1.0, 15)])
    expected = _pid_by_hand(violations.tolist(), 0.1, ki, kp, kd)
    state = init_dual(f32(0.1))
    for g, want in zip(violations, expected):
        state = dual_step(state, f32(g), f32(ki), "pid", f32(kp), f32(kd))
        assert float(state.value) == pytest.approx(want, rel=1e-4, abs=1e-5)


def test_pid_with_only_the_integral_gain_is_the_projected_gradient_step():
    rng = np.random.default_rng(3)
    pid, sgd = init_dual(f32(0.4)), init_dual(f32(0.4))
    for g in rng.normal(0.0, 2.0, 40):
        pid = dual_step(pid, f32(g), f32(0.05), "pid", f32(0.0), f32(0.0))
        sgd = dual_step(sgd, f32(g), f32(0.05), "sgd")
        assert float(pid.value) == pytest.approx(float(sgd.value), rel=1e-5, abs=1e-6)


@settings(max_examples=100, deadline=None)
@given(costs=st.lists(st.sampled_from([0.0, 1.0]), min_size=4, max_size=40),
       lengths=st.lists(st.floats(1.0, 1000.0, width=32, allow_subnormal=False), min_size=0,
                        max_size=5),
       limit=st.floats(0.0, 10.0, width=32, allow_subnormal=False))
def test_batch_rate_estimate_matches_numpy(costs, lengths, limit):
    step_costs = np.asarray(costs, np.float32).reshape(2, -1) if len(costs) % 2 == 0 else \
        np.asarray(costs, np.float32)[None]
    estimate = float(batch_rate_cost_estimate(
        jnp.asarray(step_costs), f32(sum(lengths)), jnp.int32(len(lengths)), f32(limit)))
    if lengths:
        assert estimate == pytest.approx(step_costs.mean() * np.mean(lengths), rel=1e-4, abs=1e-4)
    else:
        assert estimate == pytest.approx(limit)


@settings(max_examples=60, deadline=None)
@given(optimizer=st.sampled_from(["sgd", "adam", "pid"]),
       bound=st.floats(0.0625, 5.0, width=32, allow_subnormal=False),
       violations=st.lists(signal, min_size=1, max_size=12))
def test_upper_bound_clips_every_optimizer_and_changes_nothing_below_it(optimizer, bound,
                                                                        violations):
    bounded, free = init_dual(f32(0.1)), init_dual(f32(0.1))
    for g in violations:
        unbounded_from_here = dual_step(bounded, f32(g), f32(0.5), optimizer, f32(0.1), f32(0.01))
        bounded = dual_step(bounded, f32(g), f32(0.5), optimizer, f32(0.1), f32(0.01), f32(bound))
        free = dual_step(free, f32(g), f32(0.5), optimizer, f32(0.1), f32(0.01))
        assert 0.0 <= float(bounded.value) <= float(f32(bound))
        assert float(bounded.value) == min(float(unbounded_from_here.value), float(f32(bound)))
        if optimizer == "pid" and float(free.value) <= float(f32(bound)):
            # The PID's terms are not clipped, so below the bound it is the unbounded run.
            assert float(bounded.value) == pytest.approx(float(free.value), rel=1e-5, abs=1e-6)

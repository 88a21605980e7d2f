"""Validation loss (Eqs. 11-13) and the penalised PPO surrogate (Eqs. 14, 16)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from lstc_jax import losses

validation_loss = jax.jit(losses.validation_loss)
N = 6  # fixed shape: one compile for every example


@settings(max_examples=300, deadline=None)
@given(
    # No magnitudes near float32's subnormal range: XLA flushes subnormal results to zero, so a
    # hinge of 1e-38 averaged over two windows would read as an exact 0.
    b=st.lists(st.floats(-5.0, 5.0, width=32).filter(lambda x: x == 0.0 or abs(x) > 1e-30),
               min_size=N, max_size=N),
    labels=st.lists(st.sampled_from([-1, 0, 1]), min_size=N, max_size=N),
    margin=st.sampled_from([0.0, 0.25, 1.0]),
)
def test_validation_loss_is_zero_exactly_when_every_window_is_classified_right(b, labels, margin):
    b = np.asarray(b, np.float32)
    labels = np.asarray(labels, np.int32)
    if margin == 0.0:
        # Eq. 8_2 calls B = 0 feasible while Eq. 12's hinge is also 0 there: skip that tie.
        assume(not np.any((labels == -1) & (b == 0.0)))
        right = np.where(labels == 1, b <= 0.0, np.where(labels == -1, b > 0.0, True))
    else:
        right = np.where(labels == 1, b <= -margin, np.where(labels == -1, b >= margin, True))
    loss = float(validation_loss(jnp.asarray(b), jnp.asarray(labels), margin))
    assert loss >= 0.0
    assert (loss == 0.0) == bool(np.all(right))


def test_validation_loss_values_follow_eq_13():
    b = jnp.array([0.5, -1.0, 2.0, -3.0, 7.0], jnp.float32)
    labels = jnp.array([1, 1, -1, -1, 0], jnp.int32)
    # L_f = mean(max(B,0)) over feasible = (0.5 + 0)/2; L_inf = mean(max(-B,0)) over infeasible
    # = (0 + 3)/2; the masked window (label 0) adds nothing.
    assert float(validation_loss(b, labels, 0.0)) == pytest.approx(0.25 + 1.5)
    assert float(validation_loss(b, jnp.zeros(5, jnp.int32), 0.0)) == 0.0


def numpy_ppo_loss(log_prob, old_log_prob, adv, eps):
    ratio = np.exp(log_prob - old_log_prob)
    return -np.mean(np.minimum(ratio * adv, np.clip(ratio, 1 - eps, 1 + eps) * adv))


@pytest.mark.parametrize("seed", range(3))
def test_policy_loss_reduces_to_ppo_when_multipliers_are_zero(seed):
    rng = np.random.default_rng(seed)
    n = 64
    log_prob = rng.normal(scale=0.3, size=n).astype(np.float32)
    old = rng.normal(scale=0.3, size=n).astype(np.float32)
    adv = rng.normal(size=n).astype(np.float32)
    cost_adv = rng.normal(size=n).astype(np.float32) * 5
    validation = rng.normal(size=n).astype(np.float32) * 5

    def loss(lambda_l, lambda_s):
        pen = losses.penalized_advantage(adv, cost_adv, validation, lambda_l, lambda_s)
        return float(losses.clipped_surrogate_loss(log_prob, old, pen, 0.2)[0])

    assert loss(0.0, 0.0) == pytest.approx(numpy_ppo_loss(log_prob, old, adv, 0.2), rel=1e-5)
    # ... and with multipliers it is PPO on Eq. 16's penalised advantage.
    combined = adv - 0.3 * cost_adv - 0.7 * validation
    assert loss(0.3, 0.7) == pytest.approx(numpy_ppo_loss(log_prob, old, combined, 0.2), rel=1e-5)
    assert loss(0.3, 0.7) != pytest.approx(loss(0.0, 0.0))


def test_penalty_scale_divides_by_one_plus_both_multipliers():
    a = jnp.array([1.0, -2.0, 0.5], jnp.float32)
    ac = jnp.array([0.5, 0.0, -1.0], jnp.float32)
    b = jnp.array([1.0, -1.0, 0.0], jnp.float32)
    plain = losses.penalized_advantage(a, ac, b, 2.0, 0.5)
    np.testing.assert_allclose(plain, [1.0 - 1.0 - 0.5, -2.0 + 0.5, 0.5 + 2.0], rtol=1e-6)
    scaled = losses.penalized_advantage(a, ac, b, 2.0, 0.5, "one_plus_lambda")
    np.testing.assert_allclose(scaled, np.asarray(plain) / 3.5, rtol=1e-6)
    with pytest.raises(ValueError, match="penalty scale"):
        losses.penalized_advantage(a, ac, b, 2.0, 0.5, "sqrt")


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_centred_validation_penalty_averages_zero_over_the_windows_in_range(seed):
    rng = np.random.default_rng(seed)
    validation = jnp.asarray(rng.normal(-1.5, 1.0, 64), jnp.float32)
    in_range = jnp.asarray(rng.uniform(size=64) < 0.7)
    raw = np.asarray(losses.validation_penalty(validation, in_range))
    centred = np.asarray(losses.validation_penalty(validation, in_range, "batch_mean"))
    mask = np.asarray(in_range)
    np.testing.assert_array_equal(raw[~mask], 0.0)
    np.testing.assert_array_equal(centred[~mask], 0.0)
    np.testing.assert_allclose(raw[mask], np.asarray(validation)[mask])
    if mask.any():
        np.testing.assert_allclose(centred[mask], raw[mask] - raw[mask].mean(), atol=1e-5)
        assert abs(centred[mask].mean()) < 1e-5

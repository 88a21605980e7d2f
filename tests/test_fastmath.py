"""``envs.safedrive.fastmath.atan2`` against numpy's float64 ``arctan2``."""
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from envs.safedrive import fastmath

BATCH = 64  # one compiled shape for every example
_jit_atan2 = jax.jit(fastmath.atan2)
# XLA on CPU flushes subnormals to zero, so they are left out.
finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_subnormal=False,
                   width=32)
_TINY = float(np.float32(1e-30))
tiny = st.floats(min_value=-_TINY, max_value=_TINY, allow_subnormal=False, width=32)  # +-0 too


def _padded(values):
    out = np.ones(BATCH, np.float32)
    out[:len(values)] = values
    return out


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.one_of(finite, tiny), st.one_of(finite, tiny)), min_size=1,
                max_size=BATCH))
def test_atan2_matches_numpy_within_3e7(points):
    y = _padded([p[0] for p in points])
    x = _padded([p[1] for p in points])
    got = np.asarray(_jit_atan2(jnp.asarray(y), jnp.asarray(x)), np.float64)
    want = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    np.testing.assert_allclose(got, want, rtol=0.0, atol=3e-7)


def test_atan2_signed_zeros_axes_and_nan():
    y = np.array([0.0, -0.0, 0.0, -0.0, 1.0, -1.0, 0.0, -0.0, 2.0, np.nan, 1.0], np.float32)
    x = np.array([0.0, 0.0, -0.0, -0.0, 0.0, 0.0, -3.0, -3.0, 2.0, 1.0, np.nan], np.float32)
    got = np.asarray(fastmath.atan2(jnp.asarray(y), jnp.asarray(x)))
    want = np.arctan2(y, x)
    np.testing.assert_allclose(got, want, rtol=0.0, atol=3e-7)
    np.testing.assert_array_equal(np.signbit(got[:8]), np.signbit(want[:8]))
    assert np.isnan(got[9]) and np.isnan(got[10])


def test_atan2_jit_equals_eager_and_broadcasts():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5, 1)).astype(np.float32)
    x = rng.normal(size=(1, 7)).astype(np.float32)
    eager = np.asarray(fastmath.atan2(y, x))
    assert eager.shape == (5, 7)
    np.testing.assert_allclose(np.asarray(jax.jit(fastmath.atan2)(y, x)), eager, atol=1e-7)
    np.testing.assert_allclose(eager, np.arctan2(y, x), atol=3e-7)

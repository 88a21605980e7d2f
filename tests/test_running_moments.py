"""Running moments of a stream equal numpy's over everything seen, in any batching."""
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lstc_jax import running_moments as rm


@settings(max_examples=60, deadline=None)
@given(chunks=st.lists(st.lists(st.floats(-50.0, 50.0, width=32), min_size=1, max_size=30),
                       min_size=1, max_size=6))
def test_streamed_moments_equal_numpy_of_the_concatenation(chunks):
    moments = rm.empty_moments()
    for chunk in chunks:
        moments = rm.update(moments, jnp.asarray(chunk, jnp.float32))
    everything = np.concatenate([np.asarray(c, np.float64) for c in chunks])
    assert float(moments.count) == everything.size
    np.testing.assert_allclose(float(moments.mean), everything.mean(), rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(float(rm.standard_deviation(moments, floor=0.0)),
                               everything.std(), rtol=1e-3, atol=1e-3)


def test_standard_deviation_of_a_zero_stream_is_the_floor():
    moments = rm.update(rm.empty_moments(), jnp.zeros((7, 3)))
    assert float(rm.standard_deviation(moments)) == np.float32(1e-2)
    sparse = rm.update(rm.empty_moments(), jnp.asarray([0.0] * 99 + [1.0]))
    np.testing.assert_allclose(float(rm.standard_deviation(sparse)), np.sqrt(0.01 * 0.99), rtol=1e-5)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), sizes=st.lists(st.integers(1, 40), min_size=1, max_size=5),
       features=st.integers(1, 6))
def test_feature_moments_equal_numpy_per_column_of_the_concatenation(seed, sizes, features):
    """Moments of shape (D,): each column's mean and std equal numpy's over every row seen,
    batches given as (B, D) or (T, B, D) alike."""
    rng = np.random.default_rng(seed)
    chunks = [rng.normal(rng.uniform(-3, 3, features), rng.uniform(0.1, 4, features),
                         (n, features)).astype(np.float32) for n in sizes]
    moments = rm.empty_moments((features,))
    for i, chunk in enumerate(chunks):
        batch = chunk if i % 2 == 0 else chunk[None]  # a leading time axis folds in the same
        moments = rm.update(moments, jnp.asarray(batch))
    everything = np.concatenate(chunks).astype(np.float64)
    assert float(moments.count) == everything.shape[0] and moments.mean.shape == (features,)
    np.testing.assert_allclose(moments.mean, everything.mean(axis=0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(rm.standard_deviation(moments, floor=0.0), everything.std(axis=0),
                               rtol=1e-3, atol=1e-4)

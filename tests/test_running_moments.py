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

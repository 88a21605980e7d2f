"""The HLO element counter of ``experiments.profile_traffic_ops`` on a program whose operations
are known: every element it attributes lands on the source line that wrote the operation."""
import inspect

import jax
import jax.numpy as jnp

from experiments.profile_traffic_ops import element_ops_by_line


def _program(x, y):
    a = x * 2.0  # one (64, 8) product
    b = jnp.sum(y, axis=0)  # one (8,) reduction
    return jnp.tanh(a) + b  # a tanh and an add, (64, 8) each (fused with the product)


def test_elements_land_on_their_source_lines():
    text = jax.jit(_program).lower(jnp.ones((64, 8)), jnp.ones((5, 8))).compile().as_text()
    counts = element_ops_by_line(text)
    first = inspect.getsourcelines(_program)[1]
    here = {line: n for line, n in counts.items() if "test_profile_tools.py" in line}
    by_offset = {int(line.split(":")[1].split()[0]) - first: n for line, n in here.items()}
    assert by_offset.get(1) == 64 * 8  # x * 2.0
    assert by_offset.get(3) == 2 * 64 * 8  # tanh(a) + b
    # the reduction produces 8 elements (XLA may also count its scalar combiner once)
    assert 8 <= by_offset.get(2, 0) <= 8 + 2
    assert sum(counts.values()) == sum(here.values())

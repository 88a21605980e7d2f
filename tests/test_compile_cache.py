"""The command-line tools' persistent compilation cache: where it goes, how it is turned off,
and that a second process loads what the first compiled."""
import os
import subprocess
import sys

import pytest

PROBE = """
import jax, jax.numpy as jnp
from lstc_jax import compile_cache
print("folder", compile_cache.enable())
print("jax", jax.config.jax_compilation_cache_dir)
"""

# A program whose compile takes over JAX's 1 s threshold on this CPU is too slow for a unit
# test, so the threshold is lowered to 0 for the round trip.
ROUND_TRIP = """
import jax, jax.numpy as jnp
from lstc_jax import compile_cache
hits = []
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(event) if event.endswith("cache_hits") else None)
compile_cache.enable()
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
f = jax.jit(lambda x: jnp.sin(x) * 3.0 + jnp.cumsum(x))
print("value", float(f(jnp.arange(7.0)).sum()))
print("hits", len(hits))
"""


def run(code, **env):
    environ = {k: v for k, v in os.environ.items()
               if k not in ("LSTC_JAX_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    environ.update(env)
    out = subprocess.run([sys.executable, "-c", code], env=environ, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return dict(line.split(" ", 1) for line in out.stdout.strip().splitlines())


def test_the_cache_goes_where_lstc_jax_cache_says(tmp_path):
    folder = tmp_path / "cache"
    got = run(PROBE, LSTC_JAX_CACHE=str(folder))
    assert got == {"folder": str(folder), "jax": str(folder)}
    assert folder.is_dir()


def test_off_turns_the_cache_off_and_a_folder_given_to_jax_is_kept(tmp_path):
    assert run(PROBE, LSTC_JAX_CACHE="off") == {"folder": "None", "jax": "None"}
    mine = str(tmp_path / "jax-own")
    got = run(PROBE, LSTC_JAX_CACHE=str(tmp_path / "ignored"), JAX_COMPILATION_CACHE_DIR=mine)
    assert got == {"folder": mine, "jax": mine}
    assert not (tmp_path / "ignored").exists()


def test_the_default_folder_is_under_the_home_cache(tmp_path):
    got = run(PROBE, HOME=str(tmp_path))
    assert got["folder"] == str(tmp_path / ".cache" / "lstc-jax" / "xla")


def test_a_second_process_reads_what_the_first_compiled(tmp_path):
    folder = tmp_path / "cache"
    first = run(ROUND_TRIP, LSTC_JAX_CACHE=str(folder))
    entries = sorted(p.name for p in folder.iterdir())
    assert entries, "the first process wrote no cache entry"
    second = run(ROUND_TRIP, LSTC_JAX_CACHE=str(folder))
    assert first["hits"] == "0" and int(second["hits"]) >= 1, (first, second)
    assert second["value"] == first["value"]
    assert sorted(p.name for p in folder.iterdir()) == entries

"""JAX's persistent compilation cache for the command-line tools.

Compiling a training iteration takes 30-60 s on a 2-core CPU; with the cache, a later run of the
same shapes (the same command again, a resumed run, an evaluation of a finished one) loads the
compiled program from disk instead (``experiments/bench_compile_cache.py``: the first iteration
starts after about 8 s, tracing included, instead of about 40). JAX keys each entry on the
program, its compile options and the JAX version, so a changed program or a new JAX compiles
afresh.

The folder is ``$LSTC_JAX_CACHE`` where set (``off`` turns the cache off), else
``~/.cache/lstc-jax/xla``. A cache folder already given to JAX (``JAX_COMPILATION_CACHE_DIR``)
is kept. Only entry points call ``enable``, never a library import, so benchmarks measure cold
compiles unless their user sets a cache up.
"""
from __future__ import annotations

import os
from pathlib import Path

import jax

ENV_VAR = "LSTC_JAX_CACHE"
DEFAULT_DIR = Path("~/.cache/lstc-jax/xla")


def cache_dir() -> Path | None:
    """The folder ``enable`` would use, or ``None`` where ``$LSTC_JAX_CACHE`` is ``off``."""
    setting = os.environ.get(ENV_VAR, "").strip()
    if setting.lower() == "off":
        return None
    return Path(setting).expanduser() if setting else DEFAULT_DIR.expanduser()


def enable() -> Path | None:
    """Point JAX's persistent compilation cache at ``cache_dir()`` (unless JAX already has a
    cache folder) and return the folder in use; ``None`` where the cache is off."""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable home: compile as before
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder

"""Atomic checkpoints of a train state with flax's msgpack serialisation (no pickle).

One file holds the whole state and a small metadata dict. It is written to a temporary file in
the same folder, flushed to disk and renamed over the old one, so a crash leaves either the old
or the new checkpoint, never a torn one. The checkpoint before it is kept beside it
(``checkpoint.previous.msgpack``): when the newest cannot be read, loading falls back to it and
says so, so a damaged file costs one checkpoint interval, not the run. Typed PRNG keys are stored
as their raw key data. The state is stored whole, however many devices or processes held it
(every process gathers it; only process 0 writes), so any device or process count resumes it.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
from flax import serialization

from lstc_jax import sharding

CHECKPOINT_NAME = "checkpoint.msgpack"
PREVIOUS_NAME = "checkpoint.previous.msgpack"


def _is_typed_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree: Any) -> Any:
    """Host numpy copies of every leaf (typed keys as key data), whole even where the leaf is
    split over several processes' devices (a collective then: every process must call it)."""
    return sharding.host_copy(jax.tree_util.tree_map(
        lambda x: jax.random.key_data(x) if _is_typed_key(x) else x, tree))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old or the new content, never a mix."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    except OSError:
        pass


def save_checkpoint(directory: Path, train_state: Any, meta: dict[str, Any]) -> Path:
    """Save ``train_state`` and ``meta`` (JSON-like values) to ``directory/checkpoint.msgpack``,
    the checkpoint it replaces moving to ``checkpoint.previous.msgpack``. Every process of a
    multi-process run calls it (the state is gathered); only process 0 writes."""
    state_dict = serialization.to_state_dict(_to_storable(train_state))
    path = Path(directory) / CHECKPOINT_NAME
    if not sharding.is_writer():
        return path
    payload = serialization.msgpack_serialize({"state": state_dict, "meta": meta})
    if path.is_file():
        # A crash right after this rename leaves only the previous file, which loading falls
        # back to.
        os.replace(path, path.with_name(PREVIOUS_NAME))
    atomic_write_bytes(path, payload)
    return path


def has_checkpoint(directory: Path) -> bool:
    return any((Path(directory) / name).is_file() for name in (CHECKPOINT_NAME, PREVIOUS_NAME))


def _read_file(path: Path) -> dict[str, Any]:
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except FileNotFoundError:
        raise ValueError(f"checkpoint {path} is missing") from None
    except (ValueError, TypeError, KeyError, msgpack.UnpackException) as error:
        raise ValueError(f"checkpoint {path} is unreadable (truncated or corrupt: "
                         f"{error})") from None
    if not isinstance(payload, dict) or "state" not in payload:
        raise ValueError(f"checkpoint {path} is not a checkpoint of this project (no train state)")
    return payload


def read_payload(directory: Path, quiet: bool = False) -> dict[str, Any]:
    """The stored ``{"state": ..., "meta": ...}`` of the newest readable checkpoint: the newest
    file, else (with a warning on stderr unless ``quiet``) the previous one. ``ValueError``
    naming the files when neither can be read (truncated, corrupt, or not a checkpoint)."""
    newest = Path(directory) / CHECKPOINT_NAME
    try:
        return _read_file(newest)
    except ValueError as newest_error:
        previous = newest.with_name(PREVIOUS_NAME)
        if not previous.is_file():
            raise ValueError(f"{newest_error}; resume from a run folder with an intact "
                             "checkpoint") from None
        try:
            payload = _read_file(previous)
        except ValueError as previous_error:
            raise ValueError(f"{newest_error}; {previous_error}") from None
        if not quiet:
            print(f"warning: {newest_error}; using the previous checkpoint {previous} "
                  f"(iteration {payload.get('meta', {}).get('iteration', '?')})", file=sys.stderr)
        return payload


def with_entries_from(stored: Any, template: Any, paths: tuple[str, ...]) -> Any:
    """``stored`` (a state dict) with each entry named in ``paths`` (``"a/b"``: key ``b`` of
    key ``a``) that it lacks taken from ``template`` (a state dict of the same layout)."""
    if not isinstance(stored, dict):
        return stored
    stored = dict(stored)
    for path in paths:
        head, _, rest = path.partition("/")
        if head not in template:
            continue
        if head not in stored:
            stored[head] = template[head]
        elif rest:
            stored[head] = with_entries_from(stored[head], template[head], (rest,))
    return stored


def load_checkpoint(directory: Path, template: Any, quiet: bool = False,
                    entries_from_template: tuple[str, ...] = ()) -> tuple[Any, dict[str, Any]]:
    """Restore a state shaped like ``template`` from the newest readable checkpoint
    (``read_payload``, which warns on a fall-back to the previous one unless ``quiet``);
    ``ValueError`` when it does not fit. Each entry of the state named in
    ``entries_from_template`` (paths such as ``"hparams/final_log_std"``: entries that later
    releases added) that the stored file lacks takes the template's value, so a checkpoint
    written before the entry existed still restores."""
    path = Path(directory) / CHECKPOINT_NAME
    payload = read_payload(directory, quiet)
    storable_template = _to_storable(template)
    stored = with_entries_from(payload["state"],
                               serialization.to_state_dict(storable_template),
                               tuple(entries_from_template))
    try:
        restored = serialization.from_state_dict(storable_template, stored)
    except (KeyError, ValueError, TypeError) as error:
        raise ValueError(f"checkpoint {path} does not match this configuration: {error}") from None

    def check_and_convert(reference, stored, value):
        value = np.asarray(value)
        if value.shape != np.shape(stored) or value.dtype != np.asarray(stored).dtype:
            raise ValueError(
                f"checkpoint {path} does not match this configuration: an array of shape "
                f"{value.shape} {value.dtype} where {np.shape(stored)} "
                f"{np.asarray(stored).dtype} was expected")
        if _is_typed_key(reference):
            return jax.random.wrap_key_data(jnp.asarray(value), impl=jax.random.key_impl(reference))
        return jnp.asarray(value)

    state = jax.tree_util.tree_map(check_and_convert, template, storable_template, restored)
    return state, payload.get("meta", {})

"""Atomic checkpoints of a train state with flax's msgpack serialisation (no pickle).

One file holds the whole state and a small metadata dict. It is written to a temporary file in
the same folder, flushed to disk and renamed over the old one, so a crash leaves either the old
or the new checkpoint, never a torn one. Typed PRNG keys are stored as their raw key data.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
from flax import serialization

CHECKPOINT_NAME = "checkpoint.msgpack"


def _is_typed_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _to_storable(tree: Any) -> Any:
    return jax.tree_util.tree_map(
        lambda x: np.asarray(jax.random.key_data(x)) if _is_typed_key(x) else np.asarray(x), tree)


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
    """Save ``train_state`` and ``meta`` (JSON-like values) to ``directory/checkpoint.msgpack``."""
    state_dict = serialization.to_state_dict(_to_storable(jax.device_get(train_state)))
    payload = serialization.msgpack_serialize({"state": state_dict, "meta": meta})
    path = Path(directory) / CHECKPOINT_NAME
    atomic_write_bytes(path, payload)
    return path


def has_checkpoint(directory: Path) -> bool:
    return (Path(directory) / CHECKPOINT_NAME).is_file()


def read_payload(directory: Path) -> dict[str, Any]:
    """The stored ``{"state": ..., "meta": ...}``; ``ValueError`` naming the file when it cannot
    be read (truncated, corrupt, or not a checkpoint)."""
    path = Path(directory) / CHECKPOINT_NAME
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except (ValueError, TypeError, KeyError, msgpack.UnpackException) as error:
        raise ValueError(f"checkpoint {path} is unreadable (truncated or corrupt: {error}); "
                         "resume from a run folder with an intact checkpoint") from None
    if not isinstance(payload, dict) or "state" not in payload:
        raise ValueError(f"checkpoint {path} is not a checkpoint of this project (no train state)")
    return payload


def load_checkpoint(directory: Path, template: Any) -> tuple[Any, dict[str, Any]]:
    """Restore a state shaped like ``template``; ``ValueError`` when the file does not fit it."""
    path = Path(directory) / CHECKPOINT_NAME
    payload = read_payload(directory)
    storable_template = _to_storable(template)
    try:
        restored = serialization.from_state_dict(storable_template, payload["state"])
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

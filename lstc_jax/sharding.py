"""Data parallelism with JAX's own sharding: the env batch split over a one-axis device mesh.

The trainer's jitted iteration stays one global program. Its env axis (the runner's leading
axis, the rollout's second) is constrained to the mesh axis ``ENV_AXIS``; XLA partitions the rest
(GSPMD): each device steps its share of the envs, the losses' means become cross-device sums
(the gradient all-reduce), and the parameters, multipliers and metrics come out replicated, the
same on every device. The minibatch permutation is the global one, so a run with the same total
envs and seed computes the same numbers on 1, 2 or 4 devices, up to the float reassociation of
those sums. Nothing here is home-made communication: only ``Mesh``, ``NamedSharding`` and
``with_sharding_constraint``.
"""
from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

#: Name of the mesh axis the env batch is split over.
ENV_AXIS = "envs"
#: Name of the mesh axis a sweep's members are placed along.
MEMBER_AXIS = "members"


def configure_cpu_devices(count: int) -> None:
    """Expose ``count`` XLA host (CPU) devices. Must run before JAX's first computation."""
    if count < 1:
        raise ValueError(f"--devices must be at least 1, got {count}")
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        if len(jax.devices("cpu")) != count:
            raise ValueError(f"--devices {count}: JAX has already started with "
                             f"{len(jax.devices('cpu'))} CPU device(s); set it before any JAX "
                             "computation (the command-line tools do)") from None


def _mesh(num_devices: int | None, size: int | None, what: str, axis: str) -> Mesh | None:
    devices = jax.devices()
    if num_devices is None:  # as many of the visible devices as split ``size`` evenly
        count = max(d for d in range(1, len(devices) + 1) if size is None or size % d == 0)
    else:
        count = int(num_devices)
    if not 1 <= count <= len(devices):
        raise ValueError(f"--devices must be in [1, {len(devices)}] (the visible "
                         f"{devices[0].platform} devices), got {count}")
    if size is not None and size % count:
        raise ValueError(f"{what} {size} must be a multiple of --devices {count} (each device "
                         "takes the same share)")
    if count == 1:
        return None
    return Mesh(np.array(devices[:count]), (axis,))


def env_mesh(num_devices: int | None = None, num_envs: int | None = None) -> Mesh | None:
    """A mesh over the first ``num_devices`` devices for the env batch (when None: as many of the
    visible devices as split ``num_envs`` evenly), or None for one device, where the trainer runs unsharded. ``ValueError`` names
    ``--devices`` when there are fewer devices, or when ``num_envs`` does not split evenly."""
    return _mesh(num_devices, num_envs, "--num-envs", ENV_AXIS)


def member_mesh(num_devices: int | None, num_members: int) -> Mesh | None:
    """A mesh for a sweep's ``num_members`` members (each device trains its share of them
    whole), or None for one device."""
    return _mesh(num_devices, num_members, "the sweep's member count", MEMBER_AXIS)


def constrain_env_axis(tree: Any, mesh: Mesh | None, axis: int = 0) -> Any:
    """``tree`` with every leaf's ``axis`` split over the mesh (identity without a mesh)."""
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, PartitionSpec(*([None] * axis), ENV_AXIS))
    return jax.tree_util.tree_map(lambda x: jax.lax.with_sharding_constraint(x, sharding), tree)


def place_train_state(train_state: Any, mesh: Mesh | None) -> Any:
    """``train_state`` on the mesh's devices: its ``runner`` split along the env axis, every other
    leaf replicated (a checkpoint written on any device count loads this way)."""
    if mesh is None:
        return train_state
    replicated = NamedSharding(mesh, PartitionSpec())
    split = NamedSharding(mesh, PartitionSpec(ENV_AXIS))
    shardings = jax.tree_util.tree_map(lambda _: replicated, train_state)
    shardings = shardings.replace(runner=jax.tree_util.tree_map(lambda _: split,
                                                                train_state.runner))
    return jax.device_put(train_state, shardings)


def split_leading_axis(tree: Any, mesh: Mesh | None) -> Any:
    """``tree`` with every leaf's leading axis split over the mesh's one axis."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec(mesh.axis_names[0])))


def replicate(tree: Any, mesh: Mesh | None) -> Any:
    """``tree`` replicated on every device of the mesh (identity without a mesh)."""
    if mesh is None:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))

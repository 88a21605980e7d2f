"""Data parallelism with JAX's own sharding: the env batch split over a one-axis device mesh.

The trainer's jitted iteration stays one global program. Its env axis (the runner's leading
axis, the rollout's second) is constrained to the mesh axis ``ENV_AXIS``; XLA partitions the rest
(GSPMD): each device steps its share of the envs, the losses' means become cross-device sums
(the gradient all-reduce), and the parameters, multipliers and metrics come out replicated, the
same on every device. The minibatch permutation is the global one, so a run with the same total
envs and seed computes the same numbers on 1, 2 or 4 devices, up to the float reassociation of
those sums. Nothing here is home-made communication: only ``Mesh``, ``NamedSharding`` and
``with_sharding_constraint``.

Several processes (hosts) join through ``jax.distributed`` (``initialize_processes``); the mesh
then spans every process's devices, each process steps the envs on its own devices, and only
process 0 writes files (``is_writer``). On a CPU the cross-process collectives run on gloo.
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


#: Environment variables read when the coordinator flags are not given (JAX itself reads the first).
PROCESS_ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize_processes(coordinator_address: str, num_processes: int, process_id: int) -> None:
    """Join a ``num_processes``-process run as process ``process_id`` through
    ``jax.distributed`` (process 0 serves ``coordinator_address``, ``host:port``). Must run
    before JAX's first computation; on a CPU it selects gloo for the cross-process collectives."""
    if not 0 <= process_id < num_processes:
        raise ValueError(f"--process-id must be in [0, {num_processes - 1}], got {process_id}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address, num_processes, process_id)


def is_writer() -> bool:
    """Whether this process writes the run's files (process 0; the only one without
    ``jax.distributed``)."""
    return jax.process_index() == 0


def host_copy(tree: Any) -> Any:
    """Numpy copies of every leaf of ``tree``, whole: a leaf split over other processes' devices
    is gathered (a collective: every process must call this)."""
    from jax.experimental import multihost_utils

    def fetch(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable and not x.is_fully_replicated:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree_util.tree_map(fetch, tree)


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
    # Host values in JAX's own dtypes: across processes, device_put checks that every process
    # passed the same value by comparing a gathered (float32) copy with the given (float64) one.
    tree = jax.tree_util.tree_map(
        lambda x: x if isinstance(x, jax.Array) else
        np.asarray(x, jax.dtypes.canonicalize_dtype(np.asarray(x).dtype)), tree)
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))

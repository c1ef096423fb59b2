"""Data-parallel sharding helpers over a `jax.sharding.Mesh` with one ``"data"`` axis.

Layout: the batch's leading axis is split over ``"data"``; parameters and optimizer state are
replicated. The same code runs on 1 device, N local devices and N hosts.

Multi-host: call :func:`initialize_distributed` (a thin wrapper of ``jax.distributed.initialize``)
once per process before any other JAX call, build the mesh over ``jax.devices()`` (all hosts'
devices), and let every process's ``get_batch(step)`` return its *process-local* slice of the
global batch (``global_batch / jax.process_count()`` rows, disjoint across processes, e.g. by
offsetting the loader seed with ``jax.process_index()``). :func:`shard_batch` assembles the global
array with ``jax.make_array_from_process_local_data``. Only process 0 should write logs; orbax
checkpointing is already multi-host aware.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"


def initialize_distributed(**kwargs) -> None:
    """Joins a multi-host job: ``jax.distributed.initialize(**kwargs)``. Call once per process.

    On SLURM / TPU pods / GKE the arguments are auto-detected; otherwise pass
    ``coordinator_address="host:port", num_processes=N, process_id=i``. Not needed single-host.
    """
    jax.distributed.initialize(**kwargs)


def make_mesh(n_devices: int | None = None) -> Mesh:
    """A 1-D mesh with axis ``"data"`` over the first ``n_devices`` devices (default: all)."""
    devices = jax.devices()
    n = len(devices) if n_devices is None else n_devices
    if not 1 <= n <= len(devices):
        raise ValueError(f"n_devices: expected 1..{len(devices)} (available devices), got {n}")
    return Mesh(np.asarray(devices[:n]), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Sharding that keeps a full copy on every device of ``mesh``."""
    return NamedSharding(mesh, PartitionSpec())


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Sharding that splits the leading axis over the mesh's ``"data"`` axis."""
    if DATA_AXIS not in mesh.axis_names:
        raise ValueError(f"mesh: expected an axis named {DATA_AXIS!r}, got axes {mesh.axis_names}")
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def is_numeric(x) -> bool:
    """True for arrays that can enter a jitted function (not str/object arrays)."""
    dtype = getattr(x, "dtype", None)
    return dtype is not None and dtype.kind not in ("O", "U", "S")


def numeric_only(batch: Mapping) -> dict:
    """Drops leaves that cannot enter jit (e.g. the loader's ``instruction`` str array)."""
    return {k: v for k, v in batch.items() if is_numeric(v)}


def shard_batch(batch: Mapping, mesh: Mesh | None) -> dict:
    """Puts a host batch on device(s): split over ``"data"`` when ``mesh`` is given.

    Raises ValueError when a leaf's leading axis is not divisible by the data-axis size.
    """
    batch = numeric_only(batch)
    if mesh is None:
        return {k: jax.device_put(v) for k, v in batch.items()}
    n = mesh.shape[DATA_AXIS] // jax.process_count()
    sharding = batch_sharding(mesh)
    out = {}
    for k, v in batch.items():
        rows = np.shape(v)[0] if np.ndim(v) else None
        if rows is None or rows % n:
            raise ValueError(
                f"batch[{k!r}]: leading (batch) axis must be divisible by the {n} local devices "
                f"of the 'data' mesh axis, got shape {np.shape(v)}"
            )
        if jax.process_count() > 1:
            out[k] = jax.make_array_from_process_local_data(sharding, np.asarray(v))
        else:
            out[k] = jax.device_put(v, sharding)
    return out

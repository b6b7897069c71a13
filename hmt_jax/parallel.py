"""Data parallelism over every local (and, multi-host, every global) device.

The batch is sharded over a one-axis ``jax.sharding.Mesh`` named ``"data"``; parameters,
optimiser state and BatchNorm statistics are replicated. Because the step is one ``jax.jit``
program over the global batch, XLA's SPMD partitioner turns every batch reduction, including
BatchNorm's mean and variance, into a reduction over the global batch: a run on N devices
computes what one device computes on the same global batch (up to summation order).
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"

# Environment variables that say a multi-process launch is under way.
_DISTRIBUTED_ENV = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def maybe_initialize_distributed() -> bool:
    """Calls ``jax.distributed.initialize()`` when the environment describes a multi-host job.

    Covers an explicit coordinator address and the cluster environments JAX detects itself
    (SLURM with more than one task, Open MPI). Returns whether it initialised.
    """
    explicit = any(os.environ.get(k) for k in _DISTRIBUTED_ENV)
    slurm = int(os.environ.get("SLURM_NTASKS", "1")) > 1
    ompi = int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
    if not (explicit or slurm or ompi):
        return False
    jax.distributed.initialize()
    return True


def make_mesh(devices=None) -> Mesh:
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, replicated(mesh))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Host-local numpy batch -> global arrays sharded over the mesh's data axis.

    Each process passes its own slice; the global batch is the concatenation over processes.
    The per-process batch must divide evenly over the process's local devices.
    """
    sharding = batch_sharding(mesh)
    n_local = len(mesh.local_devices)
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        if v.shape[0] % n_local:
            raise ValueError(
                f"batch entry {k!r} has {v.shape[0]} examples, not divisible by the "
                f"{n_local} local devices; choose --batch-size as a multiple of {n_local}"
            )
        out[k] = jax.make_array_from_process_local_data(sharding, v)
    return out

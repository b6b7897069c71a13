"""Data parallelism over every local (and, multi-host, every global) device.

The batch is sharded over a one-axis ``jax.sharding.Mesh`` named ``"data"``; parameters,
optimiser state and BatchNorm statistics are replicated. Because the step is one ``jax.jit``
program over the global batch, XLA's SPMD partitioner turns every batch reduction, including
BatchNorm's mean and variance, into a reduction over the global batch: a run on N devices
computes what one device computes on the same global batch (up to summation order).
"""

from __future__ import annotations

import contextlib
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXIS = "data"

# A launch by environment variables (docs/parallel.md): the coordinator's host:port, the
# number of processes and this one's index. JAX reads the first itself, not the other two.
_COORDINATOR_ENV = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")


def maybe_initialize_distributed() -> bool:
    """Calls ``jax.distributed.initialize()`` when the environment describes a multi-host job.

    Covers an explicit launch (``JAX_COORDINATOR_ADDRESS`` with ``JAX_NUM_PROCESSES`` and
    ``JAX_PROCESS_ID``) and the cluster environments JAX detects itself (SLURM with more than
    one task, Open MPI). Returns whether it initialised (False if already initialised).
    """
    if jax.distributed.is_initialized():
        return False
    explicit = next((os.environ[k] for k in _COORDINATOR_ENV if os.environ.get(k)), None)
    slurm = int(os.environ.get("SLURM_NTASKS", "1")) > 1
    ompi = int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1
    if not (explicit or slurm or ompi):
        return False
    kwargs = {}
    if explicit:
        kwargs["coordinator_address"] = explicit
        for key, arg in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
            value = os.environ.get(key)
            if value is None and not (slurm or ompi):
                raise ValueError(
                    f"JAX_COORDINATOR_ADDRESS={explicit} is set but {key} is not: a launch by "
                    "environment variables needs JAX_NUM_PROCESSES and JAX_PROCESS_ID too"
                )
            if value is not None:
                try:
                    kwargs[arg] = int(value)
                except ValueError:
                    raise ValueError(f"{key}={value!r}: must be an integer") from None
    jax.distributed.initialize(**kwargs)
    return True


def process_shard() -> tuple[int, int]:
    """(this process's index, the process count): the data shard a process reads."""
    return jax.process_index(), jax.process_count()


def barrier(name: str) -> None:
    """Waits until every process of a multi-host run has reached ``barrier(name)``."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(f"hmt_jax.{name}")


def any_process(flag: bool) -> bool:
    """Whether ``flag`` holds on any process of a multi-host run (each process calls it; it
    waits for all of them, as a barrier)."""
    if jax.process_count() == 1:
        return bool(flag)
    from jax.experimental import multihost_utils

    return bool(np.asarray(multihost_utils.process_allgather(np.int32(bool(flag)))).any())


@contextlib.contextmanager
def primary_first(name: str):
    """Runs the block on process 0 first, then on the others (e.g. building a dataset once
    into a shared folder, which the others then only read)."""
    primary = jax.process_index() == 0
    if not primary:
        barrier(name)
    yield
    if primary:
        barrier(name)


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

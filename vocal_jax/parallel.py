"""Devices and processes: the data-parallel mesh, global batches, joining a multi-host cluster.

Single host: every local device is on the mesh. Multi-host: each process calls
:func:`initialize_distributed` first (coordinator address, process count and id, from flags or
the environment variables below), after which ``jax.devices()`` lists the devices of every
process and the same mesh spans them all. ``bin/launch_multihost.sh`` shows a launch.

Environment variables (used when the flags are not given)::

    JAX_COORDINATOR_ADDRESS   host:port of process 0, e.g. 10.0.0.1:1234
    JAX_NUM_PROCESSES         number of processes
    JAX_PROCESS_ID            this process, 0 … N−1
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA_AXIS = "data"
ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"


def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None) -> bool:
    """Join a ``jax.distributed`` cluster when a coordinator is given (flag or environment).

    On CPU the cross-process collectives use gloo. Must run before any other JAX call.

    Returns:
      True when this process joined a cluster of more than one process.
    """
    coordinator = coordinator or os.environ.get(ENV_COORDINATOR)
    if not coordinator:
        return False
    try:
        num_processes = int(num_processes if num_processes is not None else os.environ[ENV_NUM_PROCESSES])
        process_id = int(process_id if process_id is not None else os.environ[ENV_PROCESS_ID])
    except KeyError as e:
        raise ValueError(f"a coordinator address is set, so the number of processes and this process's id are needed too (flag or {e.args[0]})") from None
    if not 0 <= process_id < num_processes:
        raise ValueError(f"process id {process_id} is not in 0 … {num_processes - 1}")
    if jax.config.jax_platforms in (None, "", "cpu") or os.environ.get("JAX_PLATFORMS", "") == "cpu":
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    return num_processes > 1


def make_mesh(devices: list | None = None) -> Mesh:
    """A 1-D data-parallel mesh over ``devices`` (default: every device of every process)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def global_batch(mesh: Mesh, *arrays: np.ndarray) -> tuple[jax.Array, ...]:
    """This process's rows → global arrays sharded along the batch over ``mesh``."""
    sharding = NamedSharding(mesh, P(DATA_AXIS))
    return tuple(jax.make_array_from_process_local_data(sharding, a) for a in arrays)


def replicated(mesh: Mesh) -> NamedSharding:
    """The sharding of values every device holds whole (parameters, optimizer state)."""
    return NamedSharding(mesh, P())


def sync_processes(name: str) -> None:
    """Wait until every process reaches the barrier ``name`` (a no-op on one process).

    Multi-host runs need it where the primary process prepares data for all, and at the end,
    where a process that exits early fails the cluster's shutdown.
    """
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def to_host(x: jax.Array) -> np.ndarray:
    """A (possibly multi-process) array as a numpy array on this host."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)

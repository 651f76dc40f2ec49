"""Run a batch of independent runs over every available device (a 1-D mesh).

The runs of a `vmap`ped batch never interact, so each device can run its slice of the
batch alone: `shard_runs` wraps ``vmap(fn)`` in `jax.shard_map` over a mesh on the batch
axis. Each device then executes its own loops (a vmapped `while_loop` stops when *its*
runs are done, with no cross-device synchronisation), which is what lets the two cores
of a laptop work in parallel with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``
(measured 2.25x over one device for Dyna phases), and the same code spans 8 GPUs.

Several hosts: call `initialize_distributed` in every process first; `jax.devices()` is
then the devices of all hosts, `batch_mesh` spans them, every process passes the same
(host) inputs, and `to_host` gathers a sharded result into every process's memory
(docs/scaling.md).

Results per run do not depend on how the batch is split, up to float rounding in
batched kernels (tests/test_parallel.py compares sharded and single-device runs).
"""

from __future__ import annotations

import os
from typing import Callable, Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def host_device_flag(count: int | None = None) -> None:
    """Ask XLA for ``count`` CPU devices (default: one per core). Effective only before
    jax initialises its backend (call it first thing in a script); a no-op if XLA_FLAGS
    already sets a device count."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        count = count or os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()


def batch_mesh(batch_size: int, devices=None) -> Mesh:
    """The largest 1-D mesh of ``devices`` (default: all) whose size divides ``batch_size``.

    Over several processes the mesh takes the same number of devices from each (every
    process must hold a part of the batch), so ``batch_size`` must then be a multiple of
    the number of processes.
    """
    devices = list(devices if devices is not None else jax.devices())
    processes = sorted({d.process_index for d in devices})
    local = [[d for d in devices if d.process_index == p] for p in processes]
    per_process = min(len(ds) for ds in local)
    while per_process and batch_size % (per_process * len(processes)):
        per_process -= 1
    if not per_process:
        raise ValueError(f"batch size {batch_size} is not a multiple of the number of "
                         f"processes ({len(processes)})")
    chosen = [d for ds in local for d in ds[:per_process]]
    return Mesh(np.array(chosen), (BATCH_AXIS,))


def shard_runs(fn: Callable, in_axes: Sequence[int | None], mesh: Mesh | None) -> Callable:
    """``vmap(fn, in_axes)`` with its batch split over ``mesh`` (plain vmap if None).

    Arguments with axis 0 are split over the mesh, ``None`` ones are replicated; every
    output has the batch axis first. The result is not jitted: the caller decides.
    """
    batched = jax.vmap(fn, in_axes=tuple(in_axes))
    if mesh is None or mesh.size == 1:
        return batched
    specs = tuple(PartitionSpec(BATCH_AXIS) if a == 0 else PartitionSpec() for a in in_axes)
    if any(a not in (0, None) for a in in_axes):
        raise ValueError(f"in_axes must be 0 or None, got {in_axes}")
    return jax.shard_map(batched, mesh=mesh, in_specs=specs,
                         out_specs=PartitionSpec(BATCH_AXIS), check_vma=False)


def shard_batch(tree, mesh: Mesh):
    """Place every leaf's leading (batch) axis across ``mesh``."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec(BATCH_AXIS)))


def initialize_distributed(coordinator_address: str, num_processes: int,
                           process_id: int) -> None:
    """Join a multi-process (multi-host) run: `jax.distributed.initialize`, with Gloo
    collectives on CPU (GPU/TPU backends bring their own). Call it in every process
    before any computation; ``coordinator_address`` is ``host:port`` of process 0."""
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"need 0 <= process_id < num_processes, got {process_id}, "
                         f"{num_processes}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator_address,
                               num_processes=num_processes, process_id=process_id)


def is_main_process() -> bool:
    """True in process 0 (the one that writes files and prints progress)."""
    return jax.process_index() == 0


def to_host(tree):
    """Every leaf as a numpy array holding the *global* value, in every process.

    On one process this is `jax.device_get`; arrays spread over several processes are
    all-gathered first (a collective: every process must call it, in the same order).
    """
    if jax.process_count() == 1:
        return jax.tree.map(np.asarray, jax.device_get(tree))
    leaves, treedef = jax.tree.flatten(tree)
    spread = [i for i, x in enumerate(leaves)
              if isinstance(x, jax.Array) and not x.is_fully_addressable]
    # Gather only the leaves that live on several processes: process_allgather would
    # concatenate host-local leaves (identical in every process) instead.
    gathered = multihost_utils.process_allgather([leaves[i] for i in spread], tiled=True)
    for i, x in zip(spread, gathered):
        leaves[i] = x
    return jax.tree.unflatten(treedef, [np.asarray(x) for x in leaves])

"""Run a batch of independent runs over every available device (a 1-D mesh).

The runs of a `vmap`ped batch never interact, so each device can run its slice of the
batch alone: `shard_runs` wraps ``vmap(fn)`` in `jax.shard_map` over a mesh on the batch
axis. Each device then executes its own loops (a vmapped `while_loop` stops when *its*
runs are done, with no cross-device synchronisation), which is what lets the two cores
of a laptop work in parallel with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``
(measured 2.25x over one device for Dyna phases), and the same code spans 8 GPUs.

Results per run do not depend on how the batch is split, up to float rounding in
batched kernels (tests/test_parallel.py compares sharded and single-device runs).
"""

from __future__ import annotations

import os
from typing import Callable, Sequence

import jax
import numpy as np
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
    """The largest 1-D mesh of ``devices`` (default: all) whose size divides ``batch_size``."""
    devices = list(devices if devices is not None else jax.devices())
    n = len(devices)
    while batch_size % n:
        n -= 1
    return Mesh(np.array(devices[:n]), (BATCH_AXIS,))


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

"""Shard a batch of independent runs over every available device (a 1-D mesh).

The runs of a `vmap`ped batch never interact, so splitting the leading batch axis over
devices changes no result: the same command uses one CPU, both cores of a laptop (with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``), or 8 GPUs. `jit` propagates the
input sharding through the computation.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "batch"


def host_device_flag(count: int | None = None) -> None:
    """Ask XLA for ``count`` CPU devices (default: one per core). Call before importing
    jax's backend, e.g. at the top of a script; a no-op if XLA_FLAGS already sets it."""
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


def shard_batch(tree, mesh: Mesh):
    """Place every leaf's leading (batch) axis across ``mesh``."""
    sharding = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    return jax.device_put(tree, sharding)


def replicate(tree, mesh: Mesh):
    """Place a copy of every leaf on each device of ``mesh``."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))

"""Batches of env params with chosen fields perturbed (domain randomisation, transfer)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp


def perturb(params: Any, batch_size: int, key: jax.Array | None = None, **fields) -> Any:
    """Stack ``batch_size`` copies of ``params`` with some float fields replaced.

    Each keyword names a params field and gives either a number (every member of the
    batch gets it) or a ``(low, high)`` pair (each member draws ``U[low, high)`` with
    ``key``; every ranged field uses its own sub-key). The result has a leading batch
    axis of size ``batch_size`` on every leaf, ready for ``jax.vmap``.

    Example::

        env, params = rlmeta.envs.make("acrobot", "paper-train")
        batch = perturb(params, 64, key, gravity=(9.0, 13.0), link_mass_1=1.2)

    Raises:
      ValueError: for an unknown or static field, a non-positive ``batch_size``, a range
        given without ``key``, or a malformed range.
    """
    if not isinstance(batch_size, int) or batch_size <= 0:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    leaf_fields = {
        f.name
        for f in dataclasses.fields(params)
        if f.metadata.get("pytree_node", True)
    }
    static_fields = {f.name for f in dataclasses.fields(params)} - leaf_fields
    batch = jax.tree.map(
        lambda x: jnp.broadcast_to(jnp.asarray(x), (batch_size,) + jnp.shape(x)), params
    )
    ranged = sorted(n for n, v in fields.items() if isinstance(v, (tuple, list)))
    if ranged and key is None:
        raise ValueError(f"fields {ranged} are ranges and need a key")
    keys = dict(zip(ranged, jax.random.split(key, len(ranged)))) if ranged else {}
    replacements = {}
    for name, value in fields.items():
        if name in static_fields:
            raise ValueError(f"field {name!r} is static and cannot vary within a batch")
        if name not in leaf_fields:
            raise ValueError(
                f"unknown field {name!r}; perturbable fields: {', '.join(sorted(leaf_fields))}"
            )
        dtype = jnp.result_type(getattr(batch, name))
        if name in keys:
            if len(value) != 2 or not value[0] <= value[1]:
                raise ValueError(f"range for {name!r} must be (low, high), got {value!r}")
            low, high = value
            replacements[name] = jax.random.uniform(
                keys[name], (batch_size,), dtype=dtype, minval=low, maxval=high
            )
        else:
            replacements[name] = jnp.full((batch_size,), value, dtype=dtype)
    return batch.replace(**replacements)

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


def override(params: Any, assignments) -> Any:
    """``params`` with some scalar fields set: one env variant for a whole study.

    ``assignments`` is a sequence of ``"name=value"`` strings (as on a command line) or a
    mapping ``{name: value}``. Each value is converted to the type of the field's current
    value (bool, int or float: ``max_steps_in_episode=300`` stays an int). Unlike
    `perturb`, static fields may be set too (they hold for the whole study).

    Example::

        env, params = rlmeta.envs.make("gymnax:CartPole-v1")
        test_params = override(params, ["gravity=12.0", "masspole=0.2"])

    Raises:
      ValueError: for a malformed assignment, a field named twice, an unknown field (the
        message lists the valid ones), a non-scalar field, a value of the wrong type, or
        a count (`POSITIVE_COUNTS`) below 1.
    """
    if isinstance(assignments, str):
        raise ValueError(f"assignments must be a list of name=value, got the string "
                         f"{assignments!r}")
    if hasattr(assignments, "items"):
        pairs = list(assignments.items())
    else:
        pairs = []
        for item in assignments:
            name, sep, value = str(item).partition("=")
            if not sep or not name.strip() or not value.strip():
                raise ValueError(f"env params override {item!r} is not name=value")
            pairs.append((name.strip(), value.strip()))
    names = [n for n, _ in pairs]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"env params {repeated} are set more than once")
    fields = {f.name for f in dataclasses.fields(params)}
    scalar = {n for n in fields if jnp.ndim(getattr(params, n)) == 0}
    replacements = {}
    for name, value in pairs:
        if name not in fields:
            raise ValueError(f"unknown env params field {name!r}; valid fields: "
                             f"{', '.join(sorted(scalar))}")
        if name not in scalar:
            raise ValueError(f"env params field {name!r} is not a scalar and cannot be set")
        replacements[name] = _convert(name, value, getattr(params, name))
    return params.replace(**replacements)


# Int fields that count something (steps of an episode, integrator sub-steps): an
# override must be at least 1 (0 or a negative count runs no episode or no physics).
POSITIVE_COUNTS = ("max_steps_in_episode", "num_substeps")


def _convert(name: str, value, current):
    """``value`` as the type of ``current`` (a field's value), or ValueError."""
    kind = jnp.asarray(current).dtype
    text = str(value).strip()
    try:
        if kind == jnp.bool_:
            if isinstance(value, bool):
                return value
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        number = float(text)
        if jnp.issubdtype(kind, jnp.integer):
            if number != int(number):  # int(inf) raises OverflowError
                raise ValueError
            number = int(number)
    except (TypeError, ValueError, OverflowError):
        kind_name = ("a bool" if kind == jnp.bool_ else
                     "an int" if jnp.issubdtype(kind, jnp.integer) else "a float")
        raise ValueError(f"env params field {name!r} takes {kind_name}, got {value!r}") from None
    if jnp.issubdtype(kind, jnp.integer):
        low, high = int(jnp.iinfo(kind).min), int(jnp.iinfo(kind).max)
        if not low <= number <= high:
            raise ValueError(f"env params field {name!r} must be an int in [{low}, {high}] "
                             f"({kind}), got {value!r}")
        if name in POSITIVE_COUNTS and number < 1:
            raise ValueError(f"env params field {name!r} is a count and must be >= 1, "
                             f"got {value!r}")
        return number
    if not jnp.isfinite(number):
        raise ValueError(f"env params field {name!r} must be finite, got {value!r}")
    return number

"""Pytree helpers shared by the learners."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def select(pred, on_true, on_false):
    """Leafwise ``jnp.where(pred, on_true, on_false)`` over two pytrees of one structure.

    ``pred``: a bool array whose shape is a prefix of every leaf's shape (a scalar, or
    ``[B]`` to pick per run in a batched tree); it is broadcast over the trailing axes.
    """
    pred = jnp.asarray(pred)

    def pick(t, f):
        return jnp.where(jnp.reshape(pred, pred.shape + (1,) * (jnp.ndim(t) - pred.ndim)), t, f)

    return jax.tree.map(pick, on_true, on_false)

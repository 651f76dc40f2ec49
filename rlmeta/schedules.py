"""Heuristic rollout-length schedules: pure functions of the decision index.

Decision ``i`` (0-based, ``0 <= i < num_decisions``) happens at the end of phase ``i + 1``
and sets the rollout length K of the synthetic rollouts that follow it. Linear schedules
interpolate over the decisions and round half up to the nearest integer (SPEC 4).
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

MAX_ROLLOUT_LENGTH = 32

Schedule = Callable[[jnp.ndarray, int], jnp.ndarray]


def _round(x):
    return jnp.floor(x + 0.5).astype(jnp.int32)


def _progress(i, num_decisions):
    """0 at the first decision, 1 at the last."""
    return jnp.asarray(i, jnp.float32) / max(num_decisions - 1, 1)


def constant(k: int) -> Schedule:
    """K = ``k`` at every decision."""
    if not 0 <= k <= MAX_ROLLOUT_LENGTH:
        raise ValueError(f"rollout length must be in [0, {MAX_ROLLOUT_LENGTH}], got {k}")
    return lambda i, num_decisions: jnp.full(jnp.shape(i), k, jnp.int32)


def decreasing(i, num_decisions, k_max: int = MAX_ROLLOUT_LENGTH):
    """DEC: K = k_max at the first decision, linearly down to 0 at the last."""
    return _round(k_max * (1.0 - _progress(i, num_decisions)))


def increasing(i, num_decisions, k_max: int = MAX_ROLLOUT_LENGTH):
    """INC: K = 0 at the first decision, linearly up to k_max at the last."""
    return _round(k_max * _progress(i, num_decisions))


def increasing_decreasing(i, num_decisions, k_max: int = MAX_ROLLOUT_LENGTH):
    """INC-DEC: 0 -> k_max over the first half of the decisions, k_max -> 0 over the second."""
    return _round(k_max * (1.0 - jnp.abs(2.0 * _progress(i, num_decisions) - 1.0)))


SCHEDULES: dict[str, Schedule] = {
    "K=0": constant(0),
    "K=16": constant(16),
    "K=32": constant(32),
    "DEC": decreasing,
    "INC": increasing,
    "INC-DEC": increasing_decreasing,
}


def get(name: str) -> Schedule:
    """The schedule called ``name`` (``K=0``, ``K=16``, ``K=32``, ``DEC``, ``INC``, ``INC-DEC``)."""
    if name not in SCHEDULES:
        raise ValueError(f"unknown schedule {name!r}; valid: {', '.join(SCHEDULES)}")
    return SCHEDULES[name]


def rollout_lengths(name: str, num_decisions: int) -> jnp.ndarray:
    """The whole K sequence ``[num_decisions]`` int32 of schedule ``name``."""
    return get(name)(jnp.arange(num_decisions), num_decisions)

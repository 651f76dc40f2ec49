"""Heuristic rollout-length schedules: pure functions of the decision index.

Decision ``i`` (0-based, ``0 <= i < num_decisions``) happens at the end of phase ``i + 1``
and sets the rollout length K of the synthetic rollouts that follow it. Linear schedules
interpolate over the decisions and round half up to the nearest integer (SPEC 4). Every
schedule takes the cap on K, ``max_rollout_length`` (`rlmeta.dyna.DynaConfig`'s, the one
cap): DEC, INC and INC-DEC run between 0 and the cap, and a constant above the cap is
clipped to it (so with a cap of 16, "K=32" runs, and is recorded, as K = 16).
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

# (decision index [...], num_decisions, max_rollout_length) -> K [...] int32
Schedule = Callable[[jnp.ndarray, int, int], jnp.ndarray]


def _round(x):
    return jnp.floor(x + 0.5).astype(jnp.int32)


def _progress(i, num_decisions):
    """0 at the first decision, 1 at the last."""
    return jnp.asarray(i, jnp.float32) / max(num_decisions - 1, 1)


def constant(k: int) -> Schedule:
    """K = ``k`` at every decision (clipped to the cap)."""
    if k < 0:
        raise ValueError(f"rollout length must be >= 0, got {k}")
    return lambda i, num_decisions, max_rollout_length: jnp.full(
        jnp.shape(i), min(k, max_rollout_length), jnp.int32)


def decreasing(i, num_decisions, max_rollout_length: int):
    """DEC: K = the cap at the first decision, linearly down to 0 at the last."""
    return _round(max_rollout_length * (1.0 - _progress(i, num_decisions)))


def increasing(i, num_decisions, max_rollout_length: int):
    """INC: K = 0 at the first decision, linearly up to the cap at the last."""
    return _round(max_rollout_length * _progress(i, num_decisions))


def increasing_decreasing(i, num_decisions, max_rollout_length: int):
    """INC-DEC: 0 -> cap over the first half of the decisions, cap -> 0 over the second."""
    return _round(max_rollout_length * (1.0 - jnp.abs(2.0 * _progress(i, num_decisions) - 1.0)))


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


def rollout_lengths(name: str, num_decisions: int, max_rollout_length: int) -> jnp.ndarray:
    """The whole K sequence ``[num_decisions]`` int32 of schedule ``name`` under the cap."""
    if max_rollout_length < 0:
        raise ValueError(f"max_rollout_length must be >= 0, got {max_rollout_length}")
    return get(name)(jnp.arange(num_decisions), num_decisions, max_rollout_length)

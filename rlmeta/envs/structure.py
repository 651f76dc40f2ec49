"""The known structure of an env's observation space, which a model's predictions should keep.

A learned dynamics model predicts observations freely: Acrobot's predicted ``(cos θ, sin θ)``
pairs leave the unit circle, MountainCar's predicted positions pass the walls. Each env
declares what it knows of its observations as an `ObservationStructure`:

- ``angle_pairs``: ``(cos index, sin index)`` pairs that lie on the unit circle;
- ``bounds(params) -> (low, high)``: per-dimension bounds (``±inf`` where unbounded), a
  function of the env params since the bounds are perturbable leaves;
- ``inelastic_walls``: ``(position index, velocity index)`` pairs where a position at its
  lower bound has a velocity >= 0 (MountainCar's left wall stops the car).

`project` maps an observation onto that structure; `off_space` measures how far an
observation is from it. Both work on one observation ``[obs_size]`` and broadcast over
leading axes; the caller `vmap`s or broadcasts.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

# An observation within this (absolute) distance of a bound is on it: float32 rounding
# of the env's own clipped values must not count as leaving the space.
BOUND_TOLERANCE = 1e-6


@dataclasses.dataclass(frozen=True)
class ObservationStructure:
    """What is known of an env's observations (static; hashable).

    Attributes:
      angle_pairs: ``(cos index, sin index)`` pairs on the unit circle.
      bounds: ``bounds(params) -> (low [obs_size], high [obs_size])``, or None.
      inelastic_walls: ``(position index, velocity index)`` pairs: at the position's lower
        bound the velocity is >= 0.
    """

    angle_pairs: tuple[tuple[int, int], ...] = ()
    bounds: Callable[[Any], tuple[jax.Array, jax.Array]] | None = None
    inelastic_walls: tuple[tuple[int, int], ...] = ()

    def describe(self) -> str:
        """One line naming what is declared (for configs and help text)."""
        parts = []
        if self.angle_pairs:
            parts.append(f"(cos, sin) pairs at {list(self.angle_pairs)}")
        if self.bounds is not None:
            parts.append("per-dimension bounds")
        if self.inelastic_walls:
            parts.append(f"inelastic walls (position, velocity) at {list(self.inelastic_walls)}")
        return ", ".join(parts) or "nothing"


class OffSpace(NamedTuple):
    """How far one observation is from its env's observation space."""

    unit_circle_error: jax.Array  # mean over angle pairs of | ||(cos, sin)|| - 1 | (0: none)
    out_of_bounds: jax.Array  # bool: a bound or a wall is violated


def project(structure: ObservationStructure, obs: jax.Array, params) -> jax.Array:
    """``obs`` mapped onto the structure: angle pairs to unit length, dimensions clipped
    to their bounds, then velocities at an inelastic wall made >= 0."""
    for c, s in structure.angle_pairs:
        norm = jnp.sqrt(obs[..., c] ** 2 + obs[..., s] ** 2)
        tiny = norm < 1e-6  # no direction: the angle 0
        safe = jnp.where(tiny, 1.0, norm)
        obs = obs.at[..., c].set(jnp.where(tiny, 1.0, obs[..., c] / safe))
        obs = obs.at[..., s].set(jnp.where(tiny, 0.0, obs[..., s] / safe))
    if structure.bounds is not None:
        low, high = structure.bounds(params)
        obs = jnp.clip(obs, low.astype(obs.dtype), high.astype(obs.dtype))
        for p, v in structure.inelastic_walls:
            at_wall = obs[..., p] <= low[p]
            obs = obs.at[..., v].set(jnp.where(at_wall, jnp.maximum(obs[..., v], 0.0),
                                               obs[..., v]))
    return obs


def off_space(structure: ObservationStructure, obs: jax.Array, params) -> OffSpace:
    """`OffSpace` of ``obs``: its unit-circle error and whether it violates a bound or wall."""
    batch = obs.shape[:-1]
    if structure.angle_pairs:
        errors = [jnp.abs(jnp.sqrt(obs[..., c] ** 2 + obs[..., s] ** 2) - 1.0)
                  for c, s in structure.angle_pairs]
        circle = sum(errors) / len(errors)
    else:
        circle = jnp.zeros(batch, obs.dtype)
    outside = jnp.zeros(batch, bool)
    if structure.bounds is not None:
        low, high = structure.bounds(params)
        beyond = jnp.logical_or(obs < low - BOUND_TOLERANCE, obs > high + BOUND_TOLERANCE)
        outside = jnp.any(beyond, axis=-1)
        for p, v in structure.inelastic_walls:
            wall = jnp.logical_and(obs[..., p] <= low[p] + BOUND_TOLERANCE,
                                   obs[..., v] < -BOUND_TOLERANCE)
            outside = jnp.logical_or(outside, wall)
    return OffSpace(circle, outside)

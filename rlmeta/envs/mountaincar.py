"""MountainCar (Moore 1990) in pure JAX, with every constant a perturbable leaf.

Dynamics (all presets): state (x, v), actions {0, 1, 2},

    v <- clip(v + (a - 1) * force - cos(3 x) * gravity, -max_speed, max_speed)
    x <- clip(x + v, min_position, max_position);  v <- 0 if x == min_position and v < 0

The goal is a side of the valley: ``goal_side = +1`` means done when x >= goal_position
and v >= goal_velocity (Gymnasium's right hill); ``goal_side = -1`` mirrors it (done when
x <= goal_position and v <= -goal_velocity), which is how the paper's test goal at -1.1 on
the left hill is expressed (see docs/protocol.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rlmeta.envs.core import Environment, reward_for
from rlmeta.envs.structure import ObservationStructure


@struct.dataclass
class MountainCarParams:
    """Physical constants and conventions (float leaves; the step limit is static)."""

    min_position: float = -1.2
    max_position: float = 0.6
    max_speed: float = 0.07
    goal_position: float = 0.5
    goal_velocity: float = 0.0
    goal_side: float = 1.0  # +1: right hill (x >= goal); -1: left hill (x <= goal)
    force: float = 0.001
    gravity: float = 0.0025
    start_position_low: float = -0.6
    start_position_high: float = -0.4
    step_reward: float = -1.0
    goal_reward: float = -1.0
    timeout_reward: float = -1.0
    max_steps_in_episode: int = struct.field(pytree_node=False, default=200)


@struct.dataclass
class MountainCarState:
    """The car's position and velocity, and the step count."""

    position: jax.Array
    velocity: jax.Array
    time: jax.Array  # int32 steps taken in this episode


def observe(state: MountainCarState, params: MountainCarParams | None = None) -> jax.Array:
    """Observation ``[position, velocity]`` (shape ``[2]``)."""
    del params
    return jnp.stack([state.position, state.velocity])


def reset(key: jax.Array, params: MountainCarParams):
    """Start at x ~ U[start_position_low, start_position_high), v = 0."""
    position = jax.random.uniform(
        key, (), minval=params.start_position_low, maxval=params.start_position_high
    )
    state = MountainCarState(
        position=position,
        velocity=jnp.zeros_like(position),
        time=jnp.zeros((), jnp.int32),
    )
    return observe(state), state


def is_terminal(state: MountainCarState, params: MountainCarParams) -> jax.Array:
    """Goal test on the configured side of the valley."""
    side = params.goal_side
    return jnp.logical_and(
        side * (state.position - params.goal_position) >= 0.0,
        side * state.velocity >= params.goal_velocity,
    )


def step(key: jax.Array, state: MountainCarState, action, params: MountainCarParams):
    """One step (no reset). Returns ``(obs, state, reward, terminated, truncated, {})``."""
    del key  # deterministic dynamics
    velocity = (
        state.velocity
        + (action - 1) * params.force
        - jnp.cos(3.0 * state.position) * params.gravity
    )
    velocity = jnp.clip(velocity, -params.max_speed, params.max_speed)
    position = jnp.clip(state.position + velocity, params.min_position, params.max_position)
    hit_left_wall = jnp.logical_and(position == params.min_position, velocity < 0)
    velocity = jnp.where(hit_left_wall, jnp.zeros_like(velocity), velocity)
    next_state = MountainCarState(position=position, velocity=velocity, time=state.time + 1)
    terminated = is_terminal(next_state, params)
    truncated = next_state.time >= params.max_steps_in_episode
    reward = reward_for(terminated, truncated, params)
    return observe(next_state), next_state, reward, terminated, truncated, {}


def is_terminal_observation(obs: jax.Array, params: MountainCarParams) -> jax.Array:
    """`is_terminal` of the state whose observation is ``obs`` (position, velocity)."""
    return is_terminal(MountainCarState(obs[..., 0], obs[..., 1], jnp.zeros((), jnp.int32)),
                       params)


def bounds(params: MountainCarParams):
    """``(low, high)`` of ``[position, velocity]``."""
    low = jnp.stack([jnp.asarray(params.min_position), -jnp.asarray(params.max_speed)])
    high = jnp.stack([jnp.asarray(params.max_position), jnp.asarray(params.max_speed)])
    return low, high


# Positions and velocities are clipped; at the left wall the car stops (v >= 0).
STRUCTURE = ObservationStructure(bounds=bounds, inelastic_walls=((0, 1),))

ENV = Environment(
    name="mountaincar",
    num_actions=3,
    observation_size=2,
    reset=reset,
    step=step,
    observe=observe,
    is_terminal=is_terminal,
    observation_structure=STRUCTURE,
    is_terminal_observation=is_terminal_observation,
)

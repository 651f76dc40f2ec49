"""Acrobot (Sutton 1996), "book" dynamics, in pure JAX with perturbable physics.

State (θ1, θ2, θ̇1, θ̇2); observation ``[cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2]``;
torques ``(a - 1) * max_torque`` for a in {0, 1, 2}. One env step integrates the
equations of motion over ``dt`` with ``num_substeps`` fixed RK4 steps (Gymnasium: one),
then wraps the angles to [-π, π] and clips the velocities. Success when the tip is above
``goal_height``: ``-cos θ1 - cos(θ1 + θ2) > goal_height``.

Unlike Gymnasium and gymnax, gravity is a parameter (the paper's test variant uses 12).
The link B length enters only rendering in the book dynamics; it is kept as a leaf so the
paper's perturbation table maps one-to-one onto params.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rlmeta.envs.core import Environment, reward_for
from rlmeta.envs.structure import ObservationStructure


@struct.dataclass
class AcrobotParams:
    """Physical constants and conventions (float leaves; sub-steps and limit static)."""

    dt: float = 0.2
    gravity: float = 9.8
    link_length_1: float = 1.0
    link_length_2: float = 1.0
    link_mass_1: float = 1.0
    link_mass_2: float = 1.0
    link_com_pos_1: float = 0.5
    link_com_pos_2: float = 0.5
    link_moi: float = 1.0
    max_vel_1: float = 4.0 * jnp.pi
    max_vel_2: float = 9.0 * jnp.pi
    max_torque: float = 1.0
    goal_height: float = 1.0
    init_state_range: float = 0.1  # start state ~ U(-r, r)^4
    step_reward: float = -1.0
    goal_reward: float = 0.0
    timeout_reward: float = -1.0
    num_substeps: int = struct.field(pytree_node=False, default=1)
    max_steps_in_episode: int = struct.field(pytree_node=False, default=500)


@struct.dataclass
class AcrobotState:
    """Joint angles and velocities of the two links, and the step count."""

    theta1: jax.Array
    theta2: jax.Array
    dtheta1: jax.Array
    dtheta2: jax.Array
    time: jax.Array  # int32 steps taken in this episode


def observe(state: AcrobotState, params: AcrobotParams | None = None) -> jax.Array:
    """Observation ``[cos θ1, sin θ1, cos θ2, sin θ2, θ̇1, θ̇2]`` (shape ``[6]``)."""
    del params
    # jnp.array, not jnp.stack: under vmap stack builds [6, B] then transposes, which
    # measured 1.3-1.46x slower at batch 1024 (benchmarks/env_step_variants.py at commit 9f45cf6).
    return jnp.array(
        [
            jnp.cos(state.theta1),
            jnp.sin(state.theta1),
            jnp.cos(state.theta2),
            jnp.sin(state.theta2),
            state.dtheta1,
            state.dtheta2,
        ]
    )


def reset(key: jax.Array, params: AcrobotParams):
    """Start at ``U(-init_state_range, init_state_range)^4``."""
    s = jax.random.uniform(
        key, (4,), minval=-params.init_state_range, maxval=params.init_state_range
    )
    state = AcrobotState(s[0], s[1], s[2], s[3], jnp.zeros((), jnp.int32))
    return observe(state), state


def dynamics(s: jax.Array, torque, params: AcrobotParams) -> jax.Array:
    """Time derivative of ``s = [θ1, θ2, θ̇1, θ̇2]`` (book version, Gymnasium's algebra)."""
    m1, m2 = params.link_mass_1, params.link_mass_2
    l1 = params.link_length_1
    lc1, lc2 = params.link_com_pos_1, params.link_com_pos_2
    i1 = i2 = params.link_moi
    g = params.gravity
    theta1, theta2, dtheta1, dtheta2 = s[0], s[1], s[2], s[3]
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * jnp.cos(theta2)) + i1 + i2
    d2 = m2 * (lc2**2 + l1 * lc2 * jnp.cos(theta2)) + i2
    phi2 = m2 * lc2 * g * jnp.cos(theta1 + theta2 - jnp.pi / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * dtheta2**2 * jnp.sin(theta2)
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * jnp.sin(theta2)
        + (m1 * lc1 + m2 * l1) * g * jnp.cos(theta1 - jnp.pi / 2)
        + phi2
    )
    ddtheta2 = (
        torque + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1**2 * jnp.sin(theta2) - phi2
    ) / (m2 * lc2**2 + i2 - d2**2 / d1)
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return jnp.stack([dtheta1, dtheta2, ddtheta1, ddtheta2])


def integrate(s: jax.Array, torque, params: AcrobotParams, num_substeps: int) -> jax.Array:
    """``num_substeps`` classical RK4 steps of ``dt / num_substeps`` (no wrap or clip)."""
    h = params.dt / num_substeps
    for _ in range(num_substeps):  # static and small: unrolled for speed
        k1 = dynamics(s, torque, params)
        k2 = dynamics(s + h / 2.0 * k1, torque, params)
        k3 = dynamics(s + h / 2.0 * k2, torque, params)
        k4 = dynamics(s + h * k3, torque, params)
        s = s + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return s


def wrap(x: jax.Array, low: float, high: float) -> jax.Array:
    """Gymnasium's ``wrap``: shift by whole periods into [low, high] (``high`` stays)."""
    period = high - low
    x = jnp.where(x > high, x - period * jnp.ceil((x - high) / period), x)
    return jnp.where(x < low, x + period * jnp.ceil((low - x) / period), x)


def is_terminal(state: AcrobotState, params: AcrobotParams) -> jax.Array:
    """Tip above ``goal_height``."""
    height = -jnp.cos(state.theta1) - jnp.cos(state.theta2 + state.theta1)
    return height > params.goal_height


def step(key: jax.Array, state: AcrobotState, action, params: AcrobotParams):
    """One step (no reset). Returns ``(obs, state, reward, terminated, truncated, {})``."""
    del key  # deterministic dynamics (no torque noise)
    torque = (action - 1) * params.max_torque
    s = jnp.stack([state.theta1, state.theta2, state.dtheta1, state.dtheta2])
    s = integrate(s, torque, params, params.num_substeps)
    next_state = AcrobotState(
        theta1=wrap(s[0], -jnp.pi, jnp.pi),
        theta2=wrap(s[1], -jnp.pi, jnp.pi),
        dtheta1=jnp.clip(s[2], -params.max_vel_1, params.max_vel_1),
        dtheta2=jnp.clip(s[3], -params.max_vel_2, params.max_vel_2),
        time=state.time + 1,
    )
    terminated = is_terminal(next_state, params)
    truncated = next_state.time >= params.max_steps_in_episode
    reward = reward_for(terminated, truncated, params)
    return observe(next_state), next_state, reward, terminated, truncated, {}


def is_terminal_observation(obs: jax.Array, params: AcrobotParams) -> jax.Array:
    """`is_terminal` from the observation: the tip height is
    ``-cos θ1 - cos(θ1 + θ2) = -cos θ1 - (cos θ1 cos θ2 - sin θ1 sin θ2)``."""
    c1, s1, c2, s2 = obs[..., 0], obs[..., 1], obs[..., 2], obs[..., 3]
    return -c1 - (c1 * c2 - s1 * s2) > params.goal_height


def bounds(params: AcrobotParams):
    """``(low, high)`` of the observation: cosines and sines in [-1, 1], clipped velocities."""
    one = jnp.ones(())
    v1, v2 = jnp.asarray(params.max_vel_1), jnp.asarray(params.max_vel_2)
    high = jnp.stack([one, one, one, one, v1, v2])
    return -high, high


# Two (cos, sin) pairs on the unit circle; velocities clipped.
STRUCTURE = ObservationStructure(angle_pairs=((0, 1), (2, 3)), bounds=bounds)

ENV = Environment(
    name="acrobot",
    num_actions=3,
    observation_size=6,
    reset=reset,
    step=step,
    observe=observe,
    is_terminal=is_terminal,
    observation_structure=STRUCTURE,
    is_terminal_observation=is_terminal_observation,
)

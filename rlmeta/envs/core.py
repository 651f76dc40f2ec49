"""The environment interface shared by every rlmeta env.

An environment is a bundle of pure functions with gymnax-style signatures:

    reset(key, params)                -> (obs, state)
    step(key, state, action, params)  -> (obs, state, reward, terminated, truncated, info)

`params` and `state` are `flax.struct.dataclass` pytrees, so a batch of perturbed params
is just a params object with a leading batch axis on its leaves, and one compiled
function serves the whole batch under `jax.vmap`.

`terminated` (a true terminal state: the DQN target bootstraps no further) and
`truncated` (the episode step limit: not a terminal state) are reported separately, as in
Gymnasium. Both can be true on the same step.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from rlmeta.envs.structure import ObservationStructure

ResetFn = Callable[[jax.Array, Any], tuple[jax.Array, Any]]
StepFn = Callable[[jax.Array, Any, jax.Array, Any], tuple]


@dataclasses.dataclass(frozen=True)
class Environment:
    """A pure-function environment (hashable, so it can be a static argument).

    Attributes:
      name: registry name, e.g. ``"mountaincar"``.
      num_actions: size of the discrete action space.
      observation_size: length of the (flat, float) observation vector.
      reset: ``reset(key, params) -> (obs, state)``.
      step: ``step(key, state, action, params) -> (obs, state, reward, terminated,
        truncated, info)``; does not reset. ``state.time`` counts steps in the episode.
      observe: ``observe(state, params) -> obs``.
      is_terminal: ``is_terminal(state, params) -> bool``: the goal test of a state.
      observation_structure: what is known of the observation space (unit-circle
        pairs, bounds, walls; `rlmeta.envs.structure`), or None where nothing is declared.
      is_terminal_observation: ``is_terminal_observation(obs, params) -> bool``: the goal
        test of an observation (applied to a model's predictions: "known termination"),
        or None where the env does not declare one.
    """

    name: str
    num_actions: int
    observation_size: int
    reset: ResetFn
    step: StepFn
    observe: Callable[[Any, Any], jax.Array]
    is_terminal: Callable[[Any, Any], jax.Array]
    observation_structure: ObservationStructure | None = None
    is_terminal_observation: Callable[[jax.Array, Any], jax.Array] | None = None

    def step_autoreset(self, key, state, action, params):
        """`step`, then reset where the episode ended; see `step_autoreset`."""
        return step_autoreset(self, key, state, action, params)


def reward_for(terminated, truncated, params) -> jax.Array:
    """The per-step reward under a params' reward convention.

    Every env here pays ``params.step_reward`` per step, ``params.goal_reward`` on the
    step that reaches the goal, and ``params.timeout_reward`` on the step that hits the
    time limit (goal takes precedence when both happen). This expresses both Gymnasium's
    convention and ReinforcementLearning.jl's (0 on the step that ends the episode) as
    float leaves, so it can be perturbed and vmapped like any physical constant.
    """
    reward = jnp.where(
        terminated,
        params.goal_reward,
        jnp.where(truncated, params.timeout_reward, params.step_reward),
    )
    return reward.astype(jnp.float32)


def step_autoreset(env: Environment, key, state, action, params):
    """Step, and where the episode ended (terminated or truncated) start a new one.

    Returns ``(obs, state, reward, terminated, truncated, info)`` where ``obs``/``state``
    are the reset ones for an ending episode and ``info["final_observation"]`` is always
    the true observation reached by this step (what a replay buffer must store as the
    next observation). ``info["initial_observation"]`` is the reset observation that was
    sampled (equal to ``obs`` where the episode ended; meaningless otherwise).
    """
    key_step, reset = autoreset_draws(env, key, params)
    return step_autoreset_presampled(env, key_step, reset, state, action, params)


def autoreset_draws(env: Environment, key, params):
    """The random part of `step_autoreset(env, key, ...)`: ``(key_step, (obs, state))``.

    ``(obs, state)`` is the reset a step with ``key`` would fall back on. Depends on
    ``key`` and ``params`` only, so a loop can draw all its steps' resets in one
    vmapped call before it starts (the same bits, far fewer PRNG kernels per step on
    CPU) and pass them to `step_autoreset_presampled`.
    """
    key_step, key_reset = jax.random.split(key)
    return key_step, env.reset(key_reset, params)


def step_autoreset_presampled(env: Environment, key_step, reset, state, action, params):
    """`step_autoreset` given its draws ``(key_step, reset)`` from `autoreset_draws`.

    ``step_autoreset_presampled(env, *autoreset_draws(env, key, params), state, action,
    params)`` equals ``step_autoreset(env, key, state, action, params)`` bit for bit.
    """
    obs_reset, state_reset = reset
    obs_step, state_step, reward, terminated, truncated, info = env.step(
        key_step, state, action, params
    )
    done = jnp.logical_or(terminated, truncated)
    state_next = jax.tree.map(
        lambda r, s: jnp.where(done, r, s), state_reset, state_step
    )
    obs_next = jnp.where(done, obs_reset, obs_step)
    info = dict(info, final_observation=obs_step, initial_observation=obs_reset)
    return obs_next, state_next, reward, terminated, truncated, info

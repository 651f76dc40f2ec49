"""Double DQN as pure functions: a factory over a static config (purejaxrl/brax style).

The same kernel serves the Dyna agent (real and synthetic updates) and the metareasoner.
Every function works on one agent; the caller `vmap`s over runs.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rlmeta import config_checks as cc
from rlmeta import tree
from rlmeta.buffer import Transition
from rlmeta.networks import MLP


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """Static DQN hyperparameters (defaults: the paper's appendix 10.2).

    Attributes:
      hidden_sizes: Q-network hidden layers (ReLU).
      learning_rate: Adam step size.
      batch_size: minibatch size of one update.
      discount: gamma.
      target_update_period: copy online -> target every this many (applied) updates.
      loss: ``"huber"`` (delta 1; ReinforcementLearning.jl's DQN default, which the
        paper used) or ``"mse"``.
    """

    hidden_sizes: tuple[int, ...] = (64, 32)
    learning_rate: float = 1e-4
    batch_size: int = 32
    discount: float = 0.99
    target_update_period: int = 2000
    loss: str = "huber"

    def __post_init__(self):
        # learning_rate 0 is allowed here (a frozen network: tests use one); a study
        # refuses it (experiments.run.validate).
        cc.check_sizes("dqn.hidden_sizes", self.hidden_sizes)
        cc.check_range("dqn.learning_rate", self.learning_rate, 0)
        cc.check_count("dqn.batch_size", self.batch_size)
        cc.check_discount("dqn.discount", self.discount)
        cc.check_count("dqn.target_update_period", self.target_update_period)
        cc.check_choice("dqn.loss", self.loss, ("huber", "mse"))


@struct.dataclass
class DQNState:
    """One agent: online and target Q-net parameters, Adam state, update count."""

    params: chex.ArrayTree
    target_params: chex.ArrayTree
    opt_state: chex.ArrayTree
    num_updates: jax.Array  # int32 applied gradient updates so far


class DQN(NamedTuple):
    """The pure functions of one DQN agent (see `make_dqn`)."""

    init: Callable  # (key) -> DQNState
    q_values: Callable  # (params, obs [..., obs_size]) -> [..., num_actions]
    act: Callable  # (params, key, obs [obs_size], epsilon) -> int32 action
    update: Callable  # (state, batch Transition [B, ...], active bool) -> (state, loss)
    loss: Callable  # (params, target_params, batch) -> scalar


def linear_schedule(step, start: float, end: float, begin: float, duration: float):
    """``start`` until ``begin``, then linear to ``end`` over ``duration``, then ``end``."""
    frac = jnp.clip((jnp.asarray(step, jnp.float32) - begin) / duration, 0.0, 1.0)
    return start + frac * (end - start)


class ExplorationDraws(NamedTuple):
    """The random numbers of one epsilon-greedy choice (see `exploration_draws`)."""

    uniform: jax.Array  # [] float in [0, 1): explore where uniform < epsilon
    random_action: jax.Array  # [] int32 uniform over the actions


def exploration_draws(key: jax.Array, num_actions: int) -> ExplorationDraws:
    """The draws `epsilon_greedy(key, ...)` makes, for acting loops that draw in bulk.

    They depend on the key alone (not on the Q-values or epsilon), so a loop can draw
    all its steps' at once, vmapped over the step keys, before it starts.
    """
    key_explore, key_action = jax.random.split(key)
    return ExplorationDraws(
        uniform=jax.random.uniform(key_explore),
        random_action=jax.random.randint(key_action, (), 0, num_actions),
    )


def epsilon_greedy_from_draws(draws: ExplorationDraws, q_values: jax.Array, epsilon) -> jax.Array:
    """`epsilon_greedy` given its draws: the same action bit for bit."""
    explore = draws.uniform < epsilon
    greedy = jnp.argmax(q_values, axis=-1)
    return jnp.where(explore, draws.random_action, greedy).astype(jnp.int32)


def epsilon_greedy(key: jax.Array, q_values: jax.Array, epsilon) -> jax.Array:
    """Uniform random action with probability ``epsilon``, else argmax (first on ties)."""
    draws = exploration_draws(key, q_values.shape[-1])
    return epsilon_greedy_from_draws(draws, q_values, epsilon)


def make_dqn(config: DQNConfig, obs_size: int, num_actions: int) -> DQN:
    """Build the pure functions of a double-DQN agent for ``obs_size`` -> ``num_actions``."""
    network = MLP(config.hidden_sizes, num_actions)
    optimizer = optax.adam(config.learning_rate)

    def init(key: jax.Array) -> DQNState:
        """A fresh agent: network initialised from ``key``, target = online."""
        params = network.init(key, jnp.zeros((obs_size,), jnp.float32))
        return DQNState(
            params=params,
            target_params=params,
            opt_state=optimizer.init(params),
            num_updates=jnp.zeros((), jnp.int32),
        )

    def q_values(params, obs):
        """Q-values ``[..., num_actions]`` of observations ``[..., obs_size]``."""
        return network.apply(params, obs)

    def act(params, key, obs, epsilon):
        """An epsilon-greedy action (int32) for one observation ``[obs_size]``."""
        return epsilon_greedy(key, q_values(params, obs), epsilon)

    def loss(params, target_params, batch: Transition):
        """Double-DQN loss (Huber or MSE, ``config.loss``) of a minibatch ``[B, ...]``:
        the online net picks the next action, the target net values it."""
        chex.assert_rank(batch.obs, 2)
        q_all = q_values(params, batch.obs)  # [B, A]
        q = jnp.take_along_axis(q_all, batch.action[:, None], axis=1)[:, 0]
        # Double Q: the online net picks a', the target net values it.
        next_action = jnp.argmax(q_values(params, batch.next_obs), axis=1)
        next_q = jnp.take_along_axis(
            q_values(target_params, batch.next_obs), next_action[:, None], axis=1
        )[:, 0]
        target = batch.reward + config.discount * (1.0 - batch.terminated) * next_q
        error = q - jax.lax.stop_gradient(target)
        if config.loss == "huber":
            return jnp.mean(optax.huber_loss(error, delta=1.0))
        return jnp.mean(0.5 * error**2)

    def update(state: DQNState, batch: Transition, active=True):
        """One gradient step; a no-op (state unchanged) where ``active`` is false."""
        value, grads = jax.value_and_grad(loss)(state.params, state.target_params, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        num_updates = state.num_updates + 1
        copy = num_updates % config.target_update_period == 0
        target_params = tree.select(copy, params, state.target_params)
        new = DQNState(params, target_params, opt_state, num_updates)
        active = jnp.asarray(active)
        new = tree.select(active, new, state)
        return new, jnp.where(active, value, 0.0)

    return DQN(init=init, q_values=q_values, act=act, update=update, loss=loss)

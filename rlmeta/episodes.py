"""The episode log of a phase and the meta-state statistics computed from it (SPEC 3).

A phase's statistics are J (the mean return of the episodes that ended in the phase),
their mean length, and the model's signed errors on them: each recorded episode is
replayed in the model from its real initial observation under the current policy, and
the model-predicted return and length are compared with the real ones. Pure functions
over one run's `EpisodeLog`; the caller `vmap`s over runs.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class EpisodeLog:
    """The current episode, and the episodes that ended in the current phase.

    The first ``max_episodes`` episodes of a phase are recorded (initial observation,
    return, length) for the model errors; later ones still count in the sums (J).
    """

    current_return: jax.Array  # []
    current_length: jax.Array  # [] int32
    current_initial_obs: jax.Array  # [obs_size]
    count: jax.Array  # [] int32 episodes ended this phase
    return_sum: jax.Array  # []
    length_sum: jax.Array  # []
    initial_obs: jax.Array  # [max_episodes, obs_size]
    returns: jax.Array  # [max_episodes]
    lengths: jax.Array  # [max_episodes]

    @property
    def max_episodes(self) -> int:
        """How many episodes of a phase are recorded (static)."""
        return self.returns.shape[-1]


def empty(max_episodes: int, initial_obs: jax.Array) -> EpisodeLog:
    """A log with no episode yet; the current episode starts at ``initial_obs``."""
    zero = jnp.zeros((), jnp.float32)
    obs_size = initial_obs.shape[-1]
    return EpisodeLog(
        current_return=zero,
        current_length=jnp.zeros((), jnp.int32),
        current_initial_obs=initial_obs.astype(jnp.float32),
        count=jnp.zeros((), jnp.int32),
        return_sum=zero,
        length_sum=zero,
        initial_obs=jnp.zeros((max_episodes, obs_size), jnp.float32),
        returns=jnp.zeros((max_episodes,), jnp.float32),
        lengths=jnp.zeros((max_episodes,), jnp.float32),
    )


def start_phase(log: EpisodeLog) -> EpisodeLog:
    """Forget the ended episodes (a new phase); the episode under way goes on."""
    return log.replace(count=jnp.zeros_like(log.count),
                       return_sum=jnp.zeros_like(log.return_sum),
                       length_sum=jnp.zeros_like(log.length_sum))


def record_step(log: EpisodeLog, reward, done, next_initial_obs) -> EpisodeLog:
    """Add one real step's ``reward``; if ``done``, the episode ends (and is recorded
    while the phase has a free slot) and the next one starts at ``next_initial_obs``."""
    ret = log.current_return + reward
    length = log.current_length + 1
    m = log.max_episodes
    slot = jnp.minimum(log.count, m - 1)
    record = jnp.logical_and(done, log.count < m)

    def write(table, value):
        return table.at[slot].set(jnp.where(record, value, table[slot]))

    return EpisodeLog(
        current_return=jnp.where(done, 0.0, ret),
        current_length=jnp.where(done, 0, length),
        current_initial_obs=jnp.where(done, jnp.asarray(next_initial_obs, jnp.float32),
                                      log.current_initial_obs),
        count=log.count + done,
        return_sum=log.return_sum + jnp.where(done, ret, 0.0),
        length_sum=log.length_sum + jnp.where(done, length, 0),
        initial_obs=write(log.initial_obs, log.current_initial_obs),
        returns=write(log.returns, ret),
        lengths=write(log.lengths, length.astype(jnp.float32)),
    )


def model_errors(log: EpisodeLog, rollout_step: Callable, key, episode_limit: int):
    """Signed mean (model - real) return and length over the recorded episodes.

    ``rollout_step(key, obs [m, obs_size]) -> (next_obs, reward [m], terminal [m] bool)``
    takes one step of every replayed episode in the model under the policy (``m`` =
    ``log.max_episodes``). Each episode runs from its real initial observation up to
    ``episode_limit`` steps or a predicted terminal, all in one batched rollout.
    Returns ``(0, 0)`` when no episode was recorded.
    """
    m = log.max_episodes
    valid = jnp.arange(m) < jnp.minimum(log.count, m)

    def body(carry, step_key):
        obs, alive, ret, length = carry
        next_obs, reward, terminal = rollout_step(step_key, obs)
        ret = ret + jnp.where(alive, reward, 0.0)
        length = length + alive
        alive = jnp.logical_and(alive, ~terminal)
        return (next_obs, alive, ret, length), None

    carry = (log.initial_obs, jnp.ones((m,), bool), jnp.zeros((m,)), jnp.zeros((m,)))
    (_, _, pred_return, pred_length), _ = jax.lax.scan(
        body, carry, jax.random.split(key, episode_limit))
    n = jnp.maximum(jnp.sum(valid), 1)
    return_error = jnp.sum(jnp.where(valid, pred_return - log.returns, 0.0)) / n
    length_error = jnp.sum(jnp.where(valid, pred_length - log.lengths, 0.0)) / n
    return return_error, length_error


def statistics(log: EpisodeLog, return_error, length_error, previous) -> jax.Array:
    """The phase's ``[4]`` (J, mean length, return error, length error).

    A phase in which no episode ended reuses ``previous`` (the last phase's values; SPEC 3).
    """
    count = jnp.maximum(log.count.astype(jnp.float32), 1.0)
    fresh = jnp.stack([log.return_sum / count, log.length_sum / count,
                       return_error, length_error])
    return jnp.where(log.count > 0, fresh, previous)

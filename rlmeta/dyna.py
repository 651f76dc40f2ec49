"""Dyna-DQN, the inner learner (paper Algorithm 1 and appendix 10.2; SPEC section 2).

`make_dyna(env, config)` closes over a static config and an env and returns pure
functions; the caller decides where `jit` and `vmap` go:

    dyna = make_dyna(env, DynaConfig.paper("mountaincar"))
    state = dyna.init(key, env_params)                     # one run
    state, stats = dyna.run_phase(state, rollout_length)   # plan with K, then a phase
    ...
    state, _ = dyna.plan(state, rollout_length)            # the last decision's rollouts
    score = dyna.evaluate(state, key, 100)

A run of N real steps has ``N / P`` phases and as many decisions. Decision i is taken
after phase i's real steps and the model training that ends it; its rollout length K
drives the P synthetic steps that come next. `run_phase(state, K)` therefore first plans
with K (nothing before the first phase: there is no model yet), then takes the next P
real steps, trains the model and returns that phase's statistics (the meta-state's
ingredients). The last decision's rollouts are `plan(state, K)`, followed by the final
evaluation. `run(key, env_params, rollout_lengths)` does a whole run for a K sequence.

K is a traced value: runs with different K (0 included) share one compiled function
under `vmap`. Pass K unbatched (``in_axes=None``) when every run uses the same K; then the
planning `lax.cond` stays a real branch and a K = 0 batch skips the synthetic work.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

from rlmeta import buffer as replay
from rlmeta import tree
from rlmeta.buffer import BufferState, Transition
from rlmeta.dqn import (
    DQNConfig,
    DQNState,
    epsilon_greedy_from_draws,
    exploration_draws,
    linear_schedule,
    make_dqn,
)
from rlmeta.envs.core import Environment, autoreset_draws, step_autoreset_presampled
from rlmeta.model import ModelConfig, ModelState, make_model

PAPER_TOTAL_STEPS = {"mountaincar": 150_000, "acrobot": 120_000}


@dataclasses.dataclass(frozen=True)
class DynaConfig:
    """Static configuration of one Dyna-DQN run (defaults: the paper's, MountainCar N).

    Attributes:
      total_steps: real env steps N.
      phase_steps: real steps per phase P (a decision and a model training after each).
      max_rollout_length: K is clipped to ``[0, max_rollout_length]``.
      dqn: Q-network and update hyperparameters.
      model: dynamics-model hyperparameters.
      epsilon_start, epsilon_end, epsilon_decay_begin, epsilon_decay_steps: acting
        epsilon, a function of the real step: 1 for 10k steps, then linear to 0.1 over
        the next 10k.
      rollout_epsilon: epsilon of the synthetic rollouts and of the model-error rollouts.
      max_episodes_per_phase: episodes of a phase whose start states are kept for the
        model-error statistics (later ones in the same phase still count in J).
      curve_eval_episodes: greedy episodes of the learning-curve evaluation at every
        phase end (0 disables it).
      final_eval_episodes: greedy episodes of the final evaluation (the run's score).
    """

    total_steps: int = 150_000
    phase_steps: int = 10_000
    max_rollout_length: int = 32
    dqn: DQNConfig = DQNConfig()
    model: ModelConfig = ModelConfig()
    epsilon_start: float = 1.0
    epsilon_end: float = 0.1
    epsilon_decay_begin: int = 10_000
    epsilon_decay_steps: int = 10_000
    rollout_epsilon: float = 0.1
    max_episodes_per_phase: int = 256
    curve_eval_episodes: int = 10
    final_eval_episodes: int = 100

    def __post_init__(self):
        from rlmeta import config_checks as cc

        cc.check_count("dyna.total_steps", self.total_steps)
        cc.check_count("dyna.phase_steps", self.phase_steps)
        if self.total_steps % self.phase_steps:
            raise ValueError(
                f"dyna.phase_steps ({self.phase_steps}) must divide dyna.total_steps "
                f"({self.total_steps})"
            )
        cc.check_count("dyna.max_rollout_length", self.max_rollout_length, 0, 64)
        for name in ("epsilon_start", "epsilon_end", "rollout_epsilon"):
            cc.check_probability(f"dyna.{name}", getattr(self, name))
        cc.check_count("dyna.epsilon_decay_begin", self.epsilon_decay_begin, 0)
        cc.check_count("dyna.epsilon_decay_steps", self.epsilon_decay_steps)
        cc.check_count("dyna.max_episodes_per_phase", self.max_episodes_per_phase)
        cc.check_count("dyna.curve_eval_episodes", self.curve_eval_episodes, 0)
        cc.check_count("dyna.final_eval_episodes", self.final_eval_episodes)

    @property
    def num_phases(self) -> int:
        """N / P: the number of phases and of decisions."""
        return self.total_steps // self.phase_steps

    @classmethod
    def paper(cls, env_name: str, **overrides) -> "DynaConfig":
        """The paper's configuration for ``env_name`` (N = 150k MountainCar, 120k Acrobot)."""
        if env_name not in PAPER_TOTAL_STEPS:
            raise ValueError(f"unknown env {env_name!r}; valid: {', '.join(PAPER_TOTAL_STEPS)}")
        return cls(total_steps=PAPER_TOTAL_STEPS[env_name], **overrides)


@struct.dataclass
class EpisodeLog:
    """The current episode, and the episodes that ended in the current phase."""

    current_return: jax.Array  # []
    current_length: jax.Array  # [] int32
    current_initial_obs: jax.Array  # [obs_size]
    count: jax.Array  # [] int32 episodes ended this phase
    return_sum: jax.Array  # []
    length_sum: jax.Array  # []
    initial_obs: jax.Array  # [max_episodes_per_phase, obs_size]
    returns: jax.Array  # [max_episodes_per_phase]
    lengths: jax.Array  # [max_episodes_per_phase]


@struct.dataclass
class DynaState:
    """Everything one run carries (a pytree; PRNG key inside)."""

    env_params: Any
    env_state: Any
    obs: jax.Array  # [obs_size] current real observation
    agent: DQNState
    model: ModelState
    real: BufferState  # D, capacity N
    synthetic: BufferState  # D', capacity P
    episodes: EpisodeLog
    key: jax.Array
    step: jax.Array  # int32 real steps taken
    phase: jax.Array  # int32 phases completed
    last: jax.Array  # [4] previous (J, length, return error, length error), reused
    # when a phase ends no episode


@struct.dataclass
class PhaseStats:
    """What one phase reports (the meta-state's ingredients and diagnostics).

    All scalars; under `vmap` each gets the batch axis. Errors are model minus real.
    """

    step: jax.Array  # real steps taken at the end of the phase
    rollout_length: jax.Array  # K of the planning that preceded this phase's real steps
    num_episodes: jax.Array  # episodes that ended in this phase
    mean_return: jax.Array  # J: mean return of those episodes
    mean_length: jax.Array
    return_error: jax.Array  # mean (model-predicted - real) return, signed
    length_error: jax.Array  # mean (model-predicted - real) length, signed
    eval_return: jax.Array  # greedy evaluation at the phase end (learning curve)
    model_epochs: jax.Array
    model_validation_loss: jax.Array
    real_updates: jax.Array  # gradient updates from D in this phase
    synthetic_updates: jax.Array  # gradient updates from D' in the preceding planning


class Dyna(NamedTuple):
    """The pure functions of a Dyna-DQN run (see `make_dyna`)."""

    init: Callable  # (key, env_params) -> DynaState
    run_phase: Callable  # (state, rollout_length) -> (state, PhaseStats)
    plan: Callable  # (state, rollout_length) -> (state, synthetic_updates)
    evaluate: Callable  # (state, key, num_episodes) -> mean greedy return
    run: Callable  # (key, env_params, rollout_lengths [N/P]) -> (state, PhaseStats [N/P], score)
    config: DynaConfig
    env: Environment


def _empty_log(config: DynaConfig, obs_size: int, initial_obs) -> EpisodeLog:
    m = config.max_episodes_per_phase
    zero = jnp.zeros((), jnp.float32)
    return EpisodeLog(
        current_return=zero,
        current_length=jnp.zeros((), jnp.int32),
        current_initial_obs=initial_obs,
        count=jnp.zeros((), jnp.int32),
        return_sum=zero,
        length_sum=zero,
        initial_obs=jnp.zeros((m, obs_size), jnp.float32),
        returns=jnp.zeros((m,), jnp.float32),
        lengths=jnp.zeros((m,), jnp.float32),
    )


def make_dyna(env: Environment, config: DynaConfig, *, compact_model_vmap: bool = True) -> Dyna:
    """Build the pure functions of a Dyna-DQN run of ``env`` under ``config``.

    ``compact_model_vmap``: under `jax.vmap`, train each phase's models with the batching
    rule that runs an epoch only on the runs still training (`rlmeta.model.make_model`);
    False steps every run until the batch's slowest stops (the plain vmap). A speed
    switch: per run the arithmetic is the same, though batched kernels may round
    differently (see `rlmeta.model.make_model`).
    """
    obs_size, num_actions = env.observation_size, env.num_actions
    dqn = make_dqn(config.dqn, obs_size, num_actions)
    model = make_model(config.model, obs_size, num_actions, compact_vmap=compact_model_vmap)
    P = config.phase_steps
    max_k = config.max_rollout_length

    def init(key, env_params) -> DynaState:
        k_env, k_agent, k_model, k_run = jax.random.split(key, 4)
        obs, env_state = env.reset(k_env, env_params)
        obs = obs.astype(jnp.float32)
        return DynaState(
            env_params=env_params,
            env_state=env_state,
            obs=obs,
            agent=dqn.init(k_agent),
            model=model.init(k_model),
            real=replay.init(config.total_steps, obs_size),
            synthetic=replay.init(P, obs_size),
            episodes=_empty_log(config, obs_size, obs),
            key=k_run,
            step=jnp.zeros((), jnp.int32),
            phase=jnp.zeros((), jnp.int32),
            last=jnp.zeros((4,), jnp.float32),
        )

    # ---- planning: P synthetic steps from the model -------------------------------

    def plan(state: DynaState, rollout_length):
        """Empty D', then P model steps of rollouts of length K, one update after each.

        Returns ``(state, synthetic_updates)``: P if planning ran, else 0 (K = 0, or no
        model yet because no phase has completed: then the agent is unchanged and D' is
        left empty).
        """
        k = jnp.clip(jnp.asarray(rollout_length, jnp.int32), 0, max_k)
        # Branch on K alone: when the caller passes K unbatched, the cond survives vmap and
        # a K = 0 batch skips all synthetic work. `phase` is per-run (batched), so "no
        # model yet" only masks the updates inside the branch.
        has_model = state.phase > 0
        key, plan_key = jax.random.split(state.key)
        real, model_state = state.real, state.model  # read-only here

        def step_draws(step_key, index):
            # Every random number of step `index`, from its key alone: drawn for all P
            # steps in one vmapped call before the scan (the same bits as drawing inside
            # it, far fewer PRNG kernels per step on CPU).
            k_start, k_act, k_sample = jax.random.split(step_key, 3)
            start_row = jax.random.randint(k_start, (), 0, jnp.maximum(real.size, 1))
            # D' is emptied first and gets one row per step: it holds index + 1 rows.
            batch_rows = replay.indices_for_size(k_sample, config.dqn.batch_size, index + 1)
            return start_row, exploration_draws(k_act, num_actions), batch_rows

        def rollouts(operand):
            agent, synthetic = operand

            def body(carry, draws):
                agent, synthetic, obs, steps_in_rollout = carry
                start_row, explore, batch_rows = draws
                start_obs = jax.lax.dynamic_slice_in_dim(real.data[start_row], 0, obs_size)
                obs = jnp.where(steps_in_rollout == 0, start_obs, obs)
                action = epsilon_greedy_from_draws(
                    explore, dqn.q_values(agent.params, obs), config.rollout_epsilon
                )
                next_obs, reward, logit = model.predict(model_state, obs, action)
                terminal = logit > 0.0
                synthetic = replay.add(
                    synthetic, Transition(obs, action, reward, next_obs, terminal)
                )
                batch = replay.unpack(jnp.take(synthetic.data, batch_rows, axis=0), obs_size)
                agent, _ = dqn.update(agent, batch)
                steps_in_rollout = steps_in_rollout + 1
                restart = jnp.logical_or(steps_in_rollout >= k, terminal)
                steps_in_rollout = jnp.where(restart, 0, steps_in_rollout)
                return (agent, synthetic, next_obs, steps_in_rollout), None

            empty = replay.clear(synthetic)
            carry = (agent, empty, jnp.zeros((obs_size,), jnp.float32), jnp.zeros((), jnp.int32))
            draws = jax.vmap(step_draws)(jax.random.split(plan_key, P), jnp.arange(P))
            (new_agent, synthetic, _, _), _ = jax.lax.scan(body, carry, draws)
            # No model yet (per run): discard what the untrained model's rollouts did.
            # Masking once here rather than in each of the P updates gives the same
            # result where there is a model (up to rounding) and saves ~30 selects per
            # step (planning 1.11x under vmap: benchmarks/README.md).
            return (tree.select(has_model, new_agent, agent),
                    tree.select(has_model, synthetic, empty))

        agent, synthetic = jax.lax.cond(
            k > 0, rollouts, lambda operand: operand, (state.agent, state.synthetic)
        )
        state = state.replace(agent=agent, synthetic=synthetic, key=key)
        active = jnp.logical_and(k > 0, has_model)
        return state, jnp.where(active, P, 0).astype(jnp.int32)

    # ---- acting: P real steps, one update from D after each ------------------------

    def real_phase(state: DynaState, phase_key) -> DynaState:
        params = state.env_params
        m = config.max_episodes_per_phase

        capacity = state.real.data.shape[0]

        def step_draws(step_key, index):
            # Every random number of step `index` (see `plan`): drawn for all P steps in
            # one vmapped call. D gets one row per step, so its size is known ahead.
            k_act, k_env, k_sample = jax.random.split(step_key, 3)
            size = jnp.minimum(state.real.size + index + 1, capacity)
            return (exploration_draws(k_act, num_actions), autoreset_draws(env, k_env, params),
                    replay.indices_for_size(k_sample, config.dqn.batch_size, size))

        def body(carry, draws):
            agent, real, env_state, obs, step, log = carry
            explore, (key_step, reset), batch_rows = draws
            epsilon = linear_schedule(
                step, config.epsilon_start, config.epsilon_end,
                config.epsilon_decay_begin, config.epsilon_decay_steps,
            )
            action = epsilon_greedy_from_draws(explore, dqn.q_values(agent.params, obs), epsilon)
            next_obs, env_state, reward, terminated, truncated, info = (
                step_autoreset_presampled(env, key_step, reset, env_state, action, params)
            )
            real = replay.add(
                real, Transition(obs, action, reward, info["final_observation"], terminated)
            )
            batch = replay.unpack(jnp.take(real.data, batch_rows, axis=0), obs_size)
            agent, _ = dqn.update(agent, batch)

            # Episode bookkeeping for the phase statistics.
            done = jnp.logical_or(terminated, truncated)
            ret = log.current_return + reward
            length = log.current_length + 1
            slot = jnp.minimum(log.count, m - 1)
            record = jnp.logical_and(done, log.count < m)

            def write(table, value):
                return table.at[slot].set(jnp.where(record, value, table[slot]))

            log = EpisodeLog(
                current_return=jnp.where(done, 0.0, ret),
                current_length=jnp.where(done, 0, length),
                current_initial_obs=jnp.where(
                    done, info["initial_observation"].astype(jnp.float32),
                    log.current_initial_obs,
                ),
                count=log.count + done,
                return_sum=log.return_sum + jnp.where(done, ret, 0.0),
                length_sum=log.length_sum + jnp.where(done, length, 0),
                initial_obs=write(log.initial_obs, log.current_initial_obs),
                returns=write(log.returns, ret),
                lengths=write(log.lengths, length.astype(jnp.float32)),
            )
            next_obs = next_obs.astype(jnp.float32)
            return (agent, real, env_state, next_obs, step + 1, log), None

        log = state.episodes
        log = log.replace(count=jnp.zeros_like(log.count), return_sum=jnp.zeros_like(log.return_sum),
                          length_sum=jnp.zeros_like(log.length_sum))
        carry = (state.agent, state.real, state.env_state, state.obs, state.step, log)
        draws = jax.vmap(step_draws)(jax.random.split(phase_key, P), jnp.arange(P))
        (agent, real, env_state, obs, step, log), _ = jax.lax.scan(body, carry, draws)
        return state.replace(agent=agent, real=real, env_state=env_state, obs=obs,
                             step=step, episodes=log)

    # ---- statistics -----------------------------------------------------------------

    def model_errors(state: DynaState, key):
        """Signed mean (model - real) return and length over the phase's recorded episodes.

        Each recorded episode is replayed in the model from its real initial observation
        under the current policy (epsilon = rollout_epsilon), up to the episode step limit
        or a predicted terminal, all episodes in one batched rollout.
        """
        log = state.episodes
        limit = state.env_params.max_steps_in_episode
        m = config.max_episodes_per_phase
        valid = jnp.arange(m) < jnp.minimum(log.count, m)

        def body(carry, step_key):
            obs, alive, ret, length = carry
            keys = jax.random.split(step_key, m)
            action = jax.vmap(dqn.act, in_axes=(None, 0, 0, None))(
                state.agent.params, keys, obs, config.rollout_epsilon
            )
            next_obs, reward, logit = model.predict(state.model, obs, action)
            ret = ret + jnp.where(alive, reward, 0.0)
            length = length + alive
            alive = jnp.logical_and(alive, logit <= 0.0)
            return (next_obs, alive, ret, length), None

        carry = (log.initial_obs, jnp.ones((m,), bool), jnp.zeros((m,)), jnp.zeros((m,)))
        (_, _, pred_return, pred_length), _ = jax.lax.scan(
            body, carry, jax.random.split(key, limit)
        )
        n = jnp.maximum(jnp.sum(valid), 1)
        return_error = jnp.sum(jnp.where(valid, pred_return - log.returns, 0.0)) / n
        length_error = jnp.sum(jnp.where(valid, pred_length - log.lengths, 0.0)) / n
        return return_error, length_error

    def evaluate(state: DynaState, key, num_episodes: int):
        """Mean return of ``num_episodes`` greedy (epsilon = 0) episodes in the run's env.

        Uses no interaction budget and leaves the run untouched.
        """
        params = state.env_params
        limit = params.max_steps_in_episode

        def episode(k):
            obs, env_state = env.reset(k, params)

            def body(carry, _):
                obs, env_state, done, ret = carry
                action = jnp.argmax(dqn.q_values(state.agent.params, obs.astype(jnp.float32)))
                obs, env_state, reward, terminated, truncated, _ = env.step(
                    k, env_state, action, params
                )
                ret = ret + jnp.where(done, 0.0, reward)
                done = jnp.logical_or(done, jnp.logical_or(terminated, truncated))
                return (obs, env_state, done, ret), None

            carry = (obs, env_state, jnp.zeros((), bool), jnp.zeros((), jnp.float32))
            (_, _, _, ret), _ = jax.lax.scan(body, carry, None, length=limit)
            return ret

        return jnp.mean(jax.vmap(episode)(jax.random.split(key, num_episodes)))

    def run_phase(state: DynaState, rollout_length):
        """Plan with K (skipped before the first phase), then P real steps, train the
        model, and return ``(state, PhaseStats)`` of this phase."""
        k_used = jnp.where(state.phase > 0, jnp.clip(rollout_length, 0, max_k), 0)
        state, synthetic_updates = plan(state, rollout_length)
        key, phase_key, train_key, stats_key, eval_key = jax.random.split(state.key, 5)
        updates_before = state.agent.num_updates
        state = real_phase(state, phase_key)
        model_state, info = model.train(state.model, state.real, train_key)
        state = state.replace(model=model_state, key=key, phase=state.phase + 1)
        log = state.episodes
        count = log.count.astype(jnp.float32)
        return_error, length_error = model_errors(state, stats_key)
        fresh = jnp.stack([
            log.return_sum / jnp.maximum(count, 1.0),
            log.length_sum / jnp.maximum(count, 1.0),
            return_error,
            length_error,
        ])
        # A phase in which no episode ended reuses the previous values (SPEC 3).
        current = jnp.where(log.count > 0, fresh, state.last)
        state = state.replace(last=current)
        eval_return = (
            evaluate(state, eval_key, config.curve_eval_episodes)
            if config.curve_eval_episodes > 0
            else jnp.float32(jnp.nan)
        )
        stats = PhaseStats(
            step=state.step,
            rollout_length=k_used.astype(jnp.int32),
            num_episodes=log.count,
            mean_return=current[0],
            mean_length=current[1],
            return_error=current[2],
            length_error=current[3],
            eval_return=eval_return,
            model_epochs=info.epochs,
            model_validation_loss=info.validation_loss,
            real_updates=state.agent.num_updates - updates_before,
            synthetic_updates=synthetic_updates,
        )
        return state, stats

    def run(key, env_params, rollout_lengths):
        """A whole run: decisions follow ``rollout_lengths`` ``[N/P]`` int.

        Returns ``(final_state, PhaseStats with a leading [N/P] axis, score)`` where the
        score is the mean greedy return over ``final_eval_episodes`` episodes.
        """
        rollout_lengths = jnp.asarray(rollout_lengths, jnp.int32)
        chex.assert_shape(rollout_lengths, (config.num_phases,))
        init_key, eval_key = jax.random.split(key)
        state = init(init_key, env_params)
        # run_phase i plans with decision i-1's K (nothing before the first phase).
        previous = jnp.concatenate([jnp.zeros((1,), jnp.int32), rollout_lengths[:-1]])
        state, stats = jax.lax.scan(run_phase, state, previous)
        state, _ = plan(state, rollout_lengths[-1])
        score = evaluate(state, eval_key, config.final_eval_episodes)
        return state, stats, score

    return Dyna(init=init, run_phase=run_phase, plan=plan, evaluate=evaluate, run=run,
                config=config, env=env)

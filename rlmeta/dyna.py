"""Dyna-DQN, the inner learner (paper Algorithm 1 and appendix 10.2; SPEC section 2).

`make_dyna(env, config)` closes over a static config and an env and returns pure
functions; the caller decides where `jit` and `vmap` go. A run reads like Algorithm 1:

    dyna = make_dyna(env, DynaConfig.paper("mountaincar"))
    state = dyna.init(key, env_params)                  # one run
    for k in rollout_lengths:                           # one decision per phase
        state, stats = dyna.phase(state)                # P real steps, model, statistics
        state, planned = dyna.plan(state, k)            # empty D', P synthetic steps
    score = dyna.evaluate(state, key, 100)

`phase` takes P real steps with one DQN update from D after each, trains the model on D
and returns the phase's statistics (the meta-state's ingredients). The decision taken
after it sets K, and `plan(state, K)` runs the P synthetic steps of rollouts of length K
from the model. `run(key, env_params, rollout_lengths)` is a scan over the decisions.

K is a traced value: runs with different K (0 included) share one compiled function
under `vmap`. A batch whose K are all 0 skips the synthetic work, whether K is passed
unbatched (``in_axes=None``: the planning `lax.cond` stays a real branch) or per run
(`rlmeta.compaction.cond`).
K is clipped to ``[0, config.max_rollout_length]``, the one cap on K (schedules, the
meta-MDP and the report take it from the config); `PlanStats` records the K used.

Model fidelity (docs/protocol.md): every model step of a rollout, in planning,
in the model-error statistics and in the k-step diagnostics alike, goes through
``model_step``: the model's prediction, projected onto the env's declared observation
structure if ``project_observations`` (`rlmeta.envs.structure`), and ended by the env's
own goal test on the predicted observation if ``known_termination`` (a deviation from the
paper: an upper bound, as MBPO's and MOPO's known termination functions), else by the
terminal head (`rlmeta.model`). At every phase end `PhaseStats` carries the model's
diagnostics (`rlmeta.diagnostics`), and `PlanStats` how the synthetic rollouts ended
and how far the raw predictions left the observation space.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
from flax import struct

from rlmeta import buffer as replay
from rlmeta import compaction
from rlmeta import config_checks as cc
from rlmeta import diagnostics as diag
from rlmeta import episodes
from rlmeta import tree
from rlmeta.buffer import BufferState, Transition
from rlmeta.dqn import (
    DQN,
    DQNConfig,
    DQNState,
    epsilon_greedy_from_draws,
    exploration_draws,
    linear_schedule,
    make_dqn,
)
from rlmeta.envs.core import Environment, autoreset_draws, step_autoreset_presampled
from rlmeta.envs.structure import off_space, project
from rlmeta.episodes import EpisodeLog
from rlmeta.model import (VALIDATION_EVERY, Model, ModelConfig, ModelState,
                          fold_validation_rows, make_model)

PAPER_TOTAL_STEPS = {"mountaincar": 150_000, "acrobot": 120_000}

# Named sets of the model-fidelity options (the rows of the model-fidelity ablation): the
# DynaConfig fields each sets, dotted for the model's (`DynaConfig.with_model_variant`).
# "as-is" is the paper's literal model; known termination is an upper bound, a deviation
# from the paper, never a default.
MODEL_VARIANTS = {
    "as-is": {},
    "projection": {"project_observations": True},
    "balanced+threshold": {"model.terminal_loss": "balanced",
                           "model.terminal_threshold": "f1"},
    "projection+balanced+threshold": {"project_observations": True,
                                      "model.terminal_loss": "balanced",
                                      "model.terminal_threshold": "f1"},
    "known-termination": {"known_termination": True},
}
# The variant of `DynaConfig.paper` (unless literal): the one the ablation's selection rule
# picked on paper-train (experiments/ablation/; runs/ablation-<env>/ablation.md): its
# criterion beats as-is's by more than 2 SE on Acrobot, and no other candidate's mean over
# both envs is larger.
PAPER_MODEL_VARIANT = "projection"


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
      project_observations: project every predicted observation that feeds a rollout onto
        the env's declared observation structure (unit-circle pairs, bounds, walls).
      known_termination: end rollouts by the env's own goal test on the predicted
        observation instead of the terminal head (a deviation from the paper: an upper
        bound, not a candidate default).
      diagnostics: compute the model diagnostics at every phase end (`PhaseStats`; NaN
        when off). They change no result: they only read the run.
      diagnostic_sequences: real sequences of D the k-step errors average over.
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
    project_observations: bool = False
    known_termination: bool = False
    diagnostics: bool = True
    diagnostic_sequences: int = 256

    def __post_init__(self):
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
        cc.check_count("dyna.diagnostic_sequences", self.diagnostic_sequences)
        for name in ("project_observations", "known_termination", "diagnostics"):
            cc.check_choice(f"dyna.{name}", getattr(self, name), (False, True))

    @property
    def num_phases(self) -> int:
        """N / P: the number of phases and of decisions."""
        return self.total_steps // self.phase_steps

    def with_model_variant(self, variant: str) -> "DynaConfig":
        """This config with the fields of ``variant`` (a `MODEL_VARIANTS` name) set."""
        if variant not in MODEL_VARIANTS:
            raise ValueError(f"unknown model variant {variant!r}; valid: "
                             f"{', '.join(MODEL_VARIANTS)}")
        model, top = self.model, {}
        for name, value in MODEL_VARIANTS[variant].items():
            if name.startswith("model."):
                model = dataclasses.replace(model, **{name[len("model."):]: value})
            else:
                top[name] = value
        return dataclasses.replace(self, model=model, **top)

    @classmethod
    def paper(cls, env_name: str, literal: bool = False, **overrides) -> "DynaConfig":
        """The paper's configuration for ``env_name`` (N = 150k MountainCar, 120k Acrobot),
        with the model of `PAPER_MODEL_VARIANT`, or the paper's literal model if
        ``literal``; then ``overrides``."""
        if env_name not in PAPER_TOTAL_STEPS:
            raise ValueError(f"unknown env {env_name!r}; valid: {', '.join(PAPER_TOTAL_STEPS)}")
        config = cls(total_steps=PAPER_TOTAL_STEPS[env_name])
        if not literal:
            config = config.with_model_variant(PAPER_MODEL_VARIANT)
        return dataclasses.replace(config, **overrides)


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
    num_episodes: jax.Array  # episodes that ended in this phase
    mean_return: jax.Array  # J: mean return of those episodes
    mean_length: jax.Array
    return_error: jax.Array  # mean (model-predicted - real) return, signed
    length_error: jax.Array  # mean (model-predicted - real) length, signed
    eval_return: jax.Array  # greedy evaluation at the phase end (learning curve)
    model_epochs: jax.Array
    model_validation_loss: jax.Array
    real_updates: jax.Array  # gradient updates from D in this phase
    # bool: every loss of the phase's updates, the agent's and the model's parameters and
    # the model's validation loss are finite (False: the run diverged)
    finite: jax.Array
    # ---- model diagnostics (`rlmeta.diagnostics`; NaN with ``diagnostics`` off) ----
    # The rollouts' terminal rule (terminal head, or known termination) on D's
    # validation rows, beside the rows' true terminal rate.
    terminal_precision: jax.Array
    terminal_recall: jax.Array
    terminal_predicted_rate: jax.Array
    terminal_true_rate: jax.Array
    terminal_threshold: jax.Array  # the terminal head's threshold (a logit; 0: p = 0.5)
    # One-step errors on D's validation rows: standardised state RMS, |reward error|,
    # and how far the raw predictions leave the observation space.
    one_step_state_error: jax.Array
    one_step_reward_error: jax.Array
    one_step_unit_circle_error: jax.Array
    one_step_out_of_bounds: jax.Array  # fraction of predictions outside bounds or walls
    # Open-loop k-step standardised state error along real sequences of D.
    kstep_state_error_1: jax.Array
    kstep_state_error_2: jax.Array
    kstep_state_error_4: jax.Array
    kstep_state_error_8: jax.Array
    kstep_state_error_16: jax.Array
    kstep_state_error_32: jax.Array
    # Unit-circle error of the raw k-step predictions (0 for envs without angle pairs).
    kstep_unit_circle_error_1: jax.Array
    kstep_unit_circle_error_2: jax.Array
    kstep_unit_circle_error_4: jax.Array
    kstep_unit_circle_error_8: jax.Array
    kstep_unit_circle_error_16: jax.Array
    kstep_unit_circle_error_32: jax.Array


@struct.dataclass
class PlanStats:
    """What one planning reports (scalars; the batch axis under `vmap`)."""

    rollout_length: jax.Array  # int32 K used: clipped to the cap, 0 before any phase
    synthetic_updates: jax.Array  # int32 gradient updates from D' (P, or 0 if no planning)
    # How the rollouts ended: a predicted terminal, or K steps (the one cut off by the
    # end of the P steps counts in neither); 0 without planning.
    ended_terminal: jax.Array  # int32
    ended_length: jax.Array  # int32
    # Raw (unprojected) predictions of the P steps: mean unit-circle error and fraction
    # outside the observation space's bounds or walls (NaN without planning).
    unit_circle_error: jax.Array
    out_of_bounds: jax.Array


class PhaseKeys(NamedTuple):
    """The keys one phase draws from the run's key (`phase_keys`)."""

    next: jax.Array  # the run's key after the phase
    real: jax.Array  # the P real steps (exploration, autoreset, minibatches)
    train: jax.Array  # model training
    statistics: jax.Array  # the model-error rollouts
    evaluation: jax.Array  # the learning-curve evaluation


def phase_keys(key: jax.Array) -> PhaseKeys:
    """How `Dyna.phase` splits the run's key (public, so benchmarks can reuse it)."""
    return PhaseKeys(*jax.random.split(key, 5))


class Dyna(NamedTuple):
    """The pure functions of a Dyna-DQN run (see `make_dyna`), and its parts."""

    init: Callable  # (key, env_params) -> DynaState
    phase: Callable  # (state) -> (state, PhaseStats)
    plan: Callable  # (state, rollout_length) -> (state, PlanStats)
    evaluate: Callable  # (state, key, num_episodes) -> mean greedy return
    # (key, env_params, rollout_lengths [N/P]) -> (state, PhaseStats [N/P], PlanStats [N/P], score)
    run: Callable
    dqn: DQN  # the agent's functions
    model: Model  # the dynamics model's functions
    config: DynaConfig
    env: Environment


# The `PhaseStats` fields that `make_dyna`'s model diagnostics fill.
DIAGNOSTIC_FIELDS = frozenset(
    ["terminal_precision", "terminal_recall", "terminal_predicted_rate", "terminal_true_rate",
     "terminal_threshold", "one_step_state_error", "one_step_reward_error",
     "one_step_unit_circle_error", "one_step_out_of_bounds"]
    + [f"kstep_state_error_{k}" for k in diag.HORIZONS]
    + [f"kstep_unit_circle_error_{k}" for k in diag.HORIZONS])


def _all_finite(tree_) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree_)]))


def make_dyna(env: Environment, config: DynaConfig) -> Dyna:
    """Build the pure functions of a Dyna-DQN run of ``env`` under ``config``."""
    obs_size, num_actions = env.observation_size, env.num_actions
    dqn = make_dqn(config.dqn, obs_size, num_actions)
    model = make_model(config.model, obs_size, num_actions)
    P = config.phase_steps
    max_k = config.max_rollout_length
    structure = env.observation_structure
    if config.project_observations and structure is None:
        raise ValueError(f"dyna.project_observations: env {env.name!r} declares no "
                         "observation structure to project onto")
    if config.known_termination and env.is_terminal_observation is None:
        raise ValueError(f"dyna.known_termination: env {env.name!r} declares no goal test "
                         "on observations")

    def model_step(model_state: ModelState, env_params, obs, action):
        """One model step of a rollout: ``(next_obs, reward, terminal, raw_next_obs)``.

        ``next_obs`` is the prediction, projected onto the observation structure if
        ``config.project_observations``; ``terminal`` is the env's goal test on it if
        ``config.known_termination``, else the terminal head's decision. Works on one
        observation ``[n]`` or a batch ``[m, n]``.
        """
        raw, reward, logit = model.predict(model_state, obs, action)
        next_obs = project(structure, raw, env_params) if config.project_observations else raw
        if config.known_termination:
            terminal = env.is_terminal_observation(next_obs, env_params)
        else:
            terminal = model.terminal(model_state, logit)
        return next_obs, reward, terminal, raw

    def raw_off_space(raw, env_params):
        """(unit-circle error, out of bounds as float) of raw predictions; zeros where the
        env declares no structure."""
        if structure is None:
            zero = jnp.zeros(raw.shape[:-1], jnp.float32)
            return zero, zero
        off = off_space(structure, raw, env_params)
        return off.unit_circle_error, off.out_of_bounds.astype(jnp.float32)

    def init(key, env_params) -> DynaState:
        """A fresh run in the env of ``env_params``: reset env, new agent and model,
        empty buffers, phase 0."""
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
            episodes=episodes.empty(config.max_episodes_per_phase, obs),
            key=k_run,
            step=jnp.zeros((), jnp.int32),
            phase=jnp.zeros((), jnp.int32),
            last=jnp.zeros((4,), jnp.float32),
        )

    # ---- planning: P synthetic steps from the model -------------------------------

    def plan(state: DynaState, rollout_length):
        """Empty D', then P model steps of rollouts of length K, one update after each.

        Rollouts start at states drawn uniformly from D and restart after K steps or a
        predicted terminal. Returns ``(state, PlanStats)``. Without a model yet (no phase
        completed) the agent is unchanged and D' is left empty.
        """
        k = jnp.clip(jnp.asarray(rollout_length, jnp.int32), 0, max_k)
        # Branch on K alone: a batch whose K are all 0 skips all synthetic work, whether
        # the caller passes K unbatched (the cond survives vmap) or per run (the
        # metareasoner's K: `compaction.cond`). `phase` is per-run (batched), so "no
        # model yet" only masks the result inside the branch.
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

        # [4] float32 rollouts ended by a terminal / by K, sums of the raw predictions'
        # unit-circle error and out-of-bounds flags over the P steps
        no_ends = jnp.zeros((4,), jnp.float32)

        def rollouts(operand):
            agent, synthetic, _ = operand

            def body(carry, draws):
                agent, synthetic, obs, steps_in_rollout, ends = carry
                start_row, explore, batch_rows = draws
                start_obs = jax.lax.dynamic_slice_in_dim(real.data[start_row], 0, obs_size)
                obs = jnp.where(steps_in_rollout == 0, start_obs, obs)
                action = epsilon_greedy_from_draws(
                    explore, dqn.q_values(agent.params, obs), config.rollout_epsilon
                )
                next_obs, reward, terminal, raw = model_step(
                    model_state, state.env_params, obs, action)
                synthetic = replay.add(
                    synthetic, Transition(obs, action, reward, next_obs, terminal)
                )
                batch = replay.unpack(jnp.take(synthetic.data, batch_rows, axis=0), obs_size)
                agent, _ = dqn.update(agent, batch)
                steps_in_rollout = steps_in_rollout + 1
                full = steps_in_rollout >= k
                restart = jnp.logical_or(full, terminal)
                steps_in_rollout = jnp.where(restart, 0, steps_in_rollout)
                circle, outside = raw_off_space(raw, state.env_params)
                ends = ends + jnp.stack([terminal.astype(jnp.float32),
                                         jnp.logical_and(full, ~terminal).astype(jnp.float32),
                                         circle, outside])
                return (agent, synthetic, next_obs, steps_in_rollout, ends), None

            empty = replay.clear(synthetic)
            carry = (agent, empty, jnp.zeros((obs_size,), jnp.float32),
                     jnp.zeros((), jnp.int32), no_ends)
            draws = jax.vmap(step_draws)(jax.random.split(plan_key, P), jnp.arange(P))
            (new_agent, synthetic, _, _, ends), _ = jax.lax.scan(body, carry, draws)
            # No model yet (per run): discard what the untrained model's rollouts did.
            # Masking once here rather than in each of the P updates gives the same
            # result where there is a model (up to rounding) and saves ~30 selects per
            # step (planning 1.11x under vmap: benchmarks/README.md at commit 9f45cf6).
            return (tree.select(has_model, new_agent, agent),
                    tree.select(has_model, synthetic, empty),
                    jnp.where(has_model, ends, no_ends))

        agent, synthetic, ends = compaction.cond(
            k > 0, rollouts, lambda operand: operand, (state.agent, state.synthetic, no_ends)
        )
        state = state.replace(agent=agent, synthetic=synthetic, key=key)
        active = jnp.logical_and(k > 0, has_model)
        stats = PlanStats(rollout_length=jnp.where(has_model, k, 0).astype(jnp.int32),
                          synthetic_updates=jnp.where(active, P, 0).astype(jnp.int32),
                          ended_terminal=ends[0].astype(jnp.int32),
                          ended_length=ends[1].astype(jnp.int32),
                          unit_circle_error=jnp.where(active, ends[2] / P, jnp.nan),
                          out_of_bounds=jnp.where(active, ends[3] / P, jnp.nan))
        return state, stats

    # ---- acting: P real steps, one update from D after each ------------------------

    def real_steps(state: DynaState, key):
        """P real steps, one update from D after each: ``(state, all losses finite)``."""
        params = state.env_params
        capacity = state.real.data.shape[0]

        def step_draws(step_key, index):
            # Every random number of step `index` (see `plan`): drawn for all P steps in
            # one vmapped call. D gets one row per step, so its size is known ahead.
            k_act, k_env, k_sample = jax.random.split(step_key, 3)
            size = jnp.minimum(state.real.size + index + 1, capacity)
            return (exploration_draws(k_act, num_actions), autoreset_draws(env, k_env, params),
                    replay.indices_for_size(k_sample, config.dqn.batch_size, size))

        def body(carry, draws):
            agent, real, env_state, obs, step, log, finite = carry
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
            agent, loss = dqn.update(agent, batch)
            done = jnp.logical_or(terminated, truncated)
            log = episodes.record_step(log, reward, done, info["initial_observation"])
            finite = jnp.logical_and(finite, jnp.isfinite(loss))
            next_obs = next_obs.astype(jnp.float32)
            return (agent, real, env_state, next_obs, step + 1, log, finite), None

        carry = (state.agent, state.real, state.env_state, state.obs, state.step,
                 episodes.start_phase(state.episodes), jnp.ones((), bool))
        draws = jax.vmap(step_draws)(jax.random.split(key, P), jnp.arange(P))
        (agent, real, env_state, obs, step, log, finite), _ = jax.lax.scan(body, carry, draws)
        state = state.replace(agent=agent, real=real, env_state=env_state, obs=obs,
                              step=step, episodes=log)
        return state, finite

    # ---- statistics -----------------------------------------------------------------

    def model_errors(state: DynaState, key):
        """Signed mean (model - real) return and length of the phase's recorded episodes,
        replayed in the model under the current policy (epsilon = rollout_epsilon)."""
        m = config.max_episodes_per_phase

        def rollout_step(step_key, obs):
            action = jax.vmap(dqn.act, in_axes=(None, 0, 0, None))(
                state.agent.params, jax.random.split(step_key, m), obs, config.rollout_epsilon
            )
            next_obs, reward, terminal, _ = model_step(state.model, state.env_params, obs, action)
            return next_obs, reward, terminal

        return episodes.model_errors(state.episodes, rollout_step, key,
                                     state.env_params.max_steps_in_episode)

    def model_diagnostics(state: DynaState) -> dict:
        """The `PhaseStats` diagnostics fields of the run's current model on its D."""
        names = [f for f in PhaseStats.__dataclass_fields__ if f in DIAGNOSTIC_FIELDS]
        if not config.diagnostics:
            return {name: jnp.float32(jnp.nan) for name in names}
        model_state, real, params = state.model, state.real, state.env_params
        scale = model_state.normalizer.obs_std
        num_val = real.size // VALIDATION_EVERY

        def chunk_sums(sums, rows, valid):
            next_obs, reward, terminal, raw = model_step(model_state, params, rows.obs,
                                                         rows.action)
            counts = diag.confusion_counts(terminal, rows.terminated > 0, valid)
            circle, outside = raw_off_space(raw, params)

            def total(x):
                return jnp.sum(jnp.where(valid, x, 0.0))

            return sums + jnp.concatenate([counts.astype(jnp.float32), jnp.stack([
                total(diag.state_error(next_obs, rows.next_obs, scale)),
                total(jnp.abs(reward - rows.reward)), total(circle), total(outside)])])

        sums = fold_validation_rows(real.data, num_val, obs_size, config.model.validation_chunk,
                                    chunk_sums, jnp.zeros((8,), jnp.float32))
        terminal = diag.terminal_metrics(sums[:4])
        rows_seen = jnp.where(num_val > 0, num_val.astype(jnp.float32), jnp.nan)
        one_step = sums[4:] / rows_seen

        # k-step: sequences from validation rows spread over D, fed the real actions.
        horizon = max(diag.HORIZONS)
        starts = (diag.spread_indices(num_val, config.diagnostic_sequences) * VALIDATION_EVERY
                  + VALIDATION_EVERY - 1)
        index = starts[:, None] + jnp.arange(horizon)[None, :]  # [M, H]
        seq = replay.unpack(jnp.take(real.data, index, axis=0, mode="clip"), obs_size)
        lengths = diag.sequence_lengths(seq, jnp.logical_and(index < real.size, num_val > 0))
        predicted, raw = diag.open_loop(
            lambda obs, action: model_step(model_state, params, obs, action)[::3],
            seq.obs[:, 0], seq.action)
        kstep = diag.at_horizons(diag.state_error(predicted, seq.next_obs, scale), lengths)
        kstep_circle = diag.at_horizons(raw_off_space(raw, params)[0], lengths)
        out = {"terminal_precision": terminal.precision, "terminal_recall": terminal.recall,
               "terminal_predicted_rate": terminal.predicted_rate,
               "terminal_true_rate": terminal.true_rate,
               "terminal_threshold": model_state.terminal_threshold,
               "one_step_state_error": one_step[0], "one_step_reward_error": one_step[1],
               "one_step_unit_circle_error": one_step[2], "one_step_out_of_bounds": one_step[3]}
        for i, k in enumerate(diag.HORIZONS):
            out[f"kstep_state_error_{k}"] = kstep[i]
            out[f"kstep_unit_circle_error_{k}"] = kstep_circle[i]
        return {name: jnp.asarray(out[name], jnp.float32) for name in names}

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

    def phase(state: DynaState):
        """P real steps with their updates, then train the model on D: ``(state,
        PhaseStats)`` of this phase (its statistics, model errors, learning-curve point)."""
        keys = phase_keys(state.key)
        updates_before = state.agent.num_updates
        state, losses_finite = real_steps(state, keys.real)
        model_state, info = model.train(state.model, state.real, keys.train)
        state = state.replace(model=model_state, key=keys.next, phase=state.phase + 1)
        return_error, length_error = model_errors(state, keys.statistics)
        current = episodes.statistics(state.episodes, return_error, length_error, state.last)
        state = state.replace(last=current)
        eval_return = (
            evaluate(state, keys.evaluation, config.curve_eval_episodes)
            if config.curve_eval_episodes > 0
            else jnp.float32(jnp.nan)
        )
        finite = jnp.logical_and(losses_finite, _all_finite(
            (state.agent.params, state.model.params, info.validation_loss, current)))
        stats = PhaseStats(
            step=state.step,
            num_episodes=state.episodes.count,
            mean_return=current[0],
            mean_length=current[1],
            return_error=current[2],
            length_error=current[3],
            eval_return=eval_return,
            model_epochs=info.epochs,
            model_validation_loss=info.validation_loss,
            real_updates=state.agent.num_updates - updates_before,
            finite=finite,
            **model_diagnostics(state),
        )
        return state, stats

    def run(key, env_params, rollout_lengths):
        """A whole run: after phase i, decision i sets K = ``rollout_lengths[i]``.

        Returns ``(final_state, PhaseStats [N/P], PlanStats [N/P], score)`` where the
        score is the mean greedy return over ``final_eval_episodes`` episodes.
        """
        rollout_lengths = jnp.asarray(rollout_lengths, jnp.int32)
        chex.assert_shape(rollout_lengths, (config.num_phases,))
        init_key, eval_key = jax.random.split(key)

        def decision(state, k):
            state, phase_stats = phase(state)
            state, plan_stats = plan(state, k)
            return state, (phase_stats, plan_stats)

        state, (phase_stats, plan_stats) = jax.lax.scan(
            decision, init(init_key, env_params), rollout_lengths)
        score = evaluate(state, eval_key, config.final_eval_episodes)
        return state, phase_stats, plan_stats, score

    return Dyna(init=init, phase=phase, plan=plan, evaluate=evaluate, run=run, dqn=dqn,
                model=model, config=config, env=env)

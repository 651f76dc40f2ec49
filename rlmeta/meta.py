"""The meta-level MDP and the DQN metareasoner (paper section 4, appendix 10.3; SPEC 3-4).

Meta-MDP: one meta-episode is one Dyna-DQN run. Decision i (after phase i) sees
``features(stats_i, K, ...)``, picks UP / DOWN / NOOP on the rollout length K (K starts at
0; capped at the inner config's ``max_rollout_length``), then the run plans with the new
K, and the decision receives ``J_{i+1} - J_i``; the last decision receives
``score - J_{N/P}``, so the undiscounted meta-return telescopes to ``score - J_1``.

The metareasoner is a double DQN (the same kernel as the inner agent) acting on a batch
of B meta-states at once. `make_meta_trainer` returns a pure function that plays one
batch of B meta-episodes (B `vmap`ped inner runs with their own seeds) and learns from
every decision's B transitions; the caller loops over batches and checkpoints between.

Three options beyond the paper (`MetaConfig`, all off by default, so the
default trainer is the paper's): exploring starts (each training meta-episode begins at
a random K on the UP ladder), per-run env params (`MetaTrainer.play_per_run_params`, for
domain-randomised meta-training: `rlmeta.envs.randomise`), and a meta-state that also
sees the model's error (`error_features`: the open-loop state error at the current K and
at fixed horizons, and the terminal rule's recall, from the phase's diagnostics). One
more for the testbed's design screen: ``rollout_length_actions="direct"``,
one meta-action per K instead of UP / DOWN / NOOP.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Protocol

import chex
import jax
import jax.numpy as jnp
from flax import struct

from rlmeta import buffer as replay
from rlmeta import config_checks as cc
from rlmeta import tree
from rlmeta.buffer import BufferState, Transition
from rlmeta.dqn import DQNConfig, DQNState, epsilon_greedy, linear_schedule, make_dqn
from rlmeta.dyna import PhaseStats, PlanStats
from rlmeta.parallel import shard_runs

UP, DOWN, NOOP = 0, 1, 2
NUM_META_ACTIONS = 3
NUM_FEATURES = 5  # the paper's meta-state
# The fixed horizons of the model-error features (a subset of rlmeta.diagnostics.HORIZONS).
ERROR_FEATURE_HORIZONS = (1, 8, 32)
NUM_ERROR_FEATURES = 2 + len(ERROR_FEATURE_HORIZONS)  # error at K, at each horizon, recall
# Folded into a run's key to draw its exploring start (a stream no other draw uses).
_EXPLORING_START_SALT = 0x5EED


def apply_action(rollout_length, action, max_rollout_length: int):
    """UP: K <- min(cap, ceil(1.5 K)) if K > 0 else 1; DOWN: floor(K / 2) if K > 1 else 0."""
    k = jnp.asarray(rollout_length, jnp.int32)
    up = jnp.where(k > 0, jnp.minimum(max_rollout_length, (3 * k + 1) // 2), 1)
    down = jnp.where(k > 1, k // 2, 0)
    return jnp.select([action == UP, action == DOWN], [up, down], k).astype(jnp.int32)


def features(stats: PhaseStats, rollout_length, total_steps: int, episode_limit: int,
             max_rollout_length: int) -> jax.Array:
    """The normalised meta-state ``[5]``: remaining budget (N - t) / N, K / cap, and J,
    return error, length error each divided by the episode step limit."""
    scale = float(episode_limit)
    return jnp.stack([
        (total_steps - stats.step) / total_steps,
        jnp.asarray(rollout_length, jnp.float32) / max_rollout_length,
        stats.mean_return / scale,
        stats.return_error / scale,
        stats.length_error / scale,
    ]).astype(jnp.float32)


def error_features(stats: PhaseStats, rollout_length) -> jax.Array:
    """What the model's diagnostics say of its error, as features ``[5]`` in [0, 1].

    The open-loop standardised state error (`rlmeta.diagnostics`, on D's real sequences)
    at the current K, interpolated linearly in log2 K between the diagnostics' horizons
    (0 at K = 0: no rollouts, no rollout error), then at each of
    `ERROR_FEATURE_HORIZONS`; each squashed as e / (1 + e), so that any error, however
    large, maps into [0, 1) while small errors keep their scale (e for e << 1). Last, the
    terminal rule's recall on D's validation rows. A value the diagnostics leave
    undefined (NaN: no real sequence that long, or no terminal among the rows) becomes 0.
    Needs the diagnostics on (`DynaConfig.diagnostics`).
    """
    from rlmeta.diagnostics import HORIZONS

    errors = jnp.stack([getattr(stats, f"kstep_state_error_{h}") for h in HORIZONS])
    errors = jnp.nan_to_num(errors.astype(jnp.float32), nan=0.0, posinf=1e6)
    k = jnp.asarray(rollout_length, jnp.float32)
    log_h = jnp.log2(jnp.asarray(HORIZONS, jnp.float32))
    at_k = jnp.where(k > 0, jnp.interp(jnp.log2(jnp.maximum(k, 1.0)), log_h, errors), 0.0)
    at_h = jnp.stack([errors[HORIZONS.index(h)] for h in ERROR_FEATURE_HORIZONS])
    squash = lambda e: e / (1.0 + jnp.maximum(e, 0.0))
    recall = jnp.nan_to_num(jnp.asarray(stats.terminal_recall, jnp.float32), nan=0.0)
    return jnp.concatenate([squash(at_k)[None], squash(at_h), recall[None]])


def up_ladder(max_rollout_length: int) -> tuple[int, ...]:
    """The K reached from 0 by UP alone, to the cap: ``(0, 1, 2, 3, 5, 8, 12, 18, 27,
    32)`` for a cap of 32. Exploring starts draw from it uniformly, i.e. uniformly over
    the number of UPs, which is how the meta-actions measure K."""
    ladder = [0]
    with jax.ensure_compile_time_eval():  # concrete even when called inside a trace
        while ladder[-1] < max_rollout_length:
            ladder.append(int(apply_action(ladder[-1], UP, max_rollout_length)))
    return tuple(ladder)


ROLLOUT_LENGTH_ACTIONS = ("steps", "direct")


def num_actions(config: "MetaConfig", max_rollout_length: int) -> int:
    """The meta-actions under ``config``: UP / DOWN / NOOP (``steps``, the paper's 3),
    or one per K of `up_ladder` (``direct``: 10 for a cap of 32)."""
    if config.rollout_length_actions == "steps":
        return NUM_META_ACTIONS
    return len(up_ladder(max_rollout_length))


def next_rollout_length(config: "MetaConfig", rollout_length, action,
                        max_rollout_length: int):
    """The K a meta-action leads to: `apply_action` (``steps``), or the ``action``-th K
    of `up_ladder` whatever the K before (``direct``)."""
    if config.rollout_length_actions == "steps":
        return apply_action(rollout_length, action, max_rollout_length)
    ladder = jnp.asarray(up_ladder(max_rollout_length), jnp.int32)
    return ladder[jnp.asarray(action, jnp.int32)]


def num_features(config: "MetaConfig") -> int:
    """The meta-state's size under ``config``: the paper's 5, plus `NUM_ERROR_FEATURES`
    with ``model_error_features``."""
    return NUM_FEATURES + (NUM_ERROR_FEATURES if config.model_error_features else 0)


def meta_return(rewards) -> jax.Array:
    """Undiscounted sum of one meta-episode's rewards ``[num_decisions]``."""
    return jnp.sum(rewards)


@dataclasses.dataclass(frozen=True)
class MetaConfig:
    """Metareasoner hyperparameters (defaults: the paper's appendix 10.3).

    Attributes:
      dqn: the meta-DQN ([64, 32], Adam 1e-4, batch 32, gamma 0.99, double Q). Its field
        target_update_period is unused: targets are copied by meta-episode count.
      updates_per_transition: gradient updates per meta-transition (10).
      target_copy_episodes: copy online -> target every this many meta-episodes.
      epsilon_start, epsilon_end, epsilon_decay_begin, epsilon_decay_episodes: epsilon
        as a function of the meta-episode count.
      batch_size: B, meta-episodes played in parallel (one vmapped batch of inner runs).
      reward_scale: rewards are divided by the episode step limit times this (a positive
        rescaling, which leaves the optimal meta-policy unchanged).
      replay_capacity: meta-transitions kept (the default keeps all of 2000 episodes).
      exploring_starts: each *training* meta-episode starts at a K drawn uniformly from
        `up_ladder` (per run, from its run key) instead of 0, so that meta-training visits
        the whole K range; frozen play (``learn_flag`` False: evaluation) starts at 0, as
        in the paper. Off: the paper.
      domain_randomisation: each training meta-episode's inner run draws its own env
        params from its env's distribution (`rlmeta.envs.randomisation`); the trainer
        itself only needs `MetaTrainer.play_per_run_params`: the study draws the params
        (`experiments.study.stages.train`). Off: the paper (one params object for all).
      model_error_features: the meta-state is the paper's 5 features followed by
        `error_features` (10 in all). Needs ``DynaConfig.diagnostics``. Off: the paper.
      rollout_length_actions: ``steps``, the paper's UP / DOWN / NOOP on K; or
        ``direct``, one meta-action per K of `up_ladder`, chosen outright whatever the K
        before (`next_rollout_length`; the testbed's design screen). Steps:
        the paper.
      population: S, metareasoners meta-trained side by side as one program
        (`make_population`: every learning state and run gets a leading member axis).
        A study's member s draws every stream of the study's seed + s, so it is the
        metareasoner that seed trains alone (`population_keys`). The trainer itself
        ignores it: the study builds the population. 1: one metareasoner (the paper).
      members_in_parallel: a population's members vmapped at once (`make_population`):
        1, one after another in the one program, bit-identical to lone trainings; up to
        S, batched for an accelerator (float drift). Ignored without a population.
    """

    dqn: DQNConfig = DQNConfig(target_update_period=2**30)
    updates_per_transition: int = 10
    target_copy_episodes: int = 10
    epsilon_start: float = 1.0
    epsilon_end: float = 0.15
    epsilon_decay_begin: int = 25
    epsilon_decay_episodes: int = 25
    batch_size: int = 10
    reward_scale: float = 1.0
    replay_capacity: int = 2000 * 15
    exploring_starts: bool = False
    domain_randomisation: bool = False
    model_error_features: bool = False
    rollout_length_actions: str = "steps"
    population: int = 1
    members_in_parallel: int = 1

    def __post_init__(self):
        # replay_capacity against the study's budget: experiments.run.validate.
        cc.check_count("meta.updates_per_transition", self.updates_per_transition, 0)
        cc.check_count("meta.target_copy_episodes", self.target_copy_episodes)
        cc.check_probability("meta.epsilon_start", self.epsilon_start)
        cc.check_probability("meta.epsilon_end", self.epsilon_end)
        cc.check_count("meta.epsilon_decay_begin", self.epsilon_decay_begin, 0)
        cc.check_count("meta.epsilon_decay_episodes", self.epsilon_decay_episodes)
        cc.check_count("meta.batch_size", self.batch_size)
        cc.check_positive("meta.reward_scale", self.reward_scale)
        cc.check_count("meta.replay_capacity", self.replay_capacity)
        cc.check_count("meta.population", self.population)
        cc.check_count("meta.members_in_parallel", self.members_in_parallel)
        for name in ("exploring_starts", "domain_randomisation", "model_error_features"):
            cc.check_choice(f"meta.{name}", getattr(self, name), (False, True))
        cc.check_choice("meta.rollout_length_actions", self.rollout_length_actions,
                        ROLLOUT_LENGTH_ACTIONS)

    def epsilon(self, episodes_done):
        """Exploration epsilon for a batch that starts after ``episodes_done`` episodes."""
        return linear_schedule(episodes_done, self.epsilon_start, self.epsilon_end,
                               self.epsilon_decay_begin, self.epsilon_decay_episodes)


@struct.dataclass
class MetaState:
    """The metareasoner's learning state (what a checkpoint holds, with the key)."""

    agent: DQNState
    replay: BufferState
    episodes: jax.Array  # int32 meta-episodes completed
    key: jax.Array


@struct.dataclass
class MetaEpisodes:
    """What one batch of B meta-episodes reports (leading axis B; ``[B, D]`` per decision)."""

    score: jax.Array  # [B] final evaluation of each inner run
    rollout_lengths: jax.Array  # [B, D] K chosen at each decision
    actions: jax.Array  # [B, D]
    rewards: jax.Array  # [B, D] (unscaled: J differences)
    stats: PhaseStats  # [B, D] each phase's statistics (learning curves)
    plans: PlanStats  # [B, D] each decision's planning


class InnerProcess(Protocol):
    """What the metareasoner needs of an inner learning process, one run at a time (the
    trainer `vmap`s): `rlmeta.dyna.Dyna`, Dyna-DQN, the default; or
    `rlmeta.testbed.Testbed`, a synthetic process whose optimal meta-policy is known.

    ``config`` has ``num_phases`` (the decisions), ``total_steps``,
    ``max_rollout_length``, ``final_eval_episodes`` and ``diagnostics``; ``init(key,
    env_params) -> state``; ``phase(state) -> (state, PhaseStats)``; ``plan(state, K) ->
    (state, PlanStats)``; ``evaluate(state, key, num_episodes) -> score``.
    """

    config: Any
    init: Callable
    phase: Callable
    plan: Callable
    evaluate: Callable


class MetaTrainer(NamedTuple):
    """The metareasoner's pure functions (see `make_meta_trainer`)."""

    init: Callable  # (key) -> MetaState
    # (meta_state, keys [B], env_params, epsilon, learn: bool, may be traced) -> (meta_state, MetaEpisodes)
    play: Callable
    greedy_rollout_lengths: Callable  # (params, features [B, F]) -> actions
    config: MetaConfig
    # `play` with env_params a batch: a leading axis B on every leaf (run i trains on
    # params i; `rlmeta.envs.randomise` or `rlmeta.envs.perturb` makes one).
    play_per_run_params: Callable


def make_meta_trainer(dyna: InnerProcess, config: MetaConfig, episode_limit: int,
                      mesh=None, ensemble: bool = False) -> MetaTrainer:
    """The metareasoner over inner runs of ``dyna`` (``episode_limit``: env step limit),
    a Dyna-DQN (`rlmeta.dyna.make_dyna`) or any `InnerProcess` (`rlmeta.testbed`).

    With a ``mesh`` (`rlmeta.parallel.batch_mesh`) the B inner runs are split over its
    devices; the meta-DQN itself is small and runs replicated.

    ``ensemble``: the metareasoner is several trained ones acting as one
    (`ensemble_state`): its agent's parameters carry a leading member axis, and each
    meta-action is epsilon-greedy on the mean of the members' Q-values. It only plays:
    ``learn_flag`` is ignored (nothing is learned) and its ``init`` is not used.
    """
    if config.model_error_features and not dyna.config.diagnostics:
        raise ValueError("meta.model_error_features needs the model diagnostics "
                         "(dyna.diagnostics)")
    size = num_features(config)
    dqn = make_dqn(config.dqn, size, num_actions(config, dyna.config.max_rollout_length))
    inner = dyna.config
    num_decisions = inner.num_phases
    cap = inner.max_rollout_length
    reward_scale = 1.0 / (episode_limit * config.reward_scale)

    def init(key) -> MetaState:
        """A fresh metareasoner: meta-DQN, empty meta-replay, no episodes played."""
        k_agent, k_run = jax.random.split(key)
        return MetaState(
            agent=dqn.init(k_agent),
            replay=replay.init(config.replay_capacity, size),
            episodes=jnp.zeros((), jnp.int32),
            key=k_run,
        )

    def meta_state(stats, k):
        paper = features(stats, k, inner.total_steps, episode_limit, cap)
        if not config.model_error_features:
            return paper
        return jnp.concatenate([paper, error_features(stats, k)])

    if ensemble:
        def q_values(params, obs):
            """The members' mean Q-values (``params``: a leading member axis)."""
            return jnp.mean(jax.vmap(dqn.q_values, in_axes=(0, None))(params, obs), axis=0)

        def act(params, key, obs, epsilon):
            return epsilon_greedy(key, q_values(params, obs), epsilon)
    else:
        q_values, act = dqn.q_values, dqn.act

    feats = jax.vmap(meta_state)
    phase = shard_runs(dyna.phase, (0,), mesh)
    plan = shard_runs(dyna.plan, (0, 0), mesh)
    num_eval = inner.final_eval_episodes
    evaluate = shard_runs(lambda s, k: dyna.evaluate(s, k, num_eval), (0, 0), mesh)
    ladder = jnp.asarray(up_ladder(cap), jnp.int32)

    def start_rollout_lengths(run_keys, learn_flag):
        """K before the first decision: 0, or with exploring starts (training only) a
        draw from the UP ladder per run."""
        b = run_keys.shape[0]
        if not config.exploring_starts:
            return jnp.zeros((b,), jnp.int32)
        draw = lambda key: ladder[jax.random.randint(
            jax.random.fold_in(key, _EXPLORING_START_SALT), (), 0, ladder.shape[0])]
        return jnp.where(learn_flag, jax.vmap(draw)(run_keys), 0).astype(jnp.int32)

    def learn(agent, buf, transitions: Transition, key):
        """Add the B transitions; 10 updates per transition, one after each addition's batch."""
        b = transitions.obs.shape[0]
        buf = jax.lax.fori_loop(
            0, b, lambda i, buf: replay.add(buf, jax.tree.map(lambda x: x[i], transitions)), buf
        )

        def update(agent, k):
            batch = replay.sample(buf, k, config.dqn.batch_size, size)
            return dqn.update(agent, batch)[0], None

        keys = jax.random.split(key, b * config.updates_per_transition)
        agent, _ = jax.lax.scan(update, agent, keys)
        return agent, buf

    def play_with(init_runs, meta: MetaState, run_keys, env_params, epsilon, learn_flag):
        """Play B = ``len(run_keys)`` meta-episodes; learn from them if ``learn_flag``.

        Each decision is phase -> decide -> plan: the B runs take a phase, the
        metareasoner sees the phase's features (completing the previous decision's
        transition, from which it learns), picks the actions, and the runs plan with
        the new K. After the last decision's planning the runs are scored, which
        completes the last (terminal) transition.

        ``learn_flag`` may be a traced bool: training and the frozen evaluation of the
        metareasoner then share one compiled program (a ``lax.cond`` skips the learning).
        ``init_runs``: `Dyna.init` vmapped over the run keys, and over ``env_params``
        too for per-run params (then every leaf of ``env_params`` has a leading axis B).
        """
        b = run_keys.shape[0]
        chex.assert_shape(run_keys, (b, 2))
        init_keys, eval_keys = jax.vmap(jax.random.split, out_axes=1)(run_keys)

        def learn_from(meta, transitions, key, flag):
            if ensemble:  # members trained elsewhere: an ensemble only plays
                return meta
            agent, buf = jax.lax.cond(
                flag, lambda a, r: learn(a, r, transitions, key),
                lambda a, r: (a, r), meta.agent, meta.replay)
            return meta.replace(agent=agent, replay=buf)

        def decision(carry, i):
            # pending: decision i-1's (obs, action, J, learn key), completed by this phase.
            meta, states, k, pending = carry
            states, stats = phase(states)
            obs = feats(stats, k)
            prev_obs, prev_action, prev_j, prev_key = pending
            meta = learn_from(meta, Transition(prev_obs, prev_action,
                                               (stats.mean_return - prev_j) * reward_scale,
                                               obs, jnp.zeros((b,), jnp.float32)),
                              prev_key, jnp.logical_and(learn_flag, i > 0))
            key, act_key, learn_key = jax.random.split(meta.key, 3)
            actions = jax.vmap(act, in_axes=(None, 0, 0, None))(
                meta.agent.params, jax.random.split(act_key, b), obs, epsilon
            )
            k = next_rollout_length(config, k, actions, cap)
            states, planned = plan(states, k)
            meta = meta.replace(key=key)
            pending = (obs, actions, stats.mean_return, learn_key)
            return (meta, states, k, pending), (stats, planned, actions, stats.mean_return)

        zeros = jnp.zeros((b,), jnp.int32)
        pending = (jnp.zeros((b, size), jnp.float32), zeros,
                   jnp.zeros((b,), jnp.float32), meta.key)
        carry = (meta, init_runs(init_keys, env_params),
                 start_rollout_lengths(run_keys, learn_flag), pending)
        (meta, states, k, pending), (per_stats, plans, actions, js) = jax.lax.scan(
            decision, carry, jnp.arange(num_decisions))
        score = evaluate(states, eval_keys)
        # The last decision's transition is terminal: its reward is score - J_{N/P}
        # (its next state is never bootstrapped from; the last features stand in).
        last_obs, last_action, last_j, last_key = pending
        meta = learn_from(meta, Transition(last_obs, last_action, (score - last_j) * reward_scale,
                                           last_obs, jnp.ones((b,), jnp.float32)),
                          last_key, learn_flag)
        rewards = jnp.concatenate([js[1:] - js[:-1], (score - last_j)[None]])  # [D, B]
        episodes = meta.episodes + b
        # Copy the target whenever the count crosses a multiple of target_copy_episodes.
        period = config.target_copy_episodes
        copy = jnp.logical_and(learn_flag, episodes // period > meta.episodes // period)
        agent = meta.agent
        meta = meta.replace(agent=agent.replace(
            target_params=tree.select(copy, agent.params, agent.target_params)))
        meta = meta.replace(episodes=episodes)
        swap = lambda x: jnp.swapaxes(x, 0, 1)
        result = MetaEpisodes(
            score=score,
            rollout_lengths=swap(plans.rollout_length),
            actions=swap(actions),
            rewards=swap(rewards),
            stats=jax.tree.map(swap, per_stats),
            plans=jax.tree.map(swap, plans),
        )
        return meta, result

    def greedy_actions(params, obs):
        """The greedy meta-actions (`num_actions` indices) for features ``[B, F]`` (F: `num_features`)."""
        return jnp.argmax(q_values(params, obs), axis=-1)

    shared_init = shard_runs(dyna.init, (0, None), mesh)
    per_run_init = shard_runs(dyna.init, (0, 0), mesh)

    def play(meta: MetaState, run_keys, env_params, epsilon, learn_flag=True):
        """Play B meta-episodes (see `play_with`), every run on the one ``env_params``."""
        return play_with(shared_init, meta, run_keys, env_params, epsilon, learn_flag)

    def play_per_run_params(meta: MetaState, run_keys, env_params, epsilon, learn_flag=True):
        """Play B meta-episodes (see `play_with`), run i on ``env_params`` member i
        (a leading axis B on every leaf)."""
        chex.assert_tree_shape_prefix(env_params, (run_keys.shape[0],))
        return play_with(per_run_init, meta, run_keys, env_params, epsilon, learn_flag)

    return MetaTrainer(init=init, play=play, greedy_rollout_lengths=greedy_actions,
                       config=config, play_per_run_params=play_per_run_params)


class Population(NamedTuple):
    """S metareasoners as one program: `MetaTrainer`'s functions over a leading member
    axis (see `make_population`)."""

    init: Callable  # (keys [S, 2]) -> MetaState, every leaf with a leading axis S
    # (meta [S], run_keys [S, B, 2], env_params (shared by all), epsilon, learn) ->
    # (meta [S], MetaEpisodes with leading axes [S, B])
    play: Callable
    # `play` with env_params a leading axis [S, B] on every leaf (member s, run i)
    play_per_run_params: Callable
    trainer: MetaTrainer


def make_population(trainer: MetaTrainer, members_in_parallel: int = 1) -> Population:
    """``trainer`` over a population: member s plays its own run keys with its own
    meta-DQN, replay and meta-key; epsilon and the learn flag are shared (every member
    has played the same number of meta-episodes). Each member's B runs are split over
    the trainer's mesh as in one metareasoner's batch.

    ``members_in_parallel``: how many members one step of the program's loop over the
    members (`jax.lax.map`) `vmap`s. 1 plays them one after another within the one
    compiled program, each with exactly the arithmetic of a metareasoner trained alone,
    so member s equals it bit for bit (tests/test_population.py); on a CPU, whose cores
    the B runs already fill, that costs nothing. More vmaps that many members at once,
    for an accelerator's width; XLA then batches the arithmetic differently and a member
    drifts from its lone training by float rounding (docs/findings.md measures it).
    Not jitted: the caller decides.
    """
    cc.check_count("members_in_parallel", members_in_parallel)
    chunk = None if members_in_parallel == 1 else members_in_parallel

    def play(meta, run_keys, env_params, epsilon, learn_flag=True):
        return jax.lax.map(lambda m: trainer.play(m[0], m[1], env_params, epsilon, learn_flag),
                           (meta, run_keys), batch_size=chunk)

    def play_per_run_params(meta, run_keys, env_params, epsilon, learn_flag=True):
        return jax.lax.map(
            lambda m: trainer.play_per_run_params(*m, epsilon, learn_flag),
            (meta, run_keys, env_params), batch_size=chunk)

    return Population(init=jax.vmap(trainer.init), play=play,
                      play_per_run_params=play_per_run_params, trainer=trainer)


def population_keys(seed: int, population: int) -> jax.Array:
    """``[S, 2]``: ``PRNGKey(seed + s)`` for each member s, the keys that `--seed seed +
    s` gives one metareasoner (its `MetaTrainer.init` key and its runs' root)."""
    return jnp.stack([jax.random.PRNGKey(seed + s) for s in range(population)])


def member(tree, index: int):
    """Member ``index`` of a population's pytree (every leaf's leading axis)."""
    return jax.tree.map(lambda x: x[index], tree)


def ensemble_state(members: list[MetaState]) -> MetaState:
    """Trained metareasoners as one, for a trainer made with ``ensemble=True``: their
    agents stacked on a leading member axis (every member's online and target
    parameters); the meta-key, replay and episode count of the first (an ensemble plays
    greedily and learns nothing, so only the parameters matter)."""
    if not members:
        raise ValueError("an ensemble needs at least one member")
    agent = jax.tree.map(lambda *x: jnp.stack(x), *[m.agent for m in members])
    return members[0].replace(agent=agent)

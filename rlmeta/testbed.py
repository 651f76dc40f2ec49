"""A synthetic inner process with a known answer: can the metareasoner find a
policy that beats every schedule, at a given noise, in a given number of meta-episodes?

It offers what the metareasoner sees of a Dyna-DQN run (`InnerProcess` in `rlmeta.meta`):
``init``, ``phase`` (the statistics the meta-state is made of), ``plan`` with K, and
``evaluate`` (the final score), pure JAX, microseconds per phase, `vmap`ped by the
caller; so `rlmeta.meta.make_meta_trainer` trains on it unmodified, through the code
path of a study. Its learning process:

- a hidden model quality ``q`` in ``0 .. Q-1`` per run, uniform at the start, that moves
  one level up or down with probability ``drift`` each after every phase (it stays at the
  ends), so the stationary distribution stays uniform;
- the meta-state's model-error feature reveals it: ``return_error = error_level(q)`` plus
  ``reveal_noise`` (0 by default: then the optimum below is exact);
- the agent's skill (its true mean return) starts at ``start_return``; each phase adds
  ``base_gain`` (model-free learning), ``learning_noise`` (a random walk: the
  run-to-run spread of the final score), and the gain of the previous planning,
  ``planning_gain(K, q, t) = -curvature * (log2(1 + K) - center(q, t))**2`` with
  ``center(q, t) = center_start + center_step * q + center_trend * t / (D - 1)``: the
  best K rises with the model's quality, and drifts over the run;
- J, the phase's mean return (the meta-state's third feature, and the meta-rewards' J
  differences), is the skill plus ``j_noise`` (the per-phase measurement noise);
- the score is the skill after the last planning's gain plus ``outcome_noise``, the
  final evaluation's own spread (in the studies the final score strays from the last
  phase's J by an SD of ~35 on Acrobot): the last meta-reward is the noisiest.

So a closed-loop policy that reads q from the meta-state beats every open-loop schedule,
by a margin `optimum` computes exactly (dynamic programming over decision, K and q;
checked against exhaustive search in tests/test_testbed.py), beside `schedule_value`
(any fixed K sequence: the paper's schedules) and `best_open_loop` (the best K sequence
that does not look at the run). Noise leaves these expectations unchanged: it only makes
them harder to learn. `experiments.testbed` calibrates the params to a committed study;
the defaults here are only a sensible shape.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rlmeta import config_checks as cc
from rlmeta.dyna import DIAGNOSTIC_FIELDS, PhaseStats, PlanStats


@dataclasses.dataclass(frozen=True)
class TestbedConfig:
    """The testbed's static shape (what `rlmeta.meta.make_meta_trainer` reads of an inner
    config), defaults Acrobot's: 12 decisions of 10k steps, K capped at 32, 500-step
    episodes (J's scale in the meta-state)."""

    __test__ = False  # not a pytest test class, despite its name

    num_phases: int = 12
    phase_steps: int = 10_000
    max_rollout_length: int = 32
    episode_limit: int = 500
    quality_levels: int = 5
    final_eval_episodes: int = 1  # the score is exact: one "episode" (unused count)
    diagnostics: bool = False  # no model diagnostics: the paper's meta-state only

    def __post_init__(self):
        cc.check_count("testbed.num_phases", self.num_phases, 2)
        cc.check_count("testbed.phase_steps", self.phase_steps)
        cc.check_count("testbed.max_rollout_length", self.max_rollout_length)
        cc.check_count("testbed.episode_limit", self.episode_limit)
        cc.check_count("testbed.quality_levels", self.quality_levels)

    @property
    def total_steps(self) -> int:
        """N: the real-step budget the meta-state's first feature counts down."""
        return self.num_phases * self.phase_steps


@struct.dataclass
class TestbedParams:
    """Every number of the testbed's learning process, a leaf (so it perturbs and
    `vmap`s as env params do). Returns and gains in J's units (episode return)."""

    __test__ = False

    start_return: jax.Array = -480.0
    base_gain: jax.Array = 30.0
    curvature: jax.Array = 2.0
    center_start: jax.Array = 0.0
    center_step: jax.Array = 1.0
    center_trend: jax.Array = 0.0
    drift: jax.Array = 0.1
    error_level_step: jax.Array = 40.0  # return_error = -(Q - 1 - q) * this
    reveal_noise: jax.Array = 0.0
    j_noise: jax.Array = 10.0
    learning_noise: jax.Array = 10.0
    outcome_noise: jax.Array = 30.0


@struct.dataclass
class TestbedState:
    """One run: its params, key, decision count, quality, skill and the pending planning
    gain (as a Dyna run's state carries its env params)."""

    params: TestbedParams
    key: jax.Array
    phase: jax.Array  # int32 phases done
    quality: jax.Array  # int32 in [0, Q)
    skill: jax.Array  # float32 true mean return
    pending_gain: jax.Array  # float32 the last planning's gain, added by the next phase


def center(params: TestbedParams, quality, decision, num_phases: int):
    """The best log2(1 + K) for ``quality`` at ``decision`` (0-based)."""
    trend = params.center_trend * decision / (num_phases - 1)
    return params.center_start + params.center_step * quality + trend


def planning_gain(params: TestbedParams, rollout_length, quality, decision, num_phases: int,
                  xp=jnp):
    """The skill a planning with K = ``rollout_length`` adds at ``decision`` (0-based)
    for a model of ``quality``: ``-curvature * (log2(1 + K) - center)**2`` (``xp``: jnp,
    or numpy for the exact computations)."""
    x = xp.log2(1.0 + xp.asarray(rollout_length, xp.float64 if xp is np else xp.float32))
    return -params.curvature * (x - center(params, quality, decision, num_phases)) ** 2


class Testbed(NamedTuple):
    """The inner process's pure functions (`make_testbed`): the protocol of
    `rlmeta.meta.InnerProcess`, plus ``run`` (a whole run under a K schedule)."""

    __test__ = False

    init: Callable  # (key, params) -> TestbedState (phase 1 not yet taken)
    phase: Callable  # (state) -> (state, PhaseStats)
    plan: Callable  # (state, K) -> (state, PlanStats)
    evaluate: Callable  # (state, key, num_episodes) -> score
    run: Callable  # (key, params, ks [D]) -> (state, PhaseStats [D], PlanStats [D], score)
    config: TestbedConfig


def make_testbed(config: TestbedConfig = TestbedConfig()) -> Testbed:
    """The testbed's functions over one run (the caller `vmap`s and jits)."""
    q_max = config.quality_levels - 1
    cap = config.max_rollout_length
    d = config.num_phases

    def init(key, params: TestbedParams) -> TestbedState:
        """A fresh run: its quality drawn uniformly, skill at the start, no phase yet."""
        key, k_quality = jax.random.split(key)
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
        return TestbedState(
            params=params, key=key, phase=jnp.zeros((), jnp.int32),
            quality=jax.random.randint(k_quality, (), 0, config.quality_levels),
            skill=params.start_return, pending_gain=jnp.zeros((), jnp.float32))

    def phase(state: TestbedState):
        """One phase: (after a planning) the quality moves, the skill learns; J and the
        model-error feature are reported."""
        p = state.params
        key, k_move, k_learn, k_j, k_reveal = jax.random.split(state.key, 5)
        first = state.phase == 0
        move = jax.random.uniform(k_move)
        step = jnp.where(move < p.drift, -1, jnp.where(move < 2 * p.drift, 1, 0))
        quality = jnp.where(first, state.quality,
                            jnp.clip(state.quality + step, 0, q_max)).astype(jnp.int32)
        learned = p.base_gain + state.pending_gain + p.learning_noise * jax.random.normal(k_learn)
        skill = jnp.where(first, state.skill, state.skill + learned)
        j = skill + p.j_noise * jax.random.normal(k_j)
        error = -(q_max - quality) * p.error_level_step + p.reveal_noise * jax.random.normal(
            k_reveal)
        stats = _phase_stats((state.phase + 1) * config.phase_steps, j, error)
        return state.replace(key=key, phase=state.phase + 1, quality=quality, skill=skill,
                             pending_gain=jnp.zeros((), jnp.float32)), stats

    def plan(state: TestbedState, rollout_length):
        """The planning after the phase just taken: its gain, added by the next phase
        (or the final evaluation)."""
        k = jnp.clip(jnp.asarray(rollout_length, jnp.int32), 0, cap)
        gain = planning_gain(state.params, k, state.quality, state.phase - 1, d)
        stats = PlanStats(rollout_length=k, synthetic_updates=jnp.zeros((), jnp.int32),
                          ended_terminal=jnp.zeros((), jnp.int32),
                          ended_length=jnp.zeros((), jnp.int32),
                          unit_circle_error=jnp.float32(jnp.nan),
                          out_of_bounds=jnp.float32(jnp.nan))
        return state.replace(pending_gain=gain.astype(jnp.float32)), stats

    def evaluate(state: TestbedState, key, num_episodes: int = 1):
        """The score: the skill after the last planning's gain and a last step of
        learning, plus the final evaluation's own ``outcome_noise`` (``key``'s draws);
        ``num_episodes`` is unused."""
        del num_episodes
        p = state.params
        k_learn, k_outcome = jax.random.split(key)
        return (state.skill + p.base_gain + state.pending_gain
                + p.learning_noise * jax.random.normal(k_learn)
                + p.outcome_noise * jax.random.normal(k_outcome)).astype(jnp.float32)

    def run(key, params: TestbedParams, rollout_lengths):
        """A whole run under the K schedule ``rollout_lengths [D]``, as `Dyna.run`."""
        k_init, k_eval = jax.random.split(key)

        def decision(state, k):
            state, stats = phase(state)
            state, planned = plan(state, k)
            return state, (stats, planned)

        state, (stats, plans) = jax.lax.scan(decision, init(k_init, params),
                                             jnp.asarray(rollout_lengths, jnp.int32))
        return state, stats, plans, evaluate(state, k_eval)

    return Testbed(init=init, phase=phase, plan=plan, evaluate=evaluate, run=run,
                   config=config)


def _phase_stats(step, j, return_error) -> PhaseStats:
    z = jnp.zeros((), jnp.float32)
    nan = jnp.float32(jnp.nan)
    return PhaseStats(step=jnp.asarray(step, jnp.int32), num_episodes=z, mean_return=j,
                      mean_length=z, return_error=jnp.asarray(return_error, jnp.float32),
                      length_error=z, eval_return=j, model_epochs=z, model_validation_loss=z,
                      real_updates=z, finite=jnp.bool_(True),
                      **{f: nan for f in DIAGNOSTIC_FIELDS})
# ---------------------------------------------------------------------------------------
# The exact answers (numpy, float64): what a policy can expect to gain from planning.


def quality_transition(config: TestbedConfig, params: TestbedParams) -> np.ndarray:
    """``[Q, Q]``: P(quality after a phase | before): one level down or up with
    probability ``drift`` each, staying put at the ends (doubly stochastic)."""
    q = config.quality_levels
    drift = float(params.drift)
    t = np.zeros((q, q))
    for i in range(q):
        t[i, max(i - 1, 0)] += drift
        t[i, min(i + 1, q - 1)] += drift
        t[i, i] += 1.0 - 2 * drift
    return t


def next_rollout_lengths(config: TestbedConfig, rollout_length_actions: str = "steps"
                         ) -> np.ndarray:
    """``[K + 1, A]``: the K that each meta-action leads to from each K in ``0 .. cap``
    (`rlmeta.meta.next_rollout_length`): UP, DOWN, NOOP (``steps``, the paper's), or
    each K of the UP ladder (``direct``)."""
    from rlmeta.meta import MetaConfig, next_rollout_length, num_actions

    meta = MetaConfig(rollout_length_actions=rollout_length_actions)
    cap = config.max_rollout_length
    ks = jnp.arange(cap + 1)
    return np.stack([np.asarray(next_rollout_length(meta, ks, jnp.full_like(ks, a), cap))
                     for a in range(num_actions(meta, cap))], axis=1)


def gain_table(config: TestbedConfig, params: TestbedParams) -> np.ndarray:
    """``[D, K + 1, Q]``: `planning_gain` at each decision, K and quality."""
    d, cap, q = config.num_phases, config.max_rollout_length, config.quality_levels
    t, k, level = np.meshgrid(np.arange(d), np.arange(cap + 1), np.arange(q), indexing="ij")
    numpy_params = jax.tree.map(lambda x: np.float64(x), params)
    return planning_gain(numpy_params, k, level, t, d, xp=np)


def quality_distribution(config: TestbedConfig, params: TestbedParams) -> np.ndarray:
    """``[D, Q]``: P(quality at decision t), uniform at the start."""
    q = config.quality_levels
    step = quality_transition(config, params)
    out = [np.full(q, 1.0 / q)]
    for _ in range(config.num_phases - 1):
        out.append(out[-1] @ step)
    return np.stack(out)


class Optimum(NamedTuple):
    """The optimal meta-policy (`optimum`)."""

    value: float  # expected total planning gain from K = 0, the quality unknown before phase 1
    actions: np.ndarray  # [D, K + 1, Q] int: the optimal meta-action at each (t, K_prev, q)
    values: np.ndarray  # [D + 1, K + 1, Q]: the optimal value to go


def optimum(config: TestbedConfig, params: TestbedParams,
            rollout_length_actions: str = "steps") -> Optimum:
    """The best closed-loop meta-policy, exactly: dynamic programming over the decision
    t, the K before it and the model's quality q (which the meta-state's model-error
    feature shows; with ``reveal_noise`` > 0 this is an upper bound on what a policy of
    the meta-state can reach), for the meta-actions ``rollout_length_actions`` (the
    paper's ``steps``, or ``direct``: `rlmeta.meta.MetaConfig`)."""
    d, cap, q = config.num_phases, config.max_rollout_length, config.quality_levels
    gains = gain_table(config, params)
    moves = next_rollout_lengths(config, rollout_length_actions)
    step = quality_transition(config, params)
    values = np.zeros((d + 1, cap + 1, q))
    actions = np.zeros((d, cap + 1, q), np.int64)
    for t in reversed(range(d)):
        after = values[t + 1] @ step.T  # [K, q]: E over the next quality, given q now
        # choice[k, a, q]: gain of the K that action a leads to, plus what follows
        choice = gains[t][moves] + after[moves]
        actions[t] = np.argmax(choice, axis=1)
        values[t] = np.max(choice, axis=1)
    value = float(np.mean(values[0, 0]))  # K = 0 before decision 1, q uniform
    return Optimum(value=value, actions=actions, values=values)


def schedule_value(config: TestbedConfig, params: TestbedParams, rollout_lengths,
                   tables: tuple | None = None) -> float:
    """The expected total planning gain of a fixed K sequence ``[D]`` (a schedule).

    ``tables``: ``(gain_table(config, params), quality_distribution(config, params))``,
    computed once by a caller that values many schedules of one testbed."""
    ks = np.clip(np.asarray(rollout_lengths, np.int64), 0, config.max_rollout_length)
    gains, dist = tables if tables is not None else (gain_table(config, params),
                                                     quality_distribution(config, params))
    return float(sum(gains[t, k] @ dist[t] for t, k in enumerate(ks)))


def best_open_loop(config: TestbedConfig, params: TestbedParams) -> tuple[float, np.ndarray]:
    """``(value, K [D])`` of the best K sequence that does not look at the run: at each
    decision the K with the highest expected gain (any K in ``0 .. cap``)."""
    expected = np.einsum("tkq,tq->tk", gain_table(config, params),
                         quality_distribution(config, params))
    ks = np.argmax(expected, axis=1)
    return float(expected[np.arange(config.num_phases), ks].sum()), ks


def expected_score(config: TestbedConfig, params: TestbedParams, planning: float) -> float:
    """The expected final score of a policy whose expected total planning gain is
    ``planning``: the start, D phases of model-free learning, and the planning."""
    return float(params.start_return) + config.num_phases * float(params.base_gain) + planning


def answers(config: TestbedConfig, params: TestbedParams) -> dict:
    """The known answer of a testbed: the expected score of the optimum, of the best
    open-loop K sequence, and of each of the paper's schedules; the best of those and
    the gap from it to the optimum."""
    from rlmeta import schedules

    score = lambda planning: expected_score(config, params, planning)
    paper = {name: score(schedule_value(config, params, np.asarray(schedules.rollout_lengths(
        name, config.num_phases, config.max_rollout_length)))) for name in schedules.SCHEDULES}
    best = max(paper, key=paper.get)
    open_loop, ks = best_open_loop(config, params)
    best_score = optimum(config, params).value
    return {"optimum": score(best_score), "open_loop": score(open_loop),
            "open_loop_rollout_lengths": ks.tolist(), "schedules": paper,
            "best_schedule": best, "gap": score(best_score) - paper[best]}


# ---------------------------------------------------------------------------------------
# The exact one-step answers: what forking a testbed run at a decision would measure
# (the headroom study's estimands, `experiments.headroom.analysis`).


def _gain_moments(gains: np.ndarray, step: np.ndarray, upto: int) -> tuple:
    """Moments of ``P = sum_{t < upto} gains[t, q_t]`` jointly with ``q_upto`` along the
    quality chain (uniform start, ``step`` between decisions): ``(m0, m1, m2)`` with
    ``m_n[q] = E[P^n; q_upto = q]``."""
    q = gains.shape[1]
    m0, m1, m2 = np.full(q, 1.0 / q), np.zeros(q), np.zeros(q)
    for t in range(upto):
        g = gains[t]
        m0, m1, m2 = m0, m1 + g * m0, m2 + 2 * g * m1 + g * g * m0
        if t + 1 < gains.shape[0]:
            m0, m1, m2 = m0 @ step, m1 @ step, m2 @ step
    return m0, m1, m2


def one_step_answers(config: TestbedConfig, params: TestbedParams, rollout_lengths,
                     decision: int, choices) -> dict:
    """The exact answers of forking every run at ``decision`` (0-based) into each K of
    ``choices`` for that one planning, the rest of the run under the schedule
    ``rollout_lengths [D]`` (whose K at ``decision`` must be among ``choices``).

    A fork keeps the run's state (skill, quality) and draws everything after it anew, so
    a K's per-run effect against the schedule's own is exactly the difference of the two
    planning gains at the run's quality. Returned: ``mean_effects [K]`` (over the
    quality's distribution at the decision), ``oracle_gain`` (the best K of ``choices``
    per quality), ``per_k_sd [K]`` (the SD over runs of each per-run effect: the
    heterogeneity) and ``heterogeneity_sd`` (pooled: the root mean of their variances
    over the K other than the schedule's), and ``state_share``: the share of the final
    score's variance that the state at the decision fixes, ``Var(E[Y | state]) /
    Var(Y)``, with the between and total variances averaged over ``choices`` (as the
    estimator pools them).
    """
    ks = np.clip(np.asarray(rollout_lengths, np.int64), 0, config.max_rollout_length)
    choices = [int(k) for k in choices]
    d = config.num_phases
    if ks.shape != (d,):
        raise ValueError(f"rollout_lengths must have {d} entries, got {ks.shape}")
    if not 0 <= decision < d:
        raise ValueError(f"decision {decision} outside [0, {d})")
    bad = [k for k in choices if not 0 <= k <= config.max_rollout_length]
    if bad:
        raise ValueError(f"choices {bad} outside [0, {config.max_rollout_length}]")
    own = int(ks[decision])
    if own not in choices:
        raise ValueError(f"choices {choices} lack the schedule's K {own} at decision {decision}")
    table = gain_table(config, params)  # [D, K + 1, Q]
    step = quality_transition(config, params)
    pi = quality_distribution(config, params)[decision]
    effects = np.stack([table[decision, k] - table[decision, own] for k in choices])  # [K, Q]
    mean = effects @ pi
    variances = (effects ** 2) @ pi - mean ** 2
    others = [i for i, k in enumerate(choices) if k != own]
    learning, outcome = float(params.learning_noise), float(params.outcome_noise)
    between, total = [], []
    for k in choices:
        path = ks.copy()
        path[decision] = k
        gains = table[np.arange(d), path]  # [D, Q]
        # h(q): the expected gains from the decision on, given the quality there.
        h = np.zeros(gains.shape[1])
        for t in reversed(range(decision, d)):
            h = gains[t] + (step @ h if t + 1 < d else 0.0)
        m0, m1, m2 = _gain_moments(gains, step, decision)
        first, second = np.sum(m1 + h * m0), np.sum(m2 + 2 * h * m1 + h * h * m0)
        # The skill's learning noise so far is part of the state; the rest is not.
        between.append(second - first ** 2 + decision * learning ** 2)
        m0, m1, m2 = _gain_moments(gains, step, d)
        total.append(np.sum(m2) - np.sum(m1) ** 2 + d * learning ** 2 + outcome ** 2)
    return {"mean_effects": mean.tolist(),
            "oracle_gain": float(np.max(effects, axis=0) @ pi),
            "per_k_sd": np.sqrt(np.maximum(variances, 0.0)).tolist(),
            "heterogeneity_sd": float(np.sqrt(max(np.mean(variances[others]), 0.0))),
            "state_share": float(np.mean(between) / np.mean(total))}


def error_feature_gain(config: TestbedConfig, params: TestbedParams, rollout_lengths,
                       decision: int, choices, grid_points: int = 4001) -> float:
    """The exact one-step gain of the best controller that sees this phase's model-error
    feature only: at ``decision`` (0-based) it picks the K of ``choices`` with the highest
    posterior mean effect against the schedule's own given the feature ``f = -(Q - 1 - q)
    * error_level_step + reveal_noise * z`` (`make_testbed`'s ``phase``), the rest of the
    run under the schedule ``rollout_lengths [D]``. With ``reveal_noise`` = 0 it is
    ``one_step_answers``' ``oracle_gain``; as it grows, the gain falls to the best single
    K's mean effect (>= 0: the schedule's own K is a choice). The integral over ``f`` is
    a trapezoid rule on ``grid_points`` points spanning 8 SDs beyond the levels."""
    ks = np.clip(np.asarray(rollout_lengths, np.int64), 0, config.max_rollout_length)
    choices = [int(k) for k in choices]
    if ks.shape != (config.num_phases,):
        raise ValueError(f"rollout_lengths must have {config.num_phases} entries, "
                         f"got {ks.shape}")
    if not 0 <= decision < config.num_phases:
        raise ValueError(f"decision {decision} outside [0, {config.num_phases})")
    own = int(ks[decision])
    if own not in choices:
        raise ValueError(f"choices {choices} lack the schedule's K {own} at decision {decision}")
    table = gain_table(config, params)[decision]  # [K + 1, Q]
    effects = table[choices] - table[own]  # [K, Q]
    pi = quality_distribution(config, params)[decision]
    sigma = float(params.reveal_noise)
    if sigma <= 0:
        return float(np.max(effects, axis=0) @ pi)
    q = config.quality_levels
    levels = -(q - 1 - np.arange(q)) * float(params.error_level_step)
    f = np.linspace(levels.min() - 8 * sigma, levels.max() + 8 * sigma, grid_points)
    density = np.exp(-0.5 * ((f[:, None] - levels[None]) / sigma) ** 2) / (
        sigma * np.sqrt(2 * np.pi))  # [F, Q]: p(f | q)
    joint = density * pi[None]  # p(f, q)
    # For each f the chosen K maximises sum_q p(f, q) effect(K, q); integrate that max.
    best = np.max(joint @ effects.T, axis=1)  # [F]
    from scipy.integrate import trapezoid

    return float(trapezoid(best, f))

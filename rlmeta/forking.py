"""Forking a run at a decision: one learning process, continued under other choices of K.

A run's state is a pytree whose PRNG key is a leaf (`rlmeta.dyna.DynaState`,
`rlmeta.testbed.TestbedState`), so the state at a decision can be continued any number
of times, under any K, each continuation with its own key: that is a fork. The functions
here work on any `rlmeta.meta.InnerProcess` (a Dyna-DQN run or the testbed), one run at
a time; the caller `vmap`s (forks of one state under different keys and K are
independent lanes) and jits (the number of decisions is static). They read like
`rlmeta.dyna.Dyna.run` cut in two at decision ``i``:

    state, stats = run_to_decision(dyna, key, env_params, ks[:i])  # phases 1 .. i + 1
    branch = fork(state, branch_key)                                # a fresh key
    state, phases, plans, score = continue_run(dyna, branch, ks[i:], eval_key)

With ``branch_key = state.key`` and ``eval_key = jax.random.split(key)[1]`` the
continuation is the unforked run, bit for bit: ``dyna.run(key, env_params, ks)``
(tests/test_forking.py).

Decision ``i`` (0-based, as in `rlmeta.schedules`) comes after phase ``i + 1``; its K
sets the planning that follows that phase. A state "at decision i" has taken phase
``i + 1`` and not yet planned.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def fork(state, key: jax.Array):
    """``state`` continued with ``key`` (shape ``[2]``): every random number the run draws
    from here on (exploration, minibatches, model training, rollouts) comes from it.

    The fork shares nothing mutable with ``state`` (JAX arrays are immutable), so one
    state may be forked any number of times. ``fork(state, state.key)`` is ``state``.
    """
    key = jnp.asarray(key)
    chex.assert_shape(key, state.key.shape)
    return state.replace(key=key.astype(state.key.dtype))


def run_to_decision(process, key: jax.Array, env_params, rollout_lengths):
    """A run from its start to decision ``i = len(rollout_lengths)``: init, phase 1,
    then for each earlier decision j its planning with ``rollout_lengths[j]`` and the
    next phase. ``(state at decision i, PhaseStats [i + 1])``: the last entry of the
    stats is decision i's phase, the meta-state's ingredients there.

    The run's key schedule is `rlmeta.dyna.Dyna.run`'s: ``init`` gets
    ``split(key)[0]``; ``split(key)[1]`` is the final evaluation's key of the unforked
    run (see `continue_run`)."""
    init_key, _ = jax.random.split(key)
    state, first = process.phase(process.init(init_key, env_params))
    state, later = advance(process, state, rollout_lengths)
    stats = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, later)
    return state, stats


def advance(process, state, rollout_lengths):
    """From a state at decision i to decision ``i + len(rollout_lengths)``: for each K,
    the planning with it, then the next phase. ``(state, PhaseStats [len])``."""
    rollout_lengths = jnp.asarray(rollout_lengths, jnp.int32)

    def decision(state, k):
        state, _ = process.plan(state, k)
        return process.phase(state)

    return jax.lax.scan(decision, state, rollout_lengths)


def continue_run(process, state, rollout_lengths, eval_key: jax.Array):
    """A run at decision i to its end: decision i's planning with ``rollout_lengths[0]``,
    then each later decision's phase and planning with the next K, then the final
    evaluation (``process.config.final_eval_episodes`` episodes) from ``eval_key``.

    ``rollout_lengths`` has one K per remaining decision (``num_phases - i``; its
    length is static). ``(final state, PhaseStats [num_phases - i - 1],
    PlanStats [num_phases - i], score)``.
    """
    rollout_lengths = jnp.asarray(rollout_lengths, jnp.int32)
    if rollout_lengths.ndim != 1 or rollout_lengths.shape[0] < 1:
        raise ValueError("continue_run: rollout_lengths must be a vector of at least one K "
                         f"(one per remaining decision), got shape {rollout_lengths.shape}")
    state, first_plan = process.plan(state, rollout_lengths[0])

    def decision(state, k):
        state, phase_stats = process.phase(state)
        state, plan_stats = process.plan(state, k)
        return state, (phase_stats, plan_stats)

    state, (phase_stats, plan_stats) = jax.lax.scan(decision, state, rollout_lengths[1:])
    plans = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first_plan, plan_stats)
    score = process.evaluate(state, eval_key, process.config.final_eval_episodes)
    return state, phase_stats, plans, score

"""Forking a run at a decision (`rlmeta.forking`): the run's own key reproduces it bit
for bit, other keys give other continuations, and forks of one state vmapped together
are independent of each other (each lane is the fork run alone)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta import forking
from rlmeta.dyna import make_dyna
from rlmeta.envs import make
from rlmeta.testbed import TestbedConfig, TestbedParams, make_testbed
from helpers import tiny_config

KS = jnp.array([4, 0, 8], jnp.int32)  # one K per decision of the tiny config's 3 phases
RUN_KEY = 3  # the run every fork test cuts: the unforked run and the run to decision 1


@pytest.fixture(scope="module")
def dyna_and_params():
    env, params = make("mountaincar", "paper-train")
    return make_dyna(env, tiny_config()), params


@pytest.fixture(scope="module")
def unforked(dyna_and_params):
    dyna, params = dyna_and_params
    return jax.jit(dyna.run)(jax.random.PRNGKey(RUN_KEY), params, KS)


@pytest.fixture(scope="module")
def at_decision(dyna_and_params):
    """The run of `RUN_KEY` at decision 1 (its state and stats) and its fork's continuation
    to the end (the other two K: decisions 1 and 2), compiled once alone and once
    vmapped over (branch key, K, evaluation key): every fork test shares them."""
    dyna, params = dyna_and_params
    state, stats = jax.jit(lambda key: forking.run_to_decision(dyna, key, params, KS[:1]))(
        jax.random.PRNGKey(RUN_KEY))

    def continuation(branch_key, rest, eval_key):
        return forking.continue_run(dyna, forking.fork(state, branch_key), rest, eval_key)

    return state, stats, jax.jit(continuation), jax.jit(jax.vmap(continuation))


def test_a_fork_with_the_runs_own_key_is_the_unforked_run(at_decision, unforked):
    """Cut at decision 1 (phases 1-2 before, the rest after), forked with its own key."""
    at, stats, continuation, _ = at_decision
    decision = 1
    final, phase_stats, plan_stats, score = unforked
    state, later_stats, plans, forked_score = continuation(
        at.key, KS[decision:], jax.random.split(jax.random.PRNGKey(RUN_KEY))[1])
    assert int(state.phase) == 3 and int(state.step) == 600
    chex.assert_trees_all_equal(state, final)  # every leaf, bit for bit
    assert np.asarray(forked_score).tobytes() == np.asarray(score).tobytes()
    # The stats of the run to the decision and of its continuation are the run's own.
    chex.assert_trees_all_equal(stats, jax.tree.map(lambda x: x[:decision + 1], phase_stats))
    chex.assert_trees_all_equal(later_stats,
                                jax.tree.map(lambda x: x[decision + 1:], phase_stats))
    chex.assert_trees_all_equal(plans, jax.tree.map(lambda x: x[decision:], plan_stats))


def test_fork_with_the_state_key_is_the_state(dyna_and_params):
    dyna, params = dyna_and_params
    state = dyna.init(jax.random.PRNGKey(0), params)
    chex.assert_trees_all_equal(forking.fork(state, state.key), state)
    with pytest.raises(AssertionError):
        forking.fork(state, jnp.zeros((3,), jnp.uint32))  # not a key's shape


@pytest.fixture(scope="module")
def forks(at_decision):
    """Four forks of the run at decision 1, vmapped: keys 10-13, K 8, 8, 0, 8."""
    _, _, continuation, batched_continuation = at_decision
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(10, 14))
    rests = jnp.stack([jnp.array([8, 8, 0, 8], jnp.int32), jnp.full((4,), KS[2])], axis=1)

    def alone(key, rest):
        return continuation(key, rest, jax.random.fold_in(key, 1))

    def batched(keys):
        return batched_continuation(keys, rests,
                                    jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys))

    return keys, rests, alone, batched, batched(keys)


def test_other_keys_give_other_continuations(forks):
    final, _, _, score = forks[-1]
    # lanes 0, 1 and 3 share K and differ in the key alone
    for a, b in [(0, 1), (0, 3), (1, 3)]:
        assert float(score[a]) != float(score[b]) or not np.array_equal(
            final.agent.params["params"]["Dense_0"]["kernel"][a],
            final.agent.params["params"]["Dense_0"]["kernel"][b])
        assert not np.array_equal(final.real.data[a], final.real.data[b])


def test_vmapped_forks_are_each_the_fork_alone(forks):
    """Lane i of the vmapped forks equals fork i continued by itself (its key and K):
    nothing crosses between lanes, so a lane's neighbours cannot change it."""
    keys, rests, alone, batched, out = forks
    for lane in range(4):
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[lane], out),
                                    alone(keys[lane], rests[lane]), rtol=1e-5, atol=1e-5)
    # Changing lane 0's key leaves lanes 1-3 as they were, bit for bit.
    moved = batched(keys.at[0].set(jax.random.PRNGKey(99)))
    chex.assert_trees_all_equal(jax.tree.map(lambda x: x[1:], moved),
                                jax.tree.map(lambda x: x[1:], out))
    assert not np.array_equal(moved[0].real.data[0], out[0].real.data[0])


def test_the_testbed_forks_the_same_way():
    """Forking is generic over an inner process: the testbed's run, cut at decision 4
    and continued with its own key, is its unforked run; another key changes the score."""
    testbed = make_testbed(TestbedConfig())
    params = TestbedParams()
    ks = jnp.arange(12, dtype=jnp.int32) * 2
    key = jax.random.PRNGKey(5)
    _, _, _, score = testbed.run(key, params, ks)
    state, _ = forking.run_to_decision(testbed, key, params, ks[:4])
    eval_key = jax.random.split(key)[1]
    same = forking.continue_run(testbed, forking.fork(state, state.key), ks[4:], eval_key)[3]
    other = forking.continue_run(testbed, forking.fork(state, jax.random.PRNGKey(6)), ks[4:],
                                 eval_key)[3]
    assert np.asarray(same).tobytes() == np.asarray(score).tobytes()
    assert float(other) != float(score)


def test_continue_run_refuses_no_remaining_decision(dyna_and_params):
    dyna, params = dyna_and_params
    state = dyna.init(jax.random.PRNGKey(0), params)
    with pytest.raises(ValueError, match="at least one K"):
        forking.continue_run(dyna, state, jnp.zeros((0,), jnp.int32), jax.random.PRNGKey(1))

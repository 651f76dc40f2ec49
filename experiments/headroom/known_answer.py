"""The headroom estimators on a process with a known answer: the testbed
(`rlmeta.testbed`), forked as the study forks Dyna-DQN runs (`rlmeta.forking`, the same
key scheme), its exact answers from `rlmeta.testbed.one_step_answers`.

    scores, feats = testbed_forks(config, params, ks, decision=4, choices=(0, 8, 23, 32),
                                  runs=200, replicates=4)
    estimates = analysis.analyse(scores, own, {"paper": feats})
    exact = rlmeta.testbed.one_step_answers(config, params, ks, 4, (0, 8, 23, 32))

tests/test_headroom.py checks that the estimates cover the exact values, and that an
oracle without cross-fitting does not.
"""

from __future__ import annotations

import numpy as np


def testbed_forks(config, params, rollout_lengths, decision: int, choices, runs: int,
                  replicates: int, common_random_numbers: bool = True, seed: int = 0):
    """``(scores [runs, K, R], paper features [runs, 5])``: ``runs`` testbed runs of the
    schedule ``rollout_lengths`` to ``decision`` (0-based), each forked into every K of
    ``choices`` with ``replicates`` continuation keys (shared over K with common random
    numbers), continued under the schedule and scored."""
    import jax
    import jax.numpy as jnp

    from experiments.headroom.study import _BRANCH_SALT, branch_score, fork_key
    from rlmeta import forking
    from rlmeta.meta import features
    from rlmeta.testbed import make_testbed

    testbed = make_testbed(config)
    ks = jnp.asarray(rollout_lengths, jnp.int32)
    root = jax.random.PRNGKey(seed)
    run_keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(runs))
    base, stats = jax.jit(jax.vmap(
        lambda key: forking.run_to_decision(testbed, key, params, ks[:decision])))(run_keys)
    last = jax.tree.map(lambda x: x[:, -1], stats)
    k_before = ks[decision - 1] if decision > 0 else 0
    feats = jax.vmap(lambda s: features(s, k_before, config.total_steps,
                                        config.episode_limit, config.max_rollout_length))(last)
    branch_root = jax.random.fold_in(jax.random.fold_in(root, _BRANCH_SALT), decision)
    choice = jnp.asarray(choices, jnp.int32)

    def branch(i, j, r):
        key = fork_key(branch_root, i, j, r, common_random_numbers)
        state = jax.tree.map(lambda x: x[i], base)
        return branch_score(testbed, state, choice[j], ks[decision + 1:], key)

    i, j, r = np.meshgrid(np.arange(runs), np.arange(len(choices)), np.arange(replicates),
                          indexing="ij")
    scores = jax.jit(jax.vmap(branch))(jnp.asarray(i.ravel()), jnp.asarray(j.ravel()),
                                       jnp.asarray(r.ravel()))
    return (np.asarray(scores, np.float64).reshape(runs, len(choices), replicates),
            np.asarray(feats, np.float64))

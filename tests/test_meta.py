"""The meta-level MDP against hand-worked cases, and one batch of meta-training."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta.dyna import DIAGNOSTIC_FIELDS, PhaseStats, make_dyna
from helpers import tiny_config
from rlmeta.envs import make
from rlmeta.meta import DOWN, NOOP, UP, MetaConfig, apply_action, features, make_meta_trainer
from rlmeta.model import ModelConfig


@pytest.mark.parametrize("k, want", [(0, 1), (1, 2), (2, 3), (27, 32), (32, 32), (16, 24)])
def test_up(k, want):
    assert int(apply_action(k, UP, 32)) == want


@pytest.mark.parametrize("k, want", [(0, 0), (1, 0), (3, 1), (32, 16), (5, 2)])
def test_down(k, want):
    assert int(apply_action(k, DOWN, 32)) == want


def test_noop_and_batched():
    ks = jnp.array([0, 1, 3, 27, 32])
    np.testing.assert_array_equal(apply_action(ks, NOOP, 32), ks)
    np.testing.assert_array_equal(apply_action(ks, jnp.array([UP, DOWN, DOWN, UP, NOOP]), 32),
                                  [1, 0, 1, 32, 32])
    # UP stops at the cap it is given (a lowered cap: 16).
    np.testing.assert_array_equal(apply_action(jnp.array([11, 16]), UP, 16), [16, 16])


def _stats(step, j, ret_err, len_err):
    z = jnp.zeros(())
    return PhaseStats(step=jnp.int32(step), num_episodes=z, mean_return=jnp.float32(j),
                      mean_length=z, return_error=jnp.float32(ret_err),
                      length_error=jnp.float32(len_err), eval_return=z, model_epochs=z,
                      model_validation_loss=z, real_updates=z, finite=jnp.bool_(True),
                      **{f: jnp.float32(jnp.nan) for f in DIAGNOSTIC_FIELDS})


def test_features_normalised():
    f = features(_stats(30_000, -150.0, -20.0, 10.0), 16, 150_000, 200, 32)
    np.testing.assert_allclose(f, [0.8, 0.5, -0.75, -0.1, 0.05], rtol=1e-6)
    f = features(_stats(30_000, -150.0, -20.0, 10.0), 16, 150_000, 200, 64)  # another cap
    np.testing.assert_allclose(f[1], 0.25)


@pytest.fixture(scope="module")
def one_batch():
    env, params = make("mountaincar", "paper-train")
    config = tiny_config(model=ModelConfig(max_epochs=2))
    dyna = make_dyna(env, config)
    trainer = make_meta_trainer(dyna, MetaConfig(batch_size=3, target_copy_episodes=2),
                                params.max_steps_in_episode)
    meta = trainer.init(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    play = jax.jit(trainer.play)
    new_meta, episodes = play(meta, keys, params, 0.5, True)
    return trainer, meta, new_meta, episodes, play, keys, params


def test_frozen_play_does_not_learn(one_batch):
    """learn_flag False (traced: the same compiled program) leaves the agent and replay
    untouched and only counts episodes; greedy play is deterministic."""
    _, _, trained, _, play, keys, params = one_batch
    frozen, ep = play(trained, keys, params, 0.0, False)
    chex.assert_trees_all_equal(frozen.agent, trained.agent)
    chex.assert_trees_all_equal(frozen.replay, trained.replay)
    assert int(frozen.episodes) == int(trained.episodes) + 3
    _, again = play(trained, keys, params, 0.0, False)
    np.testing.assert_array_equal(ep.score, again.score)
    assert play._cache_size() == 1  # one compilation serves learning and frozen play


def test_meta_return_telescopes(one_batch):
    """Sum of meta-rewards = final score - J_1, for every meta-episode."""
    ep = one_batch[3]
    np.testing.assert_allclose(ep.rewards.sum(1), ep.score - ep.stats.mean_return[:, 0], atol=1e-4)


def test_meta_batch_bookkeeping(one_batch):
    trainer, meta, new_meta, ep = one_batch[:4]
    d = 3  # decisions
    assert int(new_meta.episodes) == 3
    assert int(new_meta.replay.size) == 3 * d
    assert int(new_meta.agent.num_updates) == 3 * d * trainer.config.updates_per_transition
    # K follows the chosen actions from K = 0.
    k = np.zeros(3, int)
    for i in range(d):
        k = np.asarray(apply_action(k, ep.actions[:, i], 32))
        np.testing.assert_array_equal(ep.rollout_lengths[:, i], k)
    # Decision i's planning used decision i's K (a model exists after every phase).
    np.testing.assert_array_equal(ep.plans.rollout_length, ep.rollout_lengths)
    np.testing.assert_array_equal(ep.plans.synthetic_updates,
                                  np.where(ep.rollout_lengths > 0, 200, 0))
    # 3 episodes crossed a multiple of 2: target copied.
    jax.tree.map(np.testing.assert_array_equal, new_meta.agent.target_params, new_meta.agent.params)

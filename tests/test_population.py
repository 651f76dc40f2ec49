"""A population of metareasoners as one program (`rlmeta.meta.make_population`): member s
starts as the metareasoner that seed + s initialises alone; vmapped members drift by
rounding only; an ensemble acts on its members' mean Q-values. The study's population
(``--meta.population``, bit-identical members, resume, status, probe) is in
tests/test_population_cli.py."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import leaves_equal, tiny_config
from rlmeta.dyna import make_dyna
from rlmeta.envs import make
from rlmeta.meta import (MetaConfig, ensemble_state, make_meta_trainer, make_population, member,
                         population_keys)
from rlmeta.model import ModelConfig
from rlmeta.parallel import batch_mesh

SEED, MEMBERS = 5, 2


@pytest.fixture(scope="module")
def trainers():
    env, params = make("mountaincar", "paper-train")
    dyna = make_dyna(env, tiny_config(model=ModelConfig(max_epochs=2)))
    config = MetaConfig(batch_size=2, target_copy_episodes=2, epsilon_decay_begin=1,
                        epsilon_decay_episodes=2, updates_per_transition=2)
    # Each member's two runs split over two devices, as a study's batch is.
    trainer = make_meta_trainer(dyna, config, params.max_steps_in_episode, batch_mesh(2))
    ensemble = make_meta_trainer(dyna, config, params.max_steps_in_episode, batch_mesh(2),
                                 ensemble=True)
    # One compile of each play for every test here (jit per function object).
    return trainer, params, ensemble, jax.jit(trainer.play), jax.jit(ensemble.play)


def _batch_keys(j):
    return jnp.stack([jax.random.split(jax.random.fold_in(jax.random.PRNGKey(SEED + s), j), 2)
                      for s in range(MEMBERS)])


def _max_difference(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_members_start_as_their_lone_metareasoners(trainers):
    trainer = trainers[0]
    members = make_population(trainer).init(population_keys(SEED, MEMBERS))
    for s in range(MEMBERS):
        assert leaves_equal(member(members, s), trainer.init(jax.random.PRNGKey(SEED + s)))
    assert not leaves_equal(member(members, 0).agent, member(members, 1).agent)


def test_vmapped_members_drift_only_by_rounding(trainers):
    """members_in_parallel 2 vmaps the members (an accelerator's width): XLA batches the
    arithmetic otherwise, so the first batch agrees up to float rounding, not bit for
    bit (the drift is measured in docs/findings.md)."""
    trainer, params, _, play, _ = trainers
    population = make_population(trainer, members_in_parallel=2)
    meta = population.init(population_keys(SEED, MEMBERS))
    epsilon = float(trainer.config.epsilon(0))
    meta, episodes = jax.jit(population.play)(meta, _batch_keys(0), params, epsilon, True)
    for s in range(MEMBERS):
        once, played = play(trainer.init(jax.random.PRNGKey(SEED + s)),
                                             _batch_keys(0)[s], params, epsilon, True)
        assert _max_difference(member(meta, s).agent.params, once.agent.params) < 1e-4
        np.testing.assert_allclose(member(episodes, s).score, played.score, atol=1e-3)


def test_an_ensemble_acts_on_its_members_mean_q_values(trainers):
    """`ensemble_state` of one metareasoner twice plays its greedy meta-actions;
    of two, each action is the argmax of the members' mean Q-values; it learns nothing."""
    trainer, params, ensemble, play, play_ensemble = trainers
    trained = [play(trainer.init(jax.random.PRNGKey(SEED + s)), _batch_keys(0)[s], params,
                    0.5, True)[0] for s in range(MEMBERS)]
    keys = _batch_keys(1)[0]
    greedy = play(trained[0], keys, params, 0.0, False)[1]
    state = ensemble_state([trained[0], trained[0]])  # two members: one compile for both
    after, played = play_ensemble(state, keys, params, 0.0, True)
    np.testing.assert_array_equal(played.actions, greedy.actions)
    assert leaves_equal(after.agent, state.agent) and leaves_equal(after.replay, state.replay)
    both = ensemble_state(trained)
    features = jax.random.uniform(jax.random.PRNGKey(7), (64, 5))
    mean_q = sum(trainer_q(trainer, m.agent.params, features) for m in trained) / 2
    chosen = np.asarray(ensemble.greedy_rollout_lengths(both.agent.params, features))
    np.testing.assert_array_equal(chosen, np.argmax(mean_q, axis=-1))
    alone = [np.asarray(trainer.greedy_rollout_lengths(m.agent.params, features))
             for m in trained]
    assert not np.array_equal(alone[0], alone[1])  # the members disagree somewhere
    with pytest.raises(ValueError, match="at least one member"):
        ensemble_state([])


def trainer_q(trainer, params, features):
    """A metareasoner's Q-values of ``features`` (its network, applied directly)."""
    from rlmeta.dqn import make_dqn

    return np.asarray(make_dqn(trainer.config.dqn, features.shape[-1], 3).q_values(
        params, features))


def test_population_play_refuses_a_bad_width(trainers):
    with pytest.raises(ValueError, match="members_in_parallel"):
        make_population(trainers[0], members_in_parallel=0)

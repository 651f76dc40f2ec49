"""The metareasoner's options beyond the paper: exploring starts, per-run env
params (domain randomisation) and the model-error meta-state; against hand-worked cases,
the paper's trainer, and themselves (determinism, vmap-invariance)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import tiny_config
from rlmeta.dyna import DIAGNOSTIC_FIELDS, PhaseStats, make_dyna
from rlmeta.envs import make, perturb, randomise
from rlmeta.envs.randomisation import has_distribution, ranges
from rlmeta.meta import (NUM_ERROR_FEATURES, NUM_FEATURES, MetaConfig, apply_action,
                         error_features, make_meta_trainer, num_features, up_ladder)
from rlmeta.model import ModelConfig


def test_up_ladder():
    assert up_ladder(32) == (0, 1, 2, 3, 5, 8, 12, 18, 27, 32)
    assert up_ladder(16) == (0, 1, 2, 3, 5, 8, 12, 16)
    assert up_ladder(0) == (0,)
    # Each rung is one UP from the one before.
    ladder = up_ladder(32)
    for a, b in zip(ladder, ladder[1:]):
        assert int(apply_action(a, 0, 32)) == b


def _stats(kstep, recall):
    z = jnp.zeros(())
    diag = {f: jnp.float32(jnp.nan) for f in DIAGNOSTIC_FIELDS}
    diag.update({f"kstep_state_error_{h}": jnp.float32(e)
                 for h, e in zip((1, 2, 4, 8, 16, 32), kstep)})
    diag["terminal_recall"] = jnp.float32(recall)
    return PhaseStats(step=jnp.int32(0), num_episodes=z, mean_return=z, mean_length=z,
                      return_error=z, length_error=z, eval_return=z, model_epochs=z,
                      model_validation_loss=z, real_updates=z, finite=jnp.bool_(True),
                      **diag)


@pytest.mark.parametrize("k, at_k", [
    (0, 0.0),                       # no rollouts: no rollout error
    (1, 0.1), (8, 0.4), (32, 3.0),  # on a horizon: that horizon's error
    (6, 0.3 + (0.4 - 0.3) * (np.log2(6) - 2)),  # between 4 and 8, linear in log2 K
    (12, 0.4 + (0.8 - 0.4) * (np.log2(12) - 3)),
])
def test_error_features(k, at_k):
    kstep = (0.1, 0.2, 0.3, 0.4, 0.8, 3.0)
    f = np.asarray(error_features(_stats(kstep, 0.75), k))
    squash = lambda e: e / (1 + e)
    np.testing.assert_allclose(f, [squash(at_k), squash(0.1), squash(0.4), squash(3.0), 0.75],
                               rtol=1e-5, atol=1e-7)
    assert f.shape == (NUM_ERROR_FEATURES,)


def test_error_features_undefined_values_are_zero():
    """NaN (no sequence that long, no terminal among the rows) becomes 0; a huge error
    stays below 1."""
    f = np.asarray(error_features(_stats((0.1, 0.2, 0.3, 0.4, np.nan, np.nan), np.nan), 32))
    np.testing.assert_allclose(f, [0.0, 0.1 / 1.1, 0.4 / 1.4, 0.0, 0.0], rtol=1e-5)
    f = np.asarray(error_features(_stats((1e9,) * 6, 1.0), 16))
    assert np.all(np.isfinite(f)) and np.all(f <= 1.0) and f[0] > 0.99


def test_num_features():
    assert num_features(MetaConfig()) == NUM_FEATURES == 5
    assert num_features(MetaConfig(model_error_features=True)) == 10


@pytest.mark.parametrize("name, value", [("exploring_starts", 2), ("domain_randomisation", "yes"),
                                         ("model_error_features", None)])
def test_options_are_bools(name, value):
    with pytest.raises(ValueError, match=f"meta.{name}"):
        MetaConfig(**{name: value})


# ---- domain randomisation ---------------------------------------------------------------

@pytest.mark.parametrize("name", ["acrobot", "mountaincar"])
def test_randomise_draws_within_declared_ranges(name):
    _, params = make(name, "paper-train")
    batch = randomise(name, params, jax.random.PRNGKey(0), 256)
    declared = ranges(name, params)
    assert declared  # every one of our envs declares a distribution
    for field, (low, high) in declared.items():
        x = np.asarray(getattr(batch, field))
        assert x.shape == (256,) and np.all((x >= low) & (x < high)), field
        assert x.std() > 0.2 * (high - low) / np.sqrt(12), field  # spread, not a constant
    # Every other leaf is the base value, broadcast.
    for field in params.__dataclass_fields__:
        if field not in declared and params.__dataclass_fields__[field].metadata.get(
                "pytree_node", True):
            x = np.asarray(getattr(batch, field))
            np.testing.assert_array_equal(x, np.full_like(x, getattr(params, field)))
    # Deterministic in the key, different across keys; fields draw independently.
    again = randomise(name, params, jax.random.PRNGKey(0), 256)
    other = randomise(name, params, jax.random.PRNGKey(1), 256)
    chex.assert_trees_all_equal(batch, again)
    first = sorted(declared)[0]
    assert not np.array_equal(getattr(batch, first), getattr(other, first))
    if len(declared) > 1:
        a, b = (np.asarray(getattr(batch, f)) for f in sorted(declared)[:2])
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.25


def test_acrobot_ranges_are_25_percent_about_the_base():
    _, params = make("acrobot", "paper-train")
    r = ranges("acrobot", params)
    assert r["gravity"] == pytest.approx((0.75 * 9.8, 1.25 * 9.8))
    assert set(r) == {"gravity", "link_length_1", "link_length_2", "link_mass_1",
                      "link_mass_2", "link_moi"}


def test_randomise_refuses_an_env_without_a_distribution():
    assert not has_distribution("gymnax:CartPole-v1")
    _, params = make("acrobot", "paper-train")
    with pytest.raises(ValueError, match="declares no domain-randomisation"):
        ranges("gymnax:CartPole-v1", params)


# ---- the trainer with the options -------------------------------------------------------

@pytest.fixture(scope="module")
def setup():
    # MountainCar: its step compiles far smaller than Acrobot's RK4 sub-steps.
    env, params = make("mountaincar", "paper-train")
    dyna = make_dyna(env, tiny_config(model=ModelConfig(max_epochs=2)))
    config = MetaConfig(batch_size=4, target_copy_episodes=2, updates_per_transition=2,
                        replay_capacity=64, exploring_starts=True, model_error_features=True,
                        domain_randomisation=True)
    trainer = make_meta_trainer(dyna, config, params.max_steps_in_episode)
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    batch = randomise("mountaincar", params, jax.random.PRNGKey(2), 4)
    play = jax.jit(trainer.play_per_run_params)
    meta = trainer.init(jax.random.PRNGKey(0))
    trained, episodes = play(meta, keys, batch, 0.5, True)
    return dyna, trainer, play, meta, trained, episodes, keys, batch, params


def test_exploring_starts_in_training_only(setup):
    """Training meta-episodes start on the UP ladder (the first decision's K feature),
    not all at 0; frozen play starts at 0, so its first K is 0 or 1."""
    _, trainer, play, _, trained, episodes, keys, batch, _ = setup
    d = 3  # decisions of tiny_config
    first_obs = np.asarray(trained.replay.data[:4, :num_features(trainer.config)])
    start = np.rint(first_obs[:, 1] * 32).astype(int)  # feature 1 is K / cap
    assert set(start) <= set(up_ladder(32)) and np.any(start > 0)
    k = start
    for i in range(d):
        k = np.asarray(apply_action(k, episodes.actions[:, i], 32))
        np.testing.assert_array_equal(episodes.rollout_lengths[:, i], k)
    _, frozen = play(trained, keys, batch, 0.0, False)
    assert set(np.asarray(frozen.rollout_lengths[:, 0])) <= {0, 1}


def test_model_error_meta_state(setup):
    """The replay holds 10-feature meta-states: the paper's 5, then the error features,
    finite and in [0, 1]."""
    _, trainer, _, _, trained, _, _, _, _ = setup
    size = num_features(trainer.config)
    assert size == 10
    rows = np.asarray(trained.replay.data[:int(trained.replay.size)])
    obs = rows[:, :size]
    assert np.all(np.isfinite(obs))
    assert np.all((obs[:, NUM_FEATURES:] >= 0) & (obs[:, NUM_FEATURES:] <= 1))
    assert np.any(obs[:, NUM_FEATURES + 1] > 0)  # the one-step error of a trained model


def test_per_run_params_are_used_and_deterministic(setup):
    """Each run trains on its own params (state.env_params), the same inputs give the
    same bits, and run i of the batch does not depend on where it sits in the batch
    (vmap-invariance)."""
    _, _, play, meta, trained, episodes, keys, batch, _ = setup
    again = play(meta, keys, batch, 0.5, True)[1]
    chex.assert_trees_all_equal(again, episodes)
    _, frozen = play(trained, keys, batch, 0.0, False)
    # The batch in reverse order (the same compiled program): each run is what it was.
    reverse = lambda tree: jax.tree.map(lambda x: x[::-1], tree)
    _, reversed_ = play(trained, keys[::-1], reverse(batch), 0.0, False)
    np.testing.assert_allclose(reversed_.score[::-1], frozen.score, rtol=1e-5)
    np.testing.assert_allclose(reversed_.stats.mean_return[::-1], frozen.stats.mean_return,
                               rtol=1e-5)
    # Run i's params are its own: four runs of one seed on four physics differ (on one
    # physics they would be one run four times).
    same_seed = jnp.stack([keys[0]] * 4)
    _, physics = play(trained, same_seed, batch, 0.0, False)
    losses = np.asarray(physics.stats.model_validation_loss)
    assert len({tuple(row) for row in losses.tolist()}) == 4


def test_per_run_params_equal_shared_params_when_all_alike(setup):
    """`play` and `play_per_run_params` share every step but how the runs are started
    (`Dyna.init` vmapped with the params shared or per run): on B copies of one params
    object the started runs are the same, bit for bit, so the two plays are."""
    dyna, trainer, play, _, trained, _, keys, _, params = setup
    shared = jax.vmap(dyna.init, in_axes=(0, None))(keys, params)
    per_run = jax.vmap(dyna.init, in_axes=(0, 0))(keys, perturb(params, 4))
    chex.assert_trees_all_equal(shared, per_run)
    with pytest.raises(AssertionError):  # a batch of the wrong size
        trainer.play_per_run_params(trained, keys, perturb(params, 3), 0.5, False)


# ---- the options in a study's config -----------------------------------------------------

def test_study_refuses_options_the_env_or_config_cannot_take():
    """Checked with the config, before anything runs: domain randomisation needs an env
    with a declared distribution, the error features need the diagnostics."""
    import dataclasses

    from experiments.study.presets import preset_config

    base = preset_config("gymnax:CartPole-v1", "smoke")
    with pytest.raises(ValueError, match="meta.domain_randomisation: gymnax:CartPole-v1"):
        dataclasses.replace(base, meta=dataclasses.replace(base.meta,
                                                           domain_randomisation=True))
    ours = preset_config("acrobot", "smoke")
    dataclasses.replace(ours, meta=dataclasses.replace(ours.meta, domain_randomisation=True))
    with pytest.raises(ValueError, match="meta.model_error_features needs the model diag"):
        dataclasses.replace(ours, dyna=dataclasses.replace(ours.dyna, diagnostics=False),
                            meta=dataclasses.replace(ours.meta, model_error_features=True))

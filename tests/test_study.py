"""The study's handling of a diverged run: one-line error naming the run and phase,
exit 3, and the checkpoint of the last good batch intact (`experiments.study.stages`)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from experiments import run
from experiments.study import checkpoint, stages


@struct.dataclass
class _FakeMeta:
    episodes: jnp.ndarray


@struct.dataclass
class _FakeStats:
    mean_return: jnp.ndarray
    finite: jnp.ndarray


@struct.dataclass
class _FakePlans:
    rollout_length: jnp.ndarray


@struct.dataclass
class _FakeEpisodes:
    score: jnp.ndarray
    rollout_lengths: jnp.ndarray
    actions: jnp.ndarray
    rewards: jnp.ndarray
    stats: _FakeStats
    plans: _FakePlans


class _FakeTrainer:
    """Plays meta-batches of B runs and D decisions in no time; from batch
    ``diverge_at`` on, run 1 diverges in its phase 3 (``finite`` off there)."""

    def __init__(self, batch_size, decisions, diverge_at):
        self.b, self.d, self.diverge_at = batch_size, decisions, diverge_at

    def init(self, key):
        return _FakeMeta(episodes=jnp.int32(0))

    def play(self, meta, keys, params, epsilon, learn):
        b, d = self.b, self.d
        batch = meta.episodes // b
        finite = jnp.ones((b, d), bool)
        finite = finite.at[1, 2].set(batch < self.diverge_at)
        zeros = jnp.zeros((b, d))
        episodes = _FakeEpisodes(score=jnp.full((b,), -100.0), rollout_lengths=zeros.astype(int),
                                 actions=zeros.astype(int), rewards=zeros,
                                 stats=_FakeStats(mean_return=zeros, finite=finite),
                                 plans=_FakePlans(rollout_length=zeros.astype(int)))
        return _FakeMeta(episodes=meta.episodes + b), episodes


def test_diverged_batch_stops_the_study_and_keeps_the_last_good_checkpoint(
        tmp_path, monkeypatch, capsys):
    out = str(tmp_path / "study")
    config = run.parse(["--env", "mountaincar", "--preset", "smoke", "--out", out,
                        "--meta-episodes", "6", "--meta.replay-capacity", "18",
                        "--no-progress"])
    trainer = _FakeTrainer(config.meta.batch_size, config.dyna.num_phases, diverge_at=1)
    monkeypatch.setattr(stages, "_setup",
                        lambda *a: (None, None, None, trainer, None, trainer.play))
    code = run.main(["--env", "mountaincar", "--preset", "smoke", "--out", out,
                     "--meta-episodes", "6", "--meta.replay-capacity", "18", "--no-progress",
                     "--stage", "train"])
    err = capsys.readouterr().err.strip()
    assert code == 3
    assert err == ("error: meta-training batch 2: run 1 diverged in phase 3 (a non-finite "
                   "loss, parameter or statistic); nothing of this batch was saved")
    saved = checkpoint.load(os.path.join(out, stages.TRAIN_CKPT))
    assert int(saved["next_batch"]) == 1  # the good first batch, not the diverged second
    assert np.asarray(saved["records"]["score"]).shape == (config.meta.batch_size,)
    assert not [f for f in os.listdir(os.path.join(out, "train")) if ".tmp-" in f]




class _RandomisedFakeTrainer(_FakeTrainer):
    """`_FakeTrainer` that also plays each run on its own env params, scoring run i with
    its params' gravity (so the records show which params each run was given)."""

    def play_per_run_params(self, meta, keys, params, epsilon, learn):
        meta, episodes = self.play(meta, keys, params, epsilon, learn)
        return meta, episodes.replace(score=params.gravity)


def test_domain_randomised_training_draws_each_batch_params_from_its_own_stream(
        tmp_path, monkeypatch):
    """Batch j's runs play on `randomise(env, paper-train, fold_in(PRNGKey(seed +
    RANDOMISATION_SEED_OFFSET), j), B)`; the records keep each run's randomised fields, and
    a resumed training draws the same params for the same batch."""
    from rlmeta.envs import make, randomise
    from rlmeta.envs.randomisation import ranges

    _, params = make("mountaincar", "paper-train")
    args = ["--env", "mountaincar", "--preset", "smoke", "--meta-episodes", "6",
            "--meta.replay-capacity", "18", "--meta.domain-randomisation", "--seed", "5",
            "--no-progress", "--stage", "train"]
    config = run.parse([*args, "--out", str(tmp_path / "x")])
    b = config.meta.batch_size
    trainers = {}

    def setup(*a):
        trainer = trainers["now"]
        return None, params, None, trainer, None, trainer.play

    monkeypatch.setattr(stages, "_setup", setup)
    whole, resumed = str(tmp_path / "whole"), str(tmp_path / "resumed")
    trainers["now"] = _RandomisedFakeTrainer(b, config.dyna.num_phases, diverge_at=99)
    assert run.main([*args, "--out", whole]) == 0
    # Stopped after its first batch (the second diverges), then resumed.
    trainers["now"] = _RandomisedFakeTrainer(b, config.dyna.num_phases, diverge_at=1)
    assert run.main([*args, "--out", resumed]) == 3
    assert int(checkpoint.load(os.path.join(resumed, stages.TRAIN_CKPT))["next_batch"]) == 1
    trainers["now"] = _RandomisedFakeTrainer(b, config.dyna.num_phases, diverge_at=99)
    assert run.main([*args, "--out", resumed]) == 0

    records = checkpoint.load(os.path.join(whole, stages.TRAIN_CKPT))["records"]
    root = jax.random.PRNGKey(5 + stages.RANDOMISATION_SEED_OFFSET)
    expected = [randomise("mountaincar", params, jax.random.fold_in(root, j), b)
                for j in range(config.meta_episodes // b)]
    for name in ranges("mountaincar", params):
        got = np.asarray(records[f"env_params.{name}"])
        want = np.concatenate([np.asarray(getattr(e, name)) for e in expected])
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.asarray(records["score"]),
                                  np.asarray(records["env_params.gravity"]))
    assert len(np.unique(np.asarray(records["env_params.gravity"]))) == 6  # fresh per run
    again = checkpoint.load(os.path.join(resumed, stages.TRAIN_CKPT))["records"]
    assert sorted(again) == sorted(records)
    for name in records:
        np.testing.assert_array_equal(np.asarray(again[name]), np.asarray(records[name]))

"""The study's handling of a diverged run: one-line error naming the run and phase,
exit 3, and the checkpoint of the last good batch intact (`experiments.study`)."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from experiments import checkpoint, run, study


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
    monkeypatch.setattr(study, "_setup",
                        lambda *a: (None, None, None, trainer, None, trainer.play))
    code = run.main(["--env", "mountaincar", "--preset", "smoke", "--out", out,
                     "--meta-episodes", "6", "--meta.replay-capacity", "18", "--no-progress",
                     "--stage", "train"])
    err = capsys.readouterr().err.strip()
    assert code == 3
    assert err == ("error: meta-training batch 2: run 1 diverged in phase 3 (a non-finite "
                   "loss, parameter or statistic); nothing of this batch was saved")
    saved = checkpoint.load(os.path.join(out, study.TRAIN_CKPT))
    assert int(saved["next_batch"]) == 1  # the good first batch, not the diverged second
    assert np.asarray(saved["records"]["score"]).shape == (config.meta.batch_size,)
    assert not [f for f in os.listdir(os.path.join(out, "train")) if ".tmp-" in f]


def test_check_finite_names_the_first_bad_run_and_phase():
    ok = {"stats.finite": np.ones((3, 4), bool), "score": np.zeros(3)}
    study.check_finite(ok, "x")
    bad = dict(ok, **{"stats.finite": np.ones((3, 4), bool)})
    bad["stats.finite"][2, 0] = False
    with pytest.raises(study.DivergedError, match="x: run 2 diverged in phase 1"):
        study.check_finite(bad, "x")
    with pytest.raises(study.DivergedError, match="run 1 has a non-finite final score"):
        study.check_finite(dict(ok, score=np.array([0.0, np.nan, 0.0])), "x")

"""A population of metareasoners as one program (`rlmeta.meta.make_population`, the
study's ``--meta.population``): member s is the metareasoner that seed + s trains alone,
bit for bit at the studies' compiles (XLA's default optimisation; the test session's
unoptimised compiles differ in the last bits, so the study tests run the CLI at the
defaults); vmapped members drift by rounding only; a population's training resumes
exactly and falls back one batch; status shows each member."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import checkpoint, run, study
from helpers import REPO, cli, flip_byte, snapshot, tiny_config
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
    return trainer, params, ensemble


def _batch_keys(j):
    return jnp.stack([jax.random.split(jax.random.fold_in(jax.random.PRNGKey(SEED + s), j), 2)
                      for s in range(MEMBERS)])


def _leaves_equal(a, b) -> bool:
    """Every leaf equal, bit for bit (NaN where the other has NaN)."""
    return all(np.array_equal(np.asarray(x), np.asarray(y),
                              equal_nan=np.issubdtype(np.asarray(x).dtype, np.inexact))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def _max_difference(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))


def test_members_start_as_their_lone_metareasoners(trainers):
    trainer, _, _ = trainers
    members = make_population(trainer).init(population_keys(SEED, MEMBERS))
    for s in range(MEMBERS):
        assert _leaves_equal(member(members, s), trainer.init(jax.random.PRNGKey(SEED + s)))
    assert not _leaves_equal(member(members, 0).agent, member(members, 1).agent)


def test_vmapped_members_drift_only_by_rounding(trainers):
    """members_in_parallel 2 vmaps the members (an accelerator's width): XLA batches the
    arithmetic otherwise, so the first batch agrees up to float rounding, not bit for
    bit (the drift is measured in docs/findings.md)."""
    trainer, params, _ = trainers
    population = make_population(trainer, members_in_parallel=2)
    meta = population.init(population_keys(SEED, MEMBERS))
    epsilon = float(trainer.config.epsilon(0))
    meta, episodes = jax.jit(population.play)(meta, _batch_keys(0), params, epsilon, True)
    for s in range(MEMBERS):
        once, played = jax.jit(trainer.play)(trainer.init(jax.random.PRNGKey(SEED + s)),
                                             _batch_keys(0)[s], params, epsilon, True)
        assert _max_difference(member(meta, s).agent.params, once.agent.params) < 1e-4
        np.testing.assert_allclose(member(episodes, s).score, played.score, atol=1e-3)


def test_an_ensemble_acts_on_its_members_mean_q_values(trainers):
    """`ensemble_state` of one metareasoner, or of it twice, plays its greedy meta-actions;
    of two, each action is the argmax of the members' mean Q-values; it learns nothing."""
    trainer, params, ensemble = trainers
    play, play_ensemble = jax.jit(trainer.play), jax.jit(ensemble.play)
    trained = [play(trainer.init(jax.random.PRNGKey(SEED + s)), _batch_keys(0)[s], params,
                    0.5, True)[0] for s in range(MEMBERS)]
    keys = _batch_keys(1)[0]
    greedy = play(trained[0], keys, params, 0.0, False)[1]
    for members in ([trained[0]], [trained[0], trained[0]]):
        state = ensemble_state(members)
        after, played = play_ensemble(state, keys, params, 0.0, True)
        np.testing.assert_array_equal(played.actions, greedy.actions)
        assert _leaves_equal(after.agent, state.agent) and _leaves_equal(after.replay,
                                                                          state.replay)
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


# The study: the smoke preset on MountainCar (its step compiles far smaller than
# Acrobot's RK4 sub-steps), meta-training only, as the CLI runs it: two CPU devices and
# XLA's default optimisation (the studies' compiles).
ARGS = ["--env", "mountaincar", "--preset", "smoke", "--no-progress", "--stage", "train"]
POPULATION = [*ARGS, "--seed", "3", "--meta.population", "2"]


@pytest.fixture(scope="module")
def optimised_env(run_env):
    return {**run_env, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}


@pytest.fixture(scope="module")
def studies(optimised_env, tmp_path_factory):
    """A population of seeds 3 and 4, and each seed trained alone."""
    root = tmp_path_factory.mktemp("population")
    dirs = {"population": str(root / "population"), 3: str(root / "seed3"),
            4: str(root / "seed4")}
    for args, out in ((POPULATION, dirs["population"]),
                      ([*ARGS, "--seed", "3"], dirs[3]), ([*ARGS, "--seed", "4"], dirs[4])):
        result = cli([*args, "--out", out], optimised_env, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
    return dirs


def _train_checkpoint(directory):
    return checkpoint.load(os.path.join(directory, study.TRAIN_CKPT), readonly=True)


def test_study_members_equal_lone_studies(studies):
    """The study's member s (run keys, init key) is the study of seed s, bit for bit:
    its metareasoner and every training record."""
    saved = _train_checkpoint(studies["population"])
    for index, seed in enumerate((3, 4)):
        alone = _train_checkpoint(studies[seed])
        assert _leaves_equal(jax.tree.map(lambda x: x[index], saved["meta"]), alone["meta"])
        records = saved["records"][study.member_name(seed)]
        assert sorted(records) == sorted(alone["records"])
        for name in records:
            np.testing.assert_array_equal(records[name], alone["records"][name])


def test_population_resumes_exactly_and_falls_back_one_batch(studies, optimised_env,
                                                             tmp_path):
    """Stopped after batch 1 (its checkpoint is the finished one's previous generation),
    the command resumes to the same bytes; with the latest checkpoint damaged it falls
    back to the previous one (one warning line) and redoes one batch, to the same bytes."""
    finished = snapshot(studies["population"])
    for case in ("stopped", "damaged"):
        out = str(tmp_path / case)
        shutil.copytree(studies["population"], out)
        latest = os.path.join(out, study.TRAIN_CKPT)
        if case == "stopped":
            shutil.copy(checkpoint.prev_path(latest), latest)
            os.remove(checkpoint.prev_path(latest))
            assert int(checkpoint.load(latest)["next_batch"]) == 1
        else:
            flip_byte(latest)
        result = cli([*POPULATION, "--out", out], optimised_env, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        assert "meta-batch 2/2" in result.stdout and "meta-batch 1/2" not in result.stdout
        warnings = [line for line in result.stderr.splitlines()
                    if line.startswith("warning:")]
        assert len(warnings) == (case == "damaged"), result.stderr
        after = snapshot(out)
        for name, data in finished.items():  # a damaged file is kept beside them
            assert after[name] == data, (case, name)


def test_status_shows_each_member(studies):
    text = study.status(studies["population"])
    assert "train: 2/2 meta-batches (4 of 4 meta-episodes), a population of 2 (seeds 3-4)" \
        in text
    for seed in (3, 4):
        assert f"  member seed-{seed}: mean score per 100 meta-episodes" in text
        assert f"  member seed-{seed}: mean K per 100 meta-episodes" in text


def test_probe_scores_each_member_and_their_ensemble(studies, optimised_env, tmp_path):
    """The probe reads a population study as one row per member, each member scoring
    exactly as its seed's lone study; --ensemble adds the members acting as one, and
    config.json records each row's seed and member."""
    out = str(tmp_path / "probe")
    result = subprocess.run(
        [sys.executable, "-m", "tools.meta_probe", studies["population"], studies[3],
         "--ensemble", "both", studies[3], studies[4], "--baselines", "K=0",
         "--runs", "2", "--batch-size", "2", "--out", out, "--no-progress"],
        cwd=REPO, env=optimised_env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    with open(os.path.join(out, "probe.json")) as f:
        scores = json.load(f)["scores"]
    assert set(scores) == {"META population/seed-3", "META population/seed-4",
                           "META seed3", "META both", "K=0"}
    assert scores["META population/seed-3"] == scores["META seed3"]
    with open(os.path.join(out, "config.json")) as f:
        rows = json.load(f)["rows"]
    member_row = rows["META population/seed-4"]
    assert (member_row["seed"], member_row["member"]) == (4, 1)
    assert [m["study"] for m in rows["META both"]["ensemble"]] == [studies[3], studies[4]]


@pytest.mark.parametrize("args, message", [
    (["--meta.population", "2", "--meta.members-in-parallel", "3"],
     "meta.members_in_parallel (3) must be at most meta.population (2)"),
    (["--meta.population", "0"], "meta.population must be"),
    (["--meta.population", "2", "--stage", "all"],
     "meta.population 2: a population is meta-trained here (--stage train"),
])
def test_population_options_are_checked(args, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        run.parse(["--env", "mountaincar", "--preset", "smoke", *args])

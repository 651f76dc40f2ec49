"""The study's population (``--meta.population``, `experiments.study.stages`): member s is
the metareasoner that seed + s trains alone, bit for bit (at the test session's
unoptimised compiles, as every CLI test here runs; until cc4567f this file ran at XLA's
default optimisation, the studies' compiles, where it held as well); a population's
training resumes exactly and falls back one batch; status and the probe show each
member. (A separate file from tests/test_population.py so that pytest-xdist runs the two
side by side.)"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from experiments import run
from experiments.study import checkpoint, stages
from helpers import REPO, cli, flip_byte, leaves_equal, snapshot


# The study: the smoke preset on MountainCar (its step compiles far smaller than
# Acrobot's RK4 sub-steps), meta-training only, as the CLI runs it on two CPU devices.
ARGS = ["--env", "mountaincar", "--preset", "smoke", "--no-progress", "--stage", "train"]
POPULATION = [*ARGS, "--seed", "3", "--meta.population", "2"]


@pytest.fixture(scope="module")
def studies(run_env, tmp_path_factory):
    """A population of seeds 3 and 4, and seed 4 trained alone (member 1: the member
    whose streams are the study seed's plus one, so it tests the offset; member 0's
    init equals its lone one in tests/test_population.py)."""
    root = tmp_path_factory.mktemp("population")
    dirs = {"population": str(root / "population"), 4: str(root / "seed4")}
    for args, out in ((POPULATION, dirs["population"]), ([*ARGS, "--seed", "4"], dirs[4])):
        result = cli([*args, "--out", out], run_env, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
    return dirs


def _train_checkpoint(directory):
    return checkpoint.load(os.path.join(directory, stages.TRAIN_CKPT), readonly=True)


def test_study_members_equal_lone_studies(studies):
    """The study's member s (run keys, init key) is the study of seed s, bit for bit:
    its metareasoner and every training record; the other member is another."""
    saved = _train_checkpoint(studies["population"])
    alone = _train_checkpoint(studies[4])
    assert leaves_equal(jax.tree.map(lambda x: x[1], saved["meta"]), alone["meta"])
    assert not leaves_equal(jax.tree.map(lambda x: x[0], saved["meta"]), alone["meta"])
    records = saved["records"][stages.member_name(4)]
    assert sorted(records) == sorted(alone["records"])
    for name in records:
        np.testing.assert_array_equal(records[name], alone["records"][name])


def test_population_resumes_exactly_and_falls_back_one_batch(studies, run_env,
                                                             tmp_path):
    """With the latest checkpoint damaged the command falls back to the previous
    generation (the state after batch 1: one warning line), resumes from it and redoes
    batch 2, to the same bytes as the finished training: resuming a population is exact
    (a study stopped after batch 1 resumes from that same state; tests/test_cli.py
    covers the stopped case for a lone study)."""
    finished = snapshot(studies["population"])
    out = str(tmp_path / "damaged")
    shutil.copytree(studies["population"], out)
    latest = os.path.join(out, stages.TRAIN_CKPT)
    assert int(checkpoint.load(checkpoint.prev_path(latest), readonly=True)["next_batch"]) == 1
    flip_byte(latest)
    result = cli([*POPULATION, "--out", out], run_env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "meta-batch 2/2" in result.stdout and "meta-batch 1/2" not in result.stdout
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, result.stderr
    after = snapshot(out)
    for name, data in finished.items():  # the damaged file is kept beside them
        assert after[name] == data, name


def test_status_shows_each_member(studies):
    text = stages.status(studies["population"])
    assert "train: 2/2 meta-batches (4 of 4 meta-episodes), a population of 2 (seeds 3-4)" \
        in text
    for seed in (3, 4):
        assert f"  member seed-{seed}: mean score per 100 meta-episodes" in text
        assert f"  member seed-{seed}: mean K per 100 meta-episodes" in text


def test_probe_scores_each_member_and_their_ensemble(studies, run_env, tmp_path):
    """The probe reads a population study as one row per member, each member scoring
    exactly as its seed's lone study; --ensemble adds the members acting as one, and
    config.json records each row's seed and member."""
    out = str(tmp_path / "probe")
    result = subprocess.run(
        [sys.executable, "-m", "tools.meta_probe", studies["population"], studies[4],
         "--ensemble", "both", studies["population"], "--baselines",
         "--runs", "2", "--batch-size", "2", "--out", out, "--no-progress"],
        cwd=REPO, env=run_env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    with open(os.path.join(out, "probe.json")) as f:
        scores = json.load(f)["scores"]
    assert set(scores) == {"META population/seed-3", "META population/seed-4",
                           "META seed4", "META both"}
    assert scores["META population/seed-4"] == scores["META seed4"]
    with open(os.path.join(out, "config.json")) as f:
        rows = json.load(f)["rows"]
    with open(os.path.join(out, "probe.md")) as f:
        text = f.read()
    assert "- META population: " in text and "over 2 members" in text  # its population row
    member_row = rows["META population/seed-4"]
    assert (member_row["seed"], member_row["member"]) == (4, 1)
    assert [(m["study"], m["member"]) for m in rows["META both"]["ensemble"]] == [
        (studies["population"], 0), (studies["population"], 1)]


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

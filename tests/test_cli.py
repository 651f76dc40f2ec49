"""`python -m experiments.run` (the study CLI): the README's command (acrobot) at the smoke
preset end to end, exact resume after SIGKILL, corrupted checkpoints, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from experiments.study import checkpoint
from helpers import (REPO, check_outputs, cli, flip_byte, no_space_for, snapshot,
                     truncate)

# Two RK4 sub-steps instead of the presets' eight: the study's programs are compiled, not
# run, for most of these tests, and each sub-step is unrolled into every env step of
# them. The integrator itself is tested in tests/test_envs.py.
SUBSTEPS = "num_substeps=2"
SMOKE = ["--env", "acrobot", "--preset", "smoke", "--no-progress",
         "--train-env-params", SUBSTEPS, "--test-env-params", SUBSTEPS]


@pytest.fixture(scope="session")
def smoke_acrobot(run_env, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("smoke") / "acrobot")
    result = cli([*SMOKE, "--out", out], run_env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def test_smoke_acrobot_end_to_end(smoke_acrobot):
    check_outputs(smoke_acrobot, "acrobot")
    with open(os.path.join(smoke_acrobot, "config.json")) as f:
        study = json.load(f)["study"]
    assert study["train_env_params"] == study["test_env_params"] == [SUBSTEPS]


def test_resume_after_sigkill_is_exact(run_env, smoke_acrobot, tmp_path):
    """Kill the run right after its first batch line in a log file (as docs/studies.md
    stops a study), resume, compare bit for bit.

    The line reaches the file while the run goes on (stdout is flushed after each batch
    line, not only when its buffer fills), after the batch's checkpoint. The training
    stage only: its checkpoint, byte for byte the uninterrupted study's, is all the
    evaluation reads of it (the study's other outputs follow from it)."""
    out = str(tmp_path / "killed")
    args = [*SMOKE, "--out", out, "--stage", "train"]
    log = tmp_path / "study.log"
    buffered = {k: v for k, v in run_env.items() if k != "PYTHONUNBUFFERED"}
    with open(log, "w") as stdout:
        proc = subprocess.Popen([sys.executable, "-m", "experiments.run", *args], cwd=REPO,
                                env=buffered, stdout=stdout, stderr=subprocess.DEVNULL)
    first = os.path.join(out, "train", "checkpoint.msgpack")
    deadline = time.time() + 300
    while "meta-batch 1/" not in log.read_text() and proc.poll() is None \
            and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert int(checkpoint.load(first)["next_batch"]) == 1, "killed after its last batch"
    resumed = cli(args, run_env, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "meta-batch 1/" not in resumed.stderr + resumed.stdout  # resumed, not redone
    with open(first, "rb") as a, \
            open(os.path.join(smoke_acrobot, "train", "checkpoint.msgpack"), "rb") as b:
        assert a.read() == b.read()


@pytest.mark.parametrize("with_prev", [False, True])
def test_corrupted_checkpoint_is_reported_not_overwritten(run_env, smoke_acrobot, tmp_path,
                                                          with_prev):
    """The latest train checkpoint truncated and no previous one, or the previous one
    damaged too: exit 3, one line naming both, nothing on disk changed."""
    out = str(tmp_path / "corrupt")
    os.makedirs(os.path.join(out, "train"))
    names = ["config.json", "train/checkpoint.msgpack"] + (
        ["train/checkpoint.msgpack.prev"] if with_prev else [])
    for name in names:
        shutil.copy(os.path.join(smoke_acrobot, name), os.path.join(out, name))
    truncate(os.path.join(out, "train/checkpoint.msgpack"))
    if with_prev:
        flip_byte(os.path.join(out, "train/checkpoint.msgpack.prev"))
    before = snapshot(out)
    result = cli([*SMOKE, "--out", out], run_env, timeout=300)
    assert result.returncode == 3
    assert result.stderr.count("\n") == 1 and "truncated or corrupted" in result.stderr
    prev = os.path.join(out, "train", "checkpoint.msgpack.prev")
    assert (f"and there is no {prev}" in result.stderr) != with_prev
    assert (f"and {prev} is truncated or corrupted" in result.stderr) == with_prev
    assert snapshot(out) == before


# Every output of a study that is a function of its checkpoints (config.json as well:
# the same code and machine add nothing to it).
RESULTS = ["config.json", "train/checkpoint.msgpack", "train/checkpoint.msgpack.prev",
           "evaluate/checkpoint.msgpack", "evaluate/checkpoint.msgpack.prev",
           "results.json", "results.md", "runs.csv", "phases.csv"]


def test_damaged_latest_checkpoints_fall_back_one_batch(run_env, smoke_acrobot, tmp_path):
    """The finished smoke study with the latest checkpoint of both stages damaged (a
    flipped byte in train's, evaluate's truncated): ``--stage status`` says which fallback
    a resume would make and changes nothing; the study's command falls back to each
    ``.prev`` (one warning line each), keeps the bad files as ``.corrupt-<UTC time>``,
    redoes the last meta-batch and META's evaluation batch, and ends with the
    uninterrupted study's results, bit for bit. (Each kind of damage on its own, and
    where it is caught, is tested in test_checkpoint.py without compiling a study.)"""
    out = str(tmp_path / "damaged")
    shutil.copytree(smoke_acrobot, out)
    paths = {stage: os.path.join(out, stage, "checkpoint.msgpack")
             for stage in ("train", "evaluate")}
    flip_byte(paths["train"])
    truncate(paths["evaluate"])
    damaged = snapshot(out)
    status = cli(["--out", out, "--stage", "status"], run_env, timeout=120)
    assert status.returncode == 0, status.stderr
    assert snapshot(out) == damaged  # read-only
    for stage, where in (("train", "batch 1 done, batch 2 to redo"),
                         ("evaluate", "12 runs done: DEC 2, INC 2, INC-DEC 2, K=0 2, K=16 2, K=32 2")):
        assert (f"fallback: {paths[stage]} is truncated or corrupted (checksum mismatch): a "
                f"resume would fall back to {paths[stage]}.prev ({where})") in status.stdout
    assert "train: 1/2 meta-batches" in status.stdout
    assert "evaluate META: 0/2 runs" in status.stdout
    result = cli([*SMOKE, "--out", out], run_env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 2, result.stderr
    for line, (stage, path) in zip(warnings, paths.items()):
        (corrupt,) = [n for n in os.listdir(os.path.dirname(path)) if ".corrupt-" in n]
        corrupt = os.path.join(os.path.dirname(path), corrupt)
        assert line.startswith(f"warning: {path} is truncated or corrupted (checksum "
                               f"mismatch) (kept as {corrupt}; resuming from {path}.prev: ")
        assert open(corrupt, "rb").read() == damaged[os.path.relpath(path, out)]
    assert "meta-batch 2/2" in result.stdout + result.stderr
    assert "meta-batch 1/2" not in result.stdout + result.stderr  # one batch redone
    for name in RESULTS:
        with open(os.path.join(smoke_acrobot, name), "rb") as f:
            assert snapshot(out)[name] == f.read(), name


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "cartpole"], "unknown env 'cartpole'"),
        (["--preset", "huge"],
         "error: --preset expects one of paper, paper-literal, small, smoke, got 'huge'"),
        (["--bogus", "3"], "error: unrecognized arguments: --bogus 3 (--help lists"),
        (["--preset", "smoke", "--dyna.total-steps", "0"],
         "error: dyna.total_steps must be a positive integer, got 0"),
        (["--preset", "smoke", "--dyna.phase-steps", "250"], "must divide"),
        (["--preset", "smoke", "--dyna.max-rollout-length", "65"], "[0, 64]"),
        (["--preset", "smoke", "--meta-episodes", "3"], "multiple of meta.batch-size"),
        (["--preset", "smoke", "--num-processes", "2", "--process-id", "2"],
         "process-id < num-processes"),
        (["--preset", "smoke", "--num-processes", "2"], "needs --coordinator-address"),
        (["--preset", "smoke", "--num-processes", "4", "--process-id", "1",
          "--coordinator-address", "localhost:1"], "multiple of num-processes"),
    ],
)
def test_bad_input_errors_and_writes_nothing(tmp_path, capsys, args, message):
    """In-process `experiments.run.main` (a subprocess per case cost ~5 s of jax import);
    the real command's exit status is checked once below."""
    from experiments import run

    out = tmp_path / "out"
    code = run.main(["--env", "mountaincar", *args, "--out", str(out)])
    stderr = capsys.readouterr().err
    assert code == 2
    assert message in stderr and stderr.count("\n") == 1, stderr  # one line, tyro's too
    assert not out.exists()


def test_bad_input_exit_status_of_the_command(run_env, tmp_path):
    out = tmp_path / "out"
    result = cli(["--env", "mountaincar", "--preset", "smoke", "--dyna.phase-steps", "250",
                  "--out", str(out)], run_env, timeout=120)
    assert result.returncode == 2 and "must divide" in result.stderr
    assert not out.exists()


def test_different_study_in_out_dir(run_env, smoke_acrobot):
    before = open(os.path.join(smoke_acrobot, "config.json")).read()
    result = cli([*SMOKE, "--seed", "5", "--out", smoke_acrobot], run_env, timeout=120)
    assert result.returncode == 2 and "holds a different study" in result.stderr
    assert "\n" not in result.stderr.strip()  # one line
    assert open(os.path.join(smoke_acrobot, "config.json")).read() == before


def test_help_lists_options(run_env):
    # 120 columns: one column of options, help text 111 wide, wider than a source line.
    result = cli(["--help"], {**run_env, "COLUMNS": "120"}, timeout=120)
    assert result.returncode == 0
    for option in ["--env", "--preset", "--out", "--meta-episodes", "--dyna.total-steps",
                   "--meta.batch-size", "--eval-runs"]:
        assert option in result.stdout
    # A field's docstring is rewrapped as one paragraph, not printed line by line: these
    # words straddle a line break of StudyConfig.env's and ModelConfig.terminal_threshold's.
    lines = result.stdout.splitlines()
    for words in ["scored on paper-test), or gymnax:<id>", "one on D's validation rows"]:
        assert any(words in line for line in lines), words


def test_no_space_while_reporting_exit_3_then_report_alone_finishes(smoke_acrobot, tmp_path,
                                                                   monkeypatch, capsys):
    """ENOSPC on the report's files (results, a figure, the comparison): exit 3 and one
    line naming the file, no temporary file left; then ``--stage report`` alone (space
    back) writes every file, the study's own as the uninterrupted study wrote them.
    In-process: the report compiles nothing."""
    from experiments import run

    out = str(tmp_path / "full")
    shutil.copytree(smoke_acrobot, out)
    for name in ("results.json", "results.md", "runs.csv", "phases.csv"):
        os.unlink(os.path.join(out, name))
    shutil.rmtree(os.path.join(out, "figures"))
    args = [*SMOKE, "--out", out, "--stage", "report", "--compare-to", smoke_acrobot]
    for name in ("results.json", "figures/meta_training.png", "results.md",
                 "comparison.md", "comparison.json"):
        with monkeypatch.context() as patch:
            no_space_for(patch, name)
            assert run.main(args) == 3, name
        err = capsys.readouterr().err
        path = os.path.join(out, name)
        assert err.count("\n") == 1 and err.startswith(f"error: cannot write {path} ("), err
        assert "No space left on device" in err
        assert not [f for f in snapshot(out) if ".tmp-" in f]
    assert run.main(args) == 0
    assert capsys.readouterr().err == ""
    written = snapshot(out)
    for name in ("results.json", "results.md", "runs.csv", "phases.csv"):
        with open(os.path.join(smoke_acrobot, name), "rb") as f:
            assert written[name] == f.read(), name
    assert {f for f in written if f.startswith("figures")} == {
        f for f in snapshot(smoke_acrobot) if f.startswith("figures")}
    assert "after - before" in written["comparison.md"].decode()
    compared = json.loads(written["comparison.json"])
    assert compared["before"] == smoke_acrobot
    # The same seeds: the study's META against each of the other's approaches, paired
    # (here itself: META minus its own runs is exactly 0).
    assert set(compared["meta_against_before"]["approaches"]) == {
        "K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META"}
    same = compared["meta_against_before"]["approaches"]["META"]["paired"]
    assert same["mean"] == same["se"] == 0.0
    assert "Table 1 with the META of" in written["comparison.md"].decode()


def _probe(args, env):
    return subprocess.run([sys.executable, "-m", "tools.meta_probe", *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=900)


def test_meta_probe_reproduces_the_study_and_resumes(run_env, smoke_acrobot, tmp_path,
                                                     capsys):
    """tools.meta_probe on the study's own test env and evaluation seeds gives exactly the
    study's evaluation of META and of every schedule (the same programs, the same keys);
    rerun, it computes nothing and writes the same report; RANDOM plays every
    meta-action."""
    from experiments.study.stages import EVAL_SEED_OFFSET, EVAL_CKPT

    out = str(tmp_path / "probe")
    args = [smoke_acrobot, "--env-preset", "paper-test", "--env-params", SUBSTEPS,
            "--seed", str(0 + EVAL_SEED_OFFSET), "--runs", "2", "--batch-size", "2",
            "--out", out, "--no-progress"]
    result = _probe(args, run_env)
    assert result.returncode == 0, result.stderr[-3000:]
    with open(os.path.join(out, "probe.json")) as f:
        probe = json.load(f)
    study = dict(checkpoint.load(os.path.join(smoke_acrobot, EVAL_CKPT))["results"])
    rows = {"META acrobot": "META", **{s: s for s in
                                       ("K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC")}}
    assert set(probe["scores"]) == {*rows, "RANDOM"}
    for row, approach in rows.items():
        assert probe["scores"][row] == np.asarray(study[approach]["score"]).tolist(), row
    results = dict(checkpoint.load(os.path.join(out, "checkpoint.msgpack"))["results"])
    assert set(np.unique(np.diff(np.asarray(results["RANDOM"]["rollout_lengths"]), axis=1,
                                 prepend=0))) - {0}  # K moved
    with open(os.path.join(out, "config.json")) as f:
        record = json.load(f)
    assert record["rows"]["META acrobot"]["study"] == smoke_acrobot
    text = open(os.path.join(out, "probe.md")).read()
    assert "META acrobot minus row" in text and "| INC-DEC |" in text
    # In this process (nothing left to compile or compute): a rerun only reports, the
    # same text; another probe in the same directory is refused, naming what differs.
    from tools import meta_probe

    assert meta_probe.main(args) == 0 and "batch" not in capsys.readouterr().out
    assert open(os.path.join(out, "probe.md")).read() == text
    assert meta_probe.main([*args[:-3], "--runs", "4", "--out", out, "--no-progress"]) == 2
    assert "differs in: runs" in capsys.readouterr().err


def test_meta_probe_reuses_a_studys_schedule_rows(smoke_acrobot, tmp_path, capsys):
    """--reuse-rows: on the study's test env and evaluation seeds the schedule rows are
    the study's own runs, taken, not recomputed (no schedule batch is played); on other
    seeds the probe is refused before it runs, naming what differs."""
    from experiments.study.stages import EVAL_CKPT, EVAL_SEED_OFFSET
    from tools import meta_probe

    out = str(tmp_path / "reused")
    args = [smoke_acrobot, "--env-preset", "paper-test", "--env-params", SUBSTEPS,
            "--seed", str(0 + EVAL_SEED_OFFSET), "--runs", "2", "--batch-size", "2",
            "--baselines", "K=0", "K=16", "--reuse-rows", smoke_acrobot, "--out", out,
            "--no-progress"]
    assert meta_probe.main(args) == 0
    printed = capsys.readouterr().out
    assert "META acrobot batch 1/1" in printed and "K=0 batch" not in printed
    study = dict(checkpoint.load(os.path.join(smoke_acrobot, EVAL_CKPT))["results"])
    results = dict(checkpoint.load(os.path.join(out, "checkpoint.msgpack"))["results"])
    assert set(results) == {"META acrobot", "K=0", "K=16"}  # the baselines asked for
    for row in ("K=0", "K=16"):
        for name, values in dict(study[row]).items():
            np.testing.assert_array_equal(np.asarray(results[row][name]), values)
    with open(os.path.join(out, "config.json")) as f:
        assert json.load(f)["rows"]["K=16"]["reused_from"] == smoke_acrobot
    other = list(args)
    other[other.index("--seed") + 1] = str(1 + EVAL_SEED_OFFSET)
    other[other.index("--out") + 1] = str(tmp_path / "other")
    assert meta_probe.main(other) == 2
    assert "scored other runs than this probe (differs in: seed)" in capsys.readouterr().err


def test_meta_probe_on_randomised_validation_envs(run_env, smoke_acrobot, tmp_path):
    """--randomised: every run on its own params, drawn within the env's declared ranges
    and recorded per run, the same in every row (paired)."""
    from rlmeta.envs import make
    from rlmeta.envs.randomisation import ranges

    out = str(tmp_path / "validation")
    args = [smoke_acrobot, "--env-preset", "paper-train", "--env-params", SUBSTEPS,
            "--randomised", "--runs", "2", "--batch-size", "2", "--out", out, "--no-progress"]
    result = _probe(args, run_env)
    assert result.returncode == 0, result.stderr[-3000:]
    with open(os.path.join(out, "probe.json")) as f:
        probe = json.load(f)
    assert probe["probe"]["randomised"] and len(probe["scores"]) == 8
    assert all(np.all(np.isfinite(s)) and len(s) == 2 for s in probe["scores"].values())
    results = dict(checkpoint.load(os.path.join(out, "checkpoint.msgpack"))["results"])
    declared = ranges("acrobot", make("acrobot", "paper-train")[1])
    for field, (low, high) in declared.items():
        values = [np.asarray(results[row][f"env_params.{field}"]) for row in results]
        assert all(np.array_equal(v, values[0]) for v in values), field
        assert np.all((values[0] >= low) & (values[0] < high)) and values[0][0] != values[0][1]

"""`python -m experiments.run` (the study CLI): the README's command (acrobot) at the smoke
preset end to end, exact resume after SIGKILL, corrupted checkpoints, bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from experiments import checkpoint
from helpers import REPO, check_outputs, cli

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
    """Kill the run right after its first checkpoint, resume, compare bit for bit.

    The training stage only: its checkpoint, byte for byte the uninterrupted study's,
    is all the evaluation reads of it (the study's other outputs follow from it)."""
    out = str(tmp_path / "killed")
    args = [*SMOKE, "--out", out, "--stage", "train"]
    proc = subprocess.Popen([sys.executable, "-m", "experiments.run", *args], cwd=REPO,
                            env=run_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = os.path.join(out, "train", "checkpoint.msgpack")
    deadline = time.time() + 300
    while not os.path.exists(first) and proc.poll() is None and time.time() < deadline:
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


def test_corrupted_checkpoint_is_reported_not_overwritten(run_env, smoke_acrobot, tmp_path):
    out = str(tmp_path / "corrupt")
    os.makedirs(os.path.join(out, "train"))
    for name in ["config.json", "train/checkpoint.msgpack"]:
        with open(os.path.join(smoke_acrobot, name), "rb") as f:
            data = f.read()
        if name.endswith("msgpack"):
            data = data[: len(data) // 2]  # truncated
        with open(os.path.join(out, name), "wb") as f:
            f.write(data)
    before = open(os.path.join(out, "train/checkpoint.msgpack"), "rb").read()
    result = cli([*SMOKE, "--out", out], run_env, timeout=300)
    assert result.returncode == 3
    assert "truncated or corrupted" in result.stderr
    assert open(os.path.join(out, "train/checkpoint.msgpack"), "rb").read() == before


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "cartpole"], "unknown env 'cartpole'"),
        (["--preset", "huge"], "invalid choice"),
        (["--bogus", "3"], "Unrecognized options"),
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
    try:
        code = run.main(["--env", "mountaincar", *args, "--out", str(out)])
    except SystemExit as e:  # tyro's own parse errors exit
        code = e.code
    stderr = capsys.readouterr().err
    assert code == 2
    assert message in stderr.replace("\n", " ").replace("│", " ") or message in stderr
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

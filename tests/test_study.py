"""`python -m experiments.run`: smoke end to end, exact resume after SIGKILL, bad input."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import pytest

from experiments import checkpoint

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="session")
def run_env(tmp_path_factory):
    """Subprocess env sharing one persistent compilation cache across the runs."""
    env = dict(os.environ)
    env.update(
        JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp("jax-cache")),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""),
        # The CLI splits batches over one CPU device per core; fix it at 2 (CI has 2).
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
    )
    return env


def cli(args, env, **kw):
    return subprocess.run([sys.executable, "-m", "experiments.run", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, **kw)


@pytest.fixture(scope="session")
def smoke_mountaincar(run_env, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("smoke") / "mountaincar")
    result = cli(["--env", "mountaincar", "--preset", "smoke", "--out", out, "--no-progress"],
                 run_env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def _check_outputs(out, env_name):
    with open(os.path.join(out, "config.json")) as f:
        config = json.load(f)
    assert config["study"]["env"] == env_name and config["versions"]["jax"]
    assert "git_commit" in config
    with open(os.path.join(out, "results.json")) as f:
        results = json.load(f)
    assert set(results["summary"]) == {"K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META"}
    for approach, runs in results["runs"].items():
        assert len(runs["score"]) == 2
        assert len(runs["stats.eval_return"][0]) == 3  # one learning-curve point per phase
    assert len(results["meta_training"]["score"]) == 4
    with open(os.path.join(out, "runs.csv")) as f:
        assert len(list(csv.DictReader(f))) == 7 * 2
    with open(os.path.join(out, "phases.csv")) as f:
        assert len(list(csv.DictReader(f))) == 7 * 2 * 3
    md = open(os.path.join(out, "results.md")).read()
    assert "| paper (n = 100) |" in md and "META" in md
    for png in ["learning_curves.png", "meta_rollout_length.png", "meta_training.png"]:
        with open(os.path.join(out, "figures", png), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    for ckpt in ["train/checkpoint.msgpack", "evaluate/checkpoint.msgpack"]:
        checkpoint.load(os.path.join(out, ckpt))


def test_smoke_mountaincar_end_to_end(smoke_mountaincar):
    _check_outputs(smoke_mountaincar, "mountaincar")


def test_smoke_acrobot_end_to_end(run_env, tmp_path):
    out = str(tmp_path / "acrobot")
    result = cli(["--env", "acrobot", "--preset", "smoke", "--out", out, "--no-progress"],
                 run_env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    _check_outputs(out, "acrobot")


def test_resume_after_sigkill_is_exact(run_env, smoke_mountaincar, tmp_path):
    """Kill the run right after its first checkpoint, resume, compare bit for bit."""
    out = str(tmp_path / "killed")
    args = ["--env", "mountaincar", "--preset", "smoke", "--out", out, "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "experiments.run", *args], cwd=REPO,
                            env=run_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    first = os.path.join(out, "train", "checkpoint.msgpack")
    deadline = time.time() + 300
    while not os.path.exists(first) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not os.path.exists(os.path.join(out, "results.json"))
    resumed = cli(args, run_env, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for name in ["results.json", "runs.csv", "phases.csv"]:
        with open(os.path.join(out, name), "rb") as a, \
                open(os.path.join(smoke_mountaincar, name), "rb") as b:
            assert a.read() == b.read(), name


def test_corrupted_checkpoint_is_reported_not_overwritten(run_env, smoke_mountaincar, tmp_path):
    out = str(tmp_path / "corrupt")
    os.makedirs(os.path.join(out, "train"))
    for name in ["config.json", "train/checkpoint.msgpack"]:
        with open(os.path.join(smoke_mountaincar, name), "rb") as f:
            data = f.read()
        if name.endswith("msgpack"):
            data = data[: len(data) // 2]  # truncated
        with open(os.path.join(out, name), "wb") as f:
            f.write(data)
    before = open(os.path.join(out, "train/checkpoint.msgpack"), "rb").read()
    result = cli(["--env", "mountaincar", "--preset", "smoke", "--out", out, "--no-progress"],
                 run_env, timeout=300)
    assert result.returncode == 3
    assert "truncated or corrupted" in result.stderr
    assert open(os.path.join(out, "train/checkpoint.msgpack"), "rb").read() == before


@pytest.mark.parametrize(
    "args, message",
    [
        (["--env", "cartpole"], "invalid choice"),
        (["--preset", "huge"], "invalid choice"),
        (["--bogus", "3"], "Unrecognized options"),
        (["--preset", "smoke", "--dyna.total-steps", "0"], "must be positive"),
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
def test_bad_input_errors_and_writes_nothing(run_env, tmp_path, args, message):
    out = tmp_path / "out"
    result = cli(["--env", "mountaincar", *args, "--out", str(out)], run_env, timeout=120)
    assert result.returncode == 2
    assert message in result.stderr.replace("\n", " ").replace("│", " ") or message in result.stderr
    assert not out.exists()


def test_different_study_in_out_dir(run_env, smoke_mountaincar):
    before = open(os.path.join(smoke_mountaincar, "config.json")).read()
    result = cli(["--env", "mountaincar", "--preset", "smoke", "--seed", "5",
                  "--out", smoke_mountaincar], run_env, timeout=120)
    assert result.returncode == 2 and "holds a different study" in result.stderr
    assert "\n" not in result.stderr.strip()  # one line
    assert open(os.path.join(smoke_mountaincar, "config.json")).read() == before


def test_help_lists_options(run_env):
    result = cli(["--help"], run_env, timeout=120)
    assert result.returncode == 0
    for option in ["--env", "--preset", "--out", "--meta-episodes", "--dyna.total-steps",
                   "--meta.batch-size", "--eval-runs"]:
        assert option in result.stdout

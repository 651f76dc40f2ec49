"""Shared test helpers."""

from __future__ import annotations

import csv
import errno
import json
import os
import subprocess
import sys

import jax
import numpy as np

from rlmeta.dyna import DynaConfig
from rlmeta.model import ModelConfig


def tiny_config(**overrides) -> DynaConfig:
    """A run of 3 phases of 200 steps: seconds, not hours."""
    base = dict(
        total_steps=600, phase_steps=200, epsilon_decay_begin=200, epsilon_decay_steps=200,
        max_episodes_per_phase=8, curve_eval_episodes=2, final_eval_episodes=4,
        model=ModelConfig(max_epochs=3),
    )
    return DynaConfig(**{**base, **overrides})


# XLA's defaults, which the studies compile with: `jax.jit(f,
# compiler_options=FULL_OPTIMIZATION)` overrides the test session's cheaper compile flags
# (tests/conftest.py) for one program.
FULL_OPTIMIZATION = {"xla_backend_optimization_level": 3, "xla_cpu_use_fusion_emitters": True}

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cli(args, env, **kw):
    """Run ``python -m experiments.run args`` in the repo root; the CompletedProcess."""
    return subprocess.run([sys.executable, "-m", "experiments.run", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, **kw)


def check_outputs(out, env_name, paper=True):
    """Every output file of a smoke study exists and parses, with the expected sizes
    (``paper``: the paper has the env, so results.md shows its row)."""
    from experiments.study import checkpoint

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
        phases = list(csv.DictReader(f))
    assert len(phases) == 7 * 2 * 3
    # Every phase carries the model diagnostics.
    for field in ("terminal_recall", "terminal_precision", "one_step_state_error",
                  "kstep_state_error_1", "kstep_state_error_32", "kstep_unit_circle_error_16"):
        assert all(row[field] != "" for row in phases), field
    # META's per-phase diagnostics, tabulated in results.json and results.md.
    assert results["model_diagnostics"]["approach"] == "META"
    assert all(len(v) == 3 for v in results["model_diagnostics"]["per_phase"].values())
    md = open(os.path.join(out, "results.md")).read()
    assert ("| paper (n = 100) |" in md) == paper and "META" in md
    assert "## Model diagnostics per phase, META's runs" in md and "| terminal recall |" in md
    assert "| approach | n | it - K=0 |" in md
    assert results["meta_training_blocks"]["last"] == [4] and "| 1-4 |" in md
    for png in ["learning_curves.png", "meta_rollout_length.png", "meta_training.png",
                "model_diagnostics.png"]:
        with open(os.path.join(out, "figures", png), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    for ckpt in ["train/checkpoint.msgpack", "evaluate/checkpoint.msgpack"]:
        checkpoint.load(os.path.join(out, ckpt))


def flip_byte(path, where=0.5):
    """Flip every bit of the byte at fraction ``where`` of the file (a damaged copy)."""
    with open(path, "r+b") as f:
        data = bytearray(f.read())
        data[int(len(data) * where)] ^= 0xFF
        f.seek(0)
        f.write(data)


def truncate(path):
    """Cut the file to half its length (an interrupted copy)."""
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)


def snapshot(directory):
    """``{relative path: bytes}`` of every file under ``directory``."""
    out = {}
    for root, _, names in os.walk(directory):
        for name in names:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, directory)] = f.read()
    return out


def no_space_for(monkeypatch, name):
    """Make every atomic write of a file whose path ends in ``name`` (e.g.
    ``figures/meta_training.png``) fail with ENOSPC at its fsync: the disk is full when
    that file is written (`experiments.study.checkpoint.atomic_write_bytes`)."""
    real = os.fsync

    def fsync(fd):
        path = os.readlink(f"/proc/self/fd/{fd}")
        if path.rsplit(".tmp-", 1)[0].endswith(os.sep + name):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def leaves_equal(a, b) -> bool:
    """Every leaf equal, bit for bit (NaN where the other has NaN)."""
    return all(np.array_equal(np.asarray(x), np.asarray(y),
                              equal_nan=np.issubdtype(np.asarray(x).dtype, np.inexact))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True))

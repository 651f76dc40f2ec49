"""`experiments.study.checkpoint`: one generation back. Every save keeps the file it
replaces as ``.prev``; a damaged latest file (a flipped byte, a truncation, a lost file)
falls back to it with a one-line warning, the bad file kept as ``.corrupt-<UTC time>``;
read-only loads change nothing; two bad files are an error that changes nothing.

In-process and without jax compiles (the end-to-end fallback of a study against the
uninterrupted one: tests/test_cli.py)."""

from __future__ import annotations

import hashlib
import os
import re

import numpy as np
import pytest
from flax import serialization

from experiments.study import checkpoint
from experiments.study.checkpoint import CheckpointError
from helpers import flip_byte, snapshot, truncate

DAMAGE = {"flipped byte": flip_byte, "truncated": truncate, "lost": os.unlink}


def _two_saves(tmp_path):
    path = str(tmp_path / "checkpoint.msgpack")
    checkpoint.save(path, {"next_batch": 1, "x": np.arange(3)})
    first = open(path, "rb").read()
    checkpoint.save(path, {"next_batch": 2, "x": np.arange(4)})
    return path, first


def test_save_keeps_the_previous_generation(tmp_path):
    path, first = _two_saves(tmp_path)
    assert open(checkpoint.prev_path(path), "rb").read() == first
    assert int(checkpoint.load(path)["next_batch"]) == 2
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.msgpack", "checkpoint.msgpack.prev"]
    assert checkpoint.exists(path) and not checkpoint.exists(str(tmp_path / "other"))


@pytest.mark.parametrize("damage", DAMAGE)
def test_damaged_latest_falls_back_renames_and_restores(tmp_path, capsys, damage):
    path, first = _two_saves(tmp_path)
    bad = open(path, "rb").read()
    DAMAGE[damage](path)
    damaged = open(path, "rb").read() if os.path.exists(path) else None
    assert checkpoint.exists(path)
    saved = checkpoint.load(path)
    assert int(saved["next_batch"]) == 1 and list(saved["x"]) == [0, 1, 2]
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"warning: {path} ")
    assert f"resuming from {path}.prev: batch 1 done, batch 2 to redo" in err
    corrupt = [n for n in os.listdir(tmp_path) if ".corrupt-" in n]
    if damage == "lost":
        assert corrupt == [] and "is missing" in err
    else:
        assert len(corrupt) == 1 and re.fullmatch(
            r"checkpoint\.msgpack\.corrupt-\d{8}T\d{6}Z", corrupt[0])
        assert f"kept as {tmp_path / corrupt[0]}" in err
        assert open(tmp_path / corrupt[0], "rb").read() == damaged != bad  # kept as it was
    assert open(path, "rb").read() == open(checkpoint.prev_path(path), "rb").read() == first
    checkpoint.load(path)  # restored: no second warning
    assert capsys.readouterr().err == ""
    # The next save makes the restored file the previous one; the bad one stays.
    checkpoint.save(path, {"next_batch": 2, "x": np.arange(4)})
    assert open(path, "rb").read() == bad
    assert len([n for n in os.listdir(tmp_path) if ".corrupt-" in n]) == len(corrupt)


@pytest.mark.parametrize("damage", DAMAGE)
def test_readonly_load_says_what_it_would_do_and_changes_nothing(tmp_path, damage):
    path, _ = _two_saves(tmp_path)
    DAMAGE[damage](path)
    before = snapshot(tmp_path)
    said = []
    assert int(checkpoint.load(path, readonly=True, warn=said.append)["next_batch"]) == 1
    assert len(said) == 1 and said[0].startswith(f"{path} ")
    assert said[0].endswith(f": a resume would fall back to {path}.prev "
                            "(batch 1 done, batch 2 to redo)")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("damage", ["flipped byte", "truncated"])
@pytest.mark.parametrize("prev_damage", DAMAGE)
def test_both_bad_is_an_error_and_changes_nothing(tmp_path, damage, prev_damage):
    path, _ = _two_saves(tmp_path)
    DAMAGE[damage](path)
    DAMAGE[prev_damage](checkpoint.prev_path(path))
    before = snapshot(tmp_path)
    for readonly in (False, True):
        with pytest.raises(CheckpointError) as info:
            checkpoint.load(path, readonly=readonly)
        message = str(info.value)
        assert "\n" not in message and message.startswith(f"{path} is truncated or corrupted")
        assert f"{path}.prev" in message
        assert ("there is no" in message) == (prev_damage == "lost")
        assert snapshot(tmp_path) == before


def test_no_checkpoint_at_all(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        checkpoint.load(str(tmp_path / "none"))


def test_a_payload_that_does_not_parse_falls_back(tmp_path, capsys):
    path, first = _two_saves(tmp_path)
    payload = b"\xc1 not msgpack"  # a checksum that matches a malformed payload
    with open(path, "wb") as f:
        f.write(checkpoint.MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n"
                + payload)
    assert int(checkpoint.load(path)["next_batch"]) == 1
    assert "cannot be parsed" in capsys.readouterr().err


def test_save_over_a_bad_latest_keeps_it_and_the_previous(tmp_path, capsys):
    path, first = _two_saves(tmp_path)
    flip_byte(path)
    damaged = open(path, "rb").read()
    checkpoint.save(path, {"next_batch": 3})
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "kept as" in err
    (corrupt,) = [n for n in os.listdir(tmp_path) if ".corrupt-" in n]
    assert open(tmp_path / corrupt, "rb").read() == damaged
    assert open(checkpoint.prev_path(path), "rb").read() == first  # not the bad one
    assert int(checkpoint.load(path)["next_batch"]) == 3


def test_corrupt_names_never_collide(tmp_path, capsys):
    path = str(tmp_path / "c")
    names = set()
    for i in range(3):  # within one second: -2, -3 suffixes
        checkpoint.save(path, {"next_batch": i})
        checkpoint.save(path, {"next_batch": i + 1})
        truncate(path)
        checkpoint.load(path)
        names = {n for n in os.listdir(tmp_path) if ".corrupt-" in n}
        assert len(names) == i + 1
    capsys.readouterr()


def test_describe_evaluation_results():
    results = {"results": {"K=0": {"score": np.zeros(4)}, "K=16": {"score": np.zeros(2)},
                           "META": {}}}
    assert checkpoint.describe(results) == "6 runs done: K=0 4, K=16 2"
    assert checkpoint.describe({"results": {}}) == "no runs done"
    assert checkpoint.describe(serialization.to_state_dict({"a": 1})) == "its previous state"


def test_report_refuses_to_report_from_a_fallback(tmp_path, capsys, monkeypatch):
    """`--stage report` with a damaged latest evaluation checkpoint: the study's own is
    set aside and restored from ``.prev`` (as a resume would), another study's
    (``--compare-to``) is only read; either way the report, a batch short, is not
    written (exit 3, one line)."""
    from experiments import run
    from experiments.study import report, stages
    from test_validation import SMOKE, _finish

    written = []
    monkeypatch.setattr(report, "write_all", lambda *args: written.append(args))
    out, other = str(tmp_path / "out"), str(tmp_path / "other")
    config = run.parse(SMOKE)
    for directory in (out, other):
        assert run.main([*SMOKE, "--out", directory, "--stage", "report"]) == 3  # no results
        _finish(directory, config)
        _finish(directory, config)  # the same again: a .prev
    capsys.readouterr()
    truncate(os.path.join(other, stages.EVAL_CKPT))
    before = snapshot(other)
    args = [*SMOKE, "--out", out, "--stage", "report", "--compare-to", other]
    assert run.main(args) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a resume would fall back to" in err
    assert "the report needs the batch it lost" in err
    assert snapshot(other) == before and not written
    truncate(os.path.join(out, stages.EVAL_CKPT))
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "kept as" in err and "resuming from" in err
    assert not written
    assert len([n for n in os.listdir(os.path.join(out, "evaluate")) if ".corrupt-" in n]) == 1
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0  # restored
    assert len(written) == 1

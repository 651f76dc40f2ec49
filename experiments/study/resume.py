"""The rules for resuming a study: what is left to compute (`pending_work`), whether
this code may compute it (`check_code`, against the recorded code fingerprint), which
machines computed which batches (`note_machine`); the git commit and time stamps that
``config.json`` records (docs/studies.md)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from experiments.study.config import StudyConfig


def pending_work(config: StudyConfig, out: str) -> str | None:
    """The first batch this command's stages would compute in ``out``, or None.

    Read from the checkpoints: training is finished when its ``next_batch`` reaches
    ``meta_episodes / meta.batch_size`` (or META is not scored), evaluation when every
    approach has ``eval_runs`` scores. E.g. ``"train batch 55/200"``. A damaged latest
    checkpoint is replaced by its previous one here (`checkpoint.load`: the bad file set
    aside, one warning line); both bad raise `CheckpointError` (reported as such, exit 3).
    """
    from experiments.study import checkpoint, stages

    if config.stage in ("all", "train") and "META" in config.approaches:
        num_batches = config.meta_episodes // config.meta.batch_size
        path = os.path.join(out, stages.TRAIN_CKPT)
        try:
            done = int(checkpoint.load(path)["next_batch"]) if checkpoint.exists(path) else 0
        except (KeyError, TypeError, ValueError) as e:
            raise checkpoint.CheckpointError(
                f"{path} does not match this study ({e})") from None
        if done < num_batches:
            return f"train batch {done}/{num_batches}"
    if config.stage in ("all", "evaluate"):
        import numpy as np

        num_batches = config.eval_runs // config.eval_batch_size
        path = os.path.join(out, stages.EVAL_CKPT)
        try:
            results = dict(checkpoint.load(path)["results"]) if checkpoint.exists(path) else {}
            for approach in config.approaches:
                scores = results.get(approach, {}).get("score", [])
                done = len(np.asarray(scores)) // config.eval_batch_size
                if done < num_batches:
                    return f"evaluate {approach} batch {done}/{num_batches}"
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise checkpoint.CheckpointError(
                f"{path} does not match this study ({e})") from None
    return None


def short_list(items, limit=6) -> str:
    """The first ``limit`` of ``items`` joined by commas, and how many more (messages)."""
    return ", ".join(items[:limit]) + (f" and {len(items) - limit} more"
                                        if len(items) > limit else "")


def check_code(config: StudyConfig, out: str, record: dict, pending: str | None) -> bool:
    """Compare the study's recorded code fingerprint with this code's (see docs/studies.md).

    ``pending``: `pending_work` of this command. Updates ``record`` (the loaded
    config.json) in place and returns whether it changed (then the caller writes it).
    ValueError if this command would compute a batch under code other than the study's and
    ``--allow-code-change`` is not given.
    """
    from experiments.study import fingerprint

    now = fingerprint.code_fingerprint()
    old = record.get("code_fingerprint")
    if old is not None and old.get("sha256") == now["sha256"]:
        return False
    if pending is None:
        return False  # nothing computed by this command: reporting is code-independent
    if old is None:
        commit = record.get("git_commit")
        if _git_clean_at(commit):
            record["code_fingerprint"] = now  # legacy record, same commit: record in place
            return True
        changed = [f"unknown: config.json predates code fingerprints (git_commit "
                   f"{commit or 'not recorded'}, this checkout {git_commit() or 'unknown'})"]
    else:
        changed = fingerprint.changes(old, now)
    if not config.allow_code_change:
        raise ValueError(
            f"{out} was computed by other code ({short_list(changed)}) and {pending} is "
            "still to compute: resuming would mix two programs' results; run it with the code "
            "that started it (docs/studies.md), start a fresh study with another --out, or "
            "pass --allow-code-change (recorded in its config.json)")
    record.setdefault("code_changes", []).append({
        "batch": pending, "fingerprint": now["sha256"], "changed": changed,
        "time": utc_now()})
    record["code_fingerprint"] = now
    print(f"note: --allow-code-change: continuing {out} at {pending} under changed code "
          f"({short_list(changed)}); recorded in its config.json", file=sys.stderr)
    return True


def utc_now() -> str:
    """The time now, as config.json records it (``"2026-12-14T08:00:00Z"``)."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def note_machine(record: dict, pending: str | None) -> bool:
    """Append this machine to ``record["machines"]`` (config.json) if it differs from the
    last one listed; returns whether it did.

    Each entry is `experiments.study.fingerprint.machine` plus ``"from"`` (the first batch
    it computed, e.g. ``"train batch 120/200"``) and ``"time"``. The same code and seed give
    the same bits only on the same kind of CPU (docs/studies.md), so this list says which
    batches an exact rerun needs which machine for. ``pending`` None (nothing to compute:
    a report) records nothing.
    """
    from experiments.study import fingerprint

    if pending is None:
        return False
    now = fingerprint.machine()
    machines = record.setdefault("machines", [])
    last = machines[-1] if machines else None
    if last is not None and all(last.get(k) == v for k, v in now.items()):
        return False
    machines.append({"from": pending, **now, "time": utc_now()})
    return True


def _git(*args) -> str | None:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", *args], cwd=here, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def git_commit() -> str | None:
    """The checkout's HEAD commit (config.json's ``git_commit``), or None outside git."""
    return _git("rev-parse", "HEAD")


def _git_clean_at(commit: str) -> bool:
    """Whether HEAD is ``commit`` and the fingerprinted sources have no local changes."""
    if not commit or git_commit() != commit:
        return False
    from experiments.study import fingerprint

    status = _git("status", "--porcelain", "--", *fingerprint.SOURCE_DIRS)
    if status is None:
        return False
    dirty = [line[3:] for line in status.splitlines() if line[3:].endswith(".py")]
    return not [p for p in dirty if p not in fingerprint.EXCLUDED]

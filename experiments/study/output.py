"""The output directory: which one (`output_dir`), what it may hold (`check_output_path`),
its lock (`take_lock`), the record of the study in it (`prepare_output`, config.json),
and a ``--compare-to`` directory (`check_comparison`)."""

from __future__ import annotations

import json
import os
import sys

from experiments.study.cli import error_text
from experiments.study.config import (StudyConfig, env_declares, identity,
                                      identity_differences, study_env)
from experiments.study.resume import (check_code, git_commit, note_machine, pending_work,
                                      short_list, utc_now)


def output_dir(config: StudyConfig) -> str:
    """The results directory: ``--out``, or ``runs/<env>-<preset>``, except for the paper
    presets: ``runs/<env>-paper`` holds the study of the paper's literal model
    (paper-literal), and the paper preset's study is ``runs/<env>-paper-<variant>`` for
    its model variant (`rlmeta.dyna.PAPER_MODEL_VARIANT`; ``runs/<env>-paper`` while that
    is the literal "as-is")."""
    from rlmeta.dyna import PAPER_MODEL_VARIANT

    if config.out:
        return config.out
    name = config.env.replace(":", "-")
    if config.preset == "paper-literal" or (config.preset == "paper"
                                            and PAPER_MODEL_VARIANT == "as-is"):
        return os.path.join("runs", f"{name}-paper")
    if config.preset == "paper":
        return os.path.join("runs", f"{name}-paper-{PAPER_MODEL_VARIANT}")
    return os.path.join("runs", f"{name}-{config.preset}")


# What an output directory may hold besides a study (created by this program).
_TOLERATED = (".lock",)


def check_output_path(out: str) -> None:
    """Create ``out`` if needed; ValueError (one line) if it cannot hold a study.

    Refused: an existing non-directory, a path that cannot be created, a non-empty
    directory without a study's ``config.json`` (only ``.lock`` is tolerated there).
    An unwritable directory is found when the lock is taken (`experiments.study.lock`).
    """
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out} exists and is not a directory")
    if os.path.isdir(out):
        try:
            names = os.listdir(out)
        except OSError as e:
            raise ValueError(f"cannot read --out {out}: {e.strerror or e}") from None
        if "config.json" not in names and set(names) - set(_TOLERATED):
            raise ValueError(f"{out} is not empty and holds no study; use another --out")
        return
    try:
        os.makedirs(out)
    except OSError as e:
        raise ValueError(f"cannot create --out {out}: {e.strerror or e}") from None


def prepare_output(config: StudyConfig) -> str:
    """Check ``out`` holds this study (or nothing), then record the study there.

    A new study's ``config.json`` gets its identity, package versions, git commit, code
    fingerprint and machine (`note_machine`, also on every resume). An existing one must
    have the same identity (`identity_differences`) and pass `check_code`. ValueError (one
    line) if not; OSError if it cannot be written.
    The caller holds the directory's lock (`experiments.study.lock`).
    """
    from experiments.study import checkpoint, fingerprint

    out = output_dir(config)
    check_output_path(out)
    path = os.path.join(out, "config.json")
    if os.path.exists(path):
        try:
            with open(path) as f:
                record = json.load(f)
            old = record["study"]
            if not isinstance(old, dict):
                raise ValueError("its 'study' is not an object")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path} is unreadable ({e}); use another --out") from None
        diff = identity_differences(old, config)
        if diff:
            raise ValueError(f"{out} holds a different study (differs in: "
                             f"{short_list(diff)}); use another --out or the same options")
        pending = pending_work(config, out)
        changed = check_code(config, out, record, pending)
        if note_machine(record, pending) or changed:
            checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
        return out
    import flax
    import jax
    import optax

    record = {
        "study": identity(config),
        "versions": {"jax": jax.__version__, "flax": flax.__version__,
                     "optax": optax.__version__, "python": sys.version.split()[0]},
        "git_commit": git_commit(),
        "code_fingerprint": fingerprint.code_fingerprint(),
        "env_declares": env_declares(study_env(config, "train")[0]),
        "created": utc_now(),
    }
    note_machine(record, pending_work(config, out))
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    return out


def check_comparison(other: str, out: str) -> None:
    """ValueError (one line) unless ``other`` (``--compare-to``) is another directory
    holding a study's evaluation results."""
    from experiments.study import checkpoint
    from experiments.study.stages import EVAL_CKPT

    if os.path.realpath(other) == os.path.realpath(out):
        raise ValueError(f"--compare-to {other} is this study's own directory")
    if not checkpoint.exists(os.path.join(other, EVAL_CKPT)):
        raise ValueError(f"--compare-to {other}: no evaluation results there "
                         f"({EVAL_CKPT}); run its --stage evaluate first")


def take_lock(config: StudyConfig):
    """Check the output path and lock it (process 0 only): the held `StudyLock`."""
    from experiments.study.lock import StudyLock

    out = output_dir(config)
    check_output_path(out)
    try:
        return StudyLock(out).acquire()
    except OSError as e:
        raise ValueError(f"cannot write to --out {out}: {error_text(e)}") from None

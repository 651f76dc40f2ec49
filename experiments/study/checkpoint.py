"""Atomic, integrity-checked checkpoint files, one generation back.

A checkpoint is ``MAGIC + sha256(payload) + "\\n" + payload`` with a msgpack payload
(flax.serialization). Writes go to a temporary file in the same directory, are fsynced,
then renamed over the old file (and the directory fsynced), so a crash at any moment
leaves either the old or the new checkpoint, never a mix.

Every `save` first keeps the file it replaces, if that one is good, as
``<path>.prev`` (written the same way), so the previous batch survives a damaged latest
file (a copy, a sync, a bad commit). `load` reads the latest file; when it is missing
or fails its checksum or cannot be parsed, it falls back to ``<path>.prev`` with a
one-line warning: the bad file is kept, renamed ``<path>.corrupt-<UTC time>`` (never
deleted or overwritten), and the previous one is copied back as the latest, so the
study redoes one batch. With ``readonly=True`` (``--stage status``, another study's
results) it only says which fallback it would make and changes nothing. When both
files are bad (or the latest is bad and there is no previous one) it raises
`CheckpointError` and changes nothing.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from typing import Any, Callable

from flax import serialization

MAGIC = b"RLMETA-CKPT-1\n"
PREV_SUFFIX = ".prev"
CORRUPT_SUFFIX = ".corrupt-"


class CheckpointError(RuntimeError):
    """A checkpoint exists but cannot be trusted."""


def _fsync_dir(directory: str) -> None:
    """fsync ``directory`` (so a rename in it survives a crash)."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (write, fsync, rename, fsync dir).

    If writing fails (no space left, an I/O error) the temporary file is removed, ``path``
    keeps its previous content, and an OSError (same errno) is raised whose message names
    ``path`` and says so.
    """
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        state = "is unchanged" if os.path.exists(path) else "was not created"
        raise OSError(e.errno, f"cannot write {path} ({e.strerror or e}); the file {state}"
                      ) from e
    _fsync_dir(directory)


def atomic_write_text(path: str, text: str) -> None:
    """`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode())


def prev_path(path: str) -> str:
    """Where `save` keeps the checkpoint that ``path`` held before its latest write."""
    return path + PREV_SUFFIX


def exists(path: str) -> bool:
    """Whether there is a checkpoint at ``path``: the latest file or its previous one
    (a latest file lost to a bad copy still leaves a checkpoint to resume from)."""
    return os.path.exists(path) or os.path.exists(prev_path(path))


def _encode(tree: Any) -> bytes:
    """The bytes of a checkpoint file holding ``tree``."""
    payload = serialization.msgpack_serialize(serialization.to_state_dict(tree))
    return MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload


def _problem(blob: bytes) -> str | None:
    """What is wrong with the bytes of a checkpoint file (None: header and checksum are
    good)."""
    if not blob.startswith(MAGIC):
        return "is not an rlmeta checkpoint (bad header)"
    digest, sep, payload = blob[len(MAGIC):].partition(b"\n")
    if not sep or hashlib.sha256(payload).hexdigest().encode() != digest:
        return "is truncated or corrupted (checksum mismatch)"
    return None


def _read(path: str) -> tuple[Any, str | None]:
    """``(state dict, None)`` of a good file, ``(None, what is wrong)`` otherwise (a
    missing file, a bad header or checksum, a payload that does not parse)."""
    try:
        with open(path, "rb") as f:
            blob = f.read()
    except FileNotFoundError:
        return None, "is missing"
    problem = _problem(blob)
    if problem:
        return None, problem
    try:
        return serialization.msgpack_restore(blob[len(MAGIC) + 65:]), None
    except Exception as e:  # msgpack raises several kinds for a malformed payload
        return None, f"cannot be parsed ({type(e).__name__})"


def describe(tree: Any) -> str:
    """Where a checkpoint of this project stands, for the fallback warning: the batches
    done (``{"next_batch": n, ...}``: meta-training) or the runs recorded per entry
    (``{"results": {name: {"score": [...]}}}``: evaluation, ablation), e.g.
    ``"batch 3 done, batch 4 to redo"`` or ``"4 runs done: K=0 2, K=16 2"``."""
    if isinstance(tree, dict) and "next_batch" in tree:
        n = int(tree["next_batch"])
        return f"batch {n} done, batch {n + 1} to redo"
    if isinstance(tree, dict) and isinstance(tree.get("results"), dict):
        counts = {name: len(r.get("score", ())) if isinstance(r, dict) else 0
                  for name, r in tree["results"].items()}
        counts = {name: n for name, n in counts.items() if n}
        if not counts:
            return "no runs done"
        return f"{sum(counts.values())} runs done: " + ", ".join(
            f"{name} {n}" for name, n in counts.items())
    return "its previous state"


def _warn(message: str) -> None:
    """`load`'s default ``warn``: one ``warning: ...`` line on stderr."""
    print(f"warning: {message}", file=sys.stderr)


def _quarantine(path: str) -> str:
    """Rename the bad file ``path`` to ``<path>.corrupt-<UTC time>`` (a name not taken;
    nothing is overwritten); the new name."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target, n = f"{path}{CORRUPT_SUFFIX}{stamp}", 1
    while os.path.exists(target):
        n += 1
        target = f"{path}{CORRUPT_SUFFIX}{stamp}-{n}"
    os.rename(path, target)
    _fsync_dir(os.path.dirname(os.path.abspath(path)))
    return target


def save(path: str, tree: Any) -> None:
    """Serialise a pytree of arrays/scalars/dicts (flax state dict) to ``path``, keeping
    the file it replaces as ``<path>.prev`` (both atomic: a crash between the two leaves
    the old file in both places).

    A file at ``path`` that fails its checksum is not made the previous one: it is kept
    as ``<path>.corrupt-<UTC time>`` and ``<path>.prev`` stays as it is. An OSError
    (no space left) names the file it could not write; both files are then unchanged.
    """
    blob = _encode(tree)
    if os.path.exists(path):
        with open(path, "rb") as f:
            old = f.read()
        if _problem(old) is None:
            atomic_write_bytes(prev_path(path), old)
        else:
            _warn(f"{path} {_problem(old)}: kept as {_quarantine(path)}")
    atomic_write_bytes(path, blob)


def load(path: str, readonly: bool = False,
         warn: Callable[[str], None] | None = None) -> Any:
    """Read the checkpoint at ``path`` (as a state dict), falling back to
    ``<path>.prev`` when the latest file is missing, fails its checksum or cannot be
    parsed.

    A fallback is reported as one line through ``warn`` (default: ``warning: ...`` on
    stderr) naming both files and where the previous one stands (`describe`). Unless
    ``readonly``, the bad file is renamed ``<path>.corrupt-<UTC time>`` and the previous
    checkpoint copied back to ``path`` (atomically), so later loads and saves see a good
    latest file; ``readonly`` changes nothing on disk and says what a resume would do.
    `CheckpointError` (and nothing changed) if neither file is good; FileNotFoundError
    if neither exists.
    """
    tree, problem = _read(path)
    if problem is None:
        return tree
    prev = prev_path(path)
    prev_tree, prev_problem = _read(prev)
    if prev_problem is not None:
        if problem == "is missing" and prev_problem == "is missing":
            raise FileNotFoundError(2, f"no checkpoint {path}", path)
        if prev_problem == "is missing":
            raise CheckpointError(f"{path} {problem} and there is no {prev} to fall back "
                                  "to: restore it or delete it to restart that stage")
        raise CheckpointError(f"{path} {problem} and {prev} {prev_problem}: nothing was "
                              "changed; restore one of them or delete both to restart "
                              "that stage")
    where = describe(prev_tree)
    if readonly:
        message = f"{path} {problem}: a resume would fall back to {prev} ({where})"
    else:
        kept = f"kept as {_quarantine(path)}; " if problem != "is missing" else ""
        with open(prev, "rb") as f:
            atomic_write_bytes(path, f.read())
        message = f"{path} {problem} ({kept}resuming from {prev}: {where})"
    (warn or _warn)(message)
    return prev_tree

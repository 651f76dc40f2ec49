"""Atomic, integrity-checked checkpoint files.

A checkpoint is ``MAGIC + sha256(payload) + "\\n" + payload`` with a msgpack payload
(flax.serialization). Writes go to a temporary file in the same directory, are fsynced,
then renamed over the old file (and the directory fsynced), so a crash at any moment
leaves either the old or the new checkpoint, never a mix. A file whose hash does not
match (truncated, corrupted) raises `CheckpointError` instead of being silently
restarted or overwritten.
"""

from __future__ import annotations

import hashlib
import os
from typing import Any

from flax import serialization

MAGIC = b"RLMETA-CKPT-1\n"


class CheckpointError(RuntimeError):
    """A checkpoint exists but cannot be trusted."""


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
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: str, text: str) -> None:
    """`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode())


def save(path: str, tree: Any) -> None:
    """Serialise a pytree of arrays/scalars/dicts (flax state dict) to ``path``."""
    payload = serialization.msgpack_serialize(serialization.to_state_dict(tree))
    digest = hashlib.sha256(payload).hexdigest().encode()
    atomic_write_bytes(path, MAGIC + digest + b"\n" + payload)


def load(path: str) -> Any:
    """Read a checkpoint written by `save` (as a state dict); `CheckpointError` if bad."""
    with open(path, "rb") as f:
        blob = f.read()
    if not blob.startswith(MAGIC):
        raise CheckpointError(f"{path} is not an rlmeta checkpoint (bad header)")
    digest, sep, payload = blob[len(MAGIC):].partition(b"\n")
    if not sep or hashlib.sha256(payload).hexdigest().encode() != digest:
        raise CheckpointError(
            f"{path} is truncated or corrupted (checksum mismatch); "
            "restore it or delete it to restart that stage"
        )
    return serialization.msgpack_restore(payload)

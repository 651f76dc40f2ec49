"""One process per study directory: the ``<out>/.lock`` file.

`StudyLock.acquire` creates ``<out>/.lock`` holding ``{"pid": ..., "host": ...}`` of the
process that works on the directory; `StudyLock.release` removes it (``experiments.run``
releases it in a ``finally``, so also after an error or Ctrl-C). A lock left behind by a
process that no longer runs (killed with SIGKILL, a crashed machine) is *stale*: on the
same host its pid is not alive, and the next process takes it over with a note on
stderr. A lock whose process is alive, or that was taken on another host (whose pids
cannot be checked from here), makes `acquire` raise `LockedError`.

The check-and-create step runs under ``fcntl.flock`` on the directory itself, so two
processes of one host starting together cannot both take (or both take over) the lock.
Across hosts only the ``O_EXCL`` creation protects it; multi-host studies lock from
process 0 only (the only process that writes).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys

try:
    import fcntl
except ImportError:  # not POSIX: the O_EXCL creation alone guards the lock
    fcntl = None

LOCK_NAME = ".lock"


class LockedError(ValueError):
    """Another live process holds the study directory's lock."""


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists on this host (signal 0 probes, sends nothing)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


@contextlib.contextmanager
def _directory_mutex(directory: str):
    """Hold ``flock`` on ``directory`` (short critical sections; no-op without fcntl)."""
    if fcntl is None:
        yield
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError:  # a filesystem without flock (some network ones): O_EXCL only
            pass
        yield
    finally:
        os.close(fd)  # closing releases the flock


def _read(path: str) -> dict | None:
    """The lock's owner, ``None`` if the file is gone, ``{}`` if unreadable."""
    try:
        with open(path) as f:
            owner = json.load(f)
        return owner if isinstance(owner, dict) else {}
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}


class StudyLock:
    """The lock of one study directory (see the module docstring)."""

    def __init__(self, directory: str):
        self.directory = directory
        self.path = os.path.join(directory, LOCK_NAME)
        self.held = False
        self.owner = {"pid": os.getpid(), "host": socket.gethostname()}

    def acquire(self) -> "StudyLock":
        """Take the lock (taking over a stale one) or raise `LockedError`.

        OSError (an unwritable directory) propagates.
        """
        with _directory_mutex(self.directory):
            owner = _read(self.path)
            if owner is not None:
                pid, host = owner.get("pid"), owner.get("host")
                if not isinstance(pid, int) or not isinstance(host, str):
                    # Written under the mutex, so a partial file is a writer killed
                    # mid-write: stale.
                    note = f"{self.path} is unreadable (a process killed while writing it?)"
                elif host != self.owner["host"]:
                    raise LockedError(
                        f"{self.directory} is locked by pid {pid} on host {host} "
                        f"({self.path}); if no process there works on it any more, "
                        "delete the lock file")
                elif pid_alive(pid) and pid != self.owner["pid"]:
                    raise LockedError(
                        f"{self.directory} is in use by another process (pid {pid}, "
                        f"lock {self.path}); wait for it to end or stop it (if pid {pid} "
                        "is not a study, delete the lock file)")
                elif pid == self.owner["pid"]:
                    # Not taken by this object: a dead process whose pid was reused.
                    note = f"the lock of {self.directory} names this process's own pid {pid}"
                else:
                    note = f"process {pid} that locked {self.directory} is not running"
                print(f"note: {note}; taking over its lock", file=sys.stderr)
                os.unlink(self.path)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            try:
                os.write(fd, json.dumps(self.owner).encode())
                os.fsync(fd)
            except OSError:
                os.close(fd)
                with contextlib.suppress(OSError):
                    os.unlink(self.path)
                raise
            os.close(fd)
        self.held = True
        return self

    def release(self) -> None:
        """Remove the lock if this process holds it (idempotent, never raises)."""
        if not self.held:
            return
        self.held = False
        with contextlib.suppress(OSError):
            if _read(self.path) == self.owner:
                os.unlink(self.path)

    def __enter__(self) -> "StudyLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


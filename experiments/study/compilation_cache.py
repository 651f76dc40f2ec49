"""The commands' persistent compilation cache: a command that resumes a study (or runs a
probe, a headroom study, a report) reads the programs an earlier command compiled back
from disk instead of compiling them again. A long study's programs take minutes to
compile at XLA's default optimisation (a population's meta-training play over five
minutes on two cores), and every resume, every session, paid that again.

Where (`cache_dir`): ``$RLMETA_COMPILATION_CACHE`` if set (``off``: no cache); else JAX's
own setting if the caller made one (``JAX_COMPILATION_CACHE_DIR``: the test suite shares
one cache between its processes); else ``~/.cache/rlmeta/jax/<machine>``, one folder per
CPU kind (`experiments.study.fingerprint.machine`), since XLA:CPU compiles for the host's
instruction set and a shared home directory may serve several kinds.

A program read back is the executable that was compiled, so its results are the same
bits. Only programs whose compile took `MIN_COMPILE_SECONDS` or more are written; the
folder is not size-capped (JAX's cap needs the `filelock` package), a study's programs
take tens of MB, and it can be deleted at any time. Benchmarks do not enable it: they
time compiles.
"""

from __future__ import annotations

import hashlib
import json
import os

ENV_VAR = "RLMETA_COMPILATION_CACHE"
MIN_COMPILE_SECONDS = 1.0


def cache_dir(environ, configured: str | None, machine: dict, home: str) -> str | None:
    """The cache folder for a command (None: no cache), from ``environ``'s
    `ENV_VAR`, JAX's ``configured`` folder, the ``machine`` (`fingerprint.machine`) and
    the user's ``home`` (see the module docstring)."""
    value = environ.get(ENV_VAR)
    if value is not None:
        if value.strip() == "":
            raise ValueError(f"{ENV_VAR} is empty: set a folder, or 'off' for no cache")
        return None if value.strip().lower() == "off" else value
    if configured:
        return configured
    key = hashlib.sha256(json.dumps(machine, sort_keys=True).encode()).hexdigest()[:12]
    return os.path.join(home, ".cache", "rlmeta", "jax", key)


def enable() -> str | None:
    """Point JAX's persistent compilation cache at `cache_dir` (before the command's
    first compile) and return the folder, or None where it is off (`ENV_VAR` ``off``
    turns off JAX's own setting too)."""
    import jax

    from experiments.study.fingerprint import machine

    configured = jax.config.jax_compilation_cache_dir
    path = cache_dir(os.environ, configured, machine(), os.path.expanduser("~"))
    if path is None:
        jax.config.update("jax_enable_compilation_cache", False)
    elif path != configured:  # ours, with our thresholds (a caller's are left as set)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path

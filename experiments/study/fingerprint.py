"""The code fingerprint of a study: which program computed its checkpoints.

`code_fingerprint` hashes every ``rlmeta/**/*.py`` and ``experiments/**/*.py`` source
(relative path and bytes) except the reports, `EXCLUDED` (``experiments/study/report.py``,
``experiments/ablation/report.py``: a report is a pure function of the checkpoints, so it
may be re-run under newer code), plus the jax and jaxlib versions. ``experiments.run``
records it in ``config.json`` and compares it on resume (docs/studies.md).

`machine` describes the CPU that computes: XLA:CPU compiles for the host's instruction
set (vector width, fused multiply-add), so the same program and seed give the same bits
only on the same kind of CPU. ``config.json`` lists the machines a study's batches ran on.
"""

from __future__ import annotations

import hashlib
import os
import platform
from importlib import metadata

SOURCE_DIRS = ("rlmeta", "experiments")
EXCLUDED = ("experiments/study/report.py", "experiments/ablation/report.py")
VERSIONED = ("jax", "jaxlib")
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def code_fingerprint(root: str | None = None) -> dict:
    """``{"sha256", "files": {relative path: sha256}, "versions": {jax, jaxlib}}``.

    ``sha256`` covers the sorted per-file hashes (with their paths) and the versions, so
    two fingerprints are equal exactly when the files, their paths and the versions are.
    """
    root = REPO_ROOT if root is None else root
    files = {}
    for top in SOURCE_DIRS:
        for directory, dirnames, names in os.walk(os.path.join(root, top)):
            dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
            for name in names:
                if not name.endswith(".py"):
                    continue
                path = os.path.join(directory, name)
                rel = os.path.relpath(path, root).replace(os.sep, "/")
                if rel in EXCLUDED:
                    continue
                with open(path, "rb") as f:
                    files[rel] = hashlib.sha256(f.read()).hexdigest()
    versions = {p: _version(p) for p in VERSIONED}
    total = hashlib.sha256()
    for rel in sorted(files):
        total.update(f"{rel}\0{files[rel]}\n".encode())
    for package in VERSIONED:
        total.update(f"{package}=={versions[package]}\n".encode())
    return {"sha256": total.hexdigest(), "files": dict(sorted(files.items())),
            "versions": versions}


def changes(old: dict, new: dict) -> list[str]:
    """What differs from fingerprint ``old`` to ``new``: file paths (with ``(new)`` or
    ``(removed)``) and ``"<package> <old> -> <new>"`` version changes."""
    out = []
    old_files, new_files = old.get("files", {}), new.get("files", {})
    for rel in sorted(set(old_files) | set(new_files)):
        if rel not in old_files:
            out.append(f"{rel} (new)")
        elif rel not in new_files:
            out.append(f"{rel} (removed)")
        elif old_files[rel] != new_files[rel]:
            out.append(rel)
    old_versions, new_versions = old.get("versions", {}), new.get("versions", {})
    for package in sorted(set(old_versions) | set(new_versions)):
        if old_versions.get(package) != new_versions.get(package):
            out.append(f"{package} {old_versions.get(package)} -> {new_versions.get(package)}")
    if not out and old.get("sha256") != new.get("sha256"):
        out.append("the fingerprint (same files and versions, other hash scheme)")
    return out


# The host features that change XLA:CPU's float rounding (x86: vector width, FMA; Arm:
# NEON/SVE). Recorded, not the whole flag list, so that two hosts compare equal exactly
# when these do.
ROUNDING_FEATURES = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16",
                     "amx_tile", "asimd", "sve", "sve2")


def _cpuinfo(text: str) -> tuple[str | None, set[str]]:
    """(CPU model name, feature flags) from ``/proc/cpuinfo`` text (x86 or Arm Linux)."""
    model, flags = None, set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "cpu model") and model is None:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    return model, flags


def machine(cpuinfo: str | None = None) -> dict:
    """``{"cpu", "arch", "features", "backend"}``: the CPU model name, its architecture,
    which of `ROUNDING_FEATURES` it has, and JAX's default backend (``"cpu"``, ``"gpu"``).

    ``cpuinfo``: ``/proc/cpuinfo``'s text (read when None; elsewhere than Linux the model
    falls back to `platform.processor` and the features are unknown, an empty list).
    """
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ""
    model, flags = _cpuinfo(cpuinfo)
    import jax

    return {"cpu": model or platform.processor() or "unknown", "arch": platform.machine(),
            "features": [f for f in ROUNDING_FEATURES if f in flags],
            "backend": jax.default_backend()}

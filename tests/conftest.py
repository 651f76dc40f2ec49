"""Test-session setup: four XLA CPU devices, so the sharded path runs in the tests.

Must run before jax initialises its backend (conftest is imported before test modules).
Arrays not explicitly sharded live on device 0, so single-device tests are unaffected.
"""

import os

import pytest

flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=4".strip()


@pytest.fixture(scope="session")
def run_env(tmp_path_factory):
    """Subprocess env sharing one persistent compilation cache across the runs."""
    from helpers import REPO  # imported here: helpers imports jax, after XLA_FLAGS above

    env = dict(os.environ)
    env.update(
        JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp("jax-cache")),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""),
        # The CLI splits batches over one CPU device per core; fix it at 2 (CI has 2).
        # The CLI tests check the study's plumbing (outputs, resume, errors), not kernel
        # numerics (the in-process tests do, fully optimised), so their subprocesses
        # skip XLA's backend optimisation: ~25% less CPU per smoke study (compile-bound).
        XLA_FLAGS="--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0",
    )
    return env

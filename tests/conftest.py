"""Test-session setup: four XLA CPU devices, so the sharded path runs in the tests, and
unoptimised XLA compiles (below).

Must run before jax initialises its backend (conftest is imported before test modules).
Arrays not explicitly sharded live on device 0, so single-device tests are unaffected.
"""

import os
import shutil
import tempfile

import pytest

flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in flags:
    flags = f"{flags} --xla_force_host_platform_device_count=4"
# The suite is compile-bound: XLA's backend optimisation is half of a Dyna phase's compile
# time, and its newer fusion emitters a fifth of the rest. Tests compare our programs with
# each other, with Gymnasium/gymnax and with closed-form answers, so they compile without
# both (TEST_COMPILE_FLAGS); the one comparison with numbers recorded at the studies'
# settings (tests/test_golden.py) compiles its program with helpers.FULL_OPTIMIZATION,
# which restores XLA's defaults for that jit.
TEST_COMPILE_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
if "xla_backend_optimization_level" not in flags:
    flags = f"{flags} {TEST_COMPILE_FLAGS}"
os.environ["XLA_FLAGS"] = flags.strip()
# One persistent compilation cache for the whole test run, shared by both xdist workers
# and the CLI subprocesses (`run_env`): many files compile the same small programs (a
# tiny Dyna phase, a smoke study's batch), and a program compiled once is then read back
# (the same executable, so the same bits). Removed at the end of the run.
CACHE_DIR = os.path.join(tempfile.gettempdir(), "rlmeta-test-jax-cache-"
                         + os.environ.get("PYTEST_XDIST_TESTRUNUID", str(os.getpid())))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", CACHE_DIR)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")


def pytest_sessionfinish(session, exitstatus):
    """The controller (not an xdist worker) removes the run's compilation cache."""
    if not hasattr(session.config, "workerinput"):
        shutil.rmtree(CACHE_DIR, ignore_errors=True)


@pytest.fixture(scope="session")
def run_env():
    """Subprocess env sharing the run's persistent compilation cache (`CACHE_DIR`)."""
    from helpers import REPO  # imported here: helpers imports jax, after XLA_FLAGS above

    env = dict(os.environ)
    env.update(
        JAX_COMPILATION_CACHE_DIR=os.environ["JAX_COMPILATION_CACHE_DIR"],
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
        PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""),
        # The CLI splits batches over one CPU device per core; fix it at 2 (CI has 2).
        # Unoptimised compiles, as in this process (above).
        XLA_FLAGS=f"--xla_force_host_platform_device_count=2 {TEST_COMPILE_FLAGS}",
    )
    return env

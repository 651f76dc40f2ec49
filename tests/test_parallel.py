"""Meshes over the batch axis, and a batch sharded over 2 processes equal to one process.

(The sharded Dyna batch against the single-device one is in tests/test_golden.py, which
already runs the single-device golden batch.)"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta.parallel import batch_mesh, host_device_flag, shard_runs


def test_shard_runs_splits_the_batch_over_the_devices():
    """A batch of 8 runs over the 4 test devices (tests/conftest.py): each device holds
    its own 2 runs, and every run equals the same run under a plain vmap."""
    from distributed_worker import run_one

    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    mesh = batch_mesh(8)
    x, steps = jax.jit(shard_runs(run_one, (0, None), mesh))(keys, 0.5)
    x_plain, steps_plain = jax.jit(jax.vmap(run_one, in_axes=(0, None)))(keys, 0.5)
    assert len(set(np.asarray(steps_plain).tolist())) > 1  # the runs' loops differ
    assert x.sharding.device_set == set(jax.devices()) and len(jax.devices()) == 4
    for shard in x.addressable_shards:
        assert shard.data.shape == (2, 3)
        np.testing.assert_allclose(np.asarray(shard.data), np.asarray(x_plain)[shard.index],
                                   rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(steps), np.asarray(steps_plain))


def test_host_device_flag(monkeypatch):
    """One CPU device per core unless XLA_FLAGS already sets a count (then untouched)."""
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_thunk_runtime=true")
    monkeypatch.setattr(os, "cpu_count", lambda: 6)
    host_device_flag()
    assert os.environ["XLA_FLAGS"] == ("--xla_cpu_use_thunk_runtime=true "
                                       "--xla_force_host_platform_device_count=6")
    host_device_flag(3)  # already set: left alone
    assert os.environ["XLA_FLAGS"].endswith("device_count=6")
    monkeypatch.delenv("XLA_FLAGS")
    host_device_flag(3)
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=3"


def test_batch_mesh_divides():
    assert batch_mesh(8).size == 4
    assert batch_mesh(6).size == 3
    assert batch_mesh(7).size == 1


def test_shard_runs_rejects_other_axes():
    with pytest.raises(ValueError):
        shard_runs(lambda x: x, (1,), batch_mesh(4))


def test_two_processes_equal_one(tmp_path):
    """Two processes (jax.distributed, 2 CPU devices each) sharding one batch over all 4
    devices gather the same result, in both processes, as one process alone."""
    import socket
    import subprocess
    import sys

    from distributed_worker import run_one

    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = str(s.getsockname()[1])
    worker = os.path.join(os.path.dirname(__file__), "distributed_worker.py")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
         os.environ.get("PYTHONPATH", "")])}
    outs = [str(tmp_path / f"p{i}.npy") for i in range(2)]
    procs = [subprocess.Popen([sys.executable, worker, port, str(i), outs[i]], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    logs = [p.communicate(timeout=240)[0] for p in procs]
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-3000:]
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    x, steps = jax.jit(jax.vmap(run_one, in_axes=(0, None)))(keys, 0.5)
    expected = np.concatenate([np.asarray(x).ravel(), np.asarray(steps, np.float32)])
    assert len(set(np.asarray(steps).tolist())) > 1  # the runs' loops really differ
    for out in outs:
        np.testing.assert_allclose(np.load(out), expected, rtol=1e-6, atol=1e-7)

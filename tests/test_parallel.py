"""Meshes over the batch axis, and a batch sharded over 2 processes equal to one process.

(The sharded Dyna batch against the single-device one is in tests/test_golden.py, which
already runs the single-device golden batch.)"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta.parallel import batch_mesh, shard_runs


def test_four_devices_available():
    assert len(jax.devices()) == 4  # set by tests/conftest.py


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

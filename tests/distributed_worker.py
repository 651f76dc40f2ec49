"""One process of the two-process test in tests/test_parallel.py (not a test module).

    python tests/distributed_worker.py PORT PROCESS_ID OUT.npy

Joins a 2-process run on localhost (2 CPU devices each), runs `runs_fn` over a batch of
8 keys sharded over all 4 devices with `shard_runs`, gathers it with `to_host` and saves
the global result.
"""

from __future__ import annotations

import os
import sys

if __name__ == "__main__":  # a worker process; imported by a test, leave its devices be
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402


def run_one(key, scale):
    """A run whose loop length depends on its key (like early stopping under vmap)."""
    steps = jax.random.randint(key, (), 1, 20)

    def body(carry):
        i, x, k = carry
        k, sub = jax.random.split(k)
        return i + 1, x * 0.9 + scale * jax.random.normal(sub, (3,)), k

    _, x, _ = jax.lax.while_loop(lambda c: c[0] < steps, body, (0, jnp.zeros(3), key))
    return x, steps


def main(port: str, process_id: int, out: str) -> None:
    from rlmeta.parallel import batch_mesh, initialize_distributed, is_main_process, \
        shard_runs, to_host

    initialize_distributed(f"localhost:{port}", 2, process_id)
    assert jax.device_count() == 4 and jax.local_device_count() == 2
    mesh = batch_mesh(8)
    assert mesh.size == 4
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    result = to_host(jax.jit(shard_runs(run_one, (0, None), mesh))(np.asarray(keys), 0.5))
    assert is_main_process() == (process_id == 0)
    np.save(out, np.concatenate([result[0].ravel(), result[1].astype(np.float32)]))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3])

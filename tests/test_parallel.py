"""The batch of runs sharded over 4 CPU devices equals the single-device batch."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta.dyna import make_dyna
from helpers import tiny_config
from rlmeta.envs import make
from rlmeta.model import ModelConfig
from rlmeta.parallel import batch_mesh, shard_runs


def test_four_devices_available():
    assert len(jax.devices()) == 4  # set by tests/conftest.py


def test_batch_mesh_divides():
    assert batch_mesh(8).size == 4
    assert batch_mesh(6).size == 3
    assert batch_mesh(7).size == 1


def test_sharded_runs_equal_single_device():
    env, params = make("mountaincar", "paper-train")
    config = tiny_config(total_steps=400, model=ModelConfig(max_epochs=3))
    dyna = make_dyna(env, config)
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    ks = jnp.array([[0, 0], [0, 4], [0, 16], [0, 32]] * 2)
    single = jax.jit(jax.vmap(dyna.run, in_axes=(0, None, 0)))(keys, params, ks)
    mesh = batch_mesh(8)
    sharded = jax.jit(shard_runs(dyna.run, (0, None, 0), mesh))(keys, params, ks)
    state_1, stats_1, score_1 = single
    state_4, stats_4, score_4 = sharded
    assert len(score_4.sharding.device_set) == 4
    chex.assert_trees_all_close(state_4.agent.params, state_1.agent.params, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(score_4, score_1, atol=1e-4)
    for field in ["num_episodes", "model_epochs", "synthetic_updates", "real_updates"]:
        np.testing.assert_array_equal(getattr(stats_4, field), getattr(stats_1, field))


def test_shard_runs_rejects_other_axes():
    with pytest.raises(ValueError):
        shard_runs(lambda x: x, (1,), batch_mesh(4))

"""`rlmeta.compaction.while_loop` on a toy loop against the plain vmap, and `rlmeta.tree`."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta import compaction, tree
from rlmeta.compaction import CompactionConfig


def _collatz_steps(context, carry):
    """A loop whose trip count differs per lane: Collatz steps from ``start``, with a
    running sum that reads the (batched) context."""
    x, steps, total = carry
    x = jnp.where(x % 2 == 0, x // 2, 3 * x + 1)
    return x, steps + 1, total + context["weight"] * x


def _still_going(carry):
    x, steps, _ = carry
    return jnp.logical_and(x != 1, steps < 200)


def _loop(config):
    def run(weight, start):
        context = {"weight": weight}
        carry = (start, jnp.int32(0), jnp.float32(0.0))
        return compaction.while_loop(_still_going, _collatz_steps, context, carry, config)
    return run


@pytest.mark.parametrize("config", [CompactionConfig(lanes=1, full_width_above=1.0),
                                    CompactionConfig(lanes=3, full_width_above=0.5),
                                    CompactionConfig()],
                         ids=["1-lane", "3-lanes-wide-first", "default"])
def test_compacted_loop_equals_plain_vmap_and_solo(config):
    starts = jnp.array([1, 2, 3, 6, 7, 9, 27, 97, 871, 5], jnp.int32)  # 0 to 178 steps
    weights = jnp.linspace(0.5, 2.0, starts.shape[0])
    plain = jax.jit(jax.vmap(_loop(CompactionConfig(enabled=False))))(weights, starts)
    compact = jax.jit(jax.vmap(_loop(config)))(weights, starts)
    steps = np.asarray(plain[1])
    assert len(set(steps.tolist())) > 5 and steps.max() == 178  # lanes really differ
    chex.assert_trees_all_equal(plain, compact)  # integer-exact, float sums in one order
    for i in (0, 6, 8):  # and lane i equals the loop run alone (no vmap: lax.while_loop)
        alone = jax.jit(_loop(config))(weights[i], starts[i])
        chex.assert_trees_all_equal(jax.tree.map(lambda x: x[i], compact), alone)


def test_unbatched_arguments_are_broadcast():
    starts = jnp.array([3, 7, 27], jnp.int32)
    run = _loop(CompactionConfig(lanes=2))
    shared = jax.jit(jax.vmap(run, in_axes=(None, 0)))(jnp.float32(1.5), starts)
    each = jax.jit(jax.vmap(run))(jnp.full((3,), 1.5), starts)
    chex.assert_trees_all_equal(shared, each)


def test_config_validation():
    with pytest.raises(ValueError, match="compaction.lanes"):
        CompactionConfig(lanes=0)
    with pytest.raises(ValueError, match="full_width_above"):
        CompactionConfig(full_width_above=-0.1)


def test_tree_select_scalar_and_per_run_predicates():
    a = {"w": jnp.ones((3, 2, 2)), "b": jnp.ones((3,))}
    b = {"w": jnp.zeros((3, 2, 2)), "b": jnp.zeros((3,))}
    chex.assert_trees_all_equal(tree.select(True, a, b), a)
    chex.assert_trees_all_equal(tree.select(jnp.bool_(False), a, b), b)
    picked = tree.select(jnp.array([True, False, True]), a, b)
    np.testing.assert_array_equal(picked["b"], [1, 0, 1])
    np.testing.assert_array_equal(picked["w"][:, 0, 0], [1, 0, 1])
    assert picked["w"].shape == (3, 2, 2)

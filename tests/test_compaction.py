"""`rlmeta.compaction.while_loop` and `cond` on toy functions against the plain vmap, and
`rlmeta.tree`."""

from __future__ import annotations

import chex
import jax
import jax.extend.core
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


def _primitives(jaxpr, names=None):
    """Names of every primitive in ``jaxpr`` and its sub-jaxprs."""
    names = set() if names is None else names
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            _primitives(sub, names)
    return names


def test_a_batch_no_wider_than_a_chunk_runs_whole():
    """At most ``lanes`` lanes: one chunk would be the whole batch, so the rule runs the
    plain vmap's loop (no wide-or-chunks cond, no gathers) and equals it bit for bit."""
    starts = jnp.array([1, 27, 97], jnp.int32)
    weights = jnp.array([0.5, 1.0, 2.0])
    plain = jax.vmap(_loop(CompactionConfig(enabled=False)))
    small = jax.vmap(_loop(CompactionConfig(lanes=3)))
    chex.assert_trees_all_equal(jax.jit(plain)(weights, starts), jax.jit(small)(weights, starts))
    assert "cond" not in _primitives(jax.make_jaxpr(small)(weights, starts).jaxpr)
    wider = jax.vmap(_loop(CompactionConfig(lanes=2)))  # 3 lanes > 2: compacts
    assert "cond" in _primitives(jax.make_jaxpr(wider)(weights, starts).jaxpr)


def test_unbatched_arguments_are_broadcast():
    starts = jnp.array([3, 7, 27], jnp.int32)
    run = _loop(CompactionConfig(lanes=2))
    shared = jax.jit(jax.vmap(run, in_axes=(None, 0)))(jnp.float32(1.5), starts)
    each = jax.jit(jax.vmap(run))(jnp.full((3,), 1.5), starts)
    chex.assert_trees_all_equal(shared, each)


def _costly(x):
    """A branch whose runs are counted (a host callback runs only where it executes)."""
    jax.debug.callback(lambda: _CALLS.append(1))
    return {"a": jnp.sin(x["a"]) * 3.0 + x["b"], "b": x["b"] - 1.0}


def _cheap(x):
    return {"a": x["a"] + 0.5, "b": x["b"]}


_CALLS: list = []


@pytest.mark.parametrize("preds", [[True, False, True], [False, False, False],
                                   [True, True, True]], ids=["mixed", "none", "all"])
@pytest.mark.parametrize("jit", [False, True], ids=["eager", "jit"])
def test_cond_equals_plain_vmap_and_skips_a_branch_no_lane_takes(preds, jit):
    pred = jnp.asarray(preds)
    operand = {"a": jnp.linspace(-1.0, 1.0, 3, dtype=jnp.float32),
               "b": jnp.arange(3, dtype=jnp.float32)}
    ours = jax.vmap(lambda p, x: compaction.cond(p, _costly, _cheap, x))
    plain = jax.vmap(lambda p, x: jax.lax.cond(p, _costly, _cheap, x))
    if jit:
        ours, plain = jax.jit(ours), jax.jit(plain)
    expected = jax.block_until_ready(plain(pred, operand))
    _CALLS.clear()
    got = jax.block_until_ready(ours(pred, operand))
    jax.effects_barrier()
    chex.assert_trees_all_equal(got, expected)  # bit for bit
    assert bool(len(_CALLS)) == any(preds)  # the costly branch ran only if a lane takes it
    for i in range(3):  # and each lane is the unbatched cond's answer
        solo = compaction.cond(pred[i], _costly, _cheap, jax.tree.map(lambda x: x[i], operand))
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], got), solo, rtol=1e-6)


def test_cond_broadcasts_an_unbatched_predicate_or_operand():
    operand = {"a": jnp.float32(0.25), "b": jnp.float32(2.0)}
    batched = {"a": jnp.asarray([0.25, -0.5]), "b": jnp.asarray([2.0, 3.0])}
    got = jax.vmap(lambda p: compaction.cond(p, _costly, _cheap, operand))(jnp.asarray([True, False]))
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[0], got), _costly(operand))
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[1], got), _cheap(operand))
    got = jax.vmap(lambda x: compaction.cond(jnp.bool_(False), _costly, _cheap, x))(batched)
    chex.assert_trees_all_equal(got, jax.vmap(_cheap)(batched))


def test_cond_branches_may_close_over_batched_values():
    # dyna.plan's rollouts read the run's buffers and model from the enclosing scope
    pred = jnp.asarray([True, False, True, False])
    scale = jnp.asarray([1.5, -2.0, 0.5, 3.0])
    steps = jnp.asarray([1, 2, 3, 4], jnp.int32)
    x = jnp.linspace(0.0, 1.0, 4, dtype=jnp.float32)

    def lane(fn, p, s, n, x):
        return fn(p, lambda v: v * s + n.astype(jnp.float32), lambda v: v - s, x)

    ours = jax.jit(jax.vmap(lambda p, s, n, x: lane(compaction.cond, p, s, n, x)))
    plain = jax.jit(jax.vmap(lambda p, s, n, x: lane(jax.lax.cond, p, s, n, x)))
    chex.assert_trees_all_equal(ours(pred, scale, steps, x), plain(pred, scale, steps, x))
    none = jnp.zeros_like(pred)
    chex.assert_trees_all_equal(ours(none, scale, steps, x), x - scale)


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

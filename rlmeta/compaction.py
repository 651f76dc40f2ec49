"""Control flow that, under `jax.vmap`, does the work only of the lanes that need it.

`while_loop` steps only the lanes still going; `cond` (at the end) skips a branch that no
lane takes.

A plain ``vmap`` of `jax.lax.while_loop` runs one loop until the *slowest* lane stops and
masks the stopped ones: a batch of B lanes pays for ``B * max(iterations)`` bodies. The
model's early-stopped training is such a loop (runs keep 1 to 30 epochs), so
`while_loop` here carries a batching rule (`jax.custom_batching.custom_vmap`) that, at
each iteration, gathers the lanes still going, ``lanes`` at a time, runs the body on
them and scatters the results back: the cost follows the lanes still going. While more
than ``full_width_above`` of the batch is going, the body runs on the whole batch
instead (stopped lanes masked, as the plain vmap does): wide batched kernels cost less
per lane than narrow ones on large inputs (model training at D = 140k, B = 32: 0.24 vs
0.35 s per run-epoch on 4 lanes; benchmarks/README.md at commit 9f45cf6).

A batch of at most ``lanes`` lanes always runs whole (one chunk would be the batch),
which is the plain vmap's loop.

Per lane the result is the plain loop's, up to the rounding of batched kernels, which
differs with the number of lanes sharing them. Under nested vmaps only the innermost
uses the rule (the outer one batches the rule's wide-or-chunks `cond` into a select that
runs both): nest batch axes into one instead.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from rlmeta import config_checks as cc
from rlmeta import tree


@dataclasses.dataclass(frozen=True)
class CompactionConfig:
    """How `while_loop` batches under `jax.vmap` (speed only: same per-lane arithmetic).

    Attributes:
      enabled: use the compacting rule; False is the plain vmap of `jax.lax.while_loop`.
      lanes: lanes per chunk once the batch is compacted.
      full_width_above: run the body on the whole batch while more than this fraction
        of it is going (1.0: always compact; 0.0: never, i.e. the plain vmap's cost).
    """

    enabled: bool = True
    lanes: int = 4
    full_width_above: float = 0.75

    def __post_init__(self):
        cc.check_choice("compaction.enabled", self.enabled, (True, False))
        cc.check_count("compaction.lanes", self.lanes)
        cc.check_probability("compaction.full_width_above", self.full_width_above)


def _broadcast_unbatched(axis_size: int, in_batched, tree):
    """``tree`` with every leaf whose ``in_batched`` flag is False broadcast to the batch
    (a `custom_vmap` rule's arguments: batched leaves keep their leading batch axis)."""
    return jax.tree.map(
        lambda batched, x: x if batched else jnp.broadcast_to(x, (axis_size,) + x.shape),
        in_batched, tree)


def while_loop(cond_fun: Callable[[Any], jax.Array], body_fun: Callable[[Any, Any], Any],
               context: Any, init_val: Any, config: CompactionConfig = CompactionConfig()):
    """``while cond_fun(carry): carry = body_fun(context, carry)`` for one lane.

    ``context`` is the lane's read-only data (a pytree of arrays: what the body reads but
    does not change, e.g. a replay buffer); ``init_val`` the loop state. Without vmap it
    is `jax.lax.while_loop`. Under `jax.vmap` (with ``config.enabled``) each iteration
    runs only on the lanes whose ``cond_fun`` still holds (see the module docstring).
    Unbatched arguments are broadcast to the batch.
    """

    def loop(context, carry):
        return jax.lax.while_loop(cond_fun, lambda c: body_fun(context, c), carry)

    if not config.enabled:
        return loop(context, init_val)

    def batched_rule(axis_size: int, in_batched, context, carry):
        context, carry = _broadcast_unbatched(axis_size, tuple(in_batched), (context, carry))
        lanes = min(config.lanes, axis_size)
        num_slots = -(-axis_size // lanes) * lanes
        vmapped_body = jax.vmap(body_fun)
        going = jax.vmap(cond_fun)

        def step_going(carry, active):
            # Lanes still going first (stable order); padding slots hold `axis_size`.
            order = jnp.argsort(~active, stable=True).astype(jnp.int32)
            order = jnp.concatenate(
                [order, jnp.full((num_slots - axis_size,), axis_size, jnp.int32)])

            def chunk(c, carry):
                idx = jax.lax.dynamic_slice_in_dim(order, c * lanes, lanes)  # [lanes] lane ids
                src = jnp.minimum(idx, axis_size - 1)
                take = lambda t: jax.tree.map(lambda x: x[src], t)
                new = vmapped_body(take(context), take(carry))
                # Padding slots and stopped lanes write out of range: dropped.
                dst = jnp.where(jnp.logical_and(idx < axis_size, active[src]), idx, axis_size)
                return jax.tree.map(lambda x, y: x.at[dst].set(y, mode="drop"), carry, new)

            num_chunks = (jnp.sum(active) + lanes - 1) // lanes
            return jax.lax.fori_loop(0, num_chunks, chunk, carry)

        def step_all(carry, active):
            # The whole batch at once (plain-vmap style); stopped lanes keep their state.
            return tree.select(active, vmapped_body(context, carry), carry)

        def step(carry):
            active = going(carry)
            if axis_size <= config.lanes:
                # One chunk would be the whole batch: compacting saves no work (and its
                # gathers would cost some and double the compiled body).
                return step_all(carry, active)
            wide = jnp.sum(active) > config.full_width_above * axis_size
            return jax.lax.cond(wide, step_all, step_going, carry, active)

        carry = jax.lax.while_loop(lambda c: jnp.any(going(c)), step, carry)
        return carry, jax.tree.map(lambda _: True, carry)

    rule = jax.custom_batching.custom_vmap(loop)
    rule.def_vmap(batched_rule)
    return rule(context, init_val)


def cond(pred: jax.Array, true_fun: Callable[[Any], Any], false_fun: Callable[[Any], Any],
         operand: Any):
    """``true_fun(operand) if pred else false_fun(operand)`` for one lane.

    Without vmap it is `jax.lax.cond`. Under `jax.vmap` with a batched ``pred``, a plain
    `jax.lax.cond` becomes a select that computes both branches for every lane; here the
    batch runs ``false_fun`` alone when no lane's ``pred`` holds, and the select of both
    otherwise. Per lane the result is the plain vmap's bit for bit (the same select where
    a lane takes ``true_fun``; where none does, the select would return ``false_fun``'s
    values, which is what is returned). Use it where ``false_fun`` is cheap and whole
    batches often skip ``true_fun`` (the planning of a batch whose K are all 0).

    The branches may close over batched values: each is traced to a jaxpr and its
    captured values pass through the batching rule as explicit arguments (a
    `jax.custom_batching.custom_vmap` function may not close over batched tracers).
    """
    true_jaxpr, out_shape = jax.make_jaxpr(true_fun, return_shape=True)(operand)
    false_jaxpr = jax.make_jaxpr(false_fun)(operand)
    out_tree = jax.tree.structure(out_shape)

    def branch(jaxpr):
        def run(operand, consts):
            out = jax.core.eval_jaxpr(jaxpr.jaxpr, consts, *jax.tree.leaves(operand))
            return jax.tree.unflatten(out_tree, out)
        return run

    run_true, run_false = branch(true_jaxpr), branch(false_jaxpr)

    def plain(pred, operand, true_consts, false_consts):
        return jax.lax.cond(pred, lambda op: run_true(op, true_consts),
                            lambda op: run_false(op, false_consts), operand)

    def batched_rule(axis_size: int, in_batched, pred, operand, true_consts, false_consts):
        pred_batched, operand_batched, true_batched, false_batched = in_batched
        operand = _broadcast_unbatched(axis_size, operand_batched, operand)
        axes = lambda flags: [0 if batched else None for batched in flags]
        true_vmapped = lambda op: jax.vmap(run_true, (0, axes(true_batched)))(op, true_consts)
        false_vmapped = lambda op: jax.vmap(run_false, (0, axes(false_batched)))(
            op, false_consts)
        if not pred_batched:  # one branch for the whole batch, as the plain vmap does
            out = jax.lax.cond(pred, true_vmapped, false_vmapped, operand)
            return out, jax.tree.map(lambda _: True, out)
        both = lambda op: tree.select(pred, true_vmapped(op), false_vmapped(op))
        out = jax.lax.cond(jnp.any(pred), both, false_vmapped, operand)
        return out, jax.tree.map(lambda _: True, out)

    rule = jax.custom_batching.custom_vmap(plain)
    rule.def_vmap(batched_rule)
    return rule(pred, operand, list(true_jaxpr.consts), list(false_jaxpr.consts))

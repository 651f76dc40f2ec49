"""Old vs new double-DQN update, in one process, alternating.

"old" is `rlmeta.dqn`'s update as of bc15a23 (three forward passes through the flax MLP,
`jax.value_and_grad` of the loss), kept verbatim below; "new" is today's `dqn.update`.
Each is the `update_cost.py` loop: a `fori_loop` of ``--steps`` updates (paper network
[64, 32], batch 32, Adam), vmapped over B runs, minibatches drawn from a per-run 1000-row
buffer with all indices drawn before the loop, on one CPU device. Both are compiled
first (`lower().compile()`, timed apart), then called in ``--rounds`` rounds, the order
reversed every other round (A B, B A, ...), each call ended with `block_until_ready`.
Reports microseconds per run per update (best and median over the rounds) of wall time
and of process CPU time (`time.process_time`: less sensitive to other processes on a
shared machine), the ratio old / new (> 1: new is faster), and the largest relative
parameter difference after the loop (same start, same minibatches).

    python benchmarks/dqn_update.py                     # B = 8 and 64, ~3 min
    python benchmarks/dqn_update.py --lanes 16 --rounds 5

Writes ``benchmarks/results/dqn_update.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from rlmeta import tree  # noqa: E402
from rlmeta.buffer import Transition  # noqa: E402
from rlmeta.dqn import DQNConfig, DQNState, make_dqn  # noqa: E402
from rlmeta.networks import MLP  # noqa: E402
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import json_report  # noqa: E402
import update_cost  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
OBS, ACTIONS = update_cost.OBS, update_cost.ACTIONS


def old_update(config: DQNConfig, num_actions: int):
    """`dqn.update` of bc15a23, verbatim (its loss inlined)."""
    network = MLP(config.hidden_sizes, num_actions)
    optimizer = optax.adam(config.learning_rate)

    def q_values(params, obs):
        return network.apply(params, obs)

    def loss(params, target_params, batch: Transition):
        q_all = q_values(params, batch.obs)
        q = jnp.take_along_axis(q_all, batch.action[:, None], axis=1)[:, 0]
        next_action = jnp.argmax(q_values(params, batch.next_obs), axis=1)
        next_q = jnp.take_along_axis(
            q_values(target_params, batch.next_obs), next_action[:, None], axis=1
        )[:, 0]
        target = batch.reward + config.discount * (1.0 - batch.terminated) * next_q
        error = q - jax.lax.stop_gradient(target)
        if config.loss == "huber":
            return jnp.mean(optax.huber_loss(error, delta=1.0))
        return jnp.mean(0.5 * error**2)

    def update(state: DQNState, batch: Transition, active=True):
        value, grads = jax.value_and_grad(loss)(state.params, state.target_params, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        num_updates = state.num_updates + 1
        copy = num_updates % config.target_update_period == 0
        target_params = tree.select(copy, params, state.target_params)
        new = DQNState(params, target_params, opt_state, num_updates)
        active = jnp.asarray(active)
        new = tree.select(active, new, state)
        return new, jnp.where(active, value, 0.0)

    return update


def max_relative_difference(a, b) -> float:
    """Largest ``|a - b| / max|b|`` over the leaves (per leaf)."""
    return max(float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(y)))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def measure(updates: dict, lanes: int, steps: int, rounds: int) -> dict:
    """Time ``updates`` (``{name: update}``, the first the baseline) alternating in one
    process; the JSON record of one B."""
    init = make_dqn(DQNConfig(), OBS, ACTIONS).init
    states = jax.vmap(init)(jax.random.split(jax.random.PRNGKey(0), lanes))
    args = (states, jax.random.PRNGKey(1))
    compiled, compile_s, outputs = {}, {}, {}
    for name, update in updates.items():
        fn = update_cost.looped(lambda s, b, u=update: u(s, b)[0], steps, lanes)
        t0 = time.perf_counter()
        compiled[name] = jax.jit(fn).lower(*args).compile()
        compile_s[name] = time.perf_counter() - t0
        outputs[name] = jax.block_until_ready(compiled[name](*args))  # warm-up
    wall = {name: [] for name in updates}
    cpu = {name: [] for name in updates}
    order = list(updates)
    base = order[0]
    for r in range(rounds):
        for name in (order if r % 2 == 0 else order[::-1]):
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(compiled[name](*args))
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    per = lambda s: s / steps / lanes * 1e6  # seconds per call -> us per run per update
    rec = {"lanes": lanes, "steps": steps, "rounds": rounds, "baseline": base}
    for name in updates:
        r = rec[name] = {
            "compile_s": compile_s[name],
            "wall_us_best": per(min(wall[name])),
            "wall_us_median": per(statistics.median(wall[name])),
            "cpu_us_best": per(min(cpu[name])),
            "cpu_us_median": per(statistics.median(cpu[name])),
            "wall_s_all": wall[name], "cpu_s_all": cpu[name],
            "max_rel_param_diff": max_relative_difference(outputs[name].params,
                                                          outputs[base].params),
            # rounds in which it was faster than the baseline (wall), of all rounds
            "faster_rounds": sum(a < b for a, b in zip(wall[name], wall[base])),
        }
        for stat in ("wall_us_best", "wall_us_median", "cpu_us_best", "cpu_us_median"):
            r[f"ratio_{stat}"] = rec[base][stat] / r[stat]  # > 1: faster than baseline
    return rec


def print_record(rec: dict) -> None:
    print(f"B={rec['lanes']}: us per run per update (best/median), ratio = "
          f"{rec['baseline']} / variant (> 1: faster), {rec['rounds']} rounds")
    for name, r in rec.items():
        if not isinstance(r, dict):
            continue
        print(f"  {name:22s} wall {r['wall_us_best']:6.1f}/{r['wall_us_median']:6.1f} "
              f"({r['ratio_wall_us_best']:.3f}/{r['ratio_wall_us_median']:.3f})  cpu "
              f"{r['cpu_us_best']:6.1f}/{r['cpu_us_median']:6.1f} "
              f"({r['ratio_cpu_us_best']:.3f}/{r['ratio_cpu_us_median']:.3f})  faster in "
              f"{r['faster_rounds']:2d}/{rec['rounds']}  compile {r['compile_s']:5.1f} s  "
              f"max rel param diff {r['max_rel_param_diff']:.1e}", flush=True)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--lanes", type=int, nargs="+", default=[8, 64])
    ap.add_argument("--steps", type=int, default=None,
                    help="updates per timed call (default: 400 at B <= 16, else 150)")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "dqn_update.json")
    args = ap.parse_args(argv)
    config = DQNConfig()
    updates = {"old": old_update(config, ACTIONS), "new": make_dqn(config, OBS, ACTIONS).update}
    records = []
    for lanes in args.lanes:
        steps = args.steps or (400 if lanes <= 16 else 150)
        records.append(measure(updates, lanes, steps, args.rounds))
        print_record(records[-1])
    return json_report.write(
        args.out, "dqn_update", args, jax_version=jax.__version__,
        device=str(jax.devices()[0]), xla_flags=os.environ.get("XLA_FLAGS", ""),
        load_average=os.getloadavg(), results=records)


if __name__ == "__main__":
    main()

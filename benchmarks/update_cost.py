"""Cost of one gradient step per run against the number of vmapped runs (lanes).

Times a `fori_loop` of ``--steps`` steps, vmapped over B runs, of (a) one double-DQN
update (`rlmeta.dqn`, paper config: [64, 32] network, batch 32) and (b) one model Adam
step (`rlmeta.model`: the three LayerNorm subnetworks, batch 32), each on minibatches
drawn uniformly from a per-run 1000-row buffer, on one CPU device. Reports microseconds
per vmapped step and per run: flat per-run costs mean vmapping more runs buys no
throughput on this CPU, and bound what a Dyna phase can reach (K > 0: two DQN updates
per real step). Compile apart; best of ``--repeats``; each call ended with
`block_until_ready`.

    python benchmarks/update_cost.py                    # ~2 min
    python benchmarks/update_cost.py --lanes 1 16 --steps 500

Writes ``benchmarks/results/update_cost.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from rlmeta import buffer as replay  # noqa: E402
from rlmeta.dqn import DQNConfig, make_dqn  # noqa: E402
from rlmeta.model import ModelConfig, make_model  # noqa: E402
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import json_report  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
OBS, ACTIONS, ROWS = 2, 3, 1000  # MountainCar sizes


def looped(step_fn, steps: int, lanes: int):
    """jit-able ``(states, key) -> states``: ``steps`` steps of ``step_fn`` per run.

    The minibatch indices of all steps are drawn before the loop, as the Dyna loop draws
    them (`rlmeta.buffer.indices_for_size`): a `randint` inside the loop body would add
    threefry's small `while` loops to every step (5-9 us per run at B = 16 in a
    same-process A/B), which the measured functions do not pay in a real run.
    """
    def run(states, key):
        data = jax.random.normal(key, (lanes, ROWS, replay.row_width(OBS)))
        data = data.at[..., OBS].set(jnp.floor(jnp.abs(data[..., OBS]) % ACTIONS))

        def one(state, rows, k):
            indices = jax.random.randint(k, (steps, 32), 0, ROWS)  # [steps, batch]

            def body(i, s):
                return step_fn(s, replay.unpack(rows[indices[i]], OBS))

            return jax.lax.fori_loop(0, steps, body, state)

        return jax.vmap(one)(states, data, jax.random.split(key, lanes))

    return run


def step_functions():
    """``[(name, step_fn, init)]`` of the two measured steps (MountainCar sizes)."""
    dqn = make_dqn(DQNConfig(), OBS, ACTIONS)
    model = make_model(ModelConfig(), OBS, ACTIONS)

    def dqn_step(state, batch):
        return dqn.update(state, batch)[0]

    def model_step(state, batch):  # one minibatch step of model.train
        params, opt_state = model.update(state.params, state.opt_state, state.normalizer, batch)
        return state.replace(params=params, opt_state=opt_state)

    return [("dqn_update", dqn_step, dqn.init), ("model_step", model_step, model.init)]


def time_it(fn, args, repeats: int):
    """``(best seconds, compile seconds, compiled)`` of ``jit(fn)(*args)``: compiled apart,
    one untimed warm-up call, then the best of ``repeats`` calls."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best, compile_s, compiled


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--lanes", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32])
    ap.add_argument("--steps", type=int, default=1000, help="steps per timed call")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "update_cost.json")
    args = ap.parse_args(argv)
    if min(args.lanes) < 1 or args.steps < 1 or args.repeats < 1:
        ap.error("--lanes, --steps and --repeats must be >= 1")

    records = []
    for lanes in args.lanes:
        keys = jax.random.split(jax.random.PRNGKey(0), lanes)
        rec = {"lanes": lanes}
        for name, step_fn, init in step_functions():
            states = jax.vmap(init)(keys)
            best, compile_s, _ = time_it(looped(step_fn, args.steps, lanes),
                                      (states, jax.random.PRNGKey(1)), args.repeats)
            rec[f"{name}_us_per_vmapped_step"] = best / args.steps * 1e6
            rec[f"{name}_us_per_run"] = best / args.steps / lanes * 1e6
            rec[f"{name}_compile_s"] = compile_s
        records.append(rec)
        print(f"B={lanes:4d}  DQN update {rec['dqn_update_us_per_run']:7.1f} us/run "
              f"({rec['dqn_update_us_per_vmapped_step']:8.1f} per step)   model step "
              f"{rec['model_step_us_per_run']:7.1f} us/run "
              f"({rec['model_step_us_per_vmapped_step']:8.1f} per step)", flush=True)
    return json_report.write(
        args.out, "update_cost", args, jax_version=jax.__version__,
        device=str(jax.devices()[0]), device_count=jax.device_count(),
        xla_flags=os.environ.get("XLA_FLAGS", ""), results=records)


if __name__ == "__main__":
    main()

"""Cost of one gradient step per run against the number of vmapped runs (lanes).

Times a `fori_loop` of ``--steps`` steps, vmapped over B runs, of (a) one double-DQN
update (`rlmeta.dqn`, paper config: [64, 32] network, batch 32) and (b) one model Adam
step (`rlmeta.model`: the three LayerNorm subnetworks, batch 32), each on minibatches
drawn uniformly from a per-run 1000-row buffer, on one CPU device. Reports microseconds
per vmapped step and per run: flat per-run costs mean vmapping more runs buys no
throughput on this CPU, and bound what a Dyna phase can reach (K > 0: two DQN updates
per real step). Compile apart; one warm-up call, then ``--repeats`` timed calls, each
ended with `block_until_ready`; best and median.

``--profile``: instead, an op-level `jax.profiler` trace (`harness.op_profile`) of the
same two loops at each ``--lanes`` (default 16 there, ``--steps`` 300): per vmapped step
the untraced wall time, the XLA ops executed and their traced time by category
(library-fused dots/reductions ``ynn_fusion``, other dots, other fusions, copies, ...),
and the costliest ops with their shapes and the JAX operation they come from.

    python -m benchmarks.step_cost                      # B = 1, 2, ..., 32; ~2 min
    python -m benchmarks.step_cost --lanes 1 16 --steps 500
    python -m benchmarks.step_cost --profile            # B = 16, ~1 min

Writes ``benchmarks/results/step_cost.json`` (``--profile``: ``step_cost_profile.json``),
or ``--out``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from benchmarks import harness
from rlmeta import buffer as replay
from rlmeta.dqn import DQNConfig, make_dqn
from rlmeta.model import ModelConfig, make_model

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


def measure(lanes: int, steps: int, repeats: int, profile_top: int | None = None) -> dict:
    """Both steps at ``lanes`` runs: compile time, every repeat, best and median (and,
    with ``profile_top``, the op profile of one more call)."""
    keys = jax.random.split(jax.random.PRNGKey(0), lanes)
    rec = {"lanes": lanes}
    for name, step_fn, init in step_functions():
        call_args = (jax.vmap(init)(keys), jax.random.PRNGKey(1))
        compile_s, compiled = harness.compile_timed(
            jax.jit(looped(step_fn, steps, lanes)), *call_args)
        timing = harness.time_calls(compiled, call_args, repeats)
        del timing["result"]
        rec[name] = {**timing, "compile_s": compile_s,
                     "us_per_vmapped_step": timing["best_s"] / steps * 1e6,
                     "us_per_run": timing["best_s"] / steps / lanes * 1e6,
                     "us_per_run_median": timing["median_s"] / steps / lanes * 1e6}
        if profile_top is not None:
            rec[name]["profile"] = harness.op_profile(compiled, call_args, steps, profile_top)
    return rec


def main(argv=None) -> dict:
    """Time both gradient steps against the number of lanes and write the JSON report;
    returns the report."""
    ap = harness.parser(__doc__, "step_cost", repeats=5)
    ap.add_argument("--lanes", type=int, nargs="+", default=None,
                    help="vmapped runs B (default: 1 2 4 8 16 32; --profile: 16)")
    ap.add_argument("--steps", type=int, default=None,
                    help="steps per timed call (default 1000; --profile: 300)")
    ap.add_argument("--profile", action="store_true", help="op-level trace instead")
    ap.add_argument("--top", type=int, default=15, help="costliest ops listed by --profile")
    args = ap.parse_args(argv)
    args.lanes = args.lanes or ([16] if args.profile else [1, 2, 4, 8, 16, 32])
    args.steps = args.steps or (300 if args.profile else 1000)
    harness.require_positive(ap, args, "lanes", "steps", "repeats", "top")
    if args.profile and args.out == ap.get_default("out"):
        args.out = harness.RESULTS / "step_cost_profile.json"

    print(harness.describe(), flush=True)
    records = []
    for lanes in args.lanes:
        rec = measure(lanes, args.steps, args.repeats, args.top if args.profile else None)
        records.append(rec)
        d, m = rec["dqn_update"], rec["model_step"]
        print(f"B={lanes:4d}  DQN update {d['us_per_run']:7.1f} us/run "
              f"({d['us_per_vmapped_step']:8.1f} per step)   model step "
              f"{m['us_per_run']:7.1f} us/run ({m['us_per_vmapped_step']:8.1f} per step)",
              flush=True)
        if args.profile:
            for name in ("dqn_update", "model_step"):
                print(f"\n{name}, B={lanes}:")
                harness.print_profile(rec[name]["profile"])
    return harness.write(args.out, "step_cost_profile" if args.profile else "step_cost",
                         args, results=records)


if __name__ == "__main__":
    main()

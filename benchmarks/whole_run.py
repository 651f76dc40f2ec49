"""A whole paper-config Dyna-DQN run, timed decision by decision (the inner loop's headline).

What is timed is what a study runs: B inner runs (``--batch``, default 64) of the paper
config (``DynaConfig.paper(env)``, all N / P phases) with a fixed K (``--k``, default 16),
split over one XLA CPU device per core (`rlmeta.parallel`), each decision one jitted call
(phase, then planning with K) ended by `block_until_ready`. Compile time is reported
apart. Output: per decision the wall time, the real env steps/s of that call, the mean
kept model epochs; the aggregate real env steps/s of the whole run (B * N / sum of the
calls' times); the commit of the `rlmeta` package that ran.

    python -m benchmarks.whole_run --env mountaincar --batch 64 --k 16   # ~12 min on 2 cores
    python -m benchmarks.whole_run --k 0 --phases 2                      # the first 2 decisions

Other revisions: put that revision's tree first on the path and keep Python from putting
the working directory before it (``-P``), e.g. ``PYTHONPATH=/path/to/old/tree:. python -P
-m benchmarks.whole_run``; the report's ``environment.rlmeta_path`` / ``rlmeta_commit``
say which ran. Revisions from before the `phase`/`plan` split (``run_phase(state, K)``,
which plans with the previous decision's K, then takes the phase) are supported: the work
of a whole run is the same in both (N / P phases, N / P plannings); per call, the old
API's call i is "planning after phase i - 1, then phase i", the new one's "phase i, then
its planning". Only `make_dyna`, `DynaConfig.paper`, `rlmeta.envs.make` and
`rlmeta.parallel` are used, which such revisions have.

Writes ``benchmarks/results/whole_run.json`` (``--out``).
"""

from __future__ import annotations

from benchmarks import harness

harness.host_devices()  # one CPU device per core, before jax initialises

import jax  # noqa: E402
import numpy as np  # noqa: E402

from rlmeta.dyna import DynaConfig, make_dyna  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.parallel import batch_mesh, shard_runs  # noqa: E402


def decision_program(dyna, mesh):
    """``(step, final)``: ``step(state, k) -> (state, phase_stats)``, one decision's work,
    jitted and sharded; ``final`` the last planning of an old-API run (else None)."""
    if hasattr(dyna, "phase"):
        work = harness.decision(dyna)

        def decision(state, k):  # keeps the phase's statistics, as run_phase returns
            state, (stats, _) = work(state, k)
            return state, stats
        final = None
    else:  # before the phase/plan split: run_phase plans with the previous K first
        decision = dyna.run_phase
        final = jax.jit(shard_runs(lambda s, k: dyna.plan(s, k)[0], (0, None), mesh),
                        donate_argnums=0)
    return jax.jit(shard_runs(decision, (0, None), mesh), donate_argnums=0), final


def main(argv=None) -> dict:
    """Time a whole run decision by decision and write the JSON report; returns the report."""
    ap = harness.parser(__doc__, "whole_run")
    ap.add_argument("--env", default="mountaincar", choices=["mountaincar", "acrobot"])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--phases", type=int, default=None,
                    help="stop after this many decisions (default: the whole run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--devices", type=int, default=None,
                    help="XLA CPU devices (default: one per core; command line only)")
    args = ap.parse_args(argv)

    print(harness.describe(), flush=True)
    env, params = make(args.env, "paper-train")
    config = DynaConfig.paper(args.env)
    dyna = make_dyna(env, config)
    mesh = batch_mesh(args.batch)
    init = jax.jit(shard_runs(dyna.init, (0, None), mesh))
    state = jax.block_until_ready(init(jax.random.split(jax.random.PRNGKey(args.seed),
                                                        args.batch), params))
    step, final = decision_program(dyna, mesh)
    compile_s, step = harness.compile_timed(step, state, args.k)
    if final is not None:
        final_s, final = harness.compile_timed(final, state, args.k)
        compile_s += final_s

    old_api = final is not None
    phases = args.phases or config.num_phases
    calls = []
    for i in range(phases):
        k = 0 if (old_api and i == 0) else args.k  # old API: the first call plans nothing
        dt, (state, stats) = harness.timed(step, state, k)
        calls.append({"decision": i + 1, "seconds": dt,
                      "real_steps_per_sec": args.batch * config.phase_steps / dt,
                      "mean_model_epochs": float(np.mean(np.asarray(stats.model_epochs))),
                      "buffer_size": int(np.asarray(stats.step)[0])})
        print(f"decision {i + 1}/{phases}: {dt:6.1f} s, "
              f"{calls[-1]['real_steps_per_sec']:8.0f} real steps/s, "
              f"epochs {calls[-1]['mean_model_epochs']:.2f}", flush=True)
    if old_api and phases == config.num_phases:
        dt, state = harness.timed(final, state, args.k)
        calls[-1]["seconds"] += dt  # the last decision's planning
    total = sum(c["seconds"] for c in calls)
    aggregate = args.batch * config.phase_steps * phases / total
    print(f"compile {compile_s:.1f} s; {phases} decisions in {total:.1f} s: "
          f"{aggregate:.0f} real env steps/s aggregate", flush=True)
    return harness.write(
        args.out, "whole_run", args, api="run_phase" if old_api else "phase+plan",
        devices=mesh.size, compile_s=compile_s, total_s=total,
        real_env_steps_per_sec=aggregate, calls=calls)


if __name__ == "__main__":
    main()

"""Where a Dyna phase's time goes: op-level profiles of planning and of a whole phase.

Fills ``--fill-phases`` phases of a vmapped paper-config batch (``--lanes`` runs, K = 0,
so a model exists), then traces (`jax.profiler`, via `profile_step.op_profile`) one call
of each of two compiled programs on that state: ``plan`` (the P synthetic steps of
K = ``--k``: a model step, an action and a DQN update each) and ``phase``
(P real steps with their DQN updates, then model training, statistics and the
learning-curve evaluation). Times are per loop step (P per call), so the ``phase``
figures include model training spread over its P steps; its one-off ops (the sort of
a training's random order, ``calls_per_step`` ~0) stand out in the top-op list. Tracing
adds per-op overhead: read the split, not the absolute numbers. ``--phase-steps`` below
the paper's 10k keeps the trace small (buffer capacity stays the paper's).

    python benchmarks/profile_phase.py                    # MountainCar, B = 16, P = 2000; ~2 min
    python benchmarks/profile_phase.py --env acrobot --top 40

Writes ``benchmarks/results/profile_phase.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from rlmeta.dyna import DynaConfig, make_dyna  # noqa: E402
from rlmeta.envs import make  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import json_report  # noqa: E402
from profile_step import op_profile, print_profile  # noqa: E402

REPO = Path(__file__).resolve().parent.parent


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--env", default="mountaincar", choices=["mountaincar", "acrobot"])
    ap.add_argument("--lanes", type=int, default=16, help="vmapped runs")
    ap.add_argument("--phase-steps", type=int, default=2000, help="P (must divide N)")
    ap.add_argument("--fill-phases", type=int, default=2, help="K = 0 phases before tracing")
    ap.add_argument("--k", type=int, default=16, help="rollout length of the traced plan")
    ap.add_argument("--top", type=int, default=25, help="most expensive ops listed")
    ap.add_argument("--out", type=Path,
                    default=REPO / "benchmarks" / "results" / "profile_phase.json")
    args = ap.parse_args(argv)
    if min(args.lanes, args.phase_steps, args.fill_phases, args.k, args.top) < 1:
        ap.error("--lanes, --phase-steps, --fill-phases, --k and --top must be >= 1")
    env, params = make(args.env, "paper-train")
    try:
        config = DynaConfig.paper(args.env, phase_steps=args.phase_steps)
    except ValueError as e:
        ap.error(str(e))
    dyna = make_dyna(env, config)
    state = jax.jit(jax.vmap(dyna.init, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(0), args.lanes), params)
    # K traced: the one compiled phase program fills the batch and is then profiled.
    phase = jax.jit(jax.vmap(dyna.phase)).lower(state).compile()
    for _ in range(args.fill_phases):
        state, _ = phase(state)
    plan = jax.jit(jax.vmap(dyna.plan, in_axes=(0, None))).lower(state, args.k).compile()
    programs = {"plan": (plan, (state, args.k)), "phase": (phase, (state,))}
    results = {}
    for name, (compiled, call_args) in programs.items():
        jax.block_until_ready(compiled(*call_args))  # warm-up
        rec = op_profile(compiled, call_args, args.phase_steps, args.top)
        rec["traced_us_per_run_step"] = rec["traced_us_per_step"] / args.lanes
        results[name] = rec
        print(f"\n{name}, B={args.lanes}, P={args.phase_steps}: traced "
              f"{rec['traced_us_per_run_step']:.1f} us per run-step")
        print_profile(rec, top=args.top)
    return json_report.write(args.out, "profile_phase", args, jax_version=jax.__version__,
                             device=str(jax.devices()[0]),
                             xla_flags=os.environ.get("XLA_FLAGS", ""), results=results)


if __name__ == "__main__":
    main()

"""Where the time of one gradient step goes: an op-level profile of the two inner steps.

Traces (`jax.profiler`) the loops of `update_cost.py` (a `fori_loop` of ``--steps``
steps vmapped over ``--lanes`` runs, minibatch indices drawn before the loop) for one
double-DQN update and one model Adam step, then reads the trace: every event named after
an instruction of the compiled program is one executed XLA op (thunk). Reports, per
vmapped step: the untraced wall time, the number of ops executed and their traced time,
by category (library-fused dots/reductions ``ynn_fusion``, other dots, other fusions,
copies, loops, ...), and the most expensive ops with their shapes and the JAX operation
they come from. Tracing adds per-op overhead, so the traced sum exceeds the wall time:
read the split, not the absolute traced numbers.

    python benchmarks/profile_step.py                  # B = 16, ~1 min
    python benchmarks/profile_step.py --lanes 32 --top 30

Writes ``benchmarks/results/profile_step.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import json_report  # noqa: E402
import update_cost  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (\S+) ")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def _instructions(hlo_text: str) -> dict:
    """``{instruction name: (result shape, JAX op_name metadata)}`` of an HLO module."""
    found = {}
    for line in hlo_text.splitlines():
        m = _INSTRUCTION.match(line)
        if m:
            op = _OP_NAME.search(line)
            found[m.group(1)] = (m.group(2), op.group(1) if op else "")
    return found


def _category(name: str) -> str:
    base = re.sub(r"\.\d+$", "", name)
    if base in ("ynn_fusion", "dot", "copy", "sort", "gather", "scatter"):
        return base
    return "other fusion" if "fusion" in base else "other"


def op_profile(compiled, args, steps: int, top: int) -> dict:
    """Trace one call of ``compiled(*args)`` and summarise its XLA ops per loop step."""
    instructions = _instructions(compiled.as_text())
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir)
        jax.block_until_ready(compiled(*args))
        jax.profiler.stop_trace()
        traces = sorted(Path(trace_dir).rglob("*.trace.json.gz"))
        if not traces:
            raise RuntimeError(f"jax.profiler wrote no trace under {trace_dir}")
        events = json.load(gzip.open(traces[-1]))["traceEvents"]
    time_us, count = collections.Counter(), collections.Counter()
    for e in events:
        # Loops and calls are left out: their events span the ops of their bodies.
        if (e.get("ph") == "X" and e.get("name") in instructions
                and not re.match(r"(while|conditional|call)(\.\d+)?$", e["name"])):
            time_us[e["name"]] += e["dur"]
            count[e["name"]] += 1
    categories = collections.defaultdict(lambda: {"us_per_step": 0.0, "ops_per_step": 0.0})
    for name, t in time_us.items():
        c = categories[_category(name)]
        c["us_per_step"] += t / steps
        c["ops_per_step"] += count[name] / steps
    for c in categories.values():
        c["us_per_op"] = c["us_per_step"] / max(c["ops_per_step"], 1e-9)
    ranked = sorted(categories.items(), key=lambda kv: -kv[1]["us_per_step"])
    return {
        "traced_us_per_step": sum(time_us.values()) / steps,
        "ops_per_step": sum(count.values()) / steps,
        "categories": dict(ranked),
        "top_ops": [{"op": name, "us_per_step": t / steps, "calls_per_step": count[name] / steps,
                     "shape": instructions[name][0], "jax_op": instructions[name][1]}
                    for name, t in time_us.most_common(top)],
    }


def print_profile(rec: dict, top: int = 8) -> None:
    """Print an `op_profile` summary: ops and traced time per step, categories, top ops."""
    print(f"  {rec['ops_per_step']:.0f} ops per step, traced {rec['traced_us_per_step']:.0f} us")
    for cat, c in rec["categories"].items():
        print(f"  {cat:14s} {c['us_per_step']:8.1f} us/step {c['ops_per_step']:7.1f} ops "
              f"{c['us_per_op']:7.2f} us/op")
    for op in rec["top_ops"][:top]:
        print(f"    {op['us_per_step']:7.1f} us  {op['op']:26s} {op['shape']:24s} "
              f"{op['jax_op'][-60:]}")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--lanes", type=int, default=16, help="vmapped runs")
    ap.add_argument("--steps", type=int, default=300, help="steps per traced call")
    ap.add_argument("--top", type=int, default=15, help="most expensive ops listed")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "profile_step.json")
    args = ap.parse_args(argv)
    if min(args.lanes, args.steps, args.top) < 1:
        ap.error("--lanes, --steps and --top must be >= 1")
    keys = jax.random.split(jax.random.PRNGKey(0), args.lanes)
    results = {}
    for name, step_fn, init in update_cost.step_functions():
        call_args = (jax.vmap(init)(keys), jax.random.PRNGKey(1))
        fn = update_cost.looped(step_fn, args.steps, args.lanes)
        wall, compile_s, compiled = update_cost.time_it(fn, call_args, 3)
        rec = {"wall_us_per_step": wall / args.steps * 1e6,
               "wall_us_per_run_step": wall / args.steps / args.lanes * 1e6,
               "compile_s": compile_s, **op_profile(compiled, call_args, args.steps, args.top)}
        results[name] = rec
        print(f"\n{name}, B={args.lanes}: {rec['wall_us_per_step']:.0f} us per vmapped step "
              f"({rec['wall_us_per_run_step']:.1f} per run)")
        print_profile(rec)
    return json_report.write(args.out, "profile_step", args, jax_version=jax.__version__,
                             device=str(jax.devices()[0]),
                             xla_flags=os.environ.get("XLA_FLAGS", ""), results=results)


if __name__ == "__main__":
    main()

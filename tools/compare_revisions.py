"""Before/after of a hot-path change: one Dyna phase timed at two git revisions.

Checks out ``--before`` (default ``HEAD``) into a temporary `git worktree`, then times the
same phase with that tree and with the working tree (``--after``, default: the working
tree as it is), each in its own process, alternating ``--rounds`` times (B A B A ...), so
that a noisy machine's slow spells hit both. Each process builds the same start state
(``--fill-phases`` phases with K = 0 from a fixed seed, the paper config) with the same
compiled ``jit(vmap(phase then plan))`` (``run_phase`` at revisions before the split;
compile time reported apart), runs it once more to warm up, then times ``--repeats`` calls (each ended with `block_until_ready`) and saves the phase's
outputs; the parent checks that both revisions produced the same bits.

    python -m tools.compare_revisions --before HEAD~1          # ~8 min on 2 cores
    python -m tools.compare_revisions --before aaef86f --env acrobot --batch 32

Each child process runs with its cwd and ``PYTHONPATH`` at one revision's tree, so it
imports that revision's `rlmeta`; this process imports only `benchmarks.harness` (for the
report). Writes ``compare_revisions.json`` under the temp dir's ``rlmeta-benchmarks/``
(``--out``; A/B results are evidence for a change, not a benchmark's latest figures, so
they are not kept under ``benchmarks/results/``): per round and revision
the compile time and every timed call; per revision the best and median steps/s; and
whether the outputs are bit-identical (else the largest absolute difference per leaf).
Only the revisions' own `rlmeta` package is used: the measured program is built from the
public API (`make_dyna`, `DynaConfig.paper`, `rlmeta.envs.make`), which both must have.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from benchmarks import harness

REPO = Path(__file__).resolve().parent.parent

# Runs in a child process whose cwd and PYTHONPATH are one revision's tree.
CHILD = r"""
import json, sys, time
import numpy as np
import jax, jax.numpy as jnp
from rlmeta.dyna import DynaConfig, make_dyna
from rlmeta.envs import make

env_name, batch, k, fill, repeats, out = sys.argv[1:7]
batch, k, fill, repeats = int(batch), int(k), int(fill), int(repeats)
env, params = make(env_name, "paper-train")
dyna = make_dyna(env, DynaConfig.paper(env_name))
if hasattr(dyna, "run_phase"):  # revisions before the phase/plan split
    phase = jax.vmap(dyna.run_phase, in_axes=(0, None))
else:  # one decision: a phase, then the planning with K
    def decision(state, k):
        state, stats = dyna.phase(state)
        return dyna.plan(state, k)[0], stats
    phase = jax.vmap(decision, in_axes=(0, None))
state = jax.jit(jax.vmap(dyna.init, in_axes=(0, None)))(
    jax.random.split(jax.random.PRNGKey(0), batch), params)
t0 = time.perf_counter()
compiled = jax.jit(phase).lower(state, k).compile()  # K traced: one program for all K
compile_s = time.perf_counter() - t0
for _ in range(fill):
    state, _ = compiled(state, 0)
result = jax.block_until_ready(compiled(state, k))
times = []
for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(state, k))
    times.append(time.perf_counter() - t0)
leaves = {str(i): np.asarray(x) for i, x in enumerate(jax.tree.leaves(result))}
np.savez(out + ".npz", **leaves)
with open(out + ".json", "w") as f:
    json.dump({"compile_s": compile_s, "run_s": times, "jax": jax.__version__,
               "device": str(jax.devices()[0]),
               "real_steps": batch * dyna.config.phase_steps}, f)
"""


def child(tree: Path, args, out: str) -> dict:
    """Time the phase on the revision checked out at ``tree``, in a fresh process;
    its timings (``out``.json; the outputs go to ``out``.npz)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    # One XLA device: the phase runs as the single-device program on both revisions.
    env.pop("XLA_FLAGS", None)
    cmd = [sys.executable, "-c", CHILD, args.env, str(args.batch), str(args.k),
           str(args.fill_phases), str(args.repeats), out]
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"revision at {tree} failed:\n{proc.stderr[-3000:]}")
    with open(out + ".json") as f:
        return json.load(f)


def compare_outputs(before: str, after: str) -> dict:
    """Whether two revisions' saved outputs are bit-identical, with the largest
    absolute difference of each leaf that is not."""
    import numpy as np

    a, b = np.load(before + ".npz"), np.load(after + ".npz")
    if sorted(a.files) != sorted(b.files):
        return {"bit_identical": False, "note": "different output structure"}
    diffs = {}
    for name in a.files:
        x, y = a[name], b[name]
        if x.shape != y.shape:
            diffs[name] = "shape"
        elif not np.array_equal(x, y, equal_nan=True):
            diffs[name] = float(np.nanmax(np.abs(x.astype(np.float64) - y.astype(np.float64))))
    return {"bit_identical": not diffs, "max_abs_diff_by_leaf": diffs}


def main(argv=None) -> dict:
    """The command line: time both revisions, alternating, and write the JSON report."""
    ap = harness.parser(__doc__, "compare_revisions", prog="python -m tools.compare_revisions")
    ap.set_defaults(out=harness.SCRATCH / "compare_revisions.json")
    ap.add_argument("--before", default="HEAD", help="git revision of the 'before'")
    ap.add_argument("--after", default=None,
                    help="git revision of the 'after' (default: the working tree)")
    ap.add_argument("--env", default="mountaincar", choices=["mountaincar", "acrobot"])
    ap.add_argument("--batch", type=int, default=16, help="vmapped runs B")
    ap.add_argument("--k", type=int, default=16, help="rollout length of the timed phase")
    ap.add_argument("--fill-phases", type=int, default=1,
                    help="K = 0 phases before the timed one (>= 1, so that it plans)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=1, help="timed calls per process")
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "batch", "rounds", "repeats", "fill_phases")

    def rev_id(rev):
        return subprocess.run(["git", "rev-parse", "--short", rev], cwd=REPO, check=True,
                              capture_output=True, text=True).stdout.strip()

    with tempfile.TemporaryDirectory() as tmp:
        trees, labels = {}, {}
        for name, rev in (("before", args.before), ("after", args.after)):
            if rev is None:
                trees[name], labels[name] = REPO, "working tree"
                continue
            path = Path(tmp) / name
            subprocess.run(["git", "worktree", "add", "--detach", str(path), rev], cwd=REPO,
                           check=True, capture_output=True)
            trees[name], labels[name] = path, rev_id(rev)
        try:
            rounds = []
            for r in range(args.rounds):
                record = {}
                for name in ("before", "after"):
                    out = os.path.join(tmp, f"{name}{r}")
                    record[name] = child(trees[name], args, out)
                    best = min(record[name]["run_s"])
                    print(f"round {r + 1}/{args.rounds} {name:6s} ({labels[name]}): compile "
                          f"{record[name]['compile_s']:.1f}s, phase {best:.2f}s = "
                          f"{record[name]['real_steps'] / best:,.0f} real steps/s", flush=True)
                rounds.append(record)
            equal = compare_outputs(os.path.join(tmp, "before0"), os.path.join(tmp, "after0"))
        finally:
            for name, rev in (("before", args.before), ("after", args.after)):
                if rev is not None:
                    subprocess.run(["git", "worktree", "remove", "--force", str(trees[name])],
                                   cwd=REPO, capture_output=True)

    summary = {}
    for name in ("before", "after"):
        times = [t for rec in rounds for t in rec[name]["run_s"]]
        steps = rounds[0][name]["real_steps"]
        summary[name] = {"revision": labels[name], "best_steps_per_sec": steps / min(times),
                         "median_steps_per_sec": steps / statistics.median(times),
                         "compile_s": [rec[name]["compile_s"] for rec in rounds]}
    speedup = summary["after"]["best_steps_per_sec"] / summary["before"]["best_steps_per_sec"]
    wins = sum(min(rec["after"]["run_s"]) < min(rec["before"]["run_s"]) for rec in rounds)
    print(f"best: before {summary['before']['best_steps_per_sec']:,.0f}, after "
          f"{summary['after']['best_steps_per_sec']:,.0f} real steps/s ({speedup:.2f}x; after "
          f"faster in {wins}/{args.rounds} rounds); outputs bit-identical: "
          f"{equal['bit_identical']}")
    return harness.write(args.out, "compare_revisions", args, summary=summary,
                             speedup_best=speedup, after_faster_rounds=wins, outputs=equal,
                             rounds=rounds)


if __name__ == "__main__":
    main()

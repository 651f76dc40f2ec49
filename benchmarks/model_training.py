"""Model training under vmap: the compacting batching rule against the plain vmap.

From a real run state (B runs of the paper config, K = 0 phases until D holds
``--fill-steps`` transitions, split over the CPU devices like the inner-loop benchmark),
times ``jit(vmap(model.train))`` on the same inputs (the phase's model, its buffer and its
training key) with ``ModelConfig(compaction=CompactionConfig(enabled=False))`` (every run steps
until the batch's slowest stops) and with the default rule (each epoch only on the runs
still training, ``--lanes`` at a time), interleaved ``--repeats`` times on one device so
that machine noise hits both alike. Compile time is reported apart; each call ends with
``block_until_ready``.

    python benchmarks/model_training.py                          # D = 40k, B = 16, ~5 min
    python benchmarks/model_training.py --fill-steps 140000 --batch 32   # late in a run

Writes ``benchmarks/results/model_training.json`` (``--out``): per variant the times of
every repeat, best and median, the kept epochs per run, and the lane-epochs each variant
computes (plain: B x max epochs run; compact: sum over epochs of the active runs rounded
up to whole chunks).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
from pathlib import Path

sys.path.insert(0, os.path.dirname(__file__))
import inner_loop as il  # noqa: E402  (sets the CPU device count before jax starts)
import json_report  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from rlmeta.dyna import DynaConfig  # noqa: E402
from rlmeta.compaction import CompactionConfig  # noqa: E402
from rlmeta.model import make_model  # noqa: E402


def lane_epochs(kept: np.ndarray, max_epochs: int, lanes: int | None) -> int:
    """Run-epochs a variant computes: epochs run per run = min(kept + 1, max_epochs)."""
    run = np.minimum(kept + 1, max_epochs)
    if lanes is None:  # plain vmap: every run until the slowest stops
        return int(len(run) * run.max())
    active = [(run >= e).sum() for e in range(1, run.max() + 1)]
    return int(sum(-(-a // lanes) * lanes for a in active))


def cpu_ticks() -> list[int] | None:
    """The aggregate ``cpu`` line of /proc/stat (Linux), or None."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def steal_fraction(before, after) -> float | None:
    """Share of CPU time stolen by the hypervisor between two `cpu_ticks` readings."""
    if before is None or after is None or len(before) < 8:
        return None
    delta = [a - b for a, b in zip(after, before)]
    return delta[7] / max(sum(delta), 1)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--env", default="mountaincar", choices=["mountaincar", "acrobot"])
    ap.add_argument("--batch", type=int, default=16, help="runs B")
    ap.add_argument("--fill-steps", type=int, default=40000,
                    help="K=0 phases until D holds at least this many transitions")
    ap.add_argument("--lanes", type=int, nargs="+", default=[4],
                    help="lanes of the compacting rule (several: one variant each)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path,
                    default=il.REPO / "benchmarks" / "results" / "model_training.json")
    args = ap.parse_args(argv)
    if args.batch < 1 or args.fill_steps < 1 or min(args.lanes) < 1 or args.repeats < 1:
        ap.error("--batch, --fill-steps, --lanes and --repeats must be >= 1")

    t_start = il.now()
    config = DynaConfig.paper(args.env)
    setup = il.Setup(args.env, "paper-train", config, args.batch, args.seed)
    state, phases = setup.state, -(-args.fill_steps // config.phase_steps)
    setup.state = None
    # The last fill phase's training is the one re-timed: keep its inputs.
    state, _, _ = setup.run_phases(state, 0, phases - 1)
    before = il.copy_tree(state)
    state, _, stats = setup.run_phases(state, 0, 1)
    train_keys, _ = il._phase_keys(before.key)
    inputs = jax.device_put((before.model, state.real, train_keys), jax.devices()[0])
    print(f"{args.env} B={args.batch}: {phases} phases, D = {int(stats[0].step[0])} "
          f"({il.now() - t_start:.0f}s)", flush=True)

    env = setup.env
    variants = {"plain_vmap": None, **{f"compact_{n}_lanes": n for n in args.lanes}}
    compiled, compile_s = {}, {}
    for name, lanes in variants.items():
        compaction = CompactionConfig(enabled=lanes is not None, lanes=lanes or 1)
        model = make_model(dataclasses.replace(config.model, compaction=compaction),
                           env.observation_size, env.num_actions)
        compile_s[name], compiled[name] = il.compile_timed(jax.jit(jax.vmap(model.train)),
                                                           *inputs)
    times = {name: [] for name in variants}
    epochs = {}
    cpu_before = cpu_ticks()
    for _ in range(args.repeats):
        for name, fn in compiled.items():
            dt, (_, info) = il.timed(fn, *inputs)
            times[name].append(dt)
            epochs[name] = np.asarray(info.epochs)
    cpu_after = cpu_ticks()
    records = {}
    for name, lanes in variants.items():
        records[name] = {
            "seconds": times[name], "best_s": min(times[name]),
            "median_s": statistics.median(times[name]), "compile_s": compile_s[name],
            "epochs_kept": epochs[name].tolist(),
            "run_epochs_computed": lane_epochs(epochs[name], config.model.max_epochs, lanes),
        }
        print(f"  {name:16s} best {records[name]['best_s']:6.2f}s median "
              f"{records[name]['median_s']:6.2f}s compile {compile_s[name]:5.1f}s  "
              f"run-epochs computed {records[name]['run_epochs_computed']:4d}  epochs kept "
              f"mean {epochs[name].mean():.2f} max {epochs[name].max()}", flush=True)
    plain = records["plain_vmap"]
    report = {
        "jax_version": jax.__version__,
        "device": str(jax.devices()[0]),
        "buffer_size": int(stats[0].step[0]),
        "variants": records,
        "speedup_best": {name: plain["best_s"] / r["best_s"] for name, r in records.items()},
        "epochs_equal_plain": {name: bool(np.array_equal(epochs["plain_vmap"], epochs[name]))
                               for name in records},
        "steal_fraction_during_timing": steal_fraction(cpu_before, cpu_after),
        "note": ("epochs may differ between variants: which runs share a batched kernel "
                 "changes, and XLA's batched kernels round differently with the batch size"),
        "total_s": il.now() - t_start,
    }
    for name in records:
        print(f"  {name:16s} speed-up (best) {report['speedup_best'][name]:.2f}x; epochs "
              f"equal to plain: {report['epochs_equal_plain'][name]}")
    if report["steal_fraction_during_timing"] is not None:
        print(f"  CPU steal time during timing: "
              f"{100 * report['steal_fraction_during_timing']:.1f}% (noise from other VMs)")
    return json_report.write(args.out, "model_training", args, **report)


if __name__ == "__main__":
    main()

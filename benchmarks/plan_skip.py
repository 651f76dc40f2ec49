"""What planning costs under per-run K: one `dyna.plan` of B runs, K all 0 against mixed.

In meta play and in the study's evaluation K is passed per run (batched), where a plain
`jax.lax.cond` on ``K > 0`` becomes a select that computes the P synthetic steps for
every run. `rlmeta.compaction.cond` keeps a real branch: a batch whose K are all 0 skips
the synthetic work. This times one compiled ``jit(vmap(dyna.plan))`` of ``--batch-size``
paper-budget runs on ``paper-train`` after one phase, with K all 0 (a device shard of
meta play whose runs all sit at K = 0), K mixed 0/16 and K all 16. Compile apart; one
warm-up call, then ``--repeats`` timed calls per case in interleaved rounds, each ended
with `block_until_ready`.

    python -m benchmarks.plan_skip --env acrobot          # ~3 min
    python -m benchmarks.plan_skip --quick                # tiny smoke run (scratch out)
    python -m benchmarks.plan_skip --studies runs/acrobot-paper runs/mountaincar-paper

``--studies DIR ...`` times nothing: it reads each study's checkpoints and reports how
often a device shard of meta play (meta-training, and META's evaluation) had every run
at K = 0, the decisions this skip saves the planning of (shards: each batch split over
``--devices-per-study`` devices, 2 on this machine). Heuristic schedules pass K
unbatched, so their K = 0 decisions were skipped before as well.

Run it on two revisions to compare them (the JSON names the commit). Writes
``benchmarks/results/plan_skip_<env>.json`` (``--quick``: `harness.SCRATCH`).
"""

from __future__ import annotations

from benchmarks import harness

harness.host_devices(default=1)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rlmeta.dyna import DynaConfig, make_dyna  # noqa: E402
from rlmeta.envs import make  # noqa: E402

MIXED_K = 16


def all_zero_shares(out: str, devices: int) -> dict:
    """Share of (shard, decision) pairs of study ``out`` whose runs all used K = 0, in
    meta-training and in META's evaluation (``None`` where that stage has no records)."""
    import json
    import os

    from experiments.study import checkpoint
    from experiments.study.stages import EVAL_CKPT, TRAIN_CKPT

    with open(os.path.join(out, "config.json")) as f:
        study = json.load(f)["study"]
    shares = {}
    for stage, path, batch in (("meta_training", TRAIN_CKPT, study["meta"]["batch_size"]),
                               ("meta_evaluation", EVAL_CKPT, study["eval_batch_size"])):
        path = os.path.join(out, path)
        if not os.path.exists(path):
            shares[stage] = None
            continue
        saved = checkpoint.load(path)
        records = (dict(saved["records"]) if stage == "meta_training"
                   else dict(dict(saved["results"]).get("META", {})))
        if "rollout_lengths" not in records:
            shares[stage] = None
            continue
        ks = np.asarray(records["rollout_lengths"])  # [runs, decisions], in batch order
        shard = batch // devices
        shards = ks[: len(ks) // shard * shard].reshape(-1, shard, ks.shape[1])
        shares[stage] = float((shards == 0).all(axis=1).mean())
    return shares


def main(argv=None) -> dict:
    """Time planning with K all 0 against mixed K and write the JSON report; returns the report."""
    ap = harness.parser(__doc__, "plan_skip", repeats=3)
    ap.add_argument("--env", choices=["acrobot", "mountaincar"], default="acrobot")
    ap.add_argument("--batch-size", type=int, default=8, help="vmapped runs (even)")
    ap.add_argument("--quick", action="store_true",
                    help="tiny budget (100-step phases), 2 runs, 1 repeat")
    ap.add_argument("--studies", nargs="+", metavar="DIR",
                    help="report the all-K=0 shard shares of these studies instead")
    ap.add_argument("--devices-per-study", type=int, default=2,
                    help="devices each study split its batches over (--studies)")
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "batch_size", "repeats", "devices_per_study")
    if args.studies:
        shares = {out: all_zero_shares(out, args.devices_per_study) for out in args.studies}
        for out, share in shares.items():
            print(out, ", ".join(f"{k}: {'-' if v is None else f'{v:.3f}'}"
                                 for k, v in share.items()))
        if args.out == harness.RESULTS / "plan_skip.json":
            args.out = harness.RESULTS / "plan_skip_studies.json"
        return harness.write(args.out, "plan_skip", args, all_zero_shard_shares=shares)
    if args.batch_size % 2:
        ap.error("--batch-size must be even (the mixed case is half 0, half 16)")
    phase_steps = 100 if args.quick else 10_000
    if args.quick:
        args.batch_size, args.repeats = 2, 1
        if args.out == harness.RESULTS / "plan_skip.json":
            args.out = harness.SCRATCH / "plan_skip.json"
    elif args.out == harness.RESULTS / "plan_skip.json":
        args.out = harness.RESULTS / f"plan_skip_{args.env}.json"

    env, params = make(args.env, "paper-train")
    config = DynaConfig.paper(args.env, total_steps=2 * phase_steps, phase_steps=phase_steps,
                              curve_eval_episodes=0)
    dyna = make_dyna(env, config)
    keys = jax.random.split(jax.random.PRNGKey(0), args.batch_size)
    state = jax.jit(jax.vmap(dyna.init, (0, None)))(keys, params)
    state, _ = jax.block_until_ready(jax.jit(jax.vmap(dyna.phase))(state))  # a model exists

    half = args.batch_size // 2
    cases = {"all_0": np.zeros(args.batch_size, np.int32),
             "mixed_0_16": np.array([0, MIXED_K] * half, np.int32),
             "all_16": np.full(args.batch_size, MIXED_K, np.int32)}
    compile_s, plan = harness.compile_timed(jax.jit(jax.vmap(dyna.plan)), state,
                                            jnp.asarray(cases["all_0"]))
    timings = harness.time_interleaved(
        {name: (plan, (state, jnp.asarray(k))) for name, k in cases.items()}, args.repeats)
    rows = {}
    for name, timing in timings.items():
        timing.pop("result")
        rows[name] = timing
        print(f"{args.env} B={args.batch_size} K {name:>10}: best {timing['best_s']:.3f} s, "
              f"median {timing['median_s']:.3f} s", flush=True)
    ratio = rows["all_0"]["best_s"] / rows["all_16"]["best_s"]
    print(f"compile {compile_s:.1f} s; all-0 / all-16 = {ratio:.4f}")
    return harness.write(args.out, "plan_skip", args, env=args.env,
                         batch_size=args.batch_size, phase_steps=phase_steps,
                         compile_s=compile_s, cases=rows, all_0_over_all_16=ratio)


if __name__ == "__main__":
    main()

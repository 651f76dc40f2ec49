"""Evidence that the Dyna-DQN inner run learns, and that the model helps (issue 3).

For each env: ``--seeds`` runs each of K = 0 (model-free DQN) and K = 16 on ``paper-test``
with the full paper budget; reports mean +- SE of the final greedy evaluation (100
episodes) beside the paper's Table 1, and writes every run's score and phase statistics.

    python -m experiments.learning_check --env mountaincar acrobot --seeds 16

Each (env, K) batch is one `vmap`ped, `jit`ted computation with K unbatched, advanced
phase by phase so progress is visible; results go to ``--out`` as JSON.

Two result files of the same seeds at two revisions (a paired check that a change left
the algorithm's results alone) are compared with

    python -m experiments.learning_check --compare before.json after.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from rlmeta.dyna import DynaConfig, make_dyna
from rlmeta.envs import make

PAPER = {  # Table 1, mean (SE) over 100 runs on the test envs
    "mountaincar": {0: (-188.9, 0.7), 16: (-166.0, 1.4)},
    "acrobot": {0: (-151.3, 3.4), 16: (-142.8, 4.0)},
}


def run_batch(env_name: str, k: int, seeds: int, seed0: int, preset: str, overrides):
    env, params = make(env_name, preset)
    config = DynaConfig.paper(env_name, **overrides)
    dyna = make_dyna(env, config)
    keys = jax.vmap(lambda s: jax.random.PRNGKey(s))(jnp.arange(seed0, seed0 + seeds))
    init_keys, eval_keys = jax.vmap(lambda k: jax.random.split(k))(keys).transpose(1, 0, 2)
    state = jax.jit(jax.vmap(dyna.init, in_axes=(0, None)))(init_keys, params)
    phase = jax.jit(jax.vmap(dyna.phase), donate_argnums=0)
    plan = jax.jit(jax.vmap(dyna.plan, in_axes=(0, None)), donate_argnums=0)
    evaluate = jax.jit(jax.vmap(dyna.evaluate, in_axes=(0, 0, None)), static_argnums=2)
    stats, start = [], time.time()
    for i in range(config.num_phases):
        state, s = phase(state)
        state, _ = plan(state, k)
        s = jax.tree.map(np.asarray, s)
        stats.append(s)
        print(
            f"[{env_name} K={k}] phase {i + 1}/{config.num_phases} "
            f"J={s.mean_return.mean():.1f} eval={s.eval_return.mean():.1f} "
            f"ret_err={s.return_error.mean():.1f} epochs={s.model_epochs.mean():.1f} "
            f"({time.time() - start:.0f}s)",
            flush=True,
        )
    scores = np.asarray(evaluate(state, eval_keys, config.final_eval_episodes))
    wall = time.time() - start
    stacked = {f: np.stack([getattr(s, f) for s in stats], 1).tolist() for f in stats[0].__dataclass_fields__}
    return dict(scores=scores.tolist(), phase_stats=stacked, wall_s=wall,
                steps_per_s=seeds * config.total_steps / wall)


def compare(before_path: str, after_path: str) -> str:
    """A markdown table of two result files' (env, K) batches: mean +- SE of each, the
    difference of the means and its SE (independent: the revisions' runs share seeds but
    not random streams), and whether it is within two SEs."""
    with open(before_path) as f:
        before = json.load(f)
    with open(after_path) as f:
        after = json.load(f)
    rows = ["| env / K | n | before | after | after - before | within 2 SE |",
            "|---|---|---|---|---|---|"]
    for tag in before["runs"]:
        if tag not in after["runs"]:
            continue
        a, b = np.array(before["runs"][tag]["scores"]), np.array(after["runs"][tag]["scores"])
        se = lambda x: x.std(ddof=1) / math.sqrt(len(x))
        diff, diff_se = b.mean() - a.mean(), math.hypot(se(a), se(b))
        rows.append(f"| {tag} | {len(a)} / {len(b)} | {a.mean():.1f} ± {se(a):.1f} | "
                    f"{b.mean():.1f} ± {se(b):.1f} | {diff:+.1f} ± {diff_se:.1f} | "
                    f"{'yes' if abs(diff) <= 2 * diff_se else 'no'} |")
    return "\n".join(rows)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", nargs="+", default=["mountaincar", "acrobot"])
    parser.add_argument("--k", nargs="+", type=int, default=[0, 16])
    parser.add_argument("--seeds", type=int, default=16)
    parser.add_argument("--seed0", type=int, default=0)
    parser.add_argument("--preset", default="paper-test")
    parser.add_argument("--total-steps", type=int, default=None, help="override N (testing)")
    parser.add_argument("--out", default="experiments/results/learning_check.json")
    parser.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"),
                        help="compare two result files (a markdown table) and exit")
    args = parser.parse_args()
    if args.compare:
        print(compare(*args.compare))
        return
    overrides = {} if args.total_steps is None else {"total_steps": args.total_steps}
    results = {"jax": jax.__version__, "seeds": args.seeds, "preset": args.preset, "runs": {}}
    if os.path.exists(args.out):
        with open(args.out) as f:
            results = json.load(f)  # resume: keep finished (env, K) batches
    for env_name in args.env:
        for k in args.k:
            tag = f"{env_name}/K={k}"
            if tag in results["runs"]:
                continue
            r = run_batch(env_name, k, args.seeds, args.seed0, args.preset, overrides)
            scores = np.array(r["scores"])
            r["mean"], r["se"] = float(scores.mean()), float(scores.std(ddof=1) / math.sqrt(len(scores)))
            results["runs"][tag] = r
            print(f"== {tag}: {r['mean']:.1f} +- {r['se']:.1f} (paper {PAPER[env_name][k] if k in PAPER[env_name] else '-'}) "
                  f"in {r['wall_s']:.0f}s, {r['steps_per_s']:.0f} steps/s", flush=True)
            os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
            tmp = args.out + ".tmp"
            with open(tmp, "w") as f:
                json.dump(results, f)
            os.replace(tmp, args.out)
    print("\n| env | K | ours (mean +- SE) | paper |\n|---|---|---|---|")
    for tag, r in results["runs"].items():
        env_name, k = tag.split("/K=")
        paper = PAPER.get(env_name, {}).get(int(k))
        print(f"| {env_name} | {k} | {r['mean']:.1f} +- {r['se']:.1f} | "
              + (f"{paper[0]} +- {paper[1]} |" if paper else "- |"))


if __name__ == "__main__":
    main()

"""Environment throughput: rlmeta envs vs gymnax, in env steps per second.

Every configuration runs the same jitted program: reset a batch of ``B`` envs, then
``jax.lax.scan`` over ``T`` steps of a ``jax.vmap``-ped auto-resetting step with uniformly
random actions. Ours steps with ``env.step_autoreset``, gymnax with its ``env.step``
(which auto-resets). Key handling is identical for both: per scan step the carried key is
split into (next key, action key, step key); the step key is split into ``B`` per-env
keys; each env's step splits its key into step/reset halves internally (both libraries
do that the same way). Params are passed as jit arguments (not closed-over constants),
as they are in training, where they may be perturbed.

To stop XLA from folding anything away, the scan carries a checksum (sum of every
step's observations and rewards), which the program returns together with the final
state. Compile time (lower + compile) is reported separately from run time; run time is
the best of ``--repeats`` timed calls after one warm-up call, each ended with
``block_until_ready``. Configurations of one (env, batch size) are timed in interleaved
rounds so that machine noise hits ours and gymnax alike.

Usage::

    python -m benchmarks.env_throughput                    # ~2 min on 2 cores
    python -m benchmarks.env_throughput --batch-sizes 1 64 --repeats 3 --presets gymnasium

Without ``--steps``, ``T`` is chosen per configuration so a timed call takes about
``--target-s`` seconds (a default guess, re-chosen once after the warm-up call if it was
far off). Writes ``benchmarks/results/env_throughput.json`` (``--out``): one record
per configuration (every repeat's time, best and median, compile time, checksum) and the
ratio of our ``gymnasium`` preset to gymnax.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import gymnax
import jax
import jax.numpy as jnp

from benchmarks import harness
from rlmeta.envs import make

GYMNAX_IDS = {"mountaincar": "MountainCar-v0", "acrobot": "Acrobot-v1"}
ENVS = ("mountaincar", "acrobot")
OUR_PRESETS = ("gymnasium", "paper-train", "paper-test")

# Seconds per env step on a 2-core CPU box, by batch size, used only for the first guess
# of T (nearest batch size for others): MountainCar, and Acrobot as a fixed part plus a
# part per RK4 sub-step (the paper presets use several).
_GUESS_MOUNTAINCAR = {1: 1.7e-6, 64: 2.2e-7, 1024: 1.35e-7}
_GUESS_ACROBOT = {1: (2.2e-6, 4.3e-7), 64: (4.8e-7, 1.0e-7), 1024: (3.8e-7, 1.2e-7)}


@dataclass
class Config:
    """One timed configuration: an implementation (ours or gymnax's) of one env, preset
    and batch size, with its compiled rollout and measurements once timed."""
    impl: str  # "rlmeta" or "gymnax"
    env: str
    preset: str  # our preset, or "default" for gymnax
    batch_size: int
    step: Callable
    reset: Callable
    num_actions: int
    params: Any
    num_substeps: int = 1  # Acrobot RK4 sub-steps, for the first guess of T
    steps: int = 0
    compiled: Any = None
    compile_s: float = 0.0
    run_times: list = field(default_factory=list)
    checksum: float = float("nan")


def build_rollout(step, reset, num_actions: int, batch_size: int, steps: int):
    """``rollout(key, params) -> (checksum, final_state)`` over ``steps`` batched steps."""
    vstep = jax.vmap(step, in_axes=(0, 0, 0, None))
    vreset = jax.vmap(reset, in_axes=(0, None))

    def rollout(key, params):
        key, key_reset = jax.random.split(key)
        _, state = vreset(jax.random.split(key_reset, batch_size), params)

        def body(carry, _):
            key, state, checksum = carry
            key, key_action, key_step = jax.random.split(key, 3)
            action = jax.random.randint(key_action, (batch_size,), 0, num_actions)
            obs, state, reward, _, _, _ = vstep(
                jax.random.split(key_step, batch_size), state, action, params
            )
            checksum = checksum + jnp.sum(obs) + jnp.sum(reward)
            return (key, state, checksum), None

        init = (key, state, jnp.zeros((), jnp.float32))
        (_, state, checksum), _ = jax.lax.scan(body, init, None, length=steps)
        return checksum, state

    return jax.jit(rollout)


def guess_steps(cfg: Config, target_s: float) -> int:
    """A scan length that takes about ``target_s`` seconds for ``cfg`` (from the
    per-step costs measured on this machine), so a run is long enough to time."""
    table = _GUESS_MOUNTAINCAR if cfg.env == "mountaincar" else _GUESS_ACROBOT
    nearest = min(table, key=lambda b: abs(math.log(b) - math.log(cfg.batch_size)))
    per_step = table[nearest]
    if cfg.env != "mountaincar":
        per_step = per_step[0] + cfg.num_substeps * per_step[1]
    return round_steps(target_s / (per_step * cfg.batch_size))


def make_configs(batch_sizes, presets) -> list[Config]:
    """Every (env, batch size, preset) configuration of ours beside gymnax's own env."""
    configs = []
    for name in ENVS:
        genv, gparams = gymnax.make(GYMNAX_IDS[name])
        for batch_size in batch_sizes:
            for preset in presets:
                env, params = make(name, preset)
                configs.append(
                    Config("rlmeta", name, preset, batch_size, env.step_autoreset,
                           env.reset, env.num_actions, params,
                           getattr(params, "num_substeps", 1))
                )
            configs.append(
                Config("gymnax", name, "default", batch_size, genv.step, genv.reset,
                       genv.num_actions, gparams)
            )
    return configs


def compile_config(cfg: Config, steps: int, key) -> None:
    """Compile ``cfg``'s rollout of ``steps`` steps (compile time kept apart)."""
    fn = build_rollout(cfg.step, cfg.reset, cfg.num_actions, cfg.batch_size, steps)
    cfg.compile_s, cfg.compiled = harness.compile_timed(fn, key, cfg.params)
    cfg.steps = steps


def timed_call(cfg: Config, key) -> float:
    """Seconds of one call of ``cfg``'s compiled rollout (its checksum kept)."""
    dt, (checksum, _) = harness.timed(cfg.compiled, key, cfg.params)
    cfg.checksum = float(checksum)
    return dt


def round_steps(x: float) -> int:
    """Round to two significant digits (at least 10)."""
    x = max(10.0, x)
    p = 10 ** (int(math.floor(math.log10(x))) - 1)
    return int(round(x / p) * p)


def run_group(group: list[Config], args, key) -> None:
    """Compile, warm up and time the configs of one (env, batch size), interleaved."""
    for cfg in group:
        if args.steps:
            steps = args.steps
        else:
            steps = guess_steps(cfg, args.target_s)
        compile_config(cfg, steps, key)
        warm = timed_call(cfg, key)
        if not args.steps and not (0.4 * args.target_s <= warm <= 2.5 * args.target_s):
            rate = cfg.steps / warm
            compile_config(cfg, round_steps(args.target_s * rate), key)
            timed_call(cfg, key)
    for _ in range(args.repeats):
        for cfg in group:
            cfg.run_times.append(timed_call(cfg, key))


def main(argv=None) -> dict:
    """Time every configuration and write the JSON report; returns the report."""
    ap = harness.parser(__doc__, "env_throughput", repeats=5)
    ap.add_argument("--steps", type=int, default=None,
                    help="scan length T for every config (default: auto, ~--target-s per run)")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--target-s", type=float, default=0.3,
                    help="target seconds per timed run when --steps is not given")
    ap.add_argument("--presets", nargs="+", default=list(OUR_PRESETS),
                    choices=list(OUR_PRESETS), help="our presets to run")
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "repeats", "batch_sizes")

    print(f"{harness.describe()}; repeats={args.repeats}", flush=True)
    key = jax.random.key(0)
    configs = make_configs(args.batch_sizes, args.presets)
    t_start = harness.now()
    for name in ENVS:
        for batch_size in args.batch_sizes:
            group = [c for c in configs if c.env == name and c.batch_size == batch_size]
            run_group(group, args, key)
            for c in group:
                best = min(c.run_times)
                print(f"  {c.impl:7s} {c.env:12s} {c.preset:12s} B={c.batch_size:<5d} "
                      f"T={c.steps:<8d} compile {c.compile_s:5.2f}s  run {best:6.3f}s  "
                      f"{harness.fmt_rate(c.batch_size * c.steps / best)} steps/s", flush=True)

    results = []
    for c in configs:
        timing = harness.summary(c.run_times)
        best, median = timing["best_s"], timing["median_s"]
        results.append({
            "impl": c.impl,
            "env": c.env,
            "preset": c.preset,
            "batch_size": c.batch_size,
            "steps": c.steps,  # scan length T
            "env_steps": c.steps * c.batch_size,  # per timed run
            "steps_per_sec": c.batch_size * c.steps / best,
            "steps_per_sec_median": c.batch_size * c.steps / median,
            "compile_s": c.compile_s,
            "run_s": best,
            "run_s_median": median,
            "run_s_all": c.run_times,
            "checksum": c.checksum,
        })
    rates = {(r["impl"], r["env"], r["preset"], r["batch_size"]): r["steps_per_sec"]
             for r in results}

    ratios = []
    for name in ENVS:
        for b in args.batch_sizes:
            ours = rates.get(("rlmeta", name, "gymnasium", b))
            theirs = rates.get(("gymnax", name, "default", b))
            if ours and theirs:
                ratios.append({"env": name, "batch_size": b, "ours_over_gymnax": ours / theirs})
    ratio_of = {(r["env"], r["batch_size"]): r["ours_over_gymnax"] for r in ratios}

    # Readable table: one row per (env, batch size), one column per implementation.
    columns = [("rlmeta", p) for p in args.presets] + [("gymnax", "default")]
    heads = [f"ours:{p}" for p in args.presets] + ["gymnax"]
    print(f"\nEnv steps per second (best of {args.repeats} timed runs)")
    line = f"{'env':12s} {'B':>5s} " + " ".join(f"{h:>17s}" for h in heads)
    line += f" {'ours/gymnax':>12s}"
    print(line)
    print("-" * len(line))
    for name in ENVS:
        for b in args.batch_sizes:
            cells = [harness.fmt_rate(rates[(i, name, p, b)]) for i, p in columns]
            ratio = ratio_of.get((name, b))
            print(f"{name:12s} {b:5d} " + " ".join(f"{x:>17s}" for x in cells)
                  + (f" {ratio:12.3f}" if ratio else f" {'-':>12s}"))
    print("ours/gymnax: our `gymnasium` preset over gymnax's default params "
          "(> 1: ours is faster)")

    return harness.write(args.out, "env_throughput", args,
                         total_s=harness.now() - t_start, results=results, ratios=ratios)


if __name__ == "__main__":
    main()

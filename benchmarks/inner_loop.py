"""Inner-loop throughput: whole Dyna-DQN phases, in real env steps and updates per second.

What is timed is what training runs: one decision (``dyna.phase`` then ``dyna.plan(K)``), ``jax.jit(jax.vmap(decision, in_axes=(0, None)),
donate_argnums=0)`` over a batch of ``B`` independent runs, with K passed unbatched (a
Python int). rlmeta.dyna intends the planning ``lax.cond`` to stay a real branch then, so
that K = 0 skips the synthetic work; the breakdown times ``plan(K=0)`` to check it (with
the predicate ``K > 0 and phase > 0`` batched through ``state.phase``, vmap turns the cond
into a select and K = 0 computes, then discards, the planning). One phase = planning with
K (P synthetic steps, one DQN update each), P real steps
(one DQN update each), model training on all of D (early stopping, up to 30 epochs),
model-error statistics and the learning-curve evaluation. One compiled program per
(env, B) serves every K.

Default measurement (per env, B, K): a fresh run (``DynaConfig.paper(env)``, env preset
``paper-train``), one untimed warm-up phase (phase 1, which never plans), then
``--phases`` (default 2) timed phases, i.e. phases 2..1+phases: buffer sizes P..3P at the
start of timing. Phases get dearer as D grows (model training covers all of D), so this
is the *early-run* cost; ``--fill-steps N/2`` measures the mid-run cost instead (warm-up
phases, with K = ``--fill-k``, until D holds at least that many transitions). All K of
one (env, B) start from copies of the same warm-up state.

Also reported: compile time (``lower().compile()``, apart), peak RSS, XLA's memory
analysis, a time breakdown of one phase for ``--breakdown-batch`` (plan K=16 / plan K=0 /
model.train / evaluate / residual = acting + real updates + model-error statistics), an
optional ``--sweep-capacity`` check that per-step cost does not grow with the buffer
capacity, and a FLOP estimate (see ``flop_costs``).

Usage::

    python benchmarks/inner_loop.py                                  # full default sweep
    python benchmarks/inner_loop.py --quick                          # ~1-2 min smoke run
    python benchmarks/inner_loop.py --envs mountaincar --batch-sizes 16 --k 16 --phases 1
    python benchmarks/inner_loop.py --fill-steps 75000 --envs mountaincar
    python benchmarks/inner_loop.py --sweep-capacity --no-main --no-breakdown
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import math
import os
import dataclasses
import platform
import resource
import sys
import time
import types
from pathlib import Path
from typing import Any

# One XLA CPU device per core (before jax starts its backend): each Setup splits its batch
# over them with rlmeta.parallel.shard_runs, as training does. --devices 1 disables it.
if "--devices" in sys.argv:
    _n = sys.argv[sys.argv.index("--devices") + 1]
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={_n}")
elif "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_force_host_platform_device_count={os.cpu_count()}")

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # run as a script from a checkout without installing
    sys.path.insert(0, str(REPO))

from rlmeta import buffer as replay  # noqa: E402
from rlmeta.dqn import make_dqn  # noqa: E402
from rlmeta.compaction import CompactionConfig  # noqa: E402
from rlmeta.dyna import DynaConfig, make_dyna, phase_keys  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.model import VALIDATION_EVERY, ModelConfig, make_model  # noqa: E402
from rlmeta.parallel import batch_mesh, shard_runs  # noqa: E402

DEFAULT_OUT = REPO / "benchmarks" / "results" / "inner_loop.json"
ENVS = ("mountaincar", "acrobot")

MEASURES = (
    "env_steps_per_sec = B * P * phases / (wall time of the timed decision calls); each "
    "call is a whole phase (planning with K, P real steps with one DQN update each, model "
    "training on all of D, model-error stats, curve evaluation), ended with "
    "block_until_ready. Timed phases follow `warmup_phases` untimed ones from a fresh run "
    "(default 1: phase 1 never plans), so the default is the early-run cost (D holds P..3P "
    "transitions); later phases cost more because model training covers all of D."
)


# ---------------------------------------------------------------------------------------
# helpers


def now() -> float:
    return time.perf_counter()


def timed(fn, *args):
    """``(seconds, result)`` of ``fn(*args)`` ended with ``block_until_ready``."""
    t0 = now()
    out = jax.block_until_ready(fn(*args))
    return now() - t0, out


def compile_timed(jitted, *args):
    t0 = now()
    compiled = jitted.lower(*args).compile()
    return now() - t0, compiled


def copy_tree(tree):
    return jax.tree.map(lambda x: x.copy(), tree)


def tree_bytes(tree) -> int:
    return int(sum(x.nbytes for x in jax.tree.leaves(tree)))


def maxrss_mb() -> float:
    """Peak resident set size of this process so far (Linux: ru_maxrss is in KiB)."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 1024.0 if sys.platform != "darwin" else rss / 2**20


def device_memory() -> dict | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # pragma: no cover - backend without memory stats
        return None
    if not stats:
        return None
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit")
    return {k: int(stats[k]) for k in keys if k in stats}


def memory_analysis(compiled) -> dict | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # pragma: no cover
        return None
    if m is None:
        return None
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
              "temp_size_in_bytes", "generated_code_size_in_bytes")
    return {f: int(getattr(m, f)) for f in fields if hasattr(m, f)}


def xla_flops(compiled) -> float | None:
    """XLA's cost-analysis 'flops', or None if unavailable."""
    try:
        ca = compiled.cost_analysis()
    except Exception:
        return None
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else None
    if not ca or "flops" not in ca:
        return None
    return float(ca["flops"])


def fmt_rate(x: float | None) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    if x >= 1e6:
        return f"{x / 1e6:.2f}M"
    if x >= 1e3:
        return f"{x / 1e3:.1f}k"
    return f"{x:.0f}"


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover
        return None


# ---------------------------------------------------------------------------------------
# configuration


def make_config(env_name: str, quick: bool) -> DynaConfig:
    if not quick:
        return DynaConfig.paper(env_name)
    # Tiny smoke configuration: same code paths, a fraction of the work.
    return DynaConfig(
        total_steps=2000,
        phase_steps=500,
        epsilon_decay_begin=500,
        epsilon_decay_steps=500,
        max_episodes_per_phase=16,
        curve_eval_episodes=2,
        model=ModelConfig(max_epochs=3),
    )


def model_epochs_run(kept: np.ndarray, max_epochs: int) -> np.ndarray:
    """Epochs model.train computed: the kept ones plus the rejected one that stopped it
    (none when it ran all ``max_epochs``)."""
    return np.minimum(kept + 1, max_epochs)


def model_minibatch_updates(size: np.ndarray, kept_epochs: np.ndarray, mc: ModelConfig):
    """Adam steps of one model.train: epochs run * ceil(n_train / batch), n_train = 4/5 of D."""
    n_train = size - size // VALIDATION_EVERY
    return model_epochs_run(kept_epochs, mc.max_epochs) * -(-n_train // mc.batch_size)


# ---------------------------------------------------------------------------------------
# FLOP estimate


def flop_costs(env, config: DynaConfig) -> dict:
    """FLOPs of one DQN update and one model minibatch update (XLA cost analysis of the
    loop-free functions, one run). XLA counts a loop body once whatever its trip count, so
    the phase program's own cost analysis is no total; we multiply these per-update costs
    by the update counts instead. Acting, env steps, model rollouts and validation passes
    (forward only) are left out: the estimate is a lower bound."""
    obs_size, num_actions = env.observation_size, env.num_actions
    key = jax.random.PRNGKey(0)
    dqn = make_dqn(config.dqn, obs_size, num_actions)
    model = make_model(config.model, obs_size, num_actions)
    agent = dqn.init(key)
    rows = jnp.ones((config.dqn.batch_size, replay.row_width(obs_size)), jnp.float32)
    batch = replay.unpack(rows, obs_size)
    out = {}
    out["dqn_update"] = xla_flops(jax.jit(dqn.update).lower(agent, batch).compile())

    mstate = model.init(key)
    mrows = jnp.ones((config.model.batch_size, replay.row_width(obs_size)), jnp.float32)
    mbatch = replay.unpack(mrows, obs_size)

    model_step = model.update

    out["model_update"] = xla_flops(
        jax.jit(model_step)
        .lower(mstate.params, mstate.opt_state, mstate.normalizer, mbatch)
        .compile()
    )
    return out


def estimate_flops(flops: dict, dqn_updates: float, model_updates: float) -> float | None:
    if flops.get("dqn_update") is None or flops.get("model_update") is None:
        return None
    return dqn_updates * flops["dqn_update"] + model_updates * flops["model_update"]


# ---------------------------------------------------------------------------------------
# one (env, batch size): compile, warm up, time each K


def with_compaction(model_config: ModelConfig, enabled: bool) -> ModelConfig:
    """``model_config`` with the compacting batching rule of training on or off."""
    return dataclasses.replace(model_config, compaction=CompactionConfig(
        **{**dataclasses.asdict(model_config.compaction), "enabled": enabled}))


def decision(dyna):
    """One decision's work, ``(state, k) -> (state, (PhaseStats, PlanStats))``: a phase,
    then the planning with K that follows it."""
    def fn(state, k):
        state, stats = dyna.phase(state)
        state, plans = dyna.plan(state, k)
        return state, (stats, plans)
    return fn


def merged(stats):
    """A decision's (PhaseStats, PlanStats) as one namespace of numpy arrays."""
    return types.SimpleNamespace(**{f: np.asarray(getattr(x, f)) for x in stats
                                    for f in x.__dataclass_fields__})


class Setup:
    """The compiled functions of one (env, config, B)."""

    def __init__(self, env_name: str, preset: str, config: DynaConfig, batch: int, seed: int,
                 compact_model_vmap: bool = True):
        self.env_name, self.config, self.batch = env_name, config, batch
        self.env, self.params = make(env_name, preset)
        self.compact_model_vmap = compact_model_vmap
        config = dataclasses.replace(config, model=with_compaction(config.model,
                                                                   compact_model_vmap))
        self.config = config
        self.dyna = make_dyna(self.env, config)
        keys = jax.random.split(jax.random.PRNGKey(seed), batch)
        self.mesh = batch_mesh(batch)  # the largest device count dividing B
        init = jax.jit(shard_runs(self.dyna.init, (0, None), self.mesh))
        self.state = jax.block_until_ready(init(keys, self.params))
        phase = jax.jit(shard_runs(decision(self.dyna), (0, None), self.mesh),
                        donate_argnums=0)
        self.compile_s, self.phase = compile_timed(phase, self.state, 0)
        self.memory = memory_analysis(self.phase)
        self.xla_phase_flops = xla_flops(self.phase)
        self.state_bytes = tree_bytes(self.state)

    def run_phases(self, state, k: int, n: int):
        """``n`` phases with K = k from ``state`` (donated): (state, [seconds], [stats])."""
        times, stats = [], []
        for _ in range(n):
            dt, (state, s) = timed(self.phase, state, k)
            times.append(dt)
            stats.append(merged(s))
        return state, times, stats


def summarize(setup: Setup, k: int, times, stats, flops: dict) -> dict:
    cfg, b = setup.config, setup.batch
    total = float(sum(times))
    devices = setup.mesh.size
    steps = b * cfg.phase_steps * len(times)
    real = int(sum(s.real_updates.sum() for s in stats))
    synthetic = int(sum(s.synthetic_updates.sum() for s in stats))
    model_upd = int(sum(
        model_minibatch_updates(s.step.astype(np.int64), s.model_epochs.astype(np.int64),
                                cfg.model).sum()
        for s in stats
    ))
    # Under vmap the training while_loop runs until the slowest run of the batch stops
    # (finished runs are masked), so the program computes B * (max epochs run) epochs.
    model_computed = int(sum(
        b * model_minibatch_updates(s.step[:1].astype(np.int64),
                                    s.model_epochs.max(keepdims=True).astype(np.int64),
                                    cfg.model)[0]
        for s in stats
    ))
    est = estimate_flops(flops, real + synthetic, model_upd)
    start_size = int(stats[0].step[0]) - cfg.phase_steps
    return {
        "env": setup.env_name,
        "batch_size": b,
        "devices": devices,
        "k": k,
        "phase_steps": cfg.phase_steps,
        "phases_timed": len(times),
        "buffer_size_at_start": start_size,
        "buffer_size_at_end": int(stats[-1].step[0]),
        "time_s": total,
        "phase_times_s": [float(t) for t in times],
        "env_steps": steps,
        "env_steps_per_sec": steps / total,
        "real_updates": real,
        "synthetic_updates": synthetic,
        "dqn_updates_per_sec": (real + synthetic) / total,
        "model_minibatch_updates": model_upd,
        "model_updates_per_sec": model_upd / total,
        "all_updates_per_sec": (real + synthetic + model_upd) / total,
        "model_minibatch_updates_computed": model_computed,
        "model_epochs_kept_mean": [float(s.model_epochs.mean()) for s in stats],
        "model_epochs_kept_max": [int(s.model_epochs.max()) for s in stats],
        "episodes_per_phase_mean": [float(s.num_episodes.mean()) for s in stats],
        "compile_s": setup.compile_s,
        "est_gflop": None if est is None else est / 1e9,
        "est_gflops_per_sec": None if est is None else est / 1e9 / total,
        "xla_cost_analysis_flops_loop_bodies_once": setup.xla_phase_flops,
        "state_bytes": setup.state_bytes,
        "compiled_memory": setup.memory,
        "maxrss_mb_after": maxrss_mb(),
        "device_memory": device_memory(),
    }


def warm_up(setup: Setup, fill_steps: int, fill_k: int, max_phases: int) -> tuple[Any, int]:
    """Untimed phases from the fresh state until D holds >= fill_steps (at least one)."""
    P = setup.config.phase_steps
    n = max(1, -(-fill_steps // P))
    if n + max_phases > setup.config.num_phases:
        raise SystemExit(
            f"{setup.env_name}: {n} warm-up + {max_phases} timed phases exceed the run's "
            f"{setup.config.num_phases} phases; lower --fill-steps or --phases"
        )
    state = setup.state
    setup.state = None  # donated below
    t0 = now()
    state, _, _ = setup.run_phases(state, fill_k, n)
    print(f"  warm-up: {n} phase(s) (K={fill_k}), D = {n * P} per run, "
          f"{now() - t0:.1f}s", flush=True)
    return state, n


# ---------------------------------------------------------------------------------------
# breakdown of one phase


def _phase_keys(keys):
    """The (train, eval) keys of the next phase from a batch of run keys (`phase_keys`)."""
    parts = jax.vmap(phase_keys)(keys)
    return parts.train, parts.evaluation


def breakdown(setup: Setup, state, k_plan: int) -> dict:
    """Times of plan(K), plan(0), model.train, evaluate and the K=0 phase from ``state``
    (kept). The residual, K=0 phase - plan(0) - model.train - evaluate, is acting + real
    updates + model-error statistics (+ the small phase bookkeeping)."""
    dyna, cfg, env = setup.dyna, setup.config, setup.env
    model = dyna.model
    # The other batching of model training, timed on the same inputs: compact vs plain.
    other = make_model(with_compaction(cfg.model, not setup.compact_model_vmap),
                       env.observation_size, env.num_actions)
    plan = jax.jit(jax.vmap(dyna.plan, in_axes=(0, None)))
    train = jax.jit(jax.vmap(model.train))
    evaluate = jax.jit(jax.vmap(dyna.evaluate, in_axes=(0, 0, None)), static_argnums=2)
    train_keys, eval_keys = _phase_keys(state.key)
    out: dict[str, Any] = {"env": setup.env_name, "batch_size": setup.batch, "k_plan": k_plan,
                           "buffer_size_at_start": int(np.asarray(state.step)[0])}
    compile_s = {}

    compile_s["plan"], plan_c = compile_timed(plan, state, k_plan)
    t_plan, (_, n_syn) = timed(plan_c, state, k_plan)
    # plan(K=0) is what a K=0 phase spends on planning: ~0 if the planning lax.cond stays
    # a real branch under vmap, as much as plan(K) if vmap turned it into a select (both
    # branches computed) because its predicate is batched.
    t_plan0, _ = timed(plan_c, state, 0)

    t_phase0, (after, stats) = timed(setup.phase, copy_tree(state), 0)
    stats = merged(stats)

    compile_s["train"], train_c = compile_timed(train, state.model, after.real, train_keys)
    t_train, (_, info) = timed(train_c, state.model, after.real, train_keys)
    epochs = np.asarray(info.epochs)
    _, other_c = compile_timed(jax.jit(jax.vmap(other.train)), state.model, after.real,
                               train_keys)
    t_other, (_, other_info) = timed(other_c, state.model, after.real, train_keys)
    label = "plain_vmap" if setup.compact_model_vmap else "compact_vmap"

    t_eval = 0.0
    if cfg.curve_eval_episodes > 0:
        compile_s["evaluate"], eval_c = compile_timed(evaluate, after, eval_keys,
                                                      cfg.curve_eval_episodes)
        t_eval, _ = timed(eval_c, after, eval_keys)
    residual = t_phase0 - t_plan0 - t_train - t_eval
    # A K=k_plan phase: the K=0 phase with plan(K) in place of plan(0).
    phase_k = t_phase0 - t_plan0 + t_plan
    parts = {
        f"plan_K{k_plan}": t_plan,
        "model_train": t_train,
        "evaluate": t_eval,
        "acting+real_updates+model_error_stats": residual,
    }
    out.update({
        "seconds": parts,
        "fraction_of_K_phase": {name: t / phase_k for name, t in parts.items()},
        "phase_K0_s": t_phase0,
        "plan_K0_s": t_plan0,
        "k0_skips_planning": bool(t_plan0 < 0.5 * t_plan),
        "phase_K_estimate_s": phase_k,
        "synthetic_updates_per_run": int(np.asarray(n_syn)[0]),
        "model_epochs_kept_in_phase": stats.model_epochs.tolist(),
        "model_epochs_kept_in_breakdown": epochs.tolist(),
        "model_epochs_kept_max": int(epochs.max()),
        "epochs_match": bool(np.array_equal(epochs, stats.model_epochs)),
        "model_train_compact_vmap": setup.compact_model_vmap,
        f"model_train_{label}_s": t_other,
        f"model_epochs_kept_{label}": np.asarray(other_info.epochs).tolist(),
        "compile_s": compile_s,
    })
    del after
    return out


# ---------------------------------------------------------------------------------------
# capacity sweep


def sweep_capacity(env_name: str, preset: str, capacities, batch: int, phase_steps: int,
                   seed: int) -> list[dict]:
    """One K=0 phase (after one warm-up phase) at fixed P for each buffer capacity C."""
    results = []
    for cap in capacities:
        cfg = DynaConfig(total_steps=cap, phase_steps=phase_steps, curve_eval_episodes=0,
                         model=ModelConfig(max_epochs=1))
        setup = Setup(env_name, preset, cfg, batch, seed)
        state = setup.state
        setup.state = None
        state, _, _ = setup.run_phases(state, 0, 1)  # warm-up phase
        keep = copy_tree(state)
        state, times, stats = setup.run_phases(state, 0, 1)
        # model.train on its own (same inputs as inside the phase), to split it out.
        model = setup.dyna.model
        train_keys, _ = _phase_keys(keep.key)
        _, train_c = compile_timed(jax.jit(jax.vmap(model.train)), keep.model, state.real,
                                   train_keys)
        t_train, _ = timed(train_c, keep.model, state.real, train_keys)
        t = times[0]
        steps = batch * phase_steps
        rec = {
            "env": env_name, "capacity": cap, "batch_size": batch, "phase_steps": phase_steps,
            "buffer_size_at_end": int(stats[0].step[0]),
            "phase_s": t, "env_steps_per_sec": steps / t,
            "model_train_s": t_train,
            "env_steps_per_sec_excl_model_train": steps / max(t - t_train, 1e-9),
            "compile_s": setup.compile_s, "state_bytes": setup.state_bytes,
            "maxrss_mb_after": maxrss_mb(),
        }
        results.append(rec)
        print(f"  {env_name:12s} C={cap:<7d} B={batch:<4d} phase {t:6.2f}s "
              f"{fmt_rate(rec['env_steps_per_sec']):>8s} steps/s  (model.train {t_train:5.2f}s; "
              f"without it {fmt_rate(rec['env_steps_per_sec_excl_model_train']):>8s} steps/s)  "
              f"compile {setup.compile_s:5.1f}s", flush=True)
        del state, keep, setup
    return results


# ---------------------------------------------------------------------------------------
# main


def parse_args(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog="Default measurement: " + MEASURES,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON output path")
    ap.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS))
    ap.add_argument("--preset", default="paper-train", help="env preset (rlmeta.envs.make)")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16, 64, 256],
                    help="numbers of vmapped runs B")
    ap.add_argument("--k", type=int, nargs="+", default=[0, 16],
                    help="rollout lengths K (unbatched; one compiled program serves all)")
    ap.add_argument("--phases", type=int, default=2, help="timed phases per (env, B, K)")
    ap.add_argument("--fill-steps", type=int, default=0,
                    help="pre-fill D to at least this many transitions with untimed phases "
                         "(rounded up to whole phases; 0: one warm-up phase), e.g. N/2 "
                         "for the mid-run cost")
    ap.add_argument("--fill-k", type=int, default=0, help="K of the untimed warm-up phases")
    ap.add_argument("--breakdown-batch", type=int, default=16,
                    help="B of the per-env breakdown (plan / model.train / evaluate / rest)")
    ap.add_argument("--breakdown-k", type=int, default=16, help="K of the breakdown's plan")
    ap.add_argument("--no-breakdown", action="store_true", help="skip the breakdown")
    ap.add_argument("--no-main", action="store_true",
                    help="skip the (env, B, K) throughput sweep")
    ap.add_argument("--sweep-capacity", action="store_true",
                    help="also time one K=0 phase at fixed P for several buffer capacities")
    ap.add_argument("--capacities", type=int, nargs="+", default=[4000, 40000, 150000],
                    help="buffer capacities C (= total_steps) of --sweep-capacity")
    ap.add_argument("--sweep-batch", type=int, default=64, help="B of --sweep-capacity")
    ap.add_argument("--sweep-phase-steps", type=int, default=2000,
                    help="P of --sweep-capacity (must divide every capacity)")
    ap.add_argument("--no-flops", action="store_true", help="skip the FLOP estimate")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--devices", type=int, default=None,
                    help="XLA CPU devices to split each batch over (default: one per core)")
    ap.add_argument("--plain-model-vmap", action="store_true",
                    help="train the models with a plain vmap (every run steps until the "
                         "batch's slowest stops) instead of the compacting batching rule: "
                         "the before of that optimisation")
    ap.add_argument("--quick", action="store_true",
                    help="tiny smoke run: B 1 and 4, N=2000, P=500, 3 model epochs, 1 timed "
                         "phase, breakdown at B=4, capacities 1000 4000 (with "
                         "--sweep-capacity, P=500, B=4); sizes given explicitly still win")
    args = ap.parse_args(argv)
    if args.quick:
        defaults = ap.parse_args([])
        for name, value in (("batch_sizes", [1, 4]), ("phases", 1), ("breakdown_batch", 4),
                            ("capacities", [1000, 4000]), ("sweep_batch", 4),
                            ("sweep_phase_steps", 500)):
            if getattr(args, name) == getattr(defaults, name):
                setattr(args, name, value)
        if args.out == defaults.out:
            args.out = REPO / "benchmarks" / "results" / "inner_loop_quick.json"
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    device = jax.devices()[0]
    print(f"jax {jax.__version__} on {device.platform} ({device.device_kind}), "
          f"{os.cpu_count()} CPUs{'; QUICK smoke configuration' if args.quick else ''}",
          flush=True)
    t_start = now()
    results, breakdowns, flops_by_env, sweep = [], [], {}, []

    for env_name in args.envs:
        config = make_config(env_name, args.quick)
        env, _ = make(env_name, args.preset)
        flops = {} if args.no_flops else flop_costs(env, config)
        flops_by_env[env_name] = flops
        batches = [] if args.no_main else list(args.batch_sizes)
        if not args.no_breakdown and args.breakdown_batch not in batches:
            batches.append(args.breakdown_batch)
        for b in sorted(batches):
            print(f"[{env_name} B={b}] N={config.total_steps} P={config.phase_steps}",
                  flush=True)
            setup = Setup(env_name, args.preset, config, b, args.seed,
                          compact_model_vmap=not args.plain_model_vmap)
            print(f"  compile {setup.compile_s:.1f}s, state {setup.state_bytes / 2**20:.0f} MiB",
                  flush=True)
            timed_phases = args.phases if (not args.no_main and b in args.batch_sizes) else 0
            state, n_warm = warm_up(setup, args.fill_steps, args.fill_k,
                                    max(timed_phases, 1))
            if not args.no_breakdown and b == args.breakdown_batch:
                bd = breakdown(setup, state, args.breakdown_k)
                bd["warmup_phases"] = n_warm
                breakdowns.append(bd)
                secs = ", ".join(f"{n} {t:.2f}s" for n, t in bd["seconds"].items())
                print(f"  breakdown: {secs}; K=0 phase {bd['phase_K0_s']:.2f}s of which "
                      f"plan(K=0) {bd['plan_K0_s']:.2f}s (epochs match: "
                      f"{bd['epochs_match']})", flush=True)
            if timed_phases:
                ks = list(args.k)
                for i, k in enumerate(ks):
                    start = state if i == len(ks) - 1 else copy_tree(state)
                    end, times, stats = setup.run_phases(start, k, timed_phases)
                    del end
                    rec = summarize(setup, k, times, stats, flops)
                    rec["warmup_phases"] = n_warm
                    results.append(rec)
                    print(f"  K={k:<3d} {rec['time_s']:7.2f}s for {timed_phases} phase(s): "
                          f"{fmt_rate(rec['env_steps_per_sec'])} env steps/s, "
                          f"{fmt_rate(rec['dqn_updates_per_sec'])} DQN upd/s, "
                          f"{fmt_rate(rec['model_updates_per_sec'])} model upd/s, "
                          f"RSS {rec['maxrss_mb_after']:.0f} MiB", flush=True)
            del state, setup

    if args.sweep_capacity:
        print(f"capacity sweep: B={args.sweep_batch} P={args.sweep_phase_steps} K=0, "
              f"1 model epoch, no curve eval", flush=True)
        for env_name in args.envs:
            sweep += sweep_capacity(env_name, args.preset, args.capacities, args.sweep_batch,
                                    args.sweep_phase_steps, args.seed)

    total_s = now() - t_start
    print_tables(results, breakdowns, sweep, device)
    report = {
        "benchmark": "inner_loop",
        "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "jax_version": jax.__version__,
        "jaxlib_version": _version("jaxlib"),
        "platform": device.platform,
        "device": str(device),
        "device_kind": device.device_kind,
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "python": platform.python_version(),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "configs": {e: _config_dict(make_config(e, args.quick)) for e in args.envs},
        "measures": MEASURES,
        "flops_per_update": flops_by_env,
        "flops_note": ("est_gflop = (real + synthetic DQN updates) * flops_per_update.dqn_update"
                       " + model minibatch updates * flops_per_update.model_update (XLA cost "
                       "analysis of the loop-free update functions); acting, env steps, model"
                       " rollouts and validation passes are left out, so it is a lower bound."
                       " xla_cost_analysis_flops_loop_bodies_once is XLA's count for the whole"
                       " phase program, which counts every loop body once: not a total."),
        "model_updates_note": ("model_minibatch_updates = sum over runs and phases of epochs_run"
                               " * ceil(n_train / batch), n_train = size - size // 5, "
                               "epochs_run = min(epochs_kept + 1, max_epochs) (the rejected "
                               "epoch that stops training is computed too). Under vmap the "
                               "training while_loop runs until the batch's slowest run stops "
                               "(finished runs masked): model_minibatch_updates_computed = "
                               "B * epochs_run(max over the batch) * ceil(n_train / batch) "
                               "per phase is what the program executes, so model-training "
                               "time follows the batch's maximum epochs, not the mean."),
        "peak_rss_mb": maxrss_mb(),
        "total_s": total_s,
        "results": results,
        "breakdown": breakdowns,
        "capacity_sweep": sweep,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out} ({total_s:.0f}s)")
    return report


def _config_dict(config: DynaConfig) -> dict:
    import dataclasses

    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def _epochs(r) -> str:
    """Model epochs kept: mean over runs and timed phases / max over both."""
    return f"{np.mean(r['model_epochs_kept_mean']):.1f}/{max(r['model_epochs_kept_max'])}"


def print_tables(results, breakdowns, sweep, device) -> None:
    if results:
        print(f"\nWhole phases ({device.platform}, {device.device_kind}, jax {jax.__version__})")
        head = (f"{'env':12s} {'B':>4s} {'K':>3s} {'D at start':>10s} {'s/phase':>8s} "
                f"{'env steps/s':>11s} {'DQN upd/s':>10s} {'model upd/s':>11s} "
                f"{'ep mean/max':>11s} {'GFLOP/s':>8s} {'compile s':>9s} {'RSS MiB':>8s}")
        print(head)
        print("-" * len(head))
        for r in results:
            g = r["est_gflops_per_sec"]
            print(f"{r['env']:12s} {r['batch_size']:4d} {r['k']:3d} "
                  f"{r['buffer_size_at_start']:10d} {r['time_s'] / r['phases_timed']:8.2f} "
                  f"{fmt_rate(r['env_steps_per_sec']):>11s} "
                  f"{fmt_rate(r['dqn_updates_per_sec']):>10s} "
                  f"{fmt_rate(r['model_updates_per_sec']):>11s} "
                  f"{_epochs(r):>11s} "
                  f"{(f'{g:.2f}' if g is not None else '-'):>8s} {r['compile_s']:9.1f} "
                  f"{r['maxrss_mb_after']:8.0f}")
        print("DQN upd = real + synthetic updates; model upd = model minibatch (Adam) steps "
              "of each run's own epochs;\nep mean/max = model epochs kept per run, mean and "
              "max over the batch (vmapped training runs to the max); GFLOP/s: update FLOPs "
              "only (lower bound)")
    for bd in breakdowns:
        print(f"\nBreakdown of one phase: {bd['env']} B={bd['batch_size']}, D = "
              f"{bd['buffer_size_at_start']} at start (K={bd['k_plan']} phase ~ "
              f"{bd['phase_K_estimate_s']:.2f}s = K=0 phase - plan(0) + plan(K); model epochs kept, max "
              f"over batch: {bd['model_epochs_kept_max']})")
        for name, t in bd["seconds"].items():
            print(f"  {name:40s} {t:8.2f}s {100 * bd['fraction_of_K_phase'][name]:6.1f}%")
        print(f"  K=0 phase {bd['phase_K0_s']:.2f}s, of which plan(K=0) {bd['plan_K0_s']:.2f}s"
              + ("" if bd["k0_skips_planning"] else
                 "  <- K=0 does NOT skip planning (vmap turned the lax.cond into a select)"))
        for label in ("plain_vmap", "compact_vmap"):
            if f"model_train_{label}_s" in bd:
                print(f"  model_train with the {label.replace('_', ' ')} instead: "
                      f"{bd[f'model_train_{label}_s']:.2f}s (model_train above: "
                      f"{bd['seconds']['model_train']:.2f}s)")
    if sweep:
        print("\nCapacity sweep (K=0, fixed P): per-step cost should not grow with C")
        for r in sweep:
            print(f"  {r['env']:12s} C={r['capacity']:<7d} {fmt_rate(r['env_steps_per_sec']):>8s} "
                  f"steps/s; excl. model.train "
                  f"{fmt_rate(r['env_steps_per_sec_excl_model_train']):>8s}")


if __name__ == "__main__":
    main()

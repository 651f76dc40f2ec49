"""Inner-loop throughput: whole Dyna-DQN phases, in real env steps and updates per second.

What is timed is what training runs: one decision (``dyna.phase`` then ``dyna.plan(K)``,
`harness.decision`), ``jit(shard_runs(vmap(decision)), donate_argnums=0)`` over a batch
of ``B`` independent runs split over one XLA CPU device per core (``--devices``), with K
passed unbatched (a Python int), so that the planning ``lax.cond`` stays a real branch and
K = 0 skips the synthetic work (``--breakdown`` checks it). One phase = planning with K
(P synthetic steps, one DQN update each), P real steps (one DQN update each), model
training on all of D (early stopping, up to 30 epochs), model-error statistics and the
learning-curve evaluation. One compiled program per (env, B) serves every K.

Default measurement (per env, B, K): a fresh run (``DynaConfig.paper(env)``, env preset
``paper-train``), one untimed warm-up phase (phase 1, which never plans), then
``--phases`` (default 2) timed phases: the *early-run* cost (D holds P..3P transitions).
Phases get dearer as D grows (model training covers all of D); ``--fill-steps N/2``
measures the mid-run cost (warm-up phases with K = ``--fill-k`` until D holds that many).
All K of one (env, B) start from copies of the same warm-up state. Also reported:
compile time (apart), peak RSS, XLA's memory analysis and a FLOP estimate (`flop_costs`).

Options that answer "where does the time go":

- ``--breakdown``: one phase at ``--breakdown-batch`` split into plan(K) / plan(0) /
  model.train (and the other model batching on the same inputs) / evaluate / residual
  (acting + real updates + model-error statistics), each part jitted and vmapped alone.
- ``--profile``: instead of the sweep, an op-level `jax.profiler` trace (`harness.op_profile`)
  of ``plan`` (K = ``--profile-k``) and of a K = 0 ``phase`` of a plain-vmap batch of
  ``--profile-batch`` runs on one device, after ``--profile-fill-phases`` phases at
  P = ``--profile-phase-steps`` (buffer capacity the paper's); per loop step, by op
  category, with the costliest ops. Tracing adds per-op overhead: read the split.
- ``--sweep-capacity``: one K = 0 phase at fixed P for several buffer capacities (per-step
  cost should not grow with capacity).

Usage::

    python -m benchmarks.inner_loop --quick                  # ~2 min smoke run (scratch out)
    python -m benchmarks.inner_loop                          # full sweep, 1-2 h on 2 cores
    python -m benchmarks.inner_loop --envs mountaincar --batch-sizes 16 --k 16 --phases 1
    python -m benchmarks.inner_loop --batch-sizes 32 64 --phases 1 --breakdown --breakdown-batch 32
    python -m benchmarks.inner_loop --fill-steps 75000 --envs mountaincar
    python -m benchmarks.inner_loop --profile --envs mountaincar     # ~2 min

Writes ``benchmarks/results/inner_loop.json`` (``--profile``: ``inner_loop_profile.json``;
``--quick``: a scratch file under the temp dir), or ``--out``.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import types
from typing import Any

from benchmarks import harness

# One XLA CPU device per core (before jax starts its backend), as training does;
# --devices N to choose. --profile traces the one-device program.
harness.host_devices(default=1 if "--profile" in sys.argv[1:] else None)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.harness import (  # noqa: E402
    compile_timed, copy_tree, fmt_rate, maxrss_mb, now, timed)
from rlmeta import buffer as replay  # noqa: E402
from rlmeta.compaction import CompactionConfig  # noqa: E402
from rlmeta.dqn import make_dqn  # noqa: E402
from rlmeta.dyna import DynaConfig, make_dyna, phase_keys  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.model import VALIDATION_EVERY, ModelConfig, make_model  # noqa: E402
from rlmeta.parallel import batch_mesh, shard_runs  # noqa: E402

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


def device_memory() -> dict | None:
    """The device's memory counters (in use, peak, limit), or None where the backend has none."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # pragma: no cover - backend without memory stats
        return None
    if not stats:
        return None
    keys = ("bytes_in_use", "peak_bytes_in_use", "bytes_limit")
    return {k: int(stats[k]) for k in keys if k in stats}


def memory_analysis(compiled) -> dict | None:
    """XLA's memory analysis of a compiled program (argument, output, temp sizes), or None."""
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


# ---------------------------------------------------------------------------------------
# configuration


def make_config(env_name: str, quick: bool) -> DynaConfig:
    """The paper config of ``env_name``, or a tiny one with the same code paths with ``quick``."""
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
    """Floating-point operations of ``dqn_updates`` DQN updates and ``model_updates``
    model updates from XLA's per-update counts, or None without them."""
    if flops.get("dqn_update") is None or flops.get("model_update") is None:
        return None
    return dqn_updates * flops["dqn_update"] + model_updates * flops["model_update"]


# ---------------------------------------------------------------------------------------
# one (env, batch size): compile, warm up, time each K


def with_compaction(model_config: ModelConfig, enabled: bool) -> ModelConfig:
    """``model_config`` with the compacting batching rule of training on or off."""
    return dataclasses.replace(model_config, compaction=CompactionConfig(
        **{**dataclasses.asdict(model_config.compaction), "enabled": enabled}))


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
        phase = jax.jit(shard_runs(harness.decision(self.dyna), (0, None), self.mesh),
                        donate_argnums=0)
        self.compile_s, self.phase = compile_timed(phase, self.state, 0)
        self.memory = memory_analysis(self.phase)
        self.xla_phase_flops = xla_flops(self.phase)
        self.state_bytes = harness.tree_bytes(self.state)

    def run_phases(self, state, k: int, n: int):
        """``n`` phases with K = k from ``state`` (donated): (state, [seconds], [stats])."""
        times, stats = [], []
        for _ in range(n):
            dt, (state, s) = timed(self.phase, state, k)
            times.append(dt)
            stats.append(merged(s))
        return state, times, stats


def summarize(setup: Setup, k: int, times, stats, flops: dict) -> dict:
    """One (setup, K) row of the report: rates per second of env steps, DQN and model
    updates, episodes, compile time and memory."""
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
    keys = jax.vmap(phase_keys)(state.key)  # the keys the phase derives from state.key
    train_keys, eval_keys = keys.train, keys.evaluation
    out: dict[str, Any] = {"env": setup.env_name, "batch_size": setup.batch, "k_plan": k_plan,
                           "buffer_size_at_start": int(np.asarray(state.step)[0])}
    compile_s = {}

    compile_s["plan"], plan_c = compile_timed(plan, state, k_plan)
    t_plan, (_, plans) = timed(plan_c, state, k_plan)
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
        "synthetic_updates_per_run": int(np.asarray(plans.synthetic_updates)[0]),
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
        train_keys = jax.vmap(phase_keys)(keep.key).train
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
# op-level profile of plan and phase


def profile(env_name: str, preset: str, batch: int, phase_steps: int, fill_phases: int,
            k: int, top: int) -> dict:
    """`harness.op_profile` of ``plan`` (K = k) and a K = 0 ``phase`` (plain jit(vmap),
    one device) after ``fill_phases`` phases, per loop step (P per call)."""
    env, params = make(env_name, preset)
    config = DynaConfig.paper(env_name, phase_steps=phase_steps)
    dyna = make_dyna(env, config)
    state = jax.jit(jax.vmap(dyna.init, in_axes=(0, None)))(
        jax.random.split(jax.random.PRNGKey(0), batch), params)
    # K traced: the one compiled phase program fills the batch and is then profiled.
    phase = jax.jit(jax.vmap(dyna.phase)).lower(state).compile()
    for _ in range(fill_phases):
        state, _ = phase(state)
    plan = jax.jit(jax.vmap(dyna.plan, in_axes=(0, None))).lower(state, k).compile()
    out = {"env": env_name, "batch_size": batch, "phase_steps": phase_steps,
           "fill_phases": fill_phases, "k": k}
    for name, (compiled, call_args) in {"plan": (plan, (state, k)),
                                        "phase": (phase, (state,))}.items():
        jax.block_until_ready(compiled(*call_args))  # warm-up
        rec = harness.op_profile(compiled, call_args, phase_steps, top)
        rec["traced_us_per_run_step"] = rec["traced_us_per_step"] / batch
        out[name] = rec
        print(f"\n{env_name} {name}, B={batch}, P={phase_steps}: traced "
              f"{rec['traced_us_per_run_step']:.1f} us per run-step")
        harness.print_profile(rec, top=top)
    return out


# ---------------------------------------------------------------------------------------
# main


def parse_args(argv=None):
    """The benchmark's command line (``argv``, or ``sys.argv[1:]`` if None)."""
    ap = harness.parser(__doc__, "inner_loop")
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
    ap.add_argument("--no-main", action="store_true",
                    help="skip the (env, B, K) throughput sweep")
    ap.add_argument("--breakdown", action="store_true",
                    help="also split one phase: plan / model.train / evaluate / rest")
    ap.add_argument("--breakdown-batch", type=int, default=16, help="B of the breakdown")
    ap.add_argument("--breakdown-k", type=int, default=16, help="K of the breakdown's plan")
    ap.add_argument("--profile", action="store_true",
                    help="instead of the sweep: op-level trace of plan and phase (one device)")
    ap.add_argument("--profile-batch", type=int, default=16, help="B of --profile")
    ap.add_argument("--profile-phase-steps", type=int, default=2000,
                    help="P of --profile (must divide N; small keeps the trace small)")
    ap.add_argument("--profile-fill-phases", type=int, default=2,
                    help="K = 0 phases before tracing")
    ap.add_argument("--profile-k", type=int, default=16, help="K of the traced plan")
    ap.add_argument("--top", type=int, default=25, help="costliest ops listed by --profile")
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
                    help="XLA CPU devices to split each batch over (default: one per core; "
                         "read before jax starts, so only from the command line)")
    ap.add_argument("--plain-model-vmap", action="store_true",
                    help="train the models with a plain vmap (every run steps until the "
                         "batch's slowest stops) instead of the compacting batching rule")
    ap.add_argument("--quick", action="store_true",
                    help="tiny smoke run: B 1 and 4, N=2000, P=500, 3 model epochs, 1 timed "
                         "phase, breakdown at B=4, capacities 1000 4000 (with "
                         "--sweep-capacity, P=500, B=4), profile B=4 P=500 1 fill phase; "
                         "sizes given explicitly still win; default --out in the temp dir")
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "batch_sizes", "phases", "breakdown_batch",
                             "profile_batch", "profile_phase_steps", "profile_fill_phases",
                             "profile_k", "top", "sweep_batch", "sweep_phase_steps")
    defaults = ap.parse_args([])
    if args.quick:
        for name, value in (("batch_sizes", [1, 4]), ("phases", 1), ("breakdown_batch", 4),
                            ("capacities", [1000, 4000]), ("sweep_batch", 4),
                            ("sweep_phase_steps", 500), ("profile_batch", 4),
                            ("profile_phase_steps", 500), ("profile_fill_phases", 1)):
            if getattr(args, name) == getattr(defaults, name):
                setattr(args, name, value)
    if args.out == defaults.out and (args.quick or args.profile):
        name = "inner_loop_profile.json" if args.profile else "inner_loop.json"
        args.out = (harness.SCRATCH if args.quick else harness.RESULTS) / name
    return args


def main(argv=None) -> dict:
    """Time every (env, batch size, K) and write the JSON report; returns the report."""
    args = parse_args(argv)
    device = jax.devices()[0]
    print(harness.describe() + ("; QUICK smoke configuration" if args.quick else ""),
          flush=True)
    t_start = now()
    if args.profile:
        profiles = [profile(e, args.preset, args.profile_batch, args.profile_phase_steps,
                            args.profile_fill_phases, args.profile_k, args.top)
                    for e in args.envs]
        return harness.write(args.out, "inner_loop_profile", args, total_s=now() - t_start,
                             results=profiles)
    results, breakdowns, flops_by_env, sweep = [], [], {}, []

    for env_name in args.envs:
        config = make_config(env_name, args.quick)
        env, _ = make(env_name, args.preset)
        flops = {} if args.no_flops else flop_costs(env, config)
        flops_by_env[env_name] = flops
        batches = [] if args.no_main else list(args.batch_sizes)
        if args.breakdown and args.breakdown_batch not in batches:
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
            if args.breakdown and b == args.breakdown_batch:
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
    return harness.write(
        args.out, "inner_loop", args,
        configs={e: _config_dict(make_config(e, args.quick)) for e in args.envs},
        measures=MEASURES,
        flops_per_update=flops_by_env,
        flops_note=("est_gflop = (real + synthetic DQN updates) * flops_per_update.dqn_update"
                    " + model minibatch updates * flops_per_update.model_update (XLA cost "
                    "analysis of the loop-free update functions); acting, env steps, model"
                    " rollouts and validation passes are left out, so it is a lower bound."
                    " xla_cost_analysis_flops_loop_bodies_once is XLA's count for the whole"
                    " phase program, which counts every loop body once: not a total."),
        model_updates_note=("model_minibatch_updates = sum over runs and phases of epochs_run"
                            " * ceil(n_train / batch), n_train = size - size // 5, "
                            "epochs_run = min(epochs_kept + 1, max_epochs) (the rejected "
                            "epoch that stops training is computed too). Under vmap the "
                            "training while_loop runs until the batch's slowest run stops "
                            "(finished runs masked): model_minibatch_updates_computed = "
                            "B * epochs_run(max over the batch) * ceil(n_train / batch) "
                            "per phase is what the program executes, so model-training "
                            "time follows the batch's maximum epochs, not the mean."),
        total_s=total_s, results=results, breakdown=breakdowns, capacity_sweep=sweep)


def _config_dict(config: DynaConfig) -> dict:
    import dataclasses

    return json.loads(json.dumps(dataclasses.asdict(config), default=str))


def _epochs(r) -> str:
    """Model epochs kept: mean over runs and timed phases / max over both."""
    return f"{np.mean(r['model_epochs_kept_mean']):.1f}/{max(r['model_epochs_kept_max'])}"


def print_tables(results, breakdowns, sweep, device) -> None:
    """Print the report's tables (whole phases, breakdowns, the batch sweep)."""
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
              f"{bd['phase_K_estimate_s']:.2f}s = K=0 phase - plan(0) + plan(K); "
              f"model epochs kept, max "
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

"""Model training under vmap: the compacting batching rule against the plain vmap.

From a real run state (B runs of the paper config, K = 0 decisions until D holds
``--fill-steps`` transitions, the batch split over the CPU devices as training does),
times ``jit(vmap(model.train))`` on the same inputs (the last phase's starting model, its
buffer and its training key, `rlmeta.dyna.phase_keys`) with
``CompactionConfig(enabled=False)`` (the plain vmap: every run steps until the batch's
slowest stops) and with the compacting rule at each ``--lanes`` (each epoch on the whole
batch while more than 3/4 of it trains, then only on the runs still training, that many at
a time), interleaved ``--repeats`` times on one device so that machine noise hits all
alike. Compile time apart; each call ends with ``block_until_ready``.

``--synthetic``: no Dyna phases; B buffers of ``--capacity`` rows holding ``--size``
transitions of a smooth synthetic MountainCar-sized system (obs 2, actions 3), one start
model per run, ``ModelConfig(max_epochs=--max-epochs)``, and three variants: the plain
vmap, 4-lane compaction always (``full_width_above=1.0``) and the default rule.

    python -m benchmarks.model_training                          # D = 40k, B = 16, ~5 min
    python -m benchmarks.model_training --fill-steps 140000 --batch 32   # late in a run
    python -m benchmarks.model_training --synthetic              # B = 16, D = 140k, ~4 min

Writes ``benchmarks/results/model_training.json`` (``--synthetic``:
``model_training_synthetic.json``), or ``--out``: per variant the times of every repeat,
best and median, compile time, the kept epochs per run and the run-epochs it computes
(plain: B x max epochs run; compact: per epoch the active runs rounded up to whole chunks).
"""

from __future__ import annotations

import dataclasses

from benchmarks import harness

harness.host_devices()  # one CPU device per core for the fill phases, before jax starts

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from rlmeta import buffer as replay  # noqa: E402
from rlmeta.compaction import CompactionConfig  # noqa: E402
from rlmeta.dyna import DynaConfig, make_dyna, phase_keys  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.model import ModelConfig, make_model  # noqa: E402
from rlmeta.parallel import batch_mesh, shard_runs  # noqa: E402

SYNTHETIC = {"plain_vmap": CompactionConfig(enabled=False),
             "compact_4_lanes_always": CompactionConfig(lanes=4, full_width_above=1.0),
             "default": CompactionConfig()}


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


def real_inputs(env_name: str, batch: int, fill_steps: int, seed: int):
    """``(env, config, (model, buffer, train keys), D)``: the inputs of the model training
    of the decision that brings D to >= ``fill_steps`` (K = 0 decisions from a fresh run)."""
    env, params = make(env_name, "paper-train")
    config = DynaConfig.paper(env_name)
    dyna = make_dyna(env, config)
    mesh = batch_mesh(batch)
    init = jax.jit(shard_runs(dyna.init, (0, None), mesh))
    state = init(jax.random.split(jax.random.PRNGKey(seed), batch), params)
    step = jax.jit(shard_runs(harness.decision(dyna), (0, None), mesh), donate_argnums=0)
    for _ in range(-(-fill_steps // config.phase_steps) - 1):
        state, _ = step(state, 0)
    before = harness.copy_tree(state)  # the last fill phase's training is the one re-timed
    state, (stats, _) = jax.block_until_ready(step(state, 0))
    train_keys = jax.vmap(phase_keys)(before.key).train
    inputs = jax.device_put((before.model, state.real, train_keys), jax.devices()[0])
    return env, config, inputs, int(np.asarray(stats.step)[0])


def synthetic_inputs(batch: int, size: int, capacity: int):
    """``(buffer, keys)``: ``batch`` buffers of a smooth synthetic 2-d, 3-action system."""
    b, cap, obs_size, actions = batch, capacity, 2, 3
    key = jax.random.PRNGKey(0)
    obs = jax.random.normal(key, (b, cap, obs_size))
    act = jax.random.randint(key, (b, cap), 0, actions)
    nxt = obs + 0.1 * jnp.sin(obs) + 0.05 * (act[..., None] - 1)
    rows = jnp.concatenate([obs, act[..., None].astype(jnp.float32), -jnp.ones((b, cap, 1)),
                            nxt, (obs[..., :1] > 1.5).astype(jnp.float32)], -1)
    buf = replay.BufferState(data=rows, size=jnp.full((b,), size, jnp.int32),
                             position=jnp.zeros((b,), jnp.int32))
    return buf, jax.random.split(jax.random.PRNGKey(1), b)


def time_variants(models: dict, inputs_of: dict, repeats: int, max_epochs: int,
                  lanes_of: dict) -> dict:
    """Compile each variant's ``jit(vmap(train))`` apart, then time them interleaved."""
    calls, compile_s = {}, {}
    for name, model in models.items():
        compile_s[name], compiled = harness.compile_timed(jax.jit(jax.vmap(model.train)),
                                                          *inputs_of[name])
        calls[name] = (compiled, inputs_of[name])
    cpu_before = cpu_ticks()
    timings = harness.time_interleaved(calls, repeats)
    steal = steal_fraction(cpu_before, cpu_ticks())
    records = {}
    for name, t in timings.items():
        epochs = np.asarray(t.pop("result")[1].epochs)
        records[name] = {**t, "compile_s": compile_s[name], "epochs_kept": epochs.tolist(),
                         "run_epochs_computed": lane_epochs(epochs, max_epochs, lanes_of[name])}
        print(f"  {name:24s} best {t['best_s']:6.2f}s median {t['median_s']:6.2f}s compile "
              f"{compile_s[name]:5.1f}s  run-epochs computed "
              f"{records[name]['run_epochs_computed']:4d}  epochs kept mean "
              f"{epochs.mean():.2f} max {epochs.max()}", flush=True)
    plain = records["plain_vmap"]
    out = {
        "variants": records,
        "speedup_best": {n: plain["best_s"] / r["best_s"] for n, r in records.items()},
        "epochs_equal_plain": {n: r["epochs_kept"] == plain["epochs_kept"]
                               for n, r in records.items()},
        "steal_fraction_during_timing": steal,
        "note": ("epochs may differ between variants: which runs share a batched kernel "
                 "changes, and XLA's batched kernels round differently with the batch size"),
    }
    for name in records:
        print(f"  {name:24s} speed-up (best) {out['speedup_best'][name]:.2f}x; epochs "
              f"equal to plain: {out['epochs_equal_plain'][name]}")
    if steal is not None:
        print(f"  CPU steal time during timing: {100 * steal:.1f}% (noise from other VMs)")
    return out


def main(argv=None) -> dict:
    """Time both batching rules and write the JSON report; returns the report."""
    ap = harness.parser(__doc__, "model_training", repeats=3)
    ap.add_argument("--synthetic", action="store_true",
                    help="synthetic buffers instead of a real run state")
    ap.add_argument("--env", default="mountaincar", choices=["mountaincar", "acrobot"])
    ap.add_argument("--batch", type=int, default=16, help="runs B")
    ap.add_argument("--fill-steps", type=int, default=40000,
                    help="K=0 phases until D holds at least this many transitions")
    ap.add_argument("--lanes", type=int, nargs="+", default=[4],
                    help="lanes of the compacting rule (several: one variant each)")
    ap.add_argument("--size", type=int, default=140_000,
                    help="--synthetic: transitions per buffer")
    ap.add_argument("--capacity", type=int, default=150_000, help="--synthetic: buffer rows")
    ap.add_argument("--max-epochs", type=int, default=4, help="--synthetic: model epochs")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "batch", "fill_steps", "lanes", "repeats", "size",
                             "max_epochs")
    if args.size > args.capacity:
        ap.error("--size must be <= --capacity")
    if args.synthetic and args.out == ap.get_default("out"):
        args.out = harness.RESULTS / "model_training_synthetic.json"

    print(harness.describe(), flush=True)
    t_start = harness.now()
    if args.synthetic:
        buf, keys = synthetic_inputs(args.batch, args.size, args.capacity)
        models = {name: make_model(ModelConfig(max_epochs=args.max_epochs,
                                               compaction=compaction), 2, 3)
                  for name, compaction in SYNTHETIC.items()}
        inputs_of = {name: (jax.vmap(m.init)(keys), buf, keys) for name, m in models.items()}
        lanes_of = {name: c.lanes if c.enabled else None for name, c in SYNTHETIC.items()}
        out = time_variants(models, inputs_of, args.repeats, args.max_epochs, lanes_of)
        return harness.write(args.out, "model_training_synthetic", args, buffer_size=args.size,
                             total_s=harness.now() - t_start, **out)

    env, config, inputs, size = real_inputs(args.env, args.batch, args.fill_steps, args.seed)
    print(f"{args.env} B={args.batch}: D = {size} ({harness.now() - t_start:.0f}s)", flush=True)
    lanes_of = {"plain_vmap": None, **{f"compact_{n}_lanes": n for n in args.lanes}}
    models = {name: make_model(dataclasses.replace(config.model, compaction=CompactionConfig(
                  enabled=lanes is not None, lanes=lanes or 1)),
                  env.observation_size, env.num_actions)
              for name, lanes in lanes_of.items()}
    out = time_variants(models, {name: inputs for name in models}, args.repeats,
                        config.model.max_epochs, lanes_of)
    return harness.write(args.out, "model_training", args, buffer_size=size,
                         total_s=harness.now() - t_start, **out)


if __name__ == "__main__":
    main()

"""The cost per member of a population of metareasoners (`rlmeta.meta.make_population`).

What is timed is one meta-training batch as a study plays it (`MetaTrainer.play`,
learning on): B inner runs per member of the paper config for ``--env``, cut to
``--total-steps`` real steps (default one phase of 10k and its planning), split over one XLA CPU device per
core. First one metareasoner alone (``trainer.play``), then a population of S members for
each ``--sizes`` S (default 1, 2, 4), all in interleaved rounds so that machine noise hits
each alike; compile time apart, every call ended with ``block_until_ready``. The report
gives each one's seconds per call and per member, and the ratio of a member's cost in
the population to one metareasoner alone.

``--members-in-parallel`` picks how many members one step of the population's loop
vmaps (`make_population`): 1 (the default, the studies': one member after another,
bit-identical to lone trainings) or ``all`` (every member vmapped at once, for an
accelerator's width). On a CPU the B runs of one member already fill the cores, so the
cost per member is expected to stay flat (linear in S); on an accelerator ``all`` is
where members can share the device.

    python -m benchmarks.population                          # ~8 min on 2 cores
    python -m benchmarks.population --sizes 1 4 16 --members-in-parallel all   # a GPU

Writes ``benchmarks/results/population.json`` (``--out``).
"""

from __future__ import annotations

from benchmarks import harness

harness.host_devices()  # one CPU device per core, before jax initialises

import dataclasses  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from rlmeta.dyna import DynaConfig, make_dyna  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.meta import MetaConfig, make_meta_trainer, make_population, population_keys  # noqa: E402
from rlmeta.parallel import batch_mesh  # noqa: E402


def main(argv=None) -> dict:
    """Time one meta-batch alone and as a population and write the JSON report;
    returns the report."""
    ap = harness.parser(__doc__, "population", repeats=2)
    ap.add_argument("--env", default="acrobot", choices=["mountaincar", "acrobot"])
    ap.add_argument("--batch", type=int, default=10, help="B, inner runs per member")
    ap.add_argument("--total-steps", type=int, default=10_000,
                    help="real steps of each inner run, a multiple of the paper's 10k "
                    "phases (default one phase and its planning)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 2, 4],
                    help="population sizes S")
    ap.add_argument("--members-in-parallel", default="1",
                    help="members vmapped at once: an integer, or 'all' (S)")
    ap.add_argument("--devices", type=int, default=None,
                    help="XLA CPU devices (default: one per core; command line only)")
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "repeats", "batch", "total_steps", "sizes")
    if args.members_in_parallel != "all" and not args.members_in_parallel.isdigit():
        ap.error("--members-in-parallel takes an integer or 'all'")

    print(harness.describe(), flush=True)
    env, params = make(args.env, "paper-train")
    config = dataclasses.replace(DynaConfig.paper(args.env), total_steps=args.total_steps)
    dyna = make_dyna(env, config)
    mesh = batch_mesh(args.batch)
    trainer = make_meta_trainer(dyna, MetaConfig(batch_size=args.batch),
                                params.max_steps_in_episode, mesh)
    epsilon = 1.0  # the first batches' (every meta-action drawn, every K visited)

    def run_keys(size):
        return np.stack([jax.random.split(jax.random.PRNGKey(1_000 + s), args.batch)
                         for s in range(size)])

    calls, compile_s = {}, {}
    alone = trainer.init(jax.random.PRNGKey(0))
    compile_s["alone"], compiled = harness.compile_timed(
        jax.jit(trainer.play), alone, run_keys(1)[0], params, epsilon, True)
    calls["alone"] = (compiled, (alone, run_keys(1)[0], params, epsilon, True))
    for size in args.sizes:
        width = size if args.members_in_parallel == "all" else min(
            int(args.members_in_parallel), size)
        population = make_population(trainer, width)
        members = population.init(population_keys(0, size))
        name = f"S={size}"
        compile_s[name], compiled = harness.compile_timed(
            jax.jit(population.play), members, run_keys(size), params, epsilon, True)
        calls[name] = (compiled, (members, run_keys(size), params, epsilon, True))
        print(f"compiled {name} in {compile_s[name]:.1f} s", flush=True)
    timing = harness.time_interleaved(calls, args.repeats)
    base = timing["alone"]["best_s"]
    rows = {}
    for name, t in timing.items():
        t.pop("result")
        size = 1 if name == "alone" else int(name[2:])
        rows[name] = {**t, "members": size, "compile_s": compile_s[name],
                      "best_s_per_member": t["best_s"] / size,
                      "per_member_over_alone": t["best_s"] / size / base,
                      "real_env_steps_per_sec": size * args.batch * args.total_steps
                      / t["best_s"]}
        print(f"{name:>6}: best {t['best_s']:7.1f} s, per member "
              f"{rows[name]['best_s_per_member']:7.1f} s "
              f"({rows[name]['per_member_over_alone']:.2f} x alone)", flush=True)
    return harness.write(args.out, "population", args, devices=mesh.size, rows=rows)


if __name__ == "__main__":
    main()

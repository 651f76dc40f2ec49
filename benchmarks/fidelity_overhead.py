"""What the model-fidelity options and diagnostics cost: one K = 16 decision, A/B.

Times one decision (``dyna.phase`` then ``dyna.plan(16)``, `harness.decision`) of a batch
of ``B`` paper-budget runs on ``paper-train``, split over one XLA CPU device per core, for
these variants of ``DynaConfig.paper(env)``:

- ``no-diagnostics``: as is with ``diagnostics=False`` (the work of the code before the
  diagnostics, but the planning's end counters);
- ``as-is``: the paper's model, diagnostics on (the default);
- ``projection+balanced+threshold``: every candidate option on;
- ``known-termination``: the env's goal test on the predictions;
- the paper preset's variant (`rlmeta.dyna.PAPER_MODEL_VARIANT`), when it is none of these.

Every variant is applied to the paper's literal model (``DynaConfig.paper(env,
literal=True)``), so the rows mean the same whatever the paper preset's default is.

Every variant starts from copies of the same warm state (one untimed phase 1 of the as-is
variant: phase 1 never plans, so what the model learned there differs only by the
options' training loss), and the variants are timed in interleaved rounds (A B C D A B C
D ...) so that machine noise hits all alike. Reported: compile time apart, best and
median seconds per decision, env steps per second, and each variant's ratio to ``as-is``
and to ``no-diagnostics`` (best over best).

Usage::

    python -m benchmarks.fidelity_overhead --batch-size 16 --repeats 2   # ~20 min per env
    python -m benchmarks.fidelity_overhead --quick           # tiny smoke run (scratch out)

Writes ``benchmarks/results/fidelity_overhead.json`` (``--quick``: under the temp dir).
"""

from __future__ import annotations

import dataclasses
import sys

from benchmarks import harness

harness.host_devices()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.harness import compile_timed, fmt_rate  # noqa: E402
from rlmeta.dyna import MODEL_VARIANTS, PAPER_MODEL_VARIANT, DynaConfig, make_dyna  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.model import ModelConfig  # noqa: E402
from rlmeta.parallel import batch_mesh, shard_runs  # noqa: E402

ROLLOUT_LENGTH = 16


DEFAULT_VARIANTS = ("no-diagnostics", "as-is", "projection+balanced+threshold",
                    "known-termination")


def variants(base: DynaConfig, names=None) -> dict[str, DynaConfig]:
    """The timed configurations of the literal ``base``: ``names`` (no-diagnostics or
    `MODEL_VARIANTS` names; as-is always first), by default `DEFAULT_VARIANTS` and the
    paper preset's variant (see the module docstring)."""
    names = [*DEFAULT_VARIANTS, PAPER_MODEL_VARIANT] if names is None else names
    out = {}
    for name in dict.fromkeys(["as-is", *names]):
        out[name] = (dataclasses.replace(base, diagnostics=False) if name == "no-diagnostics"
                     else base.with_model_variant(name))
    return out


def base_config(env_name: str, quick: bool) -> DynaConfig:
    """The paper config of ``env_name`` (literal), or a tiny one with ``quick``."""
    if not quick:
        return DynaConfig.paper(env_name, literal=True)
    return DynaConfig(total_steps=1000, phase_steps=500, epsilon_decay_begin=500,
                      epsilon_decay_steps=500, max_episodes_per_phase=16,
                      curve_eval_episodes=2, model=ModelConfig(max_epochs=3))


def measure(env_name: str, batch_size: int, repeats: int, quick: bool,
            only: list[str] | None = None) -> dict:
    """Time the variants (``only`` these, in this order, as-is always among them)."""
    env, params = make(env_name, "paper-train")
    mesh = batch_mesh(batch_size)
    configs = variants(base_config(env_name, quick), only)
    keys = jax.random.split(jax.random.PRNGKey(0), batch_size)
    warm_dyna = make_dyna(env, configs["as-is"])
    state = jax.jit(shard_runs(warm_dyna.init, (0, None), mesh))(keys, params)
    state, _ = jax.block_until_ready(jax.jit(shard_runs(warm_dyna.phase, (0,), mesh))(state))
    calls, compile_s = {}, {}
    for name, config in configs.items():
        fn = jax.jit(shard_runs(harness.decision(make_dyna(env, config)), (0, None), mesh))
        compile_s[name], compiled = compile_timed(fn, state, ROLLOUT_LENGTH)
        calls[name] = (lambda s, c=compiled: c(s, ROLLOUT_LENGTH), (state,))  # no donation
    timings = harness.time_interleaved(calls, repeats)
    steps = batch_size * configs["as-is"].phase_steps
    out = {"env": env_name, "batch_size": batch_size, "rollout_length": ROLLOUT_LENGTH,
           "variants": {}}
    for name, t in timings.items():
        _, (stats, _) = t.pop("result")
        # The options change what the model learns, hence how many epochs early stopping
        # runs: part of a ratio can be more work, not slower work.
        epochs = float(np.mean(np.minimum(np.asarray(stats.model_epochs) + 1,
                                          configs[name].model.max_epochs)))
        row = out["variants"][name] = {
            **t, "compile_s": compile_s[name], "env_steps_per_sec": steps / t["best_s"],
            "model_epochs_run": epochs,
            "ratio_to_as_is": t["best_s"] / timings["as-is"]["best_s"],
            "median_ratio_to_as_is": t["median_s"] / timings["as-is"]["median_s"]}
        vs_plain = ""
        if "no-diagnostics" in timings:
            row["ratio_to_no_diagnostics"] = t["best_s"] / timings["no-diagnostics"]["best_s"]
            vs_plain = f", x{row['ratio_to_no_diagnostics']:.3f} of no-diagnostics"
        print(f"{env_name} B={batch_size} {name}: best {t['best_s']:.2f}s "
              f"({fmt_rate(steps / t['best_s'])} steps/s), x{row['ratio_to_as_is']:.3f} of "
              f"as-is (median x{row['median_ratio_to_as_is']:.3f}){vs_plain}, {epochs:.1f} "
              "model epochs per run", flush=True)
    return out


def main(argv=None) -> dict:
    """Time the base config against each fidelity variant and write the JSON report;
    returns the report."""
    ap = harness.parser(__doc__, "fidelity_overhead", repeats=3)
    ap.add_argument("--envs", nargs="+", default=["acrobot", "mountaincar"],
                    choices=["acrobot", "mountaincar"])
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--quick", action="store_true", help="tiny config, scratch output")
    ap.add_argument("--variants", nargs="+", default=None, metavar="NAME",
                    choices=["no-diagnostics", *MODEL_VARIANTS],
                    help="time only these (as-is is always timed): %(choices)s")
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "batch_size", "repeats")
    if args.quick and args.out == harness.RESULTS / "fidelity_overhead.json":
        args.out = harness.SCRATCH / "fidelity_overhead.json"
    print(harness.describe(), flush=True)
    results, report = [], None
    for env_name in args.envs:  # written after each env: a cut-off run keeps what it has
        results.append(measure(env_name, args.batch_size, args.repeats, args.quick,
                               args.variants))
        report = harness.write(args.out, "fidelity_overhead", args, measures=(
            "best seconds of one decision (phase + plan(K=16)) per variant, interleaved "
            "rounds; ratios are best over best; model_epochs_run: mean epochs model "
            "training computed per run in that decision"), results=results)
    return report


if __name__ == "__main__":
    main(sys.argv[1:])

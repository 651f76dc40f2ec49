"""The testbed with a known answer (issue 57): its calibration to the committed studies,
and the sweep of what the paper's meta-DQN finds in it.

    python -m experiments.testbed calibrate    # runs/testbed/calibration.json (seconds)
    python -m experiments.testbed sweep        # runs/testbed/sweep.json, the figure

**Calibration** (`calibrate`), from a study's committed runs (default the Acrobot
projecting study, ``runs/acrobot-paper-projection``), on its six schedule rows:

- the noise, by the moments of each run's J increments (``phases.csv``): a skill that
  learns as a random walk (``learning_noise``) measured with white noise
  (``j_noise``) has increments of variance ``learning^2 + 2 j^2`` and lag-1
  autocovariance ``-j^2``; the final score's spread about the last J then gives
  ``outcome_noise`` (``Var(score - J_D) = learning^2 + outcome^2 + j^2``);
- the effect sizes, by least squares of the testbed's exact schedule scores
  (`rlmeta.testbed.schedule_value`) minus K = 0's against the studies' (five
  differences; ``curvature``, ``center_start``, ``center_step``, ``center_trend`` free;
  ``quality_levels``, ``drift`` and the error feature's scale fixed), then
  ``start_return`` (the first phase's mean J) and ``base_gain`` so that K = 0's mean
  score is the study's.

How the best K differs between runs (``center_step``) is only as identified as the
schedule means let it be: the studies measure each schedule's mean, not which run
would have wanted which K. The fit says what the schedule gaps allow, not that runs
differ so.

**Sweep** (`sweep`): for each noise multiple of the calibrated noise (J, learning and
outcome noise together), ``--meta-seeds`` metareasoners of the paper's configuration
(`rlmeta.meta.MetaConfig` defaults, B = 10) trained as one population on the testbed,
each scored greedily at every budget of ``--budgets`` meta-episodes on ``--eval-runs``
runs; META's score as a share of the gap from the best schedule (the best of the paper's
six, exactly) to the optimum (exactly), with a 95% bootstrap CI over meta-seeds.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
import time

import numpy as np

from rlmeta import testbed as tb

OUT = os.path.join("runs", "testbed")
STUDY = os.path.join("runs", "acrobot-paper-projection")
SCHEDULE_ROWS = ("K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC")
NOISE_MULTIPLES = (0.0, 0.25, 0.5, 1.0, 2.0)
BUDGETS = (250, 500, 1000, 2000, 4000, 8000, 16000)
SWEEP_SEED = 6_000_011  # meta-training seeds SWEEP_SEED + s; evaluation runs apart


def study_moments(study_dir: str = STUDY) -> dict:
    """Per schedule row of a finished study: n, mean score and its SD, and the moments of
    the runs' J increments (variance and lag-1 autocovariance about each phase's mean
    increment), and the SD of the score about the last phase's J."""
    with open(os.path.join(study_dir, "results.json")) as f:
        runs = json.load(f)["runs"]
    with open(os.path.join(study_dir, "phases.csv")) as f:
        phases = list(csv.DictReader(f))
    out = {}
    for row in SCHEDULE_ROWS:
        score = np.asarray(runs[row]["score"], np.float64)
        j = np.zeros((len(score), max(int(r["phase"]) for r in phases)))
        for r in phases:
            if r["approach"] == row:
                j[int(r["run"]), int(r["phase"]) - 1] = float(r["mean_return"])
        increments = np.diff(j, axis=1)
        residual = increments - increments.mean(axis=0)
        out[row] = {"n": len(score), "mean": float(score.mean()),
                    "sd": float(score.std(ddof=1)),
                    "increment_var": float(np.mean(residual ** 2)),
                    "increment_cov1": float(np.mean(residual[:, 1:] * residual[:, :-1])),
                    "first_j": float(j[:, 0].mean()),
                    "score_minus_last_j_sd": float((score - j[:, -1]).std(ddof=1))}
    return out


def fit_noise(moments: dict) -> dict:
    """``j_noise``, ``learning_noise``, ``outcome_noise`` from `study_moments` (each
    moment averaged over the schedule rows first)."""
    mean = lambda key: float(np.mean([m[key] for m in moments.values()]))
    j2 = max(-mean("increment_cov1"), 0.0)
    learning2 = max(mean("increment_var") - 2 * j2, 0.0)
    outcome2 = max(mean("score_minus_last_j_sd") ** 2 - learning2 - j2, 0.0)
    return {"j_noise": float(np.sqrt(j2)), "learning_noise": float(np.sqrt(learning2)),
            "outcome_noise": float(np.sqrt(outcome2))}


def _schedule_gains(config, params) -> dict:
    from rlmeta import schedules

    return {row: tb.schedule_value(config, params, np.asarray(schedules.rollout_lengths(
        row, config.num_phases, config.max_rollout_length))) for row in SCHEDULE_ROWS}


def fit_effects(config: tb.TestbedConfig, moments: dict, base: tb.TestbedParams):
    """``(params, residuals)``: ``base`` with the four shape parameters fitted by least
    squares to the schedules' mean scores minus K = 0's, then ``start_return`` and
    ``base_gain`` so that the first J and K = 0's mean score are the study's."""
    from scipy.optimize import least_squares

    target = np.array([moments[r]["mean"] - moments["K=0"]["mean"] for r in SCHEDULE_ROWS[1:]])

    def shaped(x):
        return base.replace(curvature=float(np.exp(x[0])), center_start=float(x[1]),
                            center_step=float(x[2]), center_trend=float(x[3]))

    def residual(x):
        gains = _schedule_gains(config, shaped(x))
        return np.array([gains[r] - gains["K=0"] for r in SCHEDULE_ROWS[1:]]) - target

    best = None
    for start in ([0.0, 0.0, 0.5, 0.0], [1.0, 1.0, 0.5, 1.0], [-1.0, 2.0, 0.2, -1.0]):
        found = least_squares(residual, start)
        if best is None or found.cost < best.cost:
            best = found
    params = shaped(best.x)
    k0 = _schedule_gains(config, params)["K=0"]
    start_return = moments["K=0"]["first_j"]
    base_gain = (moments["K=0"]["mean"] - start_return - k0) / config.num_phases
    params = params.replace(start_return=start_return, base_gain=float(base_gain))
    return params, dict(zip(SCHEDULE_ROWS[1:], residual(best.x).tolist()))


def calibrate(study_dir: str = STUDY, config: tb.TestbedConfig | None = None) -> dict:
    """The calibrated testbed of ``study_dir``: moments, noise, fitted params, the fit's
    residuals and the known answers (JSON-ready)."""
    config = config or tb.TestbedConfig(episode_limit=200)
    moments = study_moments(study_dir)
    noise = fit_noise(moments)
    params, residuals = fit_effects(config, moments, tb.TestbedParams(
        j_noise=noise["j_noise"], learning_noise=noise["learning_noise"],
        outcome_noise=noise["outcome_noise"]))
    return {"study": study_dir, "config": dataclasses.asdict(config),
            "moments": moments, "noise": noise,
            "params": {k: float(v) for k, v in dataclasses.asdict(params).items()},
            "fit_residuals": residuals, "answers": tb.answers(config, params)}


def load_calibration(path: str) -> tuple[tb.TestbedConfig, tb.TestbedParams]:
    """The testbed of a calibration.json."""
    with open(path) as f:
        record = json.load(f)
    return tb.TestbedConfig(**record["config"]), tb.TestbedParams(**record["params"])


def scaled_noise(params: tb.TestbedParams, multiple: float) -> tb.TestbedParams:
    """``params`` with its J, learning and outcome noise times ``multiple``."""
    return params.replace(j_noise=params.j_noise * multiple,
                          learning_noise=params.learning_noise * multiple,
                          outcome_noise=params.outcome_noise * multiple)


def evaluation_keys(seed: int, runs: int):
    """The run keys every metareasoner of a sweep point is scored on."""
    import jax

    return jax.random.split(jax.random.PRNGKey(seed + 1_000_003), runs)


def train_and_score(config: tb.TestbedConfig, params: tb.TestbedParams, meta_seeds: int,
                    budgets, eval_runs: int, seed: int = SWEEP_SEED, meta_config=None):
    """``[len(budgets), meta_seeds]`` mean greedy scores: ``meta_seeds`` metareasoners
    (one population, every member vmapped) trained on the testbed, each scored at every
    budget on ``eval_runs`` runs (the same runs for every member and budget)."""
    import jax
    import jax.numpy as jnp

    from rlmeta.meta import MetaConfig, make_meta_trainer, make_population, population_keys

    meta_config = meta_config or MetaConfig()
    b = meta_config.batch_size
    testbed = tb.make_testbed(config)
    trainer = make_meta_trainer(testbed, meta_config, config.episode_limit)
    population = make_population(trainer, members_in_parallel=meta_seeds)
    roots = population_keys(seed, meta_seeds)

    def train_batches(meta, first, count):
        def body(j, meta):
            keys = jax.vmap(lambda r: jax.random.split(jax.random.fold_in(r, j), b))(roots)
            epsilon = meta_config.epsilon(meta.episodes[0])
            return population.play(meta, keys, params, epsilon, True)[0]
        return jax.lax.fori_loop(first, first + count, body, meta)

    train = jax.jit(train_batches, static_argnums=2)
    eval_keys = evaluation_keys(seed, eval_runs)
    score = jax.jit(lambda meta: jax.vmap(
        lambda m: trainer.play(m, eval_keys, params, 0.0, False)[1].score.mean())(meta))
    meta, done, scores = population.init(roots), 0, []
    for budget in budgets:
        batches = budget // b - done
        if batches:
            meta = train(meta, done, batches)
            done += batches
        scores.append(np.asarray(score(meta)))
    return np.stack(scores)


def policy_scores(config: tb.TestbedConfig, params: tb.TestbedParams, run_keys, policy):
    """``[runs]`` scores of a policy that reads the run itself, ``policy(t, K [runs],
    quality [runs]) -> K [runs]`` (numpy), on the very runs that `MetaTrainer.play` plays
    from ``run_keys``: the same split of each run key into its init and evaluation keys,
    so that every draw (quality path, noise) is shared and only the Ks differ (tested in
    tests/test_testbed.py against a metareasoner's own runs)."""
    import jax
    import jax.numpy as jnp

    testbed = tb.make_testbed(config)
    init_keys, eval_keys = jax.vmap(jax.random.split, out_axes=1)(run_keys)
    init = jax.jit(jax.vmap(testbed.init, in_axes=(0, None)))
    phase, plan = jax.jit(jax.vmap(testbed.phase)), jax.jit(jax.vmap(testbed.plan))
    state = init(init_keys, params)
    k = np.zeros(len(run_keys), np.int64)
    for t in range(config.num_phases):
        state, _ = phase(state)
        k = policy(t, k, np.asarray(state.quality))
        state, _ = plan(state, jnp.asarray(k, jnp.int32))
    return np.asarray(jax.jit(jax.vmap(lambda s, key: testbed.evaluate(s, key, 1)))(
        state, eval_keys))


def reference_scores(config, params, run_keys, known: dict) -> dict:
    """The optimum's and the best schedule's scores on the runs of ``run_keys``."""
    from rlmeta import schedules

    exact = tb.optimum(config, params)
    moves = tb.next_rollout_lengths(config)
    ks = np.asarray(schedules.rollout_lengths(known["best_schedule"], config.num_phases,
                                              config.max_rollout_length))
    return {"optimum": policy_scores(config, params, run_keys,
                                     lambda t, k, q: moves[k, exact.actions[t, k, q]]),
            "best_schedule": policy_scores(config, params, run_keys,
                                           lambda t, k, q: np.full_like(k, ks[t]))}


def share_of_gap(scores, best: float, optimum: float) -> dict:
    """META's mean score as a share of the gap from the best schedule's to the optimum's
    (on the same runs), per meta-seed, with its mean and a 95% bootstrap CI over
    meta-seeds."""
    from experiments.report import bootstrap_ci

    shares = (np.asarray(scores, np.float64) - best) / (optimum - best)
    low, high = bootstrap_ci(shares, lambda v, axis=-1: np.mean(v, axis=axis))
    return {"mean": float(shares.mean()), "ci95": [low, high], "per_seed": shares.tolist()}


def sweep(calibration: str, out: str, meta_seeds: int, budgets, multiples,
          eval_runs: int) -> dict:
    """The sweep over noise multiples (resumable: one entry per multiple in ``out``)."""
    from experiments import checkpoint

    config, params = load_calibration(calibration)
    path = os.path.join(out, "sweep.json")
    record = {"calibration": calibration, "meta_seeds": meta_seeds, "budgets": list(budgets),
              "eval_runs": eval_runs, "points": {}}
    if os.path.exists(path):
        with open(path) as f:
            saved = json.load(f)
        if {k: saved[k] for k in ("calibration", "meta_seeds", "budgets", "eval_runs")} != \
                {k: record[k] for k in ("calibration", "meta_seeds", "budgets", "eval_runs")}:
            raise ValueError(f"{path} holds another sweep; use another --out")
        record = saved
    for multiple in multiples:
        name = f"{multiple:g}"
        if name in record["points"]:
            continue
        noisy = scaled_noise(params, multiple)
        known = tb.answers(config, noisy)
        t0 = time.time()
        scores = train_and_score(config, noisy, meta_seeds, budgets, eval_runs)
        # The references on the very runs META is scored on (common random numbers).
        reference = {k: float(v.mean()) for k, v in reference_scores(
            config, noisy, evaluation_keys(SWEEP_SEED, eval_runs), known).items()}
        record["points"][name] = {
            "noise_multiple": multiple, "answers": known, "on_these_runs": reference,
            "scores": scores.tolist(), "seconds": time.time() - t0,
            "share_of_gap": [share_of_gap(s, reference["best_schedule"],
                                          reference["optimum"]) for s in scores]}
        checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
        print(f"noise x{name}: share of the gap per budget "
              + ", ".join(f"{b}: {p['mean']:+.2f}" for b, p in
                          zip(budgets, record["points"][name]["share_of_gap"]))
              + f" ({time.time() - t0:.0f} s)", flush=True)
    return record


FIGURE = os.path.join("docs", "figures", "testbed_sweep.png")


def figure(record: dict, path: str = FIGURE) -> str:
    """The sweep's figure: META's share of the gap from the best schedule to the optimum
    against meta-episodes (log scale), one line per noise multiple, 95% CIs over
    meta-seeds as bands; 0 is the best schedule, 1 the optimum."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    budgets = record["budgets"]
    for name, point in sorted(record["points"].items(), key=lambda p: float(p[0])):
        means = [s["mean"] for s in point["share_of_gap"]]
        low = [s["ci95"][0] for s in point["share_of_gap"]]
        high = [s["ci95"][1] for s in point["share_of_gap"]]
        line, = ax.plot(budgets, means, marker="o", label=f"noise x{name}")
        ax.fill_between(budgets, low, high, color=line.get_color(), alpha=0.2)
    ax.axhline(0.0, color="grey", lw=0.8, ls="--")
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xticks(budgets, [str(b) for b in budgets])
    ax.minorticks_off()
    ax.set_xlabel("meta-episodes")
    ax.set_ylabel("share of the gap: best schedule (0) to optimum (1)", fontsize=9)
    ax.set_title(f"The paper's meta-DQN on the calibrated testbed, "
                 f"{record['meta_seeds']} meta-seeds a point", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    """The CLI: ``calibrate`` or ``sweep``."""
    from experiments import checkpoint
    from experiments.cli_parsing import run_stages

    parser = argparse.ArgumentParser(prog="python -m experiments.testbed",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("stage", choices=("calibrate", "sweep"))
    parser.add_argument("--study", default=STUDY, help="the study to calibrate to")
    parser.add_argument("--out", default=OUT, help="directory of calibration.json / sweep.json")
    parser.add_argument("--calibration", default=os.path.join(OUT, "calibration.json"),
                        help="the calibrated testbed a sweep runs on")
    parser.add_argument("--meta-seeds", type=int, default=8)
    parser.add_argument("--budgets", type=int, nargs="+", default=list(BUDGETS))
    parser.add_argument("--noise", type=float, nargs="+", default=list(NOISE_MULTIPLES),
                        help="multiples of the calibrated noise")
    parser.add_argument("--eval-runs", type=int, default=1000)
    parser.add_argument("--figure", default=FIGURE, help="where the sweep's figure goes")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.meta_seeds < 1 or args.eval_runs < 1:
        parser.error("--meta-seeds and --eval-runs must be >= 1")
    batch = 10  # the paper's B, the sweep's meta-batch
    if any(b < batch or b % batch for b in args.budgets) or args.budgets != sorted(
            set(args.budgets)):
        parser.error(f"--budgets must increase, each a positive multiple of {batch}")
    if any(m < 0 for m in args.noise):
        parser.error("--noise multiples must be >= 0")

    def stages():
        if args.stage == "calibrate":
            record = calibrate(args.study)
            checkpoint.atomic_write_text(os.path.join(args.out, "calibration.json"),
                                         json.dumps(record, indent=2))
            print(json.dumps({k: record[k] for k in ("noise", "params", "fit_residuals",
                                                      "answers")}, indent=2))
        else:
            record = sweep(args.calibration, args.out, args.meta_seeds, args.budgets,
                           args.noise, args.eval_runs)
            print(f"wrote {figure(record, args.figure)}")

    return run_stages(stages)


if __name__ == "__main__":
    sys.exit(main())

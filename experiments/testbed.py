"""The testbed with a known answer: its calibration to the committed studies,
and the sweep of what the paper's meta-DQN finds in it.

    python -m experiments.testbed calibrate    # runs/testbed/calibration.json (seconds)
    python -m experiments.testbed sweep        # runs/testbed/sweep.json, the figure
    python -m experiments.testbed figure --sweeps DIR...             # the sweeps' figure
    python -m experiments.testbed knobs --out runs/testbed/knobs     # unidentified knobs
    python -m experiments.testbed screen --out runs/testbed/screen   # design choices
    python -m experiments.testbed confirm --out runs/testbed/screen  # the chosen one
    python -m experiments.testbed points --out runs/testbed/screen   # its cells in points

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

**Screen** (`screen`, `confirm`): the paper's configuration and one design change each
(`SCREEN_CELLS`: exploring starts, a direct choice of K, B, updates per transition, the
target copy period, ensembles) at the calibrated noise, under `SCREEN_RULE`, which the
record carries from before its first cell; `verdict` applies it, `confirm` reruns the
chosen cell on fresh meta-seeds and runs.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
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


@functools.lru_cache(maxsize=None)
def _schedule_rollout_lengths(num_phases: int, cap: int) -> tuple:
    from rlmeta import schedules

    return tuple(np.clip(np.asarray(schedules.rollout_lengths(row, num_phases, cap)), 0, cap)
                 for row in SCHEDULE_ROWS)


def _schedule_gains(config, params) -> dict:
    """Each schedule row's `rlmeta.testbed.schedule_value` (one gain table for all)."""
    tables = (tb.gain_table(config, params), tb.quality_distribution(config, params))
    return {row: tb.schedule_value(config, params, ks, tables) for row, ks in zip(
        SCHEDULE_ROWS, _schedule_rollout_lengths(config.num_phases,
                                                 config.max_rollout_length))}


# The effect fit's box: log curvature, center_start, center_step, center_trend (the
# centers in log2(1 + K): 15 is K ~ 33000). The fit is refitted within it only when its
# free solution leaves it: MountainCar's schedule means (the gain still rising at K = 32)
# send the free fit to a degenerate line, curvature -> 0 with centers in the thousands
# and base_gain absorbing the rest.
FIT_BOUNDS = ([np.log(1e-3), -15.0, 0.0, -15.0], [np.log(10.0), 15.0, 5.0, 15.0])
FREE_FIT_EVALUATIONS = 100


def fit_effects(config: tb.TestbedConfig, moments: dict, base: tb.TestbedParams,
                center_step: float | None = None):
    """``(params, residuals)``: ``base`` with the four shape parameters fitted by least
    squares to the schedules' mean scores minus K = 0's, then ``start_return`` and
    ``base_gain`` so that the first J and K = 0's mean score are the study's. With
    ``center_step`` given, that one is held there and the other three fitted (how much
    runs differ is not identified: `knob_sweep` moves it so). Refitted within
    `FIT_BOUNDS` when the free fit leaves them."""
    from scipy.optimize import least_squares

    target = np.array([moments[r]["mean"] - moments["K=0"]["mean"] for r in SCHEDULE_ROWS[1:]])

    def shaped(x):
        step = float(x[2]) if center_step is None else float(center_step)
        return base.replace(curvature=float(np.exp(x[0])), center_start=float(x[1]),
                            center_step=step, center_trend=float(x[3]))

    def residual(x):
        gains = _schedule_gains(config, shaped(x))
        return np.array([gains[r] - gains["K=0"] for r in SCHEDULE_ROWS[1:]]) - target

    def fitted(**options):
        best = None
        for start in ([0.0, 0.0, 0.5, 0.0], [1.0, 1.0, 0.5, 1.0], [-1.0, 2.0, 0.2, -1.0]):
            found = least_squares(residual, start, **options)
            if best is None or found.cost < best.cost:
                best = found
        return best

    # The free fit converges in ~20 evaluations where the shape is identified (Acrobot);
    # one still going after FREE_FIT_EVALUATIONS is sliding down the degenerate line.
    best = fitted(max_nfev=FREE_FIT_EVALUATIONS)
    low, high = FIT_BOUNDS
    if best.status == 0 or np.any(best.x < low) or np.any(best.x > high):
        best = fitted(bounds=FIT_BOUNDS)
    params = shaped(best.x)
    k0 = _schedule_gains(config, params)["K=0"]
    start_return = moments["K=0"]["first_j"]
    base_gain = (moments["K=0"]["mean"] - start_return - k0) / config.num_phases
    params = params.replace(start_return=start_return, base_gain=float(base_gain))
    return params, dict(zip(SCHEDULE_ROWS[1:], residual(best.x).tolist()))


def study_shape(study_dir: str) -> tb.TestbedConfig:
    """The testbed of a study's shape: its number of decisions, phase length and K cap
    (its config.json), J's scale the 200-step episode both envs have (SPEC)."""
    with open(os.path.join(study_dir, "config.json")) as f:
        dyna = json.load(f)["study"]["dyna"]
    return tb.TestbedConfig(num_phases=dyna["total_steps"] // dyna["phase_steps"],
                            phase_steps=dyna["phase_steps"],
                            max_rollout_length=dyna["max_rollout_length"], episode_limit=200)


def calibrate(study_dir: str = STUDY, config: tb.TestbedConfig | None = None) -> dict:
    """The calibrated testbed of ``study_dir``: moments, noise, fitted params, the fit's
    residuals and the known answers (JSON-ready). The testbed's shape is the study's
    (`study_shape`) unless ``config`` is given."""
    config = config or study_shape(study_dir)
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
                    budgets, eval_runs: int, seed: int = SWEEP_SEED, meta_config=None,
                    ensemble_size: int = 0):
    """``[len(budgets), meta_seeds]`` mean greedy scores: ``meta_seeds`` metareasoners
    (one population, every member vmapped) trained on the testbed, each scored at every
    budget on ``eval_runs`` runs (the same runs for every member and budget).

    With ``ensemble_size`` n > 0 also ``[len(budgets), meta_seeds // n]``: members
    ``g n .. g n + n - 1`` acting as one (greedy on their mean Q-values,
    `rlmeta.meta.ensemble_state`), on the same runs; returned as a pair."""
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
    if ensemble_size:
        if meta_seeds % ensemble_size:
            raise ValueError(f"{meta_seeds} meta-seeds do not split into ensembles of "
                             f"{ensemble_size}")
        ensemble = make_meta_trainer(testbed, meta_config, config.episode_limit,
                                     ensemble=True)

        def ensembles(meta):
            def one(group):
                members = jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(
                    x, group * ensemble_size, ensemble_size), meta)
                first = jax.tree.map(lambda x: x[0], members)
                state = first.replace(agent=members.agent)  # as ensemble_state stacks
                return ensemble.play(state, eval_keys, params, 0.0, False)[1].score.mean()
            return jax.vmap(one)(jnp.arange(meta_seeds // ensemble_size))
        score_ensembles = jax.jit(ensembles)
    meta, done, scores, ensemble_scores = population.init(roots), 0, [], []
    for budget in budgets:
        batches = budget // b - done
        if batches:
            meta = train(meta, done, batches)
            done += batches
        scores.append(np.asarray(score(meta)))
        if ensemble_size:
            ensemble_scores.append(np.asarray(score_ensembles(meta)))
    if ensemble_size:
        return np.stack(scores), np.stack(ensemble_scores)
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


def reference_scores(config, params, run_keys, known: dict,
                     direct_optimum: bool = False) -> dict:
    """The optimum's and the best schedule's scores on the runs of ``run_keys``; with
    ``direct_optimum`` also ``optimum_direct``, the optimum when each meta-action picks K
    outright (``rollout_length_actions="direct"``)."""
    from rlmeta import schedules

    def optimal(actions):
        exact = tb.optimum(config, params, actions)
        moves = tb.next_rollout_lengths(config, actions)
        return policy_scores(config, params, run_keys,
                             lambda t, k, q: moves[k, exact.actions[t, k, q]])

    ks = np.asarray(schedules.rollout_lengths(known["best_schedule"], config.num_phases,
                                              config.max_rollout_length))
    out = {"optimum": optimal("steps"),
           "best_schedule": policy_scores(config, params, run_keys,
                                          lambda t, k, q: np.full_like(k, ks[t]))}
    if direct_optimum:
        out["optimum_direct"] = optimal("direct")
    return out


def share_of_gap(scores, best: float, optimum: float) -> dict:
    """META's mean score as a share of the gap from the best schedule's to the optimum's
    (on the same runs), per meta-seed, with its mean and a 95% bootstrap CI over
    meta-seeds."""
    from experiments.study.report import bootstrap_ci

    shares = (np.asarray(scores, np.float64) - best) / (optimum - best)
    low, high = bootstrap_ci(shares, lambda v, axis=-1: np.mean(v, axis=axis))
    return {"mean": float(shares.mean()), "ci95": [low, high], "per_seed": shares.tolist()}


def _resumed(path: str, header: dict, fresh: dict, what: str) -> dict:
    """The record at ``path`` if it is the same ``header``'s (resume), ``{**header,
    **fresh}`` if there is none; ValueError if it holds another ``what``."""
    if not os.path.exists(path):
        return {**header, **fresh}
    with open(path) as f:
        saved = json.load(f)
    if {k: saved.get(k) for k in header} != header:
        raise ValueError(f"{path} holds another {what}; use another --out")
    return saved


def sweep(calibration: str, out: str, meta_seeds: int, budgets, multiples,
          eval_runs: int) -> dict:
    """The sweep over noise multiples (resumable: one entry per multiple in ``out``)."""
    from experiments.study import checkpoint

    config, params = load_calibration(calibration)
    path = os.path.join(out, "sweep.json")
    record = _resumed(path, {"calibration": calibration, "meta_seeds": meta_seeds,
                             "budgets": list(budgets), "eval_runs": eval_runs},
                      {"points": {}}, "sweep")
    for multiple in multiples:
        name = f"{multiple:g}"
        if name in record["points"]:
            continue
        point = _scored_point(config, scaled_noise(params, multiple), meta_seeds, budgets,
                              eval_runs)
        record["points"][name] = {"noise_multiple": multiple, **point}
        checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
        print(f"noise x{name}: " + _shares_line(point, budgets), flush=True)
    return record


def _scored_point(config, params, meta_seeds: int, budgets, eval_runs: int) -> dict:
    """One point of a sweep: the exact answers, META's scores per budget (train_and_score
    at SWEEP_SEED), the optimum's and the best schedule's on the same runs (common random
    numbers), META's share of the gap and its score minus the best schedule's."""
    t0 = time.time()
    known = tb.answers(config, params)
    scores = train_and_score(config, params, meta_seeds, budgets, eval_runs)
    reference = {k: float(v.mean()) for k, v in reference_scores(
        config, params, evaluation_keys(SWEEP_SEED, eval_runs), known).items()}
    return {"answers": known, "on_these_runs": reference, "scores": scores.tolist(),
            "seconds": time.time() - t0,
            "share_of_gap": [share_of_gap(s, reference["best_schedule"],
                                          reference["optimum"]) for s in scores],
            "minus_best_schedule": [_mean_ci(s - reference["best_schedule"])
                                    for s in scores]}


def _shares_line(point: dict, budgets) -> str:
    return ("share of the gap per budget " + ", ".join(
        f"{b}: {p['mean']:+.2f}" for b, p in zip(budgets, point["share_of_gap"]))
        + f" ({point['seconds']:.0f} s)")


# The knobs the studies do not identify (calibration's note): how visible the model's
# quality is in the error feature (reveal_noise, in units of return error: one quality
# level is error_level_step = 40 apart) and how much runs differ in their best K
# (center_step, log2(1 + K) per level; calibrated 3.9).
KNOBS = {"reveal_noise": (20.0, 40.0, 80.0), "center_step": (1.0, 2.0, 3.0)}
KNOB_BUDGETS = (500, 1000, 2000)


def _mean_ci(values) -> dict:
    """Mean and 95% bootstrap CI over meta-seeds."""
    from experiments.study.report import bootstrap_ci

    values = np.asarray(values, np.float64)
    return {"mean": float(values.mean()), "ci95": list(bootstrap_ci(
        values, lambda v, axis=-1: np.mean(v, axis=axis)))}


def knob_sweep(calibration: str, out: str, meta_seeds: int, knobs: dict, eval_runs: int,
               budgets=KNOB_BUDGETS) -> dict:
    """At the calibrated noise, one knob at a time set to each of its values (the rest
    as calibrated; for ``center_step`` the other shape parameters refitted to the
    schedules' means, `fit_effects`): the exact answers (the gap moves with it; with
    ``reveal_noise`` the optimum, which reads the quality itself, is an upper bound) and
    META's share of the gap per budget (resumable: one entry per knob value in
    ``out``/knobs.json)."""
    from experiments.study import checkpoint

    config, params = load_calibration(calibration)
    with open(calibration) as f:
        moments = json.load(f)["moments"]
    path = os.path.join(out, "knobs.json")
    record = _resumed(path, {"calibration": calibration, "meta_seeds": meta_seeds,
                             "budgets": list(budgets), "eval_runs": eval_runs},
                      {"points": {}}, "knob sweep")
    for knob, values in knobs.items():
        for value in values:
            name = f"{knob}={value:g}"
            if name in record["points"]:
                continue
            if knob == "center_step":  # refit the rest: the schedules' means stay
                changed, residuals = fit_effects(config, moments, params, center_step=value)
            else:
                changed, residuals = params.replace(**{knob: value}), None
            point = _scored_point(config, changed, meta_seeds, budgets, eval_runs)
            record["points"][name] = {
                "knob": knob, "value": value, **point, "fit_residuals": residuals,
                "params": {k: float(v) for k, v in dataclasses.asdict(changed).items()}}
            checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
            print(f"{name}: gap {point['answers']['gap']:.1f}, "
                  + _shares_line(point, budgets), flush=True)
    return record


# The design screen: which choice, if any, closes the gap at the
# calibrated noise. Cells: the paper's configuration and one change each.
SCREEN_SEED = 6_200_017  # screening meta-seeds SCREEN_SEED + s (the same in every cell)
CONFIRM_SEED = 6_300_019  # the confirmation's fresh meta-seeds and evaluation runs
SCREEN_BUDGETS = (500, 1000, 2000)
CHOSEN_BUDGET = 2000  # the paper's meta-training budget: the one the rule reads
ENSEMBLE_CELL, ENSEMBLE_SIZE = "ensemble", 4
SCREEN_CELLS = {
    "paper": {},
    "exploring-starts": {"exploring_starts": True},
    "direct-K": {"rollout_length_actions": "direct"},
    "B=2": {"batch_size": 2},
    "B=50": {"batch_size": 50},
    "updates=1": {"updates_per_transition": 1},
    "updates=30": {"updates_per_transition": 30},
    "target-copy=1": {"target_copy_episodes": 1},
    "target-copy=100": {"target_copy_episodes": 100},
    ENSEMBLE_CELL: {},  # the paper's config; scored as ensembles of ENSEMBLE_SIZE members
}
SCREEN_RULE = (
    "Written before the screen ran. At the calibrated noise (x1), every cell trains "
    "--meta-seeds metareasoners (meta-seeds SCREEN_SEED + s, the same in every cell) and "
    "is scored on the same 1000 evaluation runs; a cell's result is its share of the gap "
    "from the best schedule to the optimum of the paper's UP/DOWN/NOOP (both on those "
    "runs) at 2000 meta-episodes (the paper's budget), paired by meta-seed with the "
    "paper cell. The ensemble cell trains ENSEMBLE_SIZE x as many paper metareasoners "
    "and scores each ensemble of ENSEMBLE_SIZE against the mean of its own members. A "
    "choice helps if the 95% CI of its paired difference lies above 0; it closes the "
    "gap if it helps and the CI of its share reaches 1. The helping choice with the "
    "highest mean share is confirmed on 2 x --meta-seeds fresh meta-seeds and fresh "
    "evaluation runs (CONFIRM_SEED), paired with the paper's configuration on the same "
    "seeds and runs; the confirmation is the number reported. The other budgets are "
    "shown, not chosen on; direct-K's share above 1 is reported against its own, higher "
    "optimum too.")


def _meta_config(overrides: dict):
    from rlmeta.meta import MetaConfig

    return dataclasses.replace(MetaConfig(), **overrides)


def _cell_result(scores, reference: dict, budgets, paired_with=None) -> dict:
    """A cell's shares of the gap per budget, and, paired with ``paired_with`` (the
    paper cell's scores on the same seeds and runs), the differences of share."""
    from experiments.study.report import bootstrap_ci

    best, optimum = reference["best_schedule"], reference["optimum"]
    shares = [share_of_gap(s, best, optimum) for s in scores]
    out = {"scores": np.asarray(scores).tolist(), "share_of_gap": shares}
    if "optimum_direct" in reference:
        out["share_of_direct_gap"] = [share_of_gap(s, best, reference["optimum_direct"])
                                      for s in scores]
    if paired_with is not None:
        diffs = (np.asarray(scores, np.float64) - np.asarray(paired_with, np.float64)) / (
            optimum - best)
        out["paired_difference"] = [
            {"mean": float(d.mean()), "ci95": list(bootstrap_ci(
                d, lambda v, axis=-1: np.mean(v, axis=axis)))} for d in diffs]
    return {**out, "budgets": list(budgets)}


def screen(calibration: str, out: str, meta_seeds: int, cells, eval_runs: int,
           seed: int = SCREEN_SEED, budgets=SCREEN_BUDGETS) -> dict:
    """The design screen (resumable: one entry per cell in ``out``/screen.json); the
    rule (`SCREEN_RULE`) is written into the record before any cell runs."""
    from experiments.study import checkpoint

    config, params = load_calibration(calibration)
    path = os.path.join(out, "screen.json")
    record = _resumed(path, {"calibration": calibration, "meta_seeds": meta_seeds,
                             "seed": seed, "budgets": list(budgets), "eval_runs": eval_runs},
                      {"rule": SCREEN_RULE, "cells": {}}, "screen")
    known = tb.answers(config, params)
    if "on_these_runs" not in record:
        record["answers"] = known
        record["on_these_runs"] = {k: float(v.mean()) for k, v in reference_scores(
            config, params, evaluation_keys(seed, eval_runs), known, True).items()}
        checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    reference = record["on_these_runs"]
    order = ["paper"] + [c for c in cells if c != "paper"]
    for cell in order:
        if cell in record["cells"]:
            continue
        t0 = time.time()
        overrides = SCREEN_CELLS[cell]
        if cell == ENSEMBLE_CELL:
            members, groups = train_and_score(
                config, params, meta_seeds * ENSEMBLE_SIZE, budgets, eval_runs, seed,
                _meta_config(overrides), ENSEMBLE_SIZE)
            own = members.reshape(len(budgets), -1, ENSEMBLE_SIZE).mean(axis=-1)
            result = _cell_result(groups, reference, budgets, paired_with=own)
            result["members"] = _cell_result(members, reference, budgets)
        else:
            scores = train_and_score(config, params, meta_seeds, budgets, eval_runs, seed,
                                     _meta_config(overrides))
            paper = None if cell == "paper" else record["cells"]["paper"]["scores"]
            result = _cell_result(scores, reference, budgets, paired_with=paper)
        result.update(overrides=overrides, seconds=time.time() - t0)
        record["cells"][cell] = result
        checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
        at = list(budgets).index(CHOSEN_BUDGET) if CHOSEN_BUDGET in budgets else -1
        share = result["share_of_gap"][at]
        paired = result.get("paired_difference", [None] * len(budgets))[at]
        print(f"{cell}: share of the gap at {budgets[at]} {share['mean']:+.2f} "
              f"[{share['ci95'][0]:+.2f}, {share['ci95'][1]:+.2f}]"
              + (f", paired {paired['mean']:+.2f} [{paired['ci95'][0]:+.2f}, "
                 f"{paired['ci95'][1]:+.2f}]" if paired else "")
              + f" ({result['seconds']:.0f} s)", flush=True)
    return record


def verdict(record: dict) -> dict:
    """`SCREEN_RULE` applied to a screen's record: the cells that help, those that close
    the gap, and the one to confirm (None if none helps)."""
    at = record["budgets"].index(CHOSEN_BUDGET)
    helps, closes = [], []
    for cell, result in record["cells"].items():
        paired = result.get("paired_difference")
        if paired is None or paired[at]["ci95"][0] <= 0:
            continue
        helps.append(cell)
        if result["share_of_gap"][at]["ci95"][1] >= 1:
            closes.append(cell)
    best = max(helps, key=lambda c: record["cells"][c]["share_of_gap"][at]["mean"],
               default=None)
    return {"budget": CHOSEN_BUDGET, "helps": helps, "closes": closes, "confirm": best}


def screen_points(record: dict) -> str:
    """A screen's cells in points of final score (markdown): per budget each cell's mean
    minus the best schedule's on the same runs, and its paired difference to the paper
    cell, with 95% CIs over meta-seeds; beside them the optima. Shares of the gap say
    nothing where the gap is <= 0 (the paper's ladder cannot beat the best schedule,
    MountainCar's calibration): points always do."""
    ref = record["on_these_runs"]
    best = ref["best_schedule"]
    fmt = lambda m: f"{m['mean']:+.1f} [{m['ci95'][0]:+.1f}, {m['ci95'][1]:+.1f}]"
    lines = [f"# The screen of `{record['calibration']}` in points", "",
             f"{record['meta_seeds']} meta-seeds a cell (seeds {record['seed']} + s), "
             f"{record['eval_runs']} evaluation runs; best schedule "
             f"{record['answers']['best_schedule']} {best:.1f} on them; the paper "
             f"actions' optimum {ref['optimum'] - best:+.1f} against it"
             + (f", the direct choice's {ref['optimum_direct'] - best:+.1f}"
                if "optimum_direct" in ref else "") + ". Written by `python -m "
             "experiments.testbed points`.", "",
             "| cell | budget | minus the best schedule | minus the paper cell (paired) |",
             "|---|---|---|---|"]
    paper = np.asarray(record["cells"]["paper"]["scores"], np.float64)
    for cell, result in record["cells"].items():
        scores = np.asarray(result["scores"], np.float64)
        for i, budget in enumerate(record["budgets"]):
            paired = ("" if cell == "paper" or scores.shape != paper.shape
                      else fmt(_mean_ci(scores[i] - paper[i])))
            lines.append(f"| {cell} | {budget} | {fmt(_mean_ci(scores[i] - best))} | "
                         f"{paired} |")
    return "\n".join(lines) + "\n"


FIGURE = os.path.join("docs", "figures", "testbed_sweep.png")


def figure(records, path: str = FIGURE) -> str:
    """The sweep's figure: META's share of the gap from the best schedule to the optimum
    against meta-episodes (log scale), one line per noise multiple, 95% CIs over
    meta-seeds as bands; 0 is the best schedule, 1 the optimum. ``records``: one sweep's
    record or several (a noise multiple in a later one replaces an earlier one's: a
    longer sweep of the same seeds)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [records] if isinstance(records, dict) else list(records)
    points = {}
    for record in records:
        points.update({name: (record["budgets"], point)
                       for name, point in record["points"].items()})
    budgets = sorted({b for record in records for b in record["budgets"]})
    seeds = sorted({record["meta_seeds"] for record in records})
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for name, (point_budgets, point) in sorted(points.items(), key=lambda p: float(p[0])):
        means = [s["mean"] for s in point["share_of_gap"]]
        low = [s["ci95"][0] for s in point["share_of_gap"]]
        high = [s["ci95"][1] for s in point["share_of_gap"]]
        line, = ax.plot(point_budgets, means, marker="o", label=f"noise x{name}")
        ax.fill_between(point_budgets, low, high, color=line.get_color(), alpha=0.2)
    ax.axhline(0.0, color="grey", lw=0.8, ls="--")
    ax.axhline(1.0, color="grey", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xticks(budgets, [str(b) for b in budgets])
    ax.minorticks_off()
    ax.set_xlabel("meta-episodes")
    ax.set_ylabel("share of the gap: best schedule (0) to optimum (1)", fontsize=9)
    ax.set_title(f"The paper's meta-DQN on the calibrated testbed, "
                 f"{'/'.join(map(str, seeds))} meta-seeds a point", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    """The CLI: ``calibrate``, ``sweep``, ``figure``, ``knobs``, ``screen``, ``confirm``
    or ``points``."""
    from experiments.study import checkpoint
    from experiments.study.cli import run_stages

    parser = argparse.ArgumentParser(prog="python -m experiments.testbed",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("stage", choices=("calibrate", "sweep", "figure", "knobs", "screen",
                                          "confirm", "points"),
                        help="confirm: the screen's chosen cell on fresh seeds (its rule)")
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
    parser.add_argument("--sweeps", nargs="+", default=None, metavar="DIR",
                        help="figure: the sweeps' directories to draw (later ones replace "
                        "an earlier one's noise multiples)")
    parser.add_argument("--cells", nargs="+", choices=list(SCREEN_CELLS),
                        default=list(SCREEN_CELLS), help="the screen's cells (paper first)")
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
        elif args.stage == "sweep":
            record = sweep(args.calibration, args.out, args.meta_seeds, args.budgets,
                           args.noise, args.eval_runs)
            print(f"wrote {figure(record, args.figure)}")
        elif args.stage == "figure":
            records = []
            for directory in args.sweeps or [args.out]:
                with open(os.path.join(directory, "sweep.json")) as f:
                    records.append(json.load(f))
            print(f"wrote {figure(records, args.figure)}")
        elif args.stage == "knobs":
            knob_sweep(args.calibration, args.out, args.meta_seeds, KNOBS, args.eval_runs)
        elif args.stage == "points":  # a screen's cells in points: out/screen/points.md
            with open(os.path.join(args.out, "screen.json")) as f:
                text = screen_points(json.load(f))
            checkpoint.atomic_write_text(os.path.join(args.out, "points.md"), text)
            print(text, end="")
        elif args.stage == "screen":
            record = screen(args.calibration, args.out, args.meta_seeds, args.cells,
                            args.eval_runs)
            print(json.dumps(verdict(record)))
        else:
            with open(os.path.join(args.out, "screen.json")) as f:
                screened = json.load(f)
            chosen = verdict(screened)["confirm"]
            if chosen is None:
                print("no cell helps: nothing to confirm")
                return
            record = screen(args.calibration, os.path.join(args.out, "confirm"),
                            2 * screened["meta_seeds"], [chosen], screened["eval_runs"],
                            seed=CONFIRM_SEED, budgets=screened["budgets"])
            cell = record["cells"][chosen]
            at = record["budgets"].index(CHOSEN_BUDGET)
            print(json.dumps({"confirmed": chosen,
                              "share_of_gap": cell["share_of_gap"][at],
                              "paired_difference": cell["paired_difference"][at]}))

    return run_stages(stages)


if __name__ == "__main__":
    sys.exit(main())

"""The testbed calibrated to a headroom study, on the knobs the schedules' means leave
open, and what it then predicts for the paper's metareasoner.

    python -m experiments.headroom.calibrate --headroom runs/headroom-mountaincar \\
        --study runs/mountaincar-paper-projection --population runs/population-mountaincar \\
        --out runs/testbed/headroom-mountaincar

The testbed's calibration to a Table 1 study (`experiments.testbed.calibrate`) fits its
noise and the schedules' means, which fix the curvature and the mean best K but not how
much the best K differs between runs (``center_step``: every schedule's mean is the same
whatever it is) nor how well the meta-state shows which run is which (``reveal_noise``).
A headroom study measures both (`experiments.headroom.analysis`), so `CALIBRATION_RULE`
reads them off it: exact one-step answers (`rlmeta.testbed.one_step_answers`,
`rlmeta.testbed.error_feature_gain`) at the study's decisions and K sets, over a grid of
the two knobs, matched to the measured rows. The testbed so calibrated then trains the
paper's metareasoner (`experiments.testbed.train_and_score`: `META_SEEDS` meta-seeds,
scored greedily on `EVAL_RUNS` runs) and its score minus the best schedule's, at the
populations' 500 meta-episodes and the paper's 2000, stands beside the real
population's and the paper study's single META on paper-test. Writes
``calibration.json`` and ``prediction.md`` in ``--out`` (resumable: the prediction's
trainings are kept as they finish).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

CENTER_STEPS = tuple(float(c) for c in np.round(np.arange(0.0, 5.0001, 0.1), 1))
REVEAL_NOISES = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, 160.0, 320.0)
BUDGETS = (500, 2000)  # the populations' meta-training budget and the paper's
META_SEEDS, EVAL_RUNS = 8, 1000
PREDICTION_SEED = 6_400_013  # the prediction's meta-seeds PREDICTION_SEED + s
CALIBRATION_RULE = (
    "Written before the main headroom studies' results were read. From the Table 1 "
    "study's calibration (noise and schedule means; experiments.testbed.calibrate, its "
    "effect fit bounded by FIT_BOUNDS), for each center_step on the grid CENTER_STEPS the "
    "other shape parameters are refitted to the schedules' means (fit_effects) and the "
    "exact one-step answers computed at each finished decision of the headroom study "
    "with its K set. center_step: the point estimate minimises the sum over decisions of "
    "((exact pooled heterogeneity variance - measured) / SE)^2, the measured variance's "
    "SE from its bootstrap CI (half its width over 1.96 on the side the exact value lies, "
    "the CI's ends squared); its confidence set is every grid value whose exact "
    "heterogeneity SD lies inside the measured 95% CI at every decision (empty: the "
    "testbed's shape cannot match, and the point estimate is used and flagged). "
    "reveal_noise, at that center_step: the grid value REVEAL_NOISES minimising the sum "
    "over decisions of ((exact error-feature gain - measured paper-feature gain) / SE)^2 "
    "(ties: the smallest, the most visible); the exact gain is that of the best controller "
    "of the phase's error feature, an upper bound on a regression's, so the fit errs "
    "towards a testbed that shows more than the real meta-state does. Not fitted, shown "
    "as checks: each K's mean effect, the state's share and the oracle gain (the "
    "cross-fitted and in-sample estimates bracket it). The prediction: META_SEEDS "
    "metareasoners of the paper's configuration trained on the calibrated testbed "
    "(meta-seeds PREDICTION_SEED + s) at the point estimate and at both ends of the "
    "confidence set, scored greedily at BUDGETS meta-episodes on EVAL_RUNS runs, their "
    "mean minus the best schedule's on the same runs with a 95% CI over meta-seeds. It "
    "predicts the real result if its interval at the point estimate overlaps the real "
    "population's (500) and the paper study's META's (2000) CIs on paper-test.")


def _variance_se(row: dict, exact_variance: float) -> float:
    """The SE of a measured heterogeneity variance from its bootstrap CI (on the SD
    scale, ends clipped at 0): half width over 1.96 on the side ``exact_variance`` lies."""
    low, high = (float(x) ** 2 for x in row["ci95"])
    v = float(row["variance"])
    half = (high - v) if exact_variance >= v else (v - low)
    return max(half / 1.96, 1e-6)


def exact_rows(config, params, reported: dict) -> dict:
    """Per finished decision of ``reported`` (1-based, as the study counts them): the
    testbed's exact one-step answers at its K set (`rlmeta.testbed.one_step_answers`)
    and the exact error-feature gain."""
    from rlmeta import testbed as tb

    ks = reported["design"]["schedule_rollout_lengths"]
    out = {}
    for decision, rows in reported["decisions"].items():
        choices, at = rows["rollout_lengths"], int(decision) - 1  # the study's are 1-based
        answers = tb.one_step_answers(config, params, ks, at, choices)
        answers["error_feature_gain"] = tb.error_feature_gain(config, params, ks, at, choices)
        out[decision] = answers
    return out


def fit_center_step(config, moments: dict, base, reported: dict, grid=CENTER_STEPS) -> dict:
    """`CALIBRATION_RULE`'s center_step: per grid value the refitted params, its exact
    rows and the discrepancy; the point estimate and the confidence set."""
    from experiments.testbed import fit_effects

    profile = []
    for step in grid:
        params, _ = fit_effects(config, moments, base, center_step=step)
        exact = exact_rows(config, params, reported)
        chi2, inside = 0.0, True
        for decision, rows in reported["decisions"].items():
            het = rows["heterogeneity"]
            sd = exact[decision]["heterogeneity_sd"]
            chi2 += ((sd ** 2 - het["variance"]) / _variance_se(het, sd ** 2)) ** 2
            inside &= het["ci95"][0] <= sd <= het["ci95"][1]
        profile.append({"center_step": step, "chi2": chi2, "inside_every_ci": bool(inside),
                        "params": params, "exact": exact})
    best = min(profile, key=lambda p: p["chi2"])
    accepted = [p["center_step"] for p in profile if p["inside_every_ci"]]
    return {"point": best["center_step"], "params": best["params"],
            "confidence_set": [min(accepted), max(accepted)] if accepted else None,
            "profile": profile}


def fit_reveal_noise(config, params, reported: dict, grid=REVEAL_NOISES) -> dict:
    """`CALIBRATION_RULE`'s reveal_noise at ``params``' center_step: per grid value the
    exact error-feature gain per decision and the discrepancy; the chosen value."""
    from rlmeta import testbed as tb

    ks = reported["design"]["schedule_rollout_lengths"]
    profile = []
    for sigma in grid:
        changed = params.replace(reveal_noise=sigma)
        gains, chi2 = {}, 0.0
        for decision, rows in reported["decisions"].items():
            gains[decision] = tb.error_feature_gain(config, changed, ks, int(decision) - 1,
                                                    rows["rollout_lengths"])
            row = rows["feature_gain"]["paper"]
            chi2 += ((gains[decision] - row["mean"]) / max(row["se"], 1e-6)) ** 2
        profile.append({"reveal_noise": sigma, "chi2": chi2, "error_feature_gain": gains})
    best = min(profile, key=lambda p: (round(p["chi2"], 9), p["reveal_noise"]))
    return {"point": best["reveal_noise"], "profile": profile}


def real_results(population_dir: str | None, study_dir: str) -> dict:
    """What the real metareasoners did on paper-test, minus the best schedule: the
    population's row (500 meta-episodes, hierarchical CI) and the Table 1 study's single
    META (2000, paired over its runs)."""
    from experiments.study.report import paired_difference

    out = {}
    if population_dir is not None:
        with open(os.path.join(population_dir, "results.json")) as f:
            result = json.load(f)["result"]
        out["population_500"] = {"best_schedule": result["best_schedule"],
                                 **result["population"]["minus_best_schedule"]}
    with open(os.path.join(study_dir, "results.json")) as f:
        runs = json.load(f)["runs"]
    if "META" in runs:
        schedules = [r for r in runs if r not in ("META",) and not r.startswith("META ")]
        best = max(schedules, key=lambda r: np.mean(runs[r]["score"]))
        out["paper_meta_2000"] = {"best_schedule": best, **paired_difference(
            runs["META"]["score"], runs[best]["score"])}
    return out


def predict(config, params, seed: int = PREDICTION_SEED, meta_seeds: int = META_SEEDS,
            eval_runs: int = EVAL_RUNS, budgets=BUDGETS) -> dict:
    """META on the testbed ``params``: per budget its mean score minus the best
    schedule's on the same runs (95% CI over meta-seeds) and its share of the gap."""
    from experiments import testbed as et
    from rlmeta import testbed as tb

    t0 = time.time()
    known = tb.answers(config, params)
    scores = et.train_and_score(config, params, meta_seeds, budgets, eval_runs, seed)
    reference = {k: float(v.mean()) for k, v in et.reference_scores(
        config, params, et.evaluation_keys(seed, eval_runs), known).items()}
    return {"answers": known, "on_these_runs": reference, "budgets": list(budgets),
            "scores": scores.tolist(), "seconds": time.time() - t0,
            "minus_best_schedule": [et._mean_ci(s - reference["best_schedule"])
                                    for s in scores]}


def _jsonable_profile(profile):
    return [{k: ({f: float(v) for f, v in dataclasses.asdict(p).items()} if k == "params"
                 else p) for k, p in row.items()} for row in profile]


def calibrate(headroom_dir: str, study_dir: str, out: str, population_dir: str | None = None,
              predict_meta: bool = True, center_steps=CENTER_STEPS) -> dict:
    """The calibration of `CALIBRATION_RULE` (``center_steps``: its grid) and its
    prediction, written to ``out``/calibration.json (atomically, after each training)
    and returned."""
    from experiments import testbed as et
    from experiments.study import checkpoint

    from experiments.headroom.report import load_reported

    reported = load_reported(headroom_dir)
    config = et.study_shape(study_dir)
    base = et.calibrate(study_dir, config)
    from rlmeta import testbed as tb

    base_params = tb.TestbedParams(**base["params"])
    steps = fit_center_step(config, base["moments"], base_params, reported, center_steps)
    reveal = fit_reveal_noise(config, steps["params"], reported)
    params = steps["params"].replace(reveal_noise=reveal["point"])
    path = os.path.join(out, "calibration.json")
    header = {"headroom": headroom_dir, "study": study_dir,
              "decisions": sorted(reported["decisions"], key=int),
              "center_steps": [float(c) for c in center_steps]}
    record = {**header, "rule": CALIBRATION_RULE, "config": dataclasses.asdict(config),
              "base_calibration": {k: base[k] for k in ("noise", "params", "fit_residuals")},
              "center_step": {k: v for k, v in steps.items() if k not in ("params", "profile")},
              "center_step_profile": _jsonable_profile(steps["profile"]),
              "reveal_noise": reveal,
              "params": {k: float(v) for k, v in dataclasses.asdict(params).items()},
              "exact": exact_rows(config, params, reported),
              "real": real_results(population_dir, study_dir), "predictions": {}}
    if os.path.exists(path):  # resume: the same headroom rows keep their trainings
        with open(path) as f:
            saved = json.load(f)
        if {k: saved.get(k) for k in header} == header and saved["params"] == record["params"]:
            record["predictions"] = saved.get("predictions", {})
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    if not predict_meta:
        return record
    points = {"point": steps["point"]}
    if steps["confidence_set"] is not None:
        points.update(low=steps["confidence_set"][0], high=steps["confidence_set"][1])
    for name, step in points.items():
        key = f"center_step={step:g}"
        if key in record["predictions"]:
            continue
        moved = next(p["params"] for p in steps["profile"] if p["center_step"] == step)
        result = predict(config, moved.replace(reveal_noise=reveal["point"]))
        record["predictions"][key] = {"role": name, **result}
        checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
        print(f"{key} ({name}): META minus the best schedule " + ", ".join(
            f"{b}: {m['mean']:+.1f} [{m['ci95'][0]:+.1f}, {m['ci95'][1]:+.1f}]"
            for b, m in zip(result["budgets"], result["minus_best_schedule"]))
            + f" ({result['seconds']:.0f} s)", flush=True)
    return record


def _overlap(a: list, b: list) -> bool:
    return a[0] <= b[1] and b[0] <= a[1]


def verdict(record: dict) -> dict | None:
    """The rule's verdict: does the prediction at the point estimate overlap, at each
    budget, the real row of that budget (500: the population's, 2000: the study's META)?
    None until the point estimate's prediction exists; a budget without its real row
    is left out."""
    point = next((p for p in record["predictions"].values() if p["role"] == "point"), None)
    if point is None:
        return None
    real = {500: record["real"].get("population_500"),
            2000: record["real"].get("paper_meta_2000")}
    per_budget = {}
    for budget, predicted in zip(point["budgets"], point["minus_best_schedule"]):
        if real.get(budget) is not None:
            per_budget[budget] = _overlap(predicted["ci95"], real[budget]["ci95"])
    return {"per_budget": per_budget,
            "predicts": bool(per_budget) and all(per_budget.values())}


def markdown(record: dict, reported: dict) -> str:
    """prediction.md: the fit, its checks (against the study's ``reported`` rows) and the
    prediction beside the real results."""
    cs, rn = record["center_step"], record["reveal_noise"]
    measured = _measured_cells(reported)
    lines = [f"# The testbed calibrated to `{record['headroom']}`", "",
             f"From `{record['study']}`'s calibration; decisions "
             f"{', '.join(record['decisions'])}. Written by `python -m "
             "experiments.headroom.calibrate`; the rule is in calibration.json.", "",
             f"- center_step {cs['point']:g} (95% set "
             + (f"[{cs['confidence_set'][0]:g}, {cs['confidence_set'][1]:g}]"
                if cs["confidence_set"] else "empty: no grid value fits every decision")
             + f"); reveal_noise {rn['point']:g}.", "",
             "| decision | heterogeneity SD: exact / measured [CI] | oracle: exact / "
             "cross-fitted [CI] / in-sample upper | error-feature gain: exact / paper "
             "features [CI] | state share: exact / measured [CI] |", "|---|---|---|---|---|"]
    for decision, exact in record["exact"].items():
        lines.append(f"| {decision} | {exact['heterogeneity_sd']:.1f} / "
                     + "{sd:.1f} [{ci0:.1f}, {ci1:.1f}]".format(
                         **measured[decision]["het"])
                     + f" | {exact['oracle_gain']:+.1f} / "
                     + "{m:+.1f} [{c0:+.1f}, {c1:+.1f}] / {up:+.1f}".format(
                         **measured[decision]["oracle"])
                     + f" | {exact['error_feature_gain']:+.1f} / "
                     + "{m:+.1f} [{c0:+.1f}, {c1:+.1f}]".format(
                         **measured[decision]["feature"])
                     + f" | {exact['state_share']:.2f} / "
                     + "{m:.2f} [{c0:.2f}, {c1:.2f}]".format(
                         **measured[decision]["share"]) + " |")
    lines += ["", "Mean effect of each K against the schedule's own (exact / measured [CI]):", ""]
    for decision, exact in record["exact"].items():
        cells = [f"K={k}: {e:+.1f} / {m['mean']:+.1f} [{m['ci95'][0]:+.1f}, "
                 f"{m['ci95'][1]:+.1f}]" for k, e, m in zip(
                     measured[decision]["ks"], exact["mean_effects"],
                     measured[decision]["effects"])]
        lines.append(f"- decision {decision}: " + "; ".join(cells))
    lines += ["", "META minus the best schedule (points; 95% CI over meta-seeds on the "
              "testbed, over runs and members for the real rows):", "",
              "| | 500 meta-episodes | 2000 meta-episodes |", "|---|---|---|"]
    for key, p in record["predictions"].items():
        cells = [f"{m['mean']:+.1f} [{m['ci95'][0]:+.1f}, {m['ci95'][1]:+.1f}]"
                 for m in p["minus_best_schedule"]]
        lines.append(f"| testbed, {key} ({p['role']}) | {cells[0]} | {cells[-1]} |")
    real = record["real"]
    fmt = lambda r: f"{r['mean']:+.1f} [{r['ci95'][0]:+.1f}, {r['ci95'][1]:+.1f}]"
    lines.append("| real, paper-test | "
                 + (f"population {fmt(real['population_500'])}" if "population_500" in real
                    else "-") + " | "
                 + (f"the study's META {fmt(real['paper_meta_2000'])}"
                    if "paper_meta_2000" in real else "-") + " |")
    judged = verdict(record)
    if judged is not None and judged["per_budget"]:
        lines += ["", "Verdict by the rule (the point estimate's CI overlaps the real "
                  "row's): " + "; ".join(
                      f"{budget} meta-episodes: {'overlaps' if ok else 'does not overlap'}"
                      for budget, ok in judged["per_budget"].items())
                  + ". The calibrated testbed "
                  + ("predicts" if judged["predicts"] else "does not predict")
                  + " the real result."]
    return "\n".join(lines) + "\n"


def _measured_cells(reported: dict) -> dict:
    out = {}
    for decision, rows in reported["decisions"].items():
        het, oracle = rows["heterogeneity"], rows["oracle_gain"]
        feature, share = rows["feature_gain"]["paper"], rows["state_share"]
        out[decision] = {
            "het": {"sd": het["sd"], "ci0": het["ci95"][0], "ci1": het["ci95"][1]},
            "oracle": {"m": oracle["mean"], "c0": oracle["ci95"][0], "c1": oracle["ci95"][1],
                       "up": rows["oracle_gain_in_sample"]["ci95"][1]},
            "feature": {"m": feature["mean"], "c0": feature["ci95"][0],
                        "c1": feature["ci95"][1]},
            "share": {"m": share["icc"], "c0": share["ci95"][0], "c1": share["ci95"][1]},
            "ks": rows["rollout_lengths"], "effects": rows["mean_effects"]}
    return out


def main(argv=None) -> int:
    """The command line: calibrate, predict, write calibration.json and prediction.md;
    exit status 2 on unreadable input."""
    from experiments.headroom.report import load_reported
    from experiments.study import checkpoint
    from experiments.study.cli import run_stages

    ap = argparse.ArgumentParser(prog="python -m experiments.headroom.calibrate",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--headroom", required=True, help="a reported headroom study directory")
    ap.add_argument("--study", required=True,
                    help="the Table 1 study the testbed's noise and schedule means come from")
    ap.add_argument("--population", default=None,
                    help="the population study whose paper-test row stands beside it")
    ap.add_argument("--out", required=True, help="where calibration.json and prediction.md go")
    ap.add_argument("--no-predict", action="store_true",
                    help="the fit only: no metareasoner is trained")
    ap.add_argument("--center-steps", type=float, nargs="+", default=list(CENTER_STEPS),
                    help="the center_step grid (default 0 to 5, 0.1 apart: the rule's)")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    if any(c < 0 for c in args.center_steps):
        ap.error("--center-steps must be >= 0")

    def stages():
        record = calibrate(args.headroom, args.study, args.out, args.population,
                           predict_meta=not args.no_predict,
                           center_steps=sorted(set(args.center_steps)))
        text = markdown(record, load_reported(args.headroom))
        checkpoint.atomic_write_text(os.path.join(args.out, "prediction.md"), text)
        print(text, end="")

    return run_stages(stages, bad_input=2)


if __name__ == "__main__":
    sys.exit(main())

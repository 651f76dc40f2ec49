"""The headroom study's report: rows a-e per decision and the headline
(``headroom.md``, ``headroom.json``), a pure function of the study directory."""

from __future__ import annotations

import json
import os

import numpy as np

from experiments.headroom import analysis
from experiments.headroom.study import load_scores

FEATURE_SETS = {"none": "no features (the best constant deviation)",
                "paper": "the paper's five features",
                "model_error": "the model-error meta-state (paper's five and five more)"}


def analyse_study(out: str) -> dict:
    """``{"decisions": {decision: rows a-e, K set, own K, noise}, "headline": ...}`` of
    every finished decision of the study in ``out``."""
    data = load_scores(out)
    design = data["design"]
    decisions = {}
    for j, decision in enumerate(design.decisions):
        if decision not in data["scores"]:
            continue
        scores = data["scores"][decision]
        own = design.own_index(j)
        feats = data["features"][decision]
        sets = {"none": np.zeros((scores.shape[0], 0)),
                "paper": feats["paper"], "model_error": feats["model_error"]}
        rows = analysis.analyse(scores, own, sets)
        rows["rollout_lengths"] = list(design.rollout_lengths[j])
        rows["own"] = int(design.rollout_lengths[j][own])
        rows["noise"] = analysis.pilot_noise(scores, own)
        rows["schedule_mean"] = float(scores[:, own, :].mean())
        decisions[decision] = rows
    return {"design": design, "record": data["record"], "decisions": decisions,
            "headline": headline(decisions)}


def headline(decisions: dict) -> dict:
    """Over the finished decisions: the largest cross-fitted oracle gain and the largest
    feature gain (paper's or model-error features), each with its CI (the largest of
    several estimates: its CI is not adjusted for the choice); the upper end of the
    in-sample oracle's CIs (biased up: an upper bound on what any controller of this
    state gains by one deviation); and whether any controller's CI lies above 0: a K's
    mean effect (a constant deviation), the best constant deviation chosen on other
    runs, the feature controllers, or the cross-fitted oracle."""
    if not decisions:
        return {}
    oracle = max(decisions, key=lambda d: decisions[d]["oracle_gain"]["mean"])
    feature = max(((d, name) for d in decisions for name in ("paper", "model_error")),
                  key=lambda dn: decisions[dn[0]]["feature_gain"][dn[1]]["mean"])
    controllers = []
    for d, rows in decisions.items():
        own = rows["rollout_lengths"].index(rows["own"])
        controllers += [e["ci95"] for j, e in enumerate(rows["mean_effects"]) if j != own]
        controllers += [g["ci95"] for g in rows["feature_gain"].values()]
        controllers.append(rows["oracle_gain"]["ci95"])
    upper = max(rows["oracle_gain_in_sample"]["ci95"][1] for rows in decisions.values())
    return {"oracle": {"decision": oracle, **decisions[oracle]["oracle_gain"]},
            "feature": {"decision": feature[0], "features": feature[1],
                        **decisions[feature[0]]["feature_gain"][feature[1]]},
            "in_sample_upper": upper,
            "any_above_zero": any(lo > 0.0 for lo, _ in controllers)}


def _ci(row) -> str:
    return f"{row['mean']:+.1f} [{row['ci95'][0]:+.1f}, {row['ci95'][1]:+.1f}]"


def load_reported(directory: str) -> dict:
    """A reported study's ``headroom.json`` (ValueError naming the directory when it has
    none, or one without a finished decision): what the figure and the testbed's
    calibration read."""
    import json
    import os

    path = os.path.join(directory, "headroom.json")
    if not os.path.exists(path):
        raise ValueError(f"{directory} has no headroom.json: run `python -m "
                         "experiments.headroom --out DIR --stage report` first")
    with open(path) as f:
        reported = json.load(f)
    if not reported.get("decisions"):
        raise ValueError(f"{directory}: no decision is finished yet")
    return reported


def report(out: str) -> str:
    """Write headroom.md and headroom.json in ``out``; the markdown."""
    from experiments.study import checkpoint

    result = analyse_study(out)
    design, record = result["design"], result["record"]
    h = record["headroom"]
    lines = [f"# Headroom: {h['env']} ({h['split']} split), schedule {design.schedule}", "",
             f"{design.runs} base runs of {design.schedule} (seed root {h['seed']}), each "
             f"forked at decisions {', '.join(map(str, design.decisions))} into every K of "
             f"the set for that one phase, {design.replicates} continuation replicates each"
             f" ({'common random numbers: replicate r of every K shares its key' if design.common_random_numbers else 'independent keys per branch'}); "
             "after it every branch follows the schedule and is scored by its final "
             "greedy evaluation. Effects in points of final score against the schedule's "
             "own K, paired; 95% CIs from a bootstrap over runs "
             "(`experiments.headroom.analysis`). Written by `python -m "
             "experiments.headroom --stage report`.", ""]
    if "power" in record:
        p = record["power"]
        lines += [f"Design from the pilot `{p['pilot']}` by the rule in config.json: paired "
                  f"noise SD {np.sqrt(p['paired_variance_used']):.1f}, heterogeneity SD "
                  f"{np.sqrt(p['heterogeneity_variance_used']):.1f} "
                  f"({'common random numbers' if p['common_random_numbers'] else 'independent keys'}: "
                  f"paired variance {p['paired_variance_common_random_numbers']:.0f} with, "
                  f"{p['paired_variance_independent_keys']:.0f} without); target SE "
                  f"{p['target_se']:.2f} for {p['effect']:g} points, predicted "
                  f"{p['predicted_se']:.2f}; detectable interaction SD "
                  f"{p['detectable_interaction_sd']:.1f}.", ""]
    hl = result["headline"]
    finished = sorted(result["decisions"])
    missing = [d for d in design.decisions if d not in result["decisions"]]
    if missing:
        lines += [f"Finished decisions: {', '.join(map(str, finished)) or 'none'}; still to "
                  f"compute: {', '.join(map(str, missing))}.", ""]
    if hl:
        verdict = ("some controller's CI lies above 0 (a K's mean effect, a constant or "
                   "feature controller, or the oracle)" if hl["any_above_zero"] else
                   "no controller's CI lies above 0 (no K's mean effect, no constant or "
                   "feature controller, no cross-fitted oracle): no controller that sees "
                   "this state is shown to beat the schedule by deviating at one decision")
        lines += [f"**Headline** (finished decisions {', '.join(map(str, finished))}). "
                  f"Largest cross-fitted oracle gain: {_ci(hl['oracle'])} at decision "
                  f"{hl['oracle']['decision']} (a lower bound: each run's K is picked on "
                  f"half its replicates); largest feature gain: {_ci(hl['feature'])} at "
                  f"decision {hl['feature']['decision']} ({hl['feature']['features']} "
                  f"features); the largest of several estimates each, their CIs not "
                  f"adjusted for the choice. Upper bound on any one-step gain: the "
                  f"in-sample oracle's CIs end at most at {hl['in_sample_upper']:+.1f}. "
                  f"Verdict: {verdict}.", ""]
    for decision, rows in result["decisions"].items():
        ks = rows["rollout_lengths"]
        lines += [f"## Decision {decision} (schedule's K = {rows['own']}; schedule mean "
                  f"score {rows['schedule_mean']:.1f})", "",
                  "| row | " + " | ".join(f"K={k}" for k in ks) + " |",
                  "|---|" + "---|" * len(ks),
                  "| a. mean effect vs own K | " + " | ".join(
                      "0" if k == rows["own"] else _ci(e)
                      for k, e in zip(ks, rows["mean_effects"])) + " |",
                  "| a. its SE | " + " | ".join(
                      "-" if k == rows["own"] else f"{e['se']:.2f}"
                      for k, e in zip(ks, rows["mean_effects"])) + " |",
                  "| c. per-run effect SD beyond noise | " + " | ".join(
                      f"{s:.1f}" for s in rows["heterogeneity"]["per_k_sd"]) + " |", ""]
        s, het = rows["state_share"], rows["heterogeneity"]
        lines += [f"- b. state's share of the score variance (ICC): {s['icc']:.2f} "
                  f"[{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}] (between-run SD "
                  f"{s['between_sd']:.1f}, within-run SD {s['within_sd']:.1f})",
                  f"- c. heterogeneity, pooled over K: SD {het['sd']:.1f} "
                  f"[{het['ci95'][0]:.1f}, {het['ci95'][1]:.1f}]; runs x K interaction "
                  f"F({het['df'][0]}, {het['df'][1]}) = {het['f']:.2f}, p = {het['p']:.3f}",
                  f"- d. oracle one-step gain, cross-fitted (a lower bound; below 0 only by "
                  f"its noisy picks, since the schedule's own K is among the choices): "
                  f"{_ci(rows['oracle_gain'])} (in-sample, biased up: "
                  f"{_ci(rows['oracle_gain_in_sample'])})"]
        for name, words in FEATURE_SETS.items():
            g = rows["feature_gain"][name]
            lines.append(f"- e. feature one-step gain, {words}: {_ci(g)} (K chosen: "
                         + ", ".join(f"{k}: {c}" for k, c in zip(ks, g["chosen"])) + ")")
        n = rows["noise"]
        lines += ["- noise: paired replicate-difference SD "
                  + ", ".join(f"{np.sqrt(v):.1f}" for v in n["paired_variance"])
                  + " (the K other than own); with independent keys "
                  + ", ".join(f"{np.sqrt(v):.1f}" for v in n["independent_variance"]), ""]
    text = "\n".join(lines) + "\n"
    checkpoint.atomic_write_text(os.path.join(out, "headroom.md"), text)
    serial = {"design": record["design"], "headroom": h,
              "decisions": {str(d): r for d, r in result["decisions"].items()},
              "headline": hl}
    checkpoint.atomic_write_text(os.path.join(out, "headroom.json"),
                                 json.dumps(serial, indent=2, default=float))
    return text

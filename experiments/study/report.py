"""The study's report: Table 1 layout (ours beside the paper's), CSV/JSON, figures."""

from __future__ import annotations

import csv
import io
import json
import math
import os

import numpy as np

from experiments.study.checkpoint import atomic_write_bytes, atomic_write_text

# The paper's Table 1: mean (SE) over 100 runs on the test envs (also SPEC section 4).
PAPER_TABLE = {
    "mountaincar": {"K=0": (-188.9, 0.7), "K=16": (-166.0, 1.4), "K=32": (-170.0, 1.4),
                    "DEC": (-166.7, 1.3), "INC": (-168.0, 1.4), "INC-DEC": (-165.8, 1.4),
                    "META": (-160.0, 1.3)},
    "acrobot": {"K=0": (-151.3, 3.4), "K=16": (-142.8, 4.0), "K=32": (-148.1, 3.9),
                "DEC": (-148.0, 3.9), "INC": (-144.6, 4.1), "INC-DEC": (-140.5, 3.7),
                "META": (-130.7, 3.5)},
}


def mean_se(x) -> tuple[float, float]:
    """Mean and standard error (ddof 1; SE 0 for a single value)."""
    x = np.asarray(x, np.float64)
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0
    return float(x.mean()), se


# A run has failed when its final greedy score is the time-out score of every episode:
# MountainCar's paper presets pay 0 on the time-out step (-199), Acrobot's -1 (-200).
FAILED_AT_OR_BELOW = {"mountaincar": -199.0, "acrobot": -200.0}
BOOTSTRAP_RESAMPLES = 10_000


def split_label(config, split: str) -> str:
    """How the report names the study's ``split`` env ("train" or "test"): its preset,
    plus its params overrides, e.g. ``paper-test`` or ``default params, gravity=12.0``."""
    from rlmeta.envs import is_gymnax

    if is_gymnax(config.env):
        preset = "default params"
    else:
        preset = "paper-train" if split == "train" else "paper-test"
    changes = config.train_env_params if split == "train" else config.test_env_params
    return ", ".join([preset, *changes])
BOOTSTRAP_SEED = 0


def iqm(x, axis=-1):
    """Interquartile mean: the mean of the middle 50% (scipy's 25% trimmed mean)."""
    from scipy import stats

    return stats.trim_mean(x, 0.25, axis=axis)


def bootstrap_ci(x, statistic, confidence: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap CI of ``statistic`` over the runs ``x`` (one stratum: the runs of
    one approach on one env are one task), `scipy.stats.bootstrap`, fixed seed."""
    from scipy import stats

    x = np.asarray(x, np.float64)
    if len(x) < 2 or np.all(x == x[0]):
        value = float(statistic(x))
        return value, value
    res = stats.bootstrap((x,), statistic, n_resamples=BOOTSTRAP_RESAMPLES,
                          confidence_level=confidence, method="percentile",
                          random_state=np.random.default_rng(BOOTSTRAP_SEED), vectorized=True)
    return float(res.confidence_interval.low), float(res.confidence_interval.high)


def hierarchical_bootstrap(scores, baseline=None, resamples: int = BOOTSTRAP_RESAMPLES,
                           confidence: float = 0.95) -> dict:
    """A population's score, ``scores [S, n]`` (member s, run i; minus ``baseline [n]``
    run by run where given: a paired difference): the mean over members of each member's
    mean over runs, with the SD of its two-level bootstrap as SE and the percentile CI.
    Each resample draws S members with replacement, then n runs with replacement within
    each drawn member, so the CI counts the meta-seed's spread as well as the runs'
    (fixed seed: the same numbers every time)."""
    x = np.asarray(scores, np.float64)
    if baseline is not None:
        x = x - np.asarray(baseline, np.float64)[None, : x.shape[1]]
    members, runs = x.shape
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    drawn = rng.integers(0, members, (resamples, members))
    within = rng.integers(0, runs, (resamples, members, runs))
    means = x[drawn[..., None], within].mean(axis=(1, 2))
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(means, [tail, 100 - tail])
    return {"members": int(members), "n": int(runs), "mean": float(x.mean()),
            "se": float(means.std(ddof=1)), "ci95": [float(low), float(high)]}


def member_effect(scores) -> dict:
    """How much of a population's spread is the meta-seed rather than run noise, from
    ``scores [S, n]`` on common evaluation seeds (member s, run i): the two-way ANOVA
    with runs as blocks (each run's env params and seed shared by every member), so a
    run's luck cancels. Returns the F statistic of the member effect, its p-value
    (F with S - 1 and (S - 1)(n - 1) degrees of freedom), and the meta-seed's SD as the
    random-effects estimate ``sqrt(max(0, (MS_members - MS_error) / n))``: the spread of
    the members' means that would remain with infinitely many runs."""
    from scipy import stats

    x = np.asarray(scores, np.float64)
    if x.ndim != 2 or min(x.shape) < 2:
        raise ValueError(f"member_effect needs scores [members >= 2, runs >= 2], got "
                         f"shape {x.shape}")
    members, runs = x.shape
    grand = x.mean()
    member_means, run_means = x.mean(axis=1), x.mean(axis=0)
    residual = x - member_means[:, None] - run_means[None, :] + grand
    df_members, df_error = members - 1, (members - 1) * (runs - 1)
    ms_members = runs * ((member_means - grand) ** 2).sum() / df_members
    ms_error = (residual ** 2).sum() / df_error
    f = ms_members / ms_error if ms_error > 0 else float("inf")
    return {"members": int(members), "n": int(runs), "f": float(f),
            "p": float(stats.f.sf(f, df_members, df_error)),
            "sd_between": float(np.sqrt(max(0.0, (ms_members - ms_error) / runs)))}


def members_t_interval(scores, baseline=None, confidence: float = 0.95) -> dict:
    """The Student-t interval over members of their mean scores (minus ``baseline`` run
    by run where given), ``scores [S, n]``: each member one draw of the meta-seed, its
    runs averaged first. A check beside `hierarchical_bootstrap`, whose resampling of
    few members is narrow (a bootstrap draw's variance is (S - 1) / S of the sample's)."""
    from scipy import stats

    x = np.asarray(scores, np.float64)
    if baseline is not None:
        x = x - np.asarray(baseline, np.float64)[None, : x.shape[1]]
    if x.ndim != 2 or x.shape[0] < 2:
        raise ValueError(f"members_t_interval needs scores [members >= 2, runs], got "
                         f"shape {x.shape}")
    means = x.mean(axis=1)
    se = float(means.std(ddof=1) / np.sqrt(len(means)))
    half = float(stats.t.ppf(0.5 + confidence / 2, len(means) - 1)) * se
    return {"members": int(len(means)), "mean": float(means.mean()), "se": se,
            "ci95": [float(means.mean() - half), float(means.mean() + half)]}


# The model-free baseline that the paired gains of rollouts are measured against.
MODEL_FREE = "K=0"


def analysis(env: str, results: dict, approaches) -> dict:
    """Per approach: n, mean, SE, median, IQM and its 95% bootstrap CI, fraction of failed
    runs, and the last learning-curve point (the greedy evaluation at the end of the last
    phase, before the final planning) beside the final score. Then two sets of paired
    differences over the common evaluation seeds (run i of every approach shares its
    seed), each with its SE and 95% bootstrap CI: every other approach minus model-free
    K=0 (what rollouts gain, ``paired_vs_model_free``) and META minus every other approach
    (``paired_vs_meta``)."""
    out = {"per_approach": {}, "paired_vs_model_free": {}, "paired_vs_meta": {}}
    for a in approaches:
        score = np.asarray(results[a]["score"], np.float64)
        m, se = mean_se(score)
        low, high = bootstrap_ci(score, iqm)
        record = {"n": int(len(score)), "mean": m, "se": se, "median": float(np.median(score)),
                  "iqm": float(iqm(score)), "iqm_ci95": [low, high],
                  "failed_fraction": (float(np.mean(score <= FAILED_AT_OR_BELOW[env]))
                                      if env in FAILED_AT_OR_BELOW else None)}
        if "stats.eval_return" in results[a]:
            curve = np.asarray(results[a]["stats.eval_return"], np.float64)[:, -1]
            record["last_curve_point"], record["last_curve_point_se"] = mean_se(curve)
        out["per_approach"][a] = record
    if MODEL_FREE in approaches:
        for a in approaches:
            if a != MODEL_FREE:
                out["paired_vs_model_free"][a] = paired_difference(
                    results[a]["score"], results[MODEL_FREE]["score"])
    if "META" in approaches:
        meta = np.asarray(results["META"]["score"], np.float64)
        for a in approaches:
            if a == "META":
                continue
            out["paired_vs_meta"][a] = paired_difference(meta, results[a]["score"])
    return out


def paired_difference(x, y) -> dict:
    """``x - y`` paired run by run over their common first n runs (run i of each shares
    its evaluation seed): n, mean difference, its SE, its 95% bootstrap CI and whether it
    exceeds two SEs."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    n = min(len(x), len(y))
    diff = x[:n] - y[:n]
    m, se = mean_se(diff)
    low, high = bootstrap_ci(diff, lambda v, axis=-1: np.mean(v, axis=axis))
    return {"n": int(n), "mean": m, "se": se, "ci95": [low, high],
            "exceeds_2se": bool(abs(m) > 2 * se)}


# What a `_paired_rows` cell shows, as the sentences above its tables say it.
_PAIRED_STATISTICS = "(mean ± SE [95% bootstrap CI])"


def _paired_rows(paired: dict) -> str:
    """Markdown rows ``| name | n | mean ± SE [CI] |`` of `paired_difference` results."""
    return "".join(f"| {a} | {r['n']} | {r['mean']:+.1f} ± {r['se']:.1f} "
                   f"[{r['ci95'][0]:+.1f}, {r['ci95'][1]:+.1f}] |\n" for a, r in paired.items())


def _percent(fraction) -> str:
    return "-" if fraction is None else f"{100 * fraction:.0f}%"


def analysis_markdown(env: str, stats: dict) -> str:
    """The analysis as markdown: a per-approach table, the paired differences, a sentence."""
    rows = ["| approach | n | mean ± SE | median | IQM [95% CI] | failed | last curve point "
            "(before the final planning) |", "|---|---|---|---|---|---|---|"]
    for a, r in stats["per_approach"].items():
        last = (f"{r['last_curve_point']:.1f} ± {r['last_curve_point_se']:.1f}"
                if "last_curve_point" in r else "-")
        rows.append(f"| {a} | {r['n']} | {r['mean']:.1f} ± {r['se']:.1f} | {r['median']:.1f} | "
                    f"{r['iqm']:.1f} [{r['iqm_ci95'][0]:.1f}, {r['iqm_ci95'][1]:.1f}] | "
                    f"{_percent(r['failed_fraction'])} | {last} |")
    text = "\n".join(rows) + "\n"
    gains = stats.get("paired_vs_model_free", {})  # absent in analyses saved before it
    if gains:
        text += (f"\nEach approach minus model-free {MODEL_FREE}, paired over the common "
                 f"evaluation seeds {_PAIRED_STATISTICS}:\n\n"
                 f"| approach | n | it - {MODEL_FREE} |\n|---|---|---|\n"
                 + _paired_rows(gains))
    paired = stats["paired_vs_meta"]
    if paired:
        text += ("\nMETA minus each approach, paired over the common evaluation seeds "
                 f"{_PAIRED_STATISTICS}:\n\n| vs | n | META - it |\n|---|---|---|\n"
                 + _paired_rows(paired))
        better = [a for a, r in paired.items() if r["exceeds_2se"] and r["mean"] > 0]
        worse = [a for a, r in paired.items() if r["exceeds_2se"] and r["mean"] < 0]
        within = [a for a in paired if a not in better + worse]
        parts = []
        if better:
            parts.append(f"higher than {', '.join(better)} by more than two SEs")
        if worse:
            parts.append(f"lower than {', '.join(worse)} by more than two SEs")
        if within:
            parts.append(f"within two SEs of {', '.join(within)}")
        text += f"\nMETA on {env}: " + "; ".join(parts) + ".\n"
    return text


# The paper's words on its learned schedules (Fig. 1b, 1d), on the test environments.
PAPER_SCHEDULE = {
    "mountaincar": "Fig. 1b: similar to INC-DEC, with greater variance",
    "acrobot": "Fig. 1d: lower values for the most part, ultimately switching to "
               "model-free learning (K = 0)",
}


def schedule(results: dict) -> dict | None:
    """META's K schedule on the evaluation runs, against the heuristic schedules.

    Per decision: mean and SD of K over runs and the fraction of runs at K = 0; overall:
    mean K, the decision where mean K peaks, and each other scored approach's (a fixed or
    scheduled K) mean absolute difference from META's mean K per decision (``distance``;
    ``nearest`` is the smallest). None without META runs.
    """
    if "META" not in results:
        return None
    ks = np.asarray(results["META"]["rollout_lengths"], np.float64)  # [runs, decisions]
    mean = ks.mean(axis=0)
    distance = {a: float(np.abs(mean - np.asarray(results[a]["rollout_lengths"],
                                                  np.float64).mean(axis=0)).mean())
                for a in results if a != "META"}
    return {"mean": mean.tolist(), "sd": ks.std(axis=0).tolist(),
            "at_zero": (ks == 0).mean(axis=0).tolist(), "overall_mean": float(mean.mean()),
            "peak_decision": int(np.argmax(mean)) + 1, "distance": distance,
            "nearest": min(distance, key=distance.get) if distance else None}


def _per_index_table(index: str, rows) -> str:
    """A markdown table with one column per index (decision or phase, from 1) and one row
    per ``(label, cells)`` in ``rows``, each cell already formatted."""
    rows = list(rows)
    n = len(rows[0][1])
    lines = ["| " + " | ".join([index] + [str(i + 1) for i in range(n)]) + " |",
             "|---|" + "---|" * n]
    lines += ["| " + " | ".join([label] + list(cells)) + " |" for label, cells in rows]
    return "\n".join(lines) + "\n"


def schedule_markdown(env: str, sched: dict) -> str:
    """`schedule` as markdown: the per-decision table, the distances, the paper's words."""
    text = _per_index_table("decision", [
        ("mean K", [f"{m:.1f}" for m in sched["mean"]]),
        ("SD", [f"{v:.1f}" for v in sched["sd"]]),
        ("runs at K = 0", [_percent(z) for z in sched["at_zero"]])])
    if sched["distance"]:
        text += ("\nMean |K_META - K_heuristic| over decisions: " + ", ".join(
            f"{a} {d:.1f}" for a, d in sorted(sched["distance"].items(), key=lambda x: x[1]))
            + f". Nearest: {sched['nearest']}.")
    text += (f" Mean K {sched['overall_mean']:.1f}, peaking at decision "
             f"{sched['peak_decision']}; at the last decision {_percent(sched['at_zero'][-1])}"
             " of runs use K = 0.\n")
    if env in PAPER_SCHEDULE:
        text += f"\nThe paper's learned schedule on {env}: {PAPER_SCHEDULE[env]}.\n"
    return text


def comparison(before: dict, after: dict, approaches, paired: bool = False) -> dict:
    """Per approach scored in both studies' evaluations (``{approach: {"score": [...]}}``):
    n, mean and SE of each, the difference after - before, its SE as of independent
    samples and whether it is within two SEs. With ``paired`` (the two evaluations used
    the same seeds, `experiments.study.stages.evaluation_seeds_match`) also ``paired``:
    after - before run by run (`paired_difference`). Pairing by seed is valid whatever either
    code did with its seeds; it narrows the SE as far as the paired runs share their
    random streams (at one commit a heuristic's runs are the same runs; a revision that
    changed the key order leaves them unrelated, and the paired SE then about equals the
    independent one)."""
    rows = {}
    for a in approaches:
        if a not in before or a not in after:
            continue
        (m0, se0), (m1, se1) = mean_se(before[a]["score"]), mean_se(after[a]["score"])
        diff, diff_se = m1 - m0, math.hypot(se0, se1)
        rows[a] = {"n": [len(np.asarray(before[a]["score"])), len(np.asarray(after[a]["score"]))],
                   "before": [m0, se0], "after": [m1, se1], "difference": [diff, diff_se],
                   "within_2se": bool(abs(diff) <= 2 * diff_se)}
        if paired:
            rows[a]["paired"] = paired_difference(after[a]["score"], before[a]["score"])
    return rows


def meta_against_before(before: dict, after: dict) -> dict:
    """``after``'s META against every approach that ``before`` scored (its META too),
    paired run by run: ``{"meta": [mean, SE] of after's META, "approaches": {approach:
    {"before": [mean, SE], "paired": after's META minus it}}}``; {} unless ``after``
    scored META. Only meaningful when the two evaluations used the same seeds
    (`experiments.study.stages.evaluation_seeds_match`): a study that computes only META (a
    new metareasoner) then reads Table 1 against another study's heuristic rows, which at one
    commit are the very runs it would have computed."""
    from experiments.study.config import APPROACHES

    if "META" not in after:
        return {}
    meta = after["META"]["score"]
    order = sorted(before, key=lambda a: (APPROACHES.index(a) if a in APPROACHES
                                          else len(APPROACHES), a))  # Table 1's order
    return {"meta": list(mean_se(meta)),
            "approaches": {a: {"before": list(mean_se(before[a]["score"])),
                               "paired": paired_difference(meta, before[a]["score"])}
                           for a in order}}


def meta_against_before_markdown(against: dict, before_name: str, after_name: str) -> str:
    """`meta_against_before` as Table 1 with ``after_name``'s META in a row of its own:
    every approach of ``before_name``, its score and the new META minus it; "" for {}."""
    if not against:
        return ""
    m, se = against["meta"]
    text = (f"Table 1 with the META of `{after_name}` ({m:.1f} ± {se:.1f}) against every "
            f"approach of `{before_name}`, on the same evaluation seeds: that META minus "
            f"each, paired {_PAIRED_STATISTICS}.\n\n"
            f"| approach of `{before_name}` | score | META of `{after_name}` minus it | n |\n"
            "|---|---|---|---|\n")
    for a, r in against["approaches"].items():
        p = r["paired"]
        text += (f"| {a} | {r['before'][0]:.1f} ± {r['before'][1]:.1f} | {p['mean']:+.1f} "
                 f"± {p['se']:.1f} [{p['ci95'][0]:+.1f}, {p['ci95'][1]:+.1f}] | {p['n']} |\n")
    return text


def comparison_markdown(rows: dict, before_name: str, after_name: str) -> str:
    """`comparison` as a markdown table (before = ``before_name``, after = ``after_name``),
    with the paired difference's column where `comparison` paired the runs."""
    paired = any("paired" in r for r in rows.values())
    text = (f"Final scores of `{after_name}` (after) against `{before_name}` (before), mean "
            "± SE; the difference's SE treats the two as independent samples"
            + ("; the paired one pairs run i of each (the same evaluation seeds), "
               "with its 95% bootstrap CI" if paired else "") + ".\n\n"
            "| approach | n | before | after | after - before | within 2 SE |"
            + (" paired, after - before [95% CI] |" if paired else "") + "\n"
            "|---|---|---|---|---|---|" + ("---|" if paired else "") + "\n")
    for a, r in rows.items():
        text += (f"| {a} | {r['n'][0]} / {r['n'][1]} | {r['before'][0]:.1f} ± "
                 f"{r['before'][1]:.1f} | {r['after'][0]:.1f} ± {r['after'][1]:.1f} | "
                 f"{r['difference'][0]:+.1f} ± {r['difference'][1]:.1f} | "
                 f"{'yes' if r['within_2se'] else 'no'} |")
        if paired:
            p = r["paired"]
            text += (f" {p['mean']:+.1f} ± {p['se']:.1f} [{p['ci95'][0]:+.1f}, "
                     f"{p['ci95'][1]:+.1f}] (n = {p['n']}) |")
        text += "\n"
    return text


def schedule_comparison_markdown(before: dict | None, after: dict | None) -> str:
    """Two studies' META K schedules (`schedule` of each) in one per-decision table, and
    the mean absolute difference of their mean K per decision; "" unless both scored META
    over the same number of decisions."""
    if before is None or after is None or len(before["mean"]) != len(after["mean"]):
        return ""
    gap = float(np.abs(np.subtract(after["mean"], before["mean"])).mean())
    return ("META's K schedule on the evaluation runs, before and after:\n\n"
            + _per_index_table("decision", [
                ("mean K, before", [f"{m:.1f}" for m in before["mean"]]),
                ("mean K, after", [f"{m:.1f}" for m in after["mean"]]),
                ("runs at K = 0, before", [_percent(z) for z in before["at_zero"]]),
                ("runs at K = 0, after", [_percent(z) for z in after["at_zero"]])])
            + f"\nMean |K_after - K_before| over decisions: {gap:.1f}; mean K "
            f"{before['overall_mean']:.1f} before, {after['overall_mean']:.1f} after.\n")


def meta_training_comparison_markdown(before: dict | None, after: dict | None) -> str:
    """Two studies' `meta_training_blocks` side by side, one row per block of
    meta-episodes ("-" where one study has no such block); "" unless both have them."""
    if before is None or after is None:
        return ""
    # {(first, last): (score, mean K)} per study, cells formatted.
    by_span = [{span: (f"{score:.1f}", f"{k:.1f}") for span, score, k in zip(
        zip(blocks["first"], blocks["last"]), blocks["score"], blocks["mean_k"])}
        for blocks in (before, after)]
    text = ("Meta-training per block of meta-episodes (epsilon-greedy, on the training "
            "envs), before and after:\n\n| meta-episodes | score, before | score, after | "
            "mean K, before | mean K, after |\n|---|---|---|---|---|\n")
    for span in sorted(set(by_span[0]) | set(by_span[1])):
        (s0, k0), (s1, k1) = (rows.get(span, ("-", "-")) for rows in by_span)
        text += f"| {span[0]}-{span[1]} | {s0} | {s1} | {k0} | {k1} |\n"
    return text


def table_markdown(env: str, results: dict, approaches) -> str:
    """A markdown table in the layout of the paper's Table 1, ours above the paper's."""
    cols = [a for a in approaches if a in results]
    head = "| | " + " | ".join(cols) + " |\n|---|" + "---|" * len(cols) + "\n"
    ours = []
    for a in cols:
        m, se = mean_se(results[a]["score"])
        ours.append(f"{m:.1f} ± {se:.1f}")
    n = {len(np.asarray(results[a]["score"])) for a in cols}
    table = (head + f"| ours ({env}, n = {', '.join(map(str, sorted(n)))}) | "
             + " | ".join(ours) + " |\n")
    if env not in PAPER_TABLE:  # an env the paper did not study
        return table
    paper = [f"{PAPER_TABLE[env][a][0]} ± {PAPER_TABLE[env][a][1]}" for a in cols]
    return table + "| paper (n = 100) | " + " | ".join(paper) + " |\n"


def save_png(fig, path: str) -> str:
    """Write ``fig`` atomically as a PNG at ``path`` (120 dpi, tight) and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _save(fig, out: str, name: str) -> str:
    """Write ``fig`` atomically as ``out/figures/name`` (PNG) and close it."""
    return save_png(fig, os.path.join(out, "figures", name))


def figures(env: str, results: dict, train_records, out: str,
            max_rollout_length: int, labels: tuple[str, str] = ("paper-train", "paper-test")
            ) -> list[str]:
    """Learning curves, META's K per phase, and the meta-training curve (PNG); ``labels``
    name the train and test envs (`split_label`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []

    fig, ax = plt.subplots(figsize=(6, 4))
    for a, r in results.items():
        curve = np.asarray(r["stats.eval_return"], np.float64)  # [runs, phases]
        steps = np.asarray(r["stats.step"])[0]
        m = curve.mean(0)
        se = curve.std(0, ddof=1) / math.sqrt(len(curve)) if len(curve) > 1 else 0 * m
        ax.plot(steps, m, label=a)
        ax.fill_between(steps, m - se, m + se, alpha=0.2)
    ax.set(xlabel="real env steps", ylabel="greedy evaluation return",
           title=f"{env} ({labels[1]}): mean ± SE over runs")
    ax.legend(fontsize=8)
    written.append(_save(fig, out, "learning_curves.png"))

    if "META" in results:
        ks = np.asarray(results["META"]["rollout_lengths"], np.float64)  # [runs, decisions]
        fig, ax = plt.subplots(figsize=(6, 4))
        x = np.arange(1, ks.shape[1] + 1)
        ax.plot(x, ks.mean(0), color="C6")
        ax.fill_between(x, ks.mean(0) - ks.std(0), ks.mean(0) + ks.std(0), alpha=0.25, color="C6")
        ax.set(xlabel="decision (phase end)", ylabel="rollout length K", ylim=(-1, max_rollout_length + 1),
               title=f"{env}: metareasoner's K (mean ± std over test runs)")
        written.append(_save(fig, out, "meta_rollout_length.png"))

    if train_records:
        score = np.asarray(train_records["score"], np.float64)
        fig, ax = plt.subplots(figsize=(6, 4))
        ax.plot(np.arange(1, len(score) + 1), score, ".", alpha=0.3, label="per meta-episode")
        w = max(1, min(50, len(score) // 5))
        smooth = np.convolve(score, np.ones(w) / w, mode="valid")
        ax.plot(np.arange(w, len(score) + 1), smooth, label=f"moving mean ({w})")
        ax.set(xlabel="meta-episode", ylabel=f"final score ({labels[0]})",
               title=f"{env}: metareasoner training")
        ax.legend(fontsize=8)
        written.append(_save(fig, out, "meta_training.png"))
    return written


HORIZONS = (1, 2, 4, 8, 16, 32)  # rlmeta.diagnostics.HORIZONS (no jax import here)


def has_diagnostics(records: dict) -> bool:
    """Whether a cell's records carry the model diagnostics (older studies' do not)."""
    return "stats.kstep_state_error_1" in records


def _nanmean(x, axis=0):
    import warnings

    with warnings.catch_warnings():  # an all-NaN column (undefined precision) stays NaN
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(np.asarray(x, np.float64), axis=axis)


def kstep_errors(records: dict) -> np.ndarray:
    """``[runs, phases, len(HORIZONS)]`` open-loop k-step state errors of a cell."""
    return np.stack([np.asarray(records[f"stats.kstep_state_error_{k}"], np.float64)
                     for k in HORIZONS], axis=-1)


def meta_training_blocks(train_records: dict, block: int = 100) -> dict:
    """The metareasoner's training in consecutive blocks of ``block`` meta-episodes (the
    last may be shorter): per block, the first and last meta-episode (1-based), the mean
    final score on the training envs, the mean K over its decisions and the mean epsilon."""
    score = np.asarray(train_records["score"], np.float64)
    ks = np.asarray(train_records["rollout_lengths"], np.float64)  # [episodes, decisions]
    epsilon = np.asarray(train_records["epsilon"], np.float64)
    starts = range(0, len(score), block)
    return {"first": [i + 1 for i in starts],
            "last": [min(i + block, len(score)) for i in starts],
            "score": [float(score[i:i + block].mean()) for i in starts],
            "mean_k": [float(ks[i:i + block].mean()) for i in starts],
            "epsilon": [float(epsilon[i:i + block].mean()) for i in starts]}


def meta_training_markdown(blocks: dict) -> str:
    """`meta_training_blocks` as markdown, one row per block."""
    return ("| meta-episodes | score | mean K | epsilon |\n|---|---|---|---|\n" + "".join(
        f"| {a}-{b} | {s:.1f} | {k:.1f} | {e:.2f} |\n" for a, b, s, k, e in zip(
            blocks["first"], blocks["last"], blocks["score"], blocks["mean_k"],
            blocks["epsilon"])))


# The per-phase diagnostics that results.md tabulates: (field of PhaseStats, row label).
DIAGNOSTICS_ROWS = (
    ("terminal_recall", "terminal recall"),
    ("terminal_precision", "terminal precision"),
    ("terminal_predicted_rate", "terminal predicted rate"),
    ("terminal_true_rate", "terminal true rate"),
    ("one_step_state_error", "one-step state error"),
    ("one_step_out_of_bounds", "one-step off-space fraction"),
    ("kstep_state_error_8", "8-step open-loop state error"),
    ("kstep_state_error_32", "32-step open-loop state error"),
)


def diagnostics_table(records: dict) -> dict:
    """Per phase, the mean over a cell's runs of each `DIAGNOSTICS_ROWS` field
    (``{field: [phases]}``; NaN where no run defines it, as precision with no predicted
    terminal). The terminal rule is measured on D's validation rows; the errors are
    standardised state RMS (`rlmeta.diagnostics`)."""
    return {field: _nanmean(records[f"stats.{field}"]).tolist()
            for field, _ in DIAGNOSTICS_ROWS if f"stats.{field}" in records}


def diagnostics_markdown(table: dict) -> str:
    """`diagnostics_table` as markdown, one column per phase ("-" for NaN)."""
    if not table:
        return "No diagnostics recorded.\n"
    return _per_index_table("phase", [
        (label, ["-" if np.isnan(v) else f"{v:.3f}" for v in table[field]])
        for field, label in DIAGNOSTICS_ROWS if field in table])


def diagnostics_figure(records: dict, title: str, out: str, name: str) -> str:
    """The model diagnostics of one cell's runs (mean over runs): the k-step state error
    against k, one line per phase; the rollouts' terminal recall and precision per phase."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    errors = _nanmean(kstep_errors(records))  # [phases, H]
    phases = np.arange(1, errors.shape[0] + 1)
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    colours = plt.cm.viridis(np.linspace(0, 1, len(phases)))
    for p, colour in zip(range(len(phases)), colours):
        left.plot(HORIZONS, errors[p], marker=".", color=colour, label=f"phase {p + 1}")
    left.set(xscale="log", yscale="log", xlabel="k (open-loop model steps)",
             ylabel="standardised state RMS error", title="k-step error along real sequences")
    left.set_xticks(HORIZONS, [str(k) for k in HORIZONS])
    left.legend(fontsize=6, ncol=2)
    for field, style in (("recall", "-"), ("precision", "--")):
        right.plot(phases, _nanmean(records[f"stats.terminal_{field}"]), style, marker=".",
                   label=field)
    right.plot(phases, _nanmean(records["stats.terminal_predicted_rate"]), ":", label="predicted rate")
    right.plot(phases, _nanmean(records["stats.terminal_true_rate"]), ":", label="true rate")
    right.set(xlabel="phase", ylabel="on D's validation rows", ylim=(-0.02, 1.02),
              title="rollouts' terminal rule")
    right.legend(fontsize=8)
    fig.suptitle(title)
    return _save(fig, out, name)


def _jsonable(records: dict) -> dict:
    return {k: np.asarray(v).tolist() for k, v in records.items()}


def write_all(config, out: str, results: dict, train_records) -> None:
    """results.md, results.json, runs.csv, phases.csv and figures/ under ``out``."""
    approaches = [a for a in config.approaches if a in results]
    table = table_markdown(config.env, results, approaches)
    summary = {a: dict(zip(("mean", "se"), mean_se(results[a]["score"]))) for a in approaches}
    stats = analysis(config.env, results, approaches)
    sched = schedule({a: results[a] for a in approaches})  # in the study's order
    # The model diagnostics of the approach that plans the most (META where scored).
    with_diagnostics = [a for a in approaches if has_diagnostics(results[a])]
    shown = None
    if with_diagnostics:
        shown = "META" if "META" in with_diagnostics else max(
            with_diagnostics, key=lambda a: float(np.mean(results[a]["rollout_lengths"])))
    diagnostics = diagnostics_table(results[shown]) if shown else None
    blocks = meta_training_blocks(train_records) if train_records else None
    atomic_write_text(os.path.join(out, "results.json"), json.dumps({
        "env": config.env, "preset": config.preset, "summary": summary, "analysis": stats,
        "meta_schedule": sched,
        "model_diagnostics": {"approach": shown, "per_phase": diagnostics} if shown else None,
        "meta_training_blocks": blocks,
        "paper": PAPER_TABLE.get(config.env),
        "runs": {a: _jsonable(results[a]) for a in approaches},
        "meta_training": _jsonable(train_records) if train_records else None,
    }))
    rows = io.StringIO()
    w = csv.writer(rows)
    w.writerow(["approach", "run", "score"])
    for a in approaches:
        for i, s in enumerate(np.asarray(results[a]["score"]).tolist()):
            w.writerow([a, i, s])
    atomic_write_text(os.path.join(out, "runs.csv"), rows.getvalue())
    rows = io.StringIO()
    w = csv.writer(rows)
    fields = sorted(k for k in results[approaches[0]] if k.startswith("stats."))
    w.writerow(["approach", "run", "phase", "rollout_length_chosen"] + [f[6:] for f in fields])
    for a in approaches:
        r = results[a]
        ks = np.asarray(r["rollout_lengths"])
        cols = [np.asarray(r[f]) for f in fields]
        for i in range(ks.shape[0]):
            for p in range(ks.shape[1]):
                w.writerow([a, i, p + 1, int(ks[i, p])] + [c[i, p].item() for c in cols])
    atomic_write_text(os.path.join(out, "phases.csv"), rows.getvalue())
    labels = (split_label(config, "train"), split_label(config, "test"))
    pngs = figures(config.env, {a: results[a] for a in approaches}, train_records, out,
                   config.dyna.max_rollout_length, labels)
    if shown:
        pngs.append(diagnostics_figure(
            results[shown], f"{config.env} ({labels[1]}): model diagnostics, {shown} runs",
            out, "model_diagnostics.png"))
    d = config.dyna
    paper = (" The paper's row is its full protocol (N = 150k / 120k steps, 2000 "
             "meta-episodes)." if config.env in PAPER_TABLE else
             f" Trained on `{labels[0]}`.")
    md = (f"# {config.env}: {config.preset} preset\n\nFinal greedy evaluation on "
          f"`{labels[1]}` (mean ± SE over runs; {d.final_eval_episodes} episodes each) after "
          f"{d.total_steps} real steps, {config.meta_episodes} meta-training episodes."
          f"{paper}\n\n{table}\n## Analysis\n\n{analysis_markdown(config.env, stats)}\n"
          + (f"## META's K schedule (`{labels[1]}`)\n\n{schedule_markdown(config.env, sched)}\n"
             if sched else "")
          + (f"## Model diagnostics per phase, {shown}'s runs (`{labels[1]}`)\n\nMean over "
             "runs; the rollouts' terminal rule on D's validation rows, standardised state "
             "RMS errors (one-step on D's validation rows, open-loop along real sequences)."
             f"\n\n{diagnostics_markdown(diagnostics)}\n" if shown else "")
          + (f"## Meta-training (`{labels[0]}`)\n\nPer block of meta-episodes (epsilon-"
             "greedy): the mean final score, the mean K over the decisions, the mean "
             f"epsilon.\n\n{meta_training_markdown(blocks)}\n" if blocks else "")
          + "".join(f"![{os.path.basename(p)}](figures/{os.path.basename(p)})\n" for p in pngs))
    atomic_write_text(os.path.join(out, "results.md"), md)
    print(table)

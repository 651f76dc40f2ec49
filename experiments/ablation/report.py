"""The ablation's report: paired differences, the selection rule, diagnostics.

A pure function of the checkpoint (like `experiments.study.report`, it is left out of the
code fingerprint, so it may be re-run under newer code). Writes ``ablation.md``,
``ablation.json``, ``runs.csv``, ``phases.csv`` and ``figures/`` into the ablation's
directory. The rule (`experiments.ablation.design.RULE`) needs both envs: it is applied
when the other env's finished ablation sits beside this one
(``ablation-<other env>[-<preset>]``); rerun ``--stage report`` of the first env once the
second is done.
"""

from __future__ import annotations

import csv
import io
import json
import os

import numpy as np

from experiments.ablation.design import BASELINE, NOT_CANDIDATES, RULE, cells
from experiments.study.checkpoint import atomic_write_text
from experiments.study.report import (FAILED_AT_OR_BELOW, HORIZONS, _nanmean, _save,
                                      bootstrap_ci, diagnostics_figure, has_diagnostics,
                                      kstep_errors, mean_se)

ENVS = ("mountaincar", "acrobot")


def _mean(x, axis=-1):
    return np.mean(x, axis=axis)


def paired(a, b) -> dict:
    """``a - b`` paired over seeds: n, mean, SE, 95% bootstrap CI, |mean| > 2 SE."""
    diff = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    m, se = mean_se(diff)
    low, high = bootstrap_ci(diff, _mean)
    return {"n": int(len(diff)), "mean": m, "se": se, "ci95": [low, high],
            "exceeds_2se": bool(abs(m) > 2 * se)}


def _score(results, name):
    return np.asarray(results[name]["score"], np.float64)


def analysis(config, results: dict) -> dict:
    """Per cell: n, mean ± SE, failed fraction, last curve point. Per variant and K > 0:
    paired differences against as is (same K) and against K = 0. Per variant: the rule's
    criterion (K=16 - K=0) + (K=32 - K=0) per seed, and its paired difference to as is's."""
    env = config.env
    per_cell = {}
    for name, variant, k in cells(config):
        score = _score(results, name)
        m, se = mean_se(score)
        row = {"variant": variant, "K": k, "n": int(len(score)), "mean": m, "se": se,
               "failed_fraction": float(np.mean(score <= FAILED_AT_OR_BELOW[env]))}
        curve = np.asarray(results[name]["stats.eval_return"], np.float64)[:, -1]
        row["last_curve_point"], row["last_curve_point_se"] = mean_se(curve)
        per_cell[name] = row
    k0 = _score(results, "K=0")
    ks = config.rollout_lengths[1:]
    variants = {}
    for variant in config.variants:
        v = {"vs_as_is": {}, "vs_k0": {}}
        for k in ks:
            s = _score(results, f"{variant} K={k}")
            v["vs_k0"][f"K={k}"] = paired(s, k0)
            if variant != BASELINE:
                v["vs_as_is"][f"K={k}"] = paired(s, _score(results, f"{BASELINE} K={k}"))
        criterion = sum(_score(results, f"{variant} K={k}") - k0 for k in ks)
        base = sum(_score(results, f"{BASELINE} K={k}") - k0 for k in ks)
        m, se = mean_se(criterion)
        low, high = bootstrap_ci(criterion, _mean)
        v["criterion"] = {"mean": m, "se": se, "ci95": [low, high]}
        if variant != BASELINE:
            v["criterion_vs_as_is"] = paired(criterion, base)
        variants[variant] = v
    return {"per_cell": per_cell, "variants": variants, "diagnostics": diagnostics_table(
        config, results)}


def diagnostics_table(config, results: dict) -> dict:
    """Per cell with diagnostics, means over runs at the last phase (and the planning's
    over all decisions): terminal metrics, errors, off-space, how rollouts ended."""
    table = {}
    for name, _, k in cells(config):
        r = results[name]
        if not has_diagnostics(r):
            continue
        last = {f: float(_nanmean(np.asarray(r[f"stats.{f}"], np.float64)[:, -1]))
                for f in ("terminal_precision", "terminal_recall", "terminal_predicted_rate",
                          "terminal_true_rate", "terminal_threshold", "one_step_state_error",
                          "one_step_reward_error", "one_step_unit_circle_error",
                          "one_step_out_of_bounds")}
        kstep = _nanmean(kstep_errors(r)[:, -1, :])
        last.update({f"kstep_state_error_{h}": float(e) for h, e in zip(HORIZONS, kstep)})
        last["kstep_unit_circle_error_16"] = float(_nanmean(
            np.asarray(r["stats.kstep_unit_circle_error_16"], np.float64)[:, -1]))
        if k > 0:
            ends_t = np.asarray(r["plan.ended_terminal"], np.float64).sum()
            ends_k = np.asarray(r["plan.ended_length"], np.float64).sum()
            last["rollouts_ended_terminal_fraction"] = float(ends_t / max(ends_t + ends_k, 1))
            last["plan_unit_circle_error"] = float(_nanmean(
                np.asarray(r["plan.unit_circle_error"], np.float64).ravel()))
            last["plan_out_of_bounds"] = float(_nanmean(
                np.asarray(r["plan.out_of_bounds"], np.float64).ravel()))
        table[name] = last
    return table


def decide(criteria: dict) -> dict:
    """Apply the rule to ``{env: analysis["variants"]}`` of both envs: the chosen variant
    and why. Known termination is never a candidate."""
    envs = sorted(criteria)
    candidates = [v for v in criteria[envs[0]] if v != BASELINE and v not in NOT_CANDIDATES
                  and all(v in criteria[e] for e in envs)]
    means = {v: float(np.mean([criteria[e][v]["criterion"]["mean"] for e in envs]))
             for v in [BASELINE] + candidates}
    if not candidates:
        return {"chosen": BASELINE, "means": means, "reason": "no candidate variant"}
    best = max(candidates, key=lambda v: means[v])
    beats = [e for e in envs if criteria[e][best]["criterion_vs_as_is"]["mean"]
             > 2 * criteria[e][best]["criterion_vs_as_is"]["se"]]
    if beats:
        return {"chosen": best, "means": means, "beats_as_is_on": beats,
                "reason": f"largest mean criterion; beats as-is by more than 2 SE on "
                          f"{', '.join(beats)}"}
    return {"chosen": BASELINE, "means": means, "best_candidate": best,
            "reason": f"the best candidate ({best}) beats as-is by more than 2 SE on no env"}


def _other_dir(config, out: str) -> str:
    other = [e for e in ENVS if e != config.env][0]
    suffix = "" if config.preset == "paper" else f"-{config.preset}"
    return os.path.join(os.path.dirname(os.path.abspath(out)), f"ablation-{other}{suffix}")


def _fmt(r: dict) -> str:
    return f"{r['mean']:+.1f} ± {r['se']:.1f} [{r['ci95'][0]:+.1f}, {r['ci95'][1]:+.1f}]"


def markdown(config, stats: dict, decision: dict | None, other: str) -> str:
    """The report's text."""
    d = config.dyna
    lines = [f"# Model-fidelity ablation: {config.env}", "",
             f"Fixed K at every decision on `paper-train`, {d.total_steps} real steps, "
             f"{config.runs} runs per cell on the same seeds (root {config.seed}: no study "
             f"uses it), final greedy evaluation of {d.final_eval_episodes} episodes. "
             "K = 0 runs once (no option changes a K = 0 run's agent). Differences are "
             "paired over seeds: mean ± SE [95% bootstrap CI].", "", f"**{RULE}**", "",
             "## Scores", "",
             "| cell | n | mean ± SE | failed | last curve point |", "|---|---|---|---|---|"]
    for name, r in stats["per_cell"].items():
        lines.append(f"| {name} | {r['n']} | {r['mean']:.1f} ± {r['se']:.1f} | "
                     f"{100 * r['failed_fraction']:.0f}% | {r['last_curve_point']:.1f} ± "
                     f"{r['last_curve_point_se']:.1f} |")
    lines += ["", "## Paired differences", "",
              "| variant | K | minus as-is (same K) | minus K=0 |", "|---|---|---|---|"]
    for variant, v in stats["variants"].items():
        for key, r in v["vs_k0"].items():
            vs = v["vs_as_is"].get(key)
            lines.append(f"| {variant} | {key[2:]} | {_fmt(vs) if vs else '-'} | {_fmt(r)} |")
    lines += ["", "## The rule's criterion: (K=16 - K=0) + (K=32 - K=0)", "",
              "| variant | criterion | minus as-is's |", "|---|---|---|"]
    for variant, v in stats["variants"].items():
        vs = v.get("criterion_vs_as_is")
        lines.append(f"| {variant} | {_fmt(v['criterion'])} | {_fmt(vs) if vs else '-'} |")
    lines += ["", "## The rule applied", ""]
    if decision is None:
        lines.append(f"Pending: the other env's ablation (`{other}`) is not finished. Rerun "
                     "`--stage report` when it is.")
    else:
        means = ", ".join(f"{v} {m:+.1f}" for v, m in decision["means"].items())
        lines.append(f"Mean criterion over both envs: {means}. **Chosen: {decision['chosen']}** "
                     f"({decision['reason']}).")
    diag = stats["diagnostics"]
    if diag:
        lines += ["", "## Model diagnostics (last phase, mean over runs)", "",
                  "| cell | terminal recall | precision | predicted / true rate | one-step "
                  "error | k=16 | k=32 | unit circle (k=16) | rollouts ended by terminal |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for name, r in diag.items():
            ended = r.get("rollouts_ended_terminal_fraction")
            lines.append(
                f"| {name} | {r['terminal_recall']:.2f} | {r['terminal_precision']:.2f} | "
                f"{r['terminal_predicted_rate']:.4f} / {r['terminal_true_rate']:.4f} | "
                f"{r['one_step_state_error']:.3f} | {r['kstep_state_error_16']:.2f} | "
                f"{r['kstep_state_error_32']:.2f} | {r['kstep_unit_circle_error_16']:.3f} | "
                f"{'-' if ended is None else f'{100 * ended:.1f}%'} |")
    return "\n".join(lines) + "\n"


def figures(config, results: dict, out: str) -> list[str]:
    """The k-step error against k at the last phase (one line per variant, K = 16 or the
    first K > 0) and the terminal recall and precision per phase; plus the as-is cell's
    per-phase diagnostics figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = config.rollout_lengths[1] if len(config.rollout_lengths) > 1 else 0
    shown = [(v, f"{v} K={k}" if k else "K=0") for v in config.variants]
    shown = [(v, n) for v, n in shown if has_diagnostics(results[n])]
    if not shown:
        return []
    written = []
    fig, (left, mid, right) = plt.subplots(1, 3, figsize=(15, 4))
    for variant, name in shown:
        r = results[name]
        left.plot(HORIZONS, _nanmean(kstep_errors(r)[:, -1, :]), marker=".", label=variant)
        phases = np.arange(1, np.asarray(r["stats.terminal_recall"]).shape[1] + 1)
        mid.plot(phases, _nanmean(r["stats.terminal_recall"]), marker=".", label=variant)
        right.plot(phases, _nanmean(r["stats.terminal_precision"]), marker=".", label=variant)
    left.set(xscale="log", yscale="log", xlabel="k", ylabel="standardised state RMS error",
             title=f"k-step error, last phase (K={k} runs)")
    left.set_xticks(HORIZONS, [str(h) for h in HORIZONS])
    mid.set(xlabel="phase", ylabel="recall", ylim=(-0.02, 1.02), title="terminal recall")
    right.set(xlabel="phase", ylabel="precision", ylim=(-0.02, 1.02), title="terminal precision")
    for ax in (left, mid, right):
        ax.legend(fontsize=7)
    fig.suptitle(f"{config.env} (paper-train): model diagnostics by variant")
    written.append(_save(fig, out, "diagnostics_by_variant.png"))
    written.append(diagnostics_figure(results[shown[0][1]],
                                      f"{config.env} (paper-train): {shown[0][1]}", out,
                                      "diagnostics_as_is.png"))
    return written


def write_all(config, out: str, results: dict) -> str:
    """Write the report files into ``out``; returns the markdown."""
    stats = analysis(config, results)
    other = _other_dir(config, out)
    decision = None
    other_json = os.path.join(other, "ablation.json")
    if os.path.exists(other_json):
        with open(other_json) as f:
            other_stats = json.load(f)
        decision = decide({config.env: stats["variants"],
                           other_stats["env"]: other_stats["analysis"]["variants"]})
    pngs = figures(config, results, out)
    text = markdown(config, stats, decision, other) + "".join(
        f"\n![{os.path.basename(p)}](figures/{os.path.basename(p)})\n" for p in pngs)
    atomic_write_text(os.path.join(out, "ablation.md"), text)
    atomic_write_text(os.path.join(out, "ablation.json"), json.dumps(
        {"env": config.env, "analysis": stats, "decision": decision}, indent=1))
    rows = io.StringIO()
    w = csv.writer(rows)
    w.writerow(["cell", "run", "score"])
    for name in stats["per_cell"]:
        for i, s in enumerate(_score(results, name).tolist()):
            w.writerow([name, i, s])
    atomic_write_text(os.path.join(out, "runs.csv"), rows.getvalue())
    rows = io.StringIO()
    w = csv.writer(rows)
    names = list(stats["per_cell"])
    fields = sorted(k for k in results[names[0]] if k.startswith(("stats.", "plan.")))
    w.writerow(["cell", "run", "phase"] + fields)
    for name in names:
        cols = [np.asarray(results[name][f]) for f in fields]
        for i in range(cols[0].shape[0]):
            for p in range(cols[0].shape[1]):
                w.writerow([name, i, p + 1] + [c[i, p].item() for c in cols])
    atomic_write_text(os.path.join(out, "phases.csv"), rows.getvalue())
    return text

"""Table 1 as a picture: per env, what each approach gains over model-free K = 0.

    python -m tools.results_figure runs/acrobot-paper runs/acrobot-paper-projection \\
        runs/mountaincar-paper runs/mountaincar-paper-projection
    python -m tools.results_figure docs/results/acrobot-small --out /tmp/small.png

Reads the study directories as `tools.results_table` does (``results.json``,
``config.json``; nothing of a study is recomputed but the differences below). One panel
per env, in the order the directories first name it; per approach other than K = 0, one
marker per study (labelled with its model, `tools.results_table.model_label`): the mean
paired difference of its final scores to its own K = 0 over the common evaluation seeds,
with its 95% percentile bootstrap CI (`experiments.study.report.paired_difference`, the
numbers of the study's results.md). Beside them, the paper's Table 1 mean of the approach minus
its K = 0 mean: the paper gives no SE or CI for a difference (nor the per-run scores to
compute one), so its points carry no interval. A population study's directory
(``runs/population-<env>``) adds its META rows against its K = 0 on the same seeds: the
population (hierarchical CI over members and runs), selected and ensemble, and with
``--members`` each member. Writes one PNG (default ``docs/figures/table1.png``) and
prints its path.
"""

from __future__ import annotations

import argparse
import os
import sys

from experiments.study.report import MODEL_FREE, paired_difference, save_png
from tools.results_table import ENV_NAMES, load_study, model_label, print_result

DEFAULT_OUT = os.path.join("docs", "figures", "table1.png")


def differences(directories: list[str], members: bool = False) -> dict:
    """``{env: {"approaches": [...], "studies": [{"label", "n", "interval" (what its CIs
    resample, in words), "paired": {approach: paired_difference}}], "paper": {approach:
    mean difference} or None}}`` of the
    studies in ``directories`` (ValueError for a directory that is not a reported study
    or a study without K = 0). A population study's directory adds one series per row
    of `experiments.population.table_rows` against its K = 0 (the population's CI
    hierarchical), META only; each member too with ``members``."""
    from experiments.population import INTERVALS, is_population_study, table_rows

    out: dict = {}
    for directory in directories:
        if is_population_study(directory):
            got = table_rows(directory, MODEL_FREE, members)
            env = out.setdefault(got["env"], {"approaches": [], "studies": [],
                                              "paper": None})
            env["approaches"] += [a for a in ["META"] if a not in env["approaches"]]
            env["studies"] += [{"label": f"ours, META {row['label']}", "n": row["n"],
                                "interval": INTERVALS[row["interval"]],
                                "paired": {"META": row["against"]}} for row in got["rows"]]
            continue
        results, record = load_study(directory)
        runs = results["runs"]
        if MODEL_FREE not in runs:
            raise ValueError(f"{directory} has no {MODEL_FREE} runs to pair with")
        env = out.setdefault(results["env"], {"approaches": [], "studies": [], "paper": None})
        approaches = [a for a in runs if a != MODEL_FREE]
        env["approaches"] += [a for a in approaches if a not in env["approaches"]]
        paired = {a: paired_difference(runs[a]["score"], runs[MODEL_FREE]["score"])
                  for a in approaches}
        label = f"ours, {model_label(record['study']['dyna'])}"
        if any(study["label"] == label for study in env["studies"]):  # the same model again
            label += f" ({os.path.basename(os.path.normpath(directory))})"
        env["studies"].append({"label": label, "interval": INTERVALS["runs"],
                               "n": min(p["n"] for p in paired.values()) if paired else 0,
                               "paired": paired})
        paper = results.get("paper")
        if paper and MODEL_FREE in paper:
            env["paper"] = {a: paper[a][0] - paper[MODEL_FREE][0]
                            for a in paper if a != MODEL_FREE}
    return out


def figure(directories: list[str], out: str = DEFAULT_OUT, members: bool = False) -> str:
    """Draw `differences` of ``directories`` (see the module docstring) as a PNG at
    ``out``; returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = differences(directories, members)
    fig, axes = plt.subplots(1, len(data), figsize=(5.5 * len(data), 4.2), squeeze=False)
    markers = "osv^Dp"
    # One colour and marker per study label, the same in every panel.
    styles = {label: i for i, label in enumerate(dict.fromkeys(
        study["label"] for env in data.values() for study in env["studies"]))}
    for ax, (env_id, env) in zip(axes[0], data.items()):
        approaches = env["approaches"]
        series = len(env["studies"]) + (env["paper"] is not None)
        width = 0.6 / max(series, 1)
        for i, study in enumerate(env["studies"]):
            xs = [j + (i - (series - 1) / 2) * width for j, a in enumerate(approaches)
                  if a in study["paired"]]
            rows = [study["paired"][a] for a in approaches if a in study["paired"]]
            means = [r["mean"] for r in rows]
            errors = [[r["mean"] - r["ci95"][0] for r in rows],
                      [r["ci95"][1] - r["mean"] for r in rows]]
            style = styles[study["label"]]
            ax.errorbar(xs, means, yerr=errors, fmt=markers[style % len(markers)],
                        color=f"C{style}", capsize=3,
                        label=f"{study['label']} (n = {study['n']}): mean, "
                              f"{study['interval']}")
        if env["paper"] is not None:
            i = series - 1
            pairs = [(j + (i - (series - 1) / 2) * width, env["paper"][a])
                     for j, a in enumerate(approaches) if a in env["paper"]]
            ax.plot(*zip(*pairs), "X", color="black", markersize=7,
                    label="paper: its mean minus its K=0 mean (no CI: the paper gives none)")
        ax.axhline(0.0, color="grey", linewidth=0.8, linestyle="--")
        ax.set_xticks(range(len(approaches)), approaches)
        ax.set(title=f"{ENV_NAMES.get(env_id, env_id)}: gain over K=0",
               ylabel="final score minus K=0's (paired over seeds)")
    legend = {}  # one legend below the panels, each label once (they cover no data there)
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    labels = sorted(legend, key=lambda label: label.startswith("paper"))  # ours first
    fig.legend([legend[label] for label in labels], labels, loc="upper center", fontsize=8,
               ncol=1, bbox_to_anchor=(0.5, 0.0), frameon=False)
    fig.tight_layout()
    return save_png(fig, out)


def main(argv=None) -> int:
    """The command line: write the figure, print its path; exit status 2 on unreadable
    input."""
    ap = argparse.ArgumentParser(prog="python -m tools.results_figure",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("directories", nargs="+", help="reported study directories")
    ap.add_argument("--out", default=DEFAULT_OUT, help=f"the PNG to write ({DEFAULT_OUT})")
    ap.add_argument("--members", action="store_true",
                    help="a population study's members, one marker each, beside its rows")
    args = ap.parse_args(argv)
    return print_result(lambda: figure(args.directories, args.out, args.members))


if __name__ == "__main__":
    sys.exit(main())

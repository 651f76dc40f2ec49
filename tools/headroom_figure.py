"""The headroom studies as a picture: per env and decision, what a controller of K could
gain over the schedule by deviating at that one decision.

    python -m tools.headroom_figure runs/headroom-acrobot runs/headroom-mountaincar
    python -m tools.headroom_figure runs/headroom-mountaincar-pilot --out /tmp/pilot.png

Reads each directory's ``headroom.json`` (written by ``python -m experiments.headroom
--stage report``; nothing is recomputed). One panel per directory, decisions on the x
axis; per decision, with its 95% CI (bootstrap over runs):

- the cross-fitted oracle one-step gain: a lower bound on what a controller that sees the
  run's whole state could gain;
- the in-sample oracle gain: biased up by the replicates' noise, so its upper end bounds
  the gain from above;
- the cross-fitted feature gains: a ridge of the outcome on the meta-state x K fitted on
  other runs, with the paper's five features and with the model-error features.

A study with decisions still unfinished draws the finished ones and says so in its title.
Writes one PNG (default ``docs/figures/headroom.png``) and prints its path.
"""

from __future__ import annotations

import argparse
import os
import sys

from experiments.headroom.report import load_reported
from experiments.study.report import save_png
from tools.results_table import ENV_NAMES, print_result

DEFAULT_OUT = os.path.join("docs", "figures", "headroom.png")
# (key path in a decision's rows, label, marker): drawn left to right at each decision.
SERIES = (
    (("oracle_gain",), "oracle, cross-fitted (lower bound)", "o"),
    (("oracle_gain_in_sample",), "oracle, in sample (upper end bounds it)", "^"),
    (("feature_gain", "paper"), "features: the paper's five, cross-fitted over runs", "s"),
    (("feature_gain", "model_error"), "features: model-error set, cross-fitted over runs", "D"),
)


def _row(rows: dict, keys) -> dict | None:
    for key in keys:
        rows = rows.get(key) if isinstance(rows, dict) else None
    return rows


def figure(directories: list[str], out: str = DEFAULT_OUT) -> str:
    """Draw the gains of ``directories`` (see the module docstring) as a PNG at ``out``;
    returns its path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    studies = [(d, load_reported(d)) for d in directories]
    fig, axes = plt.subplots(1, len(studies), figsize=(5.5 * len(studies), 4.2),
                             squeeze=False)
    width = 0.7 / len(SERIES)
    for ax, (directory, reported) in zip(axes[0], studies):
        design, h = reported["design"], reported["headroom"]
        decisions = sorted(int(d) for d in reported["decisions"])
        for i, (keys, label, marker) in enumerate(SERIES):
            points = [(j + (i - (len(SERIES) - 1) / 2) * width, row)
                      for j, d in enumerate(decisions)
                      if (row := _row(reported["decisions"][str(d)], keys)) is not None]
            if not points:
                continue
            xs, rows = zip(*points)
            means = [r["mean"] for r in rows]
            errors = [[r["mean"] - r["ci95"][0] for r in rows],
                      [r["ci95"][1] - r["mean"] for r in rows]]
            ax.errorbar(xs, means, yerr=errors, fmt=marker, color=f"C{i}", capsize=3,
                        label=label)
        ax.axhline(0.0, color="grey", linewidth=0.8, linestyle="--")
        ax.set_xticks(range(len(decisions)), [str(d) for d in decisions])
        unfinished = [d for d in design["decisions"] if d not in decisions]
        title = (f"{ENV_NAMES.get(h['env'], h['env'])} ({h['split']}), schedule "
                 f"{design['schedule']}: {design['runs']} runs x {design['replicates']}")
        if unfinished:
            title += f"\n(decisions {', '.join(map(str, unfinished))} not finished)"
        ax.set(title=title, xlabel="decision (1-based: the planning after phase d)",
               ylabel="one-step gain over the schedule (points of final score)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", fontsize=8, ncol=2,
               bbox_to_anchor=(0.5, 0.0), frameon=False)
    fig.tight_layout()
    return save_png(fig, out)


def main(argv=None) -> int:
    """The command line: write the figure, print its path; exit status 2 on unreadable
    input."""
    ap = argparse.ArgumentParser(prog="python -m tools.headroom_figure",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("directories", nargs="+", help="reported headroom study directories")
    ap.add_argument("--out", default=DEFAULT_OUT, help=f"the PNG to write ({DEFAULT_OUT})")
    args = ap.parse_args(argv)
    return print_result(lambda: figure(args.directories, args.out))


if __name__ == "__main__":
    sys.exit(main())

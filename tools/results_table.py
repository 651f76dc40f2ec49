"""Table 1 of several finished studies, ours beside the paper's, as README-ready markdown.

    python -m tools.results_table runs/acrobot-paper runs/mountaincar-paper
    python -m tools.results_table docs/results/acrobot-small docs/results/mountaincar-small

Reads each study directory's ``results.json`` (written by the study's report stage) and
``config.json`` (its recorded options and commit): per env a row of ours (mean ± SE per
approach; n, real-step budget, meta-episodes, the study's commit and start date) and the
paper's row, in the order given. Prints to stdout; nothing is recomputed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

ENV_NAMES = {"mountaincar": "MountainCar", "acrobot": "Acrobot"}


def _load(directory: str) -> tuple[dict, dict]:
    paths = [os.path.join(directory, name) for name in ("results.json", "config.json")]
    for path in paths:
        if not os.path.exists(path):
            raise ValueError(f"{path} is missing: is {directory} a reported study?")
    with open(paths[0]) as f:
        results = json.load(f)
    with open(paths[1]) as f:
        record = json.load(f)
    return results, record


def table(directories: list[str]) -> str:
    """The markdown table of the studies in ``directories`` (see the module docstring)."""
    loaded = [_load(d) for d in directories]
    approaches: list[str] = []
    for results, _ in loaded:
        approaches += [a for a in results["summary"] if a not in approaches]
    lines = ["| | " + " | ".join(approaches) + " |", "|---|" + "---|" * len(approaches)]
    for results, record in loaded:
        study, env = record["study"], ENV_NAMES.get(results["env"], results["env"])
        runs = {len(v["score"]) for v in results["runs"].values()}
        commit = (record.get("git_commit") or "unknown")[:7]
        date = (record.get("created") or "?")[:10]
        ours = [("{:.1f} ± {:.1f}".format(results["summary"][a]["mean"],
                                          results["summary"][a]["se"])
                 if a in results["summary"] else "-") for a in approaches]
        label = (f"{env}, ours (n = {', '.join(map(str, sorted(runs)))}, "
                 f"{study['dyna']['total_steps'] // 1000}k steps, "
                 f"{study['meta_episodes']} meta-episodes; {commit}, started {date})")
        lines.append(f"| {label} | " + " | ".join(ours) + " |")
        if not results.get("paper"):  # an env the paper did not study
            continue
        paper = [("{} ± {}".format(*results["paper"][a]) if a in results["paper"] else "-")
                 for a in approaches]
        lines.append(f"| {env}, paper (n = 100, full protocol) | " + " | ".join(paper) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.results_table",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("directories", nargs="+", help="reported study directories")
    args = ap.parse_args(argv)
    try:
        print(table(args.directories))
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Table 1 of several finished studies, ours beside the paper's, as README-ready markdown.

    python -m tools.results_table runs/acrobot-paper runs/mountaincar-paper
    python -m tools.results_table runs/acrobot-paper runs/acrobot-paper-projection
    python -m tools.results_table docs/results/acrobot-small docs/results/mountaincar-small

Reads each study directory's ``results.json`` (written by the study's report stage) and
``config.json`` (its recorded options and commit): per env (in the order the directories
first name it) a row of ours per study, labelled with its model options (mean ± SE per
approach; n, real-step budget, meta-episodes, the study's commit and start date), then
the paper's row once. Prints to stdout; nothing is recomputed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

ENV_NAMES = {"mountaincar": "MountainCar", "acrobot": "Acrobot"}


def load_study(directory: str) -> tuple[dict, dict]:
    """``(results, record)``: a reported study's ``results.json`` and ``config.json``
    (ValueError naming the missing file if either is absent)."""
    paths = [os.path.join(directory, name) for name in ("results.json", "config.json")]
    for path in paths:
        if not os.path.exists(path):
            raise ValueError(f"{path} is missing: is {directory} a reported study?")
    with open(paths[0]) as f:
        results = json.load(f)
    with open(paths[1]) as f:
        record = json.load(f)
    return results, record


def _recorded(dyna: dict, dotted: str, default):
    """The recorded value of a dotted `DynaConfig` field (``default`` where the study
    predates the field)."""
    value = dyna
    for part in dotted.split("."):
        if not isinstance(value, dict) or part not in value:
            return default
        value = value[part]
    return value


def model_label(dyna: dict) -> str:
    """The study's model in words, from a recorded ``study.dyna`` dict: the
    `rlmeta.dyna.MODEL_VARIANTS` variant it ran (``"as-is model"``, ``"projection
    model"``, ...), or the fields set otherwise."""
    from rlmeta.dyna import MODEL_VARIANTS, DynaConfig

    default_dyna = dataclasses.asdict(DynaConfig())
    defaults = {f: _recorded(default_dyna, f, None)
                for f in {f for fields in MODEL_VARIANTS.values() for f in fields}}
    got = {f: _recorded(dyna, f, default) for f, default in defaults.items()}
    for variant, fields in MODEL_VARIANTS.items():
        if got == {**defaults, **fields}:
            return f"{variant} model"
    return "model with " + ", ".join(f"{f} = {v}" for f, v in sorted(got.items())
                                     if v != defaults[f])


def table(directories: list[str]) -> str:
    """The markdown table of the studies in ``directories`` (see the module docstring)."""
    loaded = [load_study(d) for d in directories]
    approaches: list[str] = []
    for results, _ in loaded:
        approaches += [a for a in results["summary"] if a not in approaches]
    lines = ["| | " + " | ".join(approaches) + " |", "|---|" + "---|" * len(approaches)]
    envs = list(dict.fromkeys(results["env"] for results, _ in loaded))
    for env_id in envs:
        env = ENV_NAMES.get(env_id, env_id)
        studies = [(results, record) for results, record in loaded if results["env"] == env_id]
        for results, record in studies:
            study = record["study"]
            runs = {len(v["score"]) for v in results["runs"].values()}
            commit = (record.get("git_commit") or "unknown")[:7]
            date = (record.get("created") or "?")[:10]
            ours = [("{:.1f} ± {:.1f}".format(results["summary"][a]["mean"],
                                              results["summary"][a]["se"])
                     if a in results["summary"] else "-") for a in approaches]
            label = (f"{env}, ours, {model_label(study['dyna'])} "
                     f"(n = {', '.join(map(str, sorted(runs)))}, "
                     f"{study['dyna']['total_steps'] // 1000}k steps, "
                     f"{study['meta_episodes']} meta-episodes; {commit}, started {date})")
            lines.append(f"| {label} | " + " | ".join(ours) + " |")
        paper_table = studies[0][0].get("paper")
        if not paper_table:  # an env the paper did not study
            continue
        paper = [("{} ± {}".format(*paper_table[a]) if a in paper_table else "-")
                 for a in approaches]
        lines.append(f"| {env}, paper (n = 100, full protocol) | " + " | ".join(paper) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    """The command line: print the table; exit status 2 on unreadable input."""
    ap = argparse.ArgumentParser(prog="python -m tools.results_table",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("directories", nargs="+", help="reported study directories")
    args = ap.parse_args(argv)
    return print_result(lambda: table(args.directories))


def print_result(produce) -> int:
    """Print what ``produce()`` returns: exit status 0, or 2 with the error on stderr when
    a study directory cannot be read (the tools' command lines)."""
    try:
        print(produce())
    except (ValueError, KeyError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

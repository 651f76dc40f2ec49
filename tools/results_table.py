"""Table 1 of several finished studies, ours beside the paper's, as README-ready markdown.

    python -m tools.results_table runs/acrobot-paper runs/mountaincar-paper
    python -m tools.results_table runs/acrobot-paper runs/acrobot-paper-projection
    python -m tools.results_table docs/results/acrobot-small docs/results/mountaincar-small

Reads each study directory's ``results.json`` (written by the study's report stage) and
``config.json`` (its recorded options and commit): per env (in the order the directories
first name it) a row of ours per study, labelled with its model options (mean ± SE per
approach; n, real-step budget, meta-episodes, the study's commit and start date), then
the paper's row once. A population study's directory (``runs/population-<env>``,
`experiments.population`) adds its META rows to its env: the population (mean of its
members, hierarchical 95% CI), the selected member and the ensemble, scored on the
Table 1 evaluation seeds; ``--members`` adds one row per member. Prints to stdout;
nothing is recomputed but a population's bootstrap.

    python -m tools.results_table runs/acrobot-paper-projection runs/population-acrobot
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


def population_lines(directory: str, approaches: list[str], members: bool = False
                     ) -> tuple[str, list[str]]:
    """``(env, rows)``: a population study's META rows (`experiments.population.table_rows`:
    the population with its hierarchical 95% CI, selected, ensemble; each member with
    ``members``) as table rows, the META column filled, the others ``-``."""
    from experiments.population import BEST_SCHEDULE, INTERVALS, table_rows

    with open(os.path.join(directory, "config.json")) as f:
        env_id = json.load(f)["population"]["env"]
    got = table_rows(directory, BEST_SCHEDULE[env_id], members)
    record, env = got["record"], ENV_NAMES.get(env_id, env_id)
    info = (f"{record['population']['meta_episodes']} meta-episodes each; "
            f"{(record.get('git_commit') or 'unknown')[:7]}, started "
            f"{(record.get('created') or '?')[:10]}")
    lines = []
    for row in got["rows"]:
        score = row["score"]
        # a population's cell is its hierarchical CI, the others mean ± se over runs
        hierarchical = row["interval"] == "hierarchical"
        cell = (f"{score['mean']:.1f} [{score['ci95'][0]:.1f}, {score['ci95'][1]:.1f}]"
                if hierarchical else f"{score['mean']:.1f} ± {score['se']:.1f}")
        cells = [cell if a == "META" else "-" for a in approaches]
        kind = f"{INTERVALS[row['interval']]}; " if hierarchical else ""
        lines.append(f"| {env}, ours, META {row['label']} (n = {row['n']}, {kind}{info}) | "
                     + " | ".join(cells) + " |")
    return env_id, lines


def table(directories: list[str], members: bool = False) -> str:
    """The markdown table of the studies in ``directories`` (see the module docstring);
    a population study's directory (`experiments.population`) adds its META rows after
    its env's studies (each member too with ``members``)."""
    from experiments.population import is_population_study

    populations = [d for d in directories if is_population_study(d)]
    loaded = [load_study(d) for d in directories if d not in populations]
    approaches: list[str] = []
    for results, _ in loaded:
        approaches += [a for a in results["summary"] if a not in approaches]
    if populations and "META" not in approaches:
        approaches.append("META")
    extra: dict[str, list[str]] = {}
    for directory in populations:
        env_id, lines = population_lines(directory, approaches, members)
        extra.setdefault(env_id, []).extend(lines)
    lines = ["| | " + " | ".join(approaches) + " |", "|---|" + "---|" * len(approaches)]
    envs = list(dict.fromkeys([results["env"] for results, _ in loaded] + list(extra)))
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
        lines += extra.get(env_id, [])
        paper_table = studies[0][0].get("paper") if studies else None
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
    ap.add_argument("directories", nargs="+", help="reported study directories (a "
                    "population study's too: runs/population-<env>)")
    ap.add_argument("--members", action="store_true",
                    help="a population study's members, one row each, beside its rows")
    args = ap.parse_args(argv)
    return print_result(lambda: table(args.directories, args.members))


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

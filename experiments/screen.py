"""The metareasoner screen: which of the options beyond the paper makes META
learn on its training env and carry over to envs it did not train on?

    python -m experiments.screen --env acrobot            # every stage, resumable
    python -m experiments.screen --env acrobot --stage report
    python -m experiments.screen --env acrobot --stage status     # how far (read-only)
    python -m experiments.screen --env mountaincar --dry-run   # print the commands
    python -m experiments.screen --env acrobot --runs-dir /work/main/runs  # from a worktree

The design and the selection rule (`RULE`) are fixed here, before the first cell runs,
and recorded in ``runs/screen-<env>/config.json`` when the screen starts. One factor at a
time, then the combination of those that help, each a reduced meta-training
(`META_EPISODES` meta-episodes at the paper's B = 10, meta-training seed `TRAIN_SEED` in
every cell, so that meta-episode i of every cell trains on the same inner seed):

- ``base``: the paper's metareasoner (the ``paper`` preset, no option);
- ``exploring-starts``: ``--meta.exploring-starts``;
- ``domain-randomisation``: ``--meta.domain-randomisation``;
- ``model-error``: ``--meta.model-error-features``;
- ``combination``: the options of every single-factor cell that helps (`RULE`), when at
  least two help.

Each cell is a study directory ``runs/screen-<env>/<cell>`` made by ``python -m
experiments.run ... --approaches META --stage train`` (never evaluated on
``paper-test``). Its greedy META is then scored by `tools.meta_probe` twice:

- on ``paper-train``, 32 seeds no study uses (`experiments.probe.PROBE_SEED`), beside
  random meta-actions and the schedules: the rows join the probe of the paper studies
  (``runs/probe-<env>-paper-train``), so every row there is paired;
- on the validation envs: 32 runs (run seeds `experiments.probe.VALIDATION_SEED`), run
  i on its own env params drawn from the env's domain-randomisation distribution about
  ``paper-train`` (`rlmeta.envs.randomisation`; params seed
  `experiments.probe.VALIDATION_PARAMS_SEED`), beside the paper study's META (the
  ``paper`` preset's 2000 meta-episodes, ``runs/<env>-paper-projection``), random
  meta-actions and the schedules (``runs/screen-<env>/validation``).

``screen.md`` and ``screen.json`` hold the rule, the validation envs, every cell's
numbers and the rule's verdict; the winner's full study is then run by hand from a
pinned worktree (docs/studies.md), with the command the report prints.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from experiments import probe
from experiments.study.cli import run_command, shown
from experiments.probe import RANDOM, SCHEDULES

META_EPISODES = 500
TRAIN_SEED = 1  # meta-training seed of every cell (the paper studies use 0)
CELLS = {
    "base": [],
    "exploring-starts": ["--meta.exploring-starts"],
    "domain-randomisation": ["--meta.domain-randomisation"],
    "model-error": ["--meta.model-error-features"],
}
FACTORS = ("exploring-starts", "domain-randomisation", "model-error")
COMBINATION = "combination"

RULE = (
    "Selection rule (fixed before the first cell runs; per env). "
    "P = paper-train, 32 probe seeds; V = the validation envs, 32 runs each on its own "
    "params drawn from the randomisation distribution; all differences paired over runs. "
    "A cell LEARNED if its greedy META minus RANDOM on P has a 95% bootstrap CI above 0. "
    "A factor HELPS if its single-factor cell's META minus the base cell's META on V has "
    "a positive mean. If two or more factors help, a combination cell with all of them is "
    "trained the same way. A cell CARRIES OVER if on V its META minus the paper study's "
    "META (2000 meta-episodes) and its META minus the best schedule on V (the highest "
    "mean of K=0, K=16, K=32, DEC, INC, INC-DEC) both have a positive mean. "
    "The winner is, among the non-base cells that learned and carry over, the one with "
    "the highest mean on V; if there is none, the verdict is 'none' (the finding), and "
    "the paper's metareasoner stays the only one. The winner is then trained at 2000 "
    "meta-episodes (seed 0, as the paper study) and scored on paper-test with the paper "
    "study's evaluation seeds; paper-test is used for nothing before that."
)


RUNS = "runs"  # where the screen's directories live (--runs-dir)


def screen_dir(env: str, runs: str = RUNS) -> str:
    """``<runs>/screen-<env>``."""
    return os.path.join(runs, f"screen-{env}")


def paper_study(env: str, runs: str = RUNS) -> str:
    """The paper preset's study of ``env`` (its META is the screen's reference)."""
    return os.path.join(runs, f"{env}-paper-projection")


def train_probe_dir(env: str, runs: str = RUNS) -> str:
    """The probe on paper-train that the screen's cells join (``<runs>/probe-<env>-
    paper-train``, the paper studies' probe)."""
    return os.path.join(runs, f"probe-{env}-paper-train")


def validation_probe_dir(env: str, runs: str = RUNS) -> str:
    """The probe of the cells (and the paper study's META) on the validation envs
    (``<runs>/screen-<env>/validation``)."""
    return os.path.join(screen_dir(env, runs), "validation")


def paper_row(env: str) -> str:
    """The paper study's META row in the probes (``META <env>-paper-projection``)."""
    return f"META {os.path.basename(paper_study(env))}"


def train_command(env: str, cell: str, options: list[str], runs: str = RUNS) -> list[str]:
    """The meta-training of one cell (``python -m experiments.run ...``)."""
    return [sys.executable, "-m", "experiments.run", "--env", env, "--approaches", "META",
            "--stage", "train", "--meta-episodes", str(META_EPISODES),
            "--seed", str(TRAIN_SEED), "--out", os.path.join(screen_dir(env, runs), cell),
            "--no-progress", *options]


def probe_commands(env: str, cells: list[str], runs: str = RUNS) -> list[list[str]]:
    """The two probes that score ``cells``: on paper-train, and on the validation envs
    (with the paper study's META)."""
    dirs = [os.path.join(screen_dir(env, runs), c) for c in cells]
    command = [sys.executable, "-m", "tools.meta_probe"]
    return [
        [*command, *dirs, "--env-preset", "paper-train", "--no-progress",
         "--out", train_probe_dir(env, runs)],
        [*command, paper_study(env, runs), *dirs, "--env-preset", "paper-train",
         "--randomised", "--seed", str(probe.VALIDATION_SEED),
         "--params-seed", str(probe.VALIDATION_PARAMS_SEED), "--no-progress",
         "--out", validation_probe_dir(env, runs)],
    ]


def winner_dir(env: str, cell: str, runs: str = RUNS) -> str:
    """The winner's full study: ``<runs>/<env>-meta-<cell>``."""
    return os.path.join(runs, f"{env}-meta-{cell}")


def cell_options(cell: str, helping: list[str] | None) -> list[str]:
    """The study options of ``cell`` (the combination's from the ``helping`` factors)."""
    return combination_options(helping or []) if cell == COMBINATION else CELLS[cell]


def winner_commands(env: str, cell: str, helping: list[str] | None,
                    runs: str = RUNS) -> list[list[str]]:
    """The winner's study at the paper's scale, and its report against the paper study.

    Only META is computed: 2000 meta-episodes at meta-training seed 0 (the paper study's),
    then scored with the paper study's evaluation seeds (seed 0, its 100 runs in batches
    of 50: every default), so that the paper study's heuristic rows are the very runs
    this study would compute; ``--compare-to`` then pairs the new META with each of them
    (`experiments.study.report.meta_against_before`). Run from a worktree pinned at one
    commit, ``runs`` the main checkout's (docs/studies.md)."""
    study = [sys.executable, "-m", "experiments.run", "--env", env, "--approaches", "META",
             *cell_options(cell, helping), "--out", winner_dir(env, cell, runs)]
    return [[*study, "--no-progress"],
            [*study, "--stage", "report", "--compare-to", paper_study(env, runs)]]


def prepare(env: str, runs: str = RUNS) -> dict:
    """Record the screen in ``<runs>/screen-<env>/config.json`` (the rule, cells, seeds,
    validation envs) if new; the record."""
    from experiments.study import checkpoint
    from experiments.study.resume import git_commit, utc_now
    from rlmeta.envs import make
    from rlmeta.envs.randomisation import ranges

    path = os.path.join(screen_dir(env, runs), "config.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    _, params = make(env, "paper-train")
    record = {
        "screen": {"env": env, "meta_episodes": META_EPISODES, "train_seed": TRAIN_SEED,
                   "cells": CELLS, "factors": list(FACTORS)},
        "rule": RULE,
        "validation_envs": {"base": "paper-train", "ranges": ranges(env, params),
                            "params_seed": probe.VALIDATION_PARAMS_SEED,
                            "run_seed": probe.VALIDATION_SEED, "runs": 32},
        "probe_seed": probe.PROBE_SEED,
        "git_commit": git_commit(), "created": utc_now(),
    }
    os.makedirs(screen_dir(env, runs), exist_ok=True)
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    return record


def _scores(probe_dir: str) -> dict:
    """``{row: [runs] scores}`` of a probe's finished rows (empty without one)."""
    reported = probe.load_report(probe_dir)
    return reported[0] if reported else {}


def current_verdict(env: str, runs: str = RUNS) -> dict:
    """`verdict` on the probes' finished rows as they are now."""
    return verdict(env, _scores(train_probe_dir(env, runs)),
                   _scores(validation_probe_dir(env, runs)))


def verdict(env: str, train_scores: dict, validation_scores: dict) -> dict:
    """Apply `RULE` to the probes' scores: per cell whether it learned, helps, carries
    over, with the paired differences; the combination's factors; the winner (or
    "none", or None while cells are missing)."""
    from experiments.study.report import mean_se, paired_difference

    paper = paper_row(env)
    schedules = [s for s in SCHEDULES if s in validation_scores]
    best = (max(schedules, key=lambda s: validation_scores[s].mean())
            if len(schedules) == len(SCHEDULES) else None)
    cells, missing = {}, []
    for cell in [*CELLS, COMBINATION]:
        row = f"META {cell}"
        if row not in train_scores or row not in validation_scores or RANDOM not in \
                train_scores or paper not in validation_scores or best is None:
            missing.append(cell)
            continue
        learned = paired_difference(train_scores[row], train_scores[RANDOM])
        v = validation_scores[row]
        vs_paper = paired_difference(v, validation_scores[paper])
        vs_best = paired_difference(v, validation_scores[best])
        cells[cell] = {"validation": mean_se(v), "minus_random_on_train": learned,
                       "learned": learned["ci95"][0] > 0,
                       "minus_paper_meta_on_validation": vs_paper,
                       "minus_best_schedule_on_validation": vs_best,
                       "carries_over": vs_paper["mean"] > 0 and vs_best["mean"] > 0}
    for factor in FACTORS:
        if factor in cells and "base" in cells:
            d = paired_difference(validation_scores[f"META {factor}"],
                                  validation_scores["META base"])
            cells[factor]["minus_base_on_validation"] = d
            cells[factor]["helps"] = d["mean"] > 0
    singles_done = all(c in cells for c in ("base", *FACTORS))
    helping = [f for f in FACTORS if singles_done and cells[f]["helps"]]
    needs_combination = singles_done and len(helping) >= 2
    done = singles_done and (not needs_combination or COMBINATION in cells)
    winner = None
    if done:
        candidates = [c for c in cells if c != "base" and (c != COMBINATION or
                                                           needs_combination)
                      and cells[c]["learned"] and cells[c]["carries_over"]]
        winner = (max(candidates, key=lambda c: cells[c]["validation"][0])
                  if candidates else "none")
    return {"cells": cells, "missing": missing, "best_schedule_on_validation": best,
            "helping_factors": helping if singles_done else None,
            "needs_combination": needs_combination, "winner": winner}


def combination_options(helping: list[str]) -> list[str]:
    """The options of the combination cell: every helping factor's."""
    return [arg for factor in helping for arg in CELLS[factor]]


def report(env: str, runs: str = RUNS) -> str:
    """screen.md / screen.json from the probes; the markdown."""
    from experiments.study import checkpoint

    record = prepare(env, runs)
    result = current_verdict(env, runs)
    fmt = lambda d: f"{d['mean']:+.1f} ± {d['se']:.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}]"
    ranges = record["validation_envs"]["ranges"]
    lines = [f"# Metareasoner screen: {env}", "", f"Started {record['created']} at commit "
             f"{record['git_commit']}. The rule, as recorded then:", "", f"> {RULE}", "",
             "Validation envs: paper-train with each run's "
             + ", ".join(f"{k} ~ U[{lo:.4g}, {hi:.4g})" for k, (lo, hi) in ranges.items())
             + f" (params seed {record['validation_envs']['params_seed']}, run seed "
             f"{record['validation_envs']['run_seed']}, 32 runs; `rlmeta.envs.randomisation`).",
             "", f"Cells: {META_EPISODES} meta-episodes each at B = 10, meta-training seed "
             f"{TRAIN_SEED}. Best schedule on V: {result['best_schedule_on_validation']}.", "",
             "| cell | META - RANDOM on paper-train | learned | V score | "
             "- base on V | - paper META on V | - best schedule on V | carries over |",
             "|---|---|---|---|---|---|---|---|"]
    for cell, c in result["cells"].items():
        base = fmt(c["minus_base_on_validation"]) if "minus_base_on_validation" in c else ""
        lines.append(f"| {cell} | {fmt(c['minus_random_on_train'])} | "
                     f"{'yes' if c['learned'] else 'no'} | {c['validation'][0]:.1f} ± "
                     f"{c['validation'][1]:.1f} | {base} | "
                     f"{fmt(c['minus_paper_meta_on_validation'])} | "
                     f"{fmt(c['minus_best_schedule_on_validation'])} | "
                     f"{'yes' if c['carries_over'] else 'no'} |")
    lines += ["", f"Cells not scored yet: {', '.join(result['missing']) or 'none'}.",
              f"Factors that help: {result['helping_factors']}.",
              f"Winner: {result['winner'] if result['winner'] else 'not decided yet'}."]
    if result["winner"] not in (None, "none"):
        lines += ["", "The winner's study (2000 meta-episodes, META only, the paper study's "
                  "evaluation seeds), from a worktree pinned at one commit, then its report "
                  "against the paper study:", "", "```bash",
                  *map(shown, winner_commands(env, result["winner"],
                                               result["helping_factors"], runs)), "```"]
    text = "\n".join(lines) + "\n"
    checkpoint.atomic_write_text(os.path.join(screen_dir(env, runs), "screen.md"), text)
    checkpoint.atomic_write_text(os.path.join(screen_dir(env, runs), "screen.json"),
                                 json.dumps({**record, "verdict": result}, indent=2))
    return text


def status(env: str, runs: str = RUNS) -> str:
    """How far the screen is, read-only (safe while it runs; nothing is written): when it
    started, each cell's meta-training (`experiments.study.stages.status`), each probe's
    rows finished, and the rule's verdict on the rows as they are."""
    from experiments.study import checkpoint
    from experiments.study.stages import status as study_status

    path = os.path.join(screen_dir(env, runs), "config.json")
    if not os.path.exists(path):
        return f"{screen_dir(env, runs)}: not started (no config.json)"
    with open(path) as f:
        record = json.load(f)
    lines = [f"{screen_dir(env, runs)}: {env} screen, started {record['created']} at commit "
             f"{record['git_commit']}"]
    for cell in [*CELLS, COMBINATION]:
        directory = os.path.join(screen_dir(env, runs), cell)
        if not os.path.exists(os.path.join(directory, "config.json")):
            lines.append(f"cell {cell}: not started" + (
                " (trained only if two or more factors help)" if cell == COMBINATION else ""))
            continue
        # The cells are meta-trained only: their evaluate and report lines say nothing.
        train = [line for line in study_status(directory).splitlines()[1:]
                 if not line.startswith(("evaluate ", "report:"))]
        lines += [f"cell {cell}: {train[0]}", *train[1:]]
    trained = list(CELLS) + (
        [COMBINATION] if os.path.exists(os.path.join(screen_dir(env, runs), COMBINATION))
        else [])
    cells = [f"META {c}" for c in trained]
    paper = paper_row(env)
    for name, directory, expected in (
            ("paper-train", train_probe_dir(env, runs), cells),
            ("validation envs", validation_probe_dir(env, runs),
             [paper, RANDOM, *SCHEDULES, *cells])):
        checkpoint_path = os.path.join(directory, probe.CKPT)
        results, runs_per_row = {}, None
        if checkpoint.exists(checkpoint_path):
            results = dict(checkpoint.load(checkpoint_path, readonly=True)["results"])
            with open(os.path.join(directory, "config.json")) as f:
                runs_per_row = json.load(f)["probe"]["runs"]
        count = lambda row: len(np.asarray(dict(results.get(row, {})).get("score", [])))
        done = [row for row in expected if runs_per_row and count(row) == runs_per_row]
        left = [row for row in expected if row not in done]
        lines.append(f"probe on {name} ({directory}): {len(done)}/{len(expected)} of the "
                     "screen's rows" + (f"; left: {', '.join(left)}" if left else ""))
    verdict = current_verdict(env, runs)
    lines.append("verdict: " + (f"winner {verdict['winner']}" if verdict["winner"]
                                else "not decided yet") + f" (cells scored: "
                 f"{', '.join(verdict['cells']) or 'none'})")
    return "\n".join(lines)


def main(argv=None) -> int:
    """The CLI: record the screen, train and score the single-factor cells, then the
    combination if the rule asks for it, and report."""
    from experiments.study.cli import orchestrator_main

    def stages(args):
        env, runs = args.env, args.runs_dir
        if not args.dry_run:
            prepare(env, runs)
        if args.stage == "all":
            for cell, options in CELLS.items():
                run_command(train_command(env, cell, options, runs), args.dry_run)
            for command in probe_commands(env, list(CELLS), runs):
                run_command(command, args.dry_run)
            if not args.dry_run:
                result = current_verdict(env, runs)
                if result["needs_combination"]:
                    run_command(train_command(
                        env, COMBINATION, combination_options(result["helping_factors"]),
                        runs), False)
                    for command in probe_commands(env, [*CELLS, COMBINATION], runs):
                        run_command(command, False)
        if not args.dry_run:
            print(report(env, runs), end="")

    return orchestrator_main("python -m experiments.screen", __doc__, "screen.md", argv,
                             status, stages)


if __name__ == "__main__":
    sys.exit(main())

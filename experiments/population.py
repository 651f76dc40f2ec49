"""A population of metareasoners: the meta-training seed counted in every META
number, and Table 1 asked again.

    python -m experiments.population --env acrobot --dry-run       # the commands, in order
    python -m experiments.population --env acrobot --stage report  # results.md from the probes
    python -m experiments.population --env acrobot --stage status  # how far (read-only)

The design and the rule (`RULE`) are fixed here, and recorded in
``runs/population-<env>/config.json`` by `prepare`, before any member is scored on
``paper-test``. Per env, S = 5 metareasoners of the paper's configuration (the ``paper``
preset), each meta-trained for `META_EPISODES` meta-episodes at B = 10 on
``paper-train``, at meta-training seeds 1-5 (`MEMBERS`):

- seeds 1 and 2 are the screen's base cells (``runs/screen-<env>/base``, ``base-seed2``:
  the same code, `rlmeta/` unchanged since, and config);
- seeds 3-5 are one population training (``--meta.population 3 --seed 3``, one program;
  member s equals the lone training of seed s bit for bit on one CPU kind,
  tests/test_population.py).

Every member, and their ensemble (greedy on the mean of the five members' Q-values),
is scored greedily from K = 0 by the probe (`experiments.probe`), in three probes:

- P: ``paper-train``, the probe's 32 seeds (``runs/probe-<env>-paper-train``, beside the
  rows already there: RANDOM, the schedules, the paper study's META, the screen's cells);
- V: the screen's 32 validation envs and seeds (``runs/screen-<env>/validation``);
- T: ``paper-test`` with the Table 1 studies' evaluation seeds (seed 0 + 1_000_003,
  batches of 50, n = 100), paired with the paper-projection study's schedule rows, which
  are reused, not recomputed (``runs/population-<env>/paper-test``).

``results.md`` / ``results.json`` (`report`) hold the member rows, the population row
with its hierarchical CI and the members' spread, and the selected and ensemble rows,
each against the best schedule.

A second arm, ``--arm direct`` (`DIRECT`, its rule `DIRECT_RULE`): the same design with
one meta-action per K of the UP ladder (``--meta.rollout-length-actions direct``), S = 3
members (seeds 1-3, one training, ``runs/population-<env>-direct/members-1-3``), its own
P, V and T probes in ``runs/population-<env>-direct/``, and every row also against the
paper-action members of the same seeds, paired run by run on T.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import numpy as np

from experiments import probe
from experiments.probe import SCHEDULES

META_EPISODES = 500
MEMBERS = {  # directory under runs/ -> the meta-training seeds of its metareasoners
    "screen-{env}/base": (1,),
    "screen-{env}/base-seed2": (2,),
    "population-{env}/members-3-5": (3, 4, 5),
}
TRAINED_HERE = "population-{env}/members-3-5"  # the one training this study runs
ENSEMBLE = "population-ensemble"  # the ensemble's row in the probes: META <name>
# The best schedule on paper-test, named before any member is scored there: the schedule
# with the highest mean in the committed Table 1 row of runs/<env>-paper-projection.
BEST_SCHEDULE = {"acrobot": "INC-DEC", "mountaincar": "K=32"}
RESAMPLES = 10_000

RULE = (
    "Population rule (fixed before any member is scored on paper-test; per env). "
    "Members: S = 5 metareasoners of the paper's configuration, each meta-trained for 500 "
    "meta-episodes at B = 10 on paper-train, meta-training seeds 1-5 (seeds 1 and 2: the "
    "screen's base cells; 3-5: one population training). P = paper-train, the probe's 32 "
    "seeds; V = the screen's 32 validation envs and seeds; T = paper-test with the Table 1 "
    "studies' evaluation seeds, n = 100, paired with the paper-projection study's schedule "
    "rows. Every member, and their ensemble, is scored greedily from K = 0 on P, V and T. "
    "Three rows on T: POPULATION, the mean over members of each member's mean score, with "
    "a 95% CI from a hierarchical bootstrap (resample members, then runs within each "
    "member; 10000 resamples) and the members' spread beside it (SD, min, max of their "
    "means); SELECTED, the member with the highest mean score on V (ties: the lowest "
    "seed), chosen from V alone; ENSEMBLE, one metareasoner greedy on the mean of the five "
    "members' Q-values. For each row, its difference to the best schedule on T, which is "
    "named now from the committed Table 1 rows (Acrobot INC-DEC, MountainCar K=32), paired "
    "run by run: POPULATION's CI by the hierarchical bootstrap of the paired differences, "
    "SELECTED's and ENSEMBLE's by the paired bootstrap over the 100 runs. A row BEATS the "
    "best schedule if that CI lies above 0, LOSES to it if below 0, and is within noise "
    "otherwise. The paper study's single META (2000 meta-episodes, seed 0) is placed "
    "within the members' spread on T by its mean. A second arm, if compute is left after "
    "both envs: the same five seeds with domain-randomised meta-training, by this rule."
)

DIRECT_RULE = (
    "Direct-K population rule (fixed before any member is scored on paper-test; "
    "MountainCar first; Acrobot only where its headroom study finds a one-step gain, "
    "oracle or features, whose CI lies above 0 at some decision on paper-train). Members: "
    "S = 3 metareasoners of the paper's configuration except the action space, one "
    "meta-action per K of the UP ladder (--meta.rollout-length-actions direct), each "
    "meta-trained for 500 meta-episodes at B = 10 on paper-train, meta-training seeds 1-3 "
    "(one population training). P = paper-train, the probe's 32 seeds; T = paper-test "
    "with the Table 1 studies' evaluation seeds, n = 100, paired with the paper-projection "
    "study's schedule rows and with the paper-action population's rows on T; V = the "
    "screen's 32 validation envs and seeds, scored last, if compute allows. Every member, "
    "and their ensemble, is scored greedily from K = 0. Rows on T as in the population "
    "rule: POPULATION (hierarchical CI, 10000 resamples), SELECTED (only once V is "
    "scored) and ENSEMBLE; each against the best schedule on T (Acrobot INC-DEC, "
    "MountainCar K=32), and each against the paper-action population's members of the "
    "same seeds (1-3), paired run by run: member s minus paper-action member s; "
    "POPULATION by the hierarchical bootstrap of those per-seed paired differences; "
    "SELECTED minus the paper-action member of its seed; ENSEMBLE minus the mean of the "
    "paper-action members 1-3, run by run. A row BEATS its comparison if the CI lies "
    "above 0, LOSES to it if below 0, and is within noise otherwise.")


@dataclasses.dataclass(frozen=True)
class Arm:
    """One population design: its members (study directories under the runs directory,
    ``{env}`` filled in, with their meta-training seeds), the trainings it runs itself,
    their meta options, the ensemble's row name, the rule, where its probes go and the
    arm its rows are paired with by seed."""

    name: str
    directory: str  # the rule's record, T's probe (and the arm's own P and V), the report
    members: tuple[tuple[str, tuple[int, ...]], ...]
    trained_here: tuple[str, ...]
    meta_options: tuple[str, ...] = ()
    ensemble: str = ENSEMBLE
    rule: str = RULE
    own_home_probes: bool = False  # P and V in `directory` (else the screen's shared ones)
    paired_with: str | None = None  # the arm whose same-seed members each row is paired with


PAPER = Arm("paper", "population-{env}", tuple(MEMBERS.items()), (TRAINED_HERE,))
DIRECT = Arm("direct", "population-{env}-direct",
             (("population-{env}-direct/members-1-3", (1, 2, 3)),),
             ("population-{env}-direct/members-1-3",),
             meta_options=("--meta.rollout-length-actions", "direct"),
             ensemble="direct-population-ensemble", rule=DIRECT_RULE,
             own_home_probes=True, paired_with="paper")
ARMS = {arm.name: arm for arm in (PAPER, DIRECT)}

RUNS = "runs"


def population_dir(env: str, runs: str = RUNS, arm: Arm = PAPER) -> str:
    """``<runs>/population-<env>`` (the arm's directory): the rule's record, the
    paper-test probe, the report."""
    return os.path.join(runs, arm.directory.format(env=env))


def member_dirs(env: str, runs: str = RUNS, arm: Arm = PAPER) -> list[str]:
    """The study directories of the members, in seed order."""
    return [os.path.join(runs, d.format(env=env)) for d, _ in arm.members]


def member_rows(env: str, arm: Arm = PAPER) -> dict[int, str]:
    """``{seed: probe row}`` of every member (a population member's row names its seed)."""
    from experiments.study.stages import member_name

    rows = {}
    for directory, seeds in arm.members:
        name = os.path.basename(directory.format(env=env))
        for seed in seeds:
            rows[seed] = f"META {name}/{member_name(seed)}" if len(seeds) > 1 \
                else f"META {name}"
    return rows


def test_probe_dir(env: str, runs: str = RUNS, arm: Arm = PAPER) -> str:
    """T's probe: ``<runs>/population-<env>/paper-test``."""
    return os.path.join(population_dir(env, runs, arm), "paper-test")


def home_probe_dirs(env: str, runs: str = RUNS, arm: Arm = PAPER) -> tuple[str, str]:
    """P's and V's probes: the screen's shared ones (``probe-<env>-paper-train``,
    ``screen-<env>/validation``), or the arm's own under its directory."""
    from experiments.screen import train_probe_dir, validation_probe_dir

    if arm.own_home_probes:
        return (os.path.join(population_dir(env, runs, arm), "paper-train"),
                os.path.join(population_dir(env, runs, arm), "validation"))
    return train_probe_dir(env, runs), validation_probe_dir(env, runs)


def train_commands(env: str, runs: str = RUNS, arm: Arm = PAPER) -> list[list[str]]:
    """The arm's own population trainings (the screen's base cell's command, with
    ``--meta.population S --seed <first>`` and the arm's meta options)."""
    seeds = dict(arm.members)
    return [[sys.executable, "-m", "experiments.run", "--env", env, "--approaches", "META",
             "--stage", "train", "--meta-episodes", str(META_EPISODES),
             "--seed", str(seeds[d][0]), "--meta.population", str(len(seeds[d])),
             *arm.meta_options, "--out", os.path.join(runs, d.format(env=env)),
             "--no-progress"] for d in arm.trained_here]


def train_command(env: str, runs: str = RUNS) -> list[str]:
    """The paper arm's population training of seeds 3-5."""
    return train_commands(env, runs)[0]


def probe_commands(env: str, runs: str = RUNS, arm: Arm = PAPER) -> list[list[str]]:
    """The three probes of every member and their ensemble: P, V, T (the paper arm);
    P, T, V (an arm whose V is scored last, if compute allows)."""
    from experiments.screen import paper_study
    from experiments.study.stages import EVAL_SEED_OFFSET

    members = member_dirs(env, runs, arm)
    train_dir, validation_dir = home_probe_dirs(env, runs, arm)
    common = [sys.executable, "-m", "tools.meta_probe", *members,
              "--ensemble", arm.ensemble, *members, "--no-progress"]
    p = [*common, "--env-preset", "paper-train", "--out", train_dir]
    v = [*common, "--env-preset", "paper-train", "--randomised",
         "--seed", str(probe.VALIDATION_SEED), "--params-seed",
         str(probe.VALIDATION_PARAMS_SEED), "--out", validation_dir]
    t = [*common, "--env-preset", "paper-test", "--seed", str(0 + EVAL_SEED_OFFSET),
         "--batch-size", "50", "--runs", "100", "--baselines", *SCHEDULES,
         "--reuse-rows", paper_study(env, runs), "--out", test_probe_dir(env, runs, arm)]
    return [p, t, v] if arm.own_home_probes else [p, v, t]


def prepare(env: str, runs: str = RUNS, arm: Arm = PAPER) -> dict:
    """Record the population study in ``<runs>/population-<env>/config.json`` (the rule,
    the members, the probes, the best schedule) if new; the record."""
    from experiments.study import checkpoint
    from experiments.study.resume import git_commit, utc_now

    path = os.path.join(population_dir(env, runs, arm), "config.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    arm_fields = {} if arm is PAPER else {
        "arm": arm.name, "meta_options": list(arm.meta_options),
        "paired_with": arm.paired_with}
    record = {
        "population": {"env": env, "meta_episodes": META_EPISODES,
                       "members": {d.format(env=env): list(s) for d, s in arm.members},
                       "ensemble_row": f"META {arm.ensemble}",
                       "best_schedule_on_paper_test": BEST_SCHEDULE[env],
                       "resamples": RESAMPLES, **arm_fields},
        "rule": arm.rule,
        "commands": [" ".join(c[1:]) for c in [*train_commands(env, runs, arm),
                                                *probe_commands(env, runs, arm)]],
        "git_commit": git_commit(), "created": utc_now(),
    }
    os.makedirs(population_dir(env, runs, arm), exist_ok=True)
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    return record


def _verdict(ci) -> str:
    """A row's verdict by its CI against 0 (the rules' BEATS / within noise / LOSES)."""
    return "beats" if ci[0] > 0 else "loses" if ci[1] < 0 else "within noise"


def selected_member(env: str, validation_scores: dict, arm: Arm = PAPER) -> int | None:
    """SELECTED: the seed of the member with the highest mean on V (ties: the lowest
    seed); None while a member's V row is missing."""
    rows = member_rows(env, arm)
    if not all(row in validation_scores for row in rows.values()):
        return None
    return max(sorted(rows), key=lambda s: (validation_scores[rows[s]].mean(), -s))


def summary(env: str, test_scores: dict, validation_scores: dict,
            train_scores: dict | None = None, arm: Arm = PAPER,
            paired_scores: dict | None = None) -> dict:
    """The rule applied to T's scores (and V's for the selection): every member's row,
    POPULATION, SELECTED and ENSEMBLE, each with its difference to the best schedule and
    the verdict; None for what is not scored yet. Each member's and the ensemble's mean
    on P and V ride along (``home``: {"P", "V"}, None where not scored), as context:
    the rule judges on T alone. An arm paired with another (``arm.paired_with``) adds
    ``versus``: each row against that arm's members of the same seeds on T
    (``paired_scores``, that arm's T scores), as its rule says."""
    from experiments.study.report import (hierarchical_bootstrap, mean_se, member_effect,
                                          members_t_interval, paired_difference)

    rows, best = member_rows(env, arm), BEST_SCHEDULE[env]
    baseline = test_scores.get(best)
    out = {"best_schedule": best, "members": {}, "population": None, "selected": None,
           "ensemble": None}
    if baseline is None:
        return out
    train_scores = train_scores or {}
    home = lambda row: {name: mean_se(scores[row]) if row in scores else None
                        for name, scores in (("P", train_scores), ("V", validation_scores))}
    out["best_schedule_score"] = mean_se(baseline)
    for seed, row in rows.items():
        if row in test_scores:
            d = paired_difference(test_scores[row], baseline)
            out["members"][seed] = {"row": row, "score": mean_se(test_scores[row]),
                                    "minus_best_schedule": d, "home": home(row)}
    if len(out["members"]) == len(rows):
        scores = np.stack([test_scores[rows[s]] for s in sorted(rows)])
        level = hierarchical_bootstrap(scores, resamples=RESAMPLES)
        d = hierarchical_bootstrap(scores, baseline, resamples=RESAMPLES)
        means = scores.mean(axis=1)
        out["population"] = {"score": level, "minus_best_schedule": d,
                             "verdict": _verdict(d["ci95"]),
                             "spread": {"sd": float(means.std(ddof=1)),
                                        "min": float(means.min()), "max": float(means.max())},
                             # beyond the rule (descriptive): is the spread the meta-seed?
                             "member_effect": member_effect(scores),
                             "minus_best_schedule_t": members_t_interval(scores, baseline)}
    # beyond the rule (descriptive): the meta-seed's effect at home, where SELECTED chose
    out["member_effect_home"] = {
        name: member_effect(np.stack([scores[rows[s]] for s in sorted(rows)]))
        for name, scores in (("P", train_scores), ("V", validation_scores))
        if all(row in scores for row in rows.values())}
    seed = selected_member(env, validation_scores, arm)
    if seed is not None and seed in out["members"]:
        chosen = out["members"][seed]
        out["selected"] = {"seed": seed, **chosen,  # its V score: home["V"]
                           "verdict": _verdict(chosen["minus_best_schedule"]["ci95"])}
    ensemble = f"META {arm.ensemble}"
    if ensemble in test_scores:
        d = paired_difference(test_scores[ensemble], baseline)
        out["ensemble"] = {"score": mean_se(test_scores[ensemble]), "minus_best_schedule": d,
                           "verdict": _verdict(d["ci95"]), "home": home(ensemble)}
        if len(out["members"]) == len(rows):  # beyond the rule: vs its members, run by run
            out["ensemble"]["minus_members_mean"] = paired_difference(
                test_scores[ensemble], scores.mean(axis=0))
    if arm.paired_with is not None:
        out["versus"] = versus(env, test_scores, paired_scores or {}, arm, out)
    return out


def versus(env: str, test_scores: dict, other_scores: dict, arm: Arm, result: dict) -> dict:
    """An arm's rows on T against the members of the same seeds of ``arm.paired_with``
    (their T scores ``other_scores``), run by run: per member, POPULATION (the
    hierarchical bootstrap of the per-seed paired differences), SELECTED (minus the
    other arm's member of its seed) and ENSEMBLE (minus the mean of the other arm's
    members of these seeds); each with its verdict, None where not scored."""
    from experiments.study.report import hierarchical_bootstrap, paired_difference

    rows, others = member_rows(env, arm), member_rows(env, ARMS[arm.paired_with])
    pairs = {s: (rows[s], others[s]) for s in sorted(rows)
             if s in others and rows[s] in test_scores and others[s] in other_scores}
    out = {"arm": arm.paired_with, "members": {}, "population": None, "selected": None,
           "ensemble": None}
    for s, (row, other) in pairs.items():
        d = paired_difference(test_scores[row], other_scores[other])
        out["members"][s] = {"against": other, **d, "verdict": _verdict(d["ci95"])}
    if len(pairs) == len(rows):
        diffs = np.stack([test_scores[r] - other_scores[o] for r, o in pairs.values()])
        d = hierarchical_bootstrap(diffs, resamples=RESAMPLES)
        out["population"] = {**d, "verdict": _verdict(d["ci95"])}
        ensemble = f"META {arm.ensemble}"
        if ensemble in test_scores:
            mean = np.mean([other_scores[o] for _, o in pairs.values()], axis=0)
            d = paired_difference(test_scores[ensemble], mean)
            out["ensemble"] = {**d, "verdict": _verdict(d["ci95"])}
    chosen = result.get("selected")
    if chosen is not None and chosen["seed"] in out["members"]:
        out["selected"] = {"seed": chosen["seed"], **out["members"][chosen["seed"]]}
    return out


def _scores(probe_dir: str) -> dict:
    reported = probe.load_report(probe_dir)
    return reported[0] if reported else {}


def report(env: str, runs: str = RUNS, arm: Arm = PAPER) -> str:
    """``results.md`` / ``results.json`` in ``<runs>/population-<env>`` (the arm's
    directory) from the probes' reports; the markdown."""
    from experiments.study import checkpoint
    from experiments.screen import paper_study

    record = prepare(env, runs, arm)
    train_dir, validation_dir = home_probe_dirs(env, runs, arm)
    paired = (_scores(test_probe_dir(env, runs, ARMS[arm.paired_with]))
              if arm.paired_with else None)
    result = summary(env, _scores(test_probe_dir(env, runs, arm)), _scores(validation_dir),
                     _scores(train_dir), arm, paired)
    paper = _paper_meta(paper_study(env, runs))
    fmt = lambda d: (f"{d['mean']:+.1f} ± {d['se']:.1f} "
                     f"[{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}]")
    score = lambda m: f"{m[0]:.1f} ± {m[1]:.1f}"
    title = "" if arm is PAPER else f" ({arm.name} arm)"
    lines = [f"# Population of metareasoners: {env}{title}", "",
             f"Recorded {record['created']} at "
             f"commit {record['git_commit']}. The rule, as recorded then:", "",
             f"> {record['rule']}", "",
             f"On paper-test (T, n = 100, the Table 1 evaluation seeds); best schedule "
             f"{result['best_schedule']}"
             + (f": {score(result['best_schedule_score'])}." if "best_schedule_score" in
                result else " (not scored yet)."), "",
             "| row | score on T | minus best schedule on T | verdict | on P | on V |",
             "|---|---|---|---|---|---|"]
    at_home = lambda r: " | ".join(score(r["home"][n]) if r["home"][n] else "not scored"
                                   for n in ("P", "V"))
    for seed, m in result["members"].items():
        lines.append(f"| member seed {seed} (`{m['row']}`) | {score(m['score'])} | "
                     f"{fmt(m['minus_best_schedule'])} | | {at_home(m)} |")
    if result["population"]:
        p = result["population"]
        lines.append(f"| **population** (mean of members; hierarchical CI) | "
                     f"{p['score']['mean']:.1f} [{p['score']['ci95'][0]:.1f}, "
                     f"{p['score']['ci95'][1]:.1f}] | {fmt(p['minus_best_schedule'])} | "
                     f"{p['verdict']} | | |")
    for name in ("selected", "ensemble"):
        r = result[name]
        if r:
            label = (f"**selected** (seed {r['seed']}, best on V: "
                     f"{score(r['home']['V'])})" if name == "selected" else "**ensemble**")
            lines.append(f"| {label} | {score(r['score'])} | "
                         f"{fmt(r['minus_best_schedule'])} | {r['verdict']} | {at_home(r)} |")
    if result["population"]:
        spread = result["population"]["spread"]
        lines += ["", f"Members' spread on T: SD {spread['sd']:.1f} of their means, from "
                  f"{spread['min']:.1f} to {spread['max']:.1f}."
                  + (f" The paper study's single META (2000 meta-episodes, seed 0): "
                     f"{paper:.1f}, " + _placed(paper, spread) + "." if paper is not None
                     else "")]
        effects = {"T": result["population"]["member_effect"],
                   **result.get("member_effect_home", {})}
        lines.append("Beyond the rule (descriptive): the meta-seed's SD once run noise is "
                     "taken out (two-way ANOVA, runs as blocks): " + "; ".join(
                         f"{name} {e['sd_between']:.1f} (F = {e['f']:.2f}, p = {e['p']:.3f})"
                         for name, e in effects.items()) + ".")
        t = result["population"]["minus_best_schedule_t"]
        lines.append(f"The population minus the best schedule by a t-interval over the "
                     f"{t['members']} members' paired means (a check on the hierarchical "
                     f"CI, narrow with few members): {fmt(t)}.")
    if result["ensemble"] and "minus_members_mean" in result["ensemble"]:
        lines.append("The ensemble minus the members' mean on T, run by run: "
                     f"{fmt(result['ensemble']['minus_members_mean'])}.")
    if "versus" in result:
        lines += _versus_lines(result["versus"], fmt)
    lines += ["", "Not scored yet: " + (", ".join(
        n for n in ("population", "selected", "ensemble") if not result[n]) or "nothing") + "."]
    text = "\n".join(lines) + "\n"
    directory = population_dir(env, runs, arm)
    checkpoint.atomic_write_text(os.path.join(directory, "results.md"), text)
    checkpoint.atomic_write_text(os.path.join(directory, "results.json"),
                                 json.dumps({**record, "result": result,
                                             "paper_meta_on_test": paper}, indent=2))
    return text


def _versus_lines(versus: dict, fmt) -> list[str]:
    lines = ["", f"Against the {versus['arm']}-action members of the same seeds on T, "
             "paired run by run:", "", "| row | minus the same seeds' members | verdict |",
             "|---|---|---|"]
    for seed, m in versus["members"].items():
        lines.append(f"| member seed {seed} (vs `{m['against']}`) | {fmt(m)} | "
                     f"{m['verdict']} |")
    for name, label in (("population", "**population** (hierarchical CI)"),
                        ("selected", "**selected**"),
                        ("ensemble", "**ensemble** (vs the members' mean)")):
        if versus[name]:
            lines.append(f"| {label} | {fmt(versus[name])} | {versus[name]['verdict']} |")
    return lines


def is_population_study(directory: str) -> bool:
    """Whether ``directory`` is a population study's (``population-<env>``: its
    config.json records a population), as `tools.results_table` and
    `tools.results_figure` tell one from a Table 1 study."""
    path = os.path.join(directory, "config.json")
    if not os.path.exists(path):
        return False
    with open(path) as f:
        return "population" in json.load(f)


# What a `table_rows` row's CI resamples, as the Table 1 tools say it.
INTERVALS = {"runs": "95% bootstrap CI over runs",
             "hierarchical": "hierarchical 95% CI over members and runs"}


def table_rows(directory: str, baseline: str, members: bool = False) -> dict:
    """A population study's META rows on T for the Table 1 tools, each against
    ``baseline`` (a schedule row of T, e.g. ``K=0`` or the best schedule), paired run by
    run: ``{"env", "record", "rows": [{"label", "n", "interval", "score": {mean, se}
    (the population's with its hierarchical ci95), "against": the paired difference}]}``,
    ``interval`` naming what a row's CI resamples (`INTERVALS`);
    the rows are POPULATION (hierarchical CI), SELECTED and ENSEMBLE as far as they are
    scored, and with ``members`` one row per member after them. ValueError if T has no
    member or no ``baseline`` row yet."""
    from experiments.study.report import hierarchical_bootstrap, mean_se, paired_difference

    with open(os.path.join(directory, "config.json")) as f:
        record = json.load(f)
    env, runs = record["population"]["env"], os.path.dirname(os.path.normpath(directory))
    arm = ARMS[record["population"].get("arm", "paper")]
    test = _scores(test_probe_dir(env, runs, arm))
    rows = member_rows(env, arm)
    if baseline not in test:
        raise ValueError(f"{test_probe_dir(env, runs, arm)} has no {baseline} row yet")
    scored = {seed: row for seed, row in rows.items() if row in test}
    if not scored:
        raise ValueError(f"{test_probe_dir(env, runs, arm)} has no member scored yet")
    base = test[baseline]
    tag = "" if arm is PAPER else f"{arm.name}-K "  # the arm in every label but the paper's
    out = []
    if len(scored) == len(rows):
        stacked = np.stack([test[rows[s]] for s in sorted(rows)])
        out.append({"label": f"{tag}population of {len(rows)} (mean of members)",
                    "interval": "hierarchical", "n": stacked.shape[1],
                    "score": hierarchical_bootstrap(stacked, resamples=RESAMPLES),
                    "against": hierarchical_bootstrap(stacked, base, resamples=RESAMPLES)})
    seed = selected_member(env, _scores(home_probe_dirs(env, runs, arm)[1]), arm)
    named = [(f"{tag}selected (seed {seed}, best on V)", rows[seed])] if seed in scored else []
    ensemble = f"META {arm.ensemble}"
    named += [(f"{tag}ensemble of {len(rows)}", ensemble)] if ensemble in test else []
    if members:
        named += [(f"{tag}member seed {s}", rows[s]) for s in sorted(scored)]
    for label, row in named:
        mean, se = mean_se(test[row])
        out.append({"label": label, "interval": "runs", "n": len(test[row]),
                    "score": {"mean": mean, "se": se},
                    "against": paired_difference(test[row], base)})
    return {"env": env, "record": record, "rows": out}


def _paper_meta(study_dir: str) -> float | None:
    """The paper study's META mean on paper-test (its results.json), None without one."""
    path = os.path.join(study_dir, "results.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        return float(np.mean(json.load(f)["runs"]["META"]["score"]))


def _placed(value: float, spread: dict) -> str:
    if value < spread["min"]:
        return "below every member"
    if value > spread["max"]:
        return "above every member"
    return "within the members' range"


def status(env: str, runs: str = RUNS, arm: Arm = PAPER) -> str:
    """How far the population study is, read-only: each member's meta-training and
    each probe's member rows."""
    from experiments.study.stages import status as study_status

    title = "population" if arm is PAPER else f"population ({arm.name} arm)"
    lines = [f"{population_dir(env, runs, arm)}: {env} {title}"]
    for directory in member_dirs(env, runs, arm):
        if not os.path.exists(os.path.join(directory, "config.json")):
            lines.append(f"{directory}: not started")
            continue
        train = [line for line in study_status(directory).splitlines()[1:]
                 if not line.startswith(("evaluate ", "report:"))]
        lines += [f"{directory}: {train[0]}", *train[1:]]
    wanted = [*member_rows(env, arm).values(), f"META {arm.ensemble}"]
    train_dir, validation_dir = home_probe_dirs(env, runs, arm)
    for name, directory in (("P", train_dir), ("V", validation_dir),
                            ("T", test_probe_dir(env, runs, arm))):
        scores = _scores(directory)
        done = [r for r in wanted if r in scores]
        lines.append(f"probe {name} ({directory}): {len(done)}/{len(wanted)} rows")
    return "\n".join(lines)


def main(argv=None) -> int:
    """The CLI: record the rule, train the new members, run the three probes, report
    (``--arm``: which design)."""
    from experiments.study.cli import orchestrator_parser, run_command, run_stages

    parser = orchestrator_parser("python -m experiments.population", __doc__, "results.md")
    parser.add_argument("--arm", choices=list(ARMS), default="paper",
                        help="paper: the paper's UP/DOWN/NOOP (5 members); direct: one "
                        "meta-action per K of the ladder (3 members, paired with paper's)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    env, runs, arm = args.env, args.runs_dir, ARMS[args.arm]
    if args.stage == "status":
        print(status(env, runs, arm))
        return 0

    def stages():
        if not args.dry_run:
            prepare(env, runs, arm)
        if args.stage == "all":
            for command in [*train_commands(env, runs, arm), *probe_commands(env, runs, arm)]:
                run_command(command, args.dry_run)
        if not args.dry_run:
            print(report(env, runs, arm), end="")

    return run_stages(stages)


if __name__ == "__main__":
    sys.exit(main())

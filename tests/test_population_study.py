"""The population study's statistics and report (`experiments.population`,
`experiments.study.report.hierarchical_bootstrap`, `member_effect`) on hand-made probe
reports: closed-form bootstrap spreads and ANOVA, the selection from V, the verdicts, the commands. Nothing is
compiled."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from experiments import population
from experiments.study.report import (hierarchical_bootstrap, member_effect,
                                      members_t_interval)
from experiments.screen import train_probe_dir, validation_probe_dir


def test_hierarchical_bootstrap_counts_the_members_spread():
    """Members constant over their runs: only the draw of members varies, so the SE is
    the bootstrap SE of the mean of S values, sqrt(var_0(means) / S)."""
    means = np.array([-130.0, -120.0, -110.0, -100.0, -90.0])
    scores = np.repeat(means[:, None], 40, axis=1)
    level = hierarchical_bootstrap(scores)
    assert level["mean"] == pytest.approx(-110.0)
    assert level["se"] == pytest.approx(np.sqrt(means.var() / len(means)), rel=0.03)
    assert level["ci95"][0] < -110.0 < level["ci95"][1]
    assert (level["members"], level["n"]) == (5, 40)


def test_hierarchical_bootstrap_of_one_member_is_the_runs_bootstrap():
    runs = np.random.default_rng(1).normal(-120.0, 30.0, 200)
    level = hierarchical_bootstrap(runs[None])
    assert level["se"] == pytest.approx(runs.std() / np.sqrt(len(runs)), rel=0.05)


def test_hierarchical_bootstrap_pairs_with_a_baseline():
    """Minus a baseline run by run: runs that share the baseline's noise cancel."""
    rng = np.random.default_rng(2)
    baseline = rng.normal(-120.0, 40.0, 100)
    scores = baseline[None] + np.array([[3.0], [5.0], [7.0]])
    d = hierarchical_bootstrap(scores, baseline)
    assert d["mean"] == pytest.approx(5.0)
    assert 3.0 <= d["ci95"][0] <= d["ci95"][1] <= 7.0  # the runs' noise is gone


def test_member_effect_closed_form():
    """2 members x 2 runs by hand: grand mean 3, member means 1.5 / 4.5, run means 2 / 4;
    MS_members 9, MS_error 1 (residuals +-0.5), so F = 9, sd_between = sqrt((9 - 1) / 2)
    = 2, and F(1, 1)'s survival at 9 is 1 - (2 / pi) atan(3)."""
    effect = member_effect([[1.0, 2.0], [3.0, 6.0]])
    assert effect["f"] == pytest.approx(9.0)
    assert effect["sd_between"] == pytest.approx(2.0)
    assert effect["p"] == pytest.approx(1 - 2 / np.pi * np.arctan(3.0))


def test_member_effect_blocks_out_each_runs_luck():
    """A per-run offset (a run's env params, shared by every member) changes nothing; no
    member effect leaves p large where the members' means differ by noise alone."""
    rng = np.random.default_rng(3)
    scores = rng.normal(0.0, 5.0, (5, 100)) + np.array([0.0, 2.0, 4.0, 6.0, 8.0])[:, None]
    luck = rng.normal(0.0, 50.0, 100)
    assert member_effect(scores + luck) == pytest.approx(member_effect(scores))
    assert member_effect(scores)["p"] < 1e-6
    assert member_effect(rng.normal(0.0, 5.0, (5, 100)) + luck)["p"] > 0.01
    with pytest.raises(ValueError, match="members >= 2"):
        member_effect(np.zeros((1, 10)))


def test_members_t_interval_closed_form():
    """Members' paired means -2, 0, +2 (each run 5 above or below its member's mean):
    mean 0, SE 2 / sqrt(3), half-width t(0.975, 2) = 4.303 times it."""
    baseline = np.linspace(-150.0, -100.0, 10)
    noise = np.tile([5.0, -5.0], 5)
    scores = baseline[None] + np.array([[-2.0], [0.0], [2.0]]) + noise[None]
    t = members_t_interval(scores, baseline)
    half = 4.302653 * 2.0 / np.sqrt(3.0)
    assert t["mean"] == pytest.approx(0.0, abs=1e-12)
    assert t["se"] == pytest.approx(2.0 / np.sqrt(3.0))
    assert t["ci95"] == pytest.approx([-half, half], rel=1e-6)
    with pytest.raises(ValueError, match="members >= 2"):
        members_t_interval(np.zeros((1, 10)))


def _probe(directory, scores):
    os.makedirs(directory, exist_ok=True)
    with open(os.path.join(directory, "probe.json"), "w") as f:
        json.dump({"probe": {}, "scores": {r: list(map(float, s)) for r, s in scores.items()}},
                  f)


def test_report_applies_the_rule(tmp_path):
    """SELECTED is the best member on V (not on T); each row's verdict follows its CI
    against the best schedule named in the rule; the rule is recorded first."""
    env, runs = "acrobot", str(tmp_path)
    rng = np.random.default_rng(3)
    schedule = rng.normal(-125.0, 35.0, 100)
    rows = population.member_rows(env)
    assert rows == {1: "META base", 2: "META base-seed2", 3: "META members-3-5/seed-3",
                    4: "META members-3-5/seed-4", 5: "META members-3-5/seed-5"}
    # Members 1-5 sit 20 below to 20 above the best schedule on T; on V seed 2 is best.
    test = {row: schedule + 10.0 * (seed - 3) for seed, row in rows.items()}
    test["META population-ensemble"] = schedule + 30.0
    test["INC-DEC"] = schedule
    _probe(population.test_probe_dir(env, runs), test)
    _probe(validation_probe_dir(env, runs),
           {row: np.full(32, -100.0 - abs(seed - 2)) for seed, row in rows.items()})
    _probe(train_probe_dir(env, runs),
           {row: np.full(32, -110.0) for seed, row in rows.items() if seed != 5})
    text = population.report(env, runs)
    with open(os.path.join(population.population_dir(env, runs), "results.json")) as f:
        result = json.load(f)
    assert result["rule"] == population.RULE
    summary = result["result"]
    assert summary["best_schedule"] == "INC-DEC"
    assert summary["selected"]["seed"] == 2 and summary["selected"]["verdict"] == "loses"
    assert summary["ensemble"]["verdict"] == "beats"
    assert summary["population"]["verdict"] == "within noise"  # members -20 ... +20
    assert summary["population"]["spread"]["min"] == pytest.approx(schedule.mean() - 20)
    assert "| **selected** (seed 2, best on V: -100.0 ± 0.0) |" in text
    # P and V ride along as context; a row P has not scored says so.
    assert summary["members"]["1"]["home"]["V"] == [-101.0, 0.0]
    assert text.count("| -110.0 ± 0.0 | -10") == 5  # four members and SELECTED
    assert "| not scored | -103.0 ± 0.0 |" in text
    assert summary["ensemble"]["home"] == {"P": None, "V": None}
    # Beyond the rule: the ensemble against its members' mean (0 here), run by run; the
    # meta-seed's effect where every member has scores (V, not P).
    assert summary["ensemble"]["minus_members_mean"]["mean"] == pytest.approx(30.0)
    assert "members' mean on T, run by run: +30.0 ± 0.0" in text
    assert sorted(summary["member_effect_home"]) == ["V"]
    assert summary["population"]["member_effect"]["p"] == 0.0  # offsets without noise
    assert "Not scored yet: nothing." in text


def test_report_waits_for_rows_not_scored(tmp_path):
    text = population.report("mountaincar", str(tmp_path))
    assert "best schedule K=32 (not scored yet)." in text
    assert "Not scored yet: population, selected, ensemble." in text


def test_the_commands_score_the_table_1_runs():
    """T scores on paper-test with the Table 1 evaluation seeds (0 + 1_000_003, batches of
    50, 100 runs) and reuses the paper study's schedule rows; every probe has every member
    and the ensemble."""
    train, p, v, t = [population.train_command("acrobot"),
                      *population.probe_commands("acrobot")]
    assert train[train.index("--meta.population") + 1] == "3"
    assert train[train.index("--meta-episodes") + 1] == "500"
    for command in (p, v, t):
        assert command[command.index("--ensemble") + 1] == population.ENSEMBLE
        assert command.count("runs/population-acrobot/members-3-5") == 2
    assert t[t.index("--seed") + 1] == "1000003" and t[t.index("--batch-size") + 1] == "50"
    assert t[t.index("--reuse-rows") + 1] == "runs/acrobot-paper-projection"
    assert "RANDOM" not in t
    assert v[v.index("--out") + 1] == "runs/screen-acrobot/validation"


def test_status_before_anything_ran(tmp_path):
    text = population.status("acrobot", str(tmp_path))
    for directory in population.member_dirs("acrobot", str(tmp_path)):
        assert f"{directory}: not started" in text
    for probe in ("P", "V", "T"):
        assert f"probe {probe} (" in text and "): 0/6 rows" in text
    assert os.listdir(tmp_path) == []  # read-only


def test_table_1_tools_read_a_population_study(tmp_path):
    """`tools.results_table` and `tools.results_figure` read ``runs/population-<env>``:
    the population row (its hierarchical CI), selected and ensemble by default, each
    member on request, against the best schedule (table) or K = 0 (figure) on T."""
    from tools import results_figure, results_table

    env, runs = "acrobot", str(tmp_path)
    rng = np.random.default_rng(4)
    k0 = rng.normal(-150.0, 35.0, 100)
    rows = population.member_rows(env)
    test = {row: k0 + 20.0 + 2.0 * seed for seed, row in rows.items()}
    test.update({"K=0": k0, "INC-DEC": k0 + 30.0, "META population-ensemble": k0 + 25.0})
    _probe(population.test_probe_dir(env, runs), test)
    _probe(validation_probe_dir(env, runs),
           {row: np.full(32, -100.0 + seed) for seed, row in rows.items()})  # seed 5 best
    population.report(env, runs)
    directory = population.population_dir(env, runs)
    assert population.is_population_study(directory)
    assert not population.is_population_study(str(tmp_path))
    text = results_table.table([directory])
    lines = [line for line in text.splitlines() if line.startswith("| Acrobot")]
    assert len(lines) == 3 and "| META |" in text.splitlines()[0]
    stacked = np.stack([test[rows[s]] for s in sorted(rows)])
    want = hierarchical_bootstrap(stacked, resamples=population.RESAMPLES)
    assert lines[0].startswith("| Acrobot, ours, META population of 5 (mean of members) "
                               "(n = 100, hierarchical 95% CI over members and runs; ")
    assert "hierarchical" not in lines[1] + lines[2]
    assert lines[0].endswith(f"| {want['mean']:.1f} [{want['ci95'][0]:.1f}, "
                             f"{want['ci95'][1]:.1f}] |")
    assert "META selected (seed 5, best on V)" in lines[1]
    assert lines[2].endswith(f"| {test['META population-ensemble'].mean():.1f} ± "
                             f"{test['META population-ensemble'].std(ddof=1) / 10:.1f} |")
    assert len([line for line in results_table.table([directory], members=True).splitlines()
                if line.startswith("| Acrobot")]) == 3 + 5
    data = results_figure.differences([directory])["acrobot"]
    assert data["approaches"] == ["META"] and len(data["studies"]) == 3
    assert [s["interval"] for s in data["studies"]] == [
        population.INTERVALS[kind] for kind in ("hierarchical", "runs", "runs")]
    gain = data["studies"][0]["paired"]["META"]  # the population minus K = 0
    assert gain["mean"] == pytest.approx(20.0 + 2.0 * 3)
    assert gain == hierarchical_bootstrap(stacked, k0, resamples=population.RESAMPLES)
    ensemble = data["studies"][2]["paired"]["META"]
    assert ensemble["mean"] == pytest.approx(25.0) and ensemble["se"] == pytest.approx(0.0)
    assert len(results_figure.differences([directory], members=True)["acrobot"]
               ["studies"]) == 8
    png = tmp_path / "t.png"
    assert results_figure.main([directory, "--out", str(png)]) == 0 and png.exists()
    # Not scored yet: no K = 0 row on T.
    del test["K=0"]
    _probe(population.test_probe_dir(env, runs), test)
    with pytest.raises(ValueError, match="no K=0 row yet"):
        results_figure.differences([directory])


def test_the_direct_arm_pairs_each_row_with_the_paper_members_of_its_seeds(tmp_path):
    """``--arm direct``: 3 members of one direct-K training with their own probes; on T
    each row against the best schedule and against the paper-action members of seeds
    1-3, run by run (closed form: offsets without noise give SE 0), and the Table 1
    tools name the arm."""
    from tools import results_table

    env, runs, arm = "mountaincar", str(tmp_path), population.DIRECT
    rng = np.random.default_rng(5)
    schedule = rng.normal(-180.0, 25.0, 100)
    paper_rows = population.member_rows(env)
    paper = {row: schedule - 4.0 + rng.normal(0.0, 5.0, 100)
             for row in paper_rows.values()}
    _probe(population.test_probe_dir(env, runs), {**paper, "K=32": schedule})
    rows = population.member_rows(env, arm)
    assert rows == {s: f"META members-1-3/seed-{s}" for s in (1, 2, 3)}
    test = {row: paper[paper_rows[s]] + 2.0 * s for s, row in rows.items()}
    test.update({"K=32": schedule, "META direct-population-ensemble": schedule + 1.0})
    _probe(population.test_probe_dir(env, runs, arm), test)
    assert population.test_probe_dir(env, runs, arm).endswith(
        "population-mountaincar-direct/paper-test")
    text = population.report(env, runs, arm)
    with open(os.path.join(population.population_dir(env, runs, arm), "results.json")) as f:
        result = json.load(f)
    assert result["rule"] == population.DIRECT_RULE
    assert result["population"]["arm"] == "direct"
    versus = result["result"]["versus"]
    for s in (1, 2, 3):
        assert versus["members"][str(s)]["mean"] == pytest.approx(2.0 * s)
        assert versus["members"][str(s)]["verdict"] == "beats"
    assert versus["population"]["mean"] == pytest.approx(4.0)
    assert versus["population"]["ci95"][0] >= 2.0 - 1e-9  # only the seeds' spread
    ensemble_gap = schedule + 1.0 - np.mean([paper[paper_rows[s]] for s in (1, 2, 3)], axis=0)
    assert versus["ensemble"]["mean"] == pytest.approx(ensemble_gap.mean())
    assert versus["selected"] is None  # V not scored: no selection
    assert "# Population of metareasoners: mountaincar (direct arm)" in text
    assert "| member seed 2 (vs `META members-3-5/seed-2`)" not in text
    assert "| member seed 2 (vs `META base-seed2`) | +4.0 ± 0.0" in text
    directory = population.population_dir(env, runs, arm)
    lines = [line for line in results_table.table([directory]).splitlines()
             if line.startswith("| MountainCar")]
    assert lines[0].startswith("| MountainCar, ours, META direct-K population of 3")
    train, p, t, v = [*population.train_commands(env, "runs", arm),
                      *population.probe_commands(env, "runs", arm)]
    assert train[train.index("--meta.rollout-length-actions") + 1] == "direct"
    assert train[train.index("--seed") + 1] == "1"
    assert train[train.index("--meta.population") + 1] == "3"
    assert t[t.index("--seed") + 1] == "1000003" and "--randomised" in v
    assert p[p.index("--out") + 1] == "runs/population-mountaincar-direct/paper-train"

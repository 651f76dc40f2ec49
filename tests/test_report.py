"""The report's statistics against hand-computed cases (`experiments.study.report`)."""

from __future__ import annotations

import numpy as np

from experiments.study import report, stages


def _results(scores: dict) -> dict:
    return {a: {"score": np.asarray(s, np.float64),
                "stats.eval_return": np.stack([np.asarray(s) - 10.0, np.asarray(s)], 1)}
            for a, s in scores.items()}


def test_iqm_failures_curve_point_and_paired_differences():
    rng = np.random.default_rng(0)
    base = rng.normal(-150.0, 20.0, 40)
    base[:4] = -200.0  # four failed Acrobot runs
    scores = {"K=0": base, "K=16": base + 1.0 + rng.normal(0, 3.0, 40), "META": base + 10.0}
    stats = report.analysis("acrobot", _results(scores), ["K=0", "K=16", "META"])
    k0 = stats["per_approach"]["K=0"]
    assert k0["n"] == 40 and k0["failed_fraction"] == 0.1
    ordered = np.sort(base)
    np.testing.assert_allclose(k0["iqm"], ordered[10:30].mean())  # middle half of 40
    np.testing.assert_allclose(k0["median"], np.median(base))
    assert k0["iqm_ci95"][0] < k0["iqm"] < k0["iqm_ci95"][1]
    np.testing.assert_allclose(k0["last_curve_point"], base.mean())  # the curve's last point
    # META = K=0 + 10 exactly: paired difference 10 with SE 0; vs K=16 about 9 +- 0.5.
    vs_k0 = stats["paired_vs_meta"]["K=0"]
    np.testing.assert_allclose([vs_k0["mean"], vs_k0["se"]], [10.0, 0.0], atol=1e-9)
    assert vs_k0["exceeds_2se"] and vs_k0["ci95"] == [10.0, 10.0]
    vs_k16 = stats["paired_vs_meta"]["K=16"]
    diff = scores["META"] - scores["K=16"]
    np.testing.assert_allclose(vs_k16["se"], diff.std(ddof=1) / np.sqrt(40))
    assert vs_k16["ci95"][0] < vs_k16["mean"] < vs_k16["ci95"][1] and vs_k16["exceeds_2se"]
    # What rollouts gain: every other approach minus K=0, the same pairing the other way.
    gains = stats["paired_vs_model_free"]
    assert list(gains) == ["K=16", "META"]
    assert gains["META"]["mean"] == vs_k0["mean"] and gains["META"]["ci95"] == [10.0, 10.0]
    np.testing.assert_allclose(gains["K=16"]["mean"], np.mean(scores["K=16"] - base))
    text = report.analysis_markdown("acrobot", stats)
    assert "META on acrobot: higher than K=0, K=16 by more than two SEs." in text
    assert "| approach | n | it - K=0 |" in text
    assert "| META | 40 | +10.0 ± 0.0 [+10.0, +10.0] |" in text
    # Bootstrap CIs are reproducible (fixed seed).
    assert report.analysis("acrobot", _results(scores), ["K=0", "K=16", "META"]) == stats


def test_mountaincar_failure_threshold_and_within_two_se():
    scores = {"K=0": [-199.0, -199.0, -150.0, -160.0], "META": [-199.0, -190.0, -140.0, -171.0]}
    stats = report.analysis("mountaincar", _results(scores), ["K=0", "META"])
    assert stats["per_approach"]["K=0"]["failed_fraction"] == 0.5
    assert stats["per_approach"]["META"]["failed_fraction"] == 0.25
    assert not stats["paired_vs_meta"]["K=0"]["exceeds_2se"]  # +2.5 +- 4.3
    assert "META on mountaincar: within two SEs of K=0." in report.analysis_markdown(
        "mountaincar", stats)


def test_comparison_of_two_studies():
    """after - before per approach with independent SEs; approaches in one study only
    are left out."""
    before = {"K=0": {"score": np.array([-200.0, -100.0])},
              "K=16": {"score": np.array([-150.0, -150.0, -150.0])}}
    after = {"K=0": {"score": np.array([-100.0, -100.0])}, "META": {"score": np.zeros(2)},
             "K=16": {"score": np.array([-140.0, -160.0, -150.0])}}
    rows = report.comparison(before, after, ["K=0", "K=16", "META"])
    assert list(rows) == ["K=0", "K=16"]
    k0 = rows["K=0"]  # before: mean -150, SE 50 (std 70.7 / sqrt 2); after: -100, SE 0
    assert k0["n"] == [2, 2] and k0["before"] == [-150.0, 50.0] and k0["after"] == [-100.0, 0.0]
    assert k0["difference"] == [50.0, 50.0] and k0["within_2se"]
    k16 = rows["K=16"]  # +0 +- SE(after) = 10 / sqrt(3)
    np.testing.assert_allclose(k16["difference"], [0.0, 10.0 / np.sqrt(3)])
    rows["K=16"]["difference"] = [25.0, 10.0]
    rows["K=16"]["within_2se"] = False
    text = report.comparison_markdown(rows, "runs/a", "runs/b")
    assert "| K=0 | 2 / 2 | -150.0 ± 50.0 | -100.0 ± 0.0 | +50.0 ± 50.0 | yes |" in text
    assert "| K=16 | 3 / 3 | -150.0 ± 0.0 | -150.0 ± 5.8 | +25.0 ± 10.0 | no |" in text
    assert "paired" not in text


def test_paired_comparison_of_two_studies():
    """With the same evaluation seeds the comparison also pairs run i of each: a shift
    common to every run has paired SE 0 where the independent SE is not 0."""
    before = {"K=0": {"score": np.array([-200.0, -100.0, -150.0])}}
    after = {"K=0": {"score": np.array([-190.0, -90.0, -140.0])}}
    row = report.comparison(before, after, ["K=0"], paired=True)["K=0"]
    np.testing.assert_allclose(row["difference"], [10.0, np.sqrt(2) * 50 / np.sqrt(3)])
    assert row["paired"]["n"] == 3 and row["paired"]["se"] == 0.0
    np.testing.assert_allclose([row["paired"]["mean"], *row["paired"]["ci95"]], 10.0)
    assert row["paired"]["exceeds_2se"] and row["within_2se"]
    text = report.comparison_markdown({"K=0": row}, "runs/a", "runs/b")
    assert "| K=0 | 3 / 3 | -150.0 ± 28.9 | -140.0 ± 28.9 | +10.0 ± 40.8 | yes | " \
           "+10.0 ± 0.0 [+10.0, +10.0] (n = 3) |" in text


def test_new_meta_against_every_approach_of_another_study():
    """A META-only study reads Table 1 against the other study's rows: its META minus each
    of them, paired run by run (closed form: constant shifts have SE 0)."""
    before = {"META": {"score": np.array([-130.0, -120.0, -110.0])},  # a checkpoint's order
              "K=0": {"score": np.array([-200.0, -100.0, -150.0])},
              "INC-DEC": {"score": np.array([-120.0, -110.0, -100.0])}}
    after = {"META": {"score": np.array([-110.0, -100.0, -90.0])}}
    against = report.meta_against_before(before, after)
    assert list(against["approaches"]) == ["K=0", "INC-DEC", "META"]
    np.testing.assert_allclose(against["meta"], [-100.0, 10.0 / np.sqrt(3)])
    inc_dec = against["approaches"]["INC-DEC"]
    np.testing.assert_allclose(inc_dec["before"], [-110.0, 10.0 / np.sqrt(3)])
    assert inc_dec["paired"]["n"] == 3 and inc_dec["paired"]["se"] == 0.0
    np.testing.assert_allclose([inc_dec["paired"]["mean"], *inc_dec["paired"]["ci95"]], 10.0)
    k0 = against["approaches"]["K=0"]["paired"]  # differences +90, +0, +60
    np.testing.assert_allclose([k0["mean"], k0["se"]], [50.0, np.std([90, 0, 60], ddof=1)
                                                        / np.sqrt(3)])
    text = report.meta_against_before_markdown(against, "runs/a", "runs/b")
    assert "META of `runs/b` (-100.0 ± 5.8)" in text
    assert "| INC-DEC | -110.0 ± 5.8 | +10.0 ± 0.0 [+10.0, +10.0] | 3 |" in text
    assert "| META | -120.0 ± 5.8 | +20.0 ± 0.0 [+20.0, +20.0] | 3 |" in text
    assert report.meta_against_before(before, {"K=0": before["K=0"]}) == {}
    assert report.meta_against_before_markdown({}, "runs/a", "runs/b") == ""


def test_evaluation_seeds_match():
    """Env, test env params, master seed and evaluation batch size decide run i's seed;
    the meta-training options, the approaches and the model do not."""
    base = {"env": "acrobot", "test_env_params": [], "seed": 0, "eval_batch_size": 50,
            "meta": {"batch_size": 10}, "approaches": ["META"]}
    assert stages.evaluation_seeds_match(base, {**base, "meta": {"batch_size": 50},
                                               "approaches": ["K=0", "META"]})
    for change in ({"seed": 1}, {"eval_batch_size": 25}, {"env": "mountaincar"},
                   {"test_env_params": ["link_mass_1=0.9"]}):
        assert not stages.evaluation_seeds_match(base, {**base, **change}), change
    assert not stages.evaluation_seeds_match(base, {})  # no config.json there
    older = {k: v for k, v in base.items() if k != "test_env_params"}  # predates the option
    assert stages.evaluation_seeds_match(older, base)


def test_results_table_groups_studies_by_env(tmp_path, capsys):
    """tools.results_table: per env our rows (labelled by model options; n, budget,
    commit, date), then the paper's row once."""
    import json

    from tools import results_table

    dirs = []
    for name, env, steps, dyna in (
            ("acrobot", "acrobot", 120_000, {}),
            ("mountaincar", "mountaincar", 150_000, {}),
            ("acrobot-projection", "acrobot", 120_000, {"project_observations": True,
                                                        "model": {"terminal_loss": "bce"}})):
        d = tmp_path / name
        d.mkdir()
        (d / "results.json").write_text(json.dumps({
            "env": env,
            "summary": {"K=0": {"mean": -150.04, "se": 3.26}, "META": {"mean": -131.0, "se": 3.5}},
            "paper": report.PAPER_TABLE[env],
            "runs": {"K=0": {"score": [0.0] * 100}, "META": {"score": [0.0] * 100}}}))
        (d / "config.json").write_text(json.dumps({
            "study": {"dyna": {"total_steps": steps, **dyna}, "meta_episodes": 2000},
            "git_commit": "8a57725096503457e5fed54096537476e4259d08",
            "created": "2026-12-13T23:11:06Z"}))
        dirs.append(str(d))
    assert results_table.main(dirs) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "| | K=0 | META |"
    assert lines[2] == ("| Acrobot, ours, as-is model (n = 100, 120k steps, 2000 meta-episodes; "
                        "8a57725, started 2026-12-13) | -150.0 ± 3.3 | -131.0 ± 3.5 |")
    assert lines[3].startswith("| Acrobot, ours, projection model (n = 100, 120k steps")
    assert lines[4] == "| Acrobot, paper (n = 100, full protocol) | -151.3 ± 3.4 | -130.7 ± 3.5 |"
    assert lines[5].startswith("| MountainCar, ours, as-is model (n = 100, 150k steps")
    assert lines[6].startswith("| MountainCar, paper") and len(lines) == 7
    assert results_table.main([str(tmp_path / "none")]) == 2
    assert "results.json is missing" in capsys.readouterr().err
    assert results_table.model_label({"project_observations": True, "model": {
        "terminal_loss": "balanced", "terminal_threshold": "f1"}}) == (
        "projection+balanced+threshold model")
    assert results_table.model_label({"known_termination": True, "model": {
        "terminal_loss": "balanced"}}) == (
        "model with known_termination = True, model.terminal_loss = balanced")


def test_meta_schedule_against_the_heuristics():
    inc_dec = np.array([0, 8, 16, 8, 0])
    meta = np.stack([inc_dec + 2, inc_dec - 2 * (inc_dec > 0), inc_dec])  # 3 runs
    results = {"K=0": {"rollout_lengths": np.zeros((4, 5))},
               "K=16": {"rollout_lengths": np.full((4, 5), 16)},
               "INC-DEC": {"rollout_lengths": np.tile(inc_dec, (4, 1))},
               "META": {"rollout_lengths": meta}}
    sched = report.schedule(results)
    np.testing.assert_allclose(sched["mean"], [2 / 3, 8, 16, 8, 2 / 3])
    np.testing.assert_allclose(sched["sd"], meta.std(axis=0))
    np.testing.assert_allclose(sched["at_zero"], [2 / 3, 0, 0, 0, 2 / 3])
    assert sched["peak_decision"] == 3 and sched["nearest"] == "INC-DEC"
    np.testing.assert_allclose(sched["distance"]["INC-DEC"], (2 / 3 + 2 / 3) / 5)
    np.testing.assert_allclose(sched["distance"]["K=0"], np.mean(sched["mean"]))
    text = report.schedule_markdown("mountaincar", sched)
    assert "Nearest: INC-DEC." in text and "similar to INC-DEC" in text
    assert report.schedule({"K=0": results["K=0"]}) is None


def test_model_diagnostics_per_phase():
    # 2 runs x 3 phases; precision undefined (NaN) in phase 1 of both runs, and in phase 2
    # of one run only: the mean skips the NaN.
    records = {"stats.terminal_precision": np.array([[np.nan, 0.5, 0.8], [np.nan, np.nan, 0.6]]),
               "stats.kstep_state_error_32": np.array([[0.2, 0.4, 0.6], [0.4, 0.6, 0.8]])}
    table = report.diagnostics_table(records)
    assert list(table) == ["terminal_precision", "kstep_state_error_32"]  # the rows' order
    np.testing.assert_allclose(table["terminal_precision"], [np.nan, 0.5, 0.7])
    np.testing.assert_allclose(table["kstep_state_error_32"], [0.3, 0.5, 0.7])
    text = report.diagnostics_markdown(table)
    assert "| phase | 1 | 2 | 3 |" in text
    assert "| terminal precision | - | 0.500 | 0.700 |" in text
    assert "| 32-step open-loop state error | 0.300 | 0.500 | 0.700 |" in text


def test_meta_training_in_blocks():
    # 5 meta-episodes of 2 decisions in blocks of 2: the last block has one episode.
    records = {"score": np.array([-200.0, -190.0, -180.0, -170.0, -100.0]),
               "rollout_lengths": np.array([[0, 2], [2, 4], [4, 6], [6, 8], [16, 32]]),
               "epsilon": np.array([1.0, 0.8, 0.6, 0.4, 0.2])}
    blocks = report.meta_training_blocks(records, block=2)
    assert blocks["first"] == [1, 3, 5] and blocks["last"] == [2, 4, 5]
    np.testing.assert_allclose(blocks["score"], [-195.0, -175.0, -100.0])
    np.testing.assert_allclose(blocks["mean_k"], [2.0, 6.0, 24.0])
    np.testing.assert_allclose(blocks["epsilon"], [0.9, 0.5, 0.2])
    text = report.meta_training_markdown(blocks)
    assert "| 3-4 | -175.0 | 6.0 | 0.50 |" in text and "| 5-5 | -100.0 | 24.0 | 0.20 |" in text


def test_schedule_and_meta_training_side_by_side():
    """Two studies' META schedules per decision with their mean absolute gap, and their
    meta-training blocks row by row ("-" where one study has no such block); nothing
    where one study lacks META or its training records, or the decisions differ."""
    def scored(ks):
        return {"META": {"rollout_lengths": np.array(ks)},
                "K=0": {"rollout_lengths": np.zeros_like(np.array(ks))}}
    before = report.schedule(scored([[0, 2, 4], [0, 6, 8]]))  # mean 0, 4, 6
    after = report.schedule(scored([[0, 0, 0], [2, 4, 6]]))  # mean 1, 2, 3
    text = report.schedule_comparison_markdown(before, after)
    assert "| mean K, before | 0.0 | 4.0 | 6.0 |" in text
    assert "| mean K, after | 1.0 | 2.0 | 3.0 |" in text
    assert "| runs at K = 0, before | 100% | 0% | 0% |" in text
    assert "| runs at K = 0, after | 50% | 50% | 50% |" in text
    assert "Mean |K_after - K_before| over decisions: 2.0;" in text  # (1 + 2 + 3) / 3
    assert report.schedule_comparison_markdown(before, None) == ""
    assert report.schedule_comparison_markdown(
        before, report.schedule(scored([[0, 2], [0, 6]]))) == ""

    def blocks(n):
        return report.meta_training_blocks(
            {"score": -np.arange(n, dtype=float), "rollout_lengths": np.full((n, 2), 4.0),
             "epsilon": np.ones(n)}, block=2)
    text = report.meta_training_comparison_markdown(blocks(4), blocks(6))
    assert "| 1-2 | -0.5 | -0.5 | 4.0 | 4.0 |" in text
    assert "| 3-4 | -2.5 | -2.5 | 4.0 | 4.0 |" in text
    assert "| 5-6 | - | -4.5 | - | 4.0 |" in text
    assert report.meta_training_comparison_markdown(None, blocks(4)) == ""

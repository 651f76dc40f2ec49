"""The headroom study: its estimators against the testbed's exact answers (they cover
them; an oracle without cross-fitting does not), the power rule's closed form, and the
CLI end to end at smoke scale on a gymnax env (exact resume after SIGKILL, status,
refusals, the design from a pilot)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

import numpy as np
import pytest

from experiments.headroom import analysis
from experiments.headroom import known_answer
from rlmeta import schedules
from rlmeta.testbed import TestbedConfig, TestbedParams, one_step_answers
from helpers import REPO

CONFIG = TestbedConfig()  # Acrobot's shape: 12 decisions
SCHEDULE = np.asarray(schedules.rollout_lengths("INC-DEC", 12, 32))
DECISION = 4  # 0-based: the schedule's K there is 23
CHOICES = (0, 8, 23, 32)
OWN = CHOICES.index(int(SCHEDULE[DECISION]))


def _covers(interval, value, slack=0.0):
    lo, hi = interval
    return lo - slack <= value <= hi + slack


def test_the_estimates_cover_the_testbeds_exact_answers():
    """Over 8 independent samples (128 runs x 4 replicates, independent keys, the
    testbed's default noise: a replicate SD of ~40, as on Acrobot), each 95% CI of the
    mean effects, the state's share and the heterogeneity covers the exact value in most
    samples (a broken estimator misses in all), the cross-fitted oracle never exceeds
    the exact oracle by more than its CI (it is a lower bound), and with the features
    revealing the model's quality the feature gain's CI reaches the exact oracle gain."""
    params = TestbedParams()
    exact = one_step_answers(CONFIG, params, SCHEDULE, DECISION, CHOICES)
    others = [j for j in range(len(CHOICES)) if j != OWN]
    covered = {"mean": 0, "share": 0, "heterogeneity": 0, "feature": 0}
    for seed in range(8):
        scores, feats = known_answer.testbed_forks(
        CONFIG, params, SCHEDULE, DECISION, CHOICES, runs=128,
                                      replicates=4, common_random_numbers=False, seed=seed)
        est = analysis.analyse(scores, OWN, {"paper": feats})
        covered["mean"] += all(_covers(est["mean_effects"][j]["ci95"],
                                       exact["mean_effects"][j]) for j in others)
        covered["share"] += _covers(est["state_share"]["ci95"], exact["state_share"])
        covered["heterogeneity"] += _covers(est["heterogeneity"]["ci95"],
                                            exact["heterogeneity_sd"])
        covered["feature"] += _covers(est["feature_gain"]["paper"]["ci95"],
                                      exact["oracle_gain"])
        assert est["oracle_gain"]["ci95"][0] <= exact["oracle_gain"]
        assert est["mean_effects"][OWN]["mean"] == 0.0
    # 95% CIs: all three K's together cover in ~86% of samples, one estimand in ~95%.
    assert covered["mean"] >= 5, covered
    for name in ("share", "heterogeneity", "feature"):
        assert covered[name] >= 6, covered


def test_with_little_noise_the_cross_fitted_oracle_finds_the_exact_gain():
    params = TestbedParams(learning_noise=2.0, outcome_noise=4.0, j_noise=2.0)
    exact = one_step_answers(CONFIG, params, SCHEDULE, DECISION, CHOICES)
    scores, feats = known_answer.testbed_forks(
        CONFIG, params, SCHEDULE, DECISION, CHOICES, runs=256,
                                  replicates=4, common_random_numbers=True, seed=1)
    est = analysis.analyse(scores, OWN, {"paper": feats})
    assert exact["oracle_gain"] > 10.0  # the quality decides the best K: a real gain
    assert _covers(est["oracle_gain"]["ci95"], exact["oracle_gain"])
    assert _covers(est["state_share"]["ci95"], exact["state_share"])
    for j in range(len(CHOICES)):
        assert _covers(est["mean_effects"][j]["ci95"], exact["mean_effects"][j], slack=1e-6)


def test_on_a_null_process_the_cross_fitted_gains_cover_zero_and_in_sample_does_not():
    """With no planning gain at all (curvature 0) every K is the same: the exact oracle
    gain and heterogeneity are 0. The cross-fitted oracle and feature gains cover 0;
    the in-sample oracle (cross-fitting dropped) is biased up, its CI far above 0: the
    test the estimator must pass, and what a broken one fails."""
    params = TestbedParams(curvature=0.0)
    exact = one_step_answers(CONFIG, params, SCHEDULE, DECISION, CHOICES)
    assert exact["oracle_gain"] == 0.0 and exact["heterogeneity_sd"] == 0.0
    scores, feats = known_answer.testbed_forks(
        CONFIG, params, SCHEDULE, DECISION, CHOICES, runs=128,
                                  replicates=4, common_random_numbers=False, seed=3)
    est = analysis.analyse(scores, OWN, {"paper": feats, "none": np.zeros((128, 0))})
    assert _covers(est["oracle_gain"]["ci95"], 0.0)
    assert _covers(est["feature_gain"]["paper"]["ci95"], 0.0)
    assert _covers(est["feature_gain"]["none"]["ci95"], 0.0)
    assert est["oracle_gain_in_sample"]["ci95"][0] > 10.0
    assert est["heterogeneity"]["ci95"][0] == 0.0
    assert est["heterogeneity"]["p"] > 0.01


def test_the_exact_state_share_matches_a_large_sample():
    params = TestbedParams()
    exact = one_step_answers(CONFIG, params, SCHEDULE, DECISION, CHOICES)
    scores, _ = known_answer.testbed_forks(
        CONFIG, params, SCHEDULE, DECISION, CHOICES, runs=2048,
                              replicates=2, common_random_numbers=False, seed=11)
    between, within = analysis._variance_components(scores)
    assert abs(between / (between + within) - exact["state_share"]) < 0.03


def test_the_leave_one_out_ridge_is_the_refit_without_the_run():
    """The closed form (Sherman-Morrison) equals refitting without each run, also with
    bootstrap weights (all copies of a run left out together)."""
    rng = np.random.default_rng(0)
    effects, features = rng.normal(size=(12, 3)), rng.normal(size=(12, 4))
    effects[:, 1] = 0.0  # the own K's column
    weights = rng.integers(1, 4, size=12).astype(float)
    x = analysis._design_matrix(features, weights)
    penalty = analysis.RIDGE * np.eye(x.shape[1])
    penalty[0, 0] = 0.0
    got = analysis.leave_one_out_predictions(effects, features, weights)
    for i in range(12):
        w = weights.copy()
        w[i] = 0.0
        beta = np.linalg.solve(x.T @ (w[:, None] * x) + penalty, x.T @ (w[:, None] * effects))
        np.testing.assert_allclose(got[i], x[i] @ beta, rtol=1e-9, atol=1e-9)


def test_load_scores_reads_the_lanes_in_the_studys_order(tmp_path):
    """Lanes are (K, run, replicate) in that order; `load_scores` gives [run, K, replicate]."""
    import dataclasses

    from experiments.headroom import study
    from experiments.study import checkpoint

    design = study.Design(schedule="K=16", schedule_rollout_lengths=(16, 16, 16),
                          decisions=(2,), rollout_lengths=((0, 8, 16),), runs=3,
                          replicates=2, common_random_numbers=True)
    out = str(tmp_path)
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump({"design": dataclasses.asdict(design), "headroom": {}}, f)
    lanes = np.arange(design.lanes(0), dtype=np.float64)
    checkpoint.save(os.path.join(out, study.CKPT),
                    {"scores": {"2": lanes}, "features": {"2": {"paper": np.zeros((3, 5))}},
                     "seconds": {}})
    scores = study.load_scores(out)["scores"][2]
    assert scores.shape == (3, 3, 2)
    for i in range(3):
        for k in range(3):
            for r in range(2):
                assert scores[i, k, r] == k * 3 * 2 + i * 2 + r


def test_the_estimators_refuse_bad_shapes():
    with pytest.raises(ValueError, match=r"\[runs, K, replicates\]"):
        analysis.mean_effects(np.zeros((4, 3)), 0)
    with pytest.raises(ValueError, match="even number of replicates"):
        analysis.oracle_gain(np.random.default_rng(0).normal(size=(4, 3, 3)), 0)
    with pytest.raises(ValueError, match="outside"):
        analysis.mean_effects(np.zeros((4, 3, 2)), 3)


def test_the_power_rule_in_closed_form():
    # SE = 10 / 2.8016 = 3.569; (0 + 57^2 / 4) / 3.569^2 = 63.8 -> 64 runs
    assert analysis.required_runs(57.0 ** 2, 0.0, 4, 10.0) == 64
    assert analysis.required_runs(57.0 ** 2, 0.0, 4, 10.0, multiple=24) == 72
    # heterogeneity does not shrink with replicates
    assert analysis.required_runs(0.0, 20.0 ** 2, 100, 10.0) == 32
    small = analysis.detectable_heterogeneity(1600.0, 64, 4, 4)
    assert small < analysis.detectable_heterogeneity(1600.0, 32, 4, 4)
    assert 0 < small < 40


# ---- the CLI at smoke scale ------------------------------------------------------------

ARGS = ["--env", "gymnax:CartPole-v1", "--preset", "smoke", "--schedule", "K=16",
        "--runs", "2", "--replicates", "2", "--batch-size", "4", "--decisions", "1", "3",
        "--no-progress"]


def _headroom(args, env, **kw):
    return subprocess.run([sys.executable, "-m", "experiments.headroom", *args], cwd=REPO,
                          env=env, capture_output=True, text=True, **kw)


def _scores(out):
    from experiments.study import checkpoint

    saved = checkpoint.load(os.path.join(out, "checkpoint.msgpack"), readonly=True)
    return {k: np.asarray(v) for k, v in dict(saved["scores"]).items()}


@pytest.fixture(scope="module")
def finished(run_env, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("headroom") / "cartpole")
    done = _headroom([*ARGS, "--out", out], run_env, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, done


def test_the_cli_runs_a_gymnax_env_end_to_end(finished):
    out, done = finished
    text = open(os.path.join(out, "headroom.md")).read()
    assert "## Decision 1" in text and "## Decision 3" in text and "**Headline** (finished" in text
    reported = json.load(open(os.path.join(out, "headroom.json")))
    assert set(reported["decisions"]) == {"1", "3"}
    assert reported["design"]["rollout_lengths"] == [[0, 8, 16, 32], [0, 8, 16, 32]]
    for rows in reported["decisions"].values():
        assert len(rows["mean_effects"]) == 4 and "oracle_gain" in rows
    scores = _scores(out)
    assert all(v.shape == (16,) and np.all(np.isfinite(v)) for v in scores.values())
    assert done.stdout.count("batch") == 8  # 2 decisions x 16 forks / 4 per batch


def test_resume_after_sigkill_is_exact_and_a_finished_study_is_not_redone(
        finished, run_env, tmp_path, capsys):
    """Killed after a batch line, the study resumes where it stopped, to the finished
    study's scores bit for bit. It forks at decision 1 alone: a fork's keys depend on its
    run, decision and replicate, not on the other decisions, so its scores are the
    finished study's decision 1 (and half the forks cost half the time). Finished, the
    study computes nothing when run again; status counts its forks (both in-process)."""
    from experiments.headroom.__main__ import main

    out, _ = finished
    args = [*ARGS[:ARGS.index("--decisions") + 2], *ARGS[ARGS.index("--decisions") + 3:],
            "--out", str(tmp_path / "killed")]
    assert args.count("--decisions") == 1 and "3" not in args
    proc = subprocess.Popen([sys.executable, "-m", "experiments.headroom", *args],
                            cwd=REPO, env=run_env, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    for line in proc.stdout:
        if "decision 1 batch 2/4" in line:  # a batch line: its checkpoint is written
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=600)
    again = args[-1]
    assert sorted(map(str, _scores(again))) == ["1"]
    resumed = _headroom(args, run_env, timeout=900)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "decision 1 batch 1/4" not in resumed.stdout  # resumed, not redone
    assert "decision 1 batch 4/4" in resumed.stdout
    assert _scores(out)["1"].tobytes() == _scores(again)["1"].tobytes()
    capsys.readouterr()
    assert main([*args, "--stage", "all"]) == 0
    assert "batch" not in capsys.readouterr().out
    assert main([*args, "--stage", "status"]) == 0
    assert "decision 1: K [0, 8, 16, 32], 16/16 forks" in capsys.readouterr().out


def test_the_cli_refuses_bad_input_in_one_line(tmp_path, finished, capsys):
    """In-process (`main`): each refusal is exit 2 with one line naming the problem,
    before anything is computed."""
    from experiments.headroom.__main__ import main

    out, _ = finished
    cases = [
        (["--replicates", "3"], "replicates must be even"),
        (["--decisions", "4"], "outside [1, 3]"),
        (["--rollout-lengths", "0", "8"], "lack the schedule's own K"),
        (["--schedule", "K=7"], "unknown schedule"),
        (["--runs", "4", "--out", out], "holds another headroom study"),
    ]
    for extra, message in cases:
        assert main([*ARGS, "--out", str(tmp_path / "x"), "--stage", "prepare", *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, (extra, err)
    no_schedule = [a for a in ARGS if a not in ("--schedule", "K=16")]
    assert main([*no_schedule, "--out", str(tmp_path / "y")]) == 2
    assert "--schedule is required" in capsys.readouterr().err


def test_the_design_from_a_pilot_is_recorded_before_any_fork(finished, run_env, tmp_path):
    pilot, _ = finished
    main = str(tmp_path / "main")
    got = _headroom([*ARGS, "--pilot", pilot, "--out", main, "--stage", "prepare",
                     "--effect", "50"], run_env, timeout=120)
    assert got.returncode == 0, got.stderr
    record = json.load(open(os.path.join(main, "config.json")))
    power = record["power"]
    assert power["rule"] and power["analysis"] and power["pilot"] == pilot
    assert record["design"]["runs"] == power["runs"] >= 32
    assert record["design"]["replicates"] == 4
    assert power["predicted_se"] <= power["target_se"] + 1e-9
    assert not os.path.exists(os.path.join(main, "checkpoint.msgpack"))


def _fake_headroom(config, params, decisions, ks, choices, se=0.5):
    """A headroom.json's rows as a study would report the testbed ``params`` exactly
    (1-based decisions), each measured with SE ``se``."""
    from experiments.headroom.calibrate import exact_rows

    design = {"schedule_rollout_lengths": [int(k) for k in ks]}
    reported = {"design": design, "decisions": {  # each K set holds the schedule's own
        str(d): {"rollout_lengths": sorted({*choices, int(ks[d - 1])})} for d in decisions}}
    exact = exact_rows(config, params, reported)
    for d, rows in reported["decisions"].items():
        sd = exact[d]["heterogeneity_sd"]
        rows["heterogeneity"] = {"sd": sd, "variance": sd ** 2,
                                 "ci95": [max(sd - 1.96 * se, 0.0), sd + 1.96 * se]}
        rows["feature_gain"] = {"paper": {"mean": exact[d]["error_feature_gain"], "se": se}}
    return reported


def test_the_calibration_recovers_the_knobs_of_a_known_testbed():
    """`experiments.headroom.calibrate`: rows measured from a testbed of known
    center_step and reveal_noise give back both (the schedules' means, which say nothing
    of them, from the committed Acrobot calibration)."""
    from experiments import testbed as et
    from experiments.headroom import calibrate

    path = os.path.join(REPO, "runs", "testbed", "calibration.json")
    config, base = et.load_calibration(path)
    moments = json.load(open(path))["moments"]
    truth, _ = et.fit_effects(config, moments, base, center_step=2.0)
    truth = truth.replace(reveal_noise=40.0)
    reported = _fake_headroom(config, truth, (2, 5, 8, 11), SCHEDULE, (0, 8, 32))
    grid = (0.0, 1.0, 1.5, 2.0, 2.5, 3.0)
    steps = calibrate.fit_center_step(config, moments, base, reported, grid)
    assert steps["point"] == 2.0
    assert steps["confidence_set"][0] <= 2.0 <= steps["confidence_set"][1]
    assert steps["confidence_set"] != [0.0, 3.0]  # the rows do narrow it
    reveal = calibrate.fit_reveal_noise(config, steps["params"], reported)
    assert reveal["point"] == 40.0


def test_the_calibration_cli_and_the_figure_read_committed_pilots(tmp_path):
    """`python -m experiments.headroom.calibrate --no-predict` on the committed MountainCar
    pilot writes its fit and table; `tools.headroom_figure` draws the pilots, and both
    refuse a directory without a report in one line."""
    from experiments.headroom import calibrate
    from tools import headroom_figure

    pilot = os.path.join(REPO, "runs", "headroom-mountaincar-pilot")
    out = str(tmp_path / "fit")
    assert calibrate.main(["--headroom", pilot, "--study", os.path.join(
        REPO, "runs", "mountaincar-paper-projection"), "--population", os.path.join(
        REPO, "runs", "population-mountaincar"), "--out", out, "--no-predict",
        "--center-steps", "0", "1", "2"]) == 0
    record = json.load(open(os.path.join(out, "calibration.json")))
    assert record["decisions"] == ["6"] and record["predictions"] == {}
    assert [p["center_step"] for p in record["center_step_profile"]] == [0.0, 1.0, 2.0]
    assert record["config"]["num_phases"] == 15  # the study's shape, not Acrobot's
    text = open(os.path.join(out, "prediction.md")).read()
    assert "| 6 |" in text and "population -4.1" in text
    png = headroom_figure.figure([pilot, os.path.join(REPO, "runs",
                                                      "headroom-acrobot-pilot")],
                                 str(tmp_path / "h.png"))
    assert os.path.getsize(png) > 10_000
    assert headroom_figure.main([str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert calibrate.main(["--headroom", str(tmp_path), "--study", "x", "--out", out]) == 2


def test_the_calibrations_verdict_is_the_rules_overlap_at_each_budget():
    """The prediction at the point estimate predicts the real result when its CI overlaps
    the real row's at every budget that has one (ends touching count); no verdict before
    the point's prediction exists."""
    from experiments.headroom import calibrate

    def record(ci500, ci2000, real500=(-7.5, -0.7), real2000=(-13.9, 0.1)):
        rows = [{"mean": sum(c) / 2, "ci95": list(c)} for c in (ci500, ci2000)]
        return {"predictions": {"center_step=5": {"role": "point", "budgets": [500, 2000],
                                                  "minus_best_schedule": rows}},
                "real": {"population_500": {"ci95": list(real500)},
                         "paper_meta_2000": {"ci95": list(real2000)}}}

    assert calibrate.verdict(record((-10.9, -7.9), (-11.5, -8.0))) == {
        "per_budget": {500: False, 2000: True}, "predicts": False}
    assert calibrate.verdict(record((-7.5, -5.0), (0.1, 3.0)))["predicts"]
    assert not calibrate.verdict(record((-6.0, -5.0), (0.2, 3.0)))["predicts"]
    missing = record((-6.0, -5.0), (-2.0, 3.0))
    del missing["real"]["paper_meta_2000"]
    assert calibrate.verdict(missing) == {"per_budget": {500: True}, "predicts": True}
    missing["predictions"]["center_step=5"]["role"] = "low"
    assert calibrate.verdict(missing) is None

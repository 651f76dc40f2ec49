"""The ablation driver (experiments.ablation): a smoke ablation end to end, its resume and
refusals, and the selection rule on hand-made criteria."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

from experiments.ablation import report as ablation_report
from experiments.ablation.design import BASELINE, cells
from experiments.ablation.study import AblationConfig

from helpers import REPO


def _ablation(args, env):
    return subprocess.run([sys.executable, "-m", "experiments.ablation", *args], cwd=REPO,
                          env=env, capture_output=True, text=True)


def test_smoke_ablation_end_to_end_resume_and_refusals(tmp_path, run_env):
    out = str(tmp_path / "ablation-mountaincar-smoke")
    args = ["--env", "mountaincar", "--preset", "smoke", "--runs", "2", "--batch-size", "2",
            "--variants", "as-is", "--rollout-lengths", "0", "16", "--out", out,
            "--no-progress"]
    first = _ablation(args, run_env)
    assert first.returncode == 0, first.stderr
    assert "K=0 batch 1/1" in first.stderr + first.stdout
    with open(os.path.join(out, "config.json")) as f:
        record = json.load(f)
    assert record["rule"].startswith("Selection rule") and record["cells"] == ["K=0", "as-is K=16"]
    assert record["env_preset"] == "paper-train" and record["git_commit"]
    with open(os.path.join(out, "ablation.json")) as f:
        report = json.load(f)
    assert set(report["analysis"]["per_cell"]) == {"K=0", "as-is K=16"}
    assert report["decision"] is None  # the other env's ablation is not there
    assert "kstep_state_error_16" in report["analysis"]["diagnostics"]["as-is K=16"]
    with open(os.path.join(out, "phases.csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 2 * 3 and "stats.terminal_recall" in rows[0]
    text = open(os.path.join(out, "ablation.md")).read()
    assert "Selection rule" in text and "Pending" in text
    for png in ("diagnostics_by_variant.png", "diagnostics_as_is.png"):
        assert os.path.getsize(os.path.join(out, "figures", png)) > 1000
    # The same command again: nothing left to compute, only the report.
    again = _ablation(args, run_env)
    assert again.returncode == 0, again.stderr
    assert "batch 1/1" not in again.stderr + again.stdout
    # Other options on the same directory are refused before any compute.
    other = _ablation([a if a != "16" else "32" for a in args], run_env)
    assert other.returncode == 2 and "different ablation" in other.stderr


def _variants(criteria_and_diffs):
    return {v: {"criterion": {"mean": c, "se": 1.0, "ci95": [c - 2, c + 2]},
                **({} if v == BASELINE else {"criterion_vs_as_is": {"mean": d, "se": se}})}
            for v, (c, d, se) in criteria_and_diffs.items()}


def test_rule_takes_the_best_candidate_only_if_it_beats_as_is_by_two_se():
    envs = {"mountaincar": _variants({"as-is": (0, 0, 0), "projection": (10, 10, 4),
                                      "known-termination": (50, 50, 1)}),
            "acrobot": _variants({"as-is": (0, 0, 0), "projection": (12, 12, 5),
                                  "known-termination": (50, 50, 1)})}
    decision = ablation_report.decide(envs)
    assert decision["chosen"] == "projection"  # known termination is never a candidate
    assert decision["beats_as_is_on"] == ["acrobot", "mountaincar"]
    envs["mountaincar"]["projection"]["criterion_vs_as_is"]["se"] = 6.0
    envs["acrobot"]["projection"]["criterion_vs_as_is"]["se"] = 7.0
    decision = ablation_report.decide(envs)
    assert decision["chosen"] == BASELINE and decision["best_candidate"] == "projection"


def test_cells_run_k0_once_then_each_variant():
    config = AblationConfig(variants=("as-is", "projection"), rollout_lengths=(0, 16, 32))
    assert [c[0] for c in cells(config)] == ["K=0", "as-is K=16", "as-is K=32",
                                             "projection K=16", "projection K=32"]

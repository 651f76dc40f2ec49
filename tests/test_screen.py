"""The metareasoner screen's rule (experiments.screen.verdict) on hand-made scores, its
commands, and how the probe (tools.meta_probe, which scores its cells) reads a study's
configs. The probe end to end: tests/test_cli.py."""

from __future__ import annotations

import os

import numpy as np

from experiments import screen
from experiments.probe import RANDOM, SCHEDULES

PAPER = "META acrobot-paper-projection"
COMBINATION = screen.COMBINATION


def _noise(seed, n=32):
    return np.random.default_rng(seed).normal(0.0, 1.0, n)


def _probes(cells_train: dict, cells_validation: dict):
    """P and V scores: RANDOM at -150 on P; the schedules at -140 .. -135 on V (K=32 the
    best at -130), the paper's META at -133 on V; cells at the given means (+ noise)."""
    train = {RANDOM: -150 + _noise(0)}
    validation = {s: -140 + i + _noise(1 + i) for i, s in enumerate(SCHEDULES)}
    validation["K=32"] = -130 + _noise(9)
    validation[PAPER] = -133 + _noise(10)
    for i, (cell, mean) in enumerate(cells_train.items()):
        train[f"META {cell}"] = mean + _noise(20 + i)
    for i, (cell, mean) in enumerate(cells_validation.items()):
        validation[f"META {cell}"] = mean + _noise(40 + i)
    return train, validation


def _per_cell(*means):
    """``{cell: mean}`` for the base and single-factor cells, in `screen.CELLS` order."""
    return dict(zip(screen.CELLS, means))


def test_rule_picks_the_cell_that_learned_and_carries_over():
    # base learned but stays below the schedules; exploring starts learned and beats the
    # paper's META and the best schedule on V; domain randomisation beats them on V but
    # did not learn; model error learned, beats base, not the best schedule.
    train, validation = _probes(_per_cell(-140, -135, -150, -140),
                                _per_cell(-138, -125, -120, -132))
    v = screen.verdict("acrobot", train, validation)
    assert v["best_schedule_on_validation"] == "K=32"
    cells = v["cells"]
    assert [cells[c]["learned"] for c in screen.CELLS] == [True, True, False, True]
    assert cells["exploring-starts"]["carries_over"]
    assert cells["domain-randomisation"]["carries_over"]
    assert not cells["model-error"]["carries_over"]
    assert v["helping_factors"] == ["exploring-starts", "domain-randomisation", "model-error"]
    # Two or more factors help: the combination must be trained before a winner.
    assert v["needs_combination"] and v["winner"] is None and v["missing"] == ["combination"]
    assert screen.combination_options(v["helping_factors"]) == [
        "--meta.exploring-starts", "--meta.domain-randomisation",
        "--meta.model-error-features"]
    # The combination learned but scores below exploring starts on V: ES wins (DR, higher
    # on V, did not learn).
    train["META combination"] = -136 + _noise(60)
    validation["META combination"] = -128 + _noise(61)
    v = screen.verdict("acrobot", train, validation)
    assert v["winner"] == "exploring-starts"
    train["META combination"] = -130 + _noise(60)
    validation["META combination"] = -122 + _noise(61)
    assert screen.verdict("acrobot", train, validation)["winner"] == COMBINATION


def test_rule_says_none_when_nothing_carries_over():
    train, validation = _probes(_per_cell(-140, -140, -140, -140),
                                _per_cell(-138, -136, -150, -150))
    v = screen.verdict("acrobot", train, validation)
    assert v["helping_factors"] == ["exploring-starts"] and not v["needs_combination"]
    assert v["winner"] == "none"


def test_rule_waits_for_missing_rows():
    train, validation = _probes({"base": -140}, {"base": -138})
    v = screen.verdict("acrobot", train, validation)
    assert v["winner"] is None and set(v["missing"]) == {*screen.FACTORS, COMBINATION}


def test_commands():
    train = screen.train_command("mountaincar", "model-error",
                                 screen.CELLS["model-error"])
    assert train[1:] == ["-m", "experiments.run", "--env", "mountaincar", "--approaches",
                         "META", "--stage", "train", "--meta-episodes", "500", "--seed", "1",
                         "--out", "runs/screen-mountaincar/model-error", "--no-progress",
                         "--meta.model-error-features"]
    on_train, on_validation = screen.probe_commands("acrobot", ["base"])
    assert on_train[-1] == "runs/probe-acrobot-paper-train"
    assert "--randomised" in on_validation and on_validation[3] == "runs/acrobot-paper-projection"
    # Every cell's options parse as a study (the options exist and validate).
    from experiments.run import parse

    for cell, options in screen.CELLS.items():
        config = parse(["--env", "acrobot", "--approaches", "META", *options])
        assert config.meta.exploring_starts == (cell == "exploring-starts")
        assert config.meta.domain_randomisation == (cell == "domain-randomisation")
        assert config.meta.model_error_features == (cell == "model-error")


def test_config_from_record_round_trips_and_refuses_unknown_fields():
    """tools.meta_probe rebuilds a study's configs from its config.json record: the
    record of a config gives that config back (nested configs, tuples); a field the
    record lacks keeps its default; a field the class lacks is refused."""
    import dataclasses
    import json

    import pytest

    from rlmeta.dyna import DynaConfig
    from rlmeta.meta import MetaConfig
    from experiments.probe import config_from_record

    dyna = DynaConfig.paper("acrobot")
    record = json.loads(json.dumps(dataclasses.asdict(dyna)))
    assert config_from_record(DynaConfig, record) == dyna
    meta = MetaConfig(batch_size=2, exploring_starts=True)
    old = json.loads(json.dumps(dataclasses.asdict(meta)))
    del old["exploring_starts"]  # a record written before the field existed
    assert config_from_record(MetaConfig, old) == dataclasses.replace(meta,
                                                                     exploring_starts=False)
    with pytest.raises(ValueError, match="MetaConfig has no field"):
        config_from_record(MetaConfig, {**old, "nope": 1})


def test_dry_run_prints_every_stage_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert screen.main(["--env", "mountaincar", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[3] for line in lines] == ["experiments.run"] * 4 + [
        "tools.meta_probe"] * 2
    assert not os.listdir(tmp_path)
    # From a pinned worktree every directory is under --runs-dir (the main checkout's).
    assert screen.main(["--env", "acrobot", "--dry-run", "--runs-dir", "/x/runs"]) == 0
    paths = [t for line in capsys.readouterr().out.splitlines() for t in line.split()
             if "/" in t]
    assert paths and all(p.startswith("/x/runs/") for p in paths)


def _write_probes(train: dict, validation: dict) -> None:
    """The two probes' probe.json (as `experiments.probe.report` writes them) under runs/."""
    import json

    for directory, scores in (("runs/probe-acrobot-paper-train", train),
                              ("runs/screen-acrobot/validation", validation)):
        os.makedirs(directory, exist_ok=True)
        with open(os.path.join(directory, "probe.json"), "w") as f:
            json.dump({"probe": {"runs": 32},
                       "scores": {r: s.tolist() for r, s in scores.items()}}, f)


def test_report_records_the_rule_first_and_applies_it(tmp_path, monkeypatch):
    """screen.md from the probes' probe.json files: the rule as recorded when the
    screen started (config.json, written once), every scored cell, the verdict."""
    import json

    monkeypatch.chdir(tmp_path)
    record = screen.prepare("acrobot")
    assert record["rule"] == screen.RULE and record["screen"]["meta_episodes"] == 500
    assert set(record["validation_envs"]["ranges"]) >= {"gravity", "link_mass_1"}
    train, validation = _probes(_per_cell(-140, -140, -140, -140),
                                _per_cell(-138, -136, -150, -150))
    _write_probes(train, validation)
    text = screen.report("acrobot")
    assert screen.RULE in text and "Winner: none." in text
    assert "| exploring-starts |" in text and "Best schedule on V: K=32." in text
    with open("runs/screen-acrobot/screen.json") as f:
        assert json.load(f)["verdict"]["winner"] == "none"
    assert "experiments.run" not in text  # no winner: no winner's study
    # The record is not rewritten: the rule stays as it was when the screen started.
    assert screen.prepare("acrobot")["created"] == record["created"]
    # With a winner the report gives its study's two commands.
    train, validation = _probes(_per_cell(-140, -135, -150, -140),
                                _per_cell(-138, -125, -150, -150))
    _write_probes(train, validation)
    text = screen.report("acrobot")
    assert "Winner: exploring-starts." in text
    assert ("python -m experiments.run --env acrobot --approaches META "
            "--meta.exploring-starts --out runs/acrobot-meta-exploring-starts --stage report "
            "--compare-to runs/acrobot-paper-projection") in text


def test_winner_study_scores_meta_on_the_paper_study_evaluation_seeds():
    """The winner's command is the paper's study with the cell's options and META alone:
    the same evaluation seeds as the paper study (so its heuristic rows pair with the new
    META), meta-trained at the paper study's scale and seed."""
    import json

    from experiments.run import parse
    from experiments.study.config import identity
    from experiments.study.stages import evaluation_seeds_match

    for env in ("acrobot", "mountaincar"):
        with open(os.path.join("runs", f"{env}-paper-projection", "config.json")) as f:
            paper = json.load(f)["study"]
        helping = ["exploring-starts", "model-error"]
        for cell in [*screen.FACTORS, COMBINATION]:
            study, report = screen.winner_commands(env, cell, helping)
            assert study[1:3] == ["-m", "experiments.run"] and report[-2:] == [
                "--compare-to", f"runs/{env}-paper-projection"]
            config = parse(study[3:])
            assert config.approaches == ("META",) and config.out == f"runs/{env}-meta-{cell}"
            assert evaluation_seeds_match(paper, identity(config)), (env, cell)
            for field in ("seed", "meta_episodes", "eval_runs"):
                assert identity(config)[field] == paper[field], field
            assert config.meta.exploring_starts == (cell in ("exploring-starts", COMBINATION))
            assert config.meta.model_error_features == (cell in ("model-error", COMBINATION))
            assert config.meta.domain_randomisation == (cell == "domain-randomisation")


def test_status_reads_cells_and_probes_without_writing(tmp_path, monkeypatch):
    """--stage status: not started before config.json; then each cell's meta-batches,
    each probe's finished rows of the screen, the verdict so far; nothing written."""
    import json

    from experiments.study import checkpoint

    monkeypatch.chdir(tmp_path)
    assert screen.main(["--env", "acrobot", "--stage", "status"]) == 0
    assert not os.listdir(tmp_path)
    assert screen.status("acrobot") == "runs/screen-acrobot: not started (no config.json)"
    screen.prepare("acrobot")
    base = "runs/screen-acrobot/base"
    os.makedirs(os.path.join(base, "train"))
    with open(os.path.join(base, "config.json"), "w") as f:
        json.dump({"study": {"env": "acrobot", "preset": "paper", "approaches": ["META"],
                             "meta": {"batch_size": 10}, "meta_episodes": 500,
                             "eval_runs": 100}, "created": "t0", "git_commit": "abc"}, f)
    checkpoint.save(os.path.join(base, "train", "checkpoint.msgpack"), {
        "next_batch": 3, "meta": {}, "records": {"score": np.full(30, -120.0),
                                                 "rollout_lengths": np.full((30, 10), 4)}})
    probe = "runs/probe-acrobot-paper-train"
    os.makedirs(probe)
    with open(os.path.join(probe, "config.json"), "w") as f:
        json.dump({"probe": {"runs": 2}}, f)
    checkpoint.save(os.path.join(probe, "checkpoint.msgpack"), {"results": {
        "META base": {"score": np.zeros(2)}, "META model-error": {"score": np.zeros(1)},
        RANDOM: {"score": np.zeros(2)}}})
    before = sorted(os.path.join(d, f) for d, _, fs in os.walk(tmp_path) for f in fs)
    text = screen.status("acrobot")
    assert sorted(os.path.join(d, f) for d, _, fs in os.walk(tmp_path) for f in fs) == before
    lines = text.splitlines()
    assert lines[0].startswith("runs/screen-acrobot: acrobot screen, started ")
    assert "cell base: train: 3/50 meta-batches (30 of 500 meta-episodes)" in lines
    assert "  mean score per 100 meta-episodes (the last over 30): -120.0" in lines
    assert "cell exploring-starts: not started" in lines
    assert not any(line.startswith("evaluate") for line in lines)
    assert ("probe on paper-train (runs/probe-acrobot-paper-train): 1/4 of the screen's "
            "rows; left: META exploring-starts, META domain-randomisation, "
            "META model-error") in lines  # model-error has 1 of its 2 runs
    assert any(line.startswith("probe on validation envs (runs/screen-acrobot/validation): "
                               "0/12 ") for line in lines)
    assert lines[-1] == "verdict: not decided yet (cells scored: none)"

"""Bad input and faults: every config field range-checked, output-path errors,
no space left while checkpointing, one process per study directory, code fingerprint.

All in-process and before any jit compile: the study stages are replaced by stubs where a
command would reach them.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest

from experiments import run
from experiments.ablation import study as ablation
from experiments.study import checkpoint, fingerprint, output, presets, resume
from experiments.study import config as study_config
from experiments.study import stages as study_stages
from experiments.study.lock import LOCK_NAME, LockedError, StudyLock
from helpers import REPO, no_space_for
from rlmeta import dyna as dyna_module
from rlmeta.dyna import PAPER_TOTAL_STEPS, DynaConfig

SMOKE = ["--env", "mountaincar", "--preset", "smoke", "--no-progress"]


# ---------------------------------------------------------------- config checks


def _numeric_fields(obj, prefix=""):
    """(dotted path, current value) of every numeric field, recursing into configs."""
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        path = prefix + field.name
        if dataclasses.is_dataclass(value):
            yield from _numeric_fields(value, path + ".")
        elif isinstance(value, bool) or value is None or isinstance(value, str):
            continue
        elif isinstance(value, (int, float)):
            yield path, value
        elif isinstance(value, tuple) and value and all(isinstance(v, int) for v in value):
            yield path, value  # hidden sizes


def _leaf_fields(obj, prefix=""):
    """Dotted path of every field that is not itself a config."""
    for field in dataclasses.fields(obj):
        value = getattr(obj, field.name)
        if dataclasses.is_dataclass(value):
            yield from _leaf_fields(value, prefix + field.name + ".")
        else:
            yield prefix + field.name


# The fields that are not numbers (choices, flags, names), by their last component;
# a field of a new kind fails the walk below until it is listed here or walked.
NOT_NUMERIC = {"env", "preset", "out", "stage", "approaches", "progress",
               "coordinator_address", "allow_code_change", "compare_to", "loss", "enabled",
               "project_observations", "known_termination", "diagnostics", "terminal_loss",
               "terminal_threshold", "train_env_params", "test_env_params",
               "exploring_starts", "domain_randomisation", "model_error_features",
               "rollout_length_actions"}


def _replace(obj, path, value):
    """``obj`` with the field at dotted ``path`` set to ``value``, rebuilt bottom-up (so
    every enclosing config's ``__post_init__`` runs too)."""
    head, _, rest = path.partition(".")
    new = _replace(getattr(obj, head), rest, value) if rest else value
    return dataclasses.replace(obj, **{head: new})


def _generic_bad(value):
    if isinstance(value, tuple):
        return [(0,), (value[0], -3)]
    if isinstance(value, int):
        return [-1, 1.5]  # every count is >= 0; a count must be an integer
    return [math.nan, math.inf, -1.0]


# Bad values a generic one does not reach (upper bounds, zero where zero is invalid).
SPECIFIC_BAD = {
    "seed": [study_config.MAX_SEED + 1, 2**32],
    "meta_episodes": [0, 3], "eval_runs": [0, 3], "eval_batch_size": [0, 4],
    "num_processes": [0, 2], "process_id": [1],
    "dyna.total_steps": [0, 601], "dyna.phase_steps": [0, 7, 1200],
    "dyna.max_rollout_length": [65],
    "dyna.epsilon_start": [1.5], "dyna.epsilon_end": [1.01], "dyna.rollout_epsilon": [2.0],
    "dyna.epsilon_decay_steps": [0], "dyna.max_episodes_per_phase": [0],
    "dyna.final_eval_episodes": [0], "dyna.diagnostic_sequences": [0],
    "dyna.dqn.learning_rate": [0.0], "dyna.dqn.discount": [0.0, 1.5],
    "dyna.dqn.batch_size": [0], "dyna.dqn.target_update_period": [0],
    "dyna.model.learning_rate": [0.0], "dyna.model.batch_size": [0],
    "dyna.model.max_epochs": [0], "dyna.model.validation_chunk": [0],
    "dyna.model.delta_hidden": [(32, 0)],
    "dyna.model.compaction.lanes": [0], "dyna.model.compaction.full_width_above": [1.5],
    "meta.dqn.learning_rate": [0.0], "meta.dqn.discount": [1.0001],
    "meta.epsilon_start": [1.5], "meta.epsilon_end": [7.0],
    "meta.epsilon_decay_episodes": [0], "meta.target_copy_episodes": [0],
    "meta.batch_size": [0, 3], "meta.reward_scale": [0.0],
    "meta.replay_capacity": [0, 11],
}


def test_every_numeric_field_rejects_bad_values():
    base = presets.preset_config("mountaincar", "smoke")
    fields = dict(_numeric_fields(base))
    # The walk sees every field: numbers, or a known non-numeric kind.
    others = {p for p in _leaf_fields(base) if p not in fields}
    assert {p.rsplit(".", 1)[-1] for p in others} == NOT_NUMERIC, others
    assert len(fields) >= 40
    assert set(SPECIFIC_BAD) <= set(fields), set(SPECIFIC_BAD) - set(fields)
    for prefix in ("dyna.dqn.", "dyna.model.", "dyna.model.compaction.", "meta.dqn.",
                   "meta.", "dyna."):
        assert any(p.startswith(prefix) for p in fields), prefix
    uncovered = []
    for path, value in fields.items():
        bad_values = _generic_bad(value) + SPECIFIC_BAD.get(path, [])
        assert bad_values, path
        for bad in bad_values:
            with pytest.raises(ValueError) as info:
                _replace(base, path, bad)
            message = str(info.value)
            assert "\n" not in message
            # Study-level messages use the option spelling (meta-episodes).
            if path.rsplit(".", 1)[-1] not in message.replace("-", "_"):
                uncovered.append((path, bad, message))
    assert not uncovered, uncovered
    # ... and the base itself, rebuilt the same way with its own values, is accepted.
    for path, value in fields.items():
        _replace(base, path, value)


def test_messages_name_field_range_and_value():
    from rlmeta.dqn import DQNConfig
    from rlmeta.meta import MetaConfig

    with pytest.raises(ValueError, match=r"^dqn.learning_rate must be finite and >= 0, "
                                         r"got -1.0$"):
        DQNConfig(learning_rate=-1.0)
    with pytest.raises(ValueError, match=r"^dqn.discount must be in \(0, 1\], got 1.5$"):
        DQNConfig(discount=1.5)
    with pytest.raises(ValueError, match=r"^meta.epsilon_end must be in \[0, 1\], got nan$"):
        MetaConfig(epsilon_end=math.nan)
    with pytest.raises(ValueError, match="must be a positive integer, got 2.5"):
        MetaConfig(batch_size=2.5)
    DQNConfig(learning_rate=0.0)  # a frozen network is a valid DQN (tests use one) ...
    with pytest.raises(ValueError, match="dyna.dqn.learning_rate must be finite and > 0"):
        study_config.StudyConfig(dyna=DynaConfig(dqn=DQNConfig(learning_rate=0.0)))  # no study


def test_seed_bound_matches_the_evaluation_offset():
    assert study_config.MAX_SEED + study_stages.EVAL_SEED_OFFSET == 2**32 - 1


@pytest.mark.parametrize("env", study_config.ENVS)
@pytest.mark.parametrize("preset", study_config.PRESETS)
def test_every_preset_validates(env, preset):
    config = run.parse(["--env", env, "--preset", preset])
    assert config == presets.preset_config(env, preset)
    study_config.validate(config)


def _recorded(name):
    with open(os.path.join(REPO, "runs", name, "config.json")) as f:
        return json.load(f)


@pytest.mark.parametrize("env", study_config.ENVS)
def test_paper_presets_literal_model_and_model_variant(env, monkeypatch):
    literal = DynaConfig.paper(env, literal=True)
    assert literal == DynaConfig(total_steps=PAPER_TOTAL_STEPS[env])  # every option off
    assert presets.preset_config(env, "paper-literal").dyna == literal
    assert presets.preset_config(env, "paper").dyna == literal.with_model_variant(
        dyna_module.PAPER_MODEL_VARIANT)
    # The committed literal studies resume under paper-literal (their record predates it).
    assert study_config.identity_differences(_recorded(f"{env}-paper")["study"],
                                    run.parse(["--env", env, "--preset", "paper-literal"])) == []
    # Once the rule picks a variant, the paper preset is that model, in its own directory;
    # the literal study, its ablation base and its directory stay as they are.
    monkeypatch.setattr(dyna_module, "PAPER_MODEL_VARIANT", "projection")
    config = run.parse(["--env", env])
    assert config.preset == "paper" and config.dyna.project_observations
    assert output.output_dir(config) == os.path.join("runs", f"{env}-paper-projection")
    assert study_config.identity_differences(_recorded(f"{env}-paper")["study"], config) == [
        "dyna.project_observations"]
    literal_config = run.parse(["--env", env, "--preset", "paper-literal"])
    assert literal_config.dyna == literal
    assert output.output_dir(literal_config) == os.path.join("runs", f"{env}-paper")
    assert ablation.parse(["--env", env]).dyna == literal
    assert DynaConfig.paper(env, project_observations=False) == literal  # overrides last


def test_paper_model_variant_is_the_committed_ablations_pick():
    """`PAPER_MODEL_VARIANT` is what the selection rule picks from the finished, committed
    ablations of both envs (recomputed here from their checkpoints)."""
    from experiments.ablation import report as ablation_report

    criteria = {}
    for env in study_config.ENVS:
        config = ablation.parse(["--env", env])
        out = os.path.join(REPO, "runs", f"ablation-{env}")
        assert ablation.pending(config, out) == [], env
        criteria[env] = ablation_report.analysis(config, ablation.load_results(out))["variants"]
    decision = ablation_report.decide(criteria)
    assert decision["chosen"] == dyna_module.PAPER_MODEL_VARIANT != ablation.BASELINE
    assert decision["beats_as_is_on"]


@pytest.mark.parametrize("env", study_config.ENVS)
def test_committed_ablation_resumes_on_main(env):
    recorded = _recorded(f"ablation-{env}")["ablation"]
    assert study_config.identity_differences(recorded, ablation.parse(["--env", env])) == []


def test_model_variants():
    config = DynaConfig().with_model_variant("projection+balanced+threshold")
    assert config.project_observations and not config.known_termination
    assert (config.model.terminal_loss, config.model.terminal_threshold) == ("balanced", "f1")
    assert DynaConfig().with_model_variant("as-is") == DynaConfig()
    assert DynaConfig().with_model_variant("known-termination").known_termination
    with pytest.raises(ValueError, match="unknown model variant 'x'; valid: as-is, projection,"):
        DynaConfig().with_model_variant("x")


@pytest.mark.parametrize("args, message", [
    (["--dyna.dqn.learning-rate", "-1"],
     "dyna.dqn.learning_rate must be finite and >= 0, got -1.0"),
    (["--dyna.dqn.learning-rate", "nan"], "dyna.dqn.learning_rate must be finite"),
    (["--meta.dqn.learning-rate", "0"], "meta.dqn.learning_rate must be finite and > 0"),
    (["--dyna.model.delta-hidden", "32", "0"], "dyna.model.delta_hidden must be a tuple"),
    (["--meta.dqn.discount", "1.5"], "meta.dqn.discount must be in (0, 1]"),
    (["--dyna.epsilon-end", "-0.1"], "dyna.epsilon_end must be in [0, 1]"),
    (["--seed", "-1"], "seed must be an integer in [0, "),
    (["--meta-episodes", "8"], "meta.replay_capacity (12) must hold every meta-transition"),
])
def test_bad_option_one_line_exit_2_nothing_written(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert run.main([*SMOKE, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err
    assert not out.exists()


# ---------------------------------------------------------------- stubbed stages


@pytest.fixture
def stages(monkeypatch):
    """Replace the study stages by stubs that record their calls (and the lock's owner)."""
    calls = []

    def stub(name):
        def stage(config, out):
            lock = json.load(open(os.path.join(out, LOCK_NAME)))
            calls.append((name, lock["pid"]))
        return stage

    for name in ("train", "evaluate", "report"):
        monkeypatch.setattr(study_stages, name, stub(name))
    return calls


def _finish(out, config):
    """Write train and evaluate checkpoints of a finished study (tiny fake arrays: every
    K is 0)."""
    b = config.meta.batch_size
    decisions = config.dyna.num_phases
    checkpoint.save(os.path.join(out, study_stages.TRAIN_CKPT),
                    {"meta": {}, "next_batch": config.meta_episodes // b,
                     "records": {"score": np.zeros(config.meta_episodes),
                                 "rollout_lengths": np.zeros((config.meta_episodes, decisions)),
                                 "epsilon": np.ones(config.meta_episodes)}})
    checkpoint.save(os.path.join(out, study_stages.EVAL_CKPT),
                    {"results": {a: {"score": np.zeros(config.eval_runs),
                                     "rollout_lengths": np.zeros((config.eval_runs, decisions))}
                                 for a in config.approaches}})


def test_compare_to_refused_before_any_stage(tmp_path, capsys, stages):
    """--compare-to its own directory, or one without evaluation results: exit 2."""
    out = str(tmp_path / "out")
    for other in (out, str(tmp_path / "none")):
        assert run.main([*SMOKE, "--out", out, "--stage", "report", "--compare-to", other]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --compare-to") and err.count("\n") == 1, err
    assert stages == []


def test_compare_to_writes_the_comparison(tmp_path, capsys, monkeypatch):
    """The report stage of a finished study with --compare-to writes comparison.md and
    comparison.json (the table itself: tests/test_report.py)."""
    from experiments.study import report

    monkeypatch.setattr(report, "write_all", lambda *args: None)  # the rest of the report
    before, after = str(tmp_path / "before"), str(tmp_path / "after")
    config = run.parse(SMOKE)
    os.makedirs(before)
    _finish(before, config)
    assert run.main([*SMOKE, "--out", after, "--stage", "report"]) == 3  # nothing scored yet
    _finish(after, config)
    capsys.readouterr()
    assert run.main([*SMOKE, "--out", after, "--stage", "report", "--compare-to", before]) == 0
    assert "| K=0 | 2 / 2 | 0.0 ± 0.0 | 0.0 ± 0.0 | +0.0 ± 0.0 | yes |" in capsys.readouterr().out
    recorded = json.load(open(os.path.join(after, "comparison.json")))
    assert recorded["before"] == before and set(recorded["approaches"]) == set(config.approaches)
    text = open(os.path.join(after, "comparison.md")).read()
    assert "after - before" in text
    # META's schedules and the meta-training of both, side by side.
    assert "| mean K, before | 0.0 |" in text and "| runs at K = 0, after | 100% |" in text
    assert f"| 1-{config.meta_episodes} | 0.0 | 0.0 | 0.0 | 0.0 |" in text
    assert recorded["meta_schedule"]["after"]["overall_mean"] == 0.0
    assert recorded["meta_training_blocks"]["before"]["score"] == [0.0]
    assert "paired" not in recorded["approaches"]["K=0"]  # no config.json in `before`
    # The same evaluation seeds recorded in both: the runs are paired too.
    shutil.copy(os.path.join(after, "config.json"), os.path.join(before, "config.json"))
    assert run.main([*SMOKE, "--out", after, "--stage", "report", "--compare-to", before]) == 0
    recorded = json.load(open(os.path.join(after, "comparison.json")))
    assert recorded["approaches"]["K=0"]["paired"]["n"] == config.eval_runs


def test_status_reads_progress_without_the_lock(tmp_path, capsys, stages, live_pid):
    """--stage status prints the recorded study's progress from its checkpoints, even
    while another process holds the lock, and changes nothing; no study: exit 2."""
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out, "--stage", "status"]) == 2
    assert "no study in" in capsys.readouterr().err
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0  # records the study
    checkpoint.save(os.path.join(out, study_stages.TRAIN_CKPT), {
        "meta": {}, "next_batch": 1,
        "records": {"score": np.array([-100.0, -150.0]),
                    "rollout_lengths": np.array([[0, 2, 4], [2, 2, 2]])}})
    checkpoint.save(os.path.join(out, study_stages.EVAL_CKPT),
                    {"results": {"K=0": {"score": np.array([-120.0, -140.0])}}})
    _lock(out, live_pid)  # a study running now
    before = sorted(os.listdir(out))
    capsys.readouterr()
    assert run.main(["--out", out, "--stage", "status"]) == 0
    text = capsys.readouterr().out
    assert "mountaincar study (smoke preset)" in text and "train: 1/2 meta-batches" in text
    assert "mean score per 100 meta-episodes (the last over 2): -125.0" in text
    assert "mean K per 100 meta-episodes (the last over 2): 2.0" in text
    assert "evaluate K=0: 2/2 runs (mean -130.0 ± 10.0)" in text
    assert "evaluate META: 0/2 runs" in text and "report: not written yet" in text
    assert sorted(os.listdir(out)) == before and stages == [("report", os.getpid())]


# ---------------------------------------------------------------- output path, no space


def test_out_is_an_existing_file(tmp_path, capsys, stages):
    path = tmp_path / "file"
    path.write_text("x")
    assert run.main([*SMOKE, "--out", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == f"error: --out {path} exists and is not a directory\n"
    assert path.read_text() == "x" and not stages


def test_out_impossible_path(capsys, stages):
    assert run.main([*SMOKE, "--out", "/proc/nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot create --out /proc/nope:") and err.count("\n") == 1
    assert not stages


def test_out_unwritable_directory(tmp_path, capsys, monkeypatch, stages):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o500)
    if os.geteuid() == 0:  # root writes anyway: make the lock's creation fail as it would
        real_open = os.open

        def no_write(path, flags, *args):
            if str(path).startswith(str(out)) and flags & os.O_CREAT:
                raise PermissionError(errno.EACCES, "Permission denied", str(path))
            return real_open(path, flags, *args)

        monkeypatch.setattr(os, "open", no_write)
    try:
        assert run.main([*SMOKE, "--out", str(out)]) == 2
    finally:
        out.chmod(0o700)
    err = capsys.readouterr().err
    assert err.startswith(f"error: cannot write to --out {out}:") and err.count("\n") == 1
    assert "Permission denied" in err and os.listdir(out) == [] and not stages


def _no_space(monkeypatch):
    def fsync(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", fsync)


def test_atomic_write_no_space_keeps_previous_and_cleans_up(tmp_path, monkeypatch):
    path = str(tmp_path / "ckpt")
    checkpoint.atomic_write_bytes(path, b"old")
    _no_space(monkeypatch)
    with pytest.raises(OSError) as info:
        checkpoint.atomic_write_bytes(path, b"new")
    assert info.value.errno == errno.ENOSPC and path in str(info.value)
    assert open(path, "rb").read() == b"old"
    assert os.listdir(tmp_path) == ["ckpt"]  # no .tmp-* left


@pytest.mark.parametrize("full", ["checkpoint.msgpack.prev", "checkpoint.msgpack"])
def test_no_space_during_a_stage_exit_3(tmp_path, capsys, monkeypatch, full):
    """The disk full while a checkpoint keeps its previous generation (``.prev``) or
    writes the new one: exit 3, one line naming that file; both files good, the latest
    still the last finished batch (the report stage's files: tests/test_cli.py)."""
    out = tmp_path / "out"
    path = os.path.join(out, study_stages.TRAIN_CKPT)

    def train(config, out):  # two checkpoints written, then the disk is full
        checkpoint.save(path, {"next_batch": 1})
        checkpoint.save(path, {"next_batch": 2})
        no_space_for(monkeypatch, os.path.join("train", full))
        checkpoint.save(path, {"next_batch": 3})

    monkeypatch.setattr(study_stages, "train", train)
    assert run.main([*SMOKE, "--out", str(out)]) == 3
    err = capsys.readouterr().err
    failed = os.path.join(out, "train", full)
    assert err.count("\n") == 1 and err.startswith(f"error: cannot write {failed} (")
    assert "No space left on device" in err and "unchanged" in err
    assert int(checkpoint.load(path)["next_batch"]) == 2
    assert int(checkpoint.load(path + ".prev")["next_batch"]) == (1 if ".prev" in full else 2)
    assert sorted(os.listdir(os.path.dirname(path))) == ["checkpoint.msgpack",
                                                        "checkpoint.msgpack.prev"]
    assert not os.path.exists(os.path.join(out, LOCK_NAME))  # released


# ---------------------------------------------------------------- lock


def _lock(out, pid, host=None):
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, LOCK_NAME), "w") as f:
        json.dump({"pid": pid, "host": host or socket.gethostname()}, f)


@pytest.fixture
def live_pid():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield child.pid
    child.kill()
    child.wait()


def test_second_process_refused(tmp_path, capsys, stages, live_pid):
    out = str(tmp_path / "out")
    _lock(out, live_pid)
    assert run.main([*SMOKE, "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"in use by another process (pid {live_pid}" in err
    assert os.listdir(out) == [LOCK_NAME] and not stages  # the holder's lock is kept
    assert json.load(open(os.path.join(out, LOCK_NAME)))["pid"] == live_pid


def test_lock_of_another_host_refused(tmp_path):
    out = str(tmp_path)
    _lock(out, 1, host="elsewhere.invalid")
    with pytest.raises(LockedError, match="locked by pid 1 on host elsewhere.invalid"):
        StudyLock(out).acquire()


def test_stale_lock_taken_over_and_released(tmp_path, capsys, stages):
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()  # reaped: its pid is not alive
    out = str(tmp_path / "out")
    _lock(out, child.pid)
    assert run.main([*SMOKE, "--out", out]) == 0
    err = capsys.readouterr().err
    assert f"process {child.pid} that locked {out} is not running; taking over" in err
    assert stages == [(name, os.getpid()) for name in ("train", "evaluate", "report")]
    assert sorted(os.listdir(out)) == ["config.json"]  # lock released at the end


def test_lock_released_on_interrupt(tmp_path, monkeypatch):
    def train(config, out):
        raise KeyboardInterrupt

    monkeypatch.setattr(study_stages, "train", train)
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out]) == 130
    assert not os.path.exists(os.path.join(out, LOCK_NAME))


def test_lock_unit(tmp_path):
    out = str(tmp_path)
    with StudyLock(out) as lock:
        assert json.load(open(lock.path)) == {"pid": os.getpid(),
                                              "host": socket.gethostname()}
    assert not os.path.exists(lock.path)
    with open(lock.path, "w") as f:
        f.write('{"pid": 12')  # a writer killed mid-write: stale
    StudyLock(out).acquire().release()
    assert not os.path.exists(lock.path)


# ---------------------------------------------------------------- fingerprint


def test_code_fingerprint_files_and_exclusion(tmp_path, monkeypatch):
    for rel, text in [("rlmeta/a.py", "a = 1"), ("rlmeta/envs/b.py", "b = 2"),
                      ("experiments/run.py", "run"),
                      ("experiments/study/report.py", "report"),
                      ("experiments/notes.txt", "not code"), ("other/c.py", "outside")]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    first = fingerprint.code_fingerprint(str(tmp_path))
    assert sorted(first["files"]) == ["experiments/run.py", "rlmeta/a.py", "rlmeta/envs/b.py"]
    assert set(first["versions"]) == {"jax", "jaxlib"} and first["versions"]["jax"]
    (tmp_path / "experiments/study/report.py").write_text("newer report")
    assert fingerprint.code_fingerprint(str(tmp_path)) == first  # report may change
    (tmp_path / "rlmeta/envs/b.py").write_text("b = 3")
    (tmp_path / "rlmeta/new.py").write_text("")
    second = fingerprint.code_fingerprint(str(tmp_path))
    assert second["sha256"] != first["sha256"]
    assert fingerprint.changes(first, second) == ["rlmeta/envs/b.py", "rlmeta/new.py (new)"]
    third = {**second, "versions": {"jax": "9.9", "jaxlib": second["versions"]["jaxlib"]}}
    assert fingerprint.changes(second, third) == [f"jax {second['versions']['jax']} -> 9.9"]
    real = fingerprint.code_fingerprint()
    assert "rlmeta/dqn.py" in real["files"] and "experiments/study/stages.py" in real["files"]
    assert not set(fingerprint.EXCLUDED) & set(real["files"])  # the reports, at their paths
    assert all(os.path.exists(os.path.join(REPO, rel)) for rel in fingerprint.EXCLUDED)


def _other_code(monkeypatch, path="rlmeta/dqn.py"):
    real = fingerprint.code_fingerprint()
    files = {**real["files"], path: "0" * 64}
    changed = {**real, "files": files, "sha256": "f" * 64}
    monkeypatch.setattr(fingerprint, "code_fingerprint", lambda root=None: changed)
    return changed


def _record(out):
    return json.load(open(os.path.join(out, "config.json")))


def test_resume_under_changed_code_refused_then_allowed(tmp_path, capsys, monkeypatch,
                                                        stages):
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0
    recorded = _record(out)["code_fingerprint"]
    assert recorded == fingerprint.code_fingerprint()
    capsys.readouterr()
    _other_code(monkeypatch)
    assert run.main([*SMOKE, "--out", out]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "was computed by other code (rlmeta/dqn.py)" in err
    assert "train batch 0/2 is still to compute" in err and "--allow-code-change" in err
    assert _record(out)["code_fingerprint"] == recorded and not os.path.exists(
        os.path.join(out, LOCK_NAME))
    # Progress is read from the checkpoints: training done, evaluation half done.
    checkpoint.save(os.path.join(out, study_stages.TRAIN_CKPT), {"next_batch": 2})
    checkpoint.save(os.path.join(out, study_stages.EVAL_CKPT),
                    {"results": {"K=0": {"score": np.zeros(2)},
                                 "K=16": {"score": np.zeros(0)}}})
    assert run.main([*SMOKE, "--out", out, "--stage", "train"]) == 0  # nothing to train
    assert run.main([*SMOKE, "--out", out, "--stage", "evaluate"]) == 2
    assert "evaluate K=16 batch 0/1 is still to compute" in capsys.readouterr().err
    assert "code_changes" not in _record(out)
    stages.clear()
    assert run.main([*SMOKE, "--out", out, "--allow-code-change"]) == 0
    assert [name for name, _ in stages] == ["train", "evaluate", "report"]
    record = _record(out)
    assert record["code_fingerprint"]["sha256"] == "f" * 64
    [change] = record["code_changes"]
    assert change["batch"] == "evaluate K=16 batch 0/1" and change["fingerprint"] == "f" * 64
    assert change["changed"] == ["rlmeta/dqn.py"] and change["time"]
    assert run.main([*SMOKE, "--out", out]) == 0  # the new code is now the study's
    assert len(_record(out)["code_changes"]) == 1


def test_machine_parses_cpuinfo():
    x86 = ("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
           "flags\t\t: fpu sse4_2 avx avx2 fma sha_ni\n\nprocessor\t: 1\n"
           "model name\t: AMD EPYC\nflags\t\t: fpu\n")
    got = fingerprint.machine(x86)
    assert got["cpu"] == "AMD EPYC" and got["features"] == ["sse4_2", "avx", "avx2", "fma"]
    assert got["backend"] == "cpu"
    arm = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd sve crc32\n"
    assert fingerprint.machine(arm)["features"] == ["asimd", "sve"]
    assert fingerprint.machine("")["features"] == []


def test_machines_recorded_per_batch_range(tmp_path, monkeypatch, stages):
    """config.json lists each machine kind with the first batch it computed: the same
    code and seed give the same bits only on the same kind of CPU (docs/studies.md)."""
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0
    assert "machines" not in _record(out)  # nothing computed: no machine
    assert run.main([*SMOKE, "--out", out, "--stage", "train"]) == 0
    [first] = _record(out)["machines"]
    assert first["from"] == "train batch 0/2" and first["time"]
    assert {k: first[k] for k in ("cpu", "arch", "features", "backend")} == fingerprint.machine()
    assert run.main([*SMOKE, "--out", out]) == 0  # same machine: not listed again
    assert _record(out)["machines"] == [first]
    checkpoint.save(os.path.join(out, study_stages.TRAIN_CKPT), {"next_batch": 1})
    other = {**fingerprint.machine(), "cpu": "Other CPU", "features": ["avx", "avx512f"]}
    monkeypatch.setattr(fingerprint, "machine", lambda cpuinfo=None: other)
    assert run.main([*SMOKE, "--out", out]) == 0
    [_, second] = _record(out)["machines"]
    assert second["from"] == "train batch 1/2" and second["cpu"] == "Other CPU"
    _finish(out, run.parse(SMOKE))
    monkeypatch.setattr(fingerprint, "machine", lambda cpuinfo=None: {**other, "cpu": "Third"})
    assert run.main([*SMOKE, "--out", out]) == 0  # finished: nothing computed, not listed
    assert len(_record(out)["machines"]) == 2


def test_finished_study_reported_under_any_code(tmp_path, capsys, monkeypatch, stages):
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0
    _finish(out, run.parse(SMOKE))
    before = _record(out)
    _other_code(monkeypatch, "experiments/study/stages.py")
    assert run.main([*SMOKE, "--out", out]) == 0
    assert _record(out) == before


def test_corrupted_checkpoint_under_changed_code_exit_3(tmp_path, capsys, monkeypatch,
                                                       stages):
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0
    path = os.path.join(out, study_stages.TRAIN_CKPT)
    checkpoint.save(path, {"next_batch": 1})
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 3)
    _other_code(monkeypatch)
    capsys.readouterr()
    assert run.main([*SMOKE, "--out", out]) == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "truncated or corrupted" in err


def test_legacy_config_without_fingerprint(tmp_path, capsys, monkeypatch, stages):
    """runs/acrobot-paper/config.json (committed, git_commit only) as the example."""
    out = str(tmp_path / "paper")
    os.makedirs(out)
    with open(os.path.join(fingerprint.REPO_ROOT, "runs", "acrobot-paper",
                           "config.json")) as f:
        legacy = json.load(f)
    assert "code_fingerprint" not in legacy and legacy["git_commit"]
    with open(os.path.join(out, "config.json"), "w") as f:
        json.dump(legacy, f)
    paper = ["--env", "acrobot", "--preset", "paper-literal", "--out", out, "--no-progress"]
    monkeypatch.setattr(resume, "_git_clean_at", lambda commit: False)
    assert run.main(paper) == 2  # same study (identity matches), other code: refused
    err = capsys.readouterr().err
    assert "predates code fingerprints" in err and legacy["git_commit"] in err
    assert run.main([*paper, "--stage", "report"]) == 0  # nothing to compute: fine
    assert "code_fingerprint" not in _record(out)
    monkeypatch.setattr(resume, "_git_clean_at", lambda commit: commit == legacy["git_commit"])
    assert run.main(paper) == 0  # checked out at its commit: fingerprint recorded in place
    record = _record(out)
    assert record["code_fingerprint"] == fingerprint.code_fingerprint()
    assert "code_changes" not in record and record["study"] == legacy["study"]


def test_legacy_unfinished_allowed_with_override(tmp_path, monkeypatch, stages):
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0
    record = _record(out)
    del record["code_fingerprint"]
    checkpoint.atomic_write_text(os.path.join(out, "config.json"), json.dumps(record))
    monkeypatch.setattr(resume, "_git_clean_at", lambda commit: False)
    assert run.main([*SMOKE, "--out", out]) == 2
    assert run.main([*SMOKE, "--out", out, "--allow-code-change"]) == 0
    [change] = _record(out)["code_changes"]
    assert change["batch"] == "train batch 0/2" and "predates" in change["changed"][0]


def test_git_clean_at_unknown_commit():
    assert not resume._git_clean_at("0" * 40) and not resume._git_clean_at(None)


# ---------------------------------------------------------------- study identity


def test_identity_absent_field_matches_its_default():
    config = presets.preset_config("mountaincar", "smoke")
    recorded = study_config.identity(config)
    assert study_config.identity_differences(recorded, config) == []
    assert "allow_code_change" not in recorded
    # A field added after the study was recorded, at its default: the same study.
    del recorded["dyna"]["model"]["validation_chunk"]
    del recorded["meta"]["dqn"]["loss"]
    assert study_config.identity_differences(recorded, config) == []
    # ... not at its default: another study.
    changed = dataclasses.replace(config, dyna=dataclasses.replace(
        config.dyna, model=dataclasses.replace(config.dyna.model, validation_chunk=7)))
    assert study_config.identity_differences(recorded, changed) == ["dyna.model.validation_chunk"]
    # A whole nested config absent: matches only if it is the default instance.
    del recorded["dyna"]["model"]
    assert study_config.identity_differences(recorded, config) == ["dyna.model"]  # max_epochs=2
    recorded["dyna"]["model"] = study_config.identity(config)["dyna"]["model"]
    recorded["dyna"]["obsolete"] = 1
    recorded["seed"] = 3
    assert study_config.identity_differences(recorded, config) == ["seed", "dyna.obsolete"]


def test_prepare_output_accepts_a_recorded_study_without_a_new_field(tmp_path, capsys,
                                                                      stages):
    out = str(tmp_path / "out")
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0
    record = _record(out)
    del record["study"]["dyna"]["dqn"]["loss"]
    checkpoint.atomic_write_text(os.path.join(out, "config.json"), json.dumps(record))
    assert run.main([*SMOKE, "--out", out, "--stage", "report"]) == 0
    assert run.main([*SMOKE, "--out", out, "--stage", "report",
                     "--dyna.dqn.loss", "mse"]) == 2
    assert "differs in: dyna.dqn.loss" in capsys.readouterr().err

"""Smoke tests of the benchmark suite: the shared harness and one tiny benchmark run."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import fidelity_overhead, harness, step_cost
from rlmeta import dyna as dyna_module
from rlmeta.dyna import DynaConfig

BENCHMARKS = Path(harness.__file__).resolve().parent


def test_harness_times_and_writes(tmp_path):
    fn = jax.jit(lambda x: jnp.sin(x) @ x)
    x = jnp.ones((8, 8))
    compile_s, compiled = harness.compile_timed(fn, x)
    timing = harness.time_calls(compiled, (x,), repeats=3)
    assert compile_s > 0
    assert len(timing["seconds"]) == 3
    assert 0 < timing["best_s"] <= timing["median_s"]
    assert jnp.allclose(timing.pop("result"), fn(x))
    both = harness.time_interleaved({"a": (compiled, (x,)), "b": (compiled, (x,))}, 2)
    assert [len(both[n]["seconds"]) for n in "ab"] == [2, 2]

    report = harness.write(tmp_path / "r.json", "trivial", {"repeats": 3, "out": tmp_path},
                           compile_s=compile_s, timing=timing)
    saved = json.loads((tmp_path / "r.json").read_text())
    assert saved == json.loads(json.dumps(report, default=str))
    assert saved["benchmark"] == "trivial" and saved["args"]["out"] == str(tmp_path)
    env = saved["environment"]
    for key in ("device_kind", "device_count", "cpu_count", "python", "rlmeta_commit",
                "rlmeta_dirty", "rlmeta_path"):
        assert key in env
    assert env["versions"]["jax"] == jax.__version__
    assert saved["compile_s"] == compile_s and saved["timing"]["best_s"] == timing["best_s"]
    assert saved["peak_rss_mb"] > 0


def test_plan_skip_counts_the_all_zero_shards_of_a_study(tmp_path):
    from benchmarks import plan_skip
    from experiments import checkpoint

    (tmp_path / "train").mkdir()
    (tmp_path / "config.json").write_text(json.dumps(
        {"study": {"meta": {"batch_size": 4}, "eval_batch_size": 4}}))
    # 8 meta-episodes (2 batches, shards of 2 runs) x 3 decisions
    ks = np.zeros((8, 3), np.int32)
    ks[0, 0] = 1  # shard 0, decision 1 plans
    ks[5, :] = 16  # shard 2 plans at every decision
    checkpoint.save(str(tmp_path / "train" / "checkpoint.msgpack"),
                    {"records": {"rollout_lengths": ks}, "next_batch": 2})
    shares = plan_skip.all_zero_shares(str(tmp_path), devices=2)
    assert shares == {"meta_training": (12 - 1 - 3) / 12, "meta_evaluation": None}


def test_step_cost_tiny_run(tmp_path):
    out = tmp_path / "step_cost.json"
    report = step_cost.main(["--lanes", "1", "--steps", "2", "--repeats", "2",
                             "--out", str(out)])
    saved = json.loads(out.read_text())
    assert saved["benchmark"] == "step_cost" == report["benchmark"]
    (rec,) = saved["results"]
    for name in ("dqn_update", "model_step"):
        assert len(rec[name]["seconds"]) == 2
        assert rec[name]["best_s"] <= rec[name]["median_s"]
        assert rec[name]["compile_s"] > 0 and rec[name]["us_per_run"] > 0


def test_fidelity_overhead_times_the_literal_model_and_the_paper_default(monkeypatch):
    literal = DynaConfig.paper("acrobot", literal=True)
    monkeypatch.setattr(fidelity_overhead, "PAPER_MODEL_VARIANT", "projection")
    timed = fidelity_overhead.variants(literal)
    assert list(timed) == ["as-is", "no-diagnostics", "projection+balanced+threshold",
                           "known-termination", "projection"]
    assert list(fidelity_overhead.variants(literal, ["projection"])) == ["as-is", "projection"]
    assert timed["as-is"] == literal == fidelity_overhead.base_config("acrobot", quick=False)
    assert timed["projection"] == literal.with_model_variant("projection") != literal
    assert not timed["no-diagnostics"].diagnostics and literal.diagnostics
    # A default that is already timed is not timed twice.
    monkeypatch.setattr(fidelity_overhead, "PAPER_MODEL_VARIANT", "known-termination")
    assert len(fidelity_overhead.variants(literal)) == 4
    # The base stays literal whatever the paper preset's default is.
    monkeypatch.setattr(dyna_module, "PAPER_MODEL_VARIANT", "projection")
    assert fidelity_overhead.base_config("acrobot", quick=False) == literal


def test_scripts_patch_no_path_and_import_only_the_harness():
    for path in BENCHMARKS.glob("*.py"):
        text = path.read_text()
        assert "sys.path" not in text, path.name
        imported = set(re.findall(r"^\s*(?:from|import) benchmarks(?:\.| import )(\w+)", text,
                                  re.MULTILINE))
        assert imported <= {"harness"}, (path.name, imported)

"""Smoke tests of the benchmark suite: the shared harness and one tiny benchmark run."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
    from experiments.study import checkpoint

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


# ---------------------------------------------------------------------------------------
# benchmarks.readme_table: the README's table from the benchmarks' reports


def _report(name: str, args: dict, commit: str = "0123456789abcdef", **fields) -> dict:
    """A report shaped as `harness.write` writes it."""
    return {"benchmark": name, "timestamp": "2026-12-20T10:00:00+00:00", "args": args,
            "environment": {"platform": "cpu", "device_count": 2, "cpu_count": 2,
                            "versions": {"jax": "0.10.2"}, "rlmeta_path": "/x/rlmeta",
                            "rlmeta_commit": commit, "rlmeta_dirty": False},
            "peak_rss_mb": 100.0, **fields}


def _canned_reports(directory: Path) -> None:
    """The five reports of the README's table, with the fields each script writes."""
    calls = [{"decision": i + 1, "seconds": 30.0, "buffer_size": 10000 * (i + 1),
              "real_steps_per_sec": rate, "mean_model_epochs": 3.0}
             for i, rate in enumerate([30000.0, 24321.0] + [15000.0] * 12 + [11563.8])]
    inner = [{"env": env, "batch_size": b, "k": k, "warmup_phases": 1, "phases_timed": 1,
              "env_steps_per_sec": rate}
             for env, rates in (("mountaincar", (32346.3, 21697.5)),
                                ("acrobot", (21617.6, 14906.7)))
             for b in (32, 64) for k, rate in zip((0, 16), rates if b == 64 else (1, 1))]
    step = [{"lanes": b, "dqn_update": {"us_per_run": d}, "model_step": {"us_per_run": m}}
            for b, d, m in ((1, 28.8, 88.4), (4, 21.1, 64.8), (8, 20.2, 60.6),
                            (16, 25.1, 55.4), (32, 31.4, 54.4))]
    ratios = [{"env": env, "batch_size": b, "ours_over_gymnax": x}
              for env, xs in (("mountaincar", (0.886, 0.9924, 1.0035)),
                              ("acrobot", (1.0885, 1.1077, 1.1385)))
              for b, x in zip((1, 64, 1024), xs)]
    reports = {
        "whole_run": _report("whole_run", {"env": "mountaincar", "batch": 64, "k": 16,
                                           "phases": None, "seed": 0, "devices": None},
                             api="phase+plan", devices=2, compile_s=25.0, total_s=656.49,
                             real_env_steps_per_sec=14623.3, calls=calls),
        "inner_loop": _report("inner_loop", {"envs": ["mountaincar", "acrobot"],
                                             "batch_sizes": [32, 64], "k": [0, 16],
                                             "phases": 1, "quick": False},
                              total_s=591.0, results=inner, breakdown=[]),
        "peer_dqn": _report("peer_dqn", {"python": "/p/python", "seeds": 32, "processes": 2},
                            aggregate_env_steps_per_sec=48797.5,
                            per_process_env_steps_per_sec=[24475.4, 24322.2], processes=[]),
        "step_cost": _report("step_cost", {"repeats": 5, "lanes": [1, 4, 8, 16, 32],
                                           "steps": 1000, "profile": False}, results=step),
        "env_throughput": _report("env_throughput", {"batch_sizes": [1, 64, 1024],
                                                     "repeats": 5}, total_s=118.0,
                                  results=[], ratios=ratios),
    }
    for name, report in reports.items():
        (directory / f"{name}.json").write_text(json.dumps(report))


README_ROWS = """\
| benchmark (`python -m benchmarks.X`) | figure |
|---|---|
| `whole_run`: a whole paper MountainCar run (15 phases, K = 16, B = 64, both cores) | 656 s, 14.6k real env steps/s |
| its phase 2 (D = 10-20k) / its last phase (D = 140-150k) | 24.3k / 11.6k real env steps/s |
| `inner_loop`: phase 2, MountainCar, B = 64, K = 0 / K = 16 | 32.3k / 21.7k real env steps/s |
| `inner_loop`: phase 2, Acrobot, B = 64, K = 0 / K = 16 | 21.6k / 14.9k real env steps/s |
| `peer_dqn`: PureJaxRL's DQN, paper network, one 32-seed process per core (DQN only: no model, no evaluation) | 48.8k env steps/s |
| `step_cost`: one DQN update / one model Adam step per run, B = 8-32 | 20-31 / 54-61 us |
| `env_throughput`: ours / gymnax, B = 1 / 64 / 1024 | MountainCar 0.89 / 0.99 / 1.00, Acrobot 1.09 / 1.11 / 1.14 |"""


def test_readme_table_formats_the_reports_as_the_readme(tmp_path, capsys):
    from benchmarks import readme_table

    _canned_reports(tmp_path)
    text = readme_table.main(["--from", str(tmp_path)])
    assert capsys.readouterr().out.strip() == text
    table, _, footer = text.partition("\n\n")
    assert table == README_ROWS
    assert footer.startswith("All at commit 0123456 (clean tree: rlmeta/), 2026-12-20 (UTC)")
    assert "CPU: " in footer and "QUICK" not in text

    # With the manifest a run writes: its CPU, commit state, and rows not measured.
    (tmp_path / "peer_dqn.json").unlink()
    (tmp_path / readme_table.MANIFEST).write_text(json.dumps({
        "quick": True, "git": {"commit": "0123456789abcdef", "dirty": True,
                               "scope": "rlmeta/, benchmarks/"},
        "cpu": {"model": "Test CPU 9000", "avx512": True, "cpus": 2},
        "not_measured": {"peer_dqn": "no peer venv"}}))
    text = readme_table.main(["--from", str(tmp_path)])
    lines = text.splitlines()
    assert lines[0].startswith("QUICK RUN") and lines[-1].startswith("QUICK RUN")
    assert ("| `peer_dqn`: PureJaxRL's DQN, paper network, one 32-seed process per core "
            "(DQN only: no model, no evaluation) | not measured: no peer venv |") in lines
    assert [x for x in lines if x.startswith("| `step_cost`")] == README_ROWS.splitlines()[-2:-1]
    (footer,) = [x for x in lines if x.startswith("All at")]
    assert footer.startswith("All at commit 0123456 + uncommitted changes (dirty tree: "
                             "rlmeta/, benchmarks/), 2026-12-20 (UTC)")
    assert "CPU: Test CPU 9000 (AVX-512), 2 CPUs; jax 0.10.2." in footer


def test_readme_table_missing_report_is_a_one_line_error(tmp_path):
    from benchmarks import readme_table

    _canned_reports(tmp_path)
    (tmp_path / "step_cost.json").unlink()
    with pytest.raises(SystemExit) as exc:
        readme_table.main(["--from", str(tmp_path)])
    message = str(exc.value.code)
    assert message.startswith("readme_table: no step_cost report: ") and "\n" not in message
    assert str(tmp_path / "step_cost.json") in message
    # A report of another benchmark in its place: one line too.
    (tmp_path / "step_cost.json").write_text((tmp_path / "peer_dqn.json").read_text())
    with pytest.raises(SystemExit) as exc:
        readme_table.main(["--from", str(tmp_path)])
    assert "is a 'peer_dqn' report, not step_cost" in str(exc.value.code)
    assert "\n" not in str(exc.value.code)

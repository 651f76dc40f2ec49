"""The model-fidelity ablation on ``paper-train``: which model do rollouts trust?

    python -m experiments.ablation --env acrobot            # paper budget, n = 32 (~1-2 h)
    python -m experiments.ablation --env acrobot --preset smoke --runs 2 --batch-size 2 \\
        --out /tmp/ablation-smoke
    python -m experiments.ablation --help                   # every option

Fixed K at every decision, K in ``--rollout-lengths`` (0, 16, 32), crossed with the fidelity
variants (`rlmeta.dyna.MODEL_VARIANTS`), on the env's ``paper-train`` preset with seeds no
study uses (``--seed``; the studies use 0 and 0 + 1,000,003). Every cell runs the same ``--runs`` seeds
(paired). K = 0 runs once: no fidelity option changes a K = 0 run's agent or score
(tests/test_ablation.py checks it), so its scores pair with every variant.

Cells run in order (K = 0 first, then each variant's K > 0), one checkpoint per batch
(atomic); the same command resumes. The report (`experiments.ablation.report`) is written
when every cell is done: ``ablation.md``, ``ablation.json``, ``runs.csv``, ``phases.csv``,
``figures/``. The selection rule (`RULE`) is recorded in ``config.json`` when the ablation
starts, before any run, and applied in the report once both envs' ablations are finished.
Exit status: 0 done, 2 bad input / output directory / lock / code change, 3 a checkpoint
that cannot be trusted or a diverged batch, 130 interrupted.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Literal

from rlmeta.parallel import host_device_flag

host_device_flag()

from experiments.ablation.design import BASELINE, RULE, cells  # noqa: E402
from rlmeta import config_checks as cc  # noqa: E402
from rlmeta.dyna import MODEL_VARIANTS, DynaConfig  # noqa: E402

# The variant names, from rlmeta.dyna's table (one list for the CLI and the library).
Variant = Literal[tuple(MODEL_VARIANTS)]
ABLATION_SEED = 2_000_029  # a root no study uses (studies: seed 0 and 0 + 1_000_003)


@dataclasses.dataclass(frozen=True)
class AblationConfig:
    """The model-fidelity ablation: fixed K x fidelity variants on paper-train."""

    env: Literal["mountaincar", "acrobot"] = "acrobot"
    """Environment (its paper-train preset)."""
    preset: Literal["paper", "small", "smoke"] = "paper"
    """The inner run's defaults: the study presets' (paper: the full budget)."""
    out: str | None = None
    """Results directory (default: runs/ablation-<env>, or runs/ablation-<env>-<preset>)."""
    stage: Literal["all", "run", "report"] = "all"
    """run: compute the cells; report: write the report from the checkpoint; all: both."""
    seed: int = ABLATION_SEED
    """Root seed of the runs (batch j: split(fold_in(PRNGKey(seed), j), batch-size))."""
    runs: int = 32
    """Runs per cell (the same seeds in every cell: paired)."""
    batch_size: int = 32
    """Runs per vmapped batch (one checkpoint each); divides runs."""
    rollout_lengths: tuple[int, ...] = (0, 16, 32)
    """The fixed K of the cells (K at every decision)."""
    variants: tuple[Variant, ...] = tuple(MODEL_VARIANTS)
    """The fidelity variants (as-is first: the baseline)."""
    progress: bool = True
    """Show a progress bar."""
    dyna: DynaConfig = DynaConfig()
    """The inner Dyna-DQN run of the as-is variant (the others set their fields on it)."""

    def __post_init__(self):
        cc.check_count("runs", self.runs)
        cc.check_count("batch_size", self.batch_size)
        cc.check_count("seed", self.seed, 0, 2**32 - 1)
        if self.runs % self.batch_size:
            raise ValueError(f"runs ({self.runs}) must be a multiple of batch-size "
                             f"({self.batch_size})")
        if not self.variants or self.variants[0] != BASELINE or len(set(self.variants)) != len(
                self.variants):
            raise ValueError(f"variants must start with {BASELINE!r} (the baseline) and not "
                             f"repeat, got {list(self.variants)}")
        ks = self.rollout_lengths
        if not ks or ks[0] != 0 or len(set(ks)) != len(ks):
            raise ValueError(f"rollout-lengths must start with 0 (the baseline) and not "
                             f"repeat, got {list(ks)}")
        for k in ks:
            cc.check_count("rollout-lengths", k, 0, self.dyna.max_rollout_length)


def output_dir(config: AblationConfig) -> str:
    """``--out``, or ``runs/ablation-<env>`` (``-<preset>`` unless paper)."""
    suffix = "" if config.preset == "paper" else f"-{config.preset}"
    return config.out or os.path.join("runs", f"ablation-{config.env}{suffix}")


def identity(config: AblationConfig) -> dict:
    """The fields that define the ablation's results (JSON-ready)."""
    d = dataclasses.asdict(config)
    for field in ("out", "stage", "progress"):
        d.pop(field)
    return json.loads(json.dumps(d))


CKPT = "checkpoint.msgpack"


def parse(argv) -> AblationConfig:
    """argv -> AblationConfig (ValueError / SystemExit on bad input)."""
    from experiments.study.cli import Rejected, cli, prescan, qualify
    from experiments.study.config import ENVS, PRESETS
    from experiments.study.presets import preset_config

    env = prescan(argv, "env", ENVS, "acrobot")
    preset = prescan(argv, "preset", PRESETS, "paper")
    # Every variant is applied to the paper's literal model (as-is), whatever the paper
    # preset's default variant is (rlmeta.dyna.PAPER_MODEL_VARIANT).
    base = preset_config(env, "paper-literal" if preset == "paper" else preset)
    default = AblationConfig(env=env, preset=preset, dyna=base.dyna)
    try:
        return cli(argv, default, __doc__)
    except Rejected as e:
        raise ValueError(qualify(str(e), argv)) from None


def prepare(config: AblationConfig, out: str) -> None:
    """Record a new ablation in ``out`` (config.json with the rule, commit, fingerprint), or
    check that the one there is this one and that its code is this code while cells are
    left (ValueError, one line)."""
    from experiments.study import checkpoint, fingerprint
    from experiments.study.config import identity_differences
    from experiments.study.output import check_output_path
    from experiments.study.resume import git_commit, utc_now

    check_output_path(out)
    path = os.path.join(out, "config.json")
    now = fingerprint.code_fingerprint()
    if os.path.exists(path):
        with open(path) as f:
            record = json.load(f)
        recorded = record.get("ablation")
        diff = (identity_differences(recorded, config) if isinstance(recorded, dict)
                else ["everything"])
        if diff:
            raise ValueError(f"{out} holds a different ablation (differs in: "
                             f"{', '.join(diff[:6])}); use another --out or the same options")
        if (config.stage != "report" and pending(config, out)
                and record["code_fingerprint"]["sha256"] != now["sha256"]):
            changed = fingerprint.changes(record["code_fingerprint"], now)
            raise ValueError(f"{out} was computed by other code ({', '.join(changed[:6])}); "
                             "resume it from a worktree at its git_commit (docs/studies.md)")
        return
    import jax

    record = {"ablation": identity(config), "rule": RULE, "cells": [c[0] for c in cells(config)],
              "variants": {v: MODEL_VARIANTS[v] for v in config.variants},
              "env_preset": "paper-train", "versions": {"jax": jax.__version__},
              "git_commit": git_commit(), "code_fingerprint": now,
              "created": utc_now()}
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))


def load_results(out: str) -> dict:
    """``{cell name: records}`` from the checkpoint (empty if none; a damaged latest file
    falls back to its previous one, `experiments.study.checkpoint.load`)."""
    from experiments.study import checkpoint

    path = os.path.join(out, CKPT)
    return dict(checkpoint.load(path)["results"]) if checkpoint.exists(path) else {}


def pending(config: AblationConfig, out: str) -> list[str]:
    """The cells with fewer than ``runs`` runs in the checkpoint."""
    import numpy as np

    results = load_results(out)
    return [name for name, _, _ in cells(config)
            if len(np.asarray(dict(results.get(name, {})).get("score", []))) < config.runs]


def run_cells(config: AblationConfig, out: str) -> None:
    """Compute every cell's runs, batch by batch, checkpointing after each."""
    import jax
    import numpy as np
    from tqdm import tqdm

    from experiments.study import checkpoint
    from experiments.study.records import append_batch, check_finite, dataclass_fields
    from rlmeta.dyna import make_dyna
    from rlmeta.envs import make
    from rlmeta.parallel import batch_mesh, shard_runs, to_host

    env, params = make(config.env, "paper-train")
    mesh = batch_mesh(config.batch_size)
    results = load_results(out)
    b = config.batch_size
    num_batches = config.runs // b
    todo = cells(config)
    done = sum(len(np.asarray(dict(results.get(n, {})).get("score", []))) for n, _, _ in todo)
    root = jax.random.PRNGKey(config.seed)
    runners = {}  # variant -> jitted batch run (K is traced: one compilation per variant)
    with tqdm(total=len(todo) * config.runs, initial=done, desc="ablation", unit="run",
              disable=not config.progress, dynamic_ncols=True) as bar:
        for name, variant, k in todo:
            records = dict(results.get(name, {}))
            start = len(np.asarray(records["score"])) // b if records else 0
            if start >= num_batches:
                continue
            if variant not in runners:
                dyna = make_dyna(env, config.dyna.with_model_variant(variant))
                runners[variant] = jax.jit(shard_runs(dyna.run, (0, None, None), mesh))
            run = runners[variant]
            ks = np.full((config.dyna.num_phases,), k, np.int32)
            for j in range(start, num_batches):
                t0 = time.time()
                keys = jax.random.split(jax.random.fold_in(root, j), b)
                stats, plans, score = to_host(run(keys, params, ks)[1:])
                new = {"score": score, "rollout_lengths": plans.rollout_length,
                       **dataclass_fields(stats), **dataclass_fields(plans, "plan.")}
                check_finite(new, f"{name} batch {j + 1}")
                records = append_batch(records, new)
                results[name] = records
                checkpoint.save(os.path.join(out, CKPT), {"results": results})
                bar.update(b)
                bar.write(f"{name} batch {j + 1}/{num_batches}: mean score "
                          f"{np.mean(score):.1f}, {time.time() - t0:.0f}s")
                sys.stdout.flush()  # a log file sees each batch line as it is written


def main(argv=None) -> int:
    """The CLI: parse, lock and record the output directory, run the cells, report."""
    from experiments.study.checkpoint import CheckpointError
    from experiments.study.cli import exit_status, run_stages
    from experiments.study.lock import StudyLock
    from experiments.study.output import check_output_path

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        config = parse(argv)
        out = output_dir(config)
        check_output_path(out)
        lock = StudyLock(out).acquire()
    except ValueError as e:
        return exit_status(e)

    def stages():
        prepare(config, out)
        if config.stage in ("all", "run"):
            run_cells(config, out)
        if config.stage in ("all", "report"):
            from experiments.ablation import report

            left = pending(config, out)
            if left:
                raise CheckpointError(f"{len(left)} cells are not finished ({left[0]}, ...): "
                                      "run --stage run first")
            print(report.write_all(config, out, load_results(out)), end="")

    try:
        return run_stages(stages)
    finally:
        lock.release()

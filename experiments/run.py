"""The whole study: train the metareasoner, score every approach, report.

    python -m experiments.run --env acrobot                  # the paper protocol
    python -m experiments.run --env mountaincar --preset small
    python -m experiments.run --env acrobot --preset smoke --out /tmp/smoke
    python -m experiments.run --help                         # every option

Stages (``--stage``): ``train`` (2000 meta-episodes on ``paper-train`` in vmapped
batches of B inner runs), ``evaluate`` (each approach: 100 inner runs on ``paper-test``),
``report`` (table, CSV/JSON, figures); ``all`` runs them in order. Each stage
checkpoints after every batch (atomic write) and rerunning the same command resumes
where it stopped, with exactly the results of an uninterrupted run. A preset is only a
set of defaults: every field can be overridden (``--dyna.total-steps 30000``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from typing import Literal

APPROACHES = ("K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META")
Approach = Literal["K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META"]
ENVS = ("mountaincar", "acrobot")
PRESETS = ("paper", "small", "smoke")

# One XLA CPU device per core, so a batch of runs is split over the cores
# (rlmeta.parallel); must happen before jax initialises its backend.
from rlmeta.parallel import host_device_flag  # noqa: E402

host_device_flag()

# The config classes are needed for --help and validation; nothing is compiled for them.
from rlmeta.dqn import DQNConfig  # noqa: E402
from rlmeta.dyna import DynaConfig  # noqa: E402
from rlmeta.meta import MetaConfig  # noqa: E402
from rlmeta.model import ModelConfig  # noqa: E402


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """One study: metareasoner training, evaluation of every approach, report."""

    env: Literal["mountaincar", "acrobot"] = "acrobot"
    """Environment (trained on its paper-train preset, scored on paper-test)."""
    preset: Literal["paper", "small", "smoke"] = "paper"
    """Defaults: paper (full protocol), small (~20-25 min on 2 cores), smoke (~1-2 min)."""
    out: str | None = None
    """Results directory (default: runs/<env>-<preset>)."""
    stage: Literal["all", "train", "evaluate", "report"] = "all"
    """Which stage(s) to run."""
    seed: int = 0
    """Master seed: meta-training runs, the metareasoner, and the evaluation runs."""
    meta_episodes: int = 2000
    """Meta-episodes (inner runs) of metareasoner training; a multiple of meta.batch-size."""
    eval_runs: int = 100
    """Inner runs per approach on paper-test; a multiple of eval-batch-size."""
    eval_batch_size: int = 50
    """Inner runs evaluated together (one vmapped batch, one checkpoint)."""
    approaches: tuple[Approach, ...] = APPROACHES
    """Approaches to score (the paper's Table 1 columns)."""
    progress: bool = True
    """Show progress bars."""
    coordinator_address: str | None = None
    """Multi-host runs: host:port of process 0 (jax.distributed; see docs/scaling.md)."""
    num_processes: int = 1
    """Multi-host runs: number of processes (one per host), all with the same options."""
    process_id: int = 0
    """Multi-host runs: this process's index in [0, num-processes)."""
    dyna: DynaConfig = DynaConfig()
    """The inner Dyna-DQN run."""
    meta: MetaConfig = MetaConfig()
    """The metareasoner."""


# Fields that do not change results: a resumed command may differ in these.
_NOT_IDENTITY = ("out", "stage", "progress", "coordinator_address", "num_processes",
                 "process_id")


def preset_config(env: str, preset: str) -> StudyConfig:
    """The defaults of ``preset`` for ``env``."""
    if preset == "paper":
        dyna = DynaConfig.paper(env)
        return StudyConfig(env=env, preset=preset, dyna=dyna,
                           meta=MetaConfig(batch_size=10, replay_capacity=2000 * dyna.num_phases))
    if preset == "small":
        # 40k steps, 10 decisions: Acrobot starts to learn (and K matters) within this
        # budget; MountainCar does not reach the goal this early under any K.
        dyna = DynaConfig(total_steps=40_000, phase_steps=4_000, epsilon_decay_begin=4_000,
                          epsilon_decay_steps=4_000, curve_eval_episodes=5,
                          final_eval_episodes=20, model=ModelConfig(max_epochs=10))
        return StudyConfig(env=env, preset=preset, dyna=dyna, meta_episodes=96,
                           eval_runs=16, eval_batch_size=16,
                           meta=MetaConfig(batch_size=16, replay_capacity=96 * 10,
                                           epsilon_decay_begin=16, epsilon_decay_episodes=32,
                                           target_copy_episodes=16))
    dyna = DynaConfig(total_steps=600, phase_steps=200, epsilon_decay_begin=200,
                      epsilon_decay_steps=200, max_episodes_per_phase=8,
                      curve_eval_episodes=2, final_eval_episodes=4,
                      model=ModelConfig(max_epochs=2))
    return StudyConfig(env=env, preset=preset, dyna=dyna, meta_episodes=4, eval_runs=2,
                       eval_batch_size=2,
                       meta=MetaConfig(batch_size=2, replay_capacity=4 * 3,
                                       epsilon_decay_begin=1, epsilon_decay_episodes=2,
                                       updates_per_transition=2))


def _prescan(argv, flag, valid, default):
    """The value of ``--flag`` in argv if valid (tyro reports invalid ones)."""
    for i, arg in enumerate(argv):
        if arg == f"--{flag}" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(f"--{flag}="):
            value = arg.split("=", 1)[1]
        else:
            continue
        return value if value in valid else default
    return default


def validate(config: StudyConfig) -> None:
    """Raise ValueError (one line) for a config no study can run."""
    if config.meta_episodes < 1 or config.eval_runs < 1 or config.eval_batch_size < 1:
        raise ValueError("meta-episodes, eval-runs and eval-batch-size must be positive")
    if config.meta_episodes % config.meta.batch_size:
        raise ValueError(f"meta-episodes ({config.meta_episodes}) must be a multiple of "
                         f"meta.batch-size ({config.meta.batch_size})")
    if config.eval_runs % config.eval_batch_size:
        raise ValueError(f"eval-runs ({config.eval_runs}) must be a multiple of "
                         f"eval-batch-size ({config.eval_batch_size})")
    if not config.approaches or len(set(config.approaches)) != len(config.approaches):
        raise ValueError("approaches must be a non-empty list without repeats")
    if config.num_processes < 1 or not 0 <= config.process_id < config.num_processes:
        raise ValueError(f"need 0 <= process-id < num-processes, got {config.process_id} "
                         f"and {config.num_processes}")
    if config.num_processes > 1 and not config.coordinator_address:
        raise ValueError("num-processes > 1 needs --coordinator-address host:port")
    for name, size in (("meta.batch-size", config.meta.batch_size),
                       ("eval-batch-size", config.eval_batch_size)):
        if size % config.num_processes:
            raise ValueError(f"{name} ({size}) must be a multiple of num-processes "
                             f"({config.num_processes}): every process runs a part of a batch")


def identity(config: StudyConfig) -> dict:
    """The fields that define a study's results (JSON-ready)."""
    d = dataclasses.asdict(config)
    for field in _NOT_IDENTITY:
        d.pop(field)
    return json.loads(json.dumps(d))


def parse(argv) -> StudyConfig:
    """argv -> validated StudyConfig (ValueError / SystemExit on bad input)."""
    import tyro

    env = _prescan(argv, "env", ENVS, "acrobot")
    preset = _prescan(argv, "preset", PRESETS, "paper")
    config = tyro.cli(StudyConfig, default=preset_config(env, preset), args=argv,
                      description=__doc__)
    validate(config)
    return config


def output_dir(config: StudyConfig) -> str:
    return config.out or os.path.join("runs", f"{config.env}-{config.preset}")


def _git_commit() -> str | None:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def prepare_output(config: StudyConfig) -> str:
    """Check ``out`` holds this study (or nothing), then record the study there."""
    from experiments import checkpoint

    out = output_dir(config)
    path = os.path.join(out, "config.json")
    if os.path.exists(path):
        try:
            with open(path) as f:
                old = json.load(f)["study"]
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"{path} is unreadable ({e}); use another --out") from None
        new = identity(config)
        if old != new:
            diff = [k for k in new if old.get(k) != new[k]]
            raise ValueError(f"{out} holds a different study (differs in: {', '.join(diff)}); "
                             "use another --out or the same options")
        return out
    elif os.path.isdir(out) and os.listdir(out):
        raise ValueError(f"{out} is not empty and holds no study; use another --out")
    import flax
    import jax
    import optax

    record = {
        "study": identity(config),
        "versions": {"jax": jax.__version__, "flax": flax.__version__,
                     "optax": optax.__version__, "python": sys.version.split()[0]},
        "git_commit": _git_commit(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    return out


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        config = parse(argv)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if config.num_processes > 1:
        from rlmeta.parallel import initialize_distributed

        initialize_distributed(config.coordinator_address, config.num_processes,
                               config.process_id)
    try:
        # Process 0 checks and records the output directory; the others learn the outcome.
        out = prepare_output(config) if config.process_id == 0 else output_dir(config)
        error = None
    except ValueError as e:
        out, error = None, str(e)
    if config.num_processes > 1:
        import numpy as np
        from jax.experimental import multihost_utils

        failed = multihost_utils.broadcast_one_to_all(np.int32(error is not None))
        error = error or ("process 0 rejected the output directory" if failed else None)
    if error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    from experiments import study
    from experiments.checkpoint import CheckpointError
    from experiments.study import DivergedError

    try:
        if config.stage in ("all", "train") and "META" in config.approaches:
            study.train(config, out)
        if config.stage in ("all", "evaluate"):
            study.evaluate(config, out)
        if config.stage in ("all", "report") and config.process_id == 0:
            study.report(config, out)
    except (CheckpointError, DivergedError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("\ninterrupted: everything up to the last finished batch is saved; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())

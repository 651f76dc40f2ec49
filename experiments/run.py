"""The whole study: train the metareasoner, score every approach, report.

    python -m experiments.run --env acrobot                  # the paper protocol
    python -m experiments.run --env mountaincar --preset small
    python -m experiments.run --env acrobot --preset smoke --out /tmp/smoke
    python -m experiments.run --env gymnax:CartPole-v1 --test-env-params gravity=12.0
    python -m experiments.run --help                         # every option

Stages (``--stage``): ``train`` (2000 meta-episodes on ``paper-train`` in vmapped
batches of B inner runs), ``evaluate`` (each approach: 100 inner runs on ``paper-test``),
``report`` (table, CSV/JSON, figures); ``all`` runs them in order; ``status`` prints how
far the study in ``--out`` is. Each stage checkpoints after every batch (atomic write)
and rerunning the same command resumes where it stopped, with exactly the results of an
uninterrupted run. A preset is only a set of defaults: every field can be overridden
(``--dyna.total-steps 30000``). ``--env gymnax:<id>`` runs any gymnax env with discrete
actions and a flat observation (presets ``small``, the default there, and ``smoke``),
trained and tested on gymnax's default params as changed by ``--train-env-params`` and
``--test-env-params`` (``NAME=VALUE ...``; these also apply to our envs' paper presets).

Every option is range-checked before anything is written (exit 2). One process at a
time works on a results directory (``<out>/.lock``), and a study is resumed only under
the code that started it unless ``--allow-code-change`` (docs/studies.md).
Exit status: 0 done, 2 bad input (one line naming the option) / output directory / lock /
code change, 3 a checkpoint that cannot be trusted (the latest and its previous
generation both bad: a bad latest alone falls back to the previous with a warning line)
or written (no space left, the file named), 130 interrupted.
"""

from __future__ import annotations

import os
import sys

# One XLA CPU device per core, so a batch of runs is split over the cores
# (rlmeta.parallel); must happen before jax initialises its backend.
from rlmeta.parallel import host_device_flag

host_device_flag()

from experiments.study.cli import (Rejected, cli, error_text, exit_status,  # noqa: E402
                                   prescan, qualify, run_stages)
from experiments.study.config import PRESETS, StudyConfig, validate  # noqa: E402
from experiments.study.output import (check_comparison, output_dir,  # noqa: E402
                                      prepare_output, take_lock)
from experiments.study.presets import preset_config  # noqa: E402


def parse(argv) -> StudyConfig:
    """argv -> validated StudyConfig (ValueError / SystemExit on bad input)."""
    from rlmeta.envs import is_gymnax

    env = prescan(argv, "env", None, "acrobot")
    preset = prescan(argv, "preset", PRESETS, "small" if is_gymnax(env) else "paper")
    try:
        config = cli(argv, preset_config(env, preset), __doc__)
    except Rejected as e:
        raise ValueError(qualify(str(e), argv)) from None
    validate(config)
    return config


def main(argv=None) -> int:
    """The CLI: parse, check and lock the output directory, run the stages; exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        config = parse(argv)
    except ValueError as e:
        return exit_status(e)
    if config.num_processes > 1:
        from rlmeta.parallel import initialize_distributed

        initialize_distributed(config.coordinator_address, config.num_processes,
                               config.process_id)
    locks = []  # the held StudyLock, released however the run ends (Ctrl-C included)
    try:
        return _run(config, locks)
    finally:
        for lock in locks:
            lock.release()


def _status(config: StudyConfig) -> int:
    """``--stage status``: print the study's progress (no lock: it only reads)."""
    from experiments.study.checkpoint import CheckpointError

    out = output_dir(config)
    if not os.path.exists(os.path.join(out, "config.json")):
        print(f"error: no study in {out} (no config.json)", file=sys.stderr)
        return 2
    from experiments.study import stages

    try:
        text = stages.status(out)
    except (CheckpointError, OSError, ValueError, KeyError, TypeError) as e:
        print(f"error: cannot read the study in {out}: {error_text(e)}", file=sys.stderr)
        return 3
    if config.process_id == 0:
        print(text)
    return 0


def _run(config: StudyConfig, locks: list) -> int:
    """`main` after parsing: the output directory (lock appended to ``locks``), stages."""
    from experiments.study.checkpoint import CheckpointError

    if config.stage == "status":
        return _status(config)
    out, error, code = None, None, 2
    try:
        # Process 0 checks, locks and records the output directory; the others learn the
        # outcome.
        if config.process_id == 0:
            locks.append(take_lock(config))
            out = prepare_output(config)
            if config.compare_to and config.stage in ("all", "report"):
                check_comparison(config.compare_to, out)
        else:
            out = output_dir(config)
    except ValueError as e:
        error = error_text(e)
    except (CheckpointError, OSError) as e:  # a corrupted checkpoint; no space left
        error, code = error_text(e), 3
    if config.num_processes > 1:
        import numpy as np
        from jax.experimental import multihost_utils

        failed = multihost_utils.broadcast_one_to_all(np.int32(error is not None))
        error = error or ("process 0 rejected the output directory" if failed else None)
    if error:
        print(f"error: {error}", file=sys.stderr)
        return code
    from experiments.study.stages import evaluate, report, train

    def stages():
        if config.stage in ("all", "train") and "META" in config.approaches:
            train(config, out)
        if config.stage in ("all", "evaluate"):
            evaluate(config, out)
        if config.stage in ("all", "report") and config.process_id == 0:
            report(config, out)

    # An untrusted checkpoint, a diverged run, no space left, ...: one line, exit 3.
    return run_stages(stages, bad_input=3)


if __name__ == "__main__":
    sys.exit(main())

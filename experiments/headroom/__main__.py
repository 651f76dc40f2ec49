"""``python -m experiments.headroom``: the headroom study's CLI (see
`experiments.headroom`). Exit status: 0 done, 2 bad input (one line naming the
option), another study in --out, a held lock or a code change; 3 a checkpoint that
cannot be trusted or written; 130 interrupted."""

from __future__ import annotations

import os
import sys

# One XLA CPU device per core, before jax initialises its backend (rlmeta.parallel).
from rlmeta.parallel import host_device_flag

host_device_flag()

import experiments.headroom as headroom_doc  # noqa: E402
from experiments.study.cli import (Rejected, cli, exit_status, prescan,  # noqa: E402
                                   qualify, run_stages)
from experiments.headroom.study import HeadroomConfig  # noqa: E402
from experiments.study.config import PRESETS  # noqa: E402


def parse(argv) -> HeadroomConfig:
    """argv -> HeadroomConfig with the preset's inner config (ValueError on bad input)."""
    from experiments.study.presets import preset_config
    from rlmeta.envs import is_gymnax

    env = prescan(argv, "env", None, "acrobot")
    preset = prescan(argv, "preset", PRESETS, "smoke" if is_gymnax(env) else "paper")
    default = HeadroomConfig(env=env, preset=preset, dyna=preset_config(env, preset).dyna)
    try:
        return cli(argv, default, headroom_doc.__doc__)
    except Rejected as e:
        raise ValueError(qualify(str(e), argv)) from None


def main(argv=None) -> int:
    """Run the stages ``--stage`` names on ``argv`` (``sys.argv[1:]`` if None); returns
    the exit status of the module docstring."""
    from experiments.headroom import report, study
    from experiments.study.lock import StudyLock

    argv = sys.argv[1:] if argv is None else argv
    try:
        config = parse(argv)
        study.resolve_schedule(config)
        study.study_env(config)
        out = config.out or study.default_out(config)
        if config.stage == "status":
            print(study.status(out))
            return 0
        if config.pilot is not None and os.path.abspath(config.pilot) == os.path.abspath(out):
            raise ValueError("--pilot must be another study directory than --out")
        from experiments.study.output import check_output_path

        check_output_path(out)
        lock = StudyLock(out).acquire() if config.stage != "report" else None
    except (ValueError, OSError) as e:
        return exit_status(e)

    def stages():
        if config.stage == "report":  # a pure function of the directory
            print(report.report(out), end="")
            return
        design, record = study.prepare(config, out)
        if config.stage == "prepare":
            print(study.status(out))
            return
        if config.stage in ("all", "run"):
            study.compute(config, design, out, record)
        if config.stage in ("all", "report"):
            print(report.report(out), end="")

    try:
        return run_stages(stages, bad_input=2)
    finally:
        if lock is not None:
            lock.release()


if __name__ == "__main__":
    sys.exit(main())

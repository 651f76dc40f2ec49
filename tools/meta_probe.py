"""The probe's command line: ``python -m tools.meta_probe STUDY ... --env-preset
paper-train`` scores studies' greedy metareasoners beside random meta-actions and the
schedules (`experiments.probe`, which documents every option; ``--help`` lists them)."""

from __future__ import annotations

import sys

from rlmeta.parallel import host_device_flag

host_device_flag()  # one XLA CPU device per core, before jax initialises its backend

from experiments.probe import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())

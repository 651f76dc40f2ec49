"""The acrobot smoke study end to end through the CLI (its own file, so that under
pytest-xdist's per-file scheduling it runs beside tests/test_cli.py)."""

from __future__ import annotations

import json

from helpers import check_outputs, cli


def test_smoke_acrobot_end_to_end(run_env, tmp_path):
    out = str(tmp_path / "acrobot")
    # Two RK4 sub-steps instead of the paper presets' eight: the study's programs are
    # compiled, not run, for most of this test, and each sub-step is unrolled into every
    # env step of them. The integrator itself is tested in tests/test_envs.py.
    substeps = "num_substeps=2"
    result = cli(["--env", "acrobot", "--preset", "smoke", "--out", out, "--no-progress",
                  "--train-env-params", substeps, "--test-env-params", substeps],
                 run_env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    check_outputs(out, "acrobot")
    with open(f"{out}/config.json") as f:
        assert json.load(f)["study"]["test_env_params"] == [substeps]

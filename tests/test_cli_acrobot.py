"""The acrobot smoke study end to end through the CLI (its own file, so that under
pytest-xdist's per-file scheduling it runs beside tests/test_cli.py)."""

from __future__ import annotations

from helpers import check_outputs, cli


def test_smoke_acrobot_end_to_end(run_env, tmp_path):
    out = str(tmp_path / "acrobot")
    result = cli(["--env", "acrobot", "--preset", "smoke", "--out", out, "--no-progress"],
                 run_env, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    check_outputs(out, "acrobot")

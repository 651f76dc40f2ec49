"""`experiments.study.cli.exit_status` and `run_stages`: how each way a CLI's stages can
end maps to its exit status, with one error line on stderr (shared by the study,
ablation, screen and probe CLIs). Nothing is compiled."""

from __future__ import annotations

import errno
import subprocess

import pytest

from experiments.study.checkpoint import CheckpointError
from experiments.study.cli import INTERRUPTED, exit_status, run_stages
from experiments.study.records import DivergedError


def _raising(error):
    def stages():
        raise error
    return stages


@pytest.mark.parametrize("error, bad_input, status", [
    (ValueError("probe differs"), 2, 2),
    (ValueError("probe differs"), 3, 3),
    (CheckpointError("checksum mismatch"), 2, 3),
    (DivergedError("non-finite loss"), 2, 3),
    (OSError(errno.ENOSPC, "No space left on device", "/runs/x/results.json"), 2, 3),
])
def test_an_error_is_one_line_and_its_status(capsys, error, bad_input, status):
    assert run_stages(_raising(error), bad_input=bad_input) == status
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ")
    if isinstance(error, OSError):
        assert "/runs/x/results.json: No space left on device" in err
    else:
        assert str(error) in err


def test_finished_stages_exit_0_and_ctrl_c_exits_130(capsys):
    ran = []
    assert run_stages(lambda: ran.append(1)) == 0 and ran == [1]
    assert capsys.readouterr().err == ""
    assert run_stages(_raising(KeyboardInterrupt())) == INTERRUPTED == 130
    assert "rerun the same command to resume" in capsys.readouterr().err


def test_other_errors_are_not_swallowed():
    with pytest.raises(ZeroDivisionError):
        run_stages(lambda: 1 / 0)


def test_a_failed_stage_exits_with_its_own_status(capsys):
    """The screen's stages are subprocesses: a failed one's status, and its command."""
    failed = subprocess.CalledProcessError(2, ["python", "-m", "experiments.run", "--env", "x"])
    assert run_stages(_raising(failed)) == 2
    assert capsys.readouterr().err == ("error: a stage failed (exit 2): -m experiments.run "
                                       "--env x\n")
    assert exit_status(subprocess.CalledProcessError(0, ["python", "-m", "x"])) == 3


def test_an_unwritable_output_can_be_bad_input(capsys):
    """Before any stage, the probe refuses an output path it cannot use with exit 2."""
    error = OSError(errno.EACCES, "Permission denied", "/runs/probe")
    assert exit_status(error, unwritable=2) == 2
    assert capsys.readouterr().err == "error: /runs/probe: Permission denied\n"

"""The study CLI fuzzed: values drawn by hypothesis for every numeric option
and for the env-params overrides (negative, zero, huge, NaN, inf, non-numbers, floats for
ints, malformed lists). Each is refused (exit 2, one line naming the option, nothing
written) or valid by the config classes' own checks, and then parsed to that value.

Parses and validates only, in-process: no study runs, nothing is compiled.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from experiments import run
from experiments.study import config as study_config
from experiments.study import presets
from rlmeta import config_checks
from rlmeta.envs import make, override, study_presets
from test_validation import _numeric_fields, _replace

SMOKE = ["--env", "mountaincar", "--preset", "smoke"]
BASE = presets.preset_config("mountaincar", "smoke")
FIELDS = dict(_numeric_fields(BASE))  # dotted field path -> the preset's value
JUNK = ["", "abc", "1e-3x", "0x10", "1,5", "--", "-", "+", "nan%", "true", "None", "[1]",
        "1/2", "٣", "1_000", " 5", "5 ", "+7", "-0", "0.0", "1e", "infinity", "-nan"]


def _numbers(default):
    """Strings of numbers around and far from ``default`` and the bounds the checks use."""
    near = [0, 1, -1, 2, 3, 7, 2**31 - 1, 2**31, 2**32, 2**63, 10**30,
            config_checks.MAX_COUNT, study_config.MAX_SEED, study_config.MAX_SEED + 1]
    ints = st.one_of(st.integers(-2**12, 2**12), st.integers(), st.sampled_from(near))
    floats = st.one_of(st.floats(), st.floats(0, 1), st.sampled_from(
        [0.0, -0.0, 0.5, 1.0, 1.5, 3.5, 1e-300, 1e300, 1e400, -1e400, math.nan, math.inf,
         -math.inf]))
    scale = abs(default) if isinstance(default, (int, float)) else 1
    return st.one_of(
        ints.map(str), floats.map(repr), floats.map(str),
        st.sampled_from([default * 2, default + 1, -default, scale * 1000]).map(str),
        st.sampled_from(JUNK), st.text(max_size=6))


def _values(default):
    """Command-line tokens for an option whose preset value is ``default``: one token,
    or a list of them for a tuple option (hidden sizes; none that reads as another
    option, such as ``-x``: an unrecognized argument, tested below)."""
    if isinstance(default, tuple):
        value = _numbers(default[0]).filter(lambda t: not t.startswith("-")
                                            or t[1:2].isdigit())
        return st.lists(value, max_size=3)
    return _numbers(default).map(lambda token: [token])


def _expected(path, tokens):
    """(the value the tokens parse to, None if they do not; whether the config classes
    accept it). Python's int / float conversion is tyro's."""
    default = FIELDS[path]
    kind = type(default[0]) if isinstance(default, tuple) else type(default)
    try:
        values = [kind(t) for t in tokens]
    except ValueError:
        return None, False
    value = tuple(values) if isinstance(default, tuple) else values[0]
    try:
        _replace(BASE, path, value)
    except ValueError:
        return value, False
    return value, True


def _main(argv, capsys):
    """``run.main(argv)`` with ``--stage status`` on a fresh ``--out``: (exit status,
    stderr, whether ``--out`` was created). The status stage writes nothing in any case
    and, past parsing, refuses a directory without a study ("no study in ..."): so a
    parsed command is told from a refused one without running any stage."""
    with tempfile.TemporaryDirectory() as parent:
        out = os.path.join(parent, "out")
        try:
            code = run.main([*argv, "--out", out, "--stage", "status"])
        except SystemExit as e:  # tyro's own error box: not one line
            code = e.code
        return code, capsys.readouterr().err, os.path.exists(out)


def _names(message, *names):
    """Whether ``message`` names one of ``names`` (``-`` and ``_`` are one in names)."""
    text = message.replace("-", "_")
    return any(n.lstrip("-").replace("-", "_") in text for n in names)


def _refused(err, *names):
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert _names(err, *names), err


SETTINGS = settings(max_examples=200, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


@SETTINGS
@given(data=st.data())
def test_every_numeric_option_is_refused_or_valid(data, capsys):
    """A value for a numeric option: refused in one line naming it (exit 2, nothing
    written) exactly when it does not parse or a config class refuses it; otherwise
    parsed to the config that class builds."""
    path = data.draw(st.sampled_from(sorted(FIELDS)), label="field")
    tokens = data.draw(_values(FIELDS[path]), label="tokens")
    flag = "--" + path.replace("_", "-")
    # One value as --flag=value (a value may start with '-'), a list as separate tokens.
    argv = ([flag, *tokens] if isinstance(FIELDS[path], tuple)
            else [f"{flag}={tokens[0]}"])
    value, valid = _expected(path, tokens)
    code, err, written = _main([*SMOKE, *argv], capsys)
    event("valid" if valid else "refused: " + ("parse" if value is None else "check"))
    assert not written
    if valid:
        assert code == 2 and err.startswith("error: no study in "), (argv, err)
        assert _replace(BASE, path, value) == run.parse([*SMOKE, *argv])
    else:
        assert code == 2, (argv, err)
        _refused(err, flag, path)


# The study's train and test env params of mountaincar (paper-train, paper-test).
PARAMS = {f"--{split}-env-params": make("mountaincar", preset)[1]
          for split, preset in zip(("train", "test"), study_presets("mountaincar"))}
ENV_FIELDS = sorted(f.name for f in dataclasses.fields(PARAMS["--test-env-params"])
                    if np.ndim(getattr(PARAMS["--test-env-params"], f.name)) == 0)


@SETTINGS
@given(data=st.data())
def test_env_params_overrides_are_refused_or_valid(data, capsys):
    """An env-params override (``NAME=VALUE``; unknown names, malformed assignments):
    refused in one line naming the option (exit 2, nothing written) exactly when
    `rlmeta.envs.override`, the check the study applies, refuses it."""
    option = data.draw(st.sampled_from(sorted(PARAMS)))
    name = data.draw(st.one_of(st.sampled_from(ENV_FIELDS), st.sampled_from(["", "nope"])))
    token = data.draw(_numbers(float(getattr(PARAMS[option], name, 1.0))))
    assignment = data.draw(st.sampled_from([f"{name}={token}", f"{name}{token}",
                                            f"{name}={token}={token}"]))
    try:
        override(PARAMS[option], [assignment])
        valid = True
    except ValueError:
        valid = False
    code, err, written = _main([*SMOKE, f"{option}={assignment}"], capsys)
    assert code == 2 and not written
    if valid:
        assert err.startswith("error: no study in "), (assignment, err)
    else:
        _refused(err, option)


@pytest.mark.parametrize("argv, message", [
    (["--dyna.total-steps", "1e99"], "--dyna.total-steps expects an integer, got '1e99'"),
    (["--meta.batch-size", "3.5"], "--meta.batch-size expects an integer, got '3.5'"),
    (["--seed=abc"], "--seed expects an integer, got 'abc'"),
    (["--dyna.dqn.learning-rate", "1e-3x"],
     "--dyna.dqn.learning-rate expects a number, got '1e-3x'"),
    (["--stage", "bogus"],
     "--stage expects one of all, train, evaluate, report, status, got 'bogus'"),
    (["--approaches", "K=0", "K=17"], "--approaches expects values among K=0, K=16, K=32, "
                                      "DEC, INC, INC-DEC, META (space-separated), got 'K=17'"),
    (["--dyna.model.delta-hidden", "32", "abc"],
     "--dyna.model.delta-hidden expects integers (space-separated), got '32 abc'"),
    (["--dyna.total-steps"], "--dyna.total-steps expects an integer, got no value"),
    (["--no-progress", "yes"], "unrecognized argument: yes"),
    (["--dyna.total-steps", "2**40"], "--dyna.total-steps expects an integer"),
    (["--dyna.total-steps", str(2**40)], "dyna.total_steps must be at most 2147483647"),
    (["--test-env-params", "max_steps_in_episode=inf"],
     "--test-env-params: env params field 'max_steps_in_episode' takes an int, got 'inf'"),
    (["--test-env-params", "max_steps_in_episode=1e99"], "must be an int in [-2147483648, "),
])
def test_parse_errors_name_the_option_and_what_it_expects(argv, message, capsys):
    """The messages themselves, for a few hand-picked examples and one of each kind."""
    code, err, written = _main([*SMOKE, *argv], capsys)
    assert code == 2 and not written
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err, err

"""`--env gymnax:<id>`: a CartPole-v1 smoke study end to end, params
overrides recorded and applied, and the refusals (before any compute, nothing written)."""

from __future__ import annotations

import json
import os

import pytest

from helpers import check_outputs, cli


@pytest.fixture(scope="module")
def smoke_cartpole(run_env, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("smoke") / "cartpole")
    result = cli(["--env", "gymnax:CartPole-v1", "--preset", "smoke", "--out", out,
                  "--no-progress", "--test-env-params", "gravity=12.0", "masspole=0.2"],
                 run_env, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def test_smoke_cartpole_end_to_end(smoke_cartpole):
    check_outputs(smoke_cartpole, "gymnax:CartPole-v1", paper=False)
    with open(os.path.join(smoke_cartpole, "config.json")) as f:
        record = json.load(f)
    assert record["study"]["test_env_params"] == ["gravity=12.0", "masspole=0.2"]
    assert record["study"]["train_env_params"] == []
    # What the env declares for the fidelity options is recorded.
    assert record["env_declares"] == {"observation_structure": "per-dimension bounds",
                                      "known_termination": False}
    # The smoke preset scales with CartPole's 500-step limit: 3 phases of 500 steps.
    assert record["study"]["dyna"]["phase_steps"] == 500
    with open(os.path.join(smoke_cartpole, "results.json")) as f:
        results = json.load(f)
    assert results["paper"] is None
    # CartPole pays +1 per step: scores are positive episode lengths.
    for runs in results["runs"].values():
        assert all(1 <= s <= 500 for s in runs["score"])
    md = open(os.path.join(smoke_cartpole, "results.md")).read()
    assert "`default params, gravity=12.0, masspole=0.2`" in md
    assert "| failed |" in md and "| - |" in md  # no failure score for CartPole


def _main(args, out):
    from experiments import run

    try:
        return run.main([*args, "--out", str(out)])
    except SystemExit as e:  # tyro's own parse errors exit
        return e.code


@pytest.mark.parametrize(
    "args,message",
    [
        (["--env", "gymnax:Pendulum-v1"], "actions are continuous"),
        (["--env", "gymnax:MountainCarContinuous-v0"], "actions are continuous"),
        (["--env", "gymnax:Breakout-MinAtar"], "shape (10, 10, 4) (an image or a grid)"),
        (["--env", "gymnax:FrozenLake-misc"], "not a vector"),
        (["--env", "gymnax:MNISTBandit-bsuite"], "downloads MNIST"),
        (["--env", "gymnax:CartPole-v9"], "unknown gymnax env 'CartPole-v9'; gymnax has: "),
        (["--env", "cartpole"], "valid envs: acrobot, mountaincar or gymnax:<id>"),
        (["--env", "gymnax:CartPole-v1", "--preset", "paper"], "use --preset small or smoke"),
        (["--env", "gymnax:CartPole-v1", "--test-env-params", "gravty=12"],
         "--test-env-params: unknown env params field 'gravty'; valid fields: force_mag, "
         "gravity, length"),
        (["--env", "gymnax:CartPole-v1", "--train-env-params", "gravity"], "not name=value"),
        (["--env", "gymnax:CartPole-v1", "--train-env-params", "max_steps_in_episode=1.5"],
         "takes an int"),
        (["--env", "acrobot", "--preset", "smoke", "--test-env-params", "gravity=x"],
         "takes a float"),
        (["--env", "gymnax:CartPole-v1", "--dyna.known-termination"],
         "declares no goal test"),
    ],
)
def test_refused_before_anything_is_written(tmp_path, capsys, args, message):
    out = tmp_path / "out"
    code = _main(args, out)
    stderr = capsys.readouterr().err
    assert code == 2
    assert message in " ".join(stderr.split()), stderr
    assert stderr.count("\n") == 1  # one line
    assert not out.exists()


def test_gymnax_presets_scale_with_the_step_limit():
    from experiments import run
    from experiments.study import output

    small = run.parse(["--env", "gymnax:MountainCar-v0"])  # small is a gymnax env's default
    assert small.preset == "small"
    assert (small.dyna.phase_steps, small.dyna.total_steps) == (1600, 16_000)
    cartpole = run.parse(["--env", "gymnax:CartPole-v1", "--preset", "smoke"])
    assert (cartpole.dyna.phase_steps, cartpole.dyna.total_steps) == (500, 1500)
    assert output.output_dir(cartpole) == os.path.join("runs", "gymnax-CartPole-v1-smoke")
    # Acrobot-v1 declares its (cos, sin) pairs: projection is accepted.
    config = run.parse(["--env", "gymnax:Acrobot-v1", "--dyna.project-observations"])
    assert config.dyna.project_observations


def test_overrides_reach_both_splits_of_our_envs():
    from experiments import run
    from experiments.study.config import study_env

    config = run.parse(["--env", "acrobot", "--preset", "smoke",
                        "--train-env-params", "gravity=10.5", "--test-env-params",
                        "link_mass_2=0.9"])
    _, train = study_env(config, "train")
    _, test = study_env(config, "test")
    assert float(train.gravity) == 10.5 and float(train.link_mass_2) == 1.0
    assert float(test.gravity) == 12.0 and float(test.link_mass_2) == 0.9  # paper-test + it

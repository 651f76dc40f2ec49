"""A metareasoner that picks K outright (``--meta.rollout-length-actions direct``) through
every stage of a real study at smoke scale: its greedy K can be any rung of the UP ladder
at the first decision (the paper's actions reach only 0 or 1 there); a direct-K
population trains through the study CLI, falls back one checkpoint generation and
resumes to the same bytes; the probe scores each member and their ensemble."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.study import checkpoint, stages
from rlmeta.dyna import make_dyna
from rlmeta.envs import make
from rlmeta.meta import MetaConfig, make_meta_trainer, num_actions, up_ladder
from helpers import REPO, cli, flip_byte, snapshot, tiny_config


def _forcing(params, action: int, count: int):
    """The meta-DQN's params with its output layer replaced so that every state's
    greedy action is ``action``: kernel 0, bias one-hot."""
    layers = params["params"]
    last = max(layers, key=lambda name: int(name.split("_")[-1]))
    out = dict(layers)
    out[last] = {"kernel": jnp.zeros_like(layers[last]["kernel"]),
                 "bias": jax.nn.one_hot(action, count, dtype=jnp.float32) * 10.0}
    return {**params, "params": out}


@pytest.mark.parametrize("actions", ["direct", "steps"])
def test_the_greedy_first_k_is_any_rung_only_with_direct_actions(actions):
    env, params = make("mountaincar", "paper-train")
    dyna = make_dyna(env, tiny_config(total_steps=400))  # two decisions
    config = MetaConfig(rollout_length_actions=actions, batch_size=2, replay_capacity=8)
    trainer = make_meta_trainer(dyna, config, int(params.max_steps_in_episode))
    count = num_actions(config, dyna.config.max_rollout_length)
    meta = trainer.init(jax.random.PRNGKey(0))
    play = jax.jit(lambda meta, keys: trainer.play(meta, keys, params, 0.0, False)[1])
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    first = []
    for action in range(count):
        agent = meta.agent.replace(params=_forcing(meta.agent.params, action, count))
        first.append(int(play(meta.replace(agent=agent), keys).rollout_lengths[0, 0]))
    ladder = up_ladder(dyna.config.max_rollout_length)
    if actions == "direct":
        assert count == len(ladder) == 10 and first == list(ladder)
    else:  # UP, DOWN, NOOP from K = 0
        assert first == [1, 0, 0]


# ---- the study CLI: a direct-K population, its fallback and resume, the probe ---------

ARGS = ["--env", "mountaincar", "--preset", "smoke", "--no-progress",
        "--meta.rollout-length-actions", "direct"]
POPULATION = [*ARGS, "--stage", "train", "--meta.population", "2", "--seed", "1"]


@pytest.fixture(scope="module")
def population(run_env, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("direct") / "population")
    result = cli([*POPULATION, "--out", out], run_env, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    return out


def test_a_direct_population_trains_falls_back_and_resumes_exactly(population, run_env,
                                                                    tmp_path):
    with open(os.path.join(population, "config.json")) as f:
        recorded = json.load(f)["study"]["meta"]
    assert recorded["rollout_length_actions"] == "direct" and recorded["population"] == 2
    saved = checkpoint.load(os.path.join(population, stages.TRAIN_CKPT), readonly=True)
    ks = np.asarray(saved["records"][stages.member_name(1)]["rollout_lengths"])
    assert set(np.unique(ks)) <= set(up_ladder(32))  # every K a rung, chosen outright
    finished = snapshot(population)
    out = str(tmp_path / "damaged")
    shutil.copytree(population, out)
    flip_byte(os.path.join(out, stages.TRAIN_CKPT))
    result = cli([*POPULATION, "--out", out], run_env, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "meta-batch 2/2" in result.stdout and "meta-batch 1/2" not in result.stdout
    assert sum(line.startswith("warning:") for line in result.stderr.splitlines()) == 1
    after = snapshot(out)
    for name, data in finished.items():
        assert after[name] == data, name


def test_the_probe_scores_direct_members_and_their_ensemble(population, run_env, tmp_path):
    out = str(tmp_path / "probe")
    result = subprocess.run(
        [sys.executable, "-m", "tools.meta_probe", population, "--ensemble", "both",
         population, "--baselines", "--runs", "2", "--batch-size", "2", "--out",
         out, "--no-progress"],
        cwd=REPO, env=run_env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    with open(os.path.join(out, "probe.json")) as f:
        reported = json.load(f)
    assert set(reported["scores"]) == {"META population/seed-1", "META population/seed-2",
                                       "META both"}
    for row, ks in reported["mean_rollout_length"].items():
        assert len(ks) == 3, row
    with open(os.path.join(out, "config.json")) as f:
        rows = json.load(f)["rows"]
    assert rows["META both"]["ensemble"][0]["meta"]["rollout_length_actions"] == "direct"

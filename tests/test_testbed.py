"""The synthetic inner process with a known answer (`rlmeta.testbed`): its optimum against
an exhaustive search, its expectations against simulation, its runs' determinism and
vmap-invariance, and the metareasoner training on it through a study's code path."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta import schedules
from rlmeta import testbed as tb
from rlmeta.meta import MetaConfig, make_meta_trainer

TINY = tb.TestbedConfig(num_phases=4, max_rollout_length=4, quality_levels=3)
TINY_PARAMS = tb.TestbedParams(curvature=3.0, center_start=0.2, center_step=1.1,
                               center_trend=-0.8, drift=0.2)


def _expectimax(config, params, t, k, quality, actions="steps", tables=None):
    """The best expected planning gain to go over the whole tree of histories: every
    meta-action at every node and every quality move, nothing merged (so a policy may
    look at the whole history; the optimum must not gain from it)."""
    if t == config.num_phases:
        return 0.0
    if tables is None:  # the action table and quality moves, once per search
        tables = (tb.next_rollout_lengths(config, actions),
                  tb.quality_transition(config, params), jax.tree.map(np.float64, params))
    moves, step, numpy_params = tables
    best = -np.inf
    for next_k in moves[k]:
        gain = float(tb.planning_gain(numpy_params, int(next_k), quality, t,
                                      config.num_phases, xp=np))
        after = sum(p * _expectimax(config, params, t + 1, int(next_k), q, actions, tables)
                    for q, p in enumerate(step[quality]) if p > 0)
        best = max(best, gain + after)
    return best


@pytest.mark.parametrize("actions", ["steps", "direct"])
def test_optimum_equals_exhaustive_search(actions):
    exact = tb.optimum(TINY, TINY_PARAMS, actions)
    searched = np.mean([_expectimax(TINY, TINY_PARAMS, 0, 0, q, actions)
                        for q in range(TINY.quality_levels)])
    assert exact.value == pytest.approx(searched, abs=1e-9)
    # It looks at the run: it beats the best K sequence that does not.
    assert exact.value > tb.best_open_loop(TINY, TINY_PARAMS)[0] + 0.1


def test_a_direct_choice_reaches_every_ladder_k_at_once():
    """``direct``: action a leads to the a-th K of the UP ladder from any K; its optimum
    can only be higher than UP / DOWN / NOOP's (every step's K is one of its choices
    here, where the ladder is all of 0 .. cap)."""
    from rlmeta.meta import up_ladder

    direct = tb.next_rollout_lengths(TINY, "direct")
    assert direct.shape == (TINY.max_rollout_length + 1, len(up_ladder(4)))
    np.testing.assert_array_equal(direct, np.tile(up_ladder(4), (5, 1)))
    assert set(up_ladder(4)) == set(range(5))
    assert (tb.optimum(TINY, TINY_PARAMS, "direct").value
            >= tb.optimum(TINY, TINY_PARAMS).value - 1e-12)
    with pytest.raises(ValueError, match="rollout_length_actions"):
        MetaConfig(rollout_length_actions="jump")


def _simulate(config, params, policy, runs=4096, seed=0):
    """Mean score of ``runs`` testbed runs under ``policy(t, K, quality) -> K``
    (numpy, reading the run's true quality), played step by step."""
    testbed = tb.make_testbed(config)
    init, phase, plan, evaluate = (jax.jit(jax.vmap(f)) for f in (
        testbed.init, testbed.phase, testbed.plan,
        lambda s, key: testbed.evaluate(s, key, 1)))
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    state = init(keys, jax.tree.map(lambda x: jnp.full((runs,), x), params))
    k = np.zeros(runs, np.int64)
    for t in range(config.num_phases):
        state, _ = phase(state)
        k = policy(t, k, np.asarray(state.quality))
        state, _ = plan(state, jnp.asarray(k, jnp.int32))
    return np.asarray(evaluate(state, jax.random.split(jax.random.PRNGKey(seed + 1), runs)))


def test_simulation_matches_the_expectations_without_noise():
    """With no J, learning or reveal noise a run's score is fixed by its quality path:
    the optimal policy's and each schedule's mean over runs match their exact values."""
    quiet = TINY_PARAMS.replace(j_noise=0.0, learning_noise=0.0, outcome_noise=0.0)
    exact = tb.optimum(TINY, quiet)
    moves = tb.next_rollout_lengths(TINY)
    optimal = lambda t, k, q: moves[k, exact.actions[t, k, q]]
    scores = _simulate(TINY, quiet, optimal)
    se = scores.std() / np.sqrt(len(scores))
    assert abs(scores.mean() - tb.expected_score(TINY, quiet, exact.value)) < 4 * se + 1e-3
    for name in ("K=0", "INC-DEC"):
        ks = np.asarray(schedules.rollout_lengths(name, TINY.num_phases, TINY.max_rollout_length))
        scores = _simulate(TINY, quiet, lambda t, k, q: np.full_like(k, ks[t]))
        want = tb.expected_score(TINY, quiet, tb.schedule_value(TINY, quiet, ks))
        assert abs(scores.mean() - want) < 4 * scores.std() / np.sqrt(len(scores)) + 1e-3


def test_answers_order_and_defaults():
    """The optimum beats the best open-loop sequence, which beats (or ties) every paper
    schedule, and the gap is what the report divides by."""
    config, params = tb.TestbedConfig(), tb.TestbedParams()
    known = tb.answers(config, params)
    assert known["optimum"] > known["open_loop"] >= max(known["schedules"].values())
    assert known["gap"] == pytest.approx(known["optimum"]
                                         - known["schedules"][known["best_schedule"]])


def test_runs_are_deterministic_vmap_invariant_and_independent():
    testbed = tb.make_testbed(TINY)
    ks = jnp.array([0, 1, 2, 3])
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    batch = jax.tree.map(lambda x: jnp.full((8,), x), TINY_PARAMS)
    _, stats, plans, scores = jax.jit(jax.vmap(testbed.run, in_axes=(0, 0, None)))(
        keys, batch, ks)
    _, alone_stats, _, alone = jax.jit(testbed.run)(keys[5], TINY_PARAMS, ks)
    assert float(scores[5]) == float(alone)
    np.testing.assert_array_equal(stats.mean_return[5], alone_stats.mean_return)
    np.testing.assert_array_equal(plans.rollout_length[0], ks)
    assert len(np.unique(np.asarray(scores))) == 8  # every seed its own run


def test_the_metareasoner_trains_on_the_testbed():
    """`make_meta_trainer` with the paper's MetaConfig plays and learns on the testbed as
    on Dyna-DQN: its meta-state reads the testbed's J and model-error statistics."""
    config = tb.TestbedConfig()
    testbed = tb.make_testbed(config)
    trainer = make_meta_trainer(testbed, MetaConfig(), config.episode_limit)
    meta = trainer.init(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), 10)
    play = jax.jit(trainer.play)
    learned, episodes = play(meta, keys, tb.TestbedParams(), 1.0, True)
    assert episodes.score.shape == (10,) and episodes.rollout_lengths.shape == (10, 12)
    assert int(learned.episodes) == 10 and int(learned.agent.num_updates) == 10 * 12 * 10
    np.testing.assert_allclose(np.sum(episodes.rewards, axis=1),
                               episodes.score - episodes.stats.mean_return[:, 0], rtol=1e-5)


def test_a_direct_metareasoner_picks_ks_of_the_ladder():
    """With ``rollout_length_actions="direct"`` the meta-DQN has one output per ladder K
    and every decision's K is the chosen ladder entry, from any K before."""
    from rlmeta.meta import up_ladder

    config = tb.TestbedConfig()
    trainer = make_meta_trainer(tb.make_testbed(config),
                                MetaConfig(rollout_length_actions="direct"),
                                config.episode_limit)
    meta = trainer.init(jax.random.PRNGKey(0))
    assert [x.shape for x in jax.tree.leaves(meta.agent.params)][-2:] == [(10,), (32, 10)]
    keys = jax.random.split(jax.random.PRNGKey(1), 10)
    _, episodes = jax.jit(trainer.play)(meta, keys, tb.TestbedParams(), 1.0, True)
    ladder = np.asarray(up_ladder(config.max_rollout_length))
    np.testing.assert_array_equal(episodes.rollout_lengths, ladder[episodes.actions])
    assert len(np.unique(np.asarray(episodes.actions))) > 3  # more than UP/DOWN/NOOP
    features = jax.random.uniform(jax.random.PRNGKey(2), (5, 5))
    assert np.asarray(trainer.greedy_rollout_lengths(meta.agent.params, features)).max() < 10


def test_the_screens_rule_reads_the_paired_differences():
    """`experiments.testbed.verdict`: a cell helps when its paired CI at the chosen budget
    lies above 0, closes the gap when its share's CI also reaches 1; the best helping
    cell is the one to confirm."""
    from experiments import testbed as et

    def cell(share, low, high, paired_low=None):
        out = {"share_of_gap": [{"mean": 0.0, "ci95": [0, 0]}] * 2
               + [{"mean": share, "ci95": [low, high]}]}
        if paired_low is not None:
            out["paired_difference"] = [{"mean": 0.0, "ci95": [0, 0]}] * 2 + [
                {"mean": paired_low + 0.05, "ci95": [paired_low, paired_low + 0.1]}]
        return out

    record = {"budgets": [500, 1000, et.CHOSEN_BUDGET], "cells": {
        "paper": cell(0.8, 0.75, 0.85), "a": cell(0.9, 0.85, 0.95, 0.02),
        "b": cell(1.0, 0.96, 1.04, 0.1), "c": cell(1.1, 0.9, 1.3, -0.01)}}
    assert et.verdict(record) == {"budget": et.CHOSEN_BUDGET, "helps": ["a", "b"],
                                  "closes": ["b"], "confirm": "b"}
    record["cells"] = {"paper": record["cells"]["paper"], "c": record["cells"]["c"]}
    assert et.verdict(record)["confirm"] is None


def test_policies_replay_a_metareasoners_own_runs():
    """`experiments.testbed.policy_scores` plays the runs `MetaTrainer.play` plays from
    the same run keys: replaying a metareasoner's own K choices gives its scores exactly
    (so the optimum and the schedules are scored on META's very runs)."""
    from experiments.testbed import policy_scores

    config = tb.TestbedConfig(num_phases=6)
    params = tb.TestbedParams()
    trainer = make_meta_trainer(tb.make_testbed(config), MetaConfig(), config.episode_limit)
    keys = jax.random.split(jax.random.PRNGKey(4), 16)
    episodes = jax.jit(trainer.play)(trainer.init(jax.random.PRNGKey(5)), keys, params,
                                     0.5, False)[1]
    ks = np.asarray(episodes.rollout_lengths)
    replayed = policy_scores(config, params, keys, lambda t, k, q: ks[:, t])
    np.testing.assert_array_equal(replayed, np.asarray(episodes.score))


def _fake_study(directory, config, params, runs=400):
    """A study directory (results.json, phases.csv) of the testbed's own runs under the
    six schedules."""
    import csv
    import json
    import os

    testbed = tb.make_testbed(config)
    play = jax.jit(jax.vmap(testbed.run, in_axes=(0, None, None)))
    os.makedirs(directory, exist_ok=True)
    results, lines = {}, []
    for i, row in enumerate(schedules.SCHEDULES):
        ks = schedules.rollout_lengths(row, config.num_phases, config.max_rollout_length)
        _, stats, _, score = play(jax.random.split(jax.random.PRNGKey(i), runs), params, ks)
        results[row] = {"score": np.asarray(score).tolist()}
        j = np.asarray(stats.mean_return)
        lines += [{"approach": row, "run": r, "phase": t + 1, "mean_return": j[r, t]}
                  for r in range(runs) for t in range(config.num_phases)]
    with open(os.path.join(directory, "results.json"), "w") as f:
        json.dump({"runs": results}, f)
    with open(os.path.join(directory, "phases.csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, ["approach", "run", "phase", "mean_return"])
        writer.writeheader()
        writer.writerows(lines)


def test_calibration_recovers_the_noise_of_the_testbeds_own_runs(tmp_path):
    """The moment fit (`experiments.testbed.fit_noise`) on runs of a testbed with known
    noise finds that noise; the effect fit reproduces the schedules' means."""
    from experiments import testbed as et

    config = tb.TestbedConfig(episode_limit=200)
    truth = tb.TestbedParams(start_return=-200.0, base_gain=12.0, curvature=0.5,
                             center_start=1.0, center_step=0.5, center_trend=0.5,
                             j_noise=6.0, learning_noise=9.0, outcome_noise=30.0)
    _fake_study(str(tmp_path), config, truth)
    record = et.calibrate(str(tmp_path), config)
    for name in ("j_noise", "learning_noise", "outcome_noise"):
        assert record["noise"][name] == pytest.approx(float(getattr(truth, name)), rel=0.15)
    moments = record["moments"]
    for row, residual in record["fit_residuals"].items():  # within the means' sampling error
        se = np.hypot(moments[row]["sd"], moments["K=0"]["sd"]) / np.sqrt(moments[row]["n"])
        assert abs(residual) < 3 * se, row
    fitted = tb.TestbedParams(**record["params"])
    for row, m in record["moments"].items():  # fitted exact means vs. the runs' means
        ks = schedules.rollout_lengths(row, config.num_phases, config.max_rollout_length)
        exact = tb.expected_score(config, fitted, tb.schedule_value(config, fitted, ks))
        assert exact == pytest.approx(m["mean"], abs=4 * m["sd"] / np.sqrt(m["n"]) + 1.0)


LEARNING_BUDGET, LEARNING_THRESHOLD = 500, 0.6


def learned_share(meta_config=None, seeds=2, eval_runs=256):
    """The paper's meta-DQN on the calibrated testbed without noise: its mean share of
    the gap from the best schedule to the optimum after `LEARNING_BUDGET` meta-episodes
    (the optimum and the schedule scored on the same runs)."""
    import os

    from experiments import testbed as et
    from helpers import REPO

    config, params = et.load_calibration(os.path.join(REPO, "runs", "testbed",
                                                      "calibration.json"))
    quiet = et.scaled_noise(params, 0.0)
    known = tb.answers(config, quiet)
    scores = et.train_and_score(config, quiet, seeds, (LEARNING_BUDGET,), eval_runs,
                                meta_config=meta_config)[0]
    reference = et.reference_scores(config, quiet, et.evaluation_keys(et.SWEEP_SEED,
                                                                      eval_runs), known)
    return et.share_of_gap(scores, float(reference["best_schedule"].mean()),
                           float(reference["optimum"].mean()))["mean"]


def test_the_meta_dqn_learns_the_known_answer():
    """Without noise, the paper's metareasoner recovers most of the gap from the best
    schedule to the optimum within 500 meta-episodes: the sweep's 8 meta-seeds reached
    0.81-0.96 of it there (runs/testbed/sweep-to-4000), and these two 0.89. Below 0.6
    means learning broke. Measured by breaking it on purpose (docs/findings.md): a
    sign-flipped reward gives -1.22, a target network never copied 0.14, no exploration
    (epsilon 0) 0.40, a replay that keeps only the newest 10 transitions 0.25; milder
    bugs pass (every update drawing the same minibatch indices: 0.79; the terminal flag
    dropped: 0.73)."""
    assert learned_share() > LEARNING_THRESHOLD


def test_the_schedules_do_not_say_how_much_runs_differ():
    """`experiments.testbed.fit_effects` with ``center_step`` held: the fit of the
    committed calibration's schedule means is the same whatever the step (the knob is
    not identified), while the gap to the optimum grows with it."""
    import json
    import os

    from experiments import testbed as et
    from helpers import REPO

    path = os.path.join(REPO, "runs", "testbed", "calibration.json")
    config, params = et.load_calibration(path)
    with open(path) as f:
        moments = json.load(f)["moments"]
    gaps, fits = [], []
    for step in (1.0, 3.0):
        fitted, residuals = et.fit_effects(config, moments, params, center_step=step)
        assert float(fitted.center_step) == step
        known = tb.answers(config, fitted)
        gaps.append(known["gap"])
        fits.append([known["schedules"][r] for r in et.SCHEDULE_ROWS])
    np.testing.assert_allclose(fits[0], fits[1], atol=0.05)
    assert gaps[1] > gaps[0] + 10.0


def test_the_error_feature_gain_against_its_limits_and_a_simulation():
    """`rlmeta.testbed.error_feature_gain`: with the feature exact it is the oracle gain;
    with it buried in noise it is the best single K's mean effect; in between it falls
    monotonically, and matches a Monte Carlo of the Bayes controller it integrates."""
    config = tb.TestbedConfig()
    params = tb.TestbedParams(curvature=0.3, center_start=-1.0, center_step=1.5)
    ks = np.asarray(schedules.rollout_lengths("INC-DEC", 12, 32))
    choices = (0, 8, 23, 32)
    exact = tb.one_step_answers(config, params, ks, 4, choices)
    assert exact["oracle_gain"] > max(exact["mean_effects"]) + 1.0  # runs do differ
    gains = [tb.error_feature_gain(config, params.replace(reveal_noise=s), ks, 4, choices)
             for s in (0.0, 10.0, 40.0, 160.0, 1e5)]
    assert gains[0] == pytest.approx(exact["oracle_gain"], abs=1e-9)
    assert gains[-1] == pytest.approx(max(exact["mean_effects"]), abs=1e-3)
    assert all(a >= b - 1e-9 for a, b in zip(gains, gains[1:]))
    # Monte Carlo at reveal_noise 40: draw q and the feature, pick by the posterior mean.
    rng = np.random.default_rng(0)
    table = tb.gain_table(config, params)[4]
    effects = table[list(choices)] - table[int(ks[4])]  # [K, Q]
    pi = tb.quality_distribution(config, params)[4]
    levels = -(4 - np.arange(5)) * 40.0
    q = rng.choice(5, size=400_000, p=pi)
    f = levels[q] + 40.0 * rng.normal(size=q.size)
    posterior = pi * np.exp(-0.5 * ((f[:, None] - levels) / 40.0) ** 2)
    chosen = np.argmax(posterior @ effects.T, axis=1)
    simulated = effects[chosen, q]
    assert gains[2] == pytest.approx(simulated.mean(), abs=4 * simulated.std() / np.sqrt(q.size))
    with pytest.raises(ValueError, match="lack the schedule's K"):
        tb.error_feature_gain(config, params, ks, 4, (0, 32))


def test_screen_points_in_closed_form():
    """`experiments.testbed.screen_points`: a cell's points against the best schedule
    and, paired by meta-seed, against the paper cell (constant offsets: CIs of width 0)."""
    from experiments import testbed as et

    record = {"calibration": "c.json", "meta_seeds": 3, "seed": 7, "eval_runs": 10,
              "budgets": [500, 2000], "answers": {"best_schedule": "DEC"},
              "on_these_runs": {"best_schedule": -180.0, "optimum": -184.0,
                                "optimum_direct": -178.0},
              "cells": {"paper": {"scores": [[-190.0, -188.0, -186.0]] * 2},
                        "direct-K": {"scores": [[-185.0, -183.0, -181.0]] * 2}}}
    text = et.screen_points(record)
    assert "optimum -4.0 against it, the direct choice's +2.0" in text
    assert "| paper | 500 | -8.0 [" in text
    assert "| direct-K | 2000 | -3.0 [" in text and "| +5.0 [+5.0, +5.0] |" in text

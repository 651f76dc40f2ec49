"""Model fidelity: observation structure, terminal options, diagnostics.

Checked against closed-form answers (an exact model has zero k-step error, a model with a
constant offset has error k x offset), against the envs' own functions (the goal test on
observations equals the one on states; real observations are on the observation space),
and for the options' effects inside a run (projected rollouts stay on the unit circle,
known termination labels D' by the env's test, a K = 0 run does not depend on any option).
"""

from __future__ import annotations

import dataclasses
import os
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from helpers import tiny_config  # noqa: E402

from rlmeta import buffer as replay  # noqa: E402
from rlmeta import diagnostics as diag  # noqa: E402
from rlmeta.buffer import Transition  # noqa: E402
from rlmeta.dyna import make_dyna  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.envs import acrobot, mountaincar  # noqa: E402
from rlmeta.envs.structure import off_space, project  # noqa: E402
from rlmeta.model import THRESHOLD_GRID, VALIDATION_EVERY, ModelConfig, make_model  # noqa: E402


def _random_states(env_name, n, key):
    env, params = make(env_name, "paper-train")
    keys = jax.random.split(key, 4)
    if env_name == "mountaincar":
        pos = jax.random.uniform(keys[0], (n,), minval=-1.2, maxval=0.6)
        vel = jax.random.uniform(keys[1], (n,), minval=-0.07, maxval=0.07)
        return env, params, mountaincar.MountainCarState(pos, vel, jnp.zeros((n,), jnp.int32))
    s = jax.random.uniform(keys[0], (4, n), minval=-jnp.pi, maxval=jnp.pi)
    return env, params, acrobot.AcrobotState(s[0], s[1], 3 * s[2], 6 * s[3],
                                             jnp.zeros((n,), jnp.int32))


def _real_observations(env_name, steps=300, key=0):
    """Observations of one random-policy trajectory with autoreset: ``[steps, n]``."""
    env, params = make(env_name, "paper-train")
    obs, state = env.reset(jax.random.PRNGKey(key), params)

    def body(carry, k):
        obs, state = carry
        action = jax.random.randint(k, (), 0, env.num_actions)
        obs, state, *_ = env.step_autoreset(k, state, action, params)
        return (obs, state), obs

    _, seen = jax.lax.scan(body, (obs, state), jax.random.split(jax.random.PRNGKey(key + 1),
                                                                steps))
    return env, params, seen


# ---------------------------------------------------------------- observation structure


@pytest.mark.parametrize("env_name", ["mountaincar", "acrobot"])
def test_goal_test_on_observations_equals_the_one_on_states(env_name):
    env, params, states = _random_states(env_name, 4096, jax.random.PRNGKey(0))
    obs = jax.vmap(env.observe, in_axes=(0, None))(states, params)
    on_states = jax.vmap(env.is_terminal, in_axes=(0, None))(states, params)
    on_obs = jax.vmap(env.is_terminal_observation, in_axes=(0, None))(obs, params)
    assert 0 < int(on_states.sum()) < 4096  # both answers occur
    if env_name == "mountaincar":
        np.testing.assert_array_equal(on_obs, on_states)
        # The left-hill goal of paper-test too.
        _, test_params = make(env_name, "paper-test")
        np.testing.assert_array_equal(
            jax.vmap(env.is_terminal_observation, in_axes=(0, None))(obs, test_params),
            jax.vmap(env.is_terminal, in_axes=(0, None))(states, test_params))
    else:  # the same height by another formula: equal away from rounding at the goal
        height = -jnp.cos(states.theta1) - jnp.cos(states.theta1 + states.theta2)
        near = np.abs(np.asarray(height) - 1.0) < 1e-5
        np.testing.assert_array_equal(np.asarray(on_obs)[~near], np.asarray(on_states)[~near])


@pytest.mark.parametrize("env_name", ["mountaincar", "acrobot"])
def test_real_observations_are_on_the_space_and_projection_keeps_them(env_name):
    env, params, obs = _real_observations(env_name)
    off = off_space(env.observation_structure, obs, params)
    np.testing.assert_allclose(off.unit_circle_error, 0.0, atol=1e-6)
    assert not bool(jnp.any(off.out_of_bounds))
    np.testing.assert_allclose(project(env.observation_structure, obs, params), obs, atol=2e-7)


def test_acrobot_projection_normalises_pairs_and_clips_velocities():
    env, params = make("acrobot", "paper-train")
    obs = jnp.array([[2.0, 0.0, 0.3, 0.4, 100.0, -100.0],
                     [0.0, 0.0, -3.0, 4.0, 0.5, 0.5]])
    off = off_space(env.observation_structure, obs, params)
    np.testing.assert_allclose(off.unit_circle_error, [(1.0 + 0.5) / 2, (1.0 + 4.0) / 2])
    np.testing.assert_array_equal(off.out_of_bounds, [True, True])  # 2.0 > 1; -3 < -1
    p = project(env.observation_structure, obs, params)
    np.testing.assert_allclose(p[0], [1.0, 0.0, 0.6, 0.8, 4 * np.pi, -9 * np.pi], rtol=1e-6)
    np.testing.assert_allclose(p[1], [1.0, 0.0, -0.6, 0.8, 0.5, 0.5], rtol=1e-6)  # no direction: 0
    again = off_space(env.observation_structure, p, params)
    np.testing.assert_allclose(again.unit_circle_error, 0.0, atol=1e-6)
    assert not bool(jnp.any(again.out_of_bounds))


def test_mountaincar_projection_clips_and_stops_at_the_left_wall():
    env, params = make("mountaincar", "paper-train")
    obs = jnp.array([[-1.5, -0.01], [0.9, 0.2], [-1.2, -0.03], [-0.5, 0.01]])
    off = off_space(env.observation_structure, obs, params)
    np.testing.assert_array_equal(off.out_of_bounds, [True, True, True, False])
    np.testing.assert_array_equal(off.unit_circle_error, 0.0)  # no angle pairs
    p = project(env.observation_structure, obs, params)
    np.testing.assert_allclose(p, [[-1.2, 0.0], [0.6, 0.07], [-1.2, 0.0], [-0.5, 0.01]],
                               rtol=1e-6)


# ---------------------------------------------------------------- diagnostics kernels


class TestDiagnostics(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_terminal_metrics_closed_form(self):
        predicted = jnp.array([1, 1, 0, 0, 1, 0, 1], bool)
        actual = jnp.array([1, 0, 1, 0, 1, 0, 1], bool)
        valid = jnp.array([1, 1, 1, 1, 1, 1, 0], bool)  # the last row does not count
        counts = self.variant(diag.confusion_counts)(predicted, actual, valid)
        np.testing.assert_array_equal(counts, [2, 1, 1, 2])
        m = self.variant(diag.terminal_metrics)(counts)
        np.testing.assert_allclose([m.precision, m.recall, m.predicted_rate, m.true_rate],
                                   [2 / 3, 2 / 3, 3 / 6, 3 / 6], rtol=1e-6)
        none = diag.terminal_metrics(jnp.array([0, 0, 0, 5]))
        assert np.isnan(none.precision) and np.isnan(none.recall)
        assert float(none.predicted_rate) == 0.0 and float(none.true_rate) == 0.0

    @chex.variants(with_jit=True, without_jit=True)
    def test_exact_model_has_zero_error_and_offset_model_k_times_offset(self):
        # Real dynamics s' = s + d; rows of one long trajectory, M = 3 sequences.
        m, h, n = 3, 32, 2
        d = jnp.array([0.1, -0.2])
        start = jnp.array([[0.0, 1.0], [2.0, -1.0], [5.0, 5.0]])
        path = [start]
        for _ in range(h):  # iterated in float32: row t's next obs is row t + 1's obs
            path.append(path[-1] + d)
        path = jnp.stack(path, axis=1)  # [M, H + 1, n]
        rows = Transition(path[:, :-1], jnp.zeros((m, h), jnp.int32), jnp.zeros((m, h)),
                          path[:, 1:], jnp.zeros((m, h)))
        lengths = diag.sequence_lengths(rows, jnp.ones((m, h), bool))
        np.testing.assert_array_equal(lengths, [h] * m)
        scale = jnp.array([0.5, 2.0])

        def errors(offset):
            def step(o, a):
                nxt = o + d + offset
                return nxt, nxt

            predicted, _ = diag.open_loop(step, rows.obs[:, 0], rows.action)
            return diag.at_horizons(diag.state_error(predicted, rows.next_obs, scale), lengths)

        np.testing.assert_allclose(self.variant(errors)(jnp.zeros(n)), 0.0, atol=1e-5)
        c = jnp.array([0.01, 0.04])
        per_step = float(np.sqrt(np.mean((np.asarray(c) / np.asarray(scale)) ** 2)))
        np.testing.assert_allclose(self.variant(errors)(c),
                                   [k * per_step for k in diag.HORIZONS], rtol=1e-4)

    def test_sequences_stop_at_terminals_episode_ends_and_the_buffer_end(self):
        obs = jnp.arange(8, dtype=jnp.float32)[:, None]
        next_obs = obs + 1
        next_obs = next_obs.at[3].set(100.0)  # an autoreset after row 3
        terminated = jnp.zeros(8).at[5].set(1.0)  # a goal at row 5
        data = jax.vmap(replay.pack)(Transition(obs, jnp.zeros(8, jnp.int32), jnp.zeros(8), next_obs,
                                      terminated))
        index = jnp.arange(8)[:, None] + jnp.arange(4)[None, :]  # starts 0..7, H = 4
        rows = replay.unpack(jnp.take(data, index, axis=0, mode="clip"), 1)
        lengths = diag.sequence_lengths(rows, index < 7)  # D holds 7 rows
        np.testing.assert_array_equal(lengths, [4, 3, 2, 1, 2, 1, 1, 0])
        values = jnp.tile(jnp.arange(1.0, 5.0), (8, 1))  # [M, H] error t + 1 at step t
        np.testing.assert_allclose(diag.at_horizons(values, lengths, (1, 2, 4)), [1, 2, 4])
        assert np.isnan(float(diag.at_horizons(values, lengths, (5,))[0]))

    def test_spread_indices(self):
        np.testing.assert_array_equal(diag.spread_indices(jnp.int32(10), 4), [1, 3, 6, 8])
        np.testing.assert_array_equal(diag.spread_indices(jnp.int32(2), 4), [0, 0, 1, 1])
        np.testing.assert_array_equal(diag.spread_indices(jnp.int32(0), 3), [0, 0, 0])


# ---------------------------------------------------------------- terminal head options


def _goal_buffer(n=2000, seed=0):
    """A buffer where the terminal flag is a function of the observation (x > 0.8)."""
    key = jax.random.PRNGKey(seed)
    obs = jax.random.uniform(key, (n, 2))
    terminated = (obs[:, 0] > 0.8).astype(jnp.float32)
    buf = replay.init(n, 2)
    data = jax.vmap(replay.pack)(Transition(obs, jnp.zeros(n, jnp.int32), -jnp.ones(n), obs * 0.9,
                                  terminated))
    return buf.replace(data=data, size=jnp.int32(n), position=jnp.int32(0))


def test_balanced_loss_weights_positives_by_negatives_over_positives():
    model = make_model(ModelConfig(terminal_loss="balanced"), 2, 3)
    plain = make_model(ModelConfig(), 2, 3)
    state = model.init(jax.random.PRNGKey(0))
    batch = replay.unpack(_goal_buffer(64).data, 2)
    pos = np.asarray(batch.terminated) > 0
    assert 0 < pos.sum() < 64
    # With weight 1 both losses agree; with weight w the positives' BCE counts w times.
    base = plain.loss(state.params, state.normalizer, batch)
    np.testing.assert_allclose(model.loss(state.params, state.normalizer, batch, 1.0), base,
                               rtol=1e-6)
    w = 5.0
    from optax import sigmoid_binary_cross_entropy
    _, _, logit = plain.predict(state, batch.obs, batch.action)
    bce = np.asarray(sigmoid_binary_cross_entropy(logit, batch.terminated))
    want = float(base) + (w - 1) * bce[pos].sum() / 64
    np.testing.assert_allclose(model.loss(state.params, state.normalizer, batch, w), want,
                               rtol=1e-5)


def test_f1_threshold_is_the_best_of_the_grid_on_validation_rows():
    buf = _goal_buffer()
    model = make_model(ModelConfig(terminal_threshold="f1", max_epochs=5), 2, 3)
    state, _ = jax.jit(model.train)(model.init(jax.random.PRNGKey(1)), buf,
                                    jax.random.PRNGKey(2))
    rows, valid = model.validation_rows(buf, len(buf.data) // VALIDATION_EVERY)
    assert bool(valid.all())
    _, _, logit = model.predict(state, rows.obs, rows.action)
    actual = np.asarray(rows.terminated) > 0

    def f1(t):
        p = np.asarray(logit) > t
        tp = np.sum(p & actual)
        return 2 * tp / max(2 * tp + np.sum(p & ~actual) + np.sum(~p & actual), 1)

    chosen = float(state.terminal_threshold)
    assert chosen in [pytest.approx(t) for t in THRESHOLD_GRID]
    assert f1(chosen) == pytest.approx(max(f1(t) for t in THRESHOLD_GRID))
    assert f1(chosen) >= f1(0.0)
    fixed = make_model(ModelConfig(max_epochs=5), 2, 3)
    state, _ = jax.jit(fixed.train)(fixed.init(jax.random.PRNGKey(1)), buf, jax.random.PRNGKey(2))
    assert float(state.terminal_threshold) == 0.0


# ---------------------------------------------------------------- options inside a run


ALL_OPTIONS = {"project_observations": True, "known_termination": True,
               "model": ModelConfig(max_epochs=3, terminal_loss="balanced",
                                    terminal_threshold="f1")}


@pytest.fixture(scope="module")
def acrobot_runs():
    """Per config (as is, every option): the run after phase 1 and K = 0, after phase 2,
    and its planning with K = 8 from there (one compilation of phase and plan each)."""
    env, params = make("acrobot", "paper-train")
    out = {}
    for name, overrides in (("as-is", {}), ("all", ALL_OPTIONS)):
        dyna = make_dyna(env, tiny_config(**overrides))
        phase, plan = jax.jit(dyna.phase), jax.jit(dyna.plan)
        state, _ = phase(dyna.init(jax.random.PRNGKey(3), params))
        state, _ = plan(state, 0)
        state, stats = phase(state)
        planned, plan_stats = plan(state, 8)
        out[name] = (state, stats, planned, plan_stats)
    return out


def test_projected_rollouts_stay_on_the_space_and_known_termination_labels_by_the_env(
        acrobot_runs):
    env, params = make("acrobot", "paper-train")
    _, stats, state, plan = acrobot_runs["all"]
    rows = replay.unpack(state.synthetic.data[: int(state.synthetic.size)], 6)
    off = off_space(env.observation_structure, rows.next_obs, params)
    np.testing.assert_allclose(off.unit_circle_error, 0.0, atol=1e-5)
    assert not bool(jnp.any(off.out_of_bounds))
    np.testing.assert_array_equal(
        np.asarray(rows.terminated) > 0,
        np.asarray(jax.vmap(env.is_terminal_observation, in_axes=(0, None))(rows.next_obs, params)))
    assert int(plan.ended_terminal) == int(np.sum(np.asarray(rows.terminated) > 0))
    # The raw predictions before projection do leave the circle (what is reported), and
    # as is leaves D' off it.
    assert float(plan.unit_circle_error) > 0.0
    _, _, plain, _ = acrobot_runs["as-is"]
    plain_rows = replay.unpack(plain.synthetic.data[: int(plain.synthetic.size)], 6)
    assert float(jnp.max(off_space(env.observation_structure, plain_rows.next_obs,
                                   params).unit_circle_error)) > 1e-3


def test_as_is_rollouts_report_how_they_ended(acrobot_runs):
    _, stats, state, plan = acrobot_runs["as-is"]
    rows = replay.unpack(state.synthetic.data[: int(state.synthetic.size)], 6)
    terminals = int(np.sum(np.asarray(rows.terminated) > 0))
    assert int(plan.ended_terminal) == terminals
    # The P steps are the rollouts that reached K (K steps each), those that ended at a
    # terminal (1 to K steps each) and the last one, cut off (at most K - 1 steps).
    p, k, ended_k = tiny_config().phase_steps, 8, int(plan.ended_length)
    assert k * ended_k + terminals <= p <= k * ended_k + k * terminals + k - 1
    for field in ("one_step_state_error", "kstep_state_error_1", "kstep_state_error_32",
                  "terminal_true_rate"):
        assert np.isfinite(float(getattr(stats, field))), field
    # The k-step error grows with k (a learned model of chaotic dynamics).
    assert float(stats.kstep_state_error_32) > float(stats.kstep_state_error_1)


def test_a_k0_run_does_not_depend_on_the_fidelity_options(acrobot_runs):
    """Why the ablation runs K = 0 once: no option changes a K = 0 run's agent (its
    statistics J and learning curve alike)."""
    (plain, plain_stats, _, _), (full, full_stats, _, _) = (acrobot_runs["as-is"],
                                                           acrobot_runs["all"])
    chex.assert_trees_all_equal(plain.agent, full.agent)
    chex.assert_trees_all_equal(plain.real, full.real)
    for field in ("mean_return", "eval_return", "num_episodes"):
        np.testing.assert_array_equal(getattr(plain_stats, field), getattr(full_stats, field))


def test_options_need_an_env_that_declares_them():
    env, _ = make("acrobot", "paper-train")
    bare = dataclasses.replace(env, observation_structure=None, is_terminal_observation=None)
    with pytest.raises(ValueError, match="project_observations"):
        make_dyna(bare, tiny_config(project_observations=True))
    with pytest.raises(ValueError, match="known_termination"):
        make_dyna(bare, tiny_config(known_termination=True))
    make_dyna(bare, tiny_config())  # as is needs nothing
    with pytest.raises(ValueError, match="terminal_loss"):
        ModelConfig(terminal_loss="weighted")

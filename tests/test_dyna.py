"""The Dyna-DQN inner run: rollouts by hand, vmap-invariance, seeds, mixed K, end to end."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta import buffer as replay
from rlmeta.compaction import CompactionConfig
from rlmeta.dqn import DQNConfig
from rlmeta.dyna import DynaConfig, make_dyna
from rlmeta.envs import make
from rlmeta.model import ModelConfig
from helpers import tiny_config


@pytest.fixture(scope="module")
def mountaincar():
    return make("mountaincar", "paper-train")


def test_config_validation():
    with pytest.raises(ValueError, match="must divide"):
        DynaConfig(total_steps=1000, phase_steps=300)
    with pytest.raises(ValueError, match="positive"):
        DynaConfig(total_steps=0)
    with pytest.raises(ValueError, match=r"\[0, 64\]"):
        DynaConfig(max_rollout_length=65)
    assert DynaConfig.paper("acrobot").num_phases == 12
    assert DynaConfig.paper("mountaincar").num_phases == 15


def test_rollout_k5_matches_stepping_the_model_by_hand(mountaincar):
    """With one state in D, a frozen Q-net (lr 0) and greedy rollouts, D' holds exactly
    the model's own trajectories from that state, restarted every 5 steps or at a
    predicted terminal."""
    env, params = mountaincar
    config = tiny_config(rollout_epsilon=0.0, dqn=DQNConfig(learning_rate=0.0))
    dyna = make_dyna(env, config)
    state = dyna.init(jax.random.PRNGKey(0), params)
    start = jnp.array([-0.5, 0.01])
    row = replay.pack(replay.Transition(start, jnp.int32(0), -1.0, start, 0.0))
    state = state.replace(
        real=state.real.replace(data=state.real.data.at[0].set(row), size=jnp.int32(1)),
        phase=jnp.int32(1),  # pretend a phase has completed (a model exists)
    )
    plan = jax.jit(dyna.plan)
    state, planned = plan(state, 5)
    assert int(planned.synthetic_updates) == config.phase_steps
    assert int(planned.rollout_length) == 5
    got = replay.unpack(state.synthetic.data, env.observation_size)
    obs = start
    steps = 0
    for t in range(config.phase_steps):
        action = jnp.argmax(dyna.dqn.q_values(state.agent.params, obs))
        next_obs, reward, logit = dyna.model.predict(state.model, obs, action)
        np.testing.assert_array_equal(got.obs[t], obs)
        assert int(got.action[t]) == int(action)
        np.testing.assert_allclose(got.next_obs[t], next_obs, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(got.reward[t], reward, rtol=1e-6, atol=1e-6)
        assert bool(got.terminated[t]) == bool(logit > 0)
        steps += 1
        obs = next_obs
        if steps == 5 or logit > 0:
            obs, steps = start, 0
    # No model yet (phase 0): the agent (update count, Adam moments) is unchanged and D'
    # is left empty, whatever the untrained model's rollouts did.
    before = state.replace(phase=jnp.int32(0))
    after, planned = plan(before, 5)
    assert int(planned.synthetic_updates) == 0 and int(planned.rollout_length) == 0
    assert int(after.synthetic.size) == 0
    chex.assert_trees_all_equal(after.agent, before.agent)


@pytest.fixture(scope="module")
def batched_runs(mountaincar):
    """Four seeds x mixed K in one vmapped, jitted computation (compiled once), under a
    lowered cap on K (16): the K = 32 run plans with, and records, K = 16. Model training
    compacts to 2 lanes (4 runs would fit the default 4 lanes whole)."""
    env, params = mountaincar
    model = ModelConfig(max_epochs=3, compaction=CompactionConfig(lanes=2))
    dyna = make_dyna(env, tiny_config(max_rollout_length=16, model=model))
    traces = []

    def run(key, k):
        traces.append(1)
        return dyna.run(key, params, jnp.full((dyna.config.num_phases,), k))

    keys = jax.random.split(jax.random.PRNGKey(42), 4)
    ks = jnp.array([0, 1, 16, 32])
    batched = jax.jit(jax.vmap(run))
    out = batched(keys, ks)
    return dyna, run, keys, ks, out, traces, batched


def test_mixed_k_batch_compiles_once_and_counts_updates(batched_runs):
    dyna, _, _, ks, (state, stats, plans, score), traces, _ = batched_runs
    assert len(traces) == 1
    p = dyna.config.phase_steps
    synthetic = np.asarray(plans.synthetic_updates)  # [run, decision]
    # Every decision follows a phase (a model exists): K > 0 runs do P updates per plan.
    expected = np.array([[0, 0, 0], [p, p, p], [p, p, p], [p, p, p]])
    np.testing.assert_array_equal(synthetic, expected)
    np.testing.assert_array_equal(np.asarray(stats.real_updates), p)
    np.testing.assert_array_equal(np.asarray(plans.rollout_length), [[0] * 3, [1] * 3,
                                                                      [16] * 3, [16] * 3])
    np.testing.assert_array_equal(np.asarray(stats.finite), True)
    # Total DQN updates = real + synthetic.
    np.testing.assert_array_equal(np.asarray(state.agent.num_updates), 3 * p + synthetic.sum(1))
    assert np.all(np.isfinite(np.asarray(score)))


def test_vmap_invariance(batched_runs):
    """Run i of the batch equals the same seed run alone."""
    _, run, keys, ks, (state, stats, _, score), _, _ = batched_runs
    solo = jax.jit(run)
    for i in [0, 2]:
        s_alone, st_alone, _, sc_alone = solo(keys[i], ks[i])
        batched_i = jax.tree.map(lambda x: x[i], state.agent.params)
        chex.assert_trees_all_close(batched_i, s_alone.agent.params, atol=1e-6, rtol=1e-6)
        np.testing.assert_allclose(score[i], sc_alone, atol=1e-4)
        np.testing.assert_array_equal(stats.num_episodes[i], st_alone.num_episodes)


def test_a_run_does_not_depend_on_its_place_in_the_batch(batched_runs):
    """The batch reversed gives every run's results reversed, bit for bit: a run's
    numbers depend on its seed and K only, not on which lanes it shares a batch (and
    model training's lane compaction) with."""
    _, _, keys, ks, out, _, batched = batched_runs
    reversed_out = batched(keys[::-1], ks[::-1])
    chex.assert_trees_all_equal(reversed_out, jax.tree.map(lambda x: x[::-1], out))


# test_different_seeds_are_different_runs lives in test_golden.py (it reuses that batch).


def _check_small_run(env, params, state, stats, plans, score):
    """Bookkeeping and sanity of one tiny run (3 phases of 200 steps, <= 3 model epochs)."""
    assert int(state.step) == 600 and int(state.phase) == 3
    assert int(state.real.size) == 600
    limit = params.max_steps_in_episode
    assert -limit <= float(score) <= 0
    assert np.all(np.asarray(stats.num_episodes) >= 1)
    assert np.all(np.isfinite(np.asarray(stats.return_error)))
    assert np.all(np.asarray(stats.model_epochs) <= 3)
    # The real buffer holds the true next observation, never a reset one: MountainCar's
    # velocity changes by at most 0.07 + |force| + gravity per step.
    rows = replay.unpack(state.real.data, env.observation_size)
    if env.name == "mountaincar":
        dv = np.abs(np.asarray(rows.next_obs[:, 1] - rows.obs[:, 1]))
        assert dv.max() < 0.01


def test_small_end_to_end_mountaincar(mountaincar, batched_runs):
    """Every run of the mixed-K MountainCar batch (its program is compiled once, above)."""
    env, params = mountaincar
    out = batched_runs[4]
    for i in range(out[-1].shape[0]):
        _check_small_run(env, params, *jax.tree.map(lambda x: x[i], out))


def test_small_end_to_end_acrobot_and_divergence_flag():
    """A tiny Acrobot run; the same compiled run with a NaN link mass (non-finite
    observations, Q-values and losses) flags every phase as not finite."""
    env, params = make("acrobot", "paper-test")
    dyna = make_dyna(env, tiny_config())
    run = jax.jit(dyna.run)
    out = run(jax.random.PRNGKey(0), params, jnp.array([0, 8, 4]))
    _check_small_run(env, params, *out)
    assert np.all(np.asarray(out[1].finite))
    _, stats, _, _ = run(jax.random.PRNGKey(0), params.replace(link_mass_1=jnp.nan),
                         jnp.array([0, 8, 4]))
    np.testing.assert_array_equal(np.asarray(stats.finite), False)
    assert run._cache_size() == 1


def _hand_rolled_return(env, params, q_values, agent_params, key, choose):
    """One episode stepped in Python, the action picked by ``choose`` over the Q-values
    (numpy), as `dyna.evaluate` documents: reset and every step with the episode's key."""
    step, q = jax.jit(env.step), jax.jit(q_values)
    obs, env_state = env.reset(key, params)
    total = 0.0
    for _ in range(params.max_steps_in_episode):
        action = int(choose(np.asarray(q(agent_params, obs))))
        obs, env_state, reward, terminated, truncated, _ = step(key, env_state, action, params)
        total += float(reward)
        if terminated or truncated:
            break
    return total


def _pump_energy_q_network(agent_params):
    """Q-net weights (the paper's [64, 32] ReLU net) whose greedy action pushes the car
    the way it moves: Q(right) = relu(v), Q(left) = relu(-v), Q(noop) = 0. This policy
    reaches MountainCar's goal in about 100-120 steps, so returns depend on the actions."""
    params = jax.tree.map(jnp.zeros_like, agent_params)
    layers = params["params"]
    w0 = layers["Dense_0"]["kernel"].at[1, 0].set(100.0).at[1, 1].set(-100.0)
    w1 = layers["Dense_1"]["kernel"].at[0, 0].set(1.0).at[1, 1].set(1.0)
    w2 = layers["Dense_2"]["kernel"].at[0, 2].set(1.0).at[1, 0].set(1.0)
    return {"params": {"Dense_0": {**layers["Dense_0"], "kernel": w0},
                       "Dense_1": {**layers["Dense_1"], "kernel": w1},
                       "Dense_2": {**layers["Dense_2"], "kernel": w2}}}


def test_evaluate_is_the_greedy_policy(mountaincar):
    """`evaluate` equals greedy episodes stepped by hand, with a Q-net whose greedy policy
    reaches the goal (so the return depends on the actions); the anti-greedy policy
    scores differently, so a non-greedy `evaluate` would fail this test."""
    env, params = mountaincar
    dyna = make_dyna(env, tiny_config())
    state = dyna.init(jax.random.PRNGKey(3), params)
    agent = _pump_energy_q_network(state.agent.params)
    state = state.replace(agent=state.agent.replace(params=agent))
    key, episodes = jax.random.PRNGKey(1), 2
    evaluate = jax.jit(dyna.evaluate, static_argnums=2)
    got = float(evaluate(state, key, episodes))
    keys = jax.random.split(key, episodes)
    greedy = [_hand_rolled_return(env, params, dyna.dqn.q_values, agent, k, np.argmax)
              for k in keys]
    anti = [_hand_rolled_return(env, params, dyna.dqn.q_values, agent, k, np.argmin)
            for k in keys]
    assert max(greedy) > -150 and greedy != anti  # the policies are told apart
    np.testing.assert_allclose(got, np.mean(greedy), rtol=1e-6)
    assert got == float(evaluate(state, key, episodes))


def test_planning_keeps_a_real_branch_for_unbatched_and_per_run_k(mountaincar):
    """A batch whose K are all 0 skips the synthetic work: K passed unbatched keeps the
    planning cond under vmap, and K per run (the metareasoner's) keeps one too
    (`compaction.cond`), where a plain `lax.cond` would become a select that computes
    both branches (`tests/test_compaction.py` checks the skip and the bits)."""
    env, params = mountaincar
    dyna = make_dyna(env, tiny_config())
    states = jax.vmap(dyna.init, in_axes=(0, None))(jax.random.split(jax.random.PRNGKey(0), 2),
                                                    params)
    # XLA's HLO passes (which could turn a conditional into a select) all run; only the
    # LLVM backend optimisation is skipped, to halve these two compiles' time.
    fast = {"xla_backend_optimization_level": 0}
    unbatched = jax.jit(jax.vmap(dyna.plan, in_axes=(0, None))).lower(states, 0).compile(fast)
    batched = jax.jit(jax.vmap(dyna.plan)).lower(states, jnp.zeros(2, jnp.int32)).compile(fast)
    assert "conditional" in unbatched.as_text()
    assert "conditional" in batched.as_text()

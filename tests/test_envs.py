"""Environment tests: Gymnasium and gymnax parity, the paper presets, vmap and jit."""

from __future__ import annotations

import functools

import chex
import gymnasium
import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta.envs import acrobot, make, perturb, preset_names, step_autoreset
from rlmeta.envs.gymnax_adapter import GymnaxEnv

GYM_IDS = {"mountaincar": "MountainCar-v0", "acrobot": "Acrobot-v1"}
NUM_SEEDS = 20
GYMNAX_FIELDS = {
    "mountaincar": ["position", "velocity"],
    "acrobot": ["joint_angle1", "joint_angle2", "velocity_1", "velocity_2"],
}


def _full_state(name, state):
    """Our env state as Gymnasium's ``env.unwrapped.state`` array (float64)."""
    if name == "mountaincar":
        return np.array([state.position, state.velocity], np.float64)
    return np.array([state.theta1, state.theta2, state.dtheta1, state.dtheta2], np.float64)


def _rollout_ours(name, preset, seed, num_steps):
    """Run our auto-resetting env with random actions; return per-step arrays."""
    env, params = make(name, preset)
    actions, out = _rollout_program(name, preset, num_steps, jax.config.x64_enabled)(
        jax.random.PRNGKey(seed), params)
    return np.asarray(actions), jax.tree.map(np.asarray, out)


@functools.lru_cache(maxsize=None)
def _rollout_program(name, preset, num_steps, x64):
    """The jitted rollout of `_rollout_ours` (the seed's key is an argument: one
    compilation serves every seed; ``x64`` keys the cache by precision)."""
    env, _ = make(name, preset)

    @jax.jit
    def rollout(key, params):
        key_reset, key_actions, key_steps = jax.random.split(key, 3)
        actions = jax.random.randint(key_actions, (num_steps,), 0, env.num_actions)
        _, state0 = env.reset(key_reset, params)

        def body(state, inputs):
            key, action = inputs
            obs, next_state, reward, term, trunc, info = step_autoreset(
                env, key, state, action, params
            )
            out = dict(
                start=state,
                final_obs=info["final_observation"],
                reward=reward,
                terminated=term,
                truncated=trunc,
            )
            return next_state, out

        _, out = jax.lax.scan(body, state0, (jax.random.split(key_steps, num_steps), actions))
        return actions, out

    return rollout


@pytest.mark.parametrize("name", ["mountaincar", "acrobot"])
def test_gymnasium_parity_trajectories(name):
    """Twenty seeds of random actions through several episode ends match Gymnasium.

    Run in float64 (Gymnasium's own precision) so that Acrobot's chaotic dynamics do not
    amplify float32 rounding; the float32 path is checked step by step below.
    """
    num_steps = 1200 if name == "mountaincar" else 1100  # >= 2 episode ends per seed
    gym_env = gymnasium.make(GYM_IDS[name])
    episode_ends = 0
    with jax.enable_x64(True):
        for seed in range(NUM_SEEDS):
            actions, ours = _rollout_ours(name, "gymnasium", seed, num_steps)
            gym_env.reset(seed=seed)
            new_episode = True
            gym_obs = []
            for t in range(num_steps):
                if new_episode:
                    # Feed our sampled start state into Gymnasium.
                    start = jax.tree.map(lambda x, t=t: x[t], ours["start"])
                    gym_env.reset(seed=seed + 1000 * t)
                    gym_env.unwrapped.state = _full_state(name, start)
                obs, reward, term, trunc, _ = gym_env.step(int(actions[t]))
                gym_obs.append(obs)
                assert ours["reward"][t] == reward, (seed, t)
                assert bool(ours["terminated"][t]) == term, (seed, t)
                assert bool(ours["truncated"][t]) == trunc, (seed, t)
                new_episode = term or trunc
                episode_ends += new_episode
            np.testing.assert_allclose(ours["final_obs"], np.array(gym_obs), atol=1e-4, rtol=0,
                                       err_msg=f"seed {seed}")
    assert episode_ends >= 2 * NUM_SEEDS


@pytest.mark.parametrize("name", ["mountaincar", "acrobot"])
def test_gymnasium_parity_one_step_float32(name):
    """Our default float32 step from Gymnasium's own states matches within 1e-4."""
    env, params = make(name, "gymnasium")
    gym_env = gymnasium.make(GYM_IDS[name]).unwrapped
    rng = np.random.default_rng(0)
    gym_env.reset(seed=0)
    starts, actions, targets, terms = [], [], [], []
    for _ in range(2000):
        state = np.array(gym_env.state, np.float64)
        action = int(rng.integers(env.num_actions))
        obs, _, term, _, _ = gym_env.step(action)
        starts.append(state)
        actions.append(action)
        targets.append(obs)
        terms.append(term)
        if term:
            gym_env.reset(seed=int(rng.integers(1 << 30)))
    starts = np.array(starts, np.float32)
    zeros = jnp.zeros(len(starts), jnp.int32)
    if name == "mountaincar":
        state = env.reset(jax.random.PRNGKey(0), params)[1].replace(
            position=starts[:, 0], velocity=starts[:, 1], time=zeros
        )
    else:
        state = acrobot.AcrobotState(*starts.T, time=zeros)
    obs, _, _, term, _, _ = jax.jit(
        jax.vmap(env.step, in_axes=(None, 0, 0, None))
    )(jax.random.PRNGKey(0), state, jnp.array(actions), params)
    np.testing.assert_allclose(obs, np.array(targets), atol=1e-4, rtol=0)
    # Exact goal tests can only disagree on states within float32 rounding of the line.
    assert np.mean(np.asarray(term) == np.array(terms)) >= 0.999


@pytest.mark.parametrize("name", ["mountaincar", "acrobot"])
def test_gymnax_parity(name):
    """Identical to gymnax's MountainCar-v0 / Acrobot-v1 at default params."""
    env, params = make(name, "gymnasium")
    gx_env, gx_params = gymnax.make(GYM_IDS[name])
    num_steps = 600
    with jax.enable_x64(True):
        for seed in range(NUM_SEEDS // 4):
            actions, ours = _rollout_ours(name, "gymnasium", seed, num_steps)
            new_episode = True
            for t in range(0, num_steps):
                if new_episode:
                    start = jax.tree.map(lambda x, t=t: x[t], ours["start"])
                    values = [jnp.asarray(v) for v in jax.tree.leaves(start)[:-1]]
                    gx_state = type(gx_env.reset(jax.random.PRNGKey(0), gx_params)[1])(
                        time=0, **dict(zip(GYMNAX_FIELDS[name], values))
                    )
                obs, gx_state, reward, term, trunc, info = gx_env.step(
                    jax.random.PRNGKey(t), gx_state, int(actions[t]), gx_params
                )
                np.testing.assert_allclose(
                    ours["final_obs"][t], info["final_observation"], atol=1e-4, rtol=0
                )
                assert ours["reward"][t] == float(reward)
                assert bool(ours["terminated"][t]) == bool(term)
                assert bool(ours["truncated"][t]) == bool(trunc)
                new_episode = bool(term) or bool(trunc)


def _pump(state):
    """Bang-bang energy pumping: push along the velocity (reaches either hill)."""
    return 2 if float(state.velocity) >= 0 else 0


def _run_mountaincar(params, position, policy, max_steps=250):
    env, _ = make("mountaincar", "paper-test")
    state = env.reset(jax.random.PRNGKey(0), params)[1].replace(
        position=jnp.float32(position)
    )
    rewards, ends = [], []
    for _ in range(max_steps):
        obs, state, r, term, trunc, _ = env.step(None, state, policy(state), params)
        rewards.append(float(r))
        ends.append((bool(term), bool(trunc), float(obs[0]), float(obs[1])))
        if term or trunc:
            break
    return rewards, ends


def test_mountaincar_left_goal():
    """paper-test: the left-hill goal terminates at x <= -1.1 (with v <= 0), not before."""
    _, params = make("mountaincar", "paper-test")
    rewards, ends = _run_mountaincar(params, -0.6, _pump)
    term, trunc, x, v = ends[-1]
    assert term and not trunc
    assert x <= -1.1 and v <= 0
    assert all(e[2] > -1.1 for e in ends[:-1])  # never below the line before the end
    # Goal in n steps returns -(n - 1) under the RL.jl convention.
    assert sum(rewards) == -(len(rewards) - 1)
    # The right hill is not a goal in the test env.
    env, _ = make("mountaincar", "paper-test")
    state = env.reset(jax.random.PRNGKey(0), params)[1].replace(
        position=jnp.float32(0.55), velocity=jnp.float32(0.01)
    )
    assert not bool(env.step(None, state, 2, params)[3])


def test_mountaincar_right_goal_and_timeout_rewards():
    """paper-train: -(n-1) for a goal in n steps, -199 for a time-out."""
    _, params = make("mountaincar", "paper-train")
    # Energy pumping reaches the right goal.
    rewards, ends = _run_mountaincar(params, -0.5, _pump)
    term, trunc, x, v = ends[-1]
    assert term and not trunc and x >= 0.5 and len(rewards) < 200
    assert sum(rewards) == -(len(rewards) - 1)
    # Doing nothing times out at 200 steps with return -199.
    rewards, ends = _run_mountaincar(params, -0.5, lambda s: 1)
    assert len(rewards) == 200 and ends[-1][:2] == (False, True)
    assert sum(rewards) == -199
    # Gymnasium convention: -1 on every step, also the last.
    _, gym_params = make("mountaincar", "gymnasium")
    rewards, _ = _run_mountaincar(gym_params, -0.5, lambda s: 1)
    assert sum(rewards) == -200


def _reference_integrate(s, torque, params):
    """200 RK4 sub-steps of dt/200 (a rolled loop: cheap to compile)."""
    fine = params.replace(dt=params.dt / 200)
    return jax.lax.fori_loop(
        0, 200, lambda _, s: acrobot.integrate(s, torque, fine, 1), s
    )


@pytest.mark.parametrize("preset", ["paper-train", "paper-test"])
def test_acrobot_substeps_match_reference(preset):
    """The paper presets' sub-stepped RK4 matches a 200-sub-step reference.

    Recorded (max abs state error after one env step, float64, angles anywhere,
    |θ̇1| <= 2π, |θ̇2| <= 4π): 8 sub-steps give 5.7e-4 (4 give 1.7e-2); a single RK4 step
    (Gymnasium's) misses the reference by more than 1e-2.
    """
    _, params = make("acrobot", preset)
    assert params.num_substeps == 8
    with jax.enable_x64(True):
        k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
        n = 2000
        s = jnp.concatenate(
            [
                jax.random.uniform(k1, (n, 2), minval=-jnp.pi, maxval=jnp.pi),
                jax.random.uniform(k2, (n, 2), minval=-1.0, maxval=1.0)
                * jnp.array([2 * jnp.pi, 4 * jnp.pi]),
            ],
            axis=1,
        )
        torque = jax.random.randint(k3, (n,), 0, 3) - 1.0
        integ = jax.vmap(acrobot.integrate, in_axes=(0, 0, None, None))
        reference = jax.jit(jax.vmap(_reference_integrate, in_axes=(0, 0, None)))(
            s, torque, params
        )
        err_8 = float(jnp.abs(integ(s, torque, params, 8) - reference).max())
        err_1 = float(jnp.abs(integ(s, torque, params, 1) - reference).max())
        assert err_8 < 1e-3, err_8
        assert err_1 > 1e-2, err_1


def test_acrobot_gravity_changes_trajectory():
    env, params = make("acrobot", "paper-train")
    heavy = params.replace(gravity=12.0)
    _, state = env.reset(jax.random.PRNGKey(3), params)
    a, b = state, state
    for t in range(20):
        a = env.step(None, a, t % 3, params)[1]
        b = env.step(None, b, t % 3, heavy)[1]
    assert abs(float(a.theta1) - float(b.theta1)) > 1e-2


def test_paper_presets_fields():
    _, mc = make("mountaincar", "paper-test")
    assert (mc.gravity, mc.goal_position, mc.goal_side) == (0.003, -1.1, -1.0)
    _, ac = make("acrobot", "paper-test")
    assert (ac.gravity, ac.link_length_1, ac.link_mass_1) == (12.0, 1.2, 1.2)
    assert (ac.link_length_2, ac.link_mass_2, ac.max_steps_in_episode) == (0.8, 0.8, 200)
    _, ac_train = make("acrobot", "paper-train")
    assert ac_train.init_state_range == 0.05 and ac_train.gravity == 9.8


def test_make_rejects_unknown():
    with pytest.raises(ValueError, match="valid envs: acrobot, mountaincar"):
        make("cartpole")
    with pytest.raises(ValueError, match="valid presets: gymnasium, paper-train, paper-test"):
        make("acrobot", "paper")
    assert preset_names("acrobot") == ["gymnasium", "paper-train", "paper-test"]


@pytest.mark.parametrize("name", ["mountaincar", "acrobot"])
def test_one_trace_serves_a_batch_of_64_params(name):
    env, params = make(name, "paper-train")
    field = "gravity"
    low = float(getattr(params, field))
    batch = perturb(params, 64, jax.random.PRNGKey(0), **{field: (low, 1.3 * low)})
    assert len(set(np.asarray(batch.gravity).tolist())) == 64
    traces = []

    def rollout(key, params):
        traces.append(1)
        obs, state = env.reset(key, params)

        def body(state, key):
            obs, state, *_ = step_autoreset(env, key, state, 0, params)
            return state, obs

        return jax.lax.scan(body, state, jax.random.split(key, 30))[1]

    run = jax.jit(jax.vmap(rollout))
    keys = jax.random.split(jax.random.PRNGKey(1), 64)
    out = run(keys, batch)
    out2 = run(keys, perturb(params, 64, jax.random.PRNGKey(2), gravity=(low, 1.3 * low)))
    jax.block_until_ready((out, out2))
    assert len(traces) == 1
    # Same key, different gravity: trajectories differ.
    assert not np.allclose(out[0], out2[0])


class TestJitEquivalence(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_step_and_reset(self):
        for name in ["mountaincar", "acrobot"]:
            env, params = make(name, "paper-test")

            def run(key):
                obs, state = env.reset(key, params)
                outs = []
                for t in range(5):
                    key, sub = jax.random.split(key)
                    obs, state, r, term, trunc, info = env.step_autoreset(
                        sub, state, t % 3, params
                    )
                    outs.append(info["final_observation"])
                return jnp.stack(outs)

            got = self.variant(run)(jax.random.PRNGKey(7))
            want = run(jax.random.PRNGKey(7))
            np.testing.assert_allclose(got, want, atol=1e-6)


@pytest.mark.parametrize("name", ["mountaincar", "acrobot"])
def test_different_keys_different_starts(name):
    env, params = make(name, "paper-train")
    obs = jax.vmap(lambda k: env.reset(k, params)[0])(
        jax.random.split(jax.random.PRNGKey(0), 16)
    )
    assert len(np.unique(np.asarray(obs)[:, -1 if name == "acrobot" else 0])) == 16
    same = jax.vmap(lambda k: env.reset(k, params)[0])(
        jnp.stack([jax.random.PRNGKey(5)] * 2)
    )
    np.testing.assert_array_equal(same[0], same[1])


def test_autoreset_returns_true_final_observation():
    env, params = make("mountaincar", "paper-train")
    _, state = env.reset(jax.random.PRNGKey(0), params)
    state = state.replace(time=jnp.int32(199))  # the next step hits the time limit
    obs, new_state, r, term, trunc, info = step_autoreset(
        env, jax.random.PRNGKey(1), state, 1, params
    )
    assert bool(trunc) and int(new_state.time) == 0
    expected = env.step(None, state, 1, params)[0]
    np.testing.assert_array_equal(info["final_observation"], expected)
    np.testing.assert_array_equal(obs, info["initial_observation"])
    assert -0.6 <= float(obs[0]) < -0.4 and float(obs[1]) == 0.0


def test_perturb_validation():
    _, params = make("acrobot", "paper-train")
    batch = perturb(params, 3, gravity=12.0)
    np.testing.assert_array_equal(batch.gravity, [12.0] * 3)
    assert batch.link_mass_1.shape == (3,) and batch.num_substeps == 8
    with pytest.raises(ValueError, match="unknown field"):
        perturb(params, 3, gravty=12.0)
    with pytest.raises(ValueError, match="static"):
        perturb(params, 3, num_substeps=2)
    with pytest.raises(ValueError, match="need a key"):
        perturb(params, 3, gravity=(9.0, 12.0))
    with pytest.raises(ValueError, match="positive"):
        perturb(params, 0, gravity=12.0)
    ranged = perturb(params, 1000, jax.random.PRNGKey(0), gravity=(9.0, 12.0))
    assert 9.0 <= float(ranged.gravity.min()) and float(ranged.gravity.max()) < 12.0


def test_gymnax_adapter_runs_gymnax_wrappers():
    """Our paper-test env inside gymnax's own step and its LogWrapper."""
    from gymnax.wrappers.purerl import LogWrapper

    env = LogWrapper(GymnaxEnv(*make("mountaincar", "paper-test")))
    params = env.default_params
    obs, state = env.reset(jax.random.PRNGKey(0), params)
    assert obs.shape == (2,)

    def body(state, key):
        action = jnp.where(state.env_state.velocity >= 0, 2, 0)  # energy pumping
        obs, state, reward, term, trunc, info = env.step(key, state, action, params)
        return state, (reward, term, info["returned_episode"])

    state, (rewards, terms, ended) = jax.lax.scan(
        body, state, jax.random.split(jax.random.PRNGKey(1), 400)
    )
    # Pumping reaches the left goal of the test env, and gymnax's wrapper saw it end.
    assert bool(terms.any()) and bool(ended.any())
    assert env.action_space(params).n == 3

"""The episode log and the meta-state statistics against closed-form cases."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta import episodes
from rlmeta.envs import make


def _scripted(log, script):
    """Feed ``[(reward, done, next_initial_obs)]`` through `record_step` (jitted scan)."""
    rewards = jnp.array([r for r, _, _ in script], jnp.float32)
    dones = jnp.array([d for _, d, _ in script])
    nexts = jnp.array([o for _, _, o in script], jnp.float32)

    def body(log, x):
        return episodes.record_step(log, *x), None

    return jax.jit(lambda log: jax.lax.scan(body, log, (rewards, dones, nexts))[0])(log)


def test_scripted_episodes_give_j_lengths_and_records_exactly():
    # Episodes of returns -3 (3 steps), -1 (1 step), -2 (2 steps), then one under way.
    script = ([(-1.0, False, [9, 9])] * 2 + [(-1.0, True, [1, 1])] + [(-1.0, True, [2, 2])]
              + [(-1.0, False, [9, 9]), (-1.0, True, [3, 3])] + [(-1.0, False, [9, 9])] * 4)
    log = _scripted(episodes.empty(2, jnp.array([0.0, 0.0])), script)
    assert int(log.count) == 3
    stats = episodes.statistics(log, 0.5, -1.0, jnp.zeros(4))
    np.testing.assert_array_equal(stats, [(-3 - 1 - 2) / 3, (3 + 1 + 2) / 3, 0.5, -1.0])
    # Only the first 2 (max_episodes) are recorded, with their own initial observations.
    np.testing.assert_array_equal(log.returns, [-3.0, -1.0])
    np.testing.assert_array_equal(log.lengths, [3.0, 1.0])
    np.testing.assert_array_equal(log.initial_obs, [[0, 0], [1, 1]])
    # The episode under way (4 steps from [3, 3]) carries over into the next phase.
    log = episodes.start_phase(log)
    assert int(log.count) == 0 and float(log.current_return) == -4.0
    np.testing.assert_array_equal(log.current_initial_obs, [3, 3])
    # No episode ended: the previous phase's values are reused (SPEC 3).
    previous = jnp.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(episodes.statistics(log, 7.0, 7.0, previous), previous)


@pytest.mark.parametrize("policy", ["push-right", "velocity-sign"])
def test_model_equal_to_the_true_dynamics_has_zero_errors(policy):
    """Real MountainCar episodes under a deterministic policy, replayed in a "model" that
    is the env itself: predicted returns and lengths equal the real ones. Pushing right
    never reaches the goal (every episode is truncated at the step limit); pushing with
    the velocity reaches it in fewer steps (the model must predict the terminal step)."""
    # Gymnasium's reward convention: -1 on every step, the one that hits the time limit
    # too (the paper preset pays 0 there, which depends on time, not on the state).
    env, params = make("mountaincar", "gymnasium")
    limit = params.max_steps_in_episode

    def act(obs):
        if policy == "push-right":
            return jnp.full(obs.shape[:-1], 2, jnp.int32)
        return jnp.where(obs[..., 1] >= 0, 2, 0).astype(jnp.int32)

    def true_step(obs):  # the env as a model: obs is the full MountainCar state
        state = jax.vmap(lambda o: env.reset(jax.random.PRNGKey(0), params)[1].replace(
            position=o[0], velocity=o[1]))(obs)
        next_obs, _, reward, terminated, _, _ = jax.vmap(
            env.step, in_axes=(None, 0, 0, None))(jax.random.PRNGKey(0), state, act(obs), params)
        return next_obs, reward, terminated

    # Collect real episodes with the policy; record them in a log.
    key = jax.random.PRNGKey(1)
    obs, state = env.reset(key, params)
    log = episodes.empty(4, obs)
    while int(log.count) < 3:
        action = act(obs)
        next_obs, state, reward, terminated, truncated, _ = env.step(key, state, action, params)
        done = jnp.logical_or(terminated, truncated)
        if bool(done):
            key, k = jax.random.split(key)
            next_obs, state = env.reset(k, params)
        log = episodes.record_step(log, reward, done, next_obs)
        obs = next_obs
    lengths = np.asarray(log.lengths[:3])
    assert np.all(lengths == limit) if policy == "push-right" else np.all(lengths < limit)
    errors = jax.jit(lambda log: episodes.model_errors(
        log, lambda k, o: true_step(o), jax.random.PRNGKey(2), limit))(log)
    np.testing.assert_allclose(errors, [0.0, 0.0], atol=1e-4)
    # A biased model (reward off by +1 per step) is off by +length per episode.
    biased = jax.jit(lambda log: episodes.model_errors(
        log, lambda k, o: (lambda n, r, t: (n, r + 1.0, t))(*true_step(o)),
        jax.random.PRNGKey(2), limit))(log)
    np.testing.assert_allclose(biased[0], float(jnp.mean(log.lengths[:3])), rtol=1e-5)

"""Buffer, DQN, model and schedules against cases with known answers."""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import FULL_OPTIMIZATION

from rlmeta import buffer as replay
from rlmeta import schedules
from rlmeta.buffer import Transition
from rlmeta.dqn import (
    DQNConfig,
    epsilon_greedy,
    epsilon_greedy_from_draws,
    exploration_draws,
    linear_schedule,
    make_dqn,
)
from rlmeta.envs import make
from rlmeta.envs.core import autoreset_draws, step_autoreset, step_autoreset_presampled
from rlmeta.compaction import CompactionConfig
from rlmeta.model import ModelConfig, make_model
from rlmeta.networks import MLP


def _transition(i, obs_size=2):
    return Transition(
        obs=jnp.full((obs_size,), float(i)), action=jnp.int32(i % 3), reward=jnp.float32(-i),
        next_obs=jnp.full((obs_size,), i + 0.5), terminated=jnp.float32(i % 2),
    )


class TestBuffer(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_add_sample_roundtrip_and_filled_part_only(self):
        add = self.variant(replay.add)
        buf = replay.init(10, 2)
        for i in range(4):
            buf = add(buf, _transition(i))
        assert int(buf.size) == 4
        batch = replay.sample(buf, jax.random.PRNGKey(0), 256, 2)
        chex.assert_shape(batch.obs, (256, 2))
        seen = set(np.asarray(batch.obs[:, 0]).tolist())
        assert seen == {0.0, 1.0, 2.0, 3.0}  # only filled rows, all of them
        # Every field of a row comes back as written.
        for row in range(256):
            i = int(batch.obs[row, 0])
            want = _transition(i)
            assert int(batch.action[row]) == int(want.action)
            assert float(batch.reward[row]) == float(want.reward)
            assert float(batch.next_obs[row, 1]) == float(want.next_obs[1])
            assert float(batch.terminated[row]) == float(want.terminated)

    def test_ring_wraps_and_clear(self):
        buf = replay.init(3, 1)
        for i in range(5):
            buf = replay.add(buf, _transition(i, 1))
        assert int(buf.size) == 3 and int(buf.position) == 2
        assert sorted(np.asarray(buf.data[:, 0]).tolist()) == [2.0, 3.0, 4.0]
        buf = replay.clear(buf)
        assert int(buf.size) == 0
        with pytest.raises(ValueError):
            replay.init(0, 2)


def _tiny_mdp_batch():
    """Two states (one-hot), two actions, gamma 0.9.

    s0 -a0-> s1 (r 0);  s0 -a1-> end (r 1);  s1 -a0-> end (r 2);  s1 -a1-> s0 (r 0).
    Q*: (s0,a0) = 0.9 * 2 = 1.8, (s0,a1) = 1, (s1,a0) = 2, (s1,a1) = 0.9 * 1.8 = 1.62.
    """
    s0, s1 = jnp.array([1.0, 0.0]), jnp.array([0.0, 1.0])
    obs = jnp.stack([s0, s0, s1, s1])
    return Transition(
        obs=obs,
        action=jnp.array([0, 1, 0, 1], jnp.int32),
        reward=jnp.array([0.0, 1.0, 2.0, 0.0]),
        next_obs=jnp.stack([s1, s0, s0, s0]),
        terminated=jnp.array([0.0, 1.0, 1.0, 0.0]),
    )


@pytest.mark.parametrize("loss", ["mse", "huber"])
def test_double_dqn_converges_to_closed_form(loss):
    config = DQNConfig(hidden_sizes=(16,), learning_rate=3e-3, batch_size=4, discount=0.9,
                       target_update_period=50, loss=loss)
    dqn = make_dqn(config, obs_size=2, num_actions=2)
    state = dqn.init(jax.random.PRNGKey(0))
    batch = _tiny_mdp_batch()
    step = jax.jit(lambda s, _: (dqn.update(s, batch)[0], None))
    state, _ = jax.lax.scan(step, state, None, length=6000)
    q = dqn.q_values(state.params, jnp.eye(2))
    np.testing.assert_allclose(q, [[1.8, 1.0], [2.0, 1.62]], atol=0.03)
    assert int(state.num_updates) == 6000
    # The target net was copied at the last multiple of 50.
    chex.assert_trees_all_equal(state.params, state.target_params)


def test_dqn_inactive_update_is_a_noop_and_target_period():
    dqn = make_dqn(DQNConfig(target_update_period=3), 2, 2)
    state = dqn.init(jax.random.PRNGKey(0))
    batch = _tiny_mdp_batch()
    same, loss = dqn.update(state, batch, False)
    chex.assert_trees_all_equal(same, state)
    assert float(loss) == 0.0
    s1, _ = dqn.update(state, batch)
    s2, _ = dqn.update(s1, batch)
    chex.assert_trees_all_equal(s2.target_params, state.params)  # not copied yet
    s3, _ = dqn.update(s2, batch)
    chex.assert_trees_all_equal(s3.target_params, s3.params)  # copied at update 3


def test_bulk_draws_equal_per_step_draws():
    """The Dyna loops draw every step's random numbers in one vmapped call before the
    scan; that is a pure speed-up only if those are the bits the scan would draw."""
    env, params = make("mountaincar", "paper-train")
    keys = jax.random.split(jax.random.PRNGKey(5), 64)
    sizes = jnp.arange(64) * 7 - 3  # includes empty (<= 0) buffers

    def draws(key, size):
        return (exploration_draws(key, 3), autoreset_draws(env, key, params),
                replay.indices_for_size(key, 32, size))

    bulk = jax.jit(jax.vmap(draws))(keys, sizes)
    _, looped = jax.lax.scan(lambda c, x: (c, draws(*x)), None, (keys, sizes))
    chex.assert_trees_all_equal(bulk, looped)
    # ... and what the per-step functions draw from the same keys.
    key, size = keys[9], sizes[9]
    buf = replay.init(600, 2).replace(size=jnp.int32(size))
    np.testing.assert_array_equal(replay.sample_indices(buf, key, 32), bulk[2][9])
    q = jnp.array([0.3, -1.0, 2.0])
    for epsilon in (0.0, 0.5, 1.0):
        assert int(epsilon_greedy(key, q, epsilon)) == int(
            epsilon_greedy_from_draws(jax.tree.map(lambda x: x[9], bulk[0]), q, epsilon))
    _, state = env.reset(keys[0], params)
    state = state.replace(time=params.max_steps_in_episode - 1)  # this step truncates
    direct = step_autoreset(env, key, state, 2, params)
    presampled = step_autoreset_presampled(env, *jax.tree.map(lambda x: x[9], bulk[1]),
                                           state, 2, params)
    chex.assert_trees_all_equal(direct, presampled)


class _FlaxDenseMLP(nn.Module):
    """`rlmeta.networks.MLP` written with `flax.linen.Dense`: the reference."""

    hidden_sizes: tuple
    output_size: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_sizes:
            x = nn.Dense(width)(x)
            x = nn.relu(nn.LayerNorm()(x) if self.layer_norm else x)
        return nn.Dense(self.output_size)(x)


class TestDense(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_mlp_equals_flax_dense_mlp_and_its_gradients(self):
        """Same parameters from the same key, the same forward bits, and autodiff's
        gradients (the custom VJP only reorders the kernel-gradient sums), for inputs
        of rank 1 (acting) and 3 (leading axes flattened by the VJP)."""
        ours, ref = MLP((32, 16), 2, layer_norm=True), _FlaxDenseMLP((32, 16), 2, layer_norm=True)
        for shape in [(5,), (4, 8, 5)]:
            x = jax.random.normal(jax.random.PRNGKey(3), shape)
            params = ours.init(jax.random.PRNGKey(0), x)
            chex.assert_trees_all_equal(params, ref.init(jax.random.PRNGKey(0), x))
            np.testing.assert_array_equal(self.variant(ours.apply)(params, x),
                                          self.variant(ref.apply)(params, x))

            def grads(net):
                objective = lambda p, x: jnp.sum(jnp.sin(net.apply(p, x)))
                return self.variant(jax.grad(objective, argnums=(0, 1)))(params, x)

            got, want = grads(ours), grads(ref)
            chex.assert_trees_all_close(got, want, rtol=1e-5, atol=1e-6)
            assert float(jnp.max(jnp.abs(want[1]))) > 1e-2  # far from zero: not vacuous


def test_linear_schedule():
    f = lambda t: float(linear_schedule(t, 1.0, 0.1, 10_000, 10_000))
    assert f(0) == 1.0 and f(9_999) == 1.0 and f(20_000) == pytest.approx(0.1)
    assert f(15_000) == pytest.approx(0.55) and f(100_000) == pytest.approx(0.1)


def _linear_system_buffer(key, n, noise):
    """s' = A s + B a, reward = c . s, terminal = s0 > 1.5, plus target noise."""
    a_mat = jnp.array([[0.9, 0.1], [-0.2, 0.95]])
    b_vec = jnp.array([0.05, -0.1])
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.uniform(k1, (n, 2), minval=-2, maxval=2)
    action = jax.random.randint(k2, (n,), 0, 3)
    next_obs = obs @ a_mat.T + (action - 1.0)[:, None] * b_vec
    next_obs = next_obs + noise * jax.random.normal(k3, next_obs.shape)
    reward = obs @ jnp.array([1.0, -0.5])
    terminated = (obs[:, 0] > 1.5).astype(jnp.float32)
    buf = replay.init(n, 2)
    rows = jax.vmap(replay.pack)(Transition(obs, action, reward, next_obs, terminated))
    return buf.replace(data=rows, size=jnp.int32(n)), (a_mat, b_vec)


def test_model_learns_linear_dynamics_and_early_stops():
    config = ModelConfig(max_epochs=100)
    model = make_model(config, obs_size=2, num_actions=3)
    buf, (a_mat, b_vec) = _linear_system_buffer(jax.random.PRNGKey(0), 3000, noise=0.02)
    state = model.init(jax.random.PRNGKey(1))
    state, info = jax.jit(model.train)(state, buf, jax.random.PRNGKey(2))
    assert 1 <= int(info.epochs) < config.max_epochs  # stopped on a rise, not the cap
    assert float(info.validation_loss) < float(info.initial_validation_loss)
    obs = jax.random.uniform(jax.random.PRNGKey(3), (500, 2), minval=-1.5, maxval=1.5)
    action = jnp.arange(500) % 3
    next_obs, reward, logit = model.predict(state, obs, action)
    true_next = obs @ a_mat.T + (action - 1.0)[:, None] * b_vec
    assert float(jnp.sqrt(jnp.mean((next_obs - true_next) ** 2))) < 0.05
    assert float(jnp.sqrt(jnp.mean((reward - obs @ jnp.array([1.0, -0.5])) ** 2))) < 0.1
    accuracy = jnp.mean((logit > 0) == (obs[:, 0] > 1.5))
    assert float(accuracy) > 0.95


@pytest.mark.parametrize(
    "compact",
    [CompactionConfig(enabled=False), CompactionConfig(lanes=2, full_width_above=0.7)],
    ids=["plain-vmap", "wide-then-compact-2-lanes"])
def test_model_early_stopping_is_per_run_under_vmap(compact):
    """Runs of one vmapped training stop at their own epochs and equal solo training,
    with the plain vmap and with the batching rule: whole-batch epochs while all 3 runs
    train (3 > 0.7 x 3), then chunks of 2 lanes, so runs change lanes as they stop."""
    config = ModelConfig(max_epochs=100, compaction=compact)
    model = make_model(config, 2, 3)
    bufs = [_linear_system_buffer(jax.random.PRNGKey(i), 1000, noise=0.1 * (i + 1))[0]
            for i in range(3)]
    buf = jax.tree.map(lambda *x: jnp.stack(x), *bufs)
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    states = jax.vmap(model.init)(keys)
    # At the studies' compile settings: batched and single kernels round differently, and
    # over up to 100 epochs of Adam the tests' cheaper settings let that grow past 1e-6.
    train = jax.jit(model.train, compiler_options=FULL_OPTIMIZATION)
    batched, info = jax.jit(jax.vmap(model.train), compiler_options=FULL_OPTIMIZATION)(
        states, buf, keys)
    epochs = np.asarray(info.epochs)
    assert len(set(epochs.tolist())) > 1, epochs  # they really stop at different epochs
    for i in range(3):
        alone, alone_info = train(jax.tree.map(lambda x: x[i], states), bufs[i], keys[i])
        assert int(alone_info.epochs) == epochs[i]
        chex.assert_trees_all_close(
            jax.tree.map(lambda x: x[i], batched.params), alone.params, atol=1e-6
        )


def test_model_compact_rule_broadcasts_unbatched_arguments():
    """The batching rule accepts unbatched arguments (one start model and key for every
    buffer) and gives what the plain vmap gives."""
    bufs = [_linear_system_buffer(jax.random.PRNGKey(i), 300, noise=0.1 * (i + 1))[0]
            for i in range(3)]
    buf = jax.tree.map(lambda *x: jnp.stack(x), *bufs)
    results = []
    for compaction in (CompactionConfig(enabled=False), CompactionConfig(lanes=2)):
        model = make_model(ModelConfig(max_epochs=6, compaction=compaction), 2, 3)
        state = model.init(jax.random.PRNGKey(1))
        train = jax.jit(jax.vmap(model.train, in_axes=(None, 0, None)))
        results.append(train(state, buf, jax.random.PRNGKey(2)))
    (plain, plain_info), (compact, compact_info) = results
    np.testing.assert_array_equal(plain_info.epochs, compact_info.epochs)
    assert np.asarray(plain_info.epochs).shape == (3,)
    chex.assert_trees_all_close(plain.params, compact.params, atol=1e-6)
    with pytest.raises(ValueError, match="compaction.lanes"):
        CompactionConfig(lanes=0)
    with pytest.raises(ValueError, match="full_width_above"):
        CompactionConfig(full_width_above=1.5)


def test_schedules_hand_checked():
    assert schedules.rollout_lengths("K=16", 3, 32).tolist() == [16, 16, 16]
    assert schedules.rollout_lengths("DEC", 5, 32).tolist() == [32, 24, 16, 8, 0]
    assert schedules.rollout_lengths("INC", 5, 32).tolist() == [0, 8, 16, 24, 32]
    assert schedules.rollout_lengths("INC-DEC", 5, 32).tolist() == [0, 16, 32, 16, 0]
    # 15 decisions (MountainCar): 32 * 13/14 = 29.71 rounds to 30.
    assert schedules.rollout_lengths("DEC", 15, 32).tolist()[:3] == [32, 30, 27]
    # A lowered cap: the linear schedules span [0, cap], constants above it are clipped.
    assert schedules.rollout_lengths("K=32", 3, 16).tolist() == [16, 16, 16]
    assert schedules.rollout_lengths("K=16", 3, 16).tolist() == [16, 16, 16]
    assert schedules.rollout_lengths("INC", 5, 16).tolist() == [0, 4, 8, 12, 16]
    with pytest.raises(ValueError, match="unknown schedule"):
        schedules.get("FAST")
    with pytest.raises(ValueError):
        schedules.constant(-1)

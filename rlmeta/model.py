"""The Dyna agent's deterministic dynamics model (appendix 10.2, SPEC section 2).

Three subnetworks with no shared weights, each an MLP with LayerNorm before every ReLU
and a linear output: next state ``[32, 16]`` (predicts ``s' - s``), terminal logit
``[32, 16]`` (binary cross-entropy) and reward ``[64, 32]`` (MSE). Inputs are the
observation and a one-hot action.

Choices SPEC leaves open (also in docs/protocol.md):
- Inputs and state-delta targets are standardised with the mean/std of the replay buffer,
  recomputed at each training. Without it MountainCar's deltas (~1e-3) would make the
  state loss negligible beside the reward loss in the early-stopping criterion.
- The 80/20 split is by position: every fifth transition of D (index 4, 9, 14, ...) is a
  validation transition, forever. A transition never moves from validation to training,
  so the warm-started model is never validated on data it trained on.
- An epoch is one pass over the training transitions in a fresh random order (the last
  minibatch wraps around): one random permutation per training (a sort of random keys),
  composed each epoch with a fresh random affine bijection ``j -> (a j + c) mod n``, so
  each epoch has new minibatches without a sort per epoch (the sort was 30% of training). Training stops at the first epoch whose validation loss
  (sum of the three losses) is higher than the previous epoch's (the first epoch is
  compared with the warm-started model's loss) and keeps the model from before that
  epoch; at most ``max_epochs`` epochs.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rlmeta import buffer as replay
from rlmeta.buffer import Transition
from rlmeta.networks import MLP

VALIDATION_EVERY = 5  # every fifth transition validates: the 80/20 split
_AFFINE_LIMIT = 1 << 20  # `_affine_permute` is exact for sets up to this size


def _primes_above(start: int, count: int) -> list[int]:
    found, n = [], start
    while len(found) < count:
        n += 1
        if all(n % d for d in range(2, int(n**0.5) + 1)):
            found.append(n)
    return found


# Multipliers of the per-epoch affine bijections: primes > any set size, hence coprime.
_PRIMES = _primes_above(_AFFINE_LIMIT, 64)


def _affine_permute(i, key, n):
    """A random bijection of [0, n): ``(a * i + c) mod n`` with ``a`` coprime to ``n``.

    int32-exact for ``n <= 2**20`` (the product is split into 10-bit halves).
    """
    k_a, k_c = jax.random.split(key)
    n = jnp.maximum(n, 1)
    a = jnp.asarray(_PRIMES, jnp.int32)[jax.random.randint(k_a, (), 0, len(_PRIMES))] % n
    c = jax.random.randint(k_c, (), 0, n)
    hi, lo = i // 1024, i % 1024
    return (((a * hi) % n) * 1024 % n + a * lo % n + c) % n


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Static model hyperparameters (defaults: the paper's appendix 10.2).

    Attributes:
      delta_hidden, terminal_hidden, reward_hidden: hidden sizes of the three nets.
      learning_rate: Adam step size.
      batch_size: minibatch size.
      max_epochs: cap on epochs per training (early stopping usually ends sooner).
      validation_chunk: rows per step of the validation pass (memory/speed only).
    """

    delta_hidden: tuple[int, ...] = (32, 16)
    terminal_hidden: tuple[int, ...] = (32, 16)
    reward_hidden: tuple[int, ...] = (64, 32)
    learning_rate: float = 1e-3
    batch_size: int = 32
    max_epochs: int = 30
    validation_chunk: int = 1000

    def __post_init__(self):
        if self.max_epochs < 1 or self.batch_size < 1 or self.validation_chunk < 1:
            raise ValueError("max_epochs, batch_size and validation_chunk must be >= 1")


@struct.dataclass
class Normalizer:
    obs_mean: jax.Array  # [obs_size]
    obs_std: jax.Array  # [obs_size]
    delta_mean: jax.Array  # [obs_size]
    delta_std: jax.Array  # [obs_size]


@struct.dataclass
class ModelState:
    params: chex.ArrayTree  # {"delta": ..., "terminal": ..., "reward": ...}
    opt_state: chex.ArrayTree
    normalizer: Normalizer


@struct.dataclass
class TrainInfo:
    epochs: jax.Array  # int32 epochs kept (0: the first epoch already raised the loss)
    validation_loss: jax.Array  # validation loss of the kept model
    initial_validation_loss: jax.Array  # of the warm-started model on the new data


class Model(NamedTuple):
    """The pure functions of the dynamics model (see `make_model`)."""

    init: Callable  # (key) -> ModelState
    predict: Callable  # (state, obs [..., n], action [...]) -> (next_obs, reward, terminal_logit)
    loss: Callable  # (params, normalizer, batch Transition [B, ...]) -> scalar
    train: Callable  # (state, buffer BufferState, key) -> (state, TrainInfo)


def make_model(config: ModelConfig, obs_size: int, num_actions: int) -> Model:
    """Build the model's pure functions for ``obs_size`` observations, ``num_actions``."""
    nets = {
        "delta": MLP(config.delta_hidden, obs_size, layer_norm=True),
        "terminal": MLP(config.terminal_hidden, 1, layer_norm=True),
        "reward": MLP(config.reward_hidden, 1, layer_norm=True),
    }
    optimizer = optax.adam(config.learning_rate)
    input_size = obs_size + num_actions

    def init(key):
        keys = dict(zip(nets, jax.random.split(key, len(nets))))
        dummy = jnp.zeros((input_size,), jnp.float32)
        params = {name: net.init(keys[name], dummy) for name, net in nets.items()}
        ones, zeros = jnp.ones((obs_size,)), jnp.zeros((obs_size,))
        return ModelState(params, optimizer.init(params), Normalizer(zeros, ones, zeros, ones))

    def _heads(params, normalizer, obs, action):
        x = jnp.concatenate(
            [
                (obs - normalizer.obs_mean) / normalizer.obs_std,
                jax.nn.one_hot(action, num_actions, dtype=obs.dtype),
            ],
            axis=-1,
        )
        delta = nets["delta"].apply(params["delta"], x)  # standardised s' - s
        logit = nets["terminal"].apply(params["terminal"], x)[..., 0]
        reward = nets["reward"].apply(params["reward"], x)[..., 0]
        return delta, logit, reward

    def predict(state: ModelState, obs, action):
        n = state.normalizer
        delta, logit, reward = _heads(state.params, n, obs, action)
        return obs + n.delta_mean + n.delta_std * delta, reward, logit

    def per_sample_loss(params, normalizer, batch: Transition):
        delta, logit, reward = _heads(params, normalizer, batch.obs, batch.action)
        target = (batch.next_obs - batch.obs - normalizer.delta_mean) / normalizer.delta_std
        state_loss = jnp.mean((delta - target) ** 2, axis=-1)
        terminal_loss = optax.sigmoid_binary_cross_entropy(logit, batch.terminated)
        reward_loss = (reward - batch.reward) ** 2
        return state_loss + terminal_loss + reward_loss

    def loss(params, normalizer, batch):
        return jnp.mean(per_sample_loss(params, normalizer, batch))

    def _normalizer(buf: replay.BufferState) -> Normalizer:
        rows = replay.unpack(buf.data, obs_size)
        mask = (jnp.arange(buf.data.shape[0]) < buf.size)[:, None]
        count = jnp.maximum(buf.size, 1).astype(jnp.float32)

        def moments(x):
            mean = jnp.sum(jnp.where(mask, x, 0.0), axis=0) / count
            var = jnp.sum(jnp.where(mask, (x - mean) ** 2, 0.0), axis=0) / count
            return mean, jnp.sqrt(var) + 1e-6

        obs_mean, obs_std = moments(rows.obs)
        delta_mean, delta_std = moments(rows.next_obs - rows.obs)
        return Normalizer(obs_mean, obs_std, delta_mean, delta_std)

    def train(state: ModelState, buf: replay.BufferState, key):
        """Train on all of ``buf`` with early stopping; returns ``(state, TrainInfo)``."""
        capacity = buf.data.shape[0]
        if capacity > _AFFINE_LIMIT:
            raise ValueError(f"buffer capacity {capacity} exceeds {_AFFINE_LIMIT}")
        # Static bound on training positions; the dynamic counts depend on buf.size.
        train_capacity = capacity - capacity // VALIDATION_EVERY
        num_val = buf.size // VALIDATION_EVERY
        num_train = buf.size - num_val
        normalizer = _normalizer(buf)
        batch_size = config.batch_size
        chunk = config.validation_chunk

        def train_index(ordinal):  # k-th training transition -> buffer row
            per = VALIDATION_EVERY - 1
            return (ordinal // per) * VALIDATION_EVERY + ordinal % per

        def validation_loss(params):
            def body(c, total):
                j = c * chunk + jnp.arange(chunk)
                rows = jnp.take(buf.data, j * VALIDATION_EVERY + VALIDATION_EVERY - 1, axis=0,
                                mode="clip")
                losses = per_sample_loss(params, normalizer, replay.unpack(rows, obs_size))
                return total + jnp.sum(jnp.where(j < num_val, losses, 0.0))

            num_chunks = (num_val + chunk - 1) // chunk
            total = jax.lax.fori_loop(0, num_chunks, body, jnp.zeros((), jnp.float32))
            return total / jnp.maximum(num_val, 1).astype(jnp.float32)

        # One random permutation of the training ordinals per training ...
        key, perm_key = jax.random.split(key)
        scores = jax.random.uniform(perm_key, (train_capacity,))
        scores = jnp.where(jnp.arange(train_capacity) < num_train, scores, 2.0)
        order = jnp.argsort(scores)  # first num_train entries: a random permutation

        def epoch(params, opt_state, key):
            def step(b, carry):
                params, opt_state = carry
                pos = (b * batch_size + jnp.arange(batch_size)) % jnp.maximum(num_train, 1)
                # ... re-shuffled each epoch by a random affine bijection of positions.
                pos = _affine_permute(pos, key, num_train)
                rows = jnp.take(buf.data, train_index(order[pos]), axis=0)
                grads = jax.grad(loss)(params, normalizer, replay.unpack(rows, obs_size))
                updates, opt_state = optimizer.update(grads, opt_state, params)
                return optax.apply_updates(params, updates), opt_state

            num_batches = (num_train + batch_size - 1) // batch_size
            return jax.lax.fori_loop(0, num_batches, step, (params, opt_state))

        initial_loss = validation_loss(state.params)

        def cond(carry):
            _, _, _, epochs, stopped, _ = carry
            return jnp.logical_and(~stopped, epochs < config.max_epochs)

        def body(carry):
            params, opt_state, best, epochs, _, key = carry
            key, sub = jax.random.split(key)
            new_params, new_opt = epoch(params, opt_state, sub)
            val = validation_loss(new_params)
            rose = val > best
            keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(rose, o, n), new, old)
            return (
                keep(new_params, params),
                keep(new_opt, opt_state),
                jnp.where(rose, best, val),
                epochs + jnp.where(rose, 0, 1),
                rose,
                key,
            )

        carry = (state.params, state.opt_state, initial_loss, jnp.zeros((), jnp.int32),
                 jnp.zeros((), bool), key)
        params, opt_state, best, epochs, _, _ = jax.lax.while_loop(cond, body, carry)
        info = TrainInfo(epochs=epochs, validation_loss=best, initial_validation_loss=initial_loss)
        return ModelState(params, opt_state, normalizer), info

    return Model(init=init, predict=predict, loss=loss, train=train)

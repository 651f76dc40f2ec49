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
  each epoch has new minibatches without a sort per epoch (the sort was 30% of training).
  Training stops at the first epoch whose validation loss
  (sum of the three losses) is higher than the previous epoch's (the first epoch is
  compared with the warm-started model's loss) and keeps the model from before that
  epoch; at most ``max_epochs`` epochs.
- Under `jax.vmap`, the early-stopping loop is `rlmeta.compaction.while_loop`: each
  epoch runs only on the runs still training, 4 lanes at a time (or on the whole batch
  while more than 3/4 of it is training), instead of every run stepping until the
  batch's slowest stops (``ModelConfig.compaction``).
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
from rlmeta import compaction
from rlmeta import config_checks as cc
from rlmeta import tree
from rlmeta.buffer import Transition
from rlmeta.compaction import CompactionConfig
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


def _affine_draws(key, n):
    """The random multiplier and offset of one `_affine_permute` bijection of [0, n)."""
    k_a, k_c = jax.random.split(key)
    n = jnp.maximum(n, 1)
    a = jnp.asarray(_PRIMES, jnp.int32)[jax.random.randint(k_a, (), 0, len(_PRIMES))] % n
    c = jax.random.randint(k_c, (), 0, n)
    return a, c


def _affine_permute(i, n, draws):
    """A random bijection of [0, n): ``(a * i + c) mod n`` with ``a`` coprime to ``n``.

    ``draws``: ``(a, c) = _affine_draws(key, n)``, drawn once by the caller, which applies
    the same bijection in every minibatch step of an epoch. int32-exact for
    ``n <= 2**20`` (the product is split into 10-bit halves).
    """
    a, c = draws
    n = jnp.maximum(n, 1)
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
      compaction: how training batches under `jax.vmap` (speed only; see
        `rlmeta.compaction`).
    """

    delta_hidden: tuple[int, ...] = (32, 16)
    terminal_hidden: tuple[int, ...] = (32, 16)
    reward_hidden: tuple[int, ...] = (64, 32)
    learning_rate: float = 1e-3
    batch_size: int = 32
    max_epochs: int = 30
    validation_chunk: int = 1000
    compaction: CompactionConfig = CompactionConfig()

    def __post_init__(self):
        for name in ("delta_hidden", "terminal_hidden", "reward_hidden"):
            cc.check_sizes(f"model.{name}", getattr(self, name))
        cc.check_positive("model.learning_rate", self.learning_rate)
        for name in ("batch_size", "max_epochs", "validation_chunk"):
            cc.check_count(f"model.{name}", getattr(self, name))


@struct.dataclass
class Normalizer:
    """Mean and std of the buffer's observations and state deltas (set per training)."""

    obs_mean: jax.Array  # [obs_size]
    obs_std: jax.Array  # [obs_size]
    delta_mean: jax.Array  # [obs_size]
    delta_std: jax.Array  # [obs_size]


@struct.dataclass
class ModelState:
    """The model's parameters, Adam state and the normaliser of its last training."""

    params: chex.ArrayTree  # {"delta": ..., "terminal": ..., "reward": ...}
    opt_state: chex.ArrayTree
    normalizer: Normalizer


@struct.dataclass
class TrainInfo:
    """What one early-stopped training did."""

    epochs: jax.Array  # int32 epochs kept (0: the first epoch already raised the loss)
    validation_loss: jax.Array  # validation loss of the kept model
    initial_validation_loss: jax.Array  # of the warm-started model on the new data


class _TrainContext(NamedTuple):
    """Per-run read-only data of one training (all leaves get a leading [B] when batched)."""

    data: jax.Array  # [capacity, row] the packed buffer
    num_train: jax.Array  # int32 training transitions
    num_val: jax.Array  # int32 validation transitions
    normalizer: Normalizer
    order: jax.Array  # [train_capacity] int32 random order of the training ordinals


class _TrainCarry(NamedTuple):
    """The epoch loop's state of one run."""

    params: chex.ArrayTree
    opt_state: chex.ArrayTree
    best: jax.Array  # validation loss of the kept model
    epochs: jax.Array  # int32 epochs kept
    stopped: jax.Array  # bool: the last epoch raised the validation loss
    key: jax.Array


class Model(NamedTuple):
    """The pure functions of the dynamics model (see `make_model`)."""

    init: Callable  # (key) -> ModelState
    predict: Callable  # (state, obs [..., n], action [...]) -> (next_obs, reward, terminal_logit)
    loss: Callable  # (params, normalizer, batch Transition [B, ...]) -> scalar
    # (params, opt_state, normalizer, batch Transition [B, ...]) -> (params, opt_state): one
    # minibatch step of training
    update: Callable
    train: Callable  # (state, buffer BufferState, key) -> (state, TrainInfo)


def make_model(config: ModelConfig, obs_size: int, num_actions: int) -> Model:
    """Build the model's pure functions for ``obs_size`` observations, ``num_actions``.

    Every function works on one run; the caller `vmap`s over runs. Under `jax.vmap`,
    `train`'s early-stopping loop runs an epoch only on the runs still training
    (`rlmeta.compaction.while_loop`, set by ``config.compaction``).
    """
    nets = {
        "delta": MLP(config.delta_hidden, obs_size, layer_norm=True),
        "terminal": MLP(config.terminal_hidden, 1, layer_norm=True),
        "reward": MLP(config.reward_hidden, 1, layer_norm=True),
    }
    optimizer = optax.adam(config.learning_rate)
    input_size = obs_size + num_actions

    def init(key):
        """A fresh model (the three subnetworks from ``key``; identity normaliser)."""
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
        """``(next_obs, reward, terminal_logit)`` predicted for ``obs`` and ``action``."""
        n = state.normalizer
        delta, logit, reward = _heads(state.params, n, obs, action)
        return obs + n.delta_mean + n.delta_std * delta, reward, logit

    def per_sample_loss(params, normalizer, batch: Transition):
        """Per transition: state MSE (standardised deltas) + terminal BCE + reward MSE."""
        delta, logit, reward = _heads(params, normalizer, batch.obs, batch.action)
        target = (batch.next_obs - batch.obs - normalizer.delta_mean) / normalizer.delta_std
        state_loss = jnp.mean((delta - target) ** 2, axis=-1)
        terminal_loss = optax.sigmoid_binary_cross_entropy(logit, batch.terminated)
        reward_loss = (reward - batch.reward) ** 2
        return state_loss + terminal_loss + reward_loss

    def loss(params, normalizer, batch):
        """The minibatch's mean `per_sample_loss` (what training minimises)."""
        return jnp.mean(per_sample_loss(params, normalizer, batch))

    def update(params, opt_state, normalizer, batch: Transition):
        """One Adam step on the minibatch's mean loss: ``(params, opt_state)``."""
        grads = jax.grad(loss)(params, normalizer, batch)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state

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

    # ---- training, split into per-run pieces so that a batched rule can reuse them ----

    def _start(state: ModelState, buf: replay.BufferState, key):
        """Per-run setup of a training: (context, loop carry, initial validation loss)."""
        capacity = buf.data.shape[0]
        if capacity > _AFFINE_LIMIT:
            raise ValueError(f"buffer capacity {capacity} exceeds {_AFFINE_LIMIT}")
        # Static bound on training positions; the dynamic counts depend on buf.size.
        train_capacity = capacity - capacity // VALIDATION_EVERY
        num_val = buf.size // VALIDATION_EVERY
        num_train = buf.size - num_val
        # One random permutation of the training ordinals per training ...
        key, perm_key = jax.random.split(key)
        scores = jax.random.uniform(perm_key, (train_capacity,))
        scores = jnp.where(jnp.arange(train_capacity) < num_train, scores, 2.0)
        order = jnp.argsort(scores)  # first num_train entries: a random permutation
        context = _TrainContext(buf.data, num_train, num_val, _normalizer(buf), order)
        initial_loss = _validation_loss(context, state.params)
        carry = _TrainCarry(state.params, state.opt_state, initial_loss,
                            jnp.zeros((), jnp.int32), jnp.zeros((), bool), key)
        return context, carry, initial_loss

    def _validation_loss(context: _TrainContext, params):
        chunk = config.validation_chunk

        def body(c, total):
            j = c * chunk + jnp.arange(chunk)
            rows = jnp.take(context.data, j * VALIDATION_EVERY + VALIDATION_EVERY - 1, axis=0,
                            mode="clip")
            losses = per_sample_loss(params, context.normalizer, replay.unpack(rows, obs_size))
            return total + jnp.sum(jnp.where(j < context.num_val, losses, 0.0))

        num_chunks = (context.num_val + chunk - 1) // chunk
        total = jax.lax.fori_loop(0, num_chunks, body, jnp.zeros((), jnp.float32))
        return total / jnp.maximum(context.num_val, 1).astype(jnp.float32)

    def _training(carry: _TrainCarry):
        return jnp.logical_and(~carry.stopped, carry.epochs < config.max_epochs)

    def _epoch(context: _TrainContext, carry: _TrainCarry) -> _TrainCarry:
        """One epoch and its validation pass; keeps the previous model if the loss rose."""
        batch_size = config.batch_size
        num_train = context.num_train
        key, epoch_key = jax.random.split(carry.key)
        # One bijection per epoch: draw it once, not in every minibatch step.
        epoch_bijection = _affine_draws(epoch_key, num_train)

        def train_index(ordinal):  # k-th training transition -> buffer row
            per = VALIDATION_EVERY - 1
            return (ordinal // per) * VALIDATION_EVERY + ordinal % per

        def step(b, params_opt):
            params, opt_state = params_opt
            pos = (b * batch_size + jnp.arange(batch_size)) % jnp.maximum(num_train, 1)
            # ... re-shuffled each epoch by a random affine bijection of positions.
            pos = _affine_permute(pos, num_train, epoch_bijection)
            rows = jnp.take(context.data, train_index(context.order[pos]), axis=0)
            return update(params, opt_state, context.normalizer, replay.unpack(rows, obs_size))

        num_batches = (num_train + batch_size - 1) // batch_size
        new_params, new_opt = jax.lax.fori_loop(
            0, num_batches, step, (carry.params, carry.opt_state)
        )
        val = _validation_loss(context, new_params)
        rose = val > carry.best
        return _TrainCarry(
            tree.select(rose, carry.params, new_params),
            tree.select(rose, carry.opt_state, new_opt),
            jnp.where(rose, carry.best, val),
            carry.epochs + jnp.where(rose, 0, 1),
            rose,
            key,
        )

    def _finish(context: _TrainContext, carry: _TrainCarry, initial_loss):
        info = TrainInfo(epochs=carry.epochs, validation_loss=carry.best,
                         initial_validation_loss=initial_loss)
        return ModelState(carry.params, carry.opt_state, context.normalizer), info

    def train(state: ModelState, buf: replay.BufferState, key):
        """Warm-started, early-stopped training on the buffer's transitions (the rule in
        the module docstring): ``(state, TrainInfo)``."""
        context, carry, initial_loss = _start(state, buf, key)
        carry = compaction.while_loop(_training, _epoch, context, carry, config.compaction)
        return _finish(context, carry, initial_loss)

    return Model(init=init, predict=predict, loss=loss, update=update, train=train)

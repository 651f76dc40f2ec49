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
- Terminal head (``ModelConfig.terminal_loss``, ``terminal_threshold``): plain BCE and a
  fixed threshold of probability 0.5 are the paper's; goal steps are rare (a few per
  thousand rows), so the plain head misses many. ``"balanced"`` weights the positives'
  BCE by #negatives / #positives of D (recomputed at each training, like the
  normaliser); ``"f1"`` sets the threshold, after early stopping, to the one of
  `THRESHOLD_GRID` that maximises F1 on D's validation rows (0.5 where they hold no
  positive).
- Under `jax.vmap`, the early-stopping loop is `rlmeta.compaction.while_loop`: each
  epoch runs only on the runs still training, 4 lanes at a time (or on the whole batch
  while more than 3/4 of it is training), instead of every run stepping until the
  batch's slowest stops (``ModelConfig.compaction``).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal, NamedTuple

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


def validation_chunk(data: jax.Array, num_val, start, size: int, obs_size: int):
    """Validation rows ``start ... start + size - 1`` of a buffer's packed ``data`` (every
    `VALIDATION_EVERY`-th row): ``(Transition [size, ...], valid [size])``, ``valid``
    False past the buffer's ``num_val`` validation rows (those rows are clipped copies)."""
    j = start + jnp.arange(size)
    rows = jnp.take(data, j * VALIDATION_EVERY + VALIDATION_EVERY - 1, axis=0, mode="clip")
    return replay.unpack(rows, obs_size), j < num_val


def fold_validation_rows(data: jax.Array, num_val, obs_size: int, chunk: int, fn, init):
    """``fn(carry, rows, valid) -> carry`` over a buffer's validation rows, ``chunk`` rows
    at a time (`validation_chunk`; the last chunk is padded with ``valid`` False): one
    dynamic-length loop, as long as the buffer's fill needs."""

    def body(c, carry):
        rows, valid = validation_chunk(data, num_val, c * chunk, chunk, obs_size)
        return fn(carry, rows, valid)

    return jax.lax.fori_loop(0, (num_val + chunk - 1) // chunk, body, init)


def _primes_above(start: int, count: int) -> list[int]:
    found, n = [], start
    while len(found) < count:
        n += 1
        if all(n % d for d in range(2, int(n**0.5) + 1)):
            found.append(n)
    return found


# Multipliers of the per-epoch affine bijections: primes > any set size, hence coprime.
_PRIMES = _primes_above(_AFFINE_LIMIT, 64)

# Candidate decision thresholds of the terminal head, as logits: probabilities from ~0.01
# to ~0.99, 0.2 apart in logit space (0.0, i.e. probability 0.5, among them).
THRESHOLD_GRID = tuple(round(0.2 * i, 1) for i in range(-23, 24))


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
      compaction: how training batches under `jax.vmap` (speed only; see the
        module `rlmeta.compaction`).
      terminal_loss: the terminal head's loss, ``"bce"`` (the paper's) or
        the ``"balanced"`` one (positives weighted by #negatives / #positives of D).
      terminal_threshold: the terminal head's decision threshold, ``"fixed"`` at
        probability 0.5 (the paper's) or ``"f1"``, the F1-maximising one on D's
        validation rows, chosen after each training.
    """

    delta_hidden: tuple[int, ...] = (32, 16)
    terminal_hidden: tuple[int, ...] = (32, 16)
    reward_hidden: tuple[int, ...] = (64, 32)
    learning_rate: float = 1e-3
    batch_size: int = 32
    max_epochs: int = 30
    validation_chunk: int = 1000
    compaction: CompactionConfig = CompactionConfig()
    terminal_loss: Literal["bce", "balanced"] = "bce"
    terminal_threshold: Literal["fixed", "f1"] = "fixed"

    def __post_init__(self):
        for name in ("delta_hidden", "terminal_hidden", "reward_hidden"):
            cc.check_sizes(f"model.{name}", getattr(self, name))
        cc.check_positive("model.learning_rate", self.learning_rate)
        for name in ("batch_size", "max_epochs", "validation_chunk"):
            cc.check_count(f"model.{name}", getattr(self, name))
        cc.check_choice("model.terminal_loss", self.terminal_loss, ("bce", "balanced"))
        cc.check_choice("model.terminal_threshold", self.terminal_threshold, ("fixed", "f1"))


@struct.dataclass
class Normalizer:
    """Mean and std of the buffer's observations and state deltas (set per training)."""

    obs_mean: jax.Array  # [obs_size]
    obs_std: jax.Array  # [obs_size]
    delta_mean: jax.Array  # [obs_size]
    delta_std: jax.Array  # [obs_size]


@struct.dataclass
class ModelState:
    """The model's parameters, Adam state, the normaliser of its last training and the
    terminal head's decision threshold."""

    params: chex.ArrayTree  # {"delta": ..., "terminal": ..., "reward": ...}
    opt_state: chex.ArrayTree
    normalizer: Normalizer
    # [] logit above which a transition is predicted terminal (0.0: probability 0.5)
    terminal_threshold: jax.Array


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
    terminal_weight: jax.Array  # [] BCE weight of positive (terminal) rows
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
    terminal: Callable  # (state, terminal_logit [...]) -> bool [...]: predicted terminal
    # (params, normalizer, batch Transition [B, ...], terminal_weight=1) -> scalar
    loss: Callable
    # (params, opt_state, normalizer, batch Transition [B, ...], terminal_weight=1) ->
    # (params, opt_state): one minibatch step of training
    update: Callable
    train: Callable  # (state, buffer BufferState, key) -> (state, TrainInfo)
    validation_rows: Callable  # (buffer, num_rows) -> (Transition [num_rows, ...], valid)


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
        return ModelState(params, optimizer.init(params), Normalizer(zeros, ones, zeros, ones),
                          jnp.zeros((), jnp.float32))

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

    def terminal(state: ModelState, logit):
        """Whether the terminal head's ``logit`` predicts a terminal (above the threshold)."""
        return logit > state.terminal_threshold

    def per_sample_loss(params, normalizer, batch: Transition, terminal_weight=1.0):
        """Per transition: state MSE (standardised deltas) + terminal BCE (positives
        weighted by ``terminal_weight``) + reward MSE."""
        delta, logit, reward = _heads(params, normalizer, batch.obs, batch.action)
        target = (batch.next_obs - batch.obs - normalizer.delta_mean) / normalizer.delta_std
        state_loss = jnp.mean((delta - target) ** 2, axis=-1)
        terminal_loss = optax.sigmoid_binary_cross_entropy(logit, batch.terminated)
        if config.terminal_loss == "balanced":  # static: "bce" keeps the paper's bits
            terminal_loss = terminal_loss * jnp.where(batch.terminated > 0, terminal_weight, 1.0)
        reward_loss = (reward - batch.reward) ** 2
        return state_loss + terminal_loss + reward_loss

    def loss(params, normalizer, batch, terminal_weight=1.0):
        """The minibatch's mean `per_sample_loss` (what training minimises)."""
        return jnp.mean(per_sample_loss(params, normalizer, batch, terminal_weight))

    def update(params, opt_state, normalizer, batch: Transition, terminal_weight=1.0):
        """One Adam step on the minibatch's mean loss: ``(params, opt_state)``."""
        grads = jax.grad(loss)(params, normalizer, batch, terminal_weight)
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

    def _terminal_weight(buf: replay.BufferState):
        """#negatives / #positives of D's rows (1 without positives): the balanced BCE's
        weight of a positive."""
        if config.terminal_loss != "balanced":
            return jnp.ones((), jnp.float32)
        rows = replay.unpack(buf.data, obs_size)
        valid = jnp.arange(buf.data.shape[0]) < buf.size
        positives = jnp.sum(jnp.where(valid, rows.terminated > 0, False)).astype(jnp.float32)
        negatives = buf.size.astype(jnp.float32) - positives
        return jnp.where(positives > 0, negatives / jnp.maximum(positives, 1.0), 1.0)

    def validation_rows(buf: replay.BufferState, num_rows: int):
        """The first ``num_rows`` validation rows of D (static count): ``(Transition
        [num_rows, ...], valid [num_rows])``, ``valid`` False past D's validation rows."""
        return validation_chunk(buf.data, buf.size // VALIDATION_EVERY, 0, num_rows, obs_size)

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
        context = _TrainContext(buf.data, num_train, num_val, _normalizer(buf),
                                _terminal_weight(buf), order)
        initial_loss = _validation_loss(context, state.params)
        carry = _TrainCarry(state.params, state.opt_state, initial_loss,
                            jnp.zeros((), jnp.int32), jnp.zeros((), bool), key)
        return context, carry, initial_loss

    def _validation_loss(context: _TrainContext, params):
        def add(total, rows, valid):
            losses = per_sample_loss(params, context.normalizer, rows, context.terminal_weight)
            return total + jnp.sum(jnp.where(valid, losses, 0.0))

        total = fold_validation_rows(context.data, context.num_val, obs_size,
                                     config.validation_chunk, add, jnp.zeros((), jnp.float32))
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
            return update(params, opt_state, context.normalizer, replay.unpack(rows, obs_size),
                          context.terminal_weight)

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
        threshold = (_f1_threshold(context, carry.params) if config.terminal_threshold == "f1"
                     else jnp.zeros((), jnp.float32))
        return ModelState(carry.params, carry.opt_state, context.normalizer, threshold), info

    def _f1_threshold(context: _TrainContext, params):
        """The logit of `THRESHOLD_GRID` with the highest F1 on the validation rows (the
        lowest such; 0.0 where the rows hold no positive)."""
        grid = jnp.asarray(THRESHOLD_GRID, jnp.float32)

        def add(counts, batch, valid):
            _, logit, _ = _heads(params, context.normalizer, batch.obs, batch.action)
            valid = valid[:, None]
            predicted = jnp.logical_and(logit[:, None] > grid[None, :], valid)  # [chunk, G]
            actual = jnp.logical_and((batch.terminated > 0)[:, None], valid)
            tp = jnp.sum(jnp.logical_and(predicted, actual), axis=0)
            return counts + jnp.stack([tp, jnp.sum(predicted, axis=0) - tp,
                                       jnp.sum(actual, axis=0) - tp])

        tp, fp, fn = fold_validation_rows(context.data, context.num_val, obs_size,
                                          config.validation_chunk, add,
                                          jnp.zeros((3, len(THRESHOLD_GRID)), jnp.int32))
        f1 = 2 * tp / jnp.maximum(2 * tp + fp + fn, 1)
        return jnp.where(jnp.max(tp + fn) > 0, grid[jnp.argmax(f1)], 0.0).astype(jnp.float32)

    def train(state: ModelState, buf: replay.BufferState, key):
        """Warm-started, early-stopped training on the buffer's transitions (the rule in
        the module docstring): ``(state, TrainInfo)``."""
        context, carry, initial_loss = _start(state, buf, key)
        carry = compaction.while_loop(_training, _epoch, context, carry, config.compaction)
        return _finish(context, carry, initial_loss)

    return Model(init=init, predict=predict, terminal=terminal, loss=loss, update=update,
                 train=train, validation_rows=validation_rows)

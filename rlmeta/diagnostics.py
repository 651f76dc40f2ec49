"""Diagnostics of a learned dynamics model: can its rollouts be trusted?

Pure functions over arrays; `rlmeta.dyna` computes them at every phase end on the run's
real buffer D and reports them in `PhaseStats` (and the planning's in `PlanStats`):

- how the terminal head classifies D's validation rows (`terminal_metrics`: precision,
  recall, predicted-positive rate beside the true rate);
- the one-step state and reward errors on those rows (`state_error`);
- the open-loop k-step state error along real sequences of D (`open_loop`,
  `sequence_lengths`, `at_horizons`): the model starts at a real observation and is fed
  the real actions; its prediction after k steps is compared with the real observation.
  This is the compounding error that the choice of rollout length is about.

State errors are in standardised units: per dimension, the error divided by the std of
D's observations (the model's normaliser), then the root mean square over dimensions, so
MountainCar's position and velocity, or Acrobot's angles and velocities, weigh alike.

Choices (also in docs/protocol.md): the k-step sequences start at ``num_sequences``
validation rows spread evenly over D (rows the model did not train on; the later steps of
a sequence are training rows, as in a planning rollout that starts from D). A sequence
follows D while consecutive rows are one trajectory (row i's next observation is row
i + 1's observation and row i is not terminal), up to the longest horizon; the error at
horizon k averages the sequences at least k steps long (NaN where none is). The model
rolls on through its own predicted terminals (the real actions are known).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from rlmeta.buffer import Transition

HORIZONS = (1, 2, 4, 8, 16, 32)  # the k of the k-step errors


class TerminalMetrics(NamedTuple):
    """How a terminal classifier did on a set of rows (NaN where undefined)."""

    precision: jax.Array  # TP / predicted positives (NaN: none predicted)
    recall: jax.Array  # TP / actual positives (NaN: none actual)
    predicted_rate: jax.Array  # predicted positives / rows
    true_rate: jax.Array  # actual positives / rows


def confusion_counts(predicted, actual, valid) -> jax.Array:
    """``[4]`` int32 (TP, FP, FN, TN) over the rows where ``valid`` (bool arrays, one shape)."""
    predicted, actual = jnp.logical_and(predicted, valid), jnp.logical_and(actual, valid)
    tp = jnp.sum(jnp.logical_and(predicted, actual))
    fp = jnp.sum(predicted) - tp
    fn = jnp.sum(actual) - tp
    tn = jnp.sum(valid) - tp - fp - fn
    return jnp.stack([tp, fp, fn, tn]).astype(jnp.int32)


def terminal_metrics(counts) -> TerminalMetrics:
    """`TerminalMetrics` from `confusion_counts` (summed over chunks if need be)."""
    tp, fp, fn, tn = (counts[i].astype(jnp.float32) for i in range(4))
    rows = tp + fp + fn + tn

    def ratio(a, b):
        return jnp.where(b > 0, a / jnp.maximum(b, 1.0), jnp.nan)

    return TerminalMetrics(precision=ratio(tp, tp + fp), recall=ratio(tp, tp + fn),
                           predicted_rate=ratio(tp + fp, rows), true_rate=ratio(tp + fn, rows))


def state_error(predicted, target, scale) -> jax.Array:
    """Root mean square over the last axis of ``(predicted - target) / scale``."""
    return jnp.sqrt(jnp.mean(((predicted - target) / scale) ** 2, axis=-1))


def sequence_lengths(rows: Transition, first_valid) -> jax.Array:
    """How many leading rows of each candidate sequence are one real trajectory.

    ``rows``: ``[M, H, ...]`` consecutive rows of D starting at each sequence's first row;
    ``first_valid``: ``[M, H]`` bool, the row exists (is below D's size). Row t + 1
    continues row t iff row t is not terminal and row t's next observation equals row
    t + 1's observation exactly (an episode boundary resets the observation). Returns
    int32 ``[M]`` in ``[0, H]``.
    """
    links = jnp.logical_and(rows.terminated[:, :-1] <= 0,
                            jnp.all(rows.next_obs[:, :-1] == rows.obs[:, 1:], axis=-1))
    ok = jnp.logical_and(first_valid, jnp.concatenate(
        [jnp.ones_like(links[:, :1]), links], axis=1))
    return jnp.sum(jnp.cumprod(ok.astype(jnp.int32), axis=1), axis=1).astype(jnp.int32)


def open_loop(step: Callable, start_obs, actions):
    """Roll ``step`` open-loop from ``start_obs`` ``[M, n]`` along ``actions`` ``[M, H]``.

    ``step(obs [M, n], action [M]) -> (next_obs [M, n], raw_next_obs [M, n])``: the
    observation the rollout goes on from, and the model's prediction before any
    projection. Returns ``(predicted, raw)``, each ``[M, H, n]``: entry ``[:, t]`` is the
    prediction after t + 1 steps.
    """
    def body(obs, action):
        next_obs, raw = step(obs, action)
        return next_obs, (next_obs, raw)

    _, (predicted, raw) = jax.lax.scan(body, start_obs, jnp.swapaxes(actions, 0, 1))
    return jnp.swapaxes(predicted, 0, 1), jnp.swapaxes(raw, 0, 1)


def at_horizons(values, lengths, horizons=HORIZONS) -> jax.Array:
    """Mean of ``values[:, k - 1]`` (``[M, H]``) over the sequences with ``lengths >= k``,
    for each k of ``horizons``: ``[len(horizons)]`` (NaN where no sequence is long enough)."""
    out = []
    for k in horizons:
        use = lengths >= k
        count = jnp.sum(use)
        total = jnp.sum(jnp.where(use, values[:, k - 1], 0.0))
        out.append(jnp.where(count > 0, total / jnp.maximum(count, 1), jnp.nan))
    return jnp.stack(out)


def spread_indices(count, num: int) -> jax.Array:
    """``num`` indices spread evenly over ``[0, count)``: ``floor((m + 0.5) count / num)``
    (int32; 0 where ``count`` is 0)."""
    m = jnp.arange(num, dtype=jnp.float32)
    idx = jnp.floor((m + 0.5) * count.astype(jnp.float32) / num).astype(jnp.int32)
    return jnp.clip(idx, 0, jnp.maximum(count - 1, 0))

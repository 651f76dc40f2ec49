"""A fixed-capacity replay buffer as pure ``init/add/sample`` functions (flashbax-style).

Transitions ``(obs, action, reward, next_obs, terminated)`` are packed into the rows of a
single ``[capacity, 2 * obs_size + 3]`` float32 array. Why packed: on XLA CPU a buffer kept
as several arrays and written inside `lax.scan` was copied whole every step at large
capacity, while one array written with `dynamic_update_slice` is updated in place, so the
per-step cost does not grow with capacity (`python -m benchmarks.inner_loop --sweep-capacity`).
Write before sampling in the same step for the same reason.

The buffer is a ring: once full, new rows overwrite the oldest. rlmeta sizes the real
buffer to the whole budget (the paper's "unlimited" buffer), so it never wraps there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One transition (or a batch: leading axes on every field).

    Shapes (unbatched): obs ``[obs_size]``, action ``[]`` int32, reward ``[]``,
    next_obs ``[obs_size]``, terminated ``[]`` float (1.0 = true terminal state).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array


@struct.dataclass
class BufferState:
    """A ring buffer of packed transition rows (`pack` / `unpack`)."""

    data: jax.Array  # [capacity, 2 * obs_size + 3] float32 packed rows
    size: jax.Array  # int32 number of filled rows (<= capacity)
    position: jax.Array  # int32 next row to write


def row_width(obs_size: int) -> int:
    """Width of a packed row: obs, action, reward, next_obs, terminated."""
    return 2 * obs_size + 3


def pack(t: Transition) -> jax.Array:
    """Transition -> packed float32 row ``[2 * obs_size + 3]``."""
    scalars = lambda x: jnp.asarray(x, jnp.float32)[None]
    return jnp.concatenate(
        [
            jnp.asarray(t.obs, jnp.float32),
            scalars(t.action),
            scalars(t.reward),
            jnp.asarray(t.next_obs, jnp.float32),
            scalars(t.terminated),
        ]
    )


def unpack(rows: jax.Array, obs_size: int) -> Transition:
    """Packed rows ``[..., 2 * obs_size + 3]`` -> Transition with the same leading axes."""
    n = obs_size
    return Transition(
        obs=rows[..., :n],
        action=rows[..., n].astype(jnp.int32),
        reward=rows[..., n + 1],
        next_obs=rows[..., n + 2 : 2 * n + 2],
        terminated=rows[..., 2 * n + 2],
    )


def init(capacity: int, obs_size: int) -> BufferState:
    """An empty buffer of ``capacity`` rows."""
    if capacity <= 0:
        raise ValueError(f"capacity must be positive, got {capacity}")
    return BufferState(
        data=jnp.zeros((capacity, row_width(obs_size)), jnp.float32),
        size=jnp.zeros((), jnp.int32),
        position=jnp.zeros((), jnp.int32),
    )


def add(state: BufferState, transition: Transition) -> BufferState:
    """Write one transition at ``position`` (in place under `jit`)."""
    capacity = state.data.shape[0]
    row = pack(transition)[None]
    data = jax.lax.dynamic_update_slice(state.data, row, (state.position, 0))
    return BufferState(
        data=data,
        size=jnp.minimum(state.size + 1, capacity),
        position=(state.position + 1) % capacity,
    )


def sample_indices(state: BufferState, key: jax.Array, batch_size: int) -> jax.Array:
    """``batch_size`` row indices uniform over the filled rows (with replacement).

    An empty buffer yields index 0 (a zero row); callers mask such updates.
    """
    return indices_for_size(key, batch_size, state.size)


def indices_for_size(key: jax.Array, batch_size: int, size) -> jax.Array:
    """`sample_indices` for a buffer holding ``size`` rows, without the buffer.

    For loops whose buffer sizes are known in advance (one add per step): they draw
    every step's indices in one vmapped call before the loop (the same bits).
    """
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(size, 1))


def sample(state: BufferState, key: jax.Array, batch_size: int, obs_size: int) -> Transition:
    """A uniform batch (with replacement) from the filled rows: Transition ``[batch_size, ...]``."""
    rows = jnp.take(state.data, sample_indices(state, key, batch_size), axis=0)
    return unpack(rows, obs_size)


def clear(state: BufferState) -> BufferState:
    """Empty the buffer (the rows stay allocated; only size and position reset)."""
    return state.replace(size=jnp.zeros_like(state.size), position=jnp.zeros_like(state.position))

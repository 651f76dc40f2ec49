"""Small MLPs (flax.linen) used by the DQN, the dynamics model and the metareasoner."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


@jax.custom_vjp
def dense(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """``x @ kernel + bias`` for ``x [..., in]``, ``kernel [in, out]``, ``bias [out]``.

    Its gradient is autodiff's up to float rounding, computed in a layout XLA's CPU
    backend runs faster (`_dense_bwd`).
    """
    return jnp.dot(x, kernel) + bias


def _dense_fwd(x, kernel, bias):
    return dense(x, kernel, bias), (x, kernel)


def _dense_bwd(residuals, grad_out):
    # Autodiff's kernel gradient is x^T g, a dot contracting the *leading* (minibatch)
    # axis of both operands; XLA:CPU does not hand that form to its fast small-matmul
    # library and falls back to a per-run loop of slow GEMMs (20-25% of a DQN or model
    # step under vmap: `python -m benchmarks.step_cost --profile`). Materialising x^T
    # first (the barrier stops XLA folding the transpose back into the dot's layout) gives
    # the library's standard [M, K] x [K, N] form (on accelerators: one small transpose
    # copy per layer).
    # Same sums, other summation order: the bits differ.
    x, kernel = residuals
    x2 = x.reshape(-1, x.shape[-1])  # [rows, in]
    g2 = grad_out.reshape(-1, grad_out.shape[-1])  # [rows, out]
    x_t = jax.lax.optimization_barrier(jnp.swapaxes(x2, 0, 1))  # [in, rows]
    return jnp.dot(grad_out, kernel.T), jnp.dot(x_t, g2), jnp.sum(g2, axis=0)


dense.defvjp(_dense_fwd, _dense_bwd)


class Dense(nn.Module):
    """`flax.linen.Dense` (same parameters, names and initialisation) computed by `dense`.

    Attributes:
      features: output width.
    """

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        # Created in nn.Dense's order with its initialisers, so the same key gives the
        # same parameters (tests/test_components.py checks it against nn.Dense).
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return dense(x, kernel, bias)


class MLP(nn.Module):
    """Dense layers with ReLU, optional LayerNorm before each ReLU, linear output.

    Attributes:
      hidden_sizes: widths of the hidden layers, e.g. ``(64, 32)``.
      output_size: width of the linear output layer.
      layer_norm: apply LayerNorm to each hidden pre-activation (the paper's model).
    """

    hidden_sizes: Sequence[int]
    output_size: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_sizes:
            x = Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return Dense(self.output_size)(x)

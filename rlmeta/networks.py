"""Small MLPs (flax.linen) used by the DQN, the dynamics model and the metareasoner."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax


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
            x = nn.Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return nn.Dense(self.output_size)(x)

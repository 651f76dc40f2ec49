"""Shared test helpers."""

from __future__ import annotations

from rlmeta.dyna import DynaConfig
from rlmeta.model import ModelConfig


def tiny_config(**overrides) -> DynaConfig:
    """A run of 3 phases of 200 steps: seconds, not hours."""
    base = dict(
        total_steps=600, phase_steps=200, epsilon_decay_begin=200, epsilon_decay_steps=200,
        max_episodes_per_phase=8, curve_eval_episodes=2, final_eval_episodes=4,
        model=ModelConfig(max_epochs=3),
    )
    return DynaConfig(**{**base, **overrides})

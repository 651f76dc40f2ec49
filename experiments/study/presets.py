"""The study presets: `preset_config` (paper, paper-literal, small, smoke; a gymnax env's
small and smoke scaled to its step limit). A preset is only a set of defaults: the CLI
(`experiments.run`) lets every field be overridden."""

from __future__ import annotations

import dataclasses

from experiments.study.config import PAPER_PRESETS, StudyConfig, check_gymnax_preset
from rlmeta.dyna import DynaConfig
from rlmeta.meta import MetaConfig
from rlmeta.model import ModelConfig


def preset_config(env: str, preset: str) -> StudyConfig:
    """The defaults of ``preset`` for ``env`` (ValueError: an unknown env, or a preset the
    env does not have)."""
    from rlmeta.envs import is_gymnax

    if is_gymnax(env):
        return _gymnax_preset_config(env, preset)
    from rlmeta.envs import make

    make(env)  # an unknown name: ValueError listing the valid ones
    if preset in PAPER_PRESETS:
        dyna = DynaConfig.paper(env, literal=preset == "paper-literal")
        return StudyConfig(env=env, preset=preset, dyna=dyna,
                           meta=MetaConfig(batch_size=10, replay_capacity=2000 * dyna.num_phases))
    if preset == "small":
        # 40k steps, 10 decisions: Acrobot starts to learn (and K matters) within this
        # budget; MountainCar does not reach the goal this early under any K.
        dyna = DynaConfig(total_steps=40_000, phase_steps=4_000, epsilon_decay_begin=4_000,
                          epsilon_decay_steps=4_000, curve_eval_episodes=5,
                          final_eval_episodes=20, model=ModelConfig(max_epochs=10))
        return StudyConfig(env=env, preset=preset, dyna=dyna, meta_episodes=96,
                           eval_runs=16, eval_batch_size=16,
                           meta=MetaConfig(batch_size=16, replay_capacity=96 * 10,
                                           epsilon_decay_begin=16, epsilon_decay_episodes=32,
                                           target_copy_episodes=16))
    dyna = DynaConfig(total_steps=600, phase_steps=200, epsilon_decay_begin=200,
                      epsilon_decay_steps=200, max_episodes_per_phase=8,
                      curve_eval_episodes=2, final_eval_episodes=4,
                      model=ModelConfig(max_epochs=2))
    return StudyConfig(env=env, preset=preset, dyna=dyna, meta_episodes=4, eval_runs=2,
                       eval_batch_size=2,
                       meta=MetaConfig(batch_size=2, replay_capacity=4 * 3,
                                       epsilon_decay_begin=1, epsilon_decay_episodes=2,
                                       updates_per_transition=2))


def _gymnax_preset_config(env: str, preset: str) -> StudyConfig:
    """A gymnax env's ``small`` or ``smoke`` preset: ours, with phases scaled to its
    episode step limit L (small: 10 phases of 8 L real steps, so a 500-step env such as
    CartPole-v1 gets our small preset's 4000-step phases; smoke: 3 phases of L steps)."""
    from rlmeta.envs import make

    check_gymnax_preset(env, preset)
    limit = int(make(env)[1].max_steps_in_episode)
    base = preset_config("acrobot", preset)
    phase = 8 * limit if preset == "small" else limit
    dyna = dataclasses.replace(base.dyna, total_steps=(10 if preset == "small" else 3) * phase,
                               phase_steps=phase, epsilon_decay_begin=phase,
                               epsilon_decay_steps=phase)
    return dataclasses.replace(base, env=env, preset=preset, dyna=dyna)

"""Pure-JAX MountainCar and Acrobot with perturbable physics (SPEC section 1), and any
fitting gymnax env as ``make("gymnax:<id>")``.

Use `make(name, preset)` for ``(env, params)``; `env.reset`/`env.step` are pure
functions of ``(key, [state, action,] params)`` that compose with `jit` and `vmap`.
"""

from rlmeta.envs.acrobot import AcrobotParams, AcrobotState
from rlmeta.envs.core import Environment, reward_for, step_autoreset
from rlmeta.envs.mountaincar import MountainCarParams, MountainCarState
from rlmeta.envs.perturb import override, perturb
from rlmeta.envs.randomisation import randomise
from rlmeta.envs.registry import env_names, is_gymnax, make, preset_names, study_presets

__all__ = [
    "AcrobotParams",
    "AcrobotState",
    "Environment",
    "MountainCarParams",
    "MountainCarState",
    "env_names",
    "is_gymnax",
    "make",
    "override",
    "perturb",
    "preset_names",
    "randomise",
    "reward_for",
    "step_autoreset",
    "study_presets",
]


def __getattr__(name):
    # The gymnax adapter imports gymnax; load it only when asked for.
    if name == "GymnaxEnv":
        from rlmeta.envs.gymnax_adapter import GymnaxEnv

        return GymnaxEnv
    raise AttributeError(name)

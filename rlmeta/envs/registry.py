"""`make(name, preset)`: the envs and the three presets of SPEC section 1.

| preset        | meaning                                                            |
|---------------|--------------------------------------------------------------------|
| `gymnasium`   | exactly Gymnasium's MountainCar-v0 / Acrobot-v1                    |
| `paper-train` | ReinforcementLearning.jl defaults: the metareasoner's training sim |
| `paper-test`  | `paper-train` with the paper's appendix perturbations              |

Any gymnax env that fits (discrete actions, a flat observation) is also a name here:
``make("gymnax:CartPole-v1")`` (`rlmeta.envs.from_gymnax`); its one preset, `default`,
is gymnax's default params. A study trains and tests on `study_presets(name)`.
"""

from __future__ import annotations

from typing import Any

from rlmeta.envs import acrobot, mountaincar
from rlmeta.envs.core import Environment
from rlmeta.envs.from_gymnax import PREFIX as GYMNAX_PREFIX

# Acrobot's paper presets approximate RL.jl's adaptive ODE solver with fixed RK4
# sub-steps. Max abs state error of one env step against 200 sub-steps (float64, 4000
# states, angles anywhere): 8 sub-steps: 1.3e-5 for |θ̇1| <= π, |θ̇2| <= 2π and 5.7e-4 for
# |θ̇1| <= 2π, |θ̇2| <= 4π (4 sub-steps: 2e-4 and 1.7e-2). tests/test_envs.py checks it.
ACROBOT_PAPER_SUBSTEPS = 8

_MOUNTAINCAR_PAPER_TRAIN = mountaincar.MountainCarParams(
    # RL.jl: -1 per step but 0 on the step that ends the episode (goal or time limit).
    goal_reward=0.0,
    timeout_reward=0.0,
)
_ACROBOT_PAPER_TRAIN = acrobot.AcrobotParams(
    init_state_range=0.05,
    num_substeps=ACROBOT_PAPER_SUBSTEPS,
    max_steps_in_episode=200,
)

PRESETS: dict[str, dict[str, Any]] = {
    "mountaincar": {
        "gymnasium": mountaincar.MountainCarParams(),
        "paper-train": _MOUNTAINCAR_PAPER_TRAIN,
        # The test goal at -1.1 lies on the left hill (SPEC 1): done when x <= -1.1, v <= 0.
        "paper-test": _MOUNTAINCAR_PAPER_TRAIN.replace(
            gravity=0.003, goal_position=-1.1, goal_side=-1.0
        ),
    },
    "acrobot": {
        "gymnasium": acrobot.AcrobotParams(),
        "paper-train": _ACROBOT_PAPER_TRAIN,
        "paper-test": _ACROBOT_PAPER_TRAIN.replace(
            gravity=12.0,
            link_length_1=1.2,
            link_mass_1=1.2,
            link_length_2=0.8,
            link_mass_2=0.8,
        ),
    },
}

ENVS: dict[str, Environment] = {"mountaincar": mountaincar.ENV, "acrobot": acrobot.ENV}


GYMNAX_PRESET = "default"


def env_names() -> list[str]:
    """The names of this package's own envs (any ``gymnax:<id>`` is valid too)."""
    return sorted(ENVS)


def is_gymnax(name: str) -> bool:
    """Whether ``name`` names a gymnax env (``"gymnax:<id>"``)."""
    return name.startswith(GYMNAX_PREFIX)


def preset_names(name: str | None = None) -> list[str]:
    """The presets of env ``name`` (our envs share the same three; a gymnax env has
    `default`)."""
    if name is None:
        return ["gymnasium", "paper-train", "paper-test"]
    if is_gymnax(name):
        return [GYMNAX_PRESET]
    _check_name(name)
    return list(PRESETS[name])


def study_presets(name: str) -> tuple[str, str]:
    """``(train preset, test preset)`` of a study on env ``name``: the paper's sims for
    our envs; gymnax's defaults (to be perturbed by params overrides) for a gymnax env."""
    if is_gymnax(name):
        return GYMNAX_PRESET, GYMNAX_PRESET
    _check_name(name)
    return "paper-train", "paper-test"


def _check_name(name: str) -> None:
    if name not in ENVS:
        raise ValueError(f"unknown env {name!r}; valid envs: {', '.join(env_names())} or "
                         f"{GYMNAX_PREFIX}<id> for a gymnax env")


def make(name: str, preset: str | None = None) -> tuple[Environment, Any]:
    """Return ``(env, params)`` for env ``name`` under ``preset``.

    ``preset`` defaults to ``paper-train`` for our envs and ``default`` for a gymnax env.

    Raises:
      ValueError: for an unknown name or preset (the message lists the valid ones), or a
        gymnax env that does not fit (the message names why).
    """
    if is_gymnax(name):
        if preset not in (None, GYMNAX_PRESET):
            raise ValueError(f"unknown preset {preset!r} for env {name!r}; valid presets: "
                             f"{GYMNAX_PRESET}")
        from rlmeta.envs.from_gymnax import from_gymnax

        return from_gymnax(name)
    _check_name(name)
    presets = PRESETS[name]
    preset = "paper-train" if preset is None else preset
    if preset not in presets:
        raise ValueError(
            f"unknown preset {preset!r} for env {name!r}; valid presets: {', '.join(presets)}"
        )
    return ENVS[name], presets[preset]

"""Any gymnax env as an rlmeta `Environment`: ``from_gymnax("CartPole-v1")``.

The reverse of `rlmeta.envs.gymnax_adapter`. A gymnax env fits when its actions are
discrete and its observation is one flat vector (the Q-network and the dynamics model
are MLPs over ``[obs_size]``); `unsupported_reason` names why any other is refused, and
does so before the env is built where the name alone tells (an env that downloads data
at construction is refused by name: nothing here may download at run time).

Semantics (gymnax 1.0): ``step`` is gymnax's ``step_env`` (no auto-reset) with
``terminated`` its natural end and ``truncated = state.time >= params.max_steps_in_episode``
(gymnax's own ``is_truncated``), so `rlmeta.envs.step_autoreset` with a key equals
gymnax's ``env.step`` with that key, up to float rounding (the two compiled programs fuse
differently; tests/test_envs_gymnax.py checks every supported env step by step). Observations
are cast to float32, and the params' ``max_steps_in_episode`` is made static, as in our envs.

Observation structure (for the model-fidelity options): the finite bounds of gymnax's
``observation_space(params)`` (a function of the params, so overrides move them), plus
what is known of a few envs by name (Acrobot-v1's (cos, sin) pairs, MountainCar-v0's left
wall). No gymnax env declares a goal test on observations, so ``known_termination`` is
refused for all of them.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from rlmeta.envs.core import Environment
from rlmeta.envs.structure import ObservationStructure

PREFIX = "gymnax:"

# Envs whose construction downloads data (refused by name, never built).
DOWNLOADS = {"MNISTBandit-bsuite": "it downloads MNIST when built"}

# What is known of some envs' observations beyond gymnax's bounds.
_KNOWN_STRUCTURE = {
    "Acrobot-v1": {"angle_pairs": ((0, 1), (2, 3))},
    "MountainCar-v0": {"inelastic_walls": ((0, 1),)},
}


def gymnax_names() -> list[str]:
    """Every env gymnax registers (supported or not), sorted."""
    import gymnax

    return sorted(gymnax.registered_envs)


def _make(name: str):
    import gymnax

    if name not in gymnax.registered_envs:
        raise ValueError(f"unknown gymnax env {name!r}; gymnax has: {', '.join(gymnax_names())}")
    if name in DOWNLOADS:
        raise ValueError(f"gymnax env {name!r} is not supported: {DOWNLOADS[name]}")
    return gymnax.make(name)


def unsupported_reason(name: str) -> str | None:
    """Why gymnax env ``name`` cannot run here (one phrase), or None if it can.

    Raises ValueError for a name gymnax does not register.
    """
    if name in DOWNLOADS:
        return DOWNLOADS[name]
    return _misfit(*_make(name))


def _misfit(env, params) -> str | None:
    """`unsupported_reason` of a built gymnax env."""
    from gymnax.environments import spaces

    action_space = env.action_space(params)
    if not isinstance(action_space, spaces.Discrete):
        return (f"its actions are continuous ({type(action_space).__name__} space); "
                "the DQN needs discrete actions")
    obs_space = env.observation_space(params)
    if not isinstance(obs_space, spaces.Box):
        return (f"its observation is a {type(obs_space).__name__} space, not a vector "
                "(a Box)")
    if len(obs_space.shape) != 1:
        return (f"its observation has shape {tuple(obs_space.shape)} (an image or a grid), "
                "not a flat vector; the Q-network and the model are MLPs")
    fields = {f.name for f in dataclasses.fields(params)}
    if "max_steps_in_episode" not in fields:
        return "its params have no max_steps_in_episode (no episode step limit)"
    return None


def supported_names() -> list[str]:
    """The gymnax envs `from_gymnax` accepts (builds each registered env once)."""
    return [n for n in gymnax_names() if unsupported_reason(n) is None]


def _structure(name: str, env, params) -> ObservationStructure:
    def bounds(p):
        space = env.observation_space(p)
        size = space.shape[0]
        low = jnp.broadcast_to(jnp.asarray(space.low, jnp.float32), (size,))
        high = jnp.broadcast_to(jnp.asarray(space.high, jnp.float32), (size,))
        # float32 max stands for "unbounded" in gymnax's spaces (CartPole's velocities).
        big = jnp.finfo(jnp.float32).max
        return (jnp.where(low <= -big, -jnp.inf, low), jnp.where(high >= big, jnp.inf, high))

    low, high = bounds(params)
    finite = bool(jnp.any(jnp.isfinite(low)) | jnp.any(jnp.isfinite(high)))
    return ObservationStructure(bounds=bounds if finite else None,
                                **_KNOWN_STRUCTURE.get(name, {}))


def _static_step_limit(params):
    """``params`` as an instance of a subclass of its class whose ``max_steps_in_episode``
    is static (not a pytree leaf), as in our envs: loops over an episode (the model-error
    rollouts, the greedy evaluation) need it as a Python int, also under `vmap`."""
    limit = int(params.max_steps_in_episode)
    values = {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
    return _static_class(type(params))(**dict(values, max_steps_in_episode=limit))


@functools.cache
def _static_class(cls):
    """The subclass of `_static_step_limit` (one per class: one pytree structure)."""
    return struct.dataclass(type(cls.__name__, (cls,), {
        "__annotations__": {"max_steps_in_episode": int},
        "max_steps_in_episode": struct.field(pytree_node=False,
                                             default=cls().max_steps_in_episode),
        "__module__": cls.__module__,
        "__doc__": f"{cls.__doc__ or cls.__name__} (max_steps_in_episode static)",
    }))


def from_gymnax(name: str) -> tuple[Environment, Any]:
    """``(env, params)`` for gymnax env ``name`` at gymnax's default params.

    ``name`` is gymnax's id (``"CartPole-v1"``), with or without the ``"gymnax:"``
    prefix; the returned env's ``name`` has the prefix. Raises ValueError, naming the
    reason, for an unknown name or an env that does not fit (`unsupported_reason`).

    One env object per name (both are immutable), as for our own envs: code that builds
    and jits per env object (a study's train and test splits) then shares one trace and
    one compiled program between calls.
    """
    return _from_gymnax(name.removeprefix(PREFIX))


@functools.lru_cache(maxsize=None)
def _from_gymnax(name: str) -> tuple[Environment, Any]:
    gx, params = _make(name)
    reason = _misfit(gx, params)
    if reason is not None:
        raise ValueError(f"gymnax env {name!r} is not supported: {reason}")
    size = int(gx.observation_space(params).shape[0])
    num_actions = int(gx.action_space(params).n)

    def reset(key, params):
        obs, state = gx.reset_env(key, params)
        return jnp.asarray(obs, jnp.float32), state

    def step(key, state, action, params):
        obs, state, reward, terminated, info = gx.step_env(key, state, action, params)
        truncated = gx.is_truncated(state, params)
        return (jnp.asarray(obs, jnp.float32), state, jnp.asarray(reward, jnp.float32),
                jnp.asarray(terminated, bool), jnp.asarray(truncated, bool), info)

    def observe(state, params):
        return jnp.asarray(gx.get_obs(state, params), jnp.float32)

    def is_terminal(state, params):
        return jnp.asarray(gx.is_terminal(state, params), bool)

    env = Environment(
        name=PREFIX + name,
        num_actions=num_actions,
        observation_size=size,
        reset=reset,
        step=step,
        observe=observe,
        is_terminal=is_terminal,
        observation_structure=_structure(name, gx, params),
    )
    return env, _static_step_limit(params)

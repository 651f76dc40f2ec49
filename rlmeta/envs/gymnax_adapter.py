"""Expose an rlmeta env as a `gymnax.environments.environment.Environment`.

So gymnax-based code (its wrappers, PureJaxRL-style loops) runs on our envs and presets
unchanged: ``GymnaxEnv(*make("acrobot", "paper-test"))``. gymnax's own `step` adds the
auto-reset and computes `truncated` from ``state.time`` and
``params.max_steps_in_episode``, which our states and params both carry.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from gymnax.environments import environment, spaces

from rlmeta.envs.core import Environment


class GymnaxEnv(environment.Environment):
    """A gymnax `Environment` backed by an rlmeta `Environment` and default params."""

    def __init__(self, env: Environment, params: Any):
        super().__init__()
        self._env = env
        self._params = params
        self.obs_shape = (env.observation_size,)

    @property
    def default_params(self):
        """The params this adapter was built with."""
        return self._params

    def step_env(self, key, state, action, params):
        """One step without auto-reset; ``info['discount']`` is 0 on termination."""
        obs, state, reward, terminated, _, info = self._env.step(key, state, action, params)
        info = dict(info, discount=1.0 - terminated.astype(jnp.float32))
        return (
            jax.lax.stop_gradient(obs),
            jax.lax.stop_gradient(state),
            reward,
            terminated,
            info,
        )

    def reset_env(self, key, params):
        """The wrapped env's ``reset``: ``(obs, state)``."""
        return self._env.reset(key, params)

    def get_obs(self, state, params=None, key=None):
        """The wrapped env's observation of ``state``."""
        return self._env.observe(state, params)

    def is_terminated(self, state, params):
        """The wrapped env's ``is_terminal(state, params)``."""
        return self._env.is_terminal(state, params)

    @property
    def name(self) -> str:
        """The wrapped env's name."""
        return self._env.name

    @property
    def num_actions(self) -> int:
        """The number of discrete actions."""
        return self._env.num_actions

    def action_space(self, params=None) -> spaces.Discrete:
        """``Discrete(num_actions)``."""
        return spaces.Discrete(self._env.num_actions)

    def observation_space(self, params=None) -> spaces.Box:
        """An unbounded float32 ``Box`` of the observation's size."""
        n = self._env.observation_size
        return spaces.Box(-jnp.inf, jnp.inf, (n,), jnp.float32)

"""`rlmeta.envs.from_gymnax`: every gymnax env that fits, step by step against gymnax
itself; every other one refused with its reason; params overrides reach the dynamics."""

from __future__ import annotations

import dataclasses

import gymnax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rlmeta.envs import make, override, step_autoreset
from rlmeta.envs.from_gymnax import DOWNLOADS, gymnax_names, supported_names, unsupported_reason

SUPPORTED = supported_names()
NUM_STEPS = 400


def test_the_classic_control_envs_are_supported():
    assert {"CartPole-v1", "Acrobot-v1", "MountainCar-v0"} <= set(SUPPORTED)


@pytest.mark.parametrize("name", SUPPORTED)
def test_step_by_step_parity_with_gymnax(name):
    """Teacher-forced: each step starts from gymnax's own state, with the same key, so
    one step's float rounding (XLA fuses the two programs differently) cannot grow. A
    step limit of at most 100 makes episodes end (the auto-reset is part of the check)."""
    env, params = make("gymnax:" + name)
    gx, gx_params = gymnax.make(name)
    limit = min(100, int(gx_params.max_steps_in_episode))
    params = override(params, {"max_steps_in_episode": limit})
    gx_params = gx_params.replace(max_steps_in_episode=limit)
    assert env.num_actions == gx.action_space(gx_params).n
    ours = jax.jit(lambda k, s, a: step_autoreset(env, k, s, a, params))
    theirs = jax.jit(lambda k, s, a: gx.step(k, s, a, gx_params))
    key = jax.random.PRNGKey(0)
    obs, state = env.reset(key, params)
    gx_obs, gx_state = gx.reset(key, gx_params)
    np.testing.assert_allclose(obs, gx_obs, rtol=1e-6, atol=1e-6)
    ends = 0
    for t in range(NUM_STEPS):
        key, k_action, k_step = jax.random.split(key, 3)
        action = jax.random.randint(k_action, (), 0, env.num_actions)
        obs, _, reward, terminated, truncated, info = ours(k_step, gx_state, action)
        gx_obs, gx_state, gx_reward, gx_terminated, gx_truncated, gx_info = theirs(
            k_step, gx_state, action)
        np.testing.assert_allclose(obs, gx_obs, rtol=1e-5, atol=1e-5, err_msg=f"step {t}")
        np.testing.assert_allclose(info["final_observation"], gx_info["final_observation"],
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(reward, gx_reward, rtol=1e-5, atol=1e-6)
        assert bool(terminated) == bool(gx_terminated) and bool(truncated) == bool(gx_truncated)
        assert obs.dtype == jnp.float32
        ends += bool(terminated) or bool(truncated)
    assert ends > 0, "no episode ended: the auto-reset went untested"


@pytest.mark.parametrize("name", [n for n in gymnax_names() if n not in SUPPORTED])
def test_every_other_env_is_refused_with_its_reason(name):
    reason = unsupported_reason(name)
    assert reason
    with pytest.raises(ValueError, match="is not supported: " + reason[:20].replace("(", r"\(")):
        make("gymnax:" + name)


def test_an_env_that_downloads_is_refused_without_being_built(monkeypatch):
    def no_make(*args, **kwargs):
        raise AssertionError("gymnax.make was called")

    monkeypatch.setattr(gymnax, "make", no_make)
    for name in DOWNLOADS:
        assert "download" in unsupported_reason(name)
        with pytest.raises(ValueError, match="download"):
            make("gymnax:" + name)


def _trajectory(env, params, num_steps=60):
    obs, state = env.reset(jax.random.PRNGKey(3), params)
    out = []
    for t in range(num_steps):
        obs, state, *_ = env.step(jax.random.PRNGKey(t), state, t % env.num_actions, params)
        out.append(obs)
    return np.stack(out)


def test_one_env_object_per_name():
    # A study's train and test splits then share one trace and compiled program
    # (experiments.study.stages caches its jitted functions per env object).
    env, params = make("gymnax:CartPole-v1")
    again, params_again = make("gymnax:CartPole-v1")
    assert again is env and params_again is params
    assert make("gymnax:Acrobot-v1")[0] is not env


def test_a_gravity_override_changes_the_trajectory():
    env, params = make("gymnax:CartPole-v1")
    heavier = override(params, ["gravity=12.0"])
    assert float(heavier.gravity) == 12.0
    base, changed = _trajectory(env, params), _trajectory(env, heavier)
    assert base[0, 0] == changed[0, 0]  # position after one step: from the old velocity only
    assert not np.allclose(base, changed)
    # Same as gymnax stepping with its own params changed the same way.
    gx, gx_params = gymnax.make("CartPole-v1")
    gx_params = gx_params.replace(gravity=12.0)
    obs, state = gx.reset_env(jax.random.PRNGKey(3), gx_params)
    for t in range(5):
        obs, state, *_ = gx.step_env(jax.random.PRNGKey(t), state, t % 2, gx_params)
        np.testing.assert_allclose(changed[t], obs, rtol=1e-5, atol=1e-6)


def test_step_limit_is_static_and_vmaps():
    env, params = make("gymnax:CartPole-v1")
    field = {f.name: f for f in dataclasses.fields(params)}["max_steps_in_episode"]
    assert field.metadata.get("pytree_node") is False
    assert type(make("gymnax:CartPole-v1")[1]) is type(params)  # one pytree structure
    short = override(params, ["max_steps_in_episode=7"])
    assert short.max_steps_in_episode == 7 and isinstance(short.max_steps_in_episode, int)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), params)
    obs, _ = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2), batch)
    assert obs.shape == (2, 4)


def test_declared_structure_bounds_follow_the_params():
    env, params = make("gymnax:CartPole-v1")
    low, high = env.observation_structure.bounds(override(params, ["x_threshold=3.0"]))
    assert float(high[0]) == 6.0 and float(low[0]) == -6.0
    assert np.isinf(high[1]) and np.isinf(high[3])
    acrobot, _ = make("gymnax:Acrobot-v1")
    assert acrobot.observation_structure.angle_pairs == ((0, 1), (2, 3))
    assert acrobot.is_terminal_observation is None


@pytest.mark.parametrize("bad,message", [
    (["foo=1"], "unknown env params field 'foo'; valid fields: force_mag"),
    (["gravity"], "is not name=value"),
    (["gravity=1", "gravity=2"], "set more than once"),
    (["gravity=inf"], "must be finite"),
    ("gravity=1", "a list of name=value"),
    (["max_steps_in_episode=0"], "'max_steps_in_episode' is a count and must be >= 1"),
    (["max_steps_in_episode=-5"], "is a count and must be >= 1, got '-5'"),
])
def test_override_refusals(bad, message):
    _, params = make("gymnax:CartPole-v1")
    with pytest.raises(ValueError, match=message):
        override(params, bad)

"""Scratch evidence for env_throughput.py: which parts of our step cost time vs gymnax?

Not part of the benchmark proper. Each experiment re-implements our step with one piece
changed (nothing in rlmeta/ is modified) and times all variants with the same rollout
program as env_throughput.py (scan of a vmapped auto-resetting step, random actions,
per-step key splitting, params as jit arguments), interleaved, best of ``--repeats``.

    python benchmarks/env_step_variants.py acrobot --batch-sizes 1 64 1024
    python benchmarks/env_step_variants.py acrobot-paper
    python benchmarks/env_step_variants.py mountaincar

Speeds are relative to the first row (our library's ``step_autoreset``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]

import gymnax  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from env_throughput import build_rollout  # noqa: E402
from rlmeta.envs import acrobot as A  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.envs import mountaincar as M  # noqa: E402
from rlmeta.envs.core import reward_for  # noqa: E402
from rlmeta.envs.gymnax_adapter import GymnaxEnv  # noqa: E402

# Scan length by batch size (about 0.1-0.3 s per timed run on 2 CPU cores).
STEPS = {1: 60_000, 64: 4_000, 1024: 300}
STEPS_SCALE = {"acrobot": 1, "acrobot-paper": 1, "mountaincar": 4}


# ---- generic pieces -------------------------------------------------------------------
def autoreset(step, reset, select="where"):
    """rlmeta.envs.core.step_autoreset, with the choice of select primitive."""

    def f(key, state, action, params):
        key_step, key_reset = jax.random.split(key)
        obs, state, reward, term, trunc, info = step(key_step, state, action, params)
        obs0, state0 = reset(key_reset, params)
        done = jnp.logical_or(term, trunc)
        sel = (lambda a, b: jnp.where(done, a, b)) if select == "where" else (
            lambda a, b: jax.lax.select(jnp.broadcast_to(done, a.shape), a, b))
        state = jax.tree.map(sel, state0, state)
        return sel(obs0, obs), state, reward, term, trunc, dict(info, final_observation=obs)

    return f


def reward_arith(terminated, truncated, params):
    """reward_for without nested selects (same values)."""
    t = terminated.astype(jnp.float32)
    u = jnp.logical_and(truncated, jnp.logical_not(terminated)).astype(jnp.float32)
    return (params.step_reward + t * (params.goal_reward - params.step_reward)
            + u * (params.timeout_reward - params.step_reward)).astype(jnp.float32)


def static_reward(params):
    """reward_for with the reward convention as Python floats (as if static fields)."""
    conv = {k: float(getattr(params, k)) for k in ("step_reward", "goal_reward",
                                                   "timeout_reward")}

    def reward(terminated, truncated, _params):
        return jnp.where(terminated, conv["goal_reward"],
                         jnp.where(truncated, conv["timeout_reward"],
                                   conv["step_reward"])).astype(jnp.float32)

    return reward


def uniform_affine(key, shape, low, high):
    """low + (high - low) * U[0, 1): jax.random.uniform without its final max clamp."""
    return low + (high - low) * jax.random.uniform(key, shape)


# ---- Acrobot --------------------------------------------------------------------------
def wrap_gymnax(x, m, big_m):
    diff = big_m - m
    go_up = x < m
    go_down = x >= big_m
    how_often = go_up * jnp.ceil((m - x) / diff) + go_down * jnp.floor((x - big_m) / diff + 1)
    return x - how_often * diff * go_down + how_often * diff * go_up


def observe_stack0(state, params=None):  # as in rlmeta/envs/acrobot.py
    return jnp.stack([jnp.cos(state.theta1), jnp.sin(state.theta1), jnp.cos(state.theta2),
                      jnp.sin(state.theta2), state.dtheta1, state.dtheta2])


def observe_array(state, params=None):  # as in gymnax
    return jnp.array([jnp.cos(state.theta1), jnp.sin(state.theta1), jnp.cos(state.theta2),
                      jnp.sin(state.theta2), state.dtheta1, state.dtheta2])


def observe_stack_last(state, params=None):
    return jnp.stack([jnp.cos(state.theta1), jnp.sin(state.theta1), jnp.cos(state.theta2),
                      jnp.sin(state.theta2), state.dtheta1, state.dtheta2], axis=-1)


def acrobot_variant(observe=observe_stack0, pack=jnp.stack, wrap=A.wrap, reward=reward_for,
                    uniform=None, select="where"):
    """Our Acrobot step_autoreset and reset, re-implemented with pieces swappable."""

    def reset(key, params):
        r = params.init_state_range
        s = (uniform(key, (4,), -r, r) if uniform
             else jax.random.uniform(key, (4,), minval=-r, maxval=r))
        st = A.AcrobotState(s[0], s[1], s[2], s[3], jnp.zeros((), jnp.int32))
        return observe(st), st

    def step(key, state, action, params):
        torque = (action - 1) * params.max_torque
        s = pack([state.theta1, state.theta2, state.dtheta1, state.dtheta2])
        s = A.integrate(s, torque, params, params.num_substeps)
        ns = A.AcrobotState(wrap(s[0], -jnp.pi, jnp.pi), wrap(s[1], -jnp.pi, jnp.pi),
                            jnp.clip(s[2], -params.max_vel_1, params.max_vel_1),
                            jnp.clip(s[3], -params.max_vel_2, params.max_vel_2),
                            state.time + 1)
        term = A.is_terminal(ns, params)
        trunc = ns.time >= params.max_steps_in_episode
        return observe(ns), ns, reward(term, trunc, params), term, trunc, {}

    return autoreset(step, reset, select), reset


def exp_acrobot(preset="gymnasium", with_gymnax=True):
    env, p = make("acrobot", preset)
    V = {"ours: env.step_autoreset": (env.step_autoreset, env.reset, p)}
    if with_gymnax:
        ge, gp = gymnax.make("Acrobot-v1")
        V["gymnax: env.step"] = (ge.step, ge.reset, gp)
        ad = GymnaxEnv(env, p)
        V["gymnax autoreset over our step (adapter)"] = (ad.step, ad.reset, p)

    def add(label, **kw):
        s, r = acrobot_variant(**kw)
        V[label] = (s, r, p)

    add("re-impl, unchanged (sanity)")
    add("wrap: gymnax arithmetic", wrap=wrap_gymnax)
    add("autoreset: lax.select", select="select")
    add("reward: arithmetic", reward=reward_arith)
    add("reward: convention as static fields", reward=static_reward(p))
    add("reset: low+(high-low)*U", uniform=uniform_affine)
    add("observe: jnp.array", observe=observe_array)
    add("observe: jnp.stack(axis=-1)", observe=observe_stack_last)
    add("observe+state pack: jnp.array", observe=observe_array, pack=jnp.array)
    add("observe: jnp.array + static reward", observe=observe_array,
        reward=static_reward(p))
    return V


def exp_acrobot_paper():
    return exp_acrobot("paper-train", with_gymnax=False)


# ---- MountainCar ----------------------------------------------------------------------
def mountaincar_variant(wall="where", terminal="side", reward=reward_for, uniform=None,
                        observe=M.observe):
    def reset(key, params):
        lo, hi = params.start_position_low, params.start_position_high
        x = uniform(key, (), lo, hi) if uniform else jax.random.uniform(
            key, (), minval=lo, maxval=hi)
        st = M.MountainCarState(x, jnp.zeros_like(x), jnp.zeros((), jnp.int32))
        return observe(st), st

    def step(key, state, action, params):
        v = (state.velocity + (action - 1) * params.force
             - jnp.cos(3.0 * state.position) * params.gravity)
        v = jnp.clip(v, -params.max_speed, params.max_speed)
        x = jnp.clip(state.position + v, params.min_position, params.max_position)
        if wall == "where":
            v = jnp.where(jnp.logical_and(x == params.min_position, v < 0),
                          jnp.zeros_like(v), v)
        else:
            v = v * (1 - (x == params.min_position) * (v < 0))
        ns = M.MountainCarState(position=x, velocity=v, time=state.time + 1)
        if terminal == "side":
            term = M.is_terminal(ns, params)
        else:  # right hill only (gymnax)
            term = jnp.logical_and(x >= params.goal_position, v >= params.goal_velocity)
        trunc = ns.time >= params.max_steps_in_episode
        r = reward(term, trunc, params) if reward else jnp.float32(-1.0)
        return observe(ns), ns, r, term, trunc, {}

    return autoreset(step, reset), reset


def exp_mountaincar():
    env, p = make("mountaincar", "gymnasium")
    ge, gp = gymnax.make("MountainCar-v0")
    V = {"ours: env.step_autoreset": (env.step_autoreset, env.reset, p),
         "gymnax: env.step": (ge.step, ge.reset, gp)}

    def add(label, **kw):
        s, r = mountaincar_variant(**kw)
        V[label] = (s, r, p)

    add("re-impl, unchanged (sanity)")
    add("wall: multiply", wall="mul")
    add("terminal: right hill only (not perturbable)", terminal="right")
    add("reward: constant -1 (not perturbable)", reward=None)
    add("reward: arithmetic", reward=reward_arith)
    add("reward: convention as static fields", reward=static_reward(p))
    add("reset: low+(high-low)*U", uniform=uniform_affine)
    add("observe: jnp.array", observe=lambda s, p=None: jnp.array([s.position, s.velocity]))
    add("static reward + wall multiply", reward=static_reward(p), wall="mul")
    return V


EXPERIMENTS = {"acrobot": exp_acrobot, "acrobot-paper": exp_acrobot_paper,
               "mountaincar": exp_mountaincar}


def time_all(variants, batch_size, steps, repeats):
    key = jax.random.key(0)
    compiled = {}
    for name, (step, reset, params) in variants.items():
        fn = build_rollout(step, reset, 3, batch_size, steps).lower(key, params).compile()
        jax.block_until_ready(fn(key, params))
        compiled[name] = (fn, params)
    best = {n: float("inf") for n in compiled}
    for _ in range(repeats):
        for n, (fn, params) in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(key, params))
            best[n] = min(best[n], time.perf_counter() - t0)
    base = batch_size * steps / next(iter(best.values()))
    for n, t in best.items():
        rate = batch_size * steps / t
        print(f"  B={batch_size:<5d} {n:50s} {rate / 1e6:7.3f}M steps/s  x{rate / base:.3f}",
              flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("experiment", choices=sorted(EXPERIMENTS))
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[1024])
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    print(f"{args.experiment} (jax {jax.__version__}, {jax.devices()[0].platform})")
    for b in args.batch_sizes:
        steps = STEPS.get(b, 300) * STEPS_SCALE[args.experiment]
        time_all(EXPERIMENTS[args.experiment](), b, steps, args.repeats)


if __name__ == "__main__":
    main()

"""Companion of `dqn_update.py`: rewrites of the double-DQN update with the same
math, timed against the library's update in one process (alternating rounds), to find
which pay. None did on the 2-core CPU (issue 13; benchmarks/README.md, "Cheaper DQN
update"), so none is in `rlmeta.dqn`; they are kept here so the result can be re-checked
on other hardware.

Variants (all: the same loss, gradient and Adam step up to float rounding, except the
last):
- ``hand_backward``: the loss gradient written out instead of autodiff, in layouts where
  every dot is in the standard ``[M, K] x [K, N]`` form XLA:CPU's small-matmul library
  takes (the layer input gradient ``g W^T`` becomes ``W g^T``; the first layer's forward
  is also computed transposed, so its ReLU mask and ``h0^T`` need no transpose of a
  [32, 64] activation);
- ``stacked_obs``: one online forward over ``[obs; next_obs]`` (64 rows), autodiff;
- ``stacked_next``: the online and target forward on ``next_obs`` as one batched forward
  over the two parameter sets stacked each step;
- ``onehot_pick``: the Q(s, a) pick as a one-hot dot instead of `take_along_axis`
  (no gather/scatter in the gradient);
- ``no_target_copy``: the target copy left out: NOT the same update, an upper bound on
  what a cheaper copy could save.

    python benchmarks/dqn_update_variants.py --lanes 8 64 --rounds 10

Writes ``benchmarks/results/dqn_update_variants.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import optax

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from rlmeta import tree  # noqa: E402
from rlmeta.buffer import Transition  # noqa: E402
from rlmeta.dqn import DQNConfig, DQNState, make_dqn  # noqa: E402
from rlmeta.networks import dense  # noqa: E402
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import dqn_update  # noqa: E402
import json_report  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
OBS, ACTIONS = dqn_update.OBS, dqn_update.ACTIONS


def _layers(params):
    p = params["params"]
    return [(p[f"Dense_{i}"]["kernel"], p[f"Dense_{i}"]["bias"]) for i in range(len(p))]


def _as_params(layers):
    return {"params": {f"Dense_{i}": {"kernel": k, "bias": b} for i, (k, b) in enumerate(layers)}}


def _forward(layers, x, linear=dense):
    for i, (kernel, bias) in enumerate(layers):
        x = linear(x, kernel, bias)
        if i < len(layers) - 1:
            x = jax.nn.relu(x)
    return x


def _plain(x, kernel, bias):
    return jnp.dot(x, kernel) + bias


def _swapped(x):
    """x^T materialised: the barrier keeps XLA from folding it into the consuming dot."""
    return jax.lax.optimization_barrier(jnp.swapaxes(x, -1, -2))


def _swap_result(x):
    """A dot's result transposed after a barrier, so the dot itself stays standard-form
    (a transposed-output dot falls off the library path: ~5x slower here)."""
    return jnp.swapaxes(jax.lax.optimization_barrier(x), -1, -2)


def _pick(q_all, action):
    return jnp.take_along_axis(q_all, action[:, None], axis=1)[:, 0]


def _onehot_pick(q_all, action):
    return jnp.sum(q_all * jax.nn.one_hot(action, q_all.shape[-1], dtype=q_all.dtype), axis=1)


def _double_q_target(config, q_next_online, q_next_target, batch):
    next_q = _pick(q_next_target, jnp.argmax(q_next_online, axis=1))
    return batch.reward + config.discount * (1.0 - batch.terminated) * next_q


def _huber(error):
    return jnp.mean(optax.huber_loss(error, delta=1.0))


def loss_stacked_obs(config):
    def loss(params, target_params, batch: Transition):
        n = batch.obs.shape[0]
        q_both = _forward(_layers(params), jnp.concatenate([batch.obs, batch.next_obs]))
        target = _double_q_target(config, q_both[n:],
                                  _forward(_layers(target_params), batch.next_obs, _plain), batch)
        return _huber(_pick(q_both[:n], batch.action) - jax.lax.stop_gradient(target))
    return loss


def loss_stacked_next(config, pick=_pick):
    def loss(params, target_params, batch: Transition):
        online, target_net = _layers(jax.lax.stop_gradient(params)), _layers(target_params)
        (k0o, b0o), (k0t, b0t) = online[0], target_net[0]
        width = k0o.shape[1]  # first layer: one dot against both kernels side by side
        h = jnp.dot(batch.next_obs, jnp.concatenate([k0o, k0t], 1)) + jnp.concatenate([b0o, b0t])
        h = jax.nn.relu(jnp.stack([h[:, :width], h[:, width:]]))  # [2, B, width]
        for i in range(1, len(online)):
            kernel = jnp.stack([online[i][0], target_net[i][0]])
            bias = jnp.stack([online[i][1], target_net[i][1]])
            h = jnp.einsum("gni,gio->gno", h, kernel) + bias[:, None, :]
            if i < len(online) - 1:
                h = jax.nn.relu(h)
        target = _double_q_target(config, h[0], h[1], batch)
        q = pick(_forward(_layers(params), batch.obs), batch.action)
        return _huber(q - jax.lax.stop_gradient(target))
    return loss


def loss_plain(config, pick=_pick):
    def loss(params, target_params, batch: Transition):
        target = _double_q_target(config, _forward(_layers(params), batch.next_obs, _plain),
                                  _forward(_layers(target_params), batch.next_obs, _plain), batch)
        q = pick(_forward(_layers(params), batch.obs), batch.action)
        return _huber(q - jax.lax.stop_gradient(target))
    return loss


def hand_loss_and_grad(config):
    """``value_and_grad`` of the Huber double-DQN loss, backward pass written out (at least
    one hidden layer)."""
    def loss_and_grad(params, target_params, batch: Transition):
        chex.assert_rank(batch.obs, 2)
        layers = _layers(params)
        target = _double_q_target(config, _forward(layers, batch.next_obs, _plain),
                                  _forward(_layers(target_params), batch.next_obs, _plain), batch)
        obs = batch.obs
        kernel0, bias0 = layers[0]
        z0_t = jnp.dot(_swapped(kernel0), _swapped(obs)) + bias0[:, None]  # [H0, B]
        z = jnp.dot(obs, kernel0) + bias0
        inputs, pre = [obs], [z]
        for kernel, bias in layers[1:]:
            inputs.append(jax.nn.relu(z))
            z = jnp.dot(inputs[-1], kernel) + bias
            pre.append(z)
        onehot = jax.nn.one_hot(batch.action, z.shape[-1], dtype=z.dtype)
        error = jnp.sum(z * onehot, axis=1) - target
        g = onehot * (jnp.clip(error, -1.0, 1.0) / error.shape[0])[:, None]
        grads = [None] * len(layers)
        last = len(layers) - 1
        for i in range(last, 0, -1):
            kernel = layers[i][0]
            if i == last:
                d_kernel = _swap_result(jnp.dot(_swapped(g), inputs[i]))
            elif i == 1:
                d_kernel = jnp.dot(jax.nn.relu(z0_t), g)
            else:
                d_kernel = jnp.dot(_swapped(inputs[i]), g)
            grads[i] = (d_kernel, jnp.sum(g, axis=0))
            if i > 1:
                g = jnp.where(pre[i - 1] > 0, jnp.dot(g, kernel.T), 0.0)
            else:
                g_t = jnp.where(z0_t > 0, jnp.dot(kernel, _swapped(g)), 0.0)
        grads[0] = (_swap_result(jnp.dot(g_t, obs)), jnp.sum(g_t, axis=1))
        return _huber(error), _as_params(grads)
    return loss_and_grad


def make_update(config, loss_and_grad, target_copy=True):
    optimizer = optax.adam(config.learning_rate)

    def update(state: DQNState, batch: Transition, active=True):
        value, grads = loss_and_grad(state.params, state.target_params, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        num_updates = state.num_updates + 1
        target_params = state.target_params
        if target_copy:
            target_params = tree.select(num_updates % config.target_update_period == 0,
                                        params, target_params)
        new = DQNState(params, target_params, opt_state, num_updates)
        active = jnp.asarray(active)
        return tree.select(active, new, state), jnp.where(active, value, 0.0)

    return update


def variants(config: DQNConfig) -> dict:
    vg = jax.value_and_grad
    return {
        "library": make_dqn(config, OBS, ACTIONS).update,
        "hand_backward": make_update(config, hand_loss_and_grad(config)),
        "stacked_obs": make_update(config, vg(loss_stacked_obs(config))),
        "stacked_next": make_update(config, vg(loss_stacked_next(config))),
        "onehot_pick": make_update(config, vg(loss_plain(config, _onehot_pick))),
        "no_target_copy": make_update(config, vg(loss_plain(config)), target_copy=False),
    }


def check_gradients(config: DQNConfig) -> float:
    """Largest relative gradient difference of the hand-written backward vs autodiff."""
    dqn = make_dqn(config, OBS, ACTIONS)
    keys = jax.random.split(jax.random.PRNGKey(3), 7)
    params, target = dqn.init(keys[0]).params, dqn.init(keys[1]).params
    batch = Transition(
        obs=3 * jax.random.normal(keys[2], (32, OBS)),
        action=jax.random.randint(keys[3], (32,), 0, ACTIONS),
        reward=3 * jax.random.normal(keys[4], (32,)),
        next_obs=3 * jax.random.normal(keys[5], (32, OBS)),
        terminated=(jax.random.uniform(keys[6], (32,)) < 0.3).astype(jnp.float32))
    _, want = jax.value_and_grad(dqn.loss)(params, target, batch)
    _, got = jax.jit(hand_loss_and_grad(config))(params, target, batch)
    return dqn_update.max_relative_difference(got, want)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--lanes", type=int, nargs="+", default=[8, 64])
    ap.add_argument("--steps", type=int, default=None,
                    help="updates per timed call (default: 400 at B <= 16, else 150)")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--only", nargs="+", default=None, help="variant names (library always)")
    ap.add_argument("--out", type=Path,
                    default=REPO / "benchmarks" / "results" / "dqn_update_variants.json")
    args = ap.parse_args(argv)
    config = DQNConfig()
    grad_diff = check_gradients(config)
    print(f"hand_backward vs autodiff: max relative gradient difference {grad_diff:.1e}")
    chosen = variants(config)
    if args.only:
        chosen = {k: v for k, v in chosen.items() if k == "library" or k in args.only}
    records = []
    for lanes in args.lanes:
        steps = args.steps or (400 if lanes <= 16 else 150)
        records.append(dqn_update.measure(chosen, lanes, steps, args.rounds))
        dqn_update.print_record(records[-1])
    return json_report.write(
        args.out, "dqn_update_variants", args, jax_version=jax.__version__,
        device=str(jax.devices()[0]), xla_flags=os.environ.get("XLA_FLAGS", ""),
        load_average=os.getloadavg(), hand_backward_max_rel_grad_diff=grad_diff,
        results=records)


if __name__ == "__main__":
    main()

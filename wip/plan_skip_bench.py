"""One batched-K plan of B runs after one phase: all K = 0, and mixed; this checkout's rlmeta."""
import sys, time, jax, jax.numpy as jnp, numpy as np
import rlmeta
from rlmeta.dyna import DynaConfig, make_dyna
from rlmeta.envs import make
env, params = make("acrobot", "paper-train")
cfg = DynaConfig.paper("acrobot", total_steps=20000, phase_steps=10000, curve_eval_episodes=0)
d = make_dyna(env, cfg)
B = 8
keys = jax.random.split(jax.random.PRNGKey(0), B)
state = jax.jit(jax.vmap(d.init, (0, None)))(keys, params)
state, _ = jax.block_until_ready(jax.jit(jax.vmap(d.phase))(state))
plan = jax.jit(jax.vmap(d.plan))
t = time.perf_counter(); c = plan.lower(state, jnp.zeros(B, jnp.int32)).compile(); ct = time.perf_counter() - t
out = {}
for name, k in (("all0", np.zeros(B, np.int32)), ("mixed", np.array([0, 16] * (B // 2), np.int32))):
    k = jnp.asarray(k)
    r = jax.block_until_ready(c(state, k))
    ts = []
    for _ in range(3):
        t0 = time.perf_counter(); r = jax.block_until_ready(c(state, k)); ts.append(time.perf_counter() - t0)
    out[name] = (min(ts), r)
    print(sys.argv[1], rlmeta.__file__.split('/')[2], name, "best s", round(min(ts), 3), "compile", round(ct, 1), flush=True)
np.save(f"/tmp/plan_skip_{sys.argv[1]}.npy", np.asarray(jax.tree.leaves(out["mixed"][1][0].agent.params)[0]))

"""Model training under vmap on synthetic buffers: plain vmap, pure compaction, hybrid.

A quicker companion of `model_training.py` (no Dyna phases to fill the buffers): B
buffers of ``--capacity`` rows holding ``--size`` transitions of a smooth synthetic
MountainCar-sized system (obs 2, actions 3), one start model per run, then
``jit(vmap(model.train))`` with (a) the plain vmap (`CompactionConfig(enabled=False)`), (b) the
compacting rule with 4 lanes always (`full_width_above=1.0`) and (c) the default rule
(whole-batch epochs while more than 3/4 of the runs train, 4-lane chunks after), each
compiled apart, then timed ``--repeats`` times interleaved in one process (each call
ended with `block_until_ready`; best reported).

    python benchmarks/model_training_synthetic.py                       # B = 16, D = 140k, ~4 min
    python benchmarks/model_training_synthetic.py --batch 32 --max-epochs 2

Writes ``benchmarks/results/model_training_synthetic.json`` (``--out``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from rlmeta import buffer as replay  # noqa: E402
from rlmeta.compaction import CompactionConfig  # noqa: E402
from rlmeta.model import ModelConfig, make_model  # noqa: E402
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import json_report  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
VARIANTS = {"plain vmap": CompactionConfig(enabled=False),
            "compact, 4 lanes always": CompactionConfig(lanes=4, full_width_above=1.0),
            "default (wide, then 4-lane chunks)": CompactionConfig()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--size", type=int, default=140_000, help="transitions per buffer")
    ap.add_argument("--capacity", type=int, default=150_000)
    ap.add_argument("--max-epochs", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", type=Path,
                    default=REPO / "benchmarks" / "results" / "model_training_synthetic.json")
    args = ap.parse_args(argv)
    if min(args.batch, args.size, args.max_epochs, args.repeats) < 1 or args.size > args.capacity:
        ap.error("need positive --batch/--size/--max-epochs/--repeats and --size <= --capacity")
    b, cap, obs_size, actions = args.batch, args.capacity, 2, 3
    key = jax.random.PRNGKey(0)
    obs = jax.random.normal(key, (b, cap, obs_size))
    act = jax.random.randint(key, (b, cap), 0, actions)
    nxt = obs + 0.1 * jnp.sin(obs) + 0.05 * (act[..., None] - 1)
    rows = jnp.concatenate([obs, act[..., None].astype(jnp.float32), -jnp.ones((b, cap, 1)),
                            nxt, (obs[..., :1] > 1.5).astype(jnp.float32)], -1)
    buf = replay.BufferState(data=rows, size=jnp.full((b,), args.size, jnp.int32),
                             position=jnp.zeros((b,), jnp.int32))
    keys = jax.random.split(jax.random.PRNGKey(1), b)
    compiled, records = {}, {}
    for name, compaction in VARIANTS.items():
        config = ModelConfig(max_epochs=args.max_epochs, compaction=compaction)
        model = make_model(config, obs_size, actions)
        state = jax.vmap(model.init)(keys)
        t0 = time.perf_counter()
        compiled[name] = jax.jit(jax.vmap(model.train)).lower(state, buf, keys).compile()
        epochs = np.asarray(jax.block_until_ready(compiled[name](state, buf, keys))[1].epochs)
        records[name] = {"compile_and_first_call_s": time.perf_counter() - t0,
                         "epochs_kept": epochs.tolist(),
                         "run_epochs_needed": int(np.minimum(epochs + 1, args.max_epochs).sum()),
                         "run_s": []}
    for _ in range(args.repeats):
        for name, fn in compiled.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(state, buf, keys))
            records[name]["run_s"].append(time.perf_counter() - t0)
    for name, rec in records.items():
        rec["best_s"] = min(rec["run_s"])
        print(f"{name:36s} {rec['best_s']:7.2f} s  (compile + first call "
              f"{rec['compile_and_first_call_s']:.1f} s; epochs kept {rec['epochs_kept']})",
              flush=True)
    return json_report.write(args.out, "model_training_synthetic", args,
                             jax_version=jax.__version__, device=str(jax.devices()[0]),
                             results=records)


if __name__ == "__main__":
    main()

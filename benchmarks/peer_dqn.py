"""The peer a user would otherwise pick: PureJaxRL's DQN with the paper's network.

Runs the peer's own benchmark (``--bench``, default ``../shared/peers/purejaxrl/bench.py``
next to this checkout; it times ``jit(vmap(make_train))`` over seeds on gymnax
MountainCar-v0, compile apart) as a user would on this machine: ``--processes``
processes at once (default one per core), ``--seeds`` seeds each, one XLA device each,
all waiting at a barrier after compiling so their timed runs overlap. The peer needs its
own environment (an older gymnax): ``--python`` is that environment's interpreter (its
set-up is in the peer's README). Reports each process's result and the aggregate env
steps/s (the sum of the processes' rates). Compare with rlmeta's K = 0 phase
(`benchmarks.inner_loop`) timed in the same window: the peer is DQN only (no model, no
evaluation).

    python -m benchmarks.peer_dqn --python /work/.venv-pj/bin/python     # ~4 min
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from pathlib import Path

from benchmarks import harness

DEFAULT_BENCH = Path(__file__).resolve().parents[2] / "shared" / "peers" / "purejaxrl" / "bench.py"


def main(argv=None) -> dict:
    """Run the peer's benchmark in ``--processes`` processes and write the JSON report;
    returns the report."""
    ap = harness.parser(__doc__, "peer_dqn")
    ap.add_argument("--python", required=True, help="interpreter of the peer's environment")
    ap.add_argument("--bench", type=Path, default=DEFAULT_BENCH, help="the peer's bench.py")
    ap.add_argument("--seeds", type=int, default=32, help="seeds per process")
    ap.add_argument("--processes", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    harness.require_positive(ap, args, "seeds", "processes")
    if not args.bench.is_file():
        ap.error(f"--bench {args.bench} is not a file")
    with tempfile.TemporaryDirectory() as tmp:
        barrier = os.path.join(tmp, "barrier")
        os.makedirs(barrier)
        outs = [os.path.join(tmp, f"peer{i}.json") for i in range(args.processes)]
        procs = [subprocess.Popen([args.python, str(args.bench), "--seeds", str(args.seeds),
                                   "--seed", str(i), "--barrier", f"{barrier}:{args.processes}",
                                   "--out", out]) for i, out in enumerate(outs)]
        codes = [p.wait() for p in procs]
        if any(codes):
            raise SystemExit(f"the peer's benchmark failed (exit codes {codes})")
        runs = [json.load(open(out)) for out in outs]
    rates = [r["results"][0]["steps_per_s"][0] for r in runs]
    print(f"{args.processes} processes x {args.seeds} seeds: "
          f"{' + '.join(f'{x / 1e3:.1f}k' for x in rates)} = {sum(rates) / 1e3:.1f}k env steps/s")
    return harness.write(args.out, "peer_dqn", args, aggregate_env_steps_per_sec=sum(rates),
                         per_process_env_steps_per_sec=rates, processes=runs)


if __name__ == "__main__":
    main()

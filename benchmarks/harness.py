"""The one harness every benchmark uses: timing, environment facts, the JSON report.

Nothing here imports jax at module level, so a script can import this module, call
`host_devices` (which sets ``XLA_FLAGS``) and only then start jax. Timing:

- `compile_timed`: ``lower().compile()`` of a jitted function, timed apart from any run.
- `time_calls` / `time_interleaved`: warm-up call(s), then every repeat's wall time, each
  call ended with ``block_until_ready``; `summary` gives best and median.
- `write`: the JSON report, ``{benchmark, timestamp, args, environment, **fields}``, with
  the device, CPU count, library versions and the git commit of the ``rlmeta`` package
  that ran (and whether its tree was dirty).
- `op_profile`: an op-level `jax.profiler` trace of one call, summarised per loop step.

Every script's ``--out`` defaults to ``benchmarks/results/<benchmark>.json`` (`parser`).
"""

from __future__ import annotations

import argparse
import collections
import datetime
import gzip
import importlib.metadata
import json
import math
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Sequence

RESULTS = Path(__file__).resolve().parent / "results"
SCRATCH = Path(tempfile.gettempdir()) / "rlmeta-benchmarks"  # smoke runs write here
VERSIONED = ("jax", "jaxlib", "flax", "optax", "gymnax", "numpy")


# ---------------------------------------------------------------------------------------
# command line


def host_devices(argv: Sequence[str] | None = None, default: int | None = None) -> None:
    """Ask XLA for ``--devices N`` CPU devices (from ``argv``, default ``sys.argv``), else
    ``default`` (None: one per core). Call before jax starts its backend; a no-op where
    ``XLA_FLAGS`` already sets a device count."""
    argv = list(sys.argv[1:] if argv is None else argv)
    count = default
    if "--devices" in argv:
        count = int(argv[argv.index("--devices") + 1])
    from rlmeta.parallel import host_device_flag  # imports jax, starts no backend

    host_device_flag(count)


def parser(doc: str, benchmark: str, repeats: int | None = None,
           prog: str | None = None) -> argparse.ArgumentParser:
    """An argument parser with the options every benchmark shares: ``--out`` (default
    ``results/<benchmark>.json``) and, given a default, ``--repeats``. Its description is
    the first paragraph of ``doc``; the rest of ``doc`` is the epilog."""
    head, _, rest = doc.strip().partition("\n\n")
    ap = argparse.ArgumentParser(prog=prog or f"python -m benchmarks.{benchmark}",
                                 description=head, epilog=rest, formatter_class=_Formatter)
    ap.add_argument("--out", type=Path, default=RESULTS / f"{benchmark}.json",
                    help="JSON report path")
    if repeats is not None:
        ap.add_argument("--repeats", type=int, default=repeats, help="timed calls")
    return ap


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    pass


def require_positive(ap: argparse.ArgumentParser, args, *names: str) -> None:
    """Exit with a usage error unless every option in ``names`` is >= 1 (lists: each)."""
    for name in names:
        value = getattr(args, name)
        if min(value if isinstance(value, (list, tuple)) else [value]) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")


# ---------------------------------------------------------------------------------------
# timing


def now() -> float:
    """A monotonic clock in seconds (`time.perf_counter`)."""
    return time.perf_counter()


def timed(fn: Callable, *args) -> tuple[float, Any]:
    """``(seconds, result)`` of ``fn(*args)``, ended with ``block_until_ready``."""
    import jax

    t0 = now()
    out = jax.block_until_ready(fn(*args))
    return now() - t0, out


def compile_timed(jitted, *args) -> tuple[float, Any]:
    """``(seconds, compiled)`` of ``jitted.lower(*args).compile()``."""
    t0 = now()
    compiled = jitted.lower(*args).compile()
    return now() - t0, compiled


def summary(seconds: Sequence[float]) -> dict:
    """``{"seconds": every repeat, "best_s", "median_s"}``."""
    seconds = [float(t) for t in seconds]
    return {"seconds": seconds, "best_s": min(seconds), "median_s": statistics.median(seconds)}


def time_calls(fn: Callable, args: Sequence, repeats: int, warmup: int = 1) -> dict:
    """`summary` of ``repeats`` timed calls ``fn(*args)`` after ``warmup`` untimed ones,
    with the last call's result under ``"result"``."""
    out = None
    for _ in range(warmup):
        _, out = timed(fn, *args)
    seconds = []
    for _ in range(repeats):
        dt, out = timed(fn, *args)
        seconds.append(dt)
    return {**summary(seconds), "result": out}


def time_interleaved(calls: dict[str, tuple[Callable, Sequence]], repeats: int,
                     warmup: int = 1) -> dict[str, dict]:
    """Like `time_calls` for several functions, timed in interleaved rounds (A B C A B C
    ...) so that machine noise hits all alike: ``{name: summary + "result"}``."""
    results = {name: None for name in calls}
    seconds: dict[str, list] = {name: [] for name in calls}
    for i in range(warmup + repeats):
        for name, (fn, args) in calls.items():
            dt, results[name] = timed(fn, *args)
            if i >= warmup:
                seconds[name].append(dt)
    return {name: {**summary(seconds[name]), "result": results[name]} for name in calls}


# ---------------------------------------------------------------------------------------
# memory, trees, printing


def maxrss_mb() -> float:
    """Peak resident set size of this process so far, in MiB."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2**20 if sys.platform == "darwin" else rss / 1024.0  # bytes / KiB


def copy_tree(tree):
    """A copy of every array of ``tree``, so a donated or timed call leaves the original intact."""
    import jax

    return jax.tree.map(lambda x: x.copy(), tree)


def tree_bytes(tree) -> int:
    """The bytes of every array of ``tree``."""
    import jax

    return int(sum(x.nbytes for x in jax.tree.leaves(tree)))


def fmt_rate(x: float | None) -> str:
    """``12.3k`` / ``1.23M`` style rate (``-`` for None or non-finite)."""
    if x is None or not math.isfinite(x):
        return "-"
    if x >= 1e6:
        return f"{x / 1e6:.2f}M"
    if x >= 1e3:
        return f"{x / 1e3:.1f}k"
    return f"{x:.0f}"


# ---------------------------------------------------------------------------------------
# environment facts and the report


def _version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_output(path: Path, *cmd: str) -> str | None:
    """``git cmd...`` run in ``path``: its stripped stdout, or None if git fails."""
    try:
        return subprocess.run(["git", *cmd], cwd=path, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def rlmeta_source() -> dict:
    """Where the ``rlmeta`` that ran lives, its git commit and whether that tree is dirty
    (``None`` outside a git checkout, e.g. an installed wheel)."""
    import rlmeta

    path = Path(rlmeta.__file__).resolve().parent
    status = git_output(path, "status", "--porcelain", "--", ".")
    return {"rlmeta_path": str(path), "rlmeta_commit": git_output(path, "rev-parse", "HEAD"),
            "rlmeta_dirty": None if status is None else bool(status)}


def environment() -> dict:
    """Device, host, library versions and the rlmeta commit of this process."""
    import jax

    device = jax.devices()[0]
    try:
        load = list(os.getloadavg())
    except OSError:  # pragma: no cover
        load = None
    return {
        "platform": device.platform,
        "device_kind": device.device_kind,
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "load_average": load,
        "machine": platform.machine(),
        "python": platform.python_version(),
        "versions": {name: _version(name) for name in VERSIONED},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        **rlmeta_source(),
    }


def _jsonable(value):
    if isinstance(value, Path):
        return str(value)
    return value


def write(out: Path, benchmark: str, args, **fields) -> dict:
    """Write ``{benchmark, timestamp, args, environment, peak_rss_mb, **fields}`` to
    ``out`` as JSON and return it. ``args`` is the argparse namespace (or a dict)."""
    args = vars(args) if not isinstance(args, dict) else args
    report = {
        "benchmark": benchmark,
        "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(),
        "args": {k: _jsonable(v) for k, v in args.items()},
        "environment": environment(),
        "peak_rss_mb": maxrss_mb(),
        **fields,
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=_jsonable) + "\n")
    print(f"wrote {out}")
    return report


def describe() -> str:
    """One line on what runs: jax version, device, CPU count, rlmeta commit."""
    import jax

    device = jax.devices()[0]
    src = rlmeta_source()
    commit = (src["rlmeta_commit"] or "?")[:10] + ("+dirty" if src["rlmeta_dirty"] else "")
    return (f"jax {jax.__version__} on {device.platform} ({device.device_kind}) x "
            f"{jax.device_count()}, {os.cpu_count()} CPUs; rlmeta {commit} "
            f"({src['rlmeta_path']})")


# ---------------------------------------------------------------------------------------
# op-level profile (jax.profiler)

_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (\S+) ")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


def _instructions(hlo_text: str) -> dict:
    """``{instruction name: (result shape, JAX op_name metadata)}`` of an HLO module."""
    found = {}
    for line in hlo_text.splitlines():
        m = _INSTRUCTION.match(line)
        if m:
            op = _OP_NAME.search(line)
            found[m.group(1)] = (m.group(2), op.group(1) if op else "")
    return found


def _category(name: str) -> str:
    base = re.sub(r"\.\d+$", "", name)
    if base in ("ynn_fusion", "dot", "copy", "sort", "gather", "scatter"):
        return base
    return "other fusion" if "fusion" in base else "other"


def op_profile(compiled, args: Sequence, steps: int, top: int) -> dict:
    """Trace one call of ``compiled(*args)`` and summarise its XLA ops per loop step.

    Every trace event named after an instruction of the compiled program is one executed
    XLA op (thunk); loops and calls are left out (their events span their bodies' ops).
    Tracing adds per-op overhead: read the split, not the absolute traced times.
    """
    import jax

    instructions = _instructions(compiled.as_text())
    with tempfile.TemporaryDirectory() as trace_dir:
        jax.profiler.start_trace(trace_dir)
        jax.block_until_ready(compiled(*args))
        jax.profiler.stop_trace()
        traces = sorted(Path(trace_dir).rglob("*.trace.json.gz"))
        if not traces:
            raise RuntimeError(f"jax.profiler wrote no trace under {trace_dir}")
        events = json.load(gzip.open(traces[-1]))["traceEvents"]
    time_us, count = collections.Counter(), collections.Counter()
    for e in events:
        if (e.get("ph") == "X" and e.get("name") in instructions
                and not re.match(r"(while|conditional|call)(\.\d+)?$", e["name"])):
            time_us[e["name"]] += e["dur"]
            count[e["name"]] += 1
    categories = collections.defaultdict(lambda: {"us_per_step": 0.0, "ops_per_step": 0.0})
    for name, t in time_us.items():
        c = categories[_category(name)]
        c["us_per_step"] += t / steps
        c["ops_per_step"] += count[name] / steps
    for c in categories.values():
        c["us_per_op"] = c["us_per_step"] / max(c["ops_per_step"], 1e-9)
    ranked = sorted(categories.items(), key=lambda kv: -kv[1]["us_per_step"])
    return {
        "traced_us_per_step": sum(time_us.values()) / steps,
        "ops_per_step": sum(count.values()) / steps,
        "categories": dict(ranked),
        "top_ops": [{"op": name, "us_per_step": t / steps, "calls_per_step": count[name] / steps,
                     "shape": instructions[name][0], "jax_op": instructions[name][1]}
                    for name, t in time_us.most_common(top)],
    }


def print_profile(rec: dict, top: int = 8) -> None:
    """Print an `op_profile` summary: ops and traced time per step, categories, top ops."""
    print(f"  {rec['ops_per_step']:.0f} ops per step, traced {rec['traced_us_per_step']:.0f} us")
    for cat, c in rec["categories"].items():
        print(f"  {cat:14s} {c['us_per_step']:8.1f} us/step {c['ops_per_step']:7.1f} ops "
              f"{c['us_per_op']:7.2f} us/op")
    for op in rec["top_ops"][:top]:
        print(f"    {op['us_per_step']:7.1f} us  {op['op']:26s} {op['shape']:24s} "
              f"{op['jax_op'][-60:]}")


# ---------------------------------------------------------------------------------------
# the Dyna program training runs (public rlmeta API only)


def decision(dyna) -> Callable:
    """One decision's work, ``(state, k) -> (state, (PhaseStats, PlanStats))``: a phase,
    then the planning with K that follows it (what `experiments` runs per decision)."""
    def fn(state, k):
        state, stats = dyna.phase(state)
        state, plans = dyna.plan(state, k)
        return state, (stats, plans)
    return fn

"""The README's performance table, rerun: each of its benchmarks, one after the other.

Runs, each in its own subprocess and with the arguments the README's rows come from (the
commands in ``benchmarks/README.md``), then prints the table in the README's format from
the benchmarks' own JSON reports, and a line naming the commit, the date and the CPU:

    whole_run       --env mountaincar --batch 64 --k 16            ~12 min (rows 1, 2)
    inner_loop      --batch-sizes 32 64 --phases 1 --breakdown --breakdown-batch 32
                                                                   ~10 min (rows 3, 4: B = 64)
    peer_dqn        --python <the peer's venv>                     ~4 min  (row 5)
    step_cost       (B = 1 .. 32)                                  ~2 min  (row 6: B = 8-32)
    env_throughput  (B = 1, 64, 1024, all presets)                 ~2 min  (row 7)

About 30 min on the project's 2-core VM; run it on a quiet machine. The reports go to
``--out`` (default a scratch directory under the temp dir), with ``readme_table.json``
beside them (what ran, the commit, the CPU model); ``--write-results`` writes them to
``benchmarks/results/`` instead, the files the benchmarks README's tables come from.

    python -m benchmarks.readme_table                      # the whole table, ~30 min
    python -m benchmarks.readme_table --quick              # smoke check of the path, ~4 min
    python -m benchmarks.readme_table --from benchmarks/results   # format only, no runs

The peer (``peer_dqn``, PureJaxRL's DQN) runs in its own venv, set up as
``../shared/peers/purejaxrl/README.md`` says; ``--peer-python`` names its interpreter,
else ``<checkout>/../.venv-pj/bin/python`` (where ``benchmarks/README.md`` has it) or
``../shared/peers/purejaxrl/.venv-pj/bin/python``. Where there is none, its row says
"not measured" and the other rows run. A benchmark that fails is marked the same way
(and the command exits 1). ``--quick`` runs every benchmark at its smallest settings:
the table then says it is a quick run, not figures for the README.
"""

from __future__ import annotations

import datetime
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import harness

REPO = Path(__file__).resolve().parents[1]
PEER_DIR = REPO.parent / "shared" / "peers" / "purejaxrl"
PEER_PYTHONS = (REPO.parent / ".venv-pj" / "bin" / "python",
                PEER_DIR / ".venv-pj" / "bin" / "python")
MANIFEST = "readme_table.json"
ENV_NAMES = {"mountaincar": "MountainCar", "acrobot": "Acrobot"}
ENVS = ("mountaincar", "acrobot")

# The benchmarks of the table, in its order, with the arguments of the README's rows and
# their smallest (--quick) settings. peer_dqn's --python is added at run time.
BENCHMARKS = {
    "whole_run": {"full": ["--env", "mountaincar", "--batch", "64", "--k", "16"],
                  "quick": ["--env", "mountaincar", "--batch", "2", "--k", "16",
                            "--phases", "2"],
                  "minutes": 12},
    "inner_loop": {"full": ["--batch-sizes", "32", "64", "--phases", "1", "--breakdown",
                            "--breakdown-batch", "32"],
                   "quick": ["--quick", "--batch-sizes", "4"],
                   "minutes": 10},
    "peer_dqn": {"full": [], "quick": ["--seeds", "1", "--processes", "1"], "minutes": 4},
    "step_cost": {"full": [], "quick": ["--lanes", "8", "32", "--steps", "50",
                                        "--repeats", "2"],
                  "minutes": 2},
    "env_throughput": {"full": [], "quick": ["--presets", "gymnasium", "--repeats", "1",
                                             "--steps", "200"],
                       "minutes": 2},
}

# Row labels as the README words them, for rows with no report (not measured).
LABELS = {
    "whole_run": ["`whole_run`: a whole paper MountainCar run (15 phases, K = 16, B = 64, "
                  "both cores)",
                  "its phase 2 (D = 10-20k) / its last phase (D = 140-150k)"],
    "inner_loop": ["`inner_loop`: phase 2, MountainCar, B = 64, K = 0 / K = 16",
                   "`inner_loop`: phase 2, Acrobot, B = 64, K = 0 / K = 16"],
    "peer_dqn": ["`peer_dqn`: PureJaxRL's DQN, paper network, one 32-seed process per core "
                 "(DQN only: no model, no evaluation)"],
    "step_cost": ["`step_cost`: one DQN update / one model Adam step per run, B = 8-32"],
    "env_throughput": ["`env_throughput`: ours / gymnax, B = 1 / 64 / 1024"],
}


class ReportError(Exception):
    """A report is missing or lacks what its row needs (one line)."""


# ---------------------------------------------------------------------------------------
# the rows, from the reports


def _cores(devices: int, cpus: int | None) -> str:
    if devices == cpus:
        return "both cores" if devices == 2 else ("one core" if devices == 1
                                                  else f"all {devices} cores")
    return f"{devices} devices"


def _thousands(x: int) -> str:
    return f"{x / 1000:g}"


def rows_whole_run(r: dict) -> list[tuple[str, str]]:
    """README rows from a whole_run report: the whole run's seconds and rate, then its
    phase 2's and its last phase's rates."""
    args, calls = r["args"], r["calls"]
    if len(calls) < 2:
        raise ReportError(f"whole_run report has {len(calls)} decision(s); its rows need 2+")
    env = ENV_NAMES[args["env"]]
    where = f"K = {args['k']}, B = {args['batch']}, " + _cores(
        r["devices"], r["environment"].get("cpu_count"))
    if args.get("phases") is None:
        what = f"a whole paper {env} run ({len(calls)} phases, {where})"
    else:
        what = f"the first {len(calls)} phases of a paper {env} run ({where})"

    def d_range(i):  # D before and after decision i (buffer_size: after it)
        return calls[i - 1]["buffer_size"], calls[i]["buffer_size"]

    (a2, b2), (al, bl) = d_range(1), d_range(len(calls) - 1)
    return [
        (f"`whole_run`: {what}",
         f"{r['total_s']:.0f} s, {harness.fmt_rate(r['real_env_steps_per_sec'])} "
         f"real env steps/s"),
        (f"its phase 2 (D = {_thousands(a2)}-{_thousands(b2)}k) / its last phase "
         f"(D = {_thousands(al)}-{_thousands(bl)}k)",
         f"{harness.fmt_rate(calls[1]['real_steps_per_sec'])} / "
         f"{harness.fmt_rate(calls[-1]['real_steps_per_sec'])} real env steps/s"),
    ]


def rows_inner_loop(r: dict) -> list[tuple[str, str]]:
    """README rows from an inner_loop report: env steps per second per env."""
    rows = []
    for env in r["args"]["envs"] if "envs" in r["args"] else ENVS:
        recs = [x for x in r["results"] if x["env"] == env]
        if not recs:
            continue
        sizes = sorted({x["batch_size"] for x in recs})
        b = 64 if 64 in sizes else sizes[-1]  # the README's B; a quick run's largest
        recs = [x for x in recs if x["batch_size"] == b]
        order = {k: i for i, k in enumerate(r["args"].get("k", []))}
        recs.sort(key=lambda x: order.get(x["k"], x["k"]))
        w, p = recs[0]["warmup_phases"], recs[0]["phases_timed"]
        phase = f"phase {w + 1}" if p == 1 else f"phases {w + 1}-{w + p}"
        rows.append((f"`inner_loop`: {phase}, {ENV_NAMES[env]}, B = {b}, "
                     + " / ".join(f"K = {x['k']}" for x in recs),
                     " / ".join(harness.fmt_rate(x["env_steps_per_sec"]) for x in recs)
                     + " real env steps/s"))
    if not rows:
        raise ReportError("inner_loop report has no results")
    return rows


def rows_peer_dqn(r: dict) -> list[tuple[str, str]]:
    """README rows from a peer_dqn report: the peer's steps per second on this machine."""
    seeds, procs = r["args"]["seeds"], r["args"]["processes"]
    if procs == r["environment"].get("cpu_count"):
        how = f"one {seeds}-seed process per core"
    else:
        how = f"{procs} {seeds}-seed process{'es' if procs != 1 else ''} at once"
    return [(f"`peer_dqn`: PureJaxRL's DQN, paper network, {how} (DQN only: no model, "
             "no evaluation)",
             f"{harness.fmt_rate(r['aggregate_env_steps_per_sec'])} env steps/s")]


def rows_step_cost(r: dict) -> list[tuple[str, str]]:
    """README rows from a step_cost report: microseconds per gradient step per lane."""
    recs = [x for x in r["results"] if 8 <= x["lanes"] <= 32] or r["results"]
    if not recs:
        raise ReportError("step_cost report has no results")
    lanes = [x["lanes"] for x in recs]

    def span(name):
        us = [x[name]["us_per_run"] for x in recs]
        lo, hi = f"{min(us):.0f}", f"{max(us):.0f}"
        return lo if lo == hi else f"{lo}-{hi}"

    b = str(lanes[0]) if min(lanes) == max(lanes) else f"{min(lanes)}-{max(lanes)}"
    return [(f"`step_cost`: one DQN update / one model Adam step per run, B = {b}",
             f"{span('dqn_update')} / {span('model_step')} us")]


def rows_env_throughput(r: dict) -> list[tuple[str, str]]:
    """README rows from an env_throughput report: our envs' rate against gymnax's."""
    sizes = r["args"]["batch_sizes"]
    ratio = {(x["env"], x["batch_size"]): x["ours_over_gymnax"] for x in r["ratios"]}
    parts = []
    for env in ENVS:
        if any((env, b) in ratio for b in sizes):
            parts.append(f"{ENV_NAMES[env]} " + " / ".join(
                f"{ratio[(env, b)]:.2f}" if (env, b) in ratio else "-" for b in sizes))
    if not parts:
        raise ReportError("env_throughput report has no ours/gymnax ratios")
    return [("`env_throughput`: ours / gymnax, B = " + " / ".join(map(str, sizes)),
             ", ".join(parts))]


ROWS = {"whole_run": rows_whole_run, "inner_loop": rows_inner_loop,
        "peer_dqn": rows_peer_dqn, "step_cost": rows_step_cost,
        "env_throughput": rows_env_throughput}


# ---------------------------------------------------------------------------------------
# reports, commit, CPU


def load_reports(directory: Path, not_measured: dict[str, str]) -> dict[str, dict]:
    """``{benchmark: report}`` from ``directory/<benchmark>.json``, every benchmark of the
    table but those in ``not_measured``; a missing or unreadable one is a `ReportError`."""
    reports = {}
    for name in BENCHMARKS:
        if name in not_measured:
            continue
        path = Path(directory) / f"{name}.json"
        if not path.is_file():
            raise ReportError(f"no {name} report: {path} is missing (python -m benchmarks."
                              f"{name} --out {path} writes it; or run without --from)")
        try:
            report = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ReportError(f"{path} is no JSON report: {e}") from None
        if report.get("benchmark") != name:
            raise ReportError(f"{path} is a {report.get('benchmark')!r} report, not {name}")
        reports[name] = report
    return reports


def cpu_model() -> dict:
    """``{"model": /proc/cpuinfo's model name, "avx512": its flags have avx512f, "cpus"}``
    (``avx512`` None where /proc/cpuinfo cannot tell)."""
    import platform

    model = avx512 = None
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and model is None:
            model = value.strip()
        elif key.strip() == "flags" and avx512 is None:
            avx512 = "avx512f" in value.split()
    return {"model": model or platform.processor() or platform.machine() or "unknown CPU",
            "avx512": avx512, "cpus": os.cpu_count()}


def git_state() -> dict:
    """The checkout's commit and whether the code the figures depend on (rlmeta/,
    benchmarks/, pyproject.toml) has uncommitted changes to tracked files."""
    status = harness.git_output(REPO, "status", "--porcelain", "--untracked-files=no", "--",
                  "rlmeta", "benchmarks", "pyproject.toml")
    return {"commit": harness.git_output(REPO, "rev-parse", "HEAD"),
            "dirty": None if status is None else bool(status),
            "scope": "rlmeta/, benchmarks/"}


def provenance(reports: dict[str, dict], manifest: dict | None) -> str:
    """The line under the table: commit (dirty or not), date, CPU, jax."""
    envs = [r["environment"] for r in reports.values()]
    commits = {(e.get("rlmeta_commit") or "?")[:7] for e in envs}
    dirty = any(e.get("rlmeta_dirty") for e in envs)
    scope = "rlmeta/"
    git = (manifest or {}).get("git")
    if git:  # the checkout the runs started from
        commits.add((git["commit"] or "?")[:7])
        dirty = dirty or bool(git["dirty"])
        scope = git["scope"]
    commits = sorted(commits)
    state = (f"+ uncommitted changes (dirty tree: {scope})" if dirty
             else f"(clean tree: {scope})")
    days = sorted({r["timestamp"][:10] for r in reports.values()})
    date = days[0] if len(days) == 1 else f"{days[0]} to {days[-1]}" if days else "?"
    cpu = (manifest or {}).get("cpu")
    where = ""
    if cpu is None:
        cpu, where = cpu_model(), " (this machine's: the reports do not name it)"
    avx = {True: "AVX-512", False: "no AVX-512", None: "AVX-512 unknown"}[cpu["avx512"]]
    jax = sorted({e.get("versions", {}).get("jax") or "?" for e in envs})
    return (f"All at commit{'s' if len(commits) > 1 else ''} {', '.join(commits)} {state}, "
            f"{date} (UTC), one after the other; CPU: {cpu['model']} ({avx}), "
            f"{cpu['cpus']} CPUs{where}; jax {', '.join(jax)}.")


def table(reports: dict[str, dict], not_measured: dict[str, str] | None = None,
          manifest: dict | None = None) -> str:
    """The README's table (markdown) and the provenance line, from ``reports``; rows of
    the benchmarks in ``not_measured`` say so, with the reason."""
    not_measured = dict(not_measured or {})
    quick = bool((manifest or {}).get("quick")) or bool(
        reports.get("inner_loop", {}).get("args", {}).get("quick"))
    lines = []
    if quick:
        lines += ["QUICK RUN (smallest settings, a smoke check): these are not figures "
                  "for the README.", ""]
    lines += ["| benchmark (`python -m benchmarks.X`) | figure |", "|---|---|"]
    for name, rows in ROWS.items():
        if name in not_measured:
            lines += [f"| {label} | not measured: {not_measured[name]} |"
                      for label in LABELS[name]]
            continue
        try:
            lines += [f"| {label} | {figure} |" for label, figure in rows(reports[name])]
        except (KeyError, IndexError, TypeError) as e:
            raise ReportError(f"the {name} report lacks what its row needs ({e!r})") from None
    lines += ["", provenance(reports, manifest) if reports else "No reports."]
    if quick:
        lines.append("QUICK RUN: not figures for the README.")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------
# running the benchmarks


def peer_python(given: Path | None) -> tuple[Path | None, str]:
    """``(interpreter, "")`` of the peer's venv (``given``, else the first found), or
    ``(None, why not)``."""
    if given is not None:
        return given, ""
    for path in PEER_PYTHONS:
        if os.access(path, os.X_OK):
            return path, ""
    return None, ("no peer venv (looked for " + ", ".join(map(str, PEER_PYTHONS))
                  + f"); set it up as {PEER_DIR}/README.md says, or pass --peer-python")


def run_all(out: Path, quick: bool, peer: Path | None) -> tuple[dict, int]:
    """Run the table's benchmarks into ``out``; the manifest and the number that failed."""
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)  # an earlier run's, if any
    manifest = {"quick": quick, "started": datetime.datetime.now(
        datetime.timezone.utc).isoformat(), "git": git_state(), "cpu": cpu_model(),
        "runs": [], "not_measured": {}}
    python, why = peer_python(peer)
    failed = 0
    for name, spec in BENCHMARKS.items():
        path = out / f"{name}.json"
        if path.exists() and out.resolve() != harness.RESULTS.resolve():
            path.unlink()  # no stale report of an earlier run in this table
        args = list(spec["quick" if quick else "full"])
        if name == "peer_dqn":
            if python is None:
                print(f"[readme_table] peer_dqn: not measured: {why}", flush=True)
                manifest["not_measured"][name] = why
                continue
            args = ["--python", str(python), *args]
        command = [sys.executable, "-m", f"benchmarks.{name}", *args, "--out", str(path)]
        shown = " ".join(shlex.quote(c) for c in ["python", *command[1:]])
        print(f"[readme_table] {shown}"
              + ("" if quick else f"  (~{spec['minutes']} min)"), flush=True)
        t0 = time.perf_counter()
        rc = subprocess.run(command, cwd=REPO).returncode
        seconds = time.perf_counter() - t0
        manifest["runs"].append({"benchmark": name, "command": shown, "seconds": seconds,
                                 "returncode": rc})
        print(f"[readme_table] {name}: {seconds:.0f} s, exit {rc}", flush=True)
        if rc != 0 or not path.is_file():
            failed += 1
            manifest["not_measured"][name] = (f"python -m benchmarks.{name} failed "
                                              f"(exit {rc})")
    manifest["finished"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
    (out / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest, failed


def main(argv=None) -> str:
    """Run every benchmark (or, with ``--from``, read their reports) and print the
    README's table; returns it (exit 1 after the table if a benchmark failed)."""
    ap = harness.parser(__doc__, "readme_table")
    out = ap._option_string_actions["--out"]
    out.default, out.help = None, ("directory of the reports (None: a scratch directory "
                                   f"under {harness.SCRATCH})")
    ap.add_argument("--from", dest="from_dir", type=Path, default=None, metavar="DIR",
                    help="no runs: format the table from the reports already in DIR")
    ap.add_argument("--quick", action="store_true",
                    help="smallest settings of every benchmark: a smoke check, no figures")
    ap.add_argument("--write-results", action="store_true",
                    help="write the reports to benchmarks/results/ (not with --quick)")
    ap.add_argument("--peer-python", type=Path, default=None,
                    help="interpreter of the peer's venv (None: found as above)")
    args = ap.parse_args(argv)
    if args.write_results and (args.quick or args.out is not None):
        ap.error("--write-results takes no --quick and no --out")
    if args.from_dir is not None and (args.quick or args.write_results or args.out
                                      or args.peer_python):
        ap.error("--from runs nothing: no --quick, --write-results, --out or --peer-python")
    if args.peer_python is not None and not os.access(args.peer_python, os.X_OK):
        ap.error(f"--peer-python {args.peer_python} is not an executable")

    failed = 0
    try:
        if args.from_dir is not None:
            if not args.from_dir.is_dir():
                raise ReportError(f"--from {args.from_dir} is not a directory")
            directory = args.from_dir
            manifest_path = directory / MANIFEST
            manifest = (json.loads(manifest_path.read_text()) if manifest_path.is_file()
                        else None)
        else:
            directory = (harness.RESULTS if args.write_results else args.out
                         or harness.SCRATCH / ("readme_table-quick" if args.quick
                                               else "readme_table"))
            t0 = time.perf_counter()
            manifest, failed = run_all(Path(directory), args.quick, args.peer_python)
            print(f"[readme_table] all runs: {time.perf_counter() - t0:.0f} s; reports in "
                  f"{directory}\n", flush=True)
        not_measured = (manifest or {}).get("not_measured", {})
        text = table(load_reports(directory, not_measured), not_measured, manifest)
    except ReportError as e:
        raise SystemExit(f"readme_table: {e}") from None
    print(text)
    if failed:
        raise SystemExit(1)
    return text


if __name__ == "__main__":
    main()

"""Does META's edge over a row carry from one env to another? Two probes that share their
run seeds (`tools.meta_probe` with the same ``--seed``, ``--runs`` and ``--batch-size``,
e.g. on ``paper-train`` and on ``paper-test``), compared run by run.

    python -m tools.probe_shift runs/probe-mountaincar-paper-train \\
        runs/probe-mountaincar-paper-test

For each row scored in both (besides the META row), the edge ``META - row`` on each
probe's runs and its change ``(META - row on the first) - (META - row on the second)``,
paired over run i of each (same seed, different env): mean ± SE with a 95% bootstrap CI.
A positive change means the edge shrank from the first probe to the second. Reads each
probe's ``probe.json``; prints markdown, computes nothing else.
"""

from __future__ import annotations

import argparse
import os
import sys


def load_probe(directory: str) -> tuple[dict, dict]:
    """``(scores, probe identity)`` of a reported probe (`experiments.probe.load_report`;
    ValueError naming the missing ``probe.json``)."""
    from experiments.probe import load_report

    reported = load_report(directory)
    if reported is None:
        raise ValueError(f"{os.path.join(directory, 'probe.json')} not found: is {directory} "
                         "a reported probe (python -m tools.meta_probe ...)?")
    return reported


def shift(first: dict, second: dict, meta: str) -> dict:
    """``{row: {"edge": [on first, on second], "change": paired_difference}}`` for every
    row other than ``meta`` that both score lists hold (``{row: [runs]}``), paired by run."""
    from experiments.study.report import paired_difference

    for scores in (first, second):
        if meta not in scores:
            raise ValueError(f"no row {meta!r} in both probes (rows: {sorted(scores)})")
    out = {}
    for row in first:
        if row == meta or row not in second:
            continue
        edges = [scores[meta] - scores[row] for scores in (first, second)]
        out[row] = {"edge": [float(e.mean()) for e in edges],
                    "change": paired_difference(*edges)}
    return out


def same_seeds(a: dict, b: dict) -> bool:
    """Whether two probe identities ran run i on the same seed (seed root, runs, batch)."""
    return all(a.get(k) == b.get(k) for k in ("seed", "runs", "batch_size"))


def markdown(rows: dict, meta: str, first: str, second: str) -> str:
    """`shift` as a table."""
    text = (f"{meta} minus each row on `{first}` and on `{second}` (the same run seeds), "
            "and its change, first minus second, paired by run (mean ± SE [95% bootstrap "
            "CI]; positive: the edge shrank).\n\n"
            f"| row | edge on `{first}` | edge on `{second}` | change |\n|---|---|---|---|\n")
    for row, r in rows.items():
        c = r["change"]
        text += (f"| {row} | {r['edge'][0]:+.1f} | {r['edge'][1]:+.1f} | {c['mean']:+.1f} ± "
                 f"{c['se']:.1f} [{c['ci95'][0]:+.1f}, {c['ci95'][1]:+.1f}] |\n")
    return text


def main(argv=None) -> int:
    """The CLI: print the shift table of two probes; exit 2 with one line on bad input."""
    parser = argparse.ArgumentParser(prog="python -m tools.probe_shift",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("first", help="a probe directory (e.g. on paper-train)")
    parser.add_argument("second", help="a probe with the same run seeds (e.g. on paper-test)")
    parser.add_argument("--meta", default=None,
                        help="the META row (default: the only META row both probes hold)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        (first, a), (second, b) = load_probe(args.first), load_probe(args.second)
        if not same_seeds(a, b):
            raise ValueError(f"{args.first} and {args.second} did not run on the same seeds "
                             "(seed, runs or batch size differ): their runs do not pair")
        meta = args.meta
        if meta is None:
            metas = sorted(r for r in first if r.startswith("META ") and r in second)
            if len(metas) != 1:
                raise ValueError(f"pass --meta: the probes share the META rows {metas}")
            meta = metas[0]
        print(markdown(shift(first, second, meta), meta, args.first, args.second), end="")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

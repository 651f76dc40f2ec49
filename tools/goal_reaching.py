"""When do MountainCar runs first reach the goal, and does the model then predict it?

    python -m tools.goal_reaching runs/mountaincar-paper                 # a study
    python -m tools.goal_reaching runs/mountaincar-paper runs/ablation-mountaincar

Reads the checkpoints of finished studies (`experiments.run`) and ablations
(`experiments.ablation`); prints markdown. For each group of runs (a study's approaches on
``paper-test``, its meta-training runs on ``paper-train``, an ablation's cells on
``paper-train``):

- the fraction of runs whose real episodes ever reach the goal, and the distribution of the
  first phase that does (a phase's J above the time-out return means at least one of its
  episodes reached the goal);
- the fraction of runs that fail the final evaluation (every greedy episode times out),
  among those that reached the goal in training and among those that never did;
- the fraction whose greedy learning-curve evaluation (at each phase end) ever reaches the
  goal, and does at the last phase;
- with the model diagnostics (runs that have them): the rollouts' terminal recall and
  true goal rate on D's validation rows at the phase where the goal was first reached and
  at the last phase.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from experiments.study import checkpoint

# MountainCar paper presets: a time-out episode returns -199, the failed final score too.
TIMEOUT_RETURN = -199.0


def first_goal_phase(mean_return) -> np.ndarray:
    """Per run (``[runs, phases]`` J), the 1-based first phase with J above the time-out
    return, or 0 if none."""
    reached = np.asarray(mean_return, np.float64) > TIMEOUT_RETURN + 1e-6
    return np.where(reached.any(axis=1), reached.argmax(axis=1) + 1, 0)


def summarise(records: dict) -> dict:
    """The goal-reaching summary of one group of runs' records (see the module docstring)."""
    first = first_goal_phase(records["stats.mean_return"])
    score = np.asarray(records["score"], np.float64)
    failed = score <= TIMEOUT_RETURN
    reached = first > 0
    out = {"n": int(len(score)), "reached_fraction": float(reached.mean()),
           "first_phase_quartiles": (np.percentile(first[reached], [25, 50, 75]).tolist()
                                     if reached.any() else None),
           "failed_fraction": float(failed.mean()),
           "failed_if_reached": float(failed[reached].mean()) if reached.any() else None,
           "failed_if_never": float(failed[~reached].mean()) if (~reached).any() else None}
    if "stats.eval_return" in records:  # the greedy learning-curve evaluation per phase
        curve = np.asarray(records["stats.eval_return"], np.float64) > TIMEOUT_RETURN + 1e-6
        out["greedy_ever_fraction"] = float(curve.any(axis=1).mean())
        out["greedy_last_phase_fraction"] = float(curve[:, -1].mean())
    if "stats.terminal_recall" in records and reached.any():
        recall = np.asarray(records["stats.terminal_recall"], np.float64)
        rate = np.asarray(records["stats.terminal_true_rate"], np.float64)
        idx = np.flatnonzero(reached)
        at_first = recall[idx, first[idx] - 1]
        out["recall_at_first_goal_phase"] = float(np.nanmean(at_first))
        out["recall_last_phase"] = float(np.nanmean(recall[idx, -1]))
        out["true_rate_last_phase"] = float(np.nanmean(rate[idx, -1]))
    return out


def groups(directory: str) -> dict[str, tuple[str, dict]]:
    """``{label: (env preset, records)}`` of a study or ablation directory (read only: a
    damaged checkpoint is read from its previous generation, with a warning)."""
    with open(os.path.join(directory, "config.json")) as f:
        record = json.load(f)
    out = {}
    if "ablation" in record:
        results = dict(checkpoint.load(os.path.join(directory, "checkpoint.msgpack"),
                                       readonly=True)["results"])
        for name in record["cells"]:
            if name in results:
                out[name] = ("paper-train", dict(results[name]))
        return out
    evaluation = dict(checkpoint.load(os.path.join(directory, "evaluate", "checkpoint.msgpack"),
                                      readonly=True)["results"])
    for name, records in evaluation.items():
        out[name] = ("paper-test", dict(records))
    train = os.path.join(directory, "train", "checkpoint.msgpack")
    if checkpoint.exists(train):
        out["meta-training"] = ("paper-train",
                                dict(checkpoint.load(train, readonly=True)["records"]))
    return out


def markdown(directories) -> str:
    """The table for every group of every directory."""
    lines = ["| runs | env | n | reached the goal | first phase (quartiles) | failed | "
             "failed if reached / never | greedy curve ever / last phase | terminal recall "
             "at first goal / last phase |",
             "|---|---|---|---|---|---|---|---|---|"]
    for directory in directories:
        for label, (preset, records) in groups(directory).items():
            s = summarise(records)
            q = s["first_phase_quartiles"]
            quart = "-" if q is None else f"{q[0]:.0f} / {q[1]:.0f} / {q[2]:.0f}"

            def pct(x):
                return "-" if x is None else f"{100 * x:.0f}%"

            recall = ("-" if "recall_at_first_goal_phase" not in s else
                      f"{s['recall_at_first_goal_phase']:.2f} / {s['recall_last_phase']:.2f}")
            lines.append(f"| {os.path.basename(directory.rstrip('/'))}: {label} | {preset} | "
                         f"{s['n']} | {pct(s['reached_fraction'])} | {quart} | "
                         f"{pct(s['failed_fraction'])} | {pct(s['failed_if_reached'])} / "
                         f"{pct(s['failed_if_never'])} | {pct(s.get('greedy_ever_fraction'))} / "
                         f"{pct(s.get('greedy_last_phase_fraction'))} | {recall} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    """The command line: print the table; exit status 2 on unreadable input."""
    ap = argparse.ArgumentParser(prog="python -m tools.goal_reaching",
                                 description=__doc__.strip().split("\n\n")[0])
    ap.add_argument("directories", nargs="+", help="finished MountainCar studies or ablations")
    args = ap.parse_args(argv)
    try:
        print(markdown(args.directories), end="")
    except (OSError, ValueError, KeyError, checkpoint.CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""A batch's per-run records: the flat ``{name: array}`` dicts that the study, the
ablation and the probe checkpoint after every batch (``score``, ``stats.<field>``,
``plan.<field>``, ``env_params.<field>``; arrays ``[B]`` or ``[B, phases]``), and the
check that a batch is finite before it is saved."""

from __future__ import annotations

import numpy as np


def append_batch(records: dict, new: dict) -> dict:
    """``records`` with ``new``'s runs after its own (each array concatenated along axis
    0); ``new`` converted to numpy when ``records`` is empty. Both must have the same
    keys."""
    new = {k: np.asarray(v) for k, v in new.items()}
    if not records:
        return new
    if set(records) != set(new):
        raise ValueError(f"records have keys {sorted(records)}, the new batch "
                         f"{sorted(new)}")
    return {k: np.concatenate([np.asarray(records[k]), new[k]]) for k in new}


def dataclass_fields(stats, prefix: str = "stats.") -> dict:
    """``{prefix + field: array}`` for every field of a (flax) dataclass of arrays, e.g.
    `rlmeta.dyna.PhaseStats` as ``stats.<field>`` or a plan's stats as ``plan.<field>``."""
    return {prefix + f: np.asarray(getattr(stats, f)) for f in stats.__dataclass_fields__}


def randomised_params(env_name: str, base, batch) -> dict:
    """``{"env_params.<field>": [B]}`` for each field that `rlmeta.envs.randomisation`
    randomises about ``base``, read from ``batch`` (env params with a leading ``[B]``)."""
    from rlmeta.envs.randomisation import ranges

    return {f"env_params.{name}": np.asarray(getattr(batch, name))
            for name in ranges(env_name, base)}


class DivergedError(RuntimeError):
    """A batch produced a non-finite loss, parameter, statistic or score."""


def check_finite(records: dict, where: str) -> None:
    """Raise `DivergedError` naming the first run and phase of a batch's ``records`` (from
    `dataclass_fields`, ``[B]`` or ``[B, phases]`` arrays) whose ``stats.finite`` flag is
    off or whose score is not finite. Called before the batch is saved, so the checkpoint
    keeps the last good batch."""
    finite = np.asarray(records["stats.finite"], bool)  # [B, phases]
    bad = np.argwhere(~finite)
    if len(bad):
        run, phase = bad[0]
        raise DivergedError(f"{where}: run {run} diverged in phase {phase + 1} (a non-finite "
                            "loss, parameter or statistic); nothing of this batch was saved")
    score = np.asarray(records["score"], np.float64)
    if not np.all(np.isfinite(score)):
        run = int(np.argmax(~np.isfinite(score)))
        raise DivergedError(f"{where}: run {run} has a non-finite final score; nothing of "
                            "this batch was saved")

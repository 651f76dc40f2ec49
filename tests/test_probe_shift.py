"""tools.probe_shift: META's edge over each row on two probes with the same run seeds,
and its change, paired by run (closed form on hand-made probes)."""

import json
import os

import numpy as np
import pytest

from tools import probe_shift

META = "META acrobot-paper-projection"


def _probe(directory, scores, seed=3_000_017, runs=3):
    os.makedirs(directory)
    with open(os.path.join(directory, "probe.json"), "w") as f:
        json.dump({"probe": {"seed": seed, "runs": runs, "batch_size": runs},
                   "scores": scores}, f)
    return str(directory)


def test_edge_and_its_change_paired_by_run(tmp_path, capsys):
    home = _probe(tmp_path / "train", {META: [-100, -110, -120], "RANDOM": [-130, -125, -150],
                                       "K=0": [-100, -110, -120], "only-here": [0, 0, 0]})
    away = _probe(tmp_path / "test", {META: [-140, -140, -140], "RANDOM": [-150, -150, -150],
                                      "K=0": [-140, -130, -150]})
    first, _ = probe_shift.load_probe(home)
    second, _ = probe_shift.load_probe(away)
    rows = probe_shift.shift(first, second, META)
    assert list(rows) == ["RANDOM", "K=0"]  # rows in both probes only
    # Edges over RANDOM: +30, +15, +30 (mean 25) at home, +10 each away: change 20, 5, 20.
    assert rows["RANDOM"]["edge"] == [25.0, 10.0]
    change = rows["RANDOM"]["change"]
    assert change["n"] == 3 and change["mean"] == pytest.approx(15.0)
    assert change["se"] == pytest.approx(np.std([20, 5, 20], ddof=1) / np.sqrt(3))
    # Over K=0: 0 at home, 0, -10, +10 away: change 0 +- 10/sqrt(3).
    assert rows["K=0"]["edge"] == [0.0, 0.0] and rows["K=0"]["change"]["mean"] == 0.0
    assert probe_shift.main([home, away]) == 0
    out = capsys.readouterr().out
    assert "| RANDOM | +25.0 | +10.0 | +15.0 ± 5.0 [" in out


def test_refuses_probes_that_do_not_pair(tmp_path, capsys):
    scores = {META: [0, 0, 0], "RANDOM": [0, 0, 0]}
    home = _probe(tmp_path / "a", scores)
    other_seeds = _probe(tmp_path / "b", scores, seed=1)
    assert probe_shift.main([home, other_seeds]) == 2
    assert "did not run on the same seeds" in capsys.readouterr().err
    two_metas = _probe(tmp_path / "c", {**scores, "META base": [0, 0, 0]})
    also = _probe(tmp_path / "d", {**scores, "META base": [0, 0, 0]})
    assert probe_shift.main([two_metas, also]) == 2
    assert "pass --meta" in capsys.readouterr().err
    assert probe_shift.main([two_metas, also, "--meta", "META base"]) == 0
    assert probe_shift.main([home, str(tmp_path / "none")]) == 2
    assert "probe.json not found" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no row 'META x'"):
        probe_shift.shift(scores, scores, "META x")

"""tools.results_figure: Table 1 as a picture, run on the small committed studies."""

from __future__ import annotations

import json
import os

import pytest

from helpers import REPO
from tools import results_figure

SMALL = [os.path.join(REPO, "docs", "results", name)
         for name in ("acrobot-small", "mountaincar-small")]


def test_figure_of_the_small_studies_is_a_png(tmp_path, capsys):
    out = tmp_path / "figures" / "table1.png"
    assert results_figure.main([*SMALL, "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert results_figure.main([str(tmp_path / "none"), "--out", str(out)]) == 2
    assert "results.json is missing" in capsys.readouterr().err


def test_differences_are_paired_to_k0_and_the_papers_means():
    data = results_figure.differences(SMALL)
    assert list(data) == ["acrobot", "mountaincar"]
    acrobot = data["acrobot"]
    assert acrobot["approaches"] == ["K=16", "K=32", "DEC", "INC", "INC-DEC", "META"]
    (study,) = acrobot["studies"]
    assert study["label"] == "ours, as-is model" and study["n"] == 16
    assert study["interval"] == "95% bootstrap CI over runs"
    with open(os.path.join(SMALL[0], "results.json")) as f:
        runs = json.load(f)["runs"]
    for a, paired in study["paired"].items():
        diffs = [x - y for x, y in zip(runs[a]["score"], runs["K=0"]["score"])]
        assert paired["mean"] == pytest.approx(sum(diffs) / len(diffs))
        assert paired["ci95"][0] <= paired["mean"] <= paired["ci95"][1]
    # The same model twice in one env: the second is named by its directory.
    again = results_figure.differences([SMALL[0], SMALL[0]])["acrobot"]["studies"]
    assert [s["label"] for s in again] == ["ours, as-is model",
                                           "ours, as-is model (acrobot-small)"]
    # The paper's points: its Table 1 means minus its K=0 mean, without intervals.
    assert acrobot["paper"]["K=16"] == pytest.approx(-142.8 - -151.3)
    assert data["mountaincar"]["paper"]["META"] == pytest.approx(-160.0 - -188.9)


def test_differences_match_a_full_studys_report():
    """The figure's numbers are those of the study's results.md (results.json)."""
    study_dir = os.path.join(REPO, "runs", "acrobot-paper-projection")
    (study,) = results_figure.differences([study_dir])["acrobot"]["studies"]
    with open(os.path.join(study_dir, "results.json")) as f:
        recorded = json.load(f)["analysis"]["paired_vs_model_free"]
    assert study["label"] == "ours, projection model"
    for a, paired in study["paired"].items():
        assert paired["mean"] == pytest.approx(recorded[a]["mean"])
        assert paired["ci95"] == pytest.approx(recorded[a]["ci95"])

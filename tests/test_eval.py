"""`episurf-viz eval` end to end on a sample scene with the oracle model."""

from __future__ import annotations

import json

import pytest

from core.results_csv import read_results
from episurf_viz.cli import main


@pytest.mark.slow
def test_eval_reports_high_ar_and_resumes(tmp_path, capsys):
    out, summary = tmp_path / "res.csv", tmp_path / "summary.json"
    args = ["eval", "--scenes", "1", "--model", "oracle", "--preset", "fast"]
    args += ["--out", str(out), "--json", str(summary)]
    assert main([*args, "--limit", "1"]) == 0
    partial = out.with_name(out.name + ".partial.jsonl")
    assert len(partial.read_text().splitlines()) == 1
    # a second run with more sets reuses the finished one (resumes) and adds one
    assert main([*args, "--limit", "2", "--workers", "2"]) == 0
    assert len(partial.read_text().splitlines()) == 2
    text = capsys.readouterr().out
    assert "multi-view hypotheses" in text and "episurf-viz scene 000001 --group" in text
    s = json.loads(summary.read_text())
    refined = s["variants"]["multi_view_refined"]
    # measured: AR 1.000 for both multi-view variants, 0.94 single-view on these sets
    assert refined["AR"] > 0.9 and s["variants"]["multi_view"]["AR"] > 0.9
    assert s["variants"]["single_view"]["AR"] > 0.6
    assert refined["n"] == sum(len(r) for r in [read_results(out)])
    assert set(s["per_object"]) and s["worst"][0]["command"].startswith("episurf-viz scene")
    assert s["worst"][0]["command"].endswith("--preset fast")
    assert s["diagnostics_mean"]["c_good"] > 0.5
    # both sets are 4-view ones; the oracle puts every estimate well within 10 %
    assert s["within_10pct_mssd"]["multi_view_refined"] == {"4": [1.0, 2], "all": [1.0, 2]}
    assert s["within_10pct_mssd"]["single_view"]["all"][1] == 8
    assert "MSSD < 10 % of the diameter" in text

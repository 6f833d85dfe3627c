"""`lcest demo`: the paper's picture on the bundled samples, from any folder."""

from __future__ import annotations

import json

from lcest.demo import run_demo


def test_demo_shows_ruler_centimetres_true_and_calibrated_millimetres(tmp_path):
    result = run_demo(tmp_path / "out")
    assert len(result.sessions) >= 5
    for comparison in result.sessions:
        assert 0.02 < comparison.ruler_error < 0.08  # the paper: 3.4 cm
        assert comparison.true_error < 0.5e-3
        assert comparison.calibrated_error is not None and comparison.calibrated_error < 4e-3
    written = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert written == ["estimate_calibrated.json", "estimate_ruler.json", "estimate_true.json",
                       "puma_calibrated.yaml"]
    document = json.loads((tmp_path / "out" / "estimate_true.json").read_text())
    assert document["lcest"] == 1 and len(document["results"]) == len(result.sessions)


def test_demo_cli_runs_from_another_folder(run_cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = run_cli("demo")
    assert result.exit_code == 0, result
    assert "ruler geometry: off by" in result.stdout and "calibrated:" in result.stdout
    missing = run_cli("demo", "-o", tmp_path / "no" / "such")
    assert missing.exit_code == 1
    assert missing.stderr.count("\n") == 1 and "does not exist" in missing.stderr

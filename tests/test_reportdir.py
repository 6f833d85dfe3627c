"""Report folders: JSON, Markdown tables, PNG figures and a self-contained HTML page."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from lcest.errors import LcestError
from lcest.reportdir import (
    Document,
    FigureRef,
    Section,
    Table,
    render_html,
    render_markdown,
    write_estimate_report,
)
from lcest.results import LogEstimate

TRUTH = """\
lcest: 1
sessions:
  - name: armrest_b
    contact: forearm_edge
    environment:
      touch: {along: 0.2}
    motion:
      start: {joint1: -0.2, joint2: -0.3, joint3: 2.8}
      sweep: {joint2: [-0.2, 0.2]}
"""


@pytest.fixture(scope="module")
def estimated(simulate_session):
    """A simulated forearm-edge session, its estimate, and the geometry/options used."""
    from lcest.estimate import EstimateOptions, estimate_log

    made = simulate_session(TRUTH, "armrest_b.csv", samples=300, seed=5)
    options = EstimateOptions()
    result = estimate_log(str(made.log), made.geometry, options)
    return made.folder, made.geometry, options, result, made.simulated.environment.point


def test_estimate_report_folder(estimated, tmp_path):
    _, geometry, options, result, true_point = estimated
    failed = LogEstimate(log="broken.bag", topic=None, samples_used=0, contacts=(),
                         error="broken.bag: file is empty (0 bytes)")
    out = tmp_path / "report"
    write_estimate_report(out, [result, failed], geometry, options, dpi=40)
    names = sorted(p.name for p in out.iterdir())
    assert names == ["observability.png", "report.html", "report.json", "report.md",
                     "residuals_armrest_b.csv.png", "sensing_armrest_b.csv.png"]
    # JSON: the estimate document, the estimate within 4 std of the simulated truth.
    document = json.loads((out / "report.json").read_text())
    assert document["lcest"] == 1 and len(document["results"]) == 2
    contact = document["results"][0]["contacts"][0]
    np.testing.assert_allclose(contact["position"], result.contacts[0].position)
    assert np.all(np.abs(np.array(contact["position"]) - true_point)
                  < 4 * np.array(contact["std"]))
    assert document["results"][1]["error"].endswith("file is empty (0 bytes)")
    # Markdown: a table row with the position as printed, the failed log, linked figures.
    md = (out / "report.md").read_text()
    x, y, z = result.contacts[0].position
    assert f"({x:+.4f}, {y:+.4f}, {z:+.4f}) m" in md
    assert "| broken.bag |" in md and "error: broken.bag" in md
    assert "](sensing_armrest_b.csv.png)" in md
    # PNG figures open.
    for png in out.glob("*.png"):
        assert png.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    # HTML: every figure embedded byte for byte, nothing fetched from elsewhere.
    page = (out / "report.html").read_text()
    embedded = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert sorted(base64.b64decode(e) for e in embedded) == sorted(
        p.read_bytes() for p in out.glob("*.png"))
    assert not re.search(r'(src|href)="(?!data:)', page)
    assert "http://" not in page and "https://" not in page
    assert 'class="bad"' in page  # the failed log is highlighted


def test_report_replaces_an_old_folder_only_when_complete(estimated, tmp_path):
    _, geometry, options, result, _ = estimated
    out = tmp_path / "report"
    out.mkdir()
    (out / "stale.txt").write_text("old")
    gone = LogEstimate(log=str(tmp_path / "deleted.csv"), topic=None, samples_used=10,
                       contacts=result.contacts)
    with pytest.raises(LcestError, match=r"deleted\.csv"):
        write_estimate_report(out, [gone], geometry, options)
    # The failed run left the old folder as it was and no temporary folders behind.
    assert sorted(p.name for p in out.iterdir()) == ["stale.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]
    write_estimate_report(out, [result], geometry, options, dpi=30)
    assert not (out / "stale.txt").exists() and (out / "report.html").exists()


def test_markdown_and_html_render_the_same_tables():
    document = Document("title <x>", ["summary"], [
        Section("S", paragraphs=["p | q"], tables=[Table(("a", "b"), (("1 mm", "x|y"),))],
                figures=[FigureRef("f.png", "cap")]),
    ])
    md = render_markdown(document)
    assert "| a | b |\n|---|---|\n| 1 mm | x\\|y |" in md
    assert "![cap](f.png)" in md
    page = render_html(document, {"f.png": b"\x89PNG-bytes"})
    assert "<title>title &lt;x&gt;</title>" in page
    assert '<td class="num">1 mm</td><td>x|y</td>' in page
    assert base64.b64encode(b"\x89PNG-bytes").decode() in page
    # A figure whose bytes are missing is left out rather than linked to a missing file.
    assert "<img" not in render_html(document, {})


def test_report_folder_needs_an_existing_parent(estimated, tmp_path: Path):
    _, geometry, options, result, _ = estimated
    with pytest.raises(LcestError, match="does not exist"):
        write_estimate_report(tmp_path / "a" / "b", [result], geometry, options)


SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


@pytest.mark.slow
def test_calibration_report_from_the_sample_sessions(tmp_path):
    """Ruler geometry, two sample sessions (5 s each) and the reference: a full report."""
    from lcest.calib.calibrate import CalibrationOptions, calibrate
    from lcest.calib.problem import Session
    from lcest.calib.reference import load_references

    from lcest.estimate import EstimateOptions, link_poses, load_window
    from lcest.geometry import load_geometry
    from lcest.reportdir import write_calibration_report

    if not (SAMPLES / "puma_ruler.yaml").exists():
        pytest.skip("sample logs not generated")
    geometry = load_geometry(SAMPLES / "puma_ruler.yaml")
    spec = geometry.contacts[0]
    options = EstimateOptions(end_s=5.0)
    logs = [str(SAMPLES / "puma_ref.csv"), str(SAMPLES / "puma_d.csv")]
    sessions = [Session(p, {spec.name: link_poses(load_window(p, options), geometry, spec)})
                for p in logs]
    # The reference file names puma_ref.csv; it is matched to the full path by file name.
    refs = load_references(SAMPLES / "puma_reference.yaml", logs, [spec.name])
    assert [r.log for r in refs] == [logs[0]]
    result = calibrate([spec], sessions, refs, CalibrationOptions(leave_one_out=False))
    out = tmp_path / "calib_report"
    write_calibration_report(out, result, calibrated_yaml="lcest: 1\nrobot: puma560\n",
                             dpi=40)
    assert sorted(p.name for p in out.iterdir()) == ["calibration.png", "report.html",
                                                      "report.json", "report.md"]
    document = json.loads((out / "report.json").read_text())
    assert [p["parameter"] for p in document["calibration"]["parameters"]] == [
        p.label for p in result.parameters]
    assert len(document["logs"]) == 2 and document["logs"][0]["reference"] is not None
    md = (out / "report.md").read_text()
    assert "## Shape parameters" in md and "```yaml\nlcest: 1\nrobot: puma560\n```" in md
    page = (out / "report.html").read_text()
    png = (out / "calibration.png").read_bytes()
    assert base64.b64encode(png).decode() in page

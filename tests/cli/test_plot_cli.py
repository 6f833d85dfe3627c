"""``lcest plot`` end to end: a simulated PUMA link-3 edge session, every kind, every format."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

TRUTH = """\
lcest: 1
sessions:
  - name: armrest_a
    contact: forearm_edge
    environment:
      touch: {along: 0.25}
    motion:
      start: {joint1: 0.3, joint2: -0.4, joint3: 2.9}
      sweep: {joint2: [-0.2, 0.2]}
"""


@pytest.fixture(scope="module")
def session(simulate_session) -> Path:
    """A folder with geo.yaml (the forearm edge), truth.yaml and a simulated armrest_a.csv."""
    return simulate_session(TRUTH, "armrest_a.csv", samples=400, seed=3).folder


@pytest.mark.parametrize("kind", ["sensing", "residuals", "observability"])
def test_each_kind_writes_a_png(run_cli, session, tmp_path, kind):
    out = tmp_path / f"{kind}.png"
    result = run_cli("plot", session / "armrest_a.csv", "--geometry", session / "geo.yaml",
                     "--truth", session / "truth.yaml", "--kind", kind, "-o", out,
                     "--dpi", 40)
    assert result.exit_code == 0, result
    assert out.read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
    assert result.stdout == ""


def test_svg_and_pdf_are_valid_and_reproducible(run_cli, session, tmp_path):
    for suffix in ("svg", "pdf"):
        blobs = []
        for attempt in range(2):
            out = tmp_path / f"fig{attempt}.{suffix}"
            result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml",
                             "--kind", "residuals", "-o", out, "--size", "5x2.5")
            assert result.exit_code == 0, result
            blobs.append(out.read_bytes())
        assert blobs[0] == blobs[1]
        if suffix == "svg":
            assert ET.fromstring(blobs[0]).tag.endswith("svg")
        else:
            assert blobs[0].startswith(b"%PDF-")


def test_size_and_dpi_set_the_png_pixels(run_cli, session, tmp_path):
    import struct

    out = tmp_path / "small.png"
    result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml",
                     "--kind", "residuals", "-o", out, "--size", "6x3", "--dpi", 50)
    assert result.exit_code == 0, result
    width, height = struct.unpack(">II", out.read_bytes()[16:24])
    assert (width, height) == (300, 150)


def test_png_to_stdout(run_cli, session):
    result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml",
                     "--kind", "observability", "-o", "-", "--format", "svg", "--dpi", 30)
    assert result.exit_code == 0, result
    assert "<svg" in result.stdout


def test_unknown_extension_is_exit_1_naming_the_file(run_cli, session, tmp_path):
    out = tmp_path / "fig.jpeg"
    result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml", "-o", out)
    assert result.exit_code == 1
    assert result.stderr.startswith(f"lcest: error: {out}: unknown figure format")
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_missing_output_folder_and_bad_log_are_one_line_errors(run_cli, session, tmp_path):
    out = tmp_path / "nowhere" / "fig.png"
    result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml", "-o", out)
    assert result.exit_code == 1 and "does not exist" in result.stderr
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    result = run_cli("plot", empty, "-g", session / "geo.yaml", "-o", tmp_path / "f.png")
    assert result.exit_code == 1
    assert result.stderr.startswith(f"lcest: error: {empty}:")
    assert not (tmp_path / "f.png").exists()


def test_unknown_contact_lists_the_contacts(run_cli, session, tmp_path):
    result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml",
                     "--contact", "elbow", "-o", tmp_path / "f.png")
    assert result.exit_code == 1
    assert "forearm_edge" in result.stderr


def test_usage_errors_exit_2(run_cli, session, tmp_path):
    base = ("plot", session / "armrest_a.csv", "-g", session / "geo.yaml", "-o",
            tmp_path / "f.png")
    assert run_cli(*base, "--kind", "pixels").exit_code == 2
    assert run_cli(*base, "--size", "big").exit_code == 2


@pytest.mark.parametrize("option", ["--sigma", "--f-scale"])
@pytest.mark.parametrize("value", ["nan", "inf", "1e999", "0", "-0.001"])
def test_non_finite_or_non_positive_metres_are_usage_errors(run_cli, session, tmp_path, option,
                                                            value):
    out = tmp_path / "f.png"
    result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml", "-o", out,
                     "--loss", "huber", option, value)
    assert result.exit_code == 2, result
    assert f"Invalid value for '{option}'" in result.stderr
    assert "Traceback" not in result.stderr
    assert not out.exists()


@pytest.mark.parametrize(("entry", "complaint"), [
    ("{log: armrest_a.csv, point: [0.6, -0.2, 0.7], std: 0.002, weight: 2}",
     "references[0].weight: unknown key"),
    ("{log: other.csv, point: [0.6, -0.2, 0.7], std: 0.002}",
     "references[0].log: 'other.csv' is not one of the calibrated logs"),
])
def test_calibration_reference_is_checked_as_for_calibrate(run_cli, session, tmp_path, entry,
                                                           complaint):
    """A reference entry calibrate would refuse is refused here too, not silently dropped."""
    reference = tmp_path / "ref.yaml"
    reference.write_text(f"lcest: 1\nreferences:\n  - {entry}\n")
    out = tmp_path / "f.png"
    result = run_cli("plot", session / "armrest_a.csv", "-g", session / "geo.yaml",
                     "--kind", "calibration", "--reference", reference, "-o", out)
    assert result.exit_code == 1, result
    assert result.stderr.startswith(f"lcest: error: {reference}: {complaint}"), result.stderr
    assert not out.exists()


def test_help_has_an_example(run_cli):
    result = run_cli("plot", "--help")
    assert result.exit_code == 0
    assert "  lcest plot puma_e.mcap" in result.stdout


SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"


@pytest.mark.slow
def test_calibration_kind_on_the_sample_sessions(run_cli, tmp_path):
    out = tmp_path / "calibration.svg"
    result = run_cli("plot", SAMPLES / "puma_ref.csv", SAMPLES / "puma_d.csv",
                     "-g", SAMPLES / "puma_ruler.yaml", "--kind", "calibration",
                     "--reference", SAMPLES / "puma_reference.yaml",
                     "--truth", SAMPLES / "puma_truth.yaml", "--end", "4", "-o", out)
    assert result.exit_code == 0, result
    svg = out.read_text()
    assert ET.fromstring(svg).tag.endswith("svg")

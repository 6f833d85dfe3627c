"""Report folders: JSON, Markdown tables, PNG figures and a self-contained HTML page."""

from __future__ import annotations

import base64
import html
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
    from lcest.calib.reportdir import write_calibration_report

    from lcest.estimate import EstimateOptions, link_poses, load_window
    from lcest.geometry import load_geometry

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


def _with_extra_field(obj, name: str, value):
    """``obj`` as an instance of a subclass with one more field: a result as another helper's
    change (a misfit verdict, a leave-one-out warning) would make it, unknown to this module."""
    from dataclasses import fields, make_dataclass

    cls = make_dataclass(f"With_{name}", [(name, type(value), value)], bases=(type(obj),),
                         frozen=True)
    return cls(**{f.name: getattr(obj, f.name) for f in fields(obj)}, **{name: value})


def test_estimate_report_carries_every_verdict_warning_and_note(estimated, tmp_path):
    """Identifiability verdicts, warnings, bias notes, and fields the report has never heard of
    (a ``misfit_note`` on a contact, a ``loo_warnings`` tuple on a log) all reach report.md and
    report.html; the command's text output is there verbatim too."""
    from dataclasses import replace

    from lcest.report import format_estimates

    _, geometry, options, result, _ = estimated
    contact = _with_extra_field(
        replace(result.contacts[0], bias_note="bias 0.8 std on y: corrected"),
        "misfit_note", "residuals are 3.1 times sigma: the noise model does not fit")
    result = replace(result, contacts=(contact,),
                     warnings=("sorted 3 out-of-order samples", "quality gate: misfit"))
    result = _with_extra_field(result, "loo_warnings", ("leave-one-out: 13 mm from the others",))
    out = tmp_path / "report"
    write_estimate_report(out, [result], geometry, options, dpi=30)
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    assert contact.fit is not None  # the misfit test ran: its verdict is reported too
    expected = [contact.fit.verdict(), contact.identifiability, "bias 0.8 std on y: corrected",
                "residuals are 3.1 times sigma: the noise model does not fit",
                "sorted 3 out-of-order samples", "quality gate: misfit",
                "leave-one-out: 13 mm from the others"]
    verdicts = md.split("## Verdicts, warnings and notes", 1)[1].split("\n## ", 1)[0]
    for text in expected:
        assert text in verdicts, text
        assert html.escape(text) in page, text
    # every line the text output prints is in the report, as printed
    for line in format_estimates([result]).splitlines():
        assert line in md and html.escape(line) in page, line


@pytest.mark.slow
def test_calibration_report_carries_held_parameters_and_every_warning(tmp_path, monkeypatch):
    """A real calibrate of the sample logs, then: a parameter held at its prior with its reason,
    a warning field unknown to the report (as leave-one-out outliers will be); each appears in
    the report's verdicts, and calibrate's whole text output is in it as printed."""
    from dataclasses import replace

    from lcest.calib.calibrate import CalibrationOptions
    from lcest.calib.report import render_text
    from lcest.calib.reportdir import write_calibration_report
    from lcest.calib.run import calibrate_logs

    monkeypatch.chdir(SAMPLES)
    logs = ["puma_ref.csv", "puma_d.csv"]
    result = calibrate_logs(logs, "puma_ruler.yaml", reference="puma_reference.yaml",
                            options=CalibrationOptions(leave_one_out=False))
    first = result.parameters[1]
    held = replace(first, held=True, reason="confounded with every log's contact point")
    result = replace(result, parameters=(result.parameters[0], held, *result.parameters[2:]))
    result = _with_extra_field(result, "warnings",
                               ("puma_ref.csv: leave-one-out prediction 13 mm from the others",))
    out = tmp_path / "calib_report"
    write_calibration_report(out, result, dpi=30)
    md, page = (out / "report.md").read_text(), (out / "report.html").read_text()
    verdicts = md.split("## Verdicts, warnings and notes", 1)[1].split("\n## ", 1)[0]
    for text in (f"Held at their prior (not determined by the data): {held.label}.",
                 f"{held.label}: confounded with every log's contact point",
                 "puma_ref.csv: leave-one-out prediction 13 mm from the others",
                 "The joint refinement converged."):
        assert text in verdicts, text
        assert html.escape(text) in page, text
    for line in render_text(result).splitlines():
        assert line in md and html.escape(line) in page, line


# ----------------------------------------------------------------------------------------------
# report.html in a real browser (headless Chromium)

#: Instrumentation put at the top of <head> of a copy of the page: collects script errors,
#: console.error calls and failed loads, and after load writes every image's size and the
#: errors into the DOM, which --dump-dom prints.
_PROBE = """<script>
window.__lcestErrors = [];
window.addEventListener('error', function (e) {
  var t = e.target;
  window.__lcestErrors.push(t && t.tagName ? 'failed to load ' + t.tagName : 'error: ' + e.message);
}, true);
var __lcestConsoleError = console.error;
console.error = function () {
  window.__lcestErrors.push('console.error: ' + Array.prototype.join.call(arguments, ' '));
  __lcestConsoleError.apply(console, arguments);
};
window.addEventListener('load', function () {
  var images = [];
  for (var i = 0; i < document.images.length; i++) {
    var im = document.images[i];
    images.push({complete: im.complete, width: im.naturalWidth, height: im.naturalHeight});
  }
  var out = document.createElement('pre');
  out.id = 'lcest-browser-check';
  out.textContent = JSON.stringify({images: images, errors: window.__lcestErrors,
                                    text: document.body.innerText.length});
  document.body.appendChild(out);
});
</script>"""


def _browser() -> str:
    """The headless browser: Debian's ``chromium`` (or Chrome).  Missing: skip, or fail on CI."""
    import os
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    reason = ("no Chromium or Chrome on PATH (Debian: apt-get install chromium; .ci/run "
              "installs it when missing)")
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"CI=true: {reason}")
    pytest.skip(reason)


def _chromium(browser: str, tmp_path: Path, *args: str) -> tuple[str, str]:
    import subprocess

    profile = tmp_path / f"profile{len(list(tmp_path.glob('profile*')))}"
    done = subprocess.run(
        [browser, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
         "--disable-extensions", "--disable-dev-shm-usage", f"--user-data-dir={profile}", *args],
        capture_output=True, text=True, timeout=300, check=False,  # a hang guard, not a limit
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout, done.stderr


def browser_check(page: Path, tmp_path: Path) -> dict:
    """Open ``page`` in headless Chromium: (1) a copy with `_PROBE` reports each image's natural
    size and every error; (2) the page itself, as is, is screenshot with console logging on.
    Returns {"images", "errors", "text", "console", "screenshot"}."""
    browser = _browser()
    probed = tmp_path / f"probed_{page.name}"
    text = page.read_text(encoding="utf-8")
    probed.write_text(text.replace("<head>", "<head>" + _PROBE, 1), encoding="utf-8")
    dom, _ = _chromium(browser, tmp_path, "--virtual-time-budget=10000", "--dump-dom",
                       probed.as_uri())
    match = re.search(r'<pre id="lcest-browser-check">(.*?)</pre>', dom, re.S)
    assert match, "the page never finished loading (no load event)"
    found = json.loads(html.unescape(match.group(1)))
    shot = tmp_path / f"{page.stem}.png"
    _, log = _chromium(browser, tmp_path, "--hide-scrollbars", "--window-size=1400,2400",
                       "--enable-logging=stderr", "--v=0", f"--screenshot={shot}", page.as_uri())
    # Chromium logs the page's console as "...:CONSOLE(line)] "message", source: ..."
    found["console"] = [line for line in log.splitlines() if ":CONSOLE" in line
                        and re.search(r"Uncaught|Error|error|Failed", line)]
    found["screenshot"] = shot
    return found


def assert_page_renders(found: dict, figures: int) -> None:
    """Every figure loaded, no error in the page or its console, a screenshot that is not blank."""
    from matplotlib.image import imread

    assert len(found["images"]) == figures, found["images"]
    for image in found["images"]:
        assert image["complete"] and image["width"] > 0 and image["height"] > 0, image
    assert found["errors"] == [] and found["console"] == [], (found["errors"], found["console"])
    assert found["text"] > 500  # tables and words, not an empty body
    pixels = imread(found["screenshot"])[..., :3]
    ink = np.mean(np.any(pixels < 0.9, axis=-1))  # share of pixels that are not white
    assert pixels.std() > 0.05 and 0.01 < ink < 0.95, (pixels.std(), ink)


def test_report_html_renders_in_a_browser(estimated, tmp_path):
    """The estimate report in headless Chromium: 3 figures load, no errors, not blank."""
    _, geometry, options, result, _ = estimated
    out = tmp_path / "report"
    write_estimate_report(out, [result], geometry, options, dpi=40)
    found = browser_check(out / "report.html", tmp_path)
    assert_page_renders(found, figures=3)
    # kept for a human to look at: LCEST_SCREENSHOTS=DIR copies it there
    import os
    import shutil

    if os.environ.get("LCEST_SCREENSHOTS"):
        shutil.copy(found["screenshot"], Path(os.environ["LCEST_SCREENSHOTS"]) / "report.png")


def test_the_browser_check_sees_a_broken_figure_and_a_script_error(estimated, tmp_path):
    """The same checks on a page with a truncated image and a failing script, and on a blank
    page: each failure is caught (a check that cannot fail proves nothing)."""
    _, geometry, options, result, _ = estimated
    out = tmp_path / "report"
    write_estimate_report(out, [result], geometry, options, dpi=40)
    page = (out / "report.html").read_text(encoding="utf-8")
    broken = tmp_path / "broken.html"
    start = page.index("data:image/png;base64,") + len("data:image/png;base64,")
    broken.write_text(page[:start] + "iVBORw0KGgo" + page[start + 4000:].replace(
        "</body>", "<script>lcestNoSuchFunction();</script></body>", 1), encoding="utf-8")
    found = browser_check(broken, tmp_path)
    assert [image["width"] for image in found["images"]].count(0) == 1
    assert any("lcestNoSuchFunction" in e for e in found["errors"]), found["errors"]
    assert any("lcestNoSuchFunction" in line for line in found["console"]), found["console"]
    with pytest.raises(AssertionError):
        assert_page_renders(found, figures=3)
    blank = tmp_path / "blank.html"
    blank.write_text("<!DOCTYPE html><html><head></head><body></body></html>", encoding="utf-8")
    found = browser_check(blank, tmp_path)
    with pytest.raises(AssertionError):
        assert_page_renders(found, figures=0)
    from matplotlib.image import imread

    assert imread(found["screenshot"]).std() < 0.01  # a white page is seen as uniform


@pytest.mark.slow
def test_calibration_report_html_renders_in_a_browser(tmp_path, monkeypatch):
    """The calibrate report (written by `lcest calibrate --report`) in headless Chromium."""
    from lcest.cli.main import main

    monkeypatch.chdir(SAMPLES)
    out = tmp_path / "calib_report"
    with pytest.raises(SystemExit) as done:
        main(["calibrate", "puma_ref.csv", "puma_d.csv", "--geometry", "puma_ruler.yaml",
              "--reference", "puma_reference.yaml", "-o", str(tmp_path / "calibrated.yaml"),
              "--report", str(out), "--no-leave-one-out"])
    assert done.value.code in (0, None)
    found = browser_check(out / "report.html", tmp_path)
    assert_page_renders(found, figures=1)
    import os
    import shutil

    if os.environ.get("LCEST_SCREENSHOTS"):
        shutil.copy(found["screenshot"], Path(os.environ["LCEST_SCREENSHOTS"]) / "calib_report.png")


def test_the_core_report_folder_knows_nothing_of_calibration() -> None:
    """Calibration's report lives with calibration (lcest.calib.reportdir), typed by its
    CalibrationResult; the core lcest.reportdir imports no lcest.calib module."""
    import ast

    tree = ast.parse((Path(__file__).resolve().parents[1] / "lcest" / "reportdir.py").read_text())
    imported = [node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
    imported += [a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names]
    assert imported and not [m for m in imported if m.startswith("lcest.calib")], imported

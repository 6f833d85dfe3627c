"""The calibration figure: drawn from the same library calibration `lcest calibrate` runs, with
each quantity on a scale that shows it.  Checked through the Axes, not pixels."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from lcest import plots
from lcest.plots import calibration as calibration_plot

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"
LOGS = ("puma_b.bag", "puma_d.csv", "puma_e.mcap", "puma_ref.csv")
K95 = 1.959963984540054


def titled(figure, start: str):
    """The one Axes of ``figure`` whose title starts with ``start``."""
    (ax,) = [ax for ax in figure.axes if ax.get_title().startswith(start)]
    return ax


@pytest.fixture(scope="module")
def sample_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("calibration_samples")
    for name in (*LOGS, "puma_ruler.yaml", "puma_reference.yaml", "puma_truth.yaml"):
        shutil.copy(SAMPLES / name, folder / name)
    return folder


def test_plot_draws_the_numbers_lcest_calibrate_prints(sample_folder, run_cli, monkeypatch):
    """`lcest plot --kind calibration` and `lcest calibrate` on the same inputs: every drawn
    point change, 95 % bar and parameter change equals calibrate's JSON, and the re-estimate
    with the calibrated file lands on the calibrated points (it was 2-3 mm off, more than a std,
    when the plot ran its own calibration)."""
    monkeypatch.chdir(sample_folder)
    calibrated = run_cli("calibrate", *LOGS, "--geometry", "puma_ruler.yaml", "--reference",
                         "puma_reference.yaml", "-o", "calibrated.yaml", "--json")
    assert calibrated.exit_code == 0, calibrated
    document = json.loads(calibrated.stdout)
    figures = []
    original = calibration_plot.save_figure

    def keep(figure, path, **kwargs):
        figures.append(figure)
        return original(figure, path, **kwargs)

    monkeypatch.setattr(calibration_plot, "save_figure", keep)
    drawn = run_cli("plot", *LOGS, "--geometry", "puma_ruler.yaml", "--kind", "calibration",
                    "--reference", "puma_reference.yaml", "--calibrated", "calibrated.yaml",
                    "-o", "calibration.png")
    assert drawn.exit_code == 0, drawn
    assert (sample_folder / "calibration.png").stat().st_size > 0
    (figure,) = figures
    logs = document["logs"]
    # Point changes: bar heights are calibrated minus nominal-geometry point, mm.
    ax_change = titled(figure, "Contact point moved")
    heights = np.array([patch.get_height() for patch in ax_change.patches]).reshape(-1, 3)
    want = np.array([(np.array(e["after"]) - np.array(e["before"])) * 1000 for e in logs])
    np.testing.assert_allclose(heights, want, rtol=1e-12)
    # 95 % bars of the calibrated points: 1.96 after_std (mm) per axis.
    ax_error = titled(figure, "Calibrated point against")
    bars = [c for c in ax_error.collections if len(c.get_segments())]
    half = np.array([abs(s[1][1] - s[0][1]) / 2 for c in bars for s in c.get_segments()])
    want_half = K95 * np.concatenate([e["after_std"] for e in logs]) * 1000
    np.testing.assert_allclose(half, want_half, rtol=1e-12)
    # The re-estimate with the file calibrate wrote reproduces the calibrated points.
    checks = np.concatenate([line.get_ydata() for line in ax_error.get_lines()
                             if line.get_marker() == "d"])
    assert np.all(np.abs(checks) < 0.1 * want_half / K95), checks
    # Reference point of puma_ref.csv, relative to its calibrated point.
    reference = next(e for e in logs if e.get("reference") is not None)
    refs = np.concatenate([line.get_ydata() for line in ax_error.get_lines()
                           if line.get_marker() == "X"])
    np.testing.assert_allclose(
        refs, (np.array(reference["reference"]) - np.array(reference["after"])) * 1000, rtol=1e-12
    )
    # Parameters: the changes calibrate reports, mm and deg on their own axes.
    by_label = {p["parameter"]: p for p in document["calibration"]["parameters"] if p["free"]}
    # Angles are tangents of the tilt: shown in degrees as calibrate's text prints them.
    for title, unit, to_unit in (("Length", "m", lambda v: v * 1000.0),
                                 ("Angle", "rad (tangent of the tilt)",
                                  lambda v: math.degrees(math.atan(v)))):
        ax = titled(figure, title)
        names = [t.get_text() for t in ax.get_yticklabels()]
        assert names and all(by_label[n]["unit"] == unit for n in names)
        xs = {round(line.get_ydata()[0]): float(line.get_xdata()[0])
              for line in ax.get_lines() if line.get_marker() == "o"}
        for y, name in enumerate(names):
            assert xs[y] == pytest.approx(to_unit(by_label[name]["offset"]), rel=1e-12)
    # ... and as `lcest calibrate` prints them: "-3.100 deg" is what the marker says.
    text = run_cli("calibrate", *LOGS, "--geometry", "puma_ruler.yaml", "--reference",
                   "puma_reference.yaml", "-o", "calibrated2.yaml", "--no-leave-one-out")
    printed = {line.split()[0]: float(line.split()[1]) for line in text.stdout.splitlines()
               if line.startswith("forearm_edge.")}
    for title in ("Length", "Angle"):
        ax = titled(figure, title)
        names = [t.get_text() for t in ax.get_yticklabels()]
        xs = {round(line.get_ydata()[0]): float(line.get_xdata()[0])
              for line in ax.get_lines() if line.get_marker() == "o"}
        for y, name in enumerate(names):
            assert xs[y] == pytest.approx(printed[name], abs=0.006)  # printed to 0.01 / 0.001
    # Residuals before and after, per log.
    ax_rms = titled(figure, "Residual distance")
    heights = np.array([patch.get_height() for patch in ax_rms.patches]).reshape(2, -1)
    np.testing.assert_allclose(
        heights, np.array([[e["rms_before"] for e in logs], [e["rms_after"] for e in logs]]) * 1000,
        rtol=1e-12,
    )


def test_plot_takes_calibrates_f_scale_in_metres(sample_folder, run_cli, monkeypatch):
    """--f-scale means metres for estimate, plot and calibrate alike: the calibration figure
    passes it to the calibration it draws."""
    from lcest.estimate import EstimateOptions
    from lcest.plots.calibration import calibration_options

    assert calibration_options(EstimateOptions(loss="huber", f_scale=0.001)).f_scale == 0.001
    assert calibration_options(EstimateOptions()).f_scale is None
    monkeypatch.chdir(sample_folder)
    result = run_cli("plot", *LOGS, "--geometry", "puma_ruler.yaml", "--reference",
                     "puma_reference.yaml", "--kind", "calibration", "--loss", "huber",
                     "--f-scale", "0.001", "-o", "x.png")
    assert result.exit_code == 0, result.stderr
    assert (sample_folder / "x.png").stat().st_size > 0


def _calibration_data(*, truth: bool, reference: bool) -> plots.CalibrationPlotData:
    """Ruler offsets of centimetres against millimetre errors, as in the paper."""
    after = np.array([0.66, -0.19, 0.71])
    points = (
        plots.CalibrationPoint(
            "ref.csv", "forearm_edge", before=after + np.array([0.01, 0.0, -0.04]), after=after,
            after_std=np.array([0.001, 0.002, 0.0005]),
            reference=after + np.array([0.001, -0.001, 0.0]) if reference else None,
            truth=after + np.array([0.0005, 0.0, 0.0]) if truth else None),
        plots.CalibrationPoint(
            "b.bag", "forearm_edge", before=after + np.array([-0.02, 0.003, -0.03]),
            after=after + 0.1, after_std=np.array([0.001, 0.003, 0.001]),
            truth=after + 0.1 + np.array([0.0, 0.0021, 0.0]) if truth else None),
    )
    parameters = (
        plots.CalibrationParameterBar("forearm_edge.point.x", "length", -0.025, 0.0004, 0.03,
                                      held=False),
        plots.CalibrationParameterBar("forearm_edge.point.y", "length", 0.0, 0.03, 0.03,
                                      held=True, reason="confounded with the contact points"),
        plots.CalibrationParameterBar("forearm_edge.direction.x", "angle", math.radians(-2.5),
                                      math.radians(0.1), math.radians(5), held=False),
    )
    return plots.CalibrationPlotData(
        points=points, parameters=parameters,
        singular_values=np.array([1e4, 3e3, 900.0, 300.0, 30.0, 12.0, 0.2]),
        singular_threshold=1.0, motion_information=np.array([1e5, 2.0, 0.01]),
        motion_threshold=0.1, converged=True,
        confounds=("link3 edge offset along y is confounded with each log's contact point",),
        residuals=(plots.LogResidual("ref.csv", "forearm_edge", 0.0015, 0.0003),
                   plots.LogResidual("b.bag", "forearm_edge", 0.0012, 0.0004)),
    )


def _figure(data):
    with plots.plot_style():
        return plots.build_calibration_figure(data, plots.FigureOptions(size=(13, 11), dpi=60),
                                              title="Calibration of ruler.yaml")


def test_millimetre_errors_get_their_own_scale_beside_the_centimetre_changes():
    figure = _figure(_calibration_data(truth=True, reference=True))
    ax_change = titled(figure, "Contact point moved")
    ax_error = titled(figure, "Calibrated point against")
    low, high = ax_change.get_ylim()
    # calibrated minus nominal: (-10, 0, +40) and (+120, +97, +130) mm
    assert low <= -10.0 and high >= 130.0 - 1e-9
    low, high = ax_error.get_ylim()
    # scaled to the 95 % bars (up to 5.9 mm) and the 2.1 mm truth offset, not to centimetres
    assert 5.8 < high < 12.0 and -12.0 < low < -5.8
    truth = np.concatenate([line.get_ydata() for line in ax_error.get_lines()
                            if line.get_marker() == "P"])
    np.testing.assert_allclose(truth, [0.5, 0.0, 0.0, 0.0, 2.1, 0.0], atol=1e-9)
    assert "truth" in ax_error.get_title() and "reference" in ax_error.get_title()


def test_no_truth_is_promised_when_none_is_given():
    figure = _figure(_calibration_data(truth=False, reference=False))
    ax_error = titled(figure, "Calibrated point")
    assert ax_error.get_title().endswith("(no reference or truth given)")
    texts = [ax.get_title() for ax in figure.axes if ax is not ax_error]
    texts += [figure._suptitle.get_text()]
    texts += [t.get_text() for ax in figure.axes if ax.get_legend()
              for t in ax.get_legend().get_texts()]
    assert not [t for t in texts if "truth" in t.lower()], texts
    # with a reference only, the title names the reference, still no truth
    figure = _figure(_calibration_data(truth=False, reference=True))
    title = titled(figure, "Calibrated point against").get_title()
    assert "reference" in title and "truth" not in title


def test_millimetres_and_degrees_are_on_separate_axes_with_their_units():
    data = _calibration_data(truth=False, reference=True)
    figure = _figure(data)
    ax_len, ax_ang = titled(figure, "Length parameters"), titled(figure, "Angle parameters")
    assert ax_len.get_xlabel() == "change from nominal (mm)"
    assert ax_ang.get_xlabel() == "change from nominal (deg)"
    assert [t.get_text() for t in ax_len.get_yticklabels()] == [
        "forearm_edge.point.y", "forearm_edge.point.x"]
    assert [t.get_text() for t in ax_ang.get_yticklabels()] == ["forearm_edge.direction.x"]
    markers = {round(line.get_ydata()[0]): line for line in ax_len.get_lines()
               if line.get_marker() == "o"}
    assert markers[1].get_xdata()[0] == pytest.approx(-25.0)
    assert markers[0].get_color() == "0.6"  # held at its prior: grey
    assert "held at prior (not determined)" in [t.get_text() for t in ax_len.get_legend().get_texts()]
    (angle,) = [line for line in ax_ang.get_lines() if line.get_marker() == "o"]
    assert angle.get_xdata()[0] == pytest.approx(math.degrees(math.atan(math.radians(-2.5))))
    assert "confounded" in figure._suptitle.get_text()


def test_the_spectrum_has_integer_ticks_and_unitless_thresholds():
    figure = _figure(_calibration_data(truth=False, reference=False))
    ax_sv = titled(figure, "Identifiability")
    figure.canvas.draw()
    ticks = [t for t in ax_sv.get_xticks() if ax_sv.get_xlim()[0] <= t <= ax_sv.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks), ticks
    assert ax_sv.get_yscale() == "log"
    assert "unitless" in ax_sv.get_ylabel()
    thresholds = sorted(line.get_ydata()[0] for line in ax_sv.get_lines()
                        if str(line.get_label()).startswith("threshold"))
    assert thresholds == [0.1, 1.0]
    hollow = [line for line in ax_sv.get_lines()
              if line.get_markerfacecolor() == "none" and len(line.get_ydata())]
    assert sorted(float(v) for line in hollow for v in line.get_ydata()) == [0.01, 0.2]

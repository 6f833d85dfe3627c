"""lcest.units (the one formatting module) and the words built on it: lengths in mm, angles in
deg, undetermined as "undetermined" in text and null in JSON, a plane's std as an offset and two
tilts, its weakest direction as a parameter combination, one status word per parameter."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from lcest import units
from lcest.report import format_contact, parameter_std_text, weak_parts
from lcest.results import ContactEstimate


def test_lengths_angles_and_undetermined() -> None:
    assert units.mm(0.00618) == "6.180 mm"
    assert units.mm(6.18e-6, significant=True) == "0.00618 mm"  # never "um" beside mm
    assert units.mm(-1e-9, digits=2, signed=True) == "+0.00 mm"  # no "-0.00"
    assert units.mm(math.inf) == units.mm(None) == units.mm(math.nan) == "undetermined"
    assert units.deg(5.0, significant=True) == "5 deg"
    assert units.rad_as_deg(math.pi / 2) == "90.000 deg"
    assert units.number(math.inf) == "undetermined"
    assert units.vector([1e-9, -1e-9, 0.5], digits=2) == "(+0.00, +0.00, +0.50)"
    assert units.vector([math.inf, 1.0]) == "(undetermined, +1.0000)"
    assert units.mm_list([1e-4, math.inf]) == "0.1, undetermined mm"
    assert units.mm_list([math.inf]) == "undetermined"


def test_tilts_are_angles_of_tangents() -> None:
    # a 5 deg prior is stored as its tangent: printed as 5 deg, not 5.01 (tan * 180 / pi)
    assert units.tilt_deg(math.tan(math.radians(5.0))) == pytest.approx(5.0, abs=1e-12)
    assert units.deg(units.tilt_deg(math.tan(math.radians(5.0))), significant=True) == "5 deg"
    assert units.tilt_deg(math.inf) == math.inf


def test_json_numbers_turn_non_finite_into_null() -> None:
    value = units.json_numbers(np.array([[1.0, np.inf], [np.nan, -2.0]]))
    assert value == [[1.0, None], [None, -2.0]]
    assert json.dumps(value, allow_nan=False)
    assert units.finite_or_none(np.float64(np.inf)) is None
    assert units.finite_or_none(3) == 3.0
    assert units.json_numbers(None) is None and units.json_numbers(np.int64(4)) == 4


def test_combination_names_parameters_not_world_axes() -> None:
    assert units.combination([0.0, -1.0, 0.0], ("tilt_1", "tilt_2", "offset")) == "+1.00 tilt_2"
    mixed = units.combination([0.6, 0.0, -0.8], ("tilt_1", "tilt_2", "offset"))
    assert mixed == "-0.60 tilt_1 +0.80 offset"


def _plane(weak: list[float], std: list[float]) -> ContactEstimate:
    return ContactEstimate(
        name="probe", link="link6", environment="plane", shape_type="point", samples_used=100,
        covariance=np.diag(np.square(std)), std=np.array(std),
        parameter_names=("tilt_1", "tilt_2", "offset"), rms_residual=3e-4, sigma=3e-4,
        sigma_source="residuals", condition=1e4, eigenvalues=np.array([1e-4, 0.1, 1.0]),
        weak_direction=np.array(weak), weak_std=float(np.sqrt(np.square(weak) @ np.square(std))),
        identifiable=True, identifiability="identifiable",
        plane=(np.array([0.0, 1.0, 0.0]), -0.15),
    )


def test_a_planes_std_is_an_offset_and_two_tilts() -> None:
    contact = _plane([0.0, 1.0, 0.0], [2e-4, math.radians(0.066), 9.45e-6])
    text = "\n".join(format_contact(contact))
    assert "std           offset 0.00945 mm, tilt_1 0.0115 deg, tilt_2 0.066 deg" in text
    assert "weakest combination +1.00 tilt_2 (least explored by the motion), std 0.066 deg" in text
    assert "mostly" not in text and "world direction" not in text
    # a combination of a tilt and the offset has no single unit: it says so
    direction, std = weak_parts(_plane([0.6, 0.0, 0.8], [1e-3, 1e-3, 1e-3]))
    assert direction == "combination +0.60 tilt_1 +0.80 offset" and "mixed" in std
    assert parameter_std_text(("tilt_1", "tilt_2", "shift_1", "shift_2"),
                              [math.inf, 0.0, 1e-4, 2e-4]) == (
        "shift_1 0.1 mm, shift_2 0.2 mm, tilt_1 undetermined, tilt_2 0 deg")


def _parameter(label: str, *, held: bool = False, free: bool = True) -> SimpleNamespace:
    return SimpleNamespace(label=label, held=held, free=free, kind="angle",
                           offset=math.tan(math.radians(1.0)), std=math.inf,
                           prior_std=math.tan(math.radians(5.0)), reason="", note="")


def test_one_status_word_and_the_held_combination_named() -> None:
    from lcest.calib.report import parameter_status

    confound = SimpleNamespace(parameters=("e.point.y", "e.direction.x"), weights=(0.8, -0.6),
                               words="w", recommendation="r", data_std=math.inf)
    held, moved, other = (_parameter("e.point.y", held=True), _parameter("e.direction.x"),
                          _parameter("e.direction.y"))
    fixed = _parameter("e.radius", free=False)
    result = SimpleNamespace(parameters=(held, moved, other, fixed), confounds=(confound,),
                             logs=(), excluded=(), environment_gaps=(), converged=True, nfev=3,
                             message="")
    assert parameter_status(held, result) == "held at prior"
    assert parameter_status(other, result) == "refined"
    assert parameter_status(fixed, result) == "fixed"
    assert parameter_status(moved, result) == (
        "refined (combination held: +0.80 e.point.y -0.60 e.direction.x)")


def test_report_tables_use_the_same_words_and_the_priors_as_given() -> None:
    from pathlib import Path

    from lcest.calib.reportdir import calibration_sections
    from lcest.calib.run import calibrate_logs

    samples = Path(__file__).resolve().parents[1] / "sample_logs"
    result = calibrate_logs([samples / "puma_ref.csv", samples / "puma_d.csv"],
                            samples / "puma_ruler.yaml")
    table = next(t for s in calibration_sections(result) if s.title == "Shape parameters"
                 for t in s.tables)
    statuses = {row[4] for row in table.rows}
    assert "free" not in statuses and statuses <= {"refined", "held at prior", "fixed"} | {
        s for s in statuses if s.startswith("refined (combination held: ")}
    priors = {row[0]: row[3] for row in table.rows}
    # puma_ruler.yaml: prior {point: 0.03, direction_deg: 5}: printed as given, not 5.01 deg
    assert priors["forearm_edge.direction.x"] == "5 deg"
    assert priors["forearm_edge.point.x"] == "30 mm"

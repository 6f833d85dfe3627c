"""What calibrate reports for plane (and line) contacts: a distance in mm and a tilt in deg.

A probe tip touches three planes (synthetic link poses, as in test_plane.py).  Besides random
turns, the link turns about an in-plane axis in step with where the tip is on the plane, so the
ruler's tip error tilts the plane fitted with the nominal geometry by about a degree.  The change
calibrate reports (nominal plane -> calibrated plane) must match the change from the nominal plane
to the true plane within 3 of its reported std, in the units the report names.
"""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, CalibrationResult, calibrate
from lcest.calib.problem import Session
from lcest.calib.report import (
    feature_change,
    feature_std,
    log_document,
    render_text,
    result_document,
)
from lcest.calib.reportdir import calibration_sections
from scipy.spatial.transform import Rotation

from lcest.shapes import ContactSpec, Point, Prior

TIP = np.array([0.02, -0.01, 0.15])  # true probe tip, link frame (m)
RULER_ERROR = np.array([0.004, -0.003, 0.006])  # ruler tip - true tip (m)
NOISE = 1e-4  # metres, along the plane normal
PLANES = [(np.array([0.0, 0.0, 1.0]), 0.7), (np.array([1.0, 0.2, 0.1]), 0.5),
          (np.array([0.0, 1.0, 0.3]), -0.2)]


def session(name: str, normal: np.ndarray, offset: float, seed: int) -> Session:
    """Tip on the plane n.x = offset; the link turns by 6 rad/m of in-plane travel about an
    in-plane axis (a systematic tilt of the nominal fit), plus random turns."""
    rng = np.random.default_rng(seed)
    n = 600
    basis = np.linalg.svd(normal[None])[2][1:]  # two in-plane unit vectors
    where = rng.uniform(-0.1, 0.1, size=(n, 2))
    systematic = Rotation.from_rotvec(6.0 * where[:, :1] * basis[1])
    rotations = (systematic * Rotation.from_rotvec(rng.normal(scale=0.3, size=(n, 3)))).as_matrix()
    tips = offset * normal + where @ basis + rng.normal(scale=NOISE, size=(n, 1)) * normal
    translations = tips - np.einsum("nij,j->ni", rotations, TIP)
    return Session(name, {"probe": (rotations, translations)})


@pytest.fixture(scope="module")
def plane_result() -> CalibrationResult:
    sessions = [session(f"plane{k}.csv", n / np.linalg.norm(n), h, seed=k)
                for k, (n, h) in enumerate(PLANES)]
    ruler = ContactSpec("probe", "link6", Point(point=TIP + RULER_ERROR), "plane",
                        prior=Prior(point=0.01))
    return calibrate([ruler], sessions, [], CalibrationOptions(leave_one_out=True))


def test_plane_change_is_an_offset_in_metres_and_a_tilt_in_degrees(
    plane_result: CalibrationResult,
) -> None:
    assert plane_result.converged
    for item, (normal, offset) in zip(plane_result.logs, PLANES):
        truth = np.concatenate([normal / np.linalg.norm(normal), [offset]])
        to_truth = feature_change("plane", item.before, truth)
        assert to_truth.tilt_deg is not None and to_truth.tilt_deg > 0.3  # the test has a tilt
        entry = log_document(item)
        std = entry["std"]
        assert set(std) == {"offset", "normal_tilt_deg"} and len(std["normal_tilt_deg"]) == 2
        assert std["offset"] < 1e-3 and max(std["normal_tilt_deg"]) < 0.1
        tilt_std = math.hypot(*std["normal_tilt_deg"])
        assert abs(entry["change"]["tilt_deg"] - to_truth.tilt_deg) < 3 * tilt_std, entry
        assert abs(entry["change"]["offset"] - to_truth.distance) < 3 * std["offset"], entry
        assert entry["shift"] == pytest.approx(abs(entry["change"]["offset"]))
        # leave-one-out: geometry from the other two planes, the same kind of change
        loo = entry["leave_one_out"]["change_from_calibrated"]
        assert set(loo) == {"offset", "tilt_deg"}
        assert entry["leave_one_out"]["distance_to_calibrated"] == pytest.approx(abs(loo["offset"]))


def _mm2(metres: float) -> str:
    """Millimetres to 2 decimals, signed, rounded first (never "-0.00")."""
    return f"{round(metres * 1000, 2) + 0.0:+.2f}"


def test_text_and_report_tables_name_each_unit(plane_result: CalibrationResult) -> None:
    text = render_text(plane_result)
    documents = [log_document(item) for item in plane_result.logs]
    assert re.search(r"\bmoved\b.*rms before mm +rms after mm +LOO", text)
    for entry in documents:
        change = entry["change"]
        cell = f"offset {_mm2(change['offset'])} mm, tilt {change['tilt_deg']:.3f} deg"
        line = next(row for row in text.splitlines() if row.startswith(entry["log"]))
        assert cell in line
        loo = entry["leave_one_out"]["change_from_calibrated"]
        assert line.endswith(f"offset {_mm2(loo['offset'])} mm, tilt {loo['tilt_deg']:.3f} deg")
    section = next(s for s in calibration_sections(plane_result) if s.title == "Contact points per log")
    rows = section.tables[0].rows
    for row, item, entry in zip(rows, plane_result.logs, documents):
        nominal, calibrated, std, moved = row[2:6]
        assert nominal.startswith("normal (") and nominal.endswith(f"offset {item.before[3]:+.4f} m")
        assert calibrated.endswith(f"offset {item.after[3]:+.4f} m")
        offset_std, tilt_std = entry["std"]["offset"], entry["std"]["normal_tilt_deg"]
        assert std == (f"offset {offset_std * 1000:.3g} mm; normal tilt "
                       f"{tilt_std[0]:.3g}, {tilt_std[1]:.3g} deg")
        assert moved.startswith("offset ") and moved.endswith(" deg") and "∞" not in moved
        assert row[6] == "n/a"  # a plane has no reference point
    assert result_document(plane_result)["logs"] == documents


def test_feature_changes_of_lines_points_and_turned_planes() -> None:
    """Plain geometry: a move along a line is no move; a plane with its normal turned is the
    same plane; a point's change is its distance."""
    line = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 1.0])
    along = line + np.array([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    assert feature_change("line", line, along).distance == pytest.approx(0.0, abs=1e-15)
    tilted = np.array([0.1, 0.202, 0.4, 0.0, math.sin(math.radians(2)), math.cos(math.radians(2))])
    change = feature_change("line", line, tilted)
    assert change.distance == pytest.approx(0.002) and change.tilt_deg == pytest.approx(2.0)
    flipped = -tilted.copy()
    flipped[:3] = tilted[:3]  # the same line, direction reversed
    assert feature_change("line", line, flipped).tilt_deg == pytest.approx(2.0)
    plane = np.array([0.0, 0.0, 1.0, 0.08])
    assert feature_change("plane", plane, -plane).distance == pytest.approx(0.0)
    assert feature_change("plane", plane, -plane).tilt_deg == pytest.approx(0.0)
    raised = feature_change("plane", plane, np.array([0.0, 0.0, -1.0, -0.0815]))
    assert raised.distance == pytest.approx(0.0015) and raised.tilt_deg == pytest.approx(0.0)
    point = feature_change("point", np.zeros(3), np.array([0.003, 0.004, 0.0]))
    assert point.distance == pytest.approx(0.005) and point.tilt_deg is None
    assert feature_std("line", np.array([1e-4, 2e-4, math.tan(math.radians(0.5)), 0.0])) == {
        "point": [1e-4, 2e-4], "direction_tilt_deg": [pytest.approx(0.5), 0.0]}

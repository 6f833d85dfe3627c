"""Leave-one-out: a log whose contact is not where the others' calibration puts it is named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from lcest.calib.calibrate import LOO_DISAGREES, CalibrationOptions, calibrate, loo_disagreeing
from lcest.calib.problem import ReferencePoint
from lcest.calib.report import loo_warnings, render_text, result_document
from lcest.calib.sessions import session_from_joint_log

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

from .conftest import NOISE_DEG, TRUE_POINT, PumaExperiment, session_truth

#: The odd log touched the forearm with another edge than the others (turned 5 degrees within
#: the link's x-z plane): a contact the shape does not describe, whose residuals are white.
TILT_DEG = 5.0


def _odd_session(true: object, ruler: object) -> object:
    truth = session_truth(1)
    truth["name"] = "odd"
    truth["shape"] = {"type": "edge", "point": TRUE_POINT.tolist(),
                      "direction": [float(np.sin(np.radians(TILT_DEG))), 0.0,
                                    float(np.cos(np.radians(TILT_DEG)))]}
    truth["motion"]["start"] = {"joint1": 0.2, "joint2": -0.45, "joint3": 2.75}  # type: ignore[index]
    sim = simulate(true, truth_from_dict({"lcest": 1, "sessions": [truth]}),  # type: ignore[arg-type]
                   SimulationOptions(samples=1000, noise_deg=NOISE_DEG, seed=41))
    joint_log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                         LogSource(path="odd.csv", format="csv"))
    return session_from_joint_log(joint_log, ruler, name="odd.csv")  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def odd_result(puma_experiment: PumaExperiment, puma_sessions: list[object]) -> object:
    true = load_geometry(puma_experiment.true_yaml)
    ruler = load_geometry(puma_experiment.ruler_yaml)
    refs = [ReferencePoint("session3", "forearm_edge", puma_experiment.truth_points[3], 0.002)]
    sessions = [*puma_sessions, _odd_session(true, ruler)]
    # the misfit test (lcest.fit) off: the check under test is the leave-one-out one (with it
    # on, the odd log's residuals fail that test and it is left out of the fit before).  Not
    # whitened (calib.whitening): the whitened fit gives the odd log more weight, so removing it
    # moves the geometry more and its leave-one-out z drops from 25.6 to 5.5, beside session0's
    # 5.9 (inflated in both by the odd log in session0's leave-one-out fit), and both are named.
    # With the misfit test on (the default) the whitened calibration leaves it out (below).
    return calibrate(ruler.contacts, sessions, refs,  # type: ignore[arg-type]
                     CalibrationOptions(check_fit=False, whiten=False))


def test_the_odd_log_is_named_and_the_others_are_not(odd_result: object) -> None:
    result = odd_result
    assert [item.log for item in loo_disagreeing(result.logs)] == ["odd.csv"]  # type: ignore[attr-defined]
    odd = next(item for item in result.logs if item.log == "odd.csv")  # type: ignore[attr-defined]
    assert odd.loo_z > 3 * LOO_DISAGREES
    (warning,) = loo_warnings(result)  # type: ignore[arg-type]
    assert warning.startswith("odd.csv:") and "slip" in warning and "topic" in warning
    text = render_text(result)  # type: ignore[arg-type]
    assert f"warning: {warning}" in text
    document = json.loads(json.dumps(result_document(result)))  # type: ignore[arg-type]
    assert document["calibration"]["warnings"] == [warning]
    flags = {item["log"]: item["leave_one_out"]["disagrees"] for item in document["logs"]}
    assert flags == {"session0": False, "session1": False, "session2": False, "session3": False,
                     "odd.csv": True}
    entry = next(item for item in document["logs"] if item["log"] == "odd.csv")["leave_one_out"]
    assert entry["from_calibrated_geometry"] > 3 * entry["combined_std"] > 0


def test_with_the_misfit_test_the_odd_log_is_left_out_or_named(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    true = load_geometry(puma_experiment.true_yaml)
    ruler = load_geometry(puma_experiment.ruler_yaml)
    refs = [ReferencePoint("session3", "forearm_edge", puma_experiment.truth_points[3], 0.002)]
    result = calibrate(ruler.contacts, [*puma_sessions, _odd_session(true, ruler)], refs,  # type: ignore[arg-type]
                       CalibrationOptions())
    named = {item.log for item in result.excluded} | {
        item.log for item in loo_disagreeing(result.logs)}
    assert named == {"odd.csv"}


def test_consistent_logs_are_not_named(puma_experiment: PumaExperiment,
                                       puma_sessions: list[object]) -> None:
    """The four simulated logs agree: every leave-one-out shift within LOO_DISAGREES std."""
    ruler = load_geometry(puma_experiment.ruler_yaml)
    refs = [ReferencePoint("session3", "forearm_edge", puma_experiment.truth_points[3], 0.002)]
    result = calibrate(ruler.contacts, puma_sessions, refs, CalibrationOptions())  # type: ignore[arg-type]
    assert all(item.loo_z is not None and item.loo_z < LOO_DISAGREES for item in result.logs)
    assert loo_warnings(result) == []


def test_the_report_folder_carries_the_warning(odd_result: object, tmp_path: Path) -> None:
    from lcest.calib.reportdir import write_calibration_report

    folder = write_calibration_report(tmp_path / "report", odd_result)
    (warning,) = loo_warnings(odd_result)  # type: ignore[arg-type]
    report = json.loads((folder / "report.json").read_text())
    assert warning in json.dumps(report)
    assert "odd.csv" in (folder / "report.md").read_text()
    assert "disagrees with the others" in (folder / "report.md").read_text()


"""The paper's experiment, simulated: PUMA 560 link-3 edge, ruler geometry centimetres off.

Truth comes from seeded simulations (tests/calib/conftest.py); tolerances are those of the issue
(4 mm per contact point, 2 mm / 0.5 deg for the edge) and of the paper (3.4 cm -> 0.4 cm).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, CalibrationResult, calibrate
from lcest.calib.problem import ReferencePoint

from lcest.geometry import load_geometry
from lcest.shapes import Edge

from .conftest import ALONG, TRUE_DIRECTION, TRUE_POINT, PumaExperiment


def run(experiment: PumaExperiment, sessions: list[object], *, reference: bool,
        **options: object) -> CalibrationResult:
    ruler = load_geometry(experiment.ruler_yaml)
    refs = (
        [ReferencePoint(experiment.names[3], "forearm_edge", experiment.truth_points[3], 0.002)]
        if reference else []
    )
    opts = CalibrationOptions(**{"leave_one_out": False, **options})  # type: ignore[arg-type]
    return calibrate(ruler.contacts, sessions, refs, opts)  # type: ignore[arg-type]


def line_offset(edge: Edge, along: float) -> np.ndarray:
    """Offset (link frame) of the calibrated edge from the true one at ``along`` on the true edge."""
    true_point = TRUE_POINT + along * TRUE_DIRECTION
    w = true_point - edge.point
    nearest = edge.point + (w @ edge.direction) * edge.direction
    return np.asarray(nearest - true_point)


def test_ruler_geometry_is_centimetres_off(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    result = run(puma_experiment, puma_sessions, reference=True)
    before = [np.linalg.norm(log.before - truth)
              for log, truth in zip(result.logs, puma_experiment.truth_points)]
    assert min(before) > 0.02, before  # the paper: 3.4 cm


def test_with_a_reference_every_point_and_the_edge_are_recovered(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    result = run(puma_experiment, puma_sessions, reference=True)
    assert result.converged
    assert not result.confounds and not result.environment_gaps
    after = [np.linalg.norm(log.after - truth)
             for log, truth in zip(result.logs, puma_experiment.truth_points)]
    assert max(after) < 0.004, after
    edge = result.contacts[0].shape
    assert isinstance(edge, Edge)
    angle = math.degrees(math.acos(min(1.0, abs(float(edge.direction @ TRUE_DIRECTION)))))
    assert angle < 0.5
    for along in (min(ALONG), max(ALONG)):
        assert np.linalg.norm(line_offset(edge, along)) < 0.002
    # residuals fall to the joint-noise level (0.02 deg on ~0.5 m: ~0.2 mm)
    for log in result.logs:
        assert log.rms_after < 0.25 * log.rms_before
        assert log.rms_after < 3e-4


def test_without_a_reference_the_out_of_plane_offset_is_held_and_named(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    result = run(puma_experiment, puma_sessions, reference=False)
    assert result.converged
    held = [p for p in result.parameters if p.held]
    assert [p.name for p in held] == ["point.y"]
    # at the prior mean (the ruler value) to a few micrometres, not fitted to noise (which pulls
    # it by centimetres when the samples are not blinded to it)
    assert abs(held[0].offset) < 1e-4
    assert held[0].std == pytest.approx(0.03, rel=0.01)  # as uncertain as the prior says
    assert len(result.confounds) == 1
    words = result.confounds[0].words
    assert words == (
        "link3 edge offset along y is confounded with each log's contact point along the "
        "joint 2/3 axis"
    )
    assert "reference contact point" in result.confounds[0].recommendation
    assert "link3 edge offset along y" in held[0].reason
    # the in-plane components are still refined: offset along link x and the tilt within the plane
    edge = result.contacts[0].shape
    assert isinstance(edge, Edge)
    for along in (min(ALONG), max(ALONG)):
        assert abs(line_offset(edge, along)[0]) < 0.002
    # every log's point is off only by the ruler's 1 cm out of plane
    for log, truth in zip(result.logs, puma_experiment.truth_points):
        assert np.linalg.norm(log.after - truth) < 0.0105


def test_held_offset_exits_the_quality_gate_when_named_explicitly(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    result = run(puma_experiment, puma_sessions, reference=False, free=("point", "direction"),
                 explicit_free=("point.y",))
    assert result.undetermined_explicit == ("forearm_edge.point.y",)


def test_fixed_parameters_stay_at_nominal(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    result = run(puma_experiment, puma_sessions, reference=True, free=("point.x",))
    moved = {p.name: p.offset for p in result.parameters}
    assert moved["direction.x"] == 0.0 and moved["direction.y"] == 0.0 and moved["point.y"] == 0.0
    assert moved["point.x"] != 0.0


def test_leave_one_out_shows_what_the_reference_log_contributes(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    result = run(puma_experiment, puma_sessions[:3] + puma_sessions[3:], reference=True,
                 leave_one_out=True)
    distances = [float(np.linalg.norm(log.loo - log.after)) for log in result.logs]  # type: ignore[operator]
    # logs other than the reference generalise: geometry from the other three predicts them
    assert max(distances[:3]) < 0.002, distances
    # without the reference log the out-of-plane offset falls back to the ruler's (1 cm off)
    assert 0.005 < distances[3] < 0.015, distances


def test_a_log_at_rest_is_left_out_and_named(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    from lcest.calib.sessions import session_from_joint_log

    from lcest.jointlog import JointLog, LogSource

    sim = puma_experiment.simulated[1]
    rng = np.random.default_rng(7)
    still = sim.clean_position[:1].repeat(500, axis=0)  # type: ignore[attr-defined]
    still = still + rng.normal(scale=math.radians(0.02), size=still.shape)
    joint_log = JointLog(
        stamps_ns=sim.stamps_ns[:500], joint_names=sim.joint_names, position=still,  # type: ignore[attr-defined]
        velocity=None, effort=None, source=LogSource(path="rest", format="csv"),
    )
    rest = session_from_joint_log(joint_log, load_geometry(puma_experiment.ruler_yaml), name="rest")
    result = run(puma_experiment, [*puma_sessions[:3], rest], reference=False)
    # left out and named, so it cannot drag the shape or its own point (by kilometres, it did)
    assert list(result.motionless) == ["rest"]
    assert result.motionless["rest"].startswith("the robot did not move (link3 turned")
    assert [item.log for item in result.logs] == ["session0", "session1", "session2"]
    assert not result.environment_gaps
    without = run(puma_experiment, list(puma_sessions[:3]), reference=False)
    for p, q in zip(result.parameters, without.parameters):
        assert p.offset == q.offset and p.held == q.held


def test_with_one_log_held_parameters_stay_at_the_prior(run_cli: object, tmp_path: Path) -> None:
    """One sample log determines little: what it cannot determine is held, and held means the
    nominal value (change 0, said so), not millimetres fitted within the determined combinations
    (point.x moved -11.5 mm while "held at prior"); the log's fit stays as good."""
    samples = Path(__file__).resolve().parents[2] / "sample_logs"
    out = tmp_path / "one.yaml"
    result = run_cli(  # type: ignore[operator]
        "calibrate", samples / "puma_ref.csv", "--geometry", samples / "puma_ruler.yaml",
        "-o", out, "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)
    held = [p for p in document["calibration"]["parameters"] if p["held_at_prior"]]
    assert {p["name"] for p in held} == {"point.x", "point.y"}
    assert all(p["offset"] == 0.0 for p in held)
    (log,) = document["logs"]
    assert log["rms_after"] < 0.35e-3  # 0.33 mm, as when the held parameters could move
    text = run_cli(  # type: ignore[operator]
        "calibrate", samples / "puma_ref.csv", "--geometry", samples / "puma_ruler.yaml",
        "-o", out)
    lines = [line for line in text.stdout.splitlines() if "held at prior" in line]
    assert len(lines) == 2 and all("+0.00 mm" in line for line in lines)

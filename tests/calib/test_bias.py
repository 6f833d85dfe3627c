"""Errors-in-variables bias: a Monte Carlo over seeded PUMA experiments (tests/calib/conftest.py).

Joint noise enters the link poses nonlinearly, so the MAP optimum itself is off along the weakly
explored in-plane offset + tilt direction by ``sigma_q^2``, while its std shrinks with
``sigma_q / sqrt(N)``.  At 0.05 deg and 500 samples per log the uncorrected estimate is about
three std off; after the correction the mean z-score must be within the Monte Carlo's reach of 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, calibrate
from lcest.calib.params import ShapeModel
from lcest.calib.problem import ReferencePoint
from lcest.calib.sessions import session_from_joint_log

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

from .conftest import CONFIGS, TRUE_DIRECTION, TRUE_POINT, PumaExperiment, session_truth

NOISE_DEG = 0.05
SAMPLES = 1000
RUNS = 8


def true_offsets(shape: ShapeModel) -> np.ndarray:
    """The true edge in the ruler's parametrisation: (point.x, point.y, direction.x, direction.y).

    The point is the true edge's crossing of the plane through the nominal point across the
    nominal direction (the gauge along the edge is not a parameter); directions are tangents.
    """
    nominal = shape.nominal
    u0 = np.asarray(nominal.direction, dtype=np.float64)  # type: ignore[attr-defined]
    u0 = u0 / np.linalg.norm(u0)
    p0 = np.asarray(nominal.point, dtype=np.float64)  # type: ignore[attr-defined]
    along = (p0 - TRUE_POINT) @ u0 / (TRUE_DIRECTION @ u0)
    crossing = TRUE_POINT + along * TRUE_DIRECTION
    scale = 1.0 / (TRUE_DIRECTION @ u0)
    e1, e2 = shape.e1, shape.e2
    return np.array([
        (crossing - p0) @ e1, (crossing - p0) @ e2, scale * (TRUE_DIRECTION @ e1),
        scale * (TRUE_DIRECTION @ e2),
    ])


@pytest.mark.slow
def test_correction_removes_the_joint_noise_bias(puma_experiment: PumaExperiment) -> None:
    true = load_geometry(puma_experiment.true_yaml)
    ruler = load_geometry(puma_experiment.ruler_yaml)
    raw_z, corrected_z, raw_error, bias, contact_z, noise = [], [], [], [], [], []
    for run in range(RUNS):
        sessions, points = [], []
        for k in range(len(CONFIGS)):
            truth = truth_from_dict({"lcest": 1, "sessions": [session_truth(k)]})
            sim = simulate(true, truth, SimulationOptions(
                samples=SAMPLES, noise_deg=NOISE_DEG, seed=7000 + 10 * run + k))
            log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                           LogSource(path=f"mc{k}", format="csv"))
            sessions.append(session_from_joint_log(log, ruler, name=f"mc{k}"))
            points.append(np.asarray(sim.environment.point, dtype=np.float64))
        refs = [ReferencePoint("mc3", "forearm_edge", points[3], 0.002)]
        result = calibrate(ruler.contacts, sessions, refs, CalibrationOptions(leave_one_out=False))
        # the same sessions calibrated without the correction: what the bias really did, measured
        # independently of the prediction it is compared with
        plain = calibrate(ruler.contacts, sessions, refs,
                          CalibrationOptions(leave_one_out=False, correct_bias=False))
        truth_offsets = true_offsets(result.shapes[0])
        offset = np.array([p.offset for p in result.parameters])
        std = np.array([p.std for p in result.parameters])
        b = np.array([p.bias for p in result.parameters])
        raw_offset = np.array([p.offset for p in plain.parameters])
        raw_std = np.array([p.std for p in plain.parameters])
        raw_error.append(raw_offset - truth_offsets)
        raw_z.append((raw_offset - truth_offsets) / raw_std)
        corrected_z.append((offset - truth_offsets) / std)
        bias.append(b)
        contact_z.append([(log.after - p) / log.after_std for log, p in zip(result.logs, points)])
        noise.append(result.joint_noise["forearm_edge"])
        if run == 0:
            notes = [p.note for p in result.parameters if p.note]
            assert notes and notes[0].startswith("link3 edge offset along x is weakly determined: "
                                                 "joint noise biased it by ")
            assert notes[0].endswith(" sigma); corrected")
    raw = np.mean(raw_z, axis=0)
    fixed = np.mean(corrected_z, axis=0)
    # the in-plane offset (point.x) and tilt (direction.x): clearly biased before, not after
    # (the mean of RUNS unit-sd z-scores has sd 1/sqrt(RUNS) = 0.35; the whitened fit's raw bias
    # is about 1.5-1.7 std here, the plain fit's was above 2)
    for axis in (0, 2):
        assert abs(raw[axis]) > 1.2, raw
        assert abs(fixed[axis]) < 1.0, fixed
    # the formula predicts the mean error of the uncorrected runs: within 3 standard errors plus
    # 15 % of itself (it is second order)
    mean_error = np.mean(raw_error, axis=0)
    spread = np.std(raw_error, axis=0, ddof=1) / math.sqrt(RUNS)
    predicted = np.mean(bias, axis=0)
    for axis in (0, 2):
        assert abs(mean_error[axis] - predicted[axis]) < 3 * spread[axis] + 0.15 * abs(predicted[axis])
    # every contact point: unbiased along world z too (the bias moved them along z)
    assert np.all(np.abs(np.mean(contact_z, axis=0)[:, 2]) < 1.0), np.mean(contact_z, axis=0)
    # the joint noise the correction used is the simulated one
    assert np.mean(noise) == pytest.approx(math.radians(NOISE_DEG), rel=0.05)


def test_without_motion_nothing_is_corrected(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    """A session without joint values to shift (poses only) is calibrated uncorrected (and
    unwhitened: the whitening needs the joint values too)."""
    from dataclasses import replace

    ruler = load_geometry(puma_experiment.ruler_yaml)
    bare = [replace(s, motion=None) for s in puma_sessions]  # type: ignore[type-var]
    refs = [ReferencePoint(puma_experiment.names[3], "forearm_edge",
                           puma_experiment.truth_points[3], 0.002)]
    plain = calibrate(ruler.contacts, bare, refs, CalibrationOptions(leave_one_out=False))
    assert all(p.bias == 0.0 and not p.note for p in plain.parameters)
    assert plain.joint_noise == {}
    off = calibrate(ruler.contacts, puma_sessions, refs,  # type: ignore[arg-type]
                    CalibrationOptions(leave_one_out=False, correct_bias=False, whiten=False))
    assert [p.offset for p in off.parameters] == [p.offset for p in plain.parameters]


def test_the_bias_is_reported_per_parameter(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    from lcest.calib.report import calibrated_geometry, render_text, result_document

    ruler = load_geometry(puma_experiment.ruler_yaml)
    refs = [ReferencePoint(puma_experiment.names[3], "forearm_edge",
                           puma_experiment.truth_points[3], 0.002)]
    result = calibrate(ruler.contacts, puma_sessions, refs,  # type: ignore[arg-type]
                       CalibrationOptions(leave_one_out=False))
    document = result_document(result)["calibration"]
    by_name = {p["name"]: p for p in document["parameters"]}
    # 1000 samples at 0.02 deg: the in-plane offset is biased by more than half its std
    x = result.parameter("forearm_edge.point.x")
    assert by_name["point.x"]["bias"] == x.bias and abs(x.bias) > 0.5 * x.std
    assert by_name["point.x"]["note"] == x.note and "(1 sigma); corrected" in x.note
    assert by_name["point.y"]["note"] is None  # set by the reference, not biased
    assert document["joint_noise_deg"]["forearm_edge"] == pytest.approx(0.02, rel=0.05)
    assert x.note in render_text(result)
    geometry = calibrated_geometry(ruler, result, output=puma_experiment.folder / "out.yaml",
                                   logs=puma_experiment.names)
    correction = geometry.contacts[0].metadata["provenance"]["errors_in_variables"]
    assert correction["bias"]["point"]["x"] == x.bias
    assert correction["notes"] == [p.note for p in result.parameters if p.note]


def test_sessions_shift_the_joints_that_move_the_contact_link(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    session = puma_sessions[0]
    motion = session.motion  # type: ignore[attr-defined]
    assert motion.moving("link3") == ("joint1", "joint2", "joint3")
    rotations, translations = session.poses["forearm_edge"]  # type: ignore[attr-defined]
    same = motion.poses("link3", {})
    assert np.array_equal(same[0], rotations) and np.array_equal(same[1], translations)
    # shifting joint 3 by a small angle turns link 3 about its axis by that angle in every sample
    turned, _ = motion.poses("link3", {"joint3": 1e-3})
    relative = np.einsum("nji,njk->nik", rotations, turned)
    angles = np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    assert np.allclose(angles, 1e-3, rtol=1e-6)

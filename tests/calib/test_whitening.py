"""calib.whitening: every sample weighed by its joint-noise covariance, consistently everywhere.

The whitened problem's analytic Jacobian against central differences of its own residuals, the
variable-projection solve against the joint solve on it, and the whitening against the covariance of
the residuals that joint noise actually makes.  The Monte Carlo of the whitened calibration's
spread against the plain one's is in test_uncertainty.py (it shares that file's runs).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, _run, build_shapes
from lcest.calib.params import Parameter
from lcest.calib.problem import CalibrationProblem, ReferencePoint
from lcest.calib.residuals import BlockPoses
from lcest.calib.sessions import session_from_joint_log
from lcest.calib.start import nominal_environment
from lcest.calib.whitening import joint_jacobians, whitening_matrices

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource

from .conftest import NOISE_DEG, PumaExperiment


def _problem(experiment: PumaExperiment, sessions: list[object], offsets: bool = False,
             geometry: str = "ruler") -> CalibrationProblem:
    loaded = load_geometry(experiment.ruler_yaml if geometry == "ruler" else experiment.true_yaml)
    shapes = build_shapes(loaded.contacts, None, None)
    envs = {(0, j): nominal_environment(shapes[0], "point",
                                        BlockPoses.from_poses(*s.poses["forearm_edge"]),  # type: ignore[attr-defined]
                                        log=s.log)  # type: ignore[attr-defined]
            for j, s in enumerate(sessions)}
    refs = ([ReferencePoint(experiment.names[3], "forearm_edge", experiment.truth_points[3], 0.002)]
            if len(sessions) == len(experiment.names) else [])
    joints = [Parameter(name, "angle", math.radians(0.5)) for name in ("joint2", "joint3")]
    return CalibrationProblem(shapes, sessions, envs, [1e-4], refs,  # type: ignore[arg-type]
                              joints if offsets else ())


def test_whitened_jacobian_matches_central_differences(puma_experiment: PumaExperiment) -> None:
    ruler = load_geometry(puma_experiment.ruler_yaml)
    sessions = []
    for name, sim in zip(puma_experiment.names, puma_experiment.simulated):
        log = JointLog(sim.stamps_ns[:300], sim.joint_names, sim.position[:300],  # type: ignore[attr-defined]
                       None, None, LogSource(path=name, format="csv"))
        sessions.append(session_from_joint_log(log, ruler, name=name,
                                               offset_joints=("joint2", "joint3")))
    problem = _problem(puma_experiment, sessions, offsets=True)  # type: ignore[arg-type]
    theta = np.random.default_rng(5).normal(scale=1e-3, size=problem.size)
    matrices = whitening_matrices(problem, theta)
    assert matrices is not None
    problem.whiten(matrices)
    jac = problem.jacobian(theta)
    plain = CalibrationProblem(problem.shapes, problem.sessions, problem.environments,
                               problem.sigmas, (), ())
    assert not np.allclose(problem.residuals(theta)[: problem.sample_rows],
                           plain.residuals(theta[: plain.size])[: plain.sample_rows])
    h = 1e-7
    for k in range(problem.size):
        step = np.zeros(problem.size)
        step[k] = h
        numeric = (problem.residuals(theta + step) - problem.residuals(theta - step)) / (2 * h)
        scale = max(float(np.max(np.abs(numeric))), 1.0)
        assert np.allclose(jac[:, k], numeric, rtol=0, atol=1e-5 * scale), problem.slots[k].label


def test_separable_solve_keeps_the_joint_optimum_when_whitened(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    problem = _problem(puma_experiment, puma_sessions)
    first = _run(problem, np.zeros(problem.size), np.arange(problem.size), CalibrationOptions())
    matrices = whitening_matrices(problem, first.theta)
    assert matrices is not None
    problem.whiten(matrices)
    columns = np.arange(problem.size)
    separable = _run(problem, first.theta, columns, CalibrationOptions(solver="separable"))
    joint = _run(problem, first.theta, columns, CalibrationOptions(solver="joint"))
    assert separable.cost == pytest.approx(joint.cost, rel=1e-9, abs=1e-9)
    jac = problem.jacobian(joint.theta, columns)
    std = np.sqrt(np.diag(np.linalg.pinv(jac.T @ jac)))
    assert np.all(np.abs(separable.theta - joint.theta) < 1e-3 * std)


def test_whitened_joint_noise_is_white(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    """Residuals made by joint noise alone (the noise-free sweep, 400 draws of 0.02 deg added, at
    the true geometry): after the whitening every sample's components have the variance c^2 in
    every direction, while the plain ones differ between the two directions by a factor of
    many."""
    clean = puma_experiment.simulated[0]
    truth = load_geometry(puma_experiment.true_yaml)

    def session(position: np.ndarray, name: str) -> object:
        log = JointLog(clean.stamps_ns, clean.joint_names, position, None, None,  # type: ignore[attr-defined]
                       LogSource(path=name, format="csv"))
        return session_from_joint_log(log, truth, name=name)

    noise_free = np.asarray(clean.clean_position)  # type: ignore[attr-defined]
    rng = np.random.default_rng(11)
    # the whitening as calibrate computes it: at a noisy log, the true geometry and the contact
    # point solved from that log; the residuals there set the joint noise
    logged = noise_free + rng.normal(size=noise_free.shape) * math.radians(NOISE_DEG)
    problem = _problem(puma_experiment, [session(logged, "logged")], geometry="true")
    theta = np.zeros(problem.size)
    matrices = whitening_matrices(problem, theta)
    assert matrices is not None
    base = problem.with_sessions([session(noise_free, "logged")])
    draws = 400
    plain, white = [], []
    for _ in range(draws):
        noisy = noise_free + rng.normal(size=noise_free.shape) * math.radians(NOISE_DEG)
        r = base.with_sessions([session(noisy, "logged")]).block_residuals(theta)[0]
        plain.append(r)
        white.append(np.einsum("nij,nj->ni", matrices[0], r))
    plain_cov = np.einsum("dni,dnj->nij", np.array(plain), np.array(plain)) / draws
    white_cov = np.einsum("dni,dnj->nij", np.array(white), np.array(white)) / draws
    c2 = float(np.mean(np.einsum("nkk->n", white_cov)) / 2)
    # every sample's whitened covariance c^2 I within the sampling error of 400 draws (sd of a
    # variance estimate sqrt(2/400) = 7 %, of a correlation 5 %): 5 sd
    values = np.linalg.eigvalsh(white_cov) / c2
    assert np.all(np.abs(values - 1.0) < 5 * math.sqrt(2 / draws)), (values.min(), values.max())
    # the same test fails the plain residuals: their two directions differ by 3.4x (median)
    plain_c2 = float(np.mean(np.einsum("nkk->n", plain_cov)) / 2)
    plain_values = np.linalg.eigvalsh(plain_cov) / plain_c2
    # (85 % of the samples fail it, every one of the whitened passes)
    assert np.mean(np.any(np.abs(plain_values - 1.0) > 5 * math.sqrt(2 / draws), axis=1)) > 0.5
    assert np.median(plain_values[:, 1] / plain_values[:, 0]) > 2.0
    # and c keeps metres: c^2 is the plain residuals' mean variance per component
    assert c2 == pytest.approx(plain_c2, rel=0.05)


def test_joint_jacobians_need_joint_values(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    from dataclasses import replace

    bare = [replace(s, motion=None) for s in puma_sessions]  # type: ignore[type-var]
    problem = _problem(puma_experiment, bare)
    assert joint_jacobians(problem, np.zeros(problem.size)) is None
    assert whitening_matrices(problem, np.zeros(problem.size)) is None


def test_identifiability_reads_the_whitened_jacobian(
    puma_experiment: PumaExperiment, puma_sessions: list[object]
) -> None:
    """The singular values calibrate judges identifiability by are those of the whitened
    (weighted) data Jacobian, not of the plain one."""
    from lcest.calib.identifiability import analyse

    problem = _problem(puma_experiment, puma_sessions)
    columns = np.arange(problem.size)
    theta = _run(problem, np.zeros(problem.size), columns, CalibrationOptions()).theta
    plain = analyse(problem, theta, columns)
    matrices = whitening_matrices(problem, theta)
    assert matrices is not None
    problem.whiten(matrices)
    white = analyse(problem, theta, columns)
    scales = np.array([problem.slots[i].parameter.scale for i in columns])
    expected = np.linalg.svd((problem.jacobian(theta, columns) * scales)[: problem.data_rows],
                             compute_uv=False)
    np.testing.assert_allclose(white.singular_values, expected, rtol=1e-9)
    assert not np.allclose(white.singular_values, plain.singular_values, rtol=1e-3)
    assert white.hold == plain.hold  # the same verdicts on this well-posed problem

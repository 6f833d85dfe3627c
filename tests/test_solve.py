"""solve_contact / signed_distances: dispatch, refusals, robust reweighting, kept residuals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lcest.errors import SolverError
from lcest.shapes import Box, ContactSpec, Edge, Face, Point, Sphere
from lcest.solve import signed_distances, solve_contact, supported_pairs

CONTACT_POINT = np.array([0.61, -0.19, 0.55])
EDGE = Edge(np.array([0.06, -0.045, 0.0]), np.array([0.0, 0.0, 1.0]))


def spec(shape, environment="point"):
    return ContactSpec(name="forearm", link="link3", shape=shape, environment=environment)


def edge_session(rng, n=400, noise_m=1e-4):
    """An edge sweeping 15 deg while passing through CONTACT_POINT, with position noise."""
    phase = np.linspace(0.0, 1.0, n)
    angles = np.deg2rad(15.0) * np.column_stack(
        [np.sin(2 * np.pi * phase), np.cos(3 * np.pi * phase), 2 * phase - 1]
    )
    rot = Rotation.from_rotvec(angles + np.array([0.0, 0.6, 0.0])).as_matrix()
    along = np.linspace(0.1, 0.3, n)
    trans = CONTACT_POINT - np.einsum("nij,j->ni", rot, EDGE.point)
    trans -= along[:, None] * np.einsum("nij,j->ni", rot, EDGE.direction)
    return rot, trans + rng.normal(size=(n, 3)) * noise_m


def test_unsupported_pair_names_why_and_what_is_supported():
    face = Face(np.zeros(3), np.array([0.0, 0.0, 1.0]))
    rot = np.tile(np.eye(3), (10, 1, 1))
    with pytest.raises(SolverError) as info:
        solve_contact(spec(face, "plane"), rot, np.zeros((10, 3)))
    message = str(info.value)
    assert "face against plane is not supported" in message
    assert "parallel" in message and "supported: " in message and "edge-point" in message
    assert "edge-point" in supported_pairs() and "mesh-plane" in supported_pairs()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"loss": "l1"}, "unknown loss"),
        ({"f_scale": -1.0}, "f_scale"),
        ({"sigma": 0.0}, "sigma"),
        ({"sigma": float("nan")}, "sigma"),
    ],
)
def test_bad_options_are_solver_errors(kwargs, match):
    rot, trans = edge_session(np.random.default_rng(0), n=20)
    with pytest.raises(SolverError, match=match):
        solve_contact(spec(EDGE), rot, trans, **kwargs)


def test_nan_poses_and_too_few_samples_are_solver_errors():
    rot, trans = edge_session(np.random.default_rng(1), n=20)
    rot[3, 0, 0] = np.inf
    with pytest.raises(SolverError, match="NaN or inf"):
        solve_contact(spec(EDGE), rot, trans)
    rot, trans = edge_session(np.random.default_rng(1), n=3)
    with pytest.raises(SolverError, match="3 samples cannot determine 3 parameters"):
        solve_contact(spec(EDGE), rot, trans)
    sphere = Sphere(np.zeros(3), 0.05)
    with pytest.raises(SolverError, match="at least 4"):
        solve_contact(spec(sphere), rot, trans)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_ignores_injected_outliers(loss):
    rng = np.random.default_rng(2)
    n, outliers = 400, 40
    rot, trans = edge_session(rng, n)
    clean = solve_contact(spec(EDGE), rot, trans)
    bad = rng.choice(n, outliers, replace=False)
    trans[bad] += rng.normal(size=(outliers, 3)) * 0.005  # 5 mm slips
    plain = solve_contact(spec(EDGE), rot, trans)
    robust = solve_contact(spec(EDGE), rot, trans, loss=loss)
    plain_error = np.abs(plain.position - CONTACT_POINT)
    robust_error = np.abs(robust.position - CONTACT_POINT)
    assert np.any(plain_error > 5 * clean.std)  # the outliers do drag plain least squares
    assert np.all(robust_error < 3 * robust.std), (robust_error, robust.std)
    assert robust.converged and robust.iterations >= 1
    # most injected outliers and few good samples are down-weighted
    assert 0.7 * outliers <= robust.downweighted <= 1.3 * outliers
    assert plain.downweighted == 0


def test_robust_loss_with_given_scale_and_sigma():
    rng = np.random.default_rng(3)
    rot, trans = edge_session(rng, 300)
    est = solve_contact(spec(EDGE), rot, trans, sigma=1e-4, loss="huber", f_scale=3e-4)
    assert est.sigma_source == "given"
    assert np.all(np.abs(est.position - CONTACT_POINT) < 3 * est.std)


def test_keep_residuals_are_the_model_distances():
    rng = np.random.default_rng(4)
    rot, trans = edge_session(rng, 200)
    est = solve_contact(spec(EDGE), rot, trans, keep_residuals=True)
    assert est.residuals is not None and est.residuals.shape == (200,)
    np.testing.assert_allclose(est.residuals, signed_distances(spec(EDGE), rot, trans, est))
    assert np.sqrt(np.mean(est.residuals**2)) == pytest.approx(est.rms_residual, rel=1e-6)
    assert solve_contact(spec(EDGE), rot, trans).residuals is None


def test_signed_distances_signs():
    rot = np.tile(np.eye(3), (2, 1, 1))
    trans = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    face = Face(np.zeros(3), np.array([0.0, 0.0, 1.0]))
    # a world point 0.5 above the origin: above the face at sample 0, below it at sample 1
    np.testing.assert_allclose(
        signed_distances(spec(face), rot, trans, np.array([0.0, 0.0, 0.5])), [0.5, -0.5]
    )
    tip = Point(np.array([0.0, 0.0, -0.1]))
    plane = (np.array([0.0, 0.0, 2.0]), 0.2)  # normal is normalised
    np.testing.assert_allclose(signed_distances(spec(tip, "plane"), rot, trans, plane), [-0.3, 0.7])
    sphere = Sphere(np.zeros(3), 0.1)
    np.testing.assert_allclose(signed_distances(spec(sphere, "plane"), rot, trans, plane), [-0.3, 0.7])
    box = Box(np.array([0.2, 0.2, 0.2]), np.eye(3), np.zeros(3))
    np.testing.assert_allclose(
        signed_distances(spec(box), rot, trans, np.array([0.0, 0.0, 0.95])), [0.85, -0.05]
    )
    line = (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 3.0]))
    np.testing.assert_allclose(signed_distances(spec(tip, "line"), rot, trans, line), [1.0, 1.0])
    with pytest.raises(SolverError, match="do not fit"):
        signed_distances(spec(face), rot, trans, np.array([1.0, 2.0]))


def test_nonlinear_pairs_dispatch_and_report_convergence():
    rng = np.random.default_rng(5)
    sphere = Sphere(np.array([0.0, 0.0, 0.3]), 0.05)
    direction = rng.normal(size=(200, 3))
    direction[:, 2] = np.abs(direction[:, 2]) + 1.0
    local = sphere.center + sphere.radius * direction / np.linalg.norm(direction, axis=1)[:, None]
    rot = Rotation.from_rotvec(rng.normal(size=(200, 3)) * 0.4).as_matrix()
    trans = CONTACT_POINT - np.einsum("nij,nj->ni", rot, local)
    est = solve_contact(spec(sphere), rot, trans, keep_residuals=True)
    assert est.converged and est.iterations > 0
    np.testing.assert_allclose(est.position, CONTACT_POINT, atol=1e-9)
    assert np.abs(est.residuals).max() < 1e-9
    assert est.to_json()["converged"] is True


def test_robust_plane_fit_and_its_sigma_ignore_outliers():
    rng = np.random.default_rng(6)
    n, noise = 400, 1e-4
    normal = np.array([0.1, -0.15, 1.0]) / np.linalg.norm([0.1, -0.15, 1.0])
    offset = 0.32
    points = rng.uniform(-0.15, 0.15, (n, 3)) + np.array([0.5, 0.0, 0.3])
    points -= np.outer(points @ normal - offset, normal)
    points += np.outer(rng.normal(size=n) * noise, normal)
    bad = rng.choice(n, 40, replace=False)
    points[bad] += np.outer(rng.normal(size=40) * 5e-3, normal)
    flip = Rotation.from_rotvec([np.pi, 0.0, 0.0])
    rot = (Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3) * flip).as_matrix()
    tip = Point(np.array([0.01, 0.02, 0.25]))
    trans = points - np.einsum("nij,j->ni", rot, tip.point)
    plain = solve_contact(spec(tip, "plane"), rot, trans)
    robust = solve_contact(spec(tip, "plane"), rot, trans, loss="huber")
    good = np.setdiff1d(np.arange(n), bad)
    oracle = solve_contact(spec(tip, "plane"), rot[good], trans[good])  # outliers known
    # the inlier noise, not the outliers, sets sigma (its median estimate is good to ~10 %)
    assert plain.sigma > 5 * noise
    assert robust.sigma == pytest.approx(noise, rel=0.2)
    # the robust plane is the outlier-free plane, to well within its own uncertainty, while
    # plain least squares is pulled away by many of its standard deviations
    pivot = points[good].mean(axis=0)

    def tilt_and_offset(estimate):
        normal_est, offset_est = estimate.plane
        angle = np.arccos(min(1.0, float(normal_est @ oracle.plane[0])))
        return angle, float(normal_est @ pivot - offset_est - (oracle.plane[0] @ pivot - oracle.plane[1]))

    angle, shift = tilt_and_offset(robust)
    assert angle < np.hypot(robust.std[0], robust.std[1])
    assert abs(shift) < robust.std[2]
    plain_angle, _ = tilt_and_offset(plain)
    assert plain_angle > 2 * np.hypot(robust.std[0], robust.std[1])
    # and the truth lies within 3 std of the robust plane
    truth_shift = robust.plane[0] @ pivot - robust.plane[1] - (normal @ pivot - offset)
    assert abs(truth_shift) < 3 * robust.std[2]
    assert 30 <= robust.downweighted <= 50

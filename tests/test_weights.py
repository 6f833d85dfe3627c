"""Per-sample residual covariance from the joint Jacobians (lcest/weights.py): against Monte Carlo
over seeded joint noise, the residual's own subspace (the projection trap), the floor, whitening
and the joint noise fitted from successive differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lcest import weights as wt
from lcest.demo import samples_dir
from lcest.geometry import Geometry, load_geometry
from lcest.residuals import point_residuals
from lcest.robot import RobotModel
from lcest.shapes import Face, Point
from lcest.simulate import SimulatedLog, SimulationOptions, load_truth, simulate

NOISE = math.radians(0.05)
DRAWS = 4000


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(samples_dir() / "puma_true.yaml")


@pytest.fixture(scope="module")
def session(geometry: Geometry) -> SimulatedLog:
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    return simulate(geometry, truth, SimulationOptions(samples=40, noise_deg=0.0), session="b")


def _monte_carlo(robot: RobotModel, link: str, q: np.ndarray, residual, seed: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Sample covariance of ``residual(R, t)`` (DRAWS, k) over joint noise NOISE at ``q``."""
    rng = np.random.default_rng(seed)
    noisy = q + rng.normal(size=(DRAWS, len(q))) * NOISE
    values = residual(*robot.frame_poses(link, noisy))
    return np.asarray(np.cov(values.T).reshape(values.shape[1], values.shape[1]))


def _check_covariance(predicted: np.ndarray, sampled: np.ndarray) -> None:
    # each entry of a sample covariance of DRAWS Gaussian draws has a relative std about
    # sqrt(2 / DRAWS) of the diagonal scale: within 5 of those both ways
    scale = np.sqrt(np.outer(np.diag(predicted), np.diag(predicted)))
    tolerance = 5.0 * math.sqrt(2.0 / DRAWS) * scale
    assert np.all(np.abs(sampled - predicted) <= tolerance), (sampled, predicted)


@pytest.mark.parametrize("sample", [0, 17, 39])
def test_edge_residual_covariance_matches_monte_carlo_in_the_normal_plane(
    geometry: Geometry, session: SimulatedLog, sample: int
) -> None:
    robot, spec = geometry.require_robot(), geometry.contacts[0]
    q = session.clean_position
    point = np.asarray(session.environment.point)
    R, t, J = robot.frame_jacobians(spec.link, q)
    subspace = wt.point_subspace(spec.shape, R, t, point)
    assert subspace.components == 2
    variances = wt.joint_variances(robot.joint_kinds, NOISE**2, None)
    found = wt.sample_weights(subspace, J, t, variances)
    basis = subspace.basis[sample]

    def in_plane(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
        return point_residuals(spec.shape, rot, trans, point)[1] @ basis

    _check_covariance(found.covariances[sample],
                      _monte_carlo(robot, spec.link, q[sample], in_plane, seed=sample))
    # the subspace is normal to the edge: no weight leaks along it (the projection trap)
    direction = R[:, :, 2]  # the edge runs along link z
    np.testing.assert_allclose(np.einsum("na,nak->nk", direction, subspace.basis), 0.0, atol=1e-14)
    world = wt.world_weights(subspace, found.weights)
    np.testing.assert_allclose(np.einsum("nab,nb->na", world, direction), 0.0,
                               atol=1e-12 * np.abs(world).max())
    # W is the inverse of Sigma in the plane (the floor is far below the noise here)
    np.testing.assert_allclose(np.einsum("nkl,nlm->nkm", found.weights, found.covariances),
                               np.broadcast_to(np.eye(2), (len(q), 2, 2)), atol=1e-5)


def test_face_and_point_residual_covariances_match_monte_carlo(
    geometry: Geometry, session: SimulatedLog
) -> None:
    robot, link = geometry.require_robot(), geometry.contacts[0].link
    q = session.clean_position[[5, 30]]
    point = np.asarray(session.environment.point)
    R, t, J = robot.frame_jacobians(link, q)
    variances = wt.joint_variances(robot.joint_kinds, NOISE**2, None)
    face = Face(point=np.array([0.06, -0.045, 0.0]), normal=np.array([1.0, 0.0, 0.0]))
    tip = Point(point=np.array([0.06, -0.045, 0.2]))
    for shape in (face, tip):
        subspace = wt.point_subspace(shape, R, t, point)
        found = wt.sample_weights(subspace, J, t, variances)
        for i in range(2):
            basis = subspace.basis[i]

            def residual(rot: np.ndarray, trans: np.ndarray, basis: np.ndarray = basis,
                         shape: Face | Point = shape) -> np.ndarray:
                world = point - np.einsum("nab,b->na", rot, shape.point) - trans
                if isinstance(shape, Point):
                    return world @ basis
                normal = np.einsum("nab,b->na", rot, shape.normal)  # the face turns with the link
                return np.einsum("na,na->n", normal, world)[:, None]

            _check_covariance(found.covariances[i],
                              _monte_carlo(robot, link, q[i], residual, seed=100 + i))


def test_plane_residual_covariance_matches_monte_carlo(
    geometry: Geometry, session: SimulatedLog
) -> None:
    robot, link = geometry.require_robot(), geometry.contacts[0].link
    q = session.clean_position[[3]]
    tip = Point(point=np.array([0.06, -0.045, 0.2]))
    normal = np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9])
    R, t, J = robot.frame_jacobians(link, q)
    subspace = wt.plane_subspace(tip, R, t, normal)
    found = wt.sample_weights(subspace, J, t, wt.joint_variances(robot.joint_kinds, NOISE**2, None))

    def height(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
        return ((np.einsum("nab,b->na", rot, tip.point) + trans) @ normal)[:, None]

    _check_covariance(found.covariances[0], _monte_carlo(robot, link, q[0], height, seed=7))


def test_floor_keeps_degenerate_samples_finite_and_whitening_inverts() -> None:
    sigma = np.array([
        [[4e-8, 1e-9], [1e-9, 1e-8]],  # ordinary
        [[1e-8, 0.0], [0.0, 0.0]],  # the joints cannot move one direction
        [[0.0, 0.0], [0.0, 0.0]],  # nothing moves
    ])
    weights = wt.information_weights(sigma)
    assert np.all(np.isfinite(weights))
    np.testing.assert_allclose(weights[0] @ sigma[0], np.eye(2), atol=1e-5)
    # the degenerate direction gets 1 / (RELATIVE_FLOOR * trace / k): large, finite
    assert weights[1, 1, 1] == pytest.approx(1.0 / (wt.RELATIVE_FLOOR * 0.5e-8 + wt.ABSOLUTE_FLOOR))
    assert weights[2, 0, 0] == pytest.approx(1.0 / wt.ABSOLUTE_FLOOR)
    whitening = wt.whitening(sigma)
    floored = wt.floored(sigma)
    np.testing.assert_allclose(np.einsum("nab,nbc,ndc->nad", whitening, floored, whitening),
                               np.broadcast_to(np.eye(2), (3, 2, 2)), atol=1e-9)
    np.testing.assert_allclose(np.einsum("nba,nbc->nac", whitening, whitening), weights, rtol=1e-9)
    three = np.array([np.diag([1e-8, 2e-8, 3e-8])])
    np.testing.assert_allclose(wt.information_weights(three)[0], np.diag([1e8, 5e7, 1e8 / 3]),
                               rtol=1e-5)


@pytest.mark.parametrize("noise_deg", [0.02, 0.2])
def test_joint_noise_fitted_from_successive_differences(geometry: Geometry, noise_deg: float) -> None:
    robot, spec = geometry.require_robot(), geometry.contacts[0]
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    clean = simulate(geometry, truth, SimulationOptions(samples=4000, noise_deg=0.0), session="b")
    rng = np.random.default_rng(int(noise_deg * 1000))
    q = clean.clean_position + rng.normal(size=clean.clean_position.shape) * math.radians(noise_deg)
    point = np.asarray(clean.environment.point)
    R, t, J = robot.frame_jacobians(spec.link, q)
    g = wt.residual_jacobians(wt.point_subspace(spec.shape, R, t, point), J, t)
    noise = wt.fit_joint_noise(point_residuals(spec.shape, R, t, point)[1], g, robot.joint_kinds)
    assert noise.prismatic is None and noise.revolute is not None
    # 4000 differences of 2 components: the variance to about 2 %, within 4 of those
    assert math.degrees(math.sqrt(noise.revolute)) == pytest.approx(noise_deg, rel=0.04)

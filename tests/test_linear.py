"""Closed-form contact solutions: exact recovery, honest uncertainty, streaming, identifiability.

All data are generated here in the world frame from a seeded truth: the link is swept so its
contact shape keeps touching the environment feature, then joint-like angular noise is applied as
small rotations about a pivot that moves along the sweep, so residuals are heteroscedastic and
depend on the lever arm (as joint noise on a real arm does).
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from lcest.common import MIN_DIRECTION_SPREAD
from lcest.errors import SolverError
from lcest.linear import (
    LinearAccumulator,
    accumulate,
    canonical_sign,
    is_linear,
)
from lcest.shapes import ContactSpec, Edge, Face, Point, Sphere

CONTACT_POINT = np.array([0.61, -0.19, 0.55])
EDGE = Edge(np.array([0.06, -0.045, 0.0]), np.array([0.0, 0.0, 1.0]))
FACE = Face(np.array([0.02, 0.03, 0.1]), np.array([1.0, 0.0, 0.0]))
TIP = Point(np.array([0.01, 0.02, 0.25]))
PLANE_NORMAL = np.array([0.1, -0.15, 1.0]) / np.linalg.norm([0.1, -0.15, 1.0])
PLANE_OFFSET = 0.32
LINE_POINT = np.array([0.4, 0.1, 0.3])
LINE_DIR = np.array([1.0, 2.0, 0.5]) / np.linalg.norm([1.0, 2.0, 0.5])


def spec(shape, environment="point", name="c"):
    return ContactSpec(name=name, link="link3", shape=shape, environment=environment)


def sweep_rotations(n, sweep_deg, base=(0.0, 0.6, 0.0)):
    """Smooth link orientations turning by about ``sweep_deg`` about all three world axes."""
    phase = np.linspace(0.0, 1.0, n)
    angles = np.deg2rad(sweep_deg) * np.column_stack(
        [np.sin(2 * np.pi * phase), np.cos(3 * np.pi * phase), 2 * phase - 1]
    )
    return Rotation.from_rotvec(angles + np.asarray(base)).as_matrix()


def add_joint_noise(rng, rot, trans, anchor, noise_rad):
    """Perturb poses by small rotations about a pivot moving along the sweep (lever arms vary).

    The angular noise is anisotropic (like distinct joints): 1, 3 and 0.3 times ``noise_rad``.
    """
    n = len(rot)
    lever = np.linspace(0.15, 0.6, n)[:, None] * np.array([0.0, 0.3, 1.0]) / np.hypot(0.3, 1.0)
    pivot = anchor - lever
    rotvec = rng.normal(size=(n, 3)) * noise_rad * np.array([1.0, 3.0, 0.3])
    delta = Rotation.from_rotvec(rotvec).as_matrix()
    return delta @ rot, pivot + np.einsum("nij,nj->ni", delta, trans - pivot)


def edge_poses(n, sweep_deg=15.0):
    """Poses keeping EDGE through CONTACT_POINT, sliding 0.1..0.3 m along it."""
    rot = sweep_rotations(n, sweep_deg)
    along = np.linspace(0.1, 0.3, n)
    trans = CONTACT_POINT - np.einsum("nij,j->ni", rot, EDGE.point)
    trans -= along[:, None] * np.einsum("nij,j->ni", rot, EDGE.direction)
    return rot, trans


def face_poses(n, rng, sweep_deg=15.0):
    """Poses keeping FACE through CONTACT_POINT at random in-face positions."""
    rot = sweep_rotations(n, sweep_deg)
    in_face = np.column_stack([np.zeros(n), rng.uniform(-0.05, 0.05, (n, 2))])
    local = FACE.point + in_face  # FACE.normal is x, so these lie on the face
    return rot, CONTACT_POINT - np.einsum("nij,nj->ni", rot, local)


def tip_poses(n, sweep_deg=15.0):
    rot = sweep_rotations(n, sweep_deg)
    return rot, CONTACT_POINT - np.einsum("nij,j->ni", rot, TIP.point)


def swept_poses(n, rng, targets, local_point):
    """Random orientations with ``local_point`` placed at the world ``targets``.

    The link is turned upside down first, so a tip along +z of the link hangs below its origin.
    """
    flip = Rotation.from_rotvec([np.pi, 0.0, 0.0])
    rot = (Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3) * flip).as_matrix()
    return rot, targets - np.einsum("nij,j->ni", rot, local_point)


def plane_targets(n, rng, radius=0.0):
    points = rng.uniform(-0.15, 0.15, (n, 3)) + np.array([0.5, 0.0, 0.3])
    points -= np.outer(points @ PLANE_NORMAL - PLANE_OFFSET - radius, PLANE_NORMAL)
    return points


def line_targets(n, rng):
    return LINE_POINT + np.outer(rng.uniform(-0.2, 0.2, n), LINE_DIR)


# ---------------------------------------------------------------------------------------------


def test_is_linear_names_the_closed_form_pairs():
    assert is_linear(spec(EDGE))
    assert is_linear(spec(TIP, "plane"))
    assert is_linear(spec(Sphere(np.zeros(3), 0.05), "plane"))
    assert not is_linear(spec(Sphere(np.zeros(3), 0.05), "point"))
    with pytest.raises(SolverError, match="no closed form"):
        LinearAccumulator(spec(Sphere(np.zeros(3), 0.05), "point"))


def test_edge_point_exact_without_noise():
    rot, trans = edge_poses(200)
    est = accumulate(spec(EDGE), rot, trans).estimate()
    assert est.position is not None and est.link_point is not None
    np.testing.assert_allclose(est.position, CONTACT_POINT, atol=1e-9)
    assert est.identifiable
    assert est.rms_residual < 1e-7
    assert est.std.max() < 1e-7
    # the contact point in the link frame: on the edge, at the mean position along it (0.2 m)
    np.testing.assert_allclose(est.link_point, EDGE.point + 0.2 * EDGE.direction, atol=1e-9)
    assert est.eigenvalues.shape == (3,) and np.all(np.diff(est.eigenvalues) >= 0)
    assert est.condition == pytest.approx(est.eigenvalues[-1] / est.eigenvalues[0])


def test_face_point_exact_without_noise():
    rng = np.random.default_rng(5)
    rot, trans = face_poses(200, rng)
    est = accumulate(spec(FACE), rot, trans).estimate()
    np.testing.assert_allclose(est.position, CONTACT_POINT, atol=1e-9)
    assert est.identifiable
    assert est.link_point is not None
    assert abs((est.link_point - FACE.point) @ FACE.normal) < 1e-9  # on the face


def test_point_point_exact_and_always_identifiable():
    rot, trans = tip_poses(50, sweep_deg=0.0)
    est = accumulate(spec(TIP), rot, trans).estimate()
    np.testing.assert_allclose(est.position, CONTACT_POINT, atol=1e-12)
    assert est.identifiable
    np.testing.assert_allclose(est.link_point, TIP.point)


@pytest.mark.parametrize("radius", [0.0, 0.04])
def test_plane_exact_without_noise(radius):
    rng = np.random.default_rng(6)
    if radius:
        shape = Sphere(np.array([0.0, 0.01, 0.2]), radius)
        local = shape.center
    else:
        shape, local = TIP, TIP.point
    rot, trans = swept_poses(300, rng, plane_targets(300, rng, radius), local)
    est = accumulate(spec(shape, "plane"), rot, trans).estimate()
    assert est.plane is not None
    normal, offset = est.plane
    # the link origins are above the plane: the normal points up to them
    np.testing.assert_allclose(normal, PLANE_NORMAL, atol=1e-9)
    assert offset == pytest.approx(PLANE_OFFSET, abs=1e-9)
    assert est.parameter_names == ("tilt_1", "tilt_2", "offset")
    assert est.identifiable
    assert "tilt_1" in est.message


def test_plane_normal_points_to_the_robot_side():
    rng = np.random.default_rng(7)
    targets = plane_targets(200, rng)
    rot = np.broadcast_to(np.eye(3), (200, 3, 3)).copy()
    local = np.array([0.0, 0.0, -0.3])  # the tip hangs 0.3 m below the link origin
    est = accumulate(spec(Point(local), "plane"), rot, targets - local).estimate()
    normal, offset = est.plane
    assert normal @ PLANE_NORMAL > 0.999
    assert offset == pytest.approx(PLANE_OFFSET, abs=1e-9)


def test_line_exact_without_noise():
    rng = np.random.default_rng(8)
    rot, trans = swept_poses(200, rng, line_targets(200, rng), TIP.point)
    est = accumulate(spec(TIP, "line"), rot, trans).estimate()
    point, direction = est.line
    assert abs(direction @ LINE_DIR) == pytest.approx(1.0, abs=1e-12)
    off_line = (point - LINE_POINT) - ((point - LINE_POINT) @ LINE_DIR) * LINE_DIR
    assert np.linalg.norm(off_line) < 1e-9
    assert est.identifiable and est.std.shape == (4,)


# ---------------------------------------------------------------------------------------------
# Monte Carlo: the sandwich covariance is honest, the isotropic one is not


def _edge_monte_carlo(runs=300, n=300, noise_deg=0.02, seed=11):
    rng = np.random.default_rng(seed)
    rot0, trans0 = edge_poses(n)
    errors, sandwich_std, iso_std, mahalanobis = [], [], [], []
    for _ in range(runs):
        rot, trans = add_joint_noise(rng, rot0, trans0, CONTACT_POINT, np.deg2rad(noise_deg))
        est = accumulate(spec(EDGE), rot, trans).estimate()
        error = est.position - CONTACT_POINT
        errors.append(error)
        sandwich_std.append(est.std)
        iso_std.append(np.sqrt(np.diag(est.covariance_isotropic)))
        mahalanobis.append(error @ np.linalg.solve(est.covariance, error))
    return (np.array(errors), np.array(sandwich_std), np.array(iso_std), np.array(mahalanobis))


def test_edge_monte_carlo_sandwich_matches_spread_and_covers():
    errors, sandwich_std, iso_std, mahalanobis = _edge_monte_carlo()
    spread = errors.std(axis=0, ddof=1)
    reported = np.sqrt(np.mean(sandwich_std**2, axis=0))
    ratio = reported / spread
    # 300 runs: the spread itself is known to ~4 % (1/sqrt(2*300)); 15 % leaves room for bias
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio
    coverage = np.mean(mahalanobis <= chi2.ppf(0.95, 3))
    assert 0.90 <= coverage <= 0.99, coverage
    # Noisy edge directions bias least squares slightly (errors in variables, growing with
    # noise * sqrt(n)); at 0.02 deg and 300 samples it stays a small fraction of the std.
    assert np.all(np.abs(errors.mean(axis=0)) < 0.25 * spread)
    # the isotropic formula sigma^2 S^-1 misreports at least one axis badly here
    iso_ratio = np.sqrt(np.mean(iso_std**2, axis=0)) / spread
    assert np.max(np.abs(iso_ratio - 1.0)) > 0.25, iso_ratio
    assert np.max(np.abs(iso_ratio - 1.0)) > 2 * np.max(np.abs(ratio - 1.0))


def test_face_monte_carlo_coverage():
    rng = np.random.default_rng(12)
    rot0, trans0 = face_poses(200, rng)
    inside, errors, reported = 0, [], []
    runs = 250
    for _ in range(runs):
        rot, trans = add_joint_noise(rng, rot0, trans0, CONTACT_POINT, np.deg2rad(0.05))
        est = accumulate(spec(FACE), rot, trans).estimate()
        error = est.position - CONTACT_POINT
        errors.append(error)
        reported.append(est.std)
        inside += error @ np.linalg.solve(est.covariance, error) <= chi2.ppf(0.95, 3)
    assert 0.90 <= inside / runs <= 0.99
    ratio = np.sqrt(np.mean(np.array(reported) ** 2, axis=0)) / np.std(errors, axis=0, ddof=1)
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio


def test_plane_monte_carlo_coverage():
    rng = np.random.default_rng(13)
    noise = 2e-4
    inside, runs = 0, 250
    for _ in range(runs):
        targets = plane_targets(150, rng)
        # heteroscedastic: the noise grows across the plane (lever arm)
        scale = 0.3 + 4.0 * np.abs(targets[:, 0] - 0.5)
        targets = targets + np.outer(rng.normal(size=150) * noise * scale, PLANE_NORMAL)
        rot, trans = swept_poses(150, rng, targets, TIP.point)
        est = accumulate(spec(TIP, "plane"), rot, trans).estimate()
        normal, _ = est.plane
        assert normal @ PLANE_NORMAL > 0.99
        # the documented parameterisation: tilts towards the principal in-plane axes of the swept
        # points, about their centroid; offset along the normal there
        pivot = targets.mean(axis=0)
        _, vectors = np.linalg.eigh(np.cov((targets - pivot).T))
        axis_1 = canonical_sign(vectors[:, 2])
        axes = (axis_1, np.cross(normal, axis_1))
        error = np.array(
            [PLANE_NORMAL @ axes[0], PLANE_NORMAL @ axes[1], PLANE_OFFSET - PLANE_NORMAL @ pivot]
        )
        inside += error @ np.linalg.solve(est.covariance, error) <= chi2.ppf(0.95, 3)
    assert 0.90 <= inside / runs <= 0.99


def test_sigma_from_residuals_matches_the_noise():
    rng = np.random.default_rng(14)
    noise = 3e-4
    targets = plane_targets(4000, rng)
    targets = targets + np.outer(rng.normal(size=4000) * noise, PLANE_NORMAL)
    rot, trans = swept_poses(4000, rng, targets, TIP.point)
    est = accumulate(spec(TIP, "plane"), rot, trans).estimate()
    assert est.sigma_source == "residuals"
    # sigma's relative standard error is 1/sqrt(2 n) ~ 1.1 %
    assert est.sigma == pytest.approx(noise, rel=0.05)
    assert est.rms_residual == pytest.approx(noise, rel=0.05)


def test_given_sigma_is_used_and_a_misfit_warns(caplog):
    rng = np.random.default_rng(15)
    rot, trans = add_joint_noise(rng, *edge_poses(300), CONTACT_POINT, np.deg2rad(0.05))
    acc = accumulate(spec(EDGE, name="forearm"), rot, trans)
    fitted = acc.estimate()
    est = acc.estimate(sigma=fitted.sigma)
    assert est.sigma_source == "given" and est.sigma == fitted.sigma
    np.testing.assert_allclose(est.covariance_isotropic, fitted.covariance_isotropic)
    with caplog.at_level(logging.WARNING, logger="lcest.common"):
        acc.estimate(sigma=fitted.sigma / 20)
    assert "far below the rms residual" in caplog.text and "forearm" in caplog.text


# ---------------------------------------------------------------------------------------------
# Streaming


@pytest.mark.parametrize("pair", ["edge", "face", "point", "plane", "sphere-plane", "line"])
def test_chunked_accumulation_equals_batch(pair):
    rng = np.random.default_rng(21)
    n = 1000
    if pair == "edge":
        contact, (rot, trans) = spec(EDGE), edge_poses(n)
    elif pair == "face":
        contact, (rot, trans) = spec(FACE), face_poses(n, rng)
    elif pair == "point":
        contact, (rot, trans) = spec(TIP), tip_poses(n)
    elif pair == "plane":
        contact = spec(TIP, "plane")
        rot, trans = swept_poses(n, rng, plane_targets(n, rng), TIP.point)
    elif pair == "sphere-plane":
        sphere = Sphere(np.array([0.0, 0.0, 0.2]), 0.03)
        contact = spec(sphere, "plane")
        rot, trans = swept_poses(n, rng, plane_targets(n, rng, 0.03), sphere.center)
    else:
        contact = spec(TIP, "line")
        rot, trans = swept_poses(n, rng, line_targets(n, rng), TIP.point)
    rot, trans = add_joint_noise(rng, rot, trans, CONTACT_POINT, np.deg2rad(0.05))
    batch = LinearAccumulator(contact)
    batch.update(rot, trans)
    chunked = LinearAccumulator(contact)
    edges = np.sort(rng.choice(np.arange(1, n), 30, replace=False))
    for part_rot, part_trans in zip(np.split(rot, edges), np.split(trans, edges), strict=True):
        chunked.update(part_rot, part_trans)
    chunked.update(rot[:0], trans[:0])  # empty chunks are harmless
    assert chunked.count == batch.count == n
    one, many = batch.estimate(), chunked.estimate()
    for field in ("position", "link_point", "covariance", "std", "eigenvalues"):
        a, b = getattr(one, field), getattr(many, field)
        if a is not None:
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    for field in ("plane", "line"):
        if getattr(one, field) is not None:
            for a, b in zip(getattr(one, field), getattr(many, field), strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    assert one.rms_residual == pytest.approx(many.rms_residual, rel=1e-6)


# ---------------------------------------------------------------------------------------------
# Identifiability


def test_edge_at_rest_is_not_identifiable_and_says_why():
    rng = np.random.default_rng(31)
    rot, trans = edge_poses(500, sweep_deg=0.0)
    rot, trans = add_joint_noise(rng, rot, trans, CONTACT_POINT, np.deg2rad(0.02))
    est = accumulate(spec(EDGE), rot, trans).estimate()
    assert not est.identifiable
    assert est.eigenvalues[0] < MIN_DIRECTION_SPREAD / 10
    assert est.weak_std == float("inf")
    edge_world = rot[0] @ EDGE.direction
    assert abs(est.weak_direction @ edge_world) > 0.99  # the position along the edge is unknown
    # axes the edge direction reaches are infinite, the one it does not is a number
    reach = np.abs(edge_world) > np.sin(np.deg2rad(10))
    assert np.all(np.isinf(est.std[reach])) and np.all(np.isfinite(est.std[~reach]))
    assert "not identifiable" in est.identifiability
    assert "larger angle" in est.identifiability and "world direction" in est.identifiability
    document = json.loads(json.dumps(est.to_json()))
    assert document["weak_std"] is None
    assert None in document["std"]


def test_small_sweep_is_identifiable_at_rest_threshold_is_motion_based():
    rng = np.random.default_rng(32)
    rot, trans = add_joint_noise(rng, *edge_poses(500, sweep_deg=5.0), CONTACT_POINT, 1e-4)
    est = accumulate(spec(EDGE), rot, trans).estimate()
    assert est.identifiable and np.isfinite(est.weak_std)
    assert "identifiable" in est.identifiability


def test_face_turning_about_one_axis_leaves_one_direction_open():
    n = 300
    angle = np.deg2rad(np.linspace(-10, 10, n))
    rot = Rotation.from_rotvec(np.outer(angle, [0.0, 0.0, 1.0])).as_matrix()
    trans = CONTACT_POINT - np.einsum("nij,j->ni", rot, FACE.point)
    est = accumulate(spec(FACE), rot, trans).estimate()
    assert not est.identifiable
    assert abs(est.weak_direction[2]) > 0.99
    assert np.isinf(est.std[2]) and np.all(np.isfinite(est.std[:2]))
    assert "face normal" in est.identifiability


def test_plane_from_points_on_a_line_is_not_identifiable():
    rng = np.random.default_rng(33)
    targets = line_targets(200, rng)
    targets -= np.outer(targets @ PLANE_NORMAL - PLANE_OFFSET, PLANE_NORMAL)
    rot, trans = swept_poses(200, rng, targets, TIP.point)
    est = accumulate(spec(TIP, "plane"), rot, trans).estimate()
    assert not est.identifiable and est.weak_std == float("inf")
    assert np.isinf(est.std[1]) and np.isfinite(est.std[2])
    assert "spread only" in est.identifiability


def test_line_at_rest_is_not_identifiable():
    rng = np.random.default_rng(34)
    targets = LINE_POINT + rng.normal(size=(100, 3)) * 1e-4
    rot, trans = swept_poses(100, rng, targets, TIP.point)
    est = accumulate(spec(TIP, "line"), rot, trans).estimate()
    assert not est.identifiable
    assert np.all(np.isinf(est.std[:2]))


# ---------------------------------------------------------------------------------------------
# Refusals


def test_too_few_samples_and_bad_poses_are_solver_errors():
    rot, trans = edge_poses(3)
    acc = accumulate(spec(EDGE), rot, trans)
    with pytest.raises(SolverError, match="at least 4"):
        acc.estimate()
    with pytest.raises(SolverError, match="no samples"):
        LinearAccumulator(spec(EDGE)).estimate()
    rot, trans = edge_poses(10)
    trans[4, 1] = np.nan
    with pytest.raises(SolverError, match="NaN or inf"):
        LinearAccumulator(spec(EDGE)).update(rot, trans)
    with pytest.raises(SolverError, match=r"\(n, 3, 3\)"):
        LinearAccumulator(spec(EDGE)).update(rot[:, :2], trans)
    with pytest.raises(SolverError, match="weights"):
        LinearAccumulator(spec(EDGE)).update(rot, np.nan_to_num(trans), -np.ones(10))

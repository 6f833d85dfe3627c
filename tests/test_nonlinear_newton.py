"""The fast path of curved contacts against a point: world-frame distances and Gauss-Newton.

`lcest.nonlinear` places a sphere, capsule or box in the world once per problem and finishes the
polished start with undamped Gauss-Newton on all samples, handing over to scipy's trust region
when a step fails.  These tests hold both to the slow, plain definitions: the link-frame
distance functions and least_squares alone.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lcest import nonlinear
from lcest.nonlinear import shape_distance
from lcest.shapes import Mesh
from lcest.solve import solve_contact

from .test_nonlinear import (
    BOX,
    CAPSULE,
    CONTACT_POINT,
    NOISE,
    SPHERE,
    box_face_points,
    capsule_surface,
    spec,
    sphere_surface,
    touching_poses,
    within_3_std,
    write_cube_obj,
)

SHAPES = {"sphere": SPHERE, "capsule": CAPSULE, "box": BOX}


def _queries(rng, shape, n):
    """Link-frame points around the shape: inside, outside, past the capsule's ends, near the
    box's edges and corners."""
    if shape is SPHERE:
        return SPHERE.center + rng.normal(size=(n, 3)) * 0.05
    if shape is CAPSULE:
        return np.column_stack([rng.normal(size=(n, 2)) * 0.03, rng.uniform(-0.1, 0.5, n)])
    local = rng.uniform(-1.3, 1.3, (n, 3)) * 0.5 * BOX.size
    return local @ BOX.rotation.T + BOX.translation


@pytest.mark.parametrize("shape_name", sorted(SHAPES))
def test_world_frame_distances_match_the_link_frame(shape_name):
    shape = SHAPES[shape_name]
    rng = np.random.default_rng(21)
    n = 2000
    link_points = _queries(rng, shape, n)
    rot = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    point = np.array([0.3, -0.1, 0.6])
    trans = point - np.einsum("nij,nj->ni", rot, link_points)  # link_points = R^T (point - t)
    origin = trans[0]
    distance, gradient = nonlinear._point_problem(shape, rot, trans - origin, np.zeros(3)).evaluate(
        point - origin
    )
    expected, link_gradient, _ = shape_distance(shape, link_points)
    assert (expected < 0).sum() > n / 10 and (expected > 0).sum() > n / 10  # both sides tested
    np.testing.assert_allclose(distance, expected, atol=1e-12)
    np.testing.assert_allclose(gradient, np.einsum("nij,nj->ni", rot, link_gradient), atol=1e-9)


def _trust_region_only(monkeypatch):
    """Make the solver skip Gauss-Newton: least_squares from the polished start, as before."""
    monkeypatch.setattr(nonlinear, "_gauss_newton", lambda problem, start: (None, start))


def _surface(rng, shape_name, n, tmp_path):
    if shape_name == "sphere":
        return SPHERE, sphere_surface(rng, n)
    if shape_name == "capsule":
        return CAPSULE, capsule_surface(rng, n)
    if shape_name == "box":
        return BOX, box_face_points(rng, n, 0.5 * BOX.size) @ BOX.rotation.T + BOX.translation
    mesh = Mesh(write_cube_obj(tmp_path / "cube.obj"), np.array([0.1, 0.2, 0.3]))
    return mesh, box_face_points(rng, n, np.array([0.05, 0.1, 0.15]))


@pytest.mark.parametrize("shape_name", ["sphere", "capsule", "box", "mesh"])
def test_gauss_newton_reaches_the_trust_region_optimum(tmp_path, monkeypatch, shape_name):
    rng = np.random.default_rng({"sphere": 22, "capsule": 23, "box": 24, "mesh": 25}[shape_name])
    shape, local = _surface(rng, shape_name, 2000, tmp_path)
    rot, trans = touching_poses(rng, local)
    fast = solve_contact(spec(shape), rot, trans)
    _trust_region_only(monkeypatch)
    slow = solve_contact(spec(shape), rot, trans)
    assert fast.converged and slow.converged
    # Gauss-Newton stops when its next step is below 0.01 std (NEWTON_STEP_STDS) and takes it:
    # what is left is far smaller
    assert np.all(np.abs(fast.position - slow.position) <= 1e-3 * slow.std)
    np.testing.assert_allclose(fast.std, slow.std, rtol=1e-3)
    assert fast.sigma == pytest.approx(slow.sigma, rel=1e-4)
    assert fast.link_point is not None and slow.link_point is not None
    np.testing.assert_allclose(fast.link_point, slow.link_point, atol=0.01 * NOISE)
    # passes over the samples: fewer on curved surfaces (a face contact is linear: 2 for both)
    assert fast.iterations <= slow.iterations


def test_gauss_newton_hands_over_to_the_trust_region_from_a_far_start():
    rng = np.random.default_rng(1)
    rot, trans = touching_poses(rng, sphere_surface(rng, 200))
    origin = trans[0]
    problem = nonlinear._point_problem(SPHERE, rot, trans - origin, np.zeros(3))
    far = CONTACT_POINT - origin + 0.5  # ten radii off on every axis
    newton, _ = nonlinear._gauss_newton(problem, far)
    assert newton is None  # an undamped step overshot: the cost rose
    handed_over = nonlinear._run(problem, far, "linear", None, None, newton=True)
    near = nonlinear._run(problem, CONTACT_POINT - origin, "linear", None, None)
    assert handed_over.converged
    np.testing.assert_allclose(handed_over.theta, near.theta, atol=1e-9)


def test_box_contact_rolling_over_an_edge_recovers_truth_within_3_std():
    # the ranked start probes: half the samples on the +x face, half on the +y face, by the edge
    rng = np.random.default_rng(26)
    n = 400
    half = 0.5 * BOX.size
    local = rng.uniform(-0.9, 0.9, (n, 3)) * half
    on_x = rng.random(n) < 0.5
    local[on_x, 0] = half[0]
    local[on_x, 1] = rng.uniform(0.3, 1.0, on_x.sum()) * half[1]
    local[~on_x, 1] = half[1]
    local[~on_x, 0] = rng.uniform(0.3, 1.0, (~on_x).sum()) * half[0]
    rot, trans = touching_poses(rng, local @ BOX.rotation.T + BOX.translation)
    est = solve_contact(spec(BOX), rot, trans)
    assert est.converged and est.identifiable
    within_3_std(est, CONTACT_POINT)
    assert est.sigma == pytest.approx(NOISE, rel=0.15)

"""Curved and polyhedral shapes: recovery within 3 std, mesh signs, robust loss, at-rest verdicts.

Data are generated from a seeded truth in the world frame: the environment point is placed on the
shape surface at a link-frame point that moves over the surface (rolling/sliding), or the shape's
support point is placed on the environment plane; then the poses get noise.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from lcest.errors import GeometryError
from lcest.mesh import load_mesh, mesh_distance, winding_number
from lcest.nonlinear import box_distance, capsule_distance, support_points
from lcest.shapes import Box, Capsule, ContactSpec, Edge, Mesh, Sphere
from lcest.solve import solve_contact

CONTACT_POINT = np.array([0.6, -0.2, 0.5])
NOISE = 1e-4  # m, isotropic position noise of the link origin
SPHERE = Sphere(np.array([0.0, 0.0, 0.3]), 0.05)
CAPSULE = Capsule(np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 0.4, 0.03)
BOX = Box(
    np.array([0.1, 0.2, 0.3]),
    Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(),
    np.array([0.05, 0.0, 0.2]),
)
PLANE_NORMAL = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
PLANE_OFFSET = 0.1

CUBE_VERTICES = np.array(
    [[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=float
)
# outward-facing triangles of the unit cube (vertex index = x + 2 y + 4 z)
CUBE_TRIANGLES = [
    (0, 2, 3), (0, 3, 1), (4, 5, 7), (4, 7, 6), (0, 1, 5), (0, 5, 4),
    (2, 6, 7), (2, 7, 3), (0, 4, 6), (0, 6, 2), (1, 3, 7), (1, 7, 5),
]  # fmt: skip


def write_cube_obj(path: Path) -> Path:
    lines = [f"v {x} {y} {z}" for x, y, z in CUBE_VERTICES]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in CUBE_TRIANGLES]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_cube_stl(path: Path) -> Path:
    lines = ["solid cube"]
    for tri in CUBE_TRIANGLES:
        a, b, c = CUBE_VERTICES[list(tri)]
        normal = np.cross(b - a, c - a)
        normal /= np.linalg.norm(normal)
        lines += [f"facet normal {normal[0]} {normal[1]} {normal[2]}", "outer loop"]
        lines += [f"vertex {v[0]} {v[1]} {v[2]}" for v in (a, b, c)]
        lines += ["endloop", "endfacet"]
    lines.append("endsolid cube")
    path.write_text("\n".join(lines) + "\n")
    return path


def spec(shape, environment="point"):
    return ContactSpec(name="c", link="link3", shape=shape, environment=environment)


def touching_poses(rng, surface_points, noise=NOISE):
    """Poses placing link-frame ``surface_points`` at CONTACT_POINT, plus position noise."""
    n = len(surface_points)
    rot = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.4).as_matrix()
    trans = CONTACT_POINT - np.einsum("nij,nj->ni", rot, surface_points)
    return rot, trans + rng.normal(size=(n, 3)) * noise


def sphere_surface(rng, n):
    direction = rng.normal(size=(n, 3))
    direction[:, 2] = np.abs(direction[:, 2]) + 1.0
    return SPHERE.center + SPHERE.radius * direction / np.linalg.norm(direction, axis=1)[:, None]


def capsule_surface(rng, n):
    along = rng.uniform(0.05, 0.35, n)
    angle = rng.uniform(-1.0, 1.0, n)
    return np.column_stack([CAPSULE.radius * np.cos(angle), CAPSULE.radius * np.sin(angle), along])


def box_face_points(rng, n, half):
    local = rng.uniform(-0.9, 0.9, (n, 3)) * half
    local[:, 0] = half[0]  # the +x face
    return local


def within_3_std(estimate, truth):
    error = estimate.position - truth
    assert np.all(np.abs(error) <= 3 * estimate.std), (error, estimate.std)


@pytest.mark.parametrize("shape_name", ["sphere", "capsule", "box"])
def test_solid_against_point_recovers_truth_within_3_std(shape_name):
    rng = np.random.default_rng({"sphere": 1, "capsule": 2, "box": 3}[shape_name])
    n = 300
    if shape_name == "sphere":
        shape, local = SPHERE, sphere_surface(rng, n)
    elif shape_name == "capsule":
        shape, local = CAPSULE, capsule_surface(rng, n)
    else:
        shape = BOX
        local = box_face_points(rng, n, 0.5 * BOX.size) @ BOX.rotation.T + BOX.translation
    rot, trans = touching_poses(rng, local)
    est = solve_contact(spec(shape), rot, trans)
    assert est.converged and est.identifiable
    within_3_std(est, CONTACT_POINT)
    # sandwich and isotropic agree for isotropic noise within a factor 1.5
    iso = np.sqrt(np.diag(est.covariance_isotropic))
    assert np.all(est.std < 1.5 * iso) and np.all(est.std > iso / 1.5)
    assert est.sigma == pytest.approx(NOISE, rel=0.15)
    # the contact point in the link frame lies on the surface
    assert est.link_point is not None
    assert abs(float(solve_distance(shape, est.link_point))) < 5 * NOISE


def solve_distance(shape, link_point):
    from lcest.nonlinear import shape_distance

    return shape_distance(shape, link_point[None, :])[0][0]


def test_sphere_point_monte_carlo_coverage():
    rng = np.random.default_rng(4)
    runs, n, inside = 200, 80, 0
    local = sphere_surface(rng, n)
    for _ in range(runs):
        rot, trans = touching_poses(rng, local)
        est = solve_contact(spec(SPHERE), rot, trans)
        error = est.position - CONTACT_POINT
        inside += error @ np.linalg.solve(est.covariance, error) <= chi2.ppf(0.95, 3)
    assert 0.90 <= inside / runs <= 0.99


@pytest.mark.parametrize("writer", [write_cube_obj, write_cube_stl])
def test_mesh_sign_inside_and_outside(tmp_path, writer):
    path = writer(tmp_path / ("cube.obj" if writer is write_cube_obj else "cube.stl"))
    mesh = Mesh(path, np.array([0.1, 0.2, 0.3]))
    queries = np.array(
        [[0.0, 0.0, 0.0], [0.04, 0.0, 0.0], [0.06, 0.0, 0.0], [0.0, 0.09, 0.1], [0.0, 0.0, 0.2]]
    )
    distance, grad, nearest = mesh_distance(mesh, queries)
    np.testing.assert_allclose(distance, [-0.05, -0.01, 0.01, -0.01, 0.05], atol=1e-9)
    # the gradient is the outward normal of the nearest face
    np.testing.assert_allclose(grad[1], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(grad[2], [1.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(nearest[4], [0.0, 0.0, 0.15], atol=1e-9)
    # the same as the analytic box
    box = Box(np.array([0.1, 0.2, 0.3]), np.eye(3), np.zeros(3))
    np.testing.assert_allclose(distance, box_distance(box, queries)[0], atol=1e-9)
    np.testing.assert_allclose(winding_number(load_mesh(mesh), queries), [1, 1, 0, 1, 0], atol=1e-9)


def test_mesh_against_point_recovers_truth(tmp_path):
    rng = np.random.default_rng(5)
    mesh = Mesh(write_cube_obj(tmp_path / "cube.obj"), np.array([0.1, 0.2, 0.3]))
    local = box_face_points(rng, 150, np.array([0.05, 0.1, 0.15]))
    rot, trans = touching_poses(rng, local)
    est = solve_contact(spec(mesh), rot, trans)
    assert est.converged and est.identifiable
    within_3_std(est, CONTACT_POINT)


def test_missing_mesh_is_a_geometry_error(tmp_path):
    with pytest.raises(GeometryError, match="not found"):
        load_mesh(Mesh(tmp_path / "nothing.stl", np.ones(3)))


def plane_poses(rng, shape, n=300, noise=NOISE):
    """Random poses with the shape's support point on the plane (support along -normal)."""
    rot = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3).as_matrix()
    trans = rng.uniform(-0.3, 0.3, (n, 3))
    local_normal = np.einsum("nji,j->ni", rot, PLANE_NORMAL)
    support = np.einsum("nij,nj->ni", rot, support_points(shape, local_normal)) + trans
    trans = trans + np.outer(PLANE_OFFSET - support @ PLANE_NORMAL, PLANE_NORMAL)
    return rot, trans + np.outer(rng.normal(size=n) * noise, PLANE_NORMAL)


@pytest.mark.parametrize("shape_name", ["capsule", "box", "mesh"])
def test_solid_against_plane_recovers_truth_within_3_std(tmp_path, shape_name):
    rng = np.random.default_rng({"capsule": 6, "box": 7, "mesh": 8}[shape_name])
    if shape_name == "capsule":
        shape = CAPSULE
    elif shape_name == "box":
        shape = BOX
    else:
        shape = Mesh(write_cube_obj(tmp_path / "cube.obj"), np.array([0.1, 0.2, 0.3]))
    rot, trans = plane_poses(rng, shape)
    est = solve_contact(spec(shape, "plane"), rot, trans)
    assert est.converged and est.identifiable
    normal, offset = est.plane
    assert normal @ PLANE_NORMAL > 0.999  # oriented away from the solid, towards the robot
    # the true plane in the estimate's parameters: tilts towards the reported axes, offset at
    # the pivot (both printed in the message)
    axes, pivot = _axes_and_pivot(est, normal)
    truth = np.array([PLANE_NORMAL @ axes[0], PLANE_NORMAL @ axes[1], PLANE_OFFSET - PLANE_NORMAL @ pivot])
    assert np.all(np.abs(truth) <= 3 * est.std + 1e-6), (truth, est.std)
    assert offset == pytest.approx(PLANE_OFFSET, abs=3 * est.std[2] + 1e-4)


def _axes_and_pivot(est, normal):
    text = est.message.split("towards world ")[1]
    first = np.array([float(v) for v in text.split(")")[0].strip("(").split(",")])
    first -= normal * (first @ normal)
    first /= np.linalg.norm(first)
    # the pivot lies on the reported plane; recover it to full precision from the offset
    pivot_text = est.message.split("about the point (")[1].split(")")[0]
    pivot = np.array([float(v) for v in pivot_text.split(",")])
    pivot += normal * (est.plane[1] - normal @ pivot)
    return (first, np.cross(normal, first)), pivot


def test_capsule_at_rest_against_point_is_not_identifiable():
    rng = np.random.default_rng(9)
    local = np.tile([CAPSULE.radius, 0.0, 0.2], (200, 1))
    rot = np.tile(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), (200, 1, 1))
    trans = CONTACT_POINT - np.einsum("nij,nj->ni", rot, local)
    trans += rng.normal(size=trans.shape) * NOISE
    est = solve_contact(spec(CAPSULE), rot, trans)
    assert not est.identifiable
    assert est.weak_std == float("inf")
    assert np.isinf(est.std).any()
    assert "contact normal" in est.identifiability


def test_robust_loss_ignores_outliers_on_a_sphere():
    rng = np.random.default_rng(10)
    n = 300
    rot, trans = touching_poses(rng, sphere_surface(rng, n))
    bad = rng.choice(n, 30, replace=False)
    trans[bad] += rng.normal(size=(30, 3)) * 0.01  # 1 cm outliers
    plain = solve_contact(spec(SPHERE), rot, trans)
    robust = solve_contact(spec(SPHERE), rot, trans, loss="cauchy")
    assert np.linalg.norm(plain.position - CONTACT_POINT) > 3 * np.linalg.norm(robust.std)
    within_3_std(robust, CONTACT_POINT)
    assert 25 <= robust.downweighted <= 40


def test_edge_against_line_recovers_truth():
    rng = np.random.default_rng(11)
    n = 300
    edge = Edge(np.array([0.05, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]))
    line_dir = np.array([1.0, 0.3, 0.1]) / np.linalg.norm([1.0, 0.3, 0.1])
    line_point = np.array([0.3, 0.2, 0.5])
    rot = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3 + [0.0, 1.2, 0.0]).as_matrix()
    edge_dir = np.einsum("nij,j->ni", rot, edge.direction)
    contact = line_point + np.outer(rng.uniform(-0.2, 0.2, n), line_dir)
    along_edge = rng.uniform(-0.1, 0.1, n)
    trans = contact - np.einsum("nij,j->ni", rot, edge.point) - along_edge[:, None] * edge_dir
    trans += rng.normal(size=(n, 3)) * NOISE
    est = solve_contact(spec(edge, "line"), rot, trans)
    assert est.converged and est.identifiable
    point, direction = est.line
    angle = np.arccos(min(1.0, abs(direction @ line_dir)))
    assert angle < 3 * np.hypot(est.std[0], est.std[1]) + 1e-9
    offset = np.linalg.norm(np.cross(point - line_point, line_dir))
    assert offset < 3 * np.hypot(est.std[2], est.std[3])


def test_capsule_distance_signs_and_ends():
    q = np.array([[0.03, 0.0, 0.2], [0.0, 0.0, 0.2], [0.0, 0.0, -0.05], [0.0, 0.0, 0.45]])
    distance, grad, _ = capsule_distance(CAPSULE, q)
    np.testing.assert_allclose(distance, [0.0, -0.03, 0.02, 0.02], atol=1e-12)
    np.testing.assert_allclose(grad[2], [0.0, 0.0, -1.0])


def test_edge_against_line_with_coplanar_edges_is_not_identifiable():
    # every edge lies in the plane z = 0.5 and turns within it: any line in that plane fits
    rng = np.random.default_rng(12)
    n = 200
    edge = Edge(np.zeros(3), np.array([1.0, 0.0, 0.0]))
    yaw = rng.uniform(-0.5, 0.5, n)
    rot = Rotation.from_rotvec(np.outer(yaw, [0.0, 0.0, 1.0])).as_matrix()
    trans = np.column_stack([rng.uniform(-0.2, 0.2, n), np.zeros(n), np.full(n, 0.5)])
    trans += rng.normal(size=(n, 3)) * np.array([0.0, 0.0, NOISE])
    est = solve_contact(spec(edge, "line"), rot, trans)
    assert not est.identifiable
    assert est.weak_std == float("inf")
    assert np.isinf(est.std).any()

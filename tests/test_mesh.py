"""lcest.mesh: pseudo-normal signs against the winding number, on real and on broken meshes.

The winding number (a sum over every triangle) is the reference the pseudo-normal sign (a few
operations per query) must reproduce: on a real closed mesh (UR5 forearm collision STL from
example-robot-data) for queries whose nearest feature is a face, an edge or a vertex; on a mesh
with a hole, where the winding number decides near the hole; and on a mesh stored inside out.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lcest.mesh import feature_normals, load_mesh, mesh_distance, nearest_points, winding_number
from lcest.shapes import ContactSpec, Mesh
from lcest.solve import solve_contact


@pytest.fixture(scope="module")
def forearm(example_robot_data: Path) -> Mesh:
    return Mesh(example_robot_data / "ur_description/meshes/ur5/collision/forearm.stl", np.ones(3))


def write_stl(path: Path, vertices: np.ndarray, triangles: list[tuple[int, int, int]]) -> Path:
    lines = ["solid s"]
    for tri in triangles:
        corners = vertices[list(tri)]
        lines += ["facet normal 0 0 0", " outer loop"]
        lines += [f"  vertex {x!r} {y!r} {z!r}" for x, y, z in corners.tolist()]
        lines += [" endloop", "endfacet"]
    path.write_text("\n".join([*lines, "endsolid s"]) + "\n")
    return path


CUBE = np.array([[x, y, z] for z in (-0.05, 0.05) for y in (-0.05, 0.05) for x in (-0.05, 0.05)])
CUBE_TRIANGLES = [
    (0, 2, 3), (0, 3, 1), (4, 5, 7), (4, 7, 6), (0, 1, 5), (0, 5, 4),
    (2, 6, 7), (2, 7, 3), (0, 4, 6), (0, 6, 2), (1, 3, 7), (1, 7, 5),
]  # fmt: skip


def queries_at_every_feature(rng: np.random.Generator, mesh_vertices: np.ndarray,
                             triangles: np.ndarray, n: int, reach: float) -> np.ndarray:
    """Points near faces, edge midpoints and vertices, in random directions within ``reach``."""
    corners = mesh_vertices[triangles[rng.integers(0, len(triangles), n)]]
    weights = rng.dirichlet(np.ones(3), n)
    kind = rng.integers(0, 3, n)
    weights[kind == 1] = [0.5, 0.5, 0.0]  # an edge midpoint
    weights[kind == 2] = [1.0, 0.0, 0.0]  # a vertex
    on_surface = np.einsum("nk,nki->ni", weights, corners)
    return on_surface + rng.normal(size=(n, 3)) * reach / np.sqrt(3.0)


def test_pseudo_normal_sign_equals_the_winding_number_on_a_real_mesh(forearm: Mesh) -> None:
    mesh = load_mesh(forearm)
    assert mesh.closed
    rng = np.random.default_rng(1)
    q = queries_at_every_feature(rng, mesh.vertices, mesh.triangles, 3000, 0.004)
    distance, gradient, nearest = mesh_distance(forearm, q)
    reference_inside = winding_number(mesh, q) > 0.5
    assert 0.2 < reference_inside.mean() < 0.8  # both sides are exercised
    np.testing.assert_array_equal(distance < 0.0, reference_inside)
    # and the features: some queries end on edges and vertices, not only in faces
    _, triangle = nearest_points(mesh.bvh, q)
    normals, hole = feature_normals(mesh, nearest, triangle)
    face_normal = mesh.face_normals[triangle]
    off_face = np.einsum("ni,ni->n", normals / np.linalg.norm(normals, axis=1)[:, None],
                         face_normal) < 1.0 - 1e-9
    assert off_face.sum() > 100 and not hole.any()
    np.testing.assert_allclose(np.abs(distance), np.linalg.norm(q - nearest, axis=1), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(gradient, axis=1), 1.0, atol=1e-9)


def test_a_mesh_stored_inside_out_gives_the_same_signs(tmp_path: Path) -> None:
    outward = Mesh(write_stl(tmp_path / "out.stl", CUBE, CUBE_TRIANGLES), np.ones(3))
    inverted = Mesh(write_stl(tmp_path / "in.stl", CUBE, [t[::-1] for t in CUBE_TRIANGLES]),
                    np.ones(3))
    rng = np.random.default_rng(2)
    q = rng.uniform(-0.08, 0.08, (500, 3))
    d_out = mesh_distance(outward, q)[0]
    d_in = mesh_distance(inverted, q)[0]
    inside_box = np.all(np.abs(q) < 0.05, axis=1)
    np.testing.assert_array_equal(d_out < 0, inside_box)
    np.testing.assert_allclose(d_in, d_out, atol=1e-12)
    np.testing.assert_array_equal(winding_number(load_mesh(inverted), q) > 0.5, inside_box)


def test_near_a_hole_the_winding_number_decides(tmp_path: Path) -> None:
    # the +z face (triangles 2 and 3) removed: an open box
    open_box = Mesh(write_stl(tmp_path / "open.stl", CUBE,
                              [t for k, t in enumerate(CUBE_TRIANGLES) if k not in (2, 3)]),
                    np.ones(3))
    mesh = load_mesh(open_box)
    assert not mesh.closed and mesh.open_edges.sum() == 4
    rng = np.random.default_rng(3)
    # just below the missing face's rim, inside, and just outside the rim
    q = np.concatenate([
        np.column_stack([rng.uniform(-0.045, 0.045, (50, 2)), np.full(50, 0.049)]),
        np.column_stack([rng.uniform(-0.045, 0.045, (50, 2)), np.full(50, 0.0)]),
        np.column_stack([np.full(50, 0.052), rng.uniform(-0.04, 0.04, 50), np.full(50, 0.051)]),
    ])
    distance = mesh_distance(open_box, q)[0]
    np.testing.assert_array_equal(distance < 0, winding_number(mesh, q) > 0.5)
    assert (distance[50:100] < 0).all() and (distance[100:] > 0).all()


def test_a_contact_on_a_real_mesh_is_recovered_within_3_std(forearm: Mesh) -> None:
    mesh = load_mesh(forearm)
    rng = np.random.default_rng(4)
    centres = mesh.vertices[mesh.triangles].mean(axis=1)
    seed = centres[np.argmax(centres[:, 0])]
    patch = np.flatnonzero(np.linalg.norm(centres - seed, axis=1) < 0.03)
    n = 400
    corners = mesh.vertices[mesh.triangles[rng.choice(patch, n)]]
    local = np.einsum("nk,nki->ni", rng.dirichlet(np.ones(3), n), corners)
    truth = np.array([0.5, -0.2, 0.4])
    rotations = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.3).as_matrix()
    noise = 1e-4
    translations = truth - np.einsum("nij,nj->ni", rotations, local) + rng.normal(size=(n, 3)) * noise
    estimate = solve_contact(ContactSpec("forearm", "forearm_link", forearm, "point"),
                             rotations, translations)
    assert estimate.converged and estimate.identifiable
    assert estimate.position is not None
    z = (estimate.position - truth) / estimate.std
    assert np.all(np.abs(z) < 3.0), z
    # the std is of the size the noise makes (not inflated by a wrong local minimum)
    assert estimate.rms_residual == pytest.approx(noise, rel=0.3)

"""A mesh's ``origin: {xyz, rpy}`` (mesh frame -> link frame): loaded, written back, honoured.

Estimate with a mesh placed by an origin must equal estimate with the same mesh file whose
vertices were moved by that origin beforehand (identity origin), for point and plane contacts.
The mesh loader (assimp) keeps vertices in single precision, so the two files agree to about
1e-8 m (float32 spacing at 0.1 m); the comparisons allow 1e-7 m.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lcest.errors import GeometryError
from lcest.geometry import geometry_to_yaml, load_geometry, rpy_matrix
from lcest.nonlinear import shape_distance, solve_nonlinear, support_points
from lcest.shapes import ContactSpec, Mesh

RPY = np.array([0.3, -0.2, 0.5])
XYZ = np.array([0.04, -0.03, 0.11])
# a tetrahedron-capped prism: not symmetric, so a wrong transform cannot hide
VERTICES = np.array([
    [0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [0.0, 0.06, 0.0], [0.0, 0.0, 0.05],
])
FLOAT32 = 1e-7  # metres: what single-precision vertices at 0.1 m can disagree by, with margin
TRIANGLES = [(0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3)]  # outward


def write_stl(path: Path, vertices: np.ndarray) -> Path:
    lines = ["solid t"]
    for tri in TRIANGLES:
        p = vertices[list(tri)]
        n = np.cross(p[1] - p[0], p[2] - p[0])
        n /= np.linalg.norm(n)
        lines += [f"facet normal {n[0]} {n[1]} {n[2]}", " outer loop"]
        lines += [f"  vertex {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in p]
        lines += [" endloop", "endfacet"]
    path.write_text("\n".join([*lines, "endsolid t"]) + "\n")
    return path


@pytest.fixture()
def meshes(tmp_path: Path) -> tuple[Mesh, Mesh]:
    """The mesh placed by an origin, and the same mesh pre-transformed (identity origin)."""
    rotation = rpy_matrix(RPY)
    placed = Mesh(write_stl(tmp_path / "part.stl", VERTICES), np.ones(3), rotation, XYZ)
    moved = Mesh(write_stl(tmp_path / "moved.stl", VERTICES @ rotation.T + XYZ), np.ones(3))
    return placed, moved


def test_distances_normals_and_support_points_match_the_moved_file(
    meshes: tuple[Mesh, Mesh],
) -> None:
    placed, moved = meshes
    rng = np.random.default_rng(3)
    q = XYZ + rng.normal(0.0, 0.05, (200, 3))
    distance, normal, nearest = shape_distance(placed, q)
    distance_m, normal_m, nearest_m = shape_distance(moved, q)
    np.testing.assert_allclose(distance, distance_m, atol=FLOAT32)
    np.testing.assert_allclose(nearest, nearest_m, atol=FLOAT32)
    # a unit normal's direction is uncertain by FLOAT32 / distance: compare distance * normal
    np.testing.assert_allclose(normal * np.abs(distance)[:, None],
                               normal_m * np.abs(distance_m)[:, None], atol=2 * FLOAT32)
    assert np.any(distance < 0) and np.any(distance > 0)  # inside and outside: signs checked
    normals = Rotation.random(50, random_state=4).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(support_points(placed, normals), support_points(moved, normals),
                               atol=FLOAT32)


@pytest.mark.parametrize("environment", ["point", "plane"])
def test_estimate_with_an_origin_equals_the_pre_transformed_mesh(
    meshes: tuple[Mesh, Mesh], environment: str
) -> None:
    placed, moved = meshes
    rng = np.random.default_rng(5)
    n = 300
    rotations = Rotation.from_rotvec(rng.normal(0.0, 0.4, (n, 3))).as_matrix()
    if environment == "point":
        # the link turns about a world point on the mesh surface (a face interior), plus noise
        face = VERTICES[[1, 2, 3]].mean(axis=0) @ rpy_matrix(RPY).T + XYZ
        translations = np.array([0.3, 0.1, 0.5]) - np.einsum("nij,j->ni", rotations, face)
    else:
        translations = rng.normal(0.0, 0.02, (n, 3))
        low = support_points(moved, np.einsum("nji,j->ni", rotations, [0.0, 0.0, 1.0]))
        # lift every pose so its lowest point sits on the plane z = 0.2
        translations[:, 2] += 0.2 - (np.einsum("nij,nj->ni", rotations, low) + translations)[:, 2]
    translations += rng.normal(0.0, 1e-4, (n, 3))
    estimates = [
        solve_nonlinear(ContactSpec("m", "link", mesh, environment),  # type: ignore[arg-type]
                        rotations, translations)
        for mesh in (placed, moved)
    ]
    a, b = estimates
    if environment == "point":
        assert a.position is not None and b.position is not None
        np.testing.assert_allclose(a.position, b.position, atol=FLOAT32)
    else:
        assert a.plane is not None and b.plane is not None
        np.testing.assert_allclose(a.plane[0], b.plane[0], atol=FLOAT32)
        assert a.plane[1] == pytest.approx(b.plane[1], abs=FLOAT32)
    assert a.rms_residual == pytest.approx(b.rms_residual, rel=1e-6)
    assert a.rms_residual < 5e-4  # a real contact was found, not two equal failures


def _geometry(folder: Path, shape: str) -> Path:
    path = folder / "g.yaml"
    path.write_text(
        "lcest: 1\nrobot: puma560\ncontacts:\n  - name: part\n    link: link3\n"
        f"    shape: {shape}\n    environment: point\n"
    )
    return path


def test_geometry_reads_and_writes_the_mesh_origin(meshes: tuple[Mesh, Mesh], tmp_path: Path) -> None:
    placed, _ = meshes
    path = _geometry(tmp_path, f"{{type: mesh, file: part.stl, origin: {{xyz: {XYZ.tolist()}, "
                                f"rpy: {RPY.tolist()}}}, scale: 2}}")
    geometry = load_geometry(path, load_model=False)
    mesh = geometry.contacts[0].shape
    assert isinstance(mesh, Mesh)
    np.testing.assert_allclose(mesh.rotation, placed.rotation, atol=1e-15)
    np.testing.assert_allclose(mesh.translation, XYZ)
    text = geometry_to_yaml(geometry, tmp_path / "out" / "g.yaml")
    assert "origin:" in text and "../part.stl" in text
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "g.yaml").write_text(text)
    assert load_geometry(tmp_path / "out" / "g.yaml", load_model=False) == geometry
    # no origin: identity, and none written back
    plain = load_geometry(_geometry(tmp_path, "{type: mesh, file: part.stl}"), load_model=False)
    shape = plain.contacts[0].shape
    assert isinstance(shape, Mesh)
    np.testing.assert_array_equal(shape.rotation, np.eye(3))
    assert "origin" not in geometry_to_yaml(plain)


@pytest.mark.parametrize(
    ("shape", "problem"),
    [
        ("{type: mesh, file: part.stl, origin: {xyz: [0, 0]}}", r"shape\.origin\.xyz: expected"),
        ("{type: mesh, file: part.stl, origin: {rpy: [0, 0, x]}}", r"shape\.origin\.rpy\[2\]"),
        ("{type: mesh, file: part.stl, origin: {xzy: [0, 0, 0]}}", r"shape\.origin\.xzy: unknown"),
    ],
)
def test_bad_mesh_origin_names_the_key(meshes: tuple[Mesh, Mesh], tmp_path: Path, shape: str,
                                       problem: str) -> None:
    with pytest.raises(GeometryError, match=problem):
        load_geometry(_geometry(tmp_path, shape), load_model=False)


def test_free_names_of_box_and_mesh(meshes: tuple[Mesh, Mesh], tmp_path: Path) -> None:
    ok = load_geometry(_geometry(tmp_path, "{type: mesh, file: part.stl}\n    free: [pose]"),
                       load_model=False)
    assert ok.contacts[0].free == ("pose",)
    with pytest.raises(GeometryError, match=r"free\[0\]: 'scale' is not a parameter of a mesh"):
        load_geometry(_geometry(tmp_path, "{type: mesh, file: part.stl}\n    free: [scale]"),
                      load_model=False)
    box = load_geometry(_geometry(tmp_path, "{type: box, size: [0.1, 0.1, 0.1]}\n"
                                            "    free: [origin, rotation, size]"), load_model=False)
    assert box.contacts[0].free == ("origin", "rotation", "size")

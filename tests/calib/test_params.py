"""Minimal parametrisation: unit directions by construction, gauge-free edges, free selection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from lcest.calib.params import perpendicular_basis, shape_model, tilt, tilt_jacobian

from lcest.errors import GeometryError
from lcest.shapes import Capsule, ContactSpec, Edge, Face, Prior


def edge_spec(**kw: object) -> ContactSpec:
    shape = Edge(point=np.array([0.06, -0.045, 0.0]), direction=np.array([0.0, 0.0, 1.0]))
    return ContactSpec("forearm_edge", "link3", shape, "point", **kw)  # type: ignore[arg-type]


def test_tilt_is_unit_and_its_jacobian_matches_differences() -> None:
    rng = np.random.default_rng(0)
    u0 = rng.normal(size=3)
    u0 /= np.linalg.norm(u0)
    e1, e2, _ = perpendicular_basis(u0)
    assert abs(e1 @ u0) < 1e-15 and abs(e2 @ u0) < 1e-15 and abs(e1 @ e2) < 1e-15
    for a, b in rng.normal(scale=0.3, size=(5, 2)):
        u = tilt(u0, e1, e2, a, b)
        assert abs(np.linalg.norm(u) - 1.0) < 1e-15
        # the tilt angle is atan(hypot(a, b))
        assert math.isclose(math.acos(u @ u0), math.atan(math.hypot(a, b)), rel_tol=1e-9)
        h = 1e-7
        numeric = np.column_stack([
            (tilt(u0, e1, e2, a + h, b) - tilt(u0, e1, e2, a - h, b)) / (2 * h),
            (tilt(u0, e1, e2, a, b + h) - tilt(u0, e1, e2, a, b - h)) / (2 * h),
        ])
        assert np.allclose(tilt_jacobian(u0, e1, e2, a, b), numeric, atol=1e-8)


def test_edge_has_no_offset_along_itself_and_names_follow_link_axes() -> None:
    model = shape_model(edge_spec(prior=Prior(point=0.03, direction_deg=5.0)))
    assert model.names == ("point.x", "point.y", "direction.x", "direction.y")
    assert np.allclose(model.e1, [1, 0, 0]) and np.allclose(model.e2, [0, 1, 0])
    stds = [p.prior_std for p in model.parameters]
    assert stds[:2] == [0.03, 0.03]
    assert stds[2] == pytest.approx(math.tan(math.radians(5.0)))
    moved = model.shape_at(np.array([0.01, -0.02, 0.0, 0.0]))
    assert isinstance(moved, Edge)
    # the point moves only across the edge: its coordinate along the edge is unchanged
    assert np.allclose(moved.point, [0.07, -0.065, 0.0])


def test_face_moves_along_its_normal_only() -> None:
    face = Face(point=np.array([0.0, 0.0, 0.1]), normal=np.array([0.0, 0.0, 1.0]))
    model = shape_model(ContactSpec("pad", "link3", face, "point"))
    assert model.names == ("offset", "normal.x", "normal.y")
    moved = model.shape_at(np.array([0.005, 0.0, 0.0]))
    assert isinstance(moved, Face)
    assert np.allclose(moved.point, [0.0, 0.0, 0.105])


def test_capsule_length_and_axial_position_are_fixed_by_default() -> None:
    capsule = Capsule(point=np.zeros(3), direction=np.array([1.0, 0, 0]), length=0.3, radius=0.04)
    model = shape_model(ContactSpec("arm", "link2", capsule, "point"))
    assert dict(zip(model.names, model.free)) == {
        "point.y": True, "point.z": True, "direction.y": True, "direction.z": True,
        "radius": True, "length": False, "point.along": False,
    }
    only_radius = shape_model(ContactSpec("arm", "link2", capsule, "point"), free=("radius",))
    assert sum(only_radius.free) == 1


def test_unknown_free_parameter_names_the_known_ones() -> None:
    with pytest.raises(GeometryError, match=r"'radius' is not a parameter of an edge.*point"):
        shape_model(edge_spec(), free=("radius",), source="g.yaml")


def test_box_is_calibrated_by_its_pose() -> None:
    # (box and mesh parametrisations are tested in test_mesh_box.py)
    from lcest.shapes import Box

    box = Box(size=np.ones(3), rotation=np.eye(3), translation=np.zeros(3))
    model = shape_model(ContactSpec("b", "link3", box, "point"), source="g.yaml")
    assert model.names[:6] == ("origin.x", "origin.y", "origin.z",
                               "rotation.x", "rotation.y", "rotation.z")


def test_geometry_file_free_names_map_onto_the_minimal_parameters() -> None:
    face = Face(point=np.array([0.0, 0.0, 0.1]), normal=np.array([0.0, 0.0, 1.0]))
    spec = ContactSpec("pad", "link3", face, "point", free=("point",))
    assert shape_model(spec).free == (True, False, False)
    edge = shape_model(edge_spec(free=("direction",)))
    assert edge.free == (False, False, True, True)

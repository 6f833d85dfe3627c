"""Tests for lcest/geometry.py: geometry YAML loading, validation, safe YAML and the round trip."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from lcest.errors import GeometryError, ModelError
from lcest.geometry import (
    Geometry,
    geometry_to_yaml,
    load_geometry,
    load_yaml_file,
    write_geometry,
)
from lcest.shapes import Box, Capsule, Edge, Face, Mesh, Point, Sphere

EVERY_SHAPE_YAML = """\
lcest: 1
robot: puma560
joint_names: {shoulder: joint1, elbow: joint3}
contacts:
  - {name: edge, link: link3, shape: {type: edge, point: [0.06, -0.045, 0], direction: [0, 0, 2]},
     environment: point}
  - {name: face, link: link2, shape: {type: face, point: [0, 0, 0.1], normal: [0, 3, 4]},
     environment: point, free: [point]}
  - {name: probe, link: flange, shape: {type: point, point: [0, 0, 0.05]}, environment: plane}
  - name: capsule
    link: link3
    shape: {type: capsule, point: [0, 0, 0], direction: [0, 0, 1], length: 0.43, radius: 0.04}
    environment: line
    prior: {point: 0.02, direction_deg: 3, radius: 0.005}
    free: [point, radius]
  - {name: sphere, link: link6, shape: {type: sphere, center: [0, 0, 0.1], radius: 0.03},
     environment: plane, sigma: 1e-3}
  - name: box
    link: link4
    shape: {type: box, size: [0.1, 0.05, 0.2], origin: {xyz: [0, 0, 0.1], rpy: [0.1, -0.2, 0.3]}}
    environment: point
  - {name: box_default_origin, link: link5, shape: {type: box, size: [0.1, 0.1, 0.1]},
     environment: point}
  - {name: mesh, link: link3, shape: {type: mesh, file: meshes/forearm.stl, scale: 0.001},
     environment: point}
  - {name: mesh3, link: link3, shape: {type: mesh, file: meshes/forearm.stl, scale: [1, 2, 3]},
     environment: point}
"""

# A tiny valid ASCII STL (one triangle); the loader only checks that the file exists.
STL = """solid t
facet normal 0 0 1
 outer loop
  vertex 0 0 0
  vertex 1 0 0
  vertex 0 1 0
 endloop
endfacet
endsolid t
"""

URDF = """<?xml version="1.0"?>
<robot name="slider">
  <link name="base_link"/>
  <link name="carriage"/>
  <joint name="rail" type="prismatic">
    <parent link="base_link"/><child link="carriage"/>
    <origin xyz="0 0 0.5"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""


def write(folder: Path, text: str, name: str = "geometry.yaml") -> Path:
    path = folder / name
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture
def every_shape(tmp_path: Path) -> Path:
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "forearm.stl").write_text(STL)
    return write(tmp_path, EVERY_SHAPE_YAML)


@pytest.fixture
def puma_example_yaml(forearm_edge_geometry: str) -> str:
    """The paper's setup (conftest `forearm_edge_geometry`) with a sigma and a ruler prior."""
    return forearm_edge_geometry + "    sigma: 0.0005\n    prior: {point: 0.03, direction_deg: 5}\n"


# --------------------------------------------------------------------------------- valid files
def test_puma_paper_geometry(tmp_path: Path, puma_example_yaml: str) -> None:
    geometry = load_geometry(write(tmp_path, puma_example_yaml))
    assert geometry.robot is not None and geometry.robot.name == "puma560"
    assert geometry.robot_spec == "puma560" and geometry.robot_path is None
    (contact,) = geometry.contacts
    assert contact.name == "forearm_edge" and contact.link == "link3"
    assert isinstance(contact.shape, Edge)
    np.testing.assert_array_equal(contact.shape.point, [0.06, -0.045, 0.0])
    np.testing.assert_array_equal(contact.shape.direction, [0.0, 0.0, 1.0])
    assert contact.environment == "point"
    assert contact.sigma == 0.0005
    assert contact.prior is not None
    assert (contact.prior.point, contact.prior.direction_deg) == (0.03, 5.0)
    assert contact.prior.radius is None
    assert geometry.contact("forearm_edge") is contact
    assert geometry.robot.joints_moving(contact.link) == ("joint1", "joint2", "joint3")


def test_every_shape_type(every_shape: Path) -> None:
    geometry = load_geometry(every_shape)
    shapes = {c.name: c.shape for c in geometry.contacts}
    assert geometry.joint_names == {"shoulder": "joint1", "elbow": "joint3"}
    edge, face = shapes["edge"], shapes["face"]
    assert isinstance(edge, Edge) and isinstance(face, Face)
    np.testing.assert_allclose(edge.direction, [0, 0, 1])  # normalised
    np.testing.assert_allclose(face.normal, [0, 0.6, 0.8])
    assert isinstance(shapes["probe"], Point)
    capsule = shapes["capsule"]
    assert isinstance(capsule, Capsule) and (capsule.length, capsule.radius) == (0.43, 0.04)
    sphere = shapes["sphere"]
    assert isinstance(sphere, Sphere) and sphere.radius == 0.03
    assert geometry.contact("sphere").sigma == 1e-3  # YAML 1.2 style float without a dot
    box = shapes["box"]
    assert isinstance(box, Box)
    np.testing.assert_allclose(box.translation, [0, 0, 0.1])
    np.testing.assert_allclose(box.rotation @ box.rotation.T, np.eye(3), atol=1e-15)
    # URDF rpy convention: R = Rz(yaw) Ry(pitch) Rx(roll)
    r, p, y = 0.1, -0.2, 0.3
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    np.testing.assert_allclose(box.rotation, Rz @ Ry @ Rx, atol=1e-15)
    default_box = shapes["box_default_origin"]
    assert isinstance(default_box, Box)
    np.testing.assert_array_equal(default_box.rotation, np.eye(3))
    mesh, mesh3 = shapes["mesh"], shapes["mesh3"]
    assert isinstance(mesh, Mesh) and isinstance(mesh3, Mesh)
    assert mesh.file == (every_shape.parent / "meshes" / "forearm.stl").resolve()
    np.testing.assert_array_equal(mesh.scale, [0.001] * 3)
    np.testing.assert_array_equal(mesh3.scale, [1, 2, 3])
    assert geometry.contact("capsule").free == ("point", "radius")
    assert geometry.contact("edge").free is None


def test_urdf_robot_package_dirs_and_package_mesh(tmp_path: Path) -> None:
    (tmp_path / "description" / "my_robot" / "meshes").mkdir(parents=True)
    (tmp_path / "description" / "my_robot" / "meshes" / "carriage.stl").write_text(STL)
    (tmp_path / "slider.urdf").write_text(URDF)
    config = tmp_path / "config"
    config.mkdir()
    path = write(
        config,
        """\
        lcest: 1
        robot: ../slider.urdf
        package_dirs: [../description]
        joint_names: {x_axis: rail}
        contacts:
          - name: side
            link: carriage
            shape: {type: mesh, file: "package://my_robot/meshes/carriage.stl"}
            environment: plane
        """,
    )
    geometry = load_geometry(path)
    assert geometry.robot is not None and geometry.robot.joint_names == ("rail",)
    assert geometry.robot_path == config / "../slider.urdf"
    assert geometry.package_dirs == ((tmp_path / "description").resolve(),)
    shape = geometry.contacts[0].shape
    assert isinstance(shape, Mesh)
    assert shape.file == (tmp_path / "description/my_robot/meshes/carriage.stl").resolve()


def test_load_without_model_then_require_robot(tmp_path: Path, puma_example_yaml: str) -> None:
    path = write(tmp_path, puma_example_yaml.replace("link: link3", "link: link33"))
    geometry = load_geometry(path, load_model=False)  # links are not checked without the model
    assert geometry.robot is None
    with pytest.raises(GeometryError, match=r"contacts\[0\]\.link: 'link33' is not a link"):
        geometry.require_robot()
    good = load_geometry(write(tmp_path, puma_example_yaml, "good.yaml"), load_model=False)
    assert good.require_robot().name == "puma560"
    assert good.robot is good.require_robot()


def test_contact_lookup_lists_names(every_shape: Path) -> None:
    geometry = load_geometry(every_shape)
    with pytest.raises(GeometryError, match=r"no contact named 'sphere2'.*did you mean sphere"):
        geometry.contact("sphere2")


# ---------------------------------------------------------------------------------- round trip
def test_round_trip_is_faithful(every_shape: Path, tmp_path: Path) -> None:
    first = load_geometry(every_shape)
    text = geometry_to_yaml(first)
    again = load_geometry(write(every_shape.parent, text, "again.yaml"))
    assert again == first
    third = load_geometry(write(every_shape.parent, geometry_to_yaml(again), "third.yaml"))
    assert third == first
    # numbers are written in full precision: the unit direction and normal come back bit-exact
    face_third, face_first = third.contact("face").shape, first.contact("face").shape
    assert isinstance(face_third, Face) and isinstance(face_first, Face)
    assert np.array_equal(face_third.normal, face_first.normal)
    # a changed value is not equal
    moved = load_geometry(
        write(every_shape.parent, text.replace("0.43", "0.44"), "moved.yaml")
    )
    assert moved != first


def test_round_trip_to_another_folder_rewrites_relative_paths(tmp_path: Path) -> None:
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "link.stl").write_text(STL)
    (tmp_path / "slider.urdf").write_text(URDF)
    source = write(
        tmp_path,
        """\
        lcest: 1
        robot: slider.urdf
        package_dirs: [meshes]
        contacts:
          - {name: m, link: carriage, shape: {type: mesh, file: meshes/link.stl}, environment: point}
        """,
    )
    geometry = load_geometry(source)
    out = tmp_path / "out" / "deep" / "calibrated.yaml"
    out.parent.mkdir(parents=True)
    write_geometry(geometry, out, comment="calibrated by lcest\nfrom 3 sessions")
    text = out.read_text()
    assert text.startswith("# calibrated by lcest\n# from 3 sessions\n")
    assert "robot: ../../slider.urdf" in text
    assert load_geometry(out) == geometry


def test_calibrate_metadata_is_accepted_kept_and_written(tmp_path: Path, puma_example_yaml: str) -> None:
    path = write(
        tmp_path,
        puma_example_yaml
        + """\
    std: {point: [0.001, 0.02, 0.001]}
    held_at_prior: [point.y]
provenance: {tool: lcest 0.1.0, logs: [a.bag, b.bag]}
""",
    )
    geometry = load_geometry(path)
    assert geometry.metadata == {"provenance": {"tool": "lcest 0.1.0", "logs": ["a.bag", "b.bag"]}}
    contact = geometry.contacts[0]
    assert contact.metadata == {"std": {"point": [0.001, 0.02, 0.001]}, "held_at_prior": ["point.y"]}
    again = load_geometry(write(tmp_path, geometry_to_yaml(geometry), "again.yaml"))
    assert again == geometry
    assert again.contacts[0].metadata == contact.metadata


def test_writer_emits_no_aliases_for_shared_objects(tmp_path: Path, puma_example_yaml: str) -> None:
    from dataclasses import replace

    geometry = load_geometry(write(tmp_path, puma_example_yaml))
    shared = [0.001, 0.002, 0.003]
    contact = replace(
        geometry.contacts[0],
        metadata={"std": {"point": np.array(shared), "direction": shared}},
    )
    text = geometry_to_yaml(replace(geometry, contacts=(contact,), metadata={"provenance": shared}))
    assert "&" not in text and "*" not in text
    reloaded = load_geometry(write(tmp_path, text, "again.yaml"))
    assert reloaded.contacts[0].metadata["std"]["point"] == shared


# ------------------------------------------------------------------------------ validation errors
BASE = {
    "lcest": 1,
    "robot": "puma560",
    "contacts": [
        {
            "name": "forearm_edge",
            "link": "link3",
            "shape": {"type": "edge", "point": [0.06, -0.045, 0.0], "direction": [0, 0, 1]},
            "environment": "point",
        }
    ],
}


def edited(**changes: object) -> dict:
    """BASE with dotted-path changes; a value of ... deletes the key."""
    import copy

    document: dict = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        keys = dotted.split("__")
        node: object = document
        for key in keys[:-1]:
            node = node[int(key)] if isinstance(node, list) else node[key]  # type: ignore[index]
        last = keys[-1]
        if value is ...:
            del node[last]  # type: ignore[attr-defined]
        else:
            node[int(last) if isinstance(node, list) else last] = value  # type: ignore[index]
    return document


C = "contacts__0__"
S = C + "shape__"
CASES = [
    (edited(**{S + "directon": [0, 0, 1]}),
     r"contacts\[0\]\.shape\.directon: unknown key \(did you mean direction\?\); "
     r"expected one of point, direction"),
    (edited(**{C + "sigmaa": 1.0}), r"contacts\[0\]\.sigmaa: unknown key"),
    (edited(robots="puma560"), r"robots: unknown key \(did you mean robot\?\)"),
    (edited(**{S + "direction": [0, 0, 0]}), r"contacts\[0\]\.shape\.direction: zero-length"),
    (edited(**{S + "direction": [0, 0]}), r"shape\.direction: expected a list of 3 numbers"),
    (edited(**{S + "point": "0 0 0"}), r"shape\.point: expected a list of 3 numbers"),
    (edited(**{S + "point": [0, "a", 0]}), r"shape\.point\[1\]: expected a number"),
    (edited(**{S + "point": [0, True, 0]}), r"shape\.point\[1\]: expected a number"),
    (edited(**{S + "point": [0, float("nan"), 0]}), r"shape\.point\[1\]: must be finite"),
    (edited(**{S + "point": [float("inf"), 0, 0]}), r"shape\.point\[0\]: must be finite"),
    (edited(**{C + "shape": {"type": "sphere", "center": [0, 0, 0], "radius": -0.1}}),
     r"shape\.radius: must be positive"),
    (edited(**{C + "shape": {"type": "capsule", "point": [0, 0, 0], "direction": [1, 0, 0],
                             "length": 0, "radius": 0.1}}),
     r"shape\.length: must be positive"),
    (edited(**{C + "shape": {"type": "box", "size": [0.1, 0, 0.1]}}),
     r"shape\.size\[1\]: must be positive"),
    (edited(**{C + "shape": {"type": "box", "size": [1, 1, 1], "origin": {"xyz": [0, 0, 0],
                                                                         "rot": [0, 0, 0]}}}),
     r"shape\.origin\.rot: unknown key; expected one of xyz, rpy"),
    (edited(**{C + "shape": {"type": "face", "point": [0, 0, 0]}}),
     r"shape\.normal: missing required key"),
    (edited(**{C + "shape": {"type": "cylinder", "radius": 1}}),
     r"shape\.type: unknown shape type 'cylinder'; expected one of edge, face"),
    (edited(**{C + "shape": {"point": [0, 0, 0]}}), r"shape\.type: missing"),
    (edited(**{C + "shape": {"type": "mesh", "file": "nothere.stl"}}),
     r"shape\.file: mesh file .*nothere\.stl not found"),
    (edited(**{C + "shape": {"type": "mesh", "file": "package://pkg/m.stl"}}),
     r"shape\.file: mesh package://pkg/m\.stl not found in package_dirs"),
    (edited(**{C + "environment": "wall"}),
     r"contacts\[0\]\.environment: unknown environment 'wall'; expected one of point, plane"),
    (edited(**{C + "environment": ...}), r"contacts\[0\]\.environment: missing required key"),
    (edited(**{C + "sigma": 0}), r"contacts\[0\]\.sigma: must be positive"),
    (edited(**{C + "sigma": "small"}), r"contacts\[0\]\.sigma: expected a number"),
    (edited(**{C + "prior": {"point": -1}}), r"contacts\[0\]\.prior\.point: must be positive"),
    (edited(**{C + "prior": {"angle": 1}}), r"contacts\[0\]\.prior\.angle: unknown key"),
    (edited(**{C + "free": ["radius"]}),
     r"contacts\[0\]\.free\[0\]: 'radius' is not a parameter of a edge; expected one of point"),
    (edited(**{C + "free": "point"}), r"contacts\[0\]\.free: expected a list"),
    (edited(**{C + "name": ""}), r"contacts\[0\]\.name: expected non-empty text"),
    (edited(**{C + "link": "lnk3"}),
     r"contacts\[0\]\.link: 'lnk3' is not a link or frame of robot puma560; close matches: link3"),
    (edited(contacts=[]), r"contacts: expected a non-empty list"),
    (edited(contacts=[BASE["contacts"][0], BASE["contacts"][0]]),  # type: ignore[index]
     r"contacts\[1\]\.name: duplicate contact name 'forearm_edge' \(also contacts\[0\]\)"),
    (edited(robot=...), r"robot: missing required key"),
    (edited(robot="nothere.urdf"), r"robot: URDF file .*nothere\.urdf not found"),
    (edited(package_dirs=["nowhere"]), r"package_dirs\[0\]: folder .*nowhere not found"),
    (edited(package_dirs="nowhere"), r"package_dirs: expected a list"),
    (edited(joint_names={"shoulder": "joint7"}),
     r"joint_names\.shoulder: 'joint7' is not a joint of robot puma560 .*close matches: joint"),
    (edited(joint_names={"a": "joint1", "b": "joint1"}),
     r"joint_names\.b: model joint 'joint1' is already given by log joint 'a'"),
    (edited(joint_names=["joint1"]), r"joint_names: expected a mapping"),
    (edited(lcest=2), r"lcest: unsupported format version 2"),
    (edited(lcest="1"), r"lcest: unsupported format version '1'"),
    (edited(lcest=True), r"lcest: unsupported format version True"),
    (edited(lcest=...), r"lcest: missing format version"),
]


@pytest.mark.parametrize(("document", "message"), CASES, ids=[m[:40] for _, m in CASES])
def test_validation_error_names_file_and_key(
    tmp_path: Path, document: dict, message: str
) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(document))
    with pytest.raises(GeometryError, match=message) as info:
        load_geometry(path)
    assert info.value.path == str(path)
    assert str(info.value).startswith(f"{path}: ")


def test_bad_urdf_named_in_error(tmp_path: Path) -> None:
    (tmp_path / "broken.urdf").write_text("<robot name='x'><link></robot>")
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(edited(robot="broken.urdf")))
    with pytest.raises(ModelError, match="XML error") as info:
        load_geometry(path)
    assert info.value.path == str(tmp_path / "broken.urdf")


# ------------------------------------------------------------------------------------ safe YAML
@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "the geometry file is empty"),
        (b"# only a comment\n", "the geometry file is empty"),
        (b"- lcest: 1\n", "must be a YAML mapping .* not a list"),
        (b"just text\n", "must be a YAML mapping .* not a text"),
        (b"robot: puma560\n", "lcest: missing format version"),
        (b"lcest: 1\nrobot: [unclosed\n", r"not valid YAML: .* at line 3, column 1"),
        (b"lcest: 1\nrobot: a\nrobot: b\n", "not valid YAML: duplicate key 'robot' at line 3"),
        (b"\xff\xfe\x00garbage", "not a text \\(UTF-8\\) YAML file"),
        (b"lcest: 1\nx: !!python/object/apply:os.system [echo hi]\n", "not valid YAML"),
        (b"lcest: 1\n1: 2\n", "1: keys must be text"),
    ],
)
def test_yaml_file_refusals(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "g.yaml"
    path.write_bytes(content)
    with pytest.raises(GeometryError, match=message) as info:
        load_yaml_file(path, "geometry")
    assert info.value.path == str(path)


def test_yaml_alias_bomb_is_refused(tmp_path: Path) -> None:
    # "billion laughs": nine levels of ten aliases each expand to 10^9 values
    lines = ["lcest: 1", 'a0: &a0 ["lol"]']
    for level in range(1, 10):
        previous = f"*a{level - 1}"
        lines.append(f"a{level}: &a{level} [{', '.join([previous] * 10)}]")
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(GeometryError, match=r"refused YAML: more than .* values once aliases"):
        load_yaml_file(path, "truth")


def test_yaml_many_aliases_refused_a_few_allowed(tmp_path: Path, puma_example_yaml: str) -> None:
    many = tmp_path / "many.yaml"
    many.write_text("lcest: 1\nv: &v [0, 0, 1]\nlist: [" + ", ".join(["*v"] * 101) + "]\n")
    with pytest.raises(GeometryError, match="more than 100 YAML aliases"):
        load_yaml_file(many, "reference")
    few = write(
        tmp_path,
        puma_example_yaml.replace("direction: [0, 0, 1]", "direction: &up [0, 0, 1]")
        + "  - {name: second, link: link3, environment: point,\n"
        "     shape: {type: edge, point: [0.06, 0.045, 0], direction: *up}}\n",
    )
    geometry = load_geometry(few)
    shape = geometry.contact("second").shape
    assert isinstance(shape, Edge)
    np.testing.assert_array_equal(shape.direction, [0, 0, 1])


def test_recursive_alias_refused(tmp_path: Path) -> None:
    path = tmp_path / "loop.yaml"
    path.write_text("lcest: 1\nloop: &l [*l]\n")
    with pytest.raises(GeometryError, match="refers to its own anchor"):
        load_yaml_file(path, "geometry")


def test_missing_and_folder_inputs(tmp_path: Path) -> None:
    with pytest.raises(GeometryError, match="geometry file not found"):
        load_geometry(tmp_path / "absent.yaml")
    with pytest.raises(GeometryError, match="is a folder"):
        load_geometry(tmp_path)


def test_geometry_is_unhashable_but_comparable(tmp_path: Path, puma_example_yaml: str) -> None:
    geometry = load_geometry(write(tmp_path, puma_example_yaml))
    with pytest.raises(TypeError):
        hash(geometry)
    assert geometry != "geometry"
    assert isinstance(geometry, Geometry)


def test_byte_order_mark_and_non_finite_metadata(tmp_path: Path, puma_example_yaml: str) -> None:
    # calibrate may record an infinite or NaN std for a parameter the data could not determine
    text = puma_example_yaml + "    std: {point: [.inf, .nan, 0.001]}\n"
    path = tmp_path / "bom.yaml"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    geometry = load_geometry(path)
    assert np.isinf(geometry.contacts[0].metadata["std"]["point"][0])
    again = load_geometry(write(tmp_path, geometry_to_yaml(geometry), "again.yaml"))
    assert again == geometry
    assert np.isnan(again.contacts[0].metadata["std"]["point"][1])

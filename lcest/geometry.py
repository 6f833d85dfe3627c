"""Geometry files (YAML, ``lcest: 1``): the robot, and which link shapes touch what; validated.

The schema is the one in cli-contract.md ("Geometry file").  Every problem is a `GeometryError`
naming the file and the key path (``contacts[0].shape.direction: ...``) so the user can fix it
without reading code.  Shapes are in the link frame, metres; directions and normals are stored unit
length.  `geometry_to_yaml` writes the same format back (calibrate uses it); loading what it wrote
gives an equal `Geometry`.

`load_yaml_file` is the one safe YAML entry point, shared with truth and reference files.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from numpy.typing import NDArray

from lcest.errors import GeometryError, ModelError
from lcest.formats.base import ReadOptions
from lcest.jointlog import JointLog
from lcest.robot import BUILTIN_ROBOTS, RobotModel, load_robot
from lcest.shapes import (
    ENVIRONMENTS,
    SHAPE_TYPES,
    Box,
    Capsule,
    ContactSpec,
    Edge,
    Face,
    Mesh,
    Point,
    Prior,
    Shape,
    Sphere,
)

FORMAT_VERSION = 1
# Keys calibrate writes into its output (per-parameter std, what it held at the prior, how the
# file was made, and per contact the full covariance of the refined parameters, which
# `lcest.geometry_std` reads back).  Accepted at the top level and per contact, kept verbatim in
# `metadata`.
METADATA_KEYS: tuple[str, ...] = ("std", "held_at_prior", "provenance", "covariance")
TOP_KEYS: tuple[str, ...] = (
    "lcest", "robot", "package_dirs", "joint_names", "angle_unit", "fixed_joints", "contacts"
)
ANGLE_UNITS: tuple[str, ...] = ("rad", "deg")
CONTACT_KEYS: tuple[str, ...] = (
    "name", "link", "shape", "environment", "sigma", "prior", "free"
)
PRIOR_KEYS: tuple[str, ...] = ("point", "direction_deg", "radius")
# Shape keys per type, required ones first; box origin and mesh scale and origin have defaults.
SHAPE_KEYS: dict[str, tuple[str, ...]] = {
    "edge": ("point", "direction"),
    "face": ("point", "normal"),
    "point": ("point",),
    "capsule": ("point", "direction", "length", "radius"),
    "sphere": ("center", "radius"),
    "box": ("size", "origin"),
    "mesh": ("file", "scale", "origin"),
}
_OPTIONAL_SHAPE_KEYS = {"box": ("origin",), "mesh": ("scale", "origin")}
# Shape parameters calibrate may be told to move (`free:`): the shape keys, except that a box or
# mesh pose is refined as ``origin`` (its translation, origin.xyz), ``rotation`` (a small rotation
# of origin.rpy) or ``pose`` (both); a mesh's file and scale are not refined.
FREE_PARAMETERS: dict[str, tuple[str, ...]] = {
    **{kind: keys for kind, keys in SHAPE_KEYS.items() if kind not in ("box", "mesh")},
    "box": ("origin", "rotation", "pose", "size"),
    "mesh": ("origin", "rotation", "pose"),
}

_MAX_FILE_BYTES = 16 * 1024 * 1024  # geometry, truth and reference files are a few kB
_MAX_ALIASES = 100  # YAML aliases are fine for reuse, not by the thousand
_MAX_NODES = 200_000  # after alias expansion: refuses "billion laughs" documents
_ROUND_TRIP_RTOL = 1e-12  # normalisation and rpy <-> matrix round off in the last bits


# ------------------------------------------------------------------------------ safe YAML loading
class _YamlLimitError(yaml.YAMLError):
    """A document that is valid YAML but refused: too many aliases or too large when expanded."""


class _SafeLoader(yaml.SafeLoader):
    """`yaml.SafeLoader` that counts aliases, refuses duplicate keys and reads ``1e-3`` as a float.

    PyYAML follows YAML 1.1, where ``1e-3`` (no dot) is a string; users write it for sigma, so it
    is resolved as a float here, as YAML 1.2 does.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self.alias_count = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            self.alias_count += 1
            if self.alias_count > _MAX_ALIASES:
                raise _YamlLimitError(
                    f"more than {_MAX_ALIASES} YAML aliases (*name); write the values out"
                )
        return super().compose_node(parent, index)

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen: set[str] = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(
                    key_node, yaml.ScalarNode
                ):
                    continue
                if key_node.value in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key_node.value!r}", key_node.start_mark
                    )
                seen.add(key_node.value)
        return super().construct_mapping(node, deep=deep)


_SafeLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _expanded_size(value: Any) -> int:
    """Nodes of ``value`` with every alias expanded (memoised, so linear in the document)."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node: Any) -> int:
        if not isinstance(node, (dict, list)):
            return 1
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise _YamlLimitError("a YAML alias refers to its own anchor (recursive structure)")
        active.add(key)
        children = list(node.keys()) + list(node.values()) if isinstance(node, dict) else node
        total = 1
        for child in children:
            total += size(child)
            if total > _MAX_NODES:
                raise _YamlLimitError(
                    f"more than {_MAX_NODES} values once aliases are expanded; not a geometry file"
                )
        active.discard(key)
        sizes[key] = total
        return total

    return size(value)


def load_yaml_file(path: str | os.PathLike[str], kind: str) -> dict[str, Any]:
    """Read a versioned lcest YAML file (``kind``: "geometry", "truth", "reference") safely.

    Only plain YAML data (safe loader), no duplicate keys, at most a few aliases and a bounded
    size after alias expansion, a mapping at the top level with ``lcest: 1``.  Anything else is a
    `GeometryError` naming the file and the key.
    """
    file = Path(path)
    try:
        if file.is_dir():
            raise GeometryError(file, f"is a folder, expected a {kind} YAML file")
        if file.stat().st_size > _MAX_FILE_BYTES:
            raise GeometryError(file, f"too large for a {kind} file (over 16 MB)")
        text = file.read_bytes().decode("utf-8-sig")  # editors on Windows may add a BOM
    except FileNotFoundError:
        raise GeometryError(file, f"{kind} file not found") from None
    except UnicodeDecodeError as exc:
        raise GeometryError(file, f"not a text (UTF-8) YAML file: {exc.reason}") from None
    except OSError as exc:
        raise GeometryError(file, f"cannot read {kind} file: {exc.strerror or exc}") from None
    loader = _SafeLoader(text)
    try:
        document = loader.get_single_data()
        _expanded_size(document)
    except _YamlLimitError as exc:
        raise GeometryError(file, f"refused YAML: {exc}") from None
    except yaml.YAMLError as exc:
        raise GeometryError(file, f"not valid YAML: {_yaml_problem(exc)}") from None
    finally:
        loader.dispose()
    if document is None:
        raise GeometryError(file, f"the {kind} file is empty; it needs `lcest: 1` and content")
    if not isinstance(document, dict):
        raise GeometryError(
            file,
            f"the {kind} file must be a YAML mapping (key: value lines) with `lcest: 1`, "
            f"not a {_type_name(document)}",
        )
    if "lcest" not in document:
        raise GeometryError(file, "lcest: missing format version; add `lcest: 1` as the first line")
    version = document["lcest"]
    if type(version) is not int or version != FORMAT_VERSION:
        raise GeometryError(
            file,
            f"lcest: unsupported format version {version!r}; this lcest reads `lcest: "
            f"{FORMAT_VERSION}`",
        )
    for key in document:
        if not isinstance(key, str):
            raise GeometryError(file, f"{key!r}: keys must be text")
    return document


def _yaml_problem(exc: yaml.YAMLError) -> str:
    problem = getattr(exc, "problem", None) or str(exc)
    mark = getattr(exc, "problem_mark", None)
    if mark is not None:
        return f"{problem} at line {mark.line + 1}, column {mark.column + 1}"
    return str(problem)


def _type_name(value: Any) -> str:
    names = {dict: "mapping", list: "list", str: "text", bool: "boolean", int: "integer",
             float: "number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


# ---------------------------------------------------------------------------------- Geometry
@dataclass(frozen=True, eq=False)
class Geometry:
    """A loaded geometry file.

    ``robot`` is the loaded model (None when loaded with ``load_model=False``; `require_robot`
    loads it then).  ``joint_names`` maps log joint names to model joint names.  Paths are
    absolute; ``robot_spec`` is kept as written.  ``metadata`` holds the top-level keys calibrate
    writes (std, held_at_prior, provenance).  Two geometries are equal when they describe the same
    thing (numbers within 1e-12 relative, see `geometry_to_yaml`).
    """

    path: Path
    robot_spec: str
    robot: RobotModel | None
    package_dirs: tuple[Path, ...]
    joint_names: Mapping[str, str]
    contacts: tuple[ContactSpec, ...]
    metadata: Mapping[str, Any] = field(default_factory=dict)
    # ``angle_unit:``: the unit of revolute joints in the logs and in ``fixed_joints`` (None:
    # not stated, radians; ``--angle-unit`` overrides it for the logs)
    angle_unit: Literal["rad", "deg"] | None = None  # checked against ANGLE_UNITS on load
    # ``fixed_joints:``: model joint name -> value (angle_unit for revolute joints, m for
    # prismatic) for joints the logs lack
    fixed_joints: Mapping[str, float] = field(default_factory=dict)

    def contact(self, name: str) -> ContactSpec:
        """The contact called ``name`` (`GeometryError` listing the names there are)."""
        for spec in self.contacts:
            if spec.name == name:
                return spec
        names = [c.name for c in self.contacts]
        close = difflib.get_close_matches(name, names, n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise GeometryError(
            self.path, f"no contact named {name!r}; the file has {', '.join(names)}{hint}"
        )

    @property
    def robot_path(self) -> Path | None:
        """The URDF file, or None for a built-in robot."""
        if self.robot_spec in BUILTIN_ROBOTS:
            return None
        return _resolve(self.path.parent, self.robot_spec)

    def require_robot(self) -> RobotModel:
        """The robot model, loading (and checking links and joint names against) it if needed."""
        if self.robot is None:
            robot = _load_model(self.path, self.robot_spec, self.package_dirs)
            _check_against_model(
                self.path, robot, self.contacts, self.joint_names, self.fixed_joints
            )
            object.__setattr__(self, "robot", robot)  # a cache: frozen for users, set once here
        assert self.robot is not None
        return self.robot

    def _frames(self, contact: str | None) -> list[str]:
        """Links of the selected contacts (all of them when ``contact`` names none of them)."""
        links = [c.link for c in self.contacts if contact is None or c.name == contact]
        return links or [c.link for c in self.contacts]

    def read_options(self, read: ReadOptions, contact: str | None = None) -> ReadOptions:
        """``read`` completed for this geometry's robot (`RobotModel.read_options`): the file's
        ``angle_unit:`` unless ``read`` states one, prismatic and required joints by log name."""
        return self.require_robot().read_options(
            read, self.joint_names, self._frames(contact),
            self.angle_unit,
        )

    def fixed_joint_values(self) -> dict[str, float]:
        """``fixed_joints:`` in the model's units (rad, m), converted from ``angle_unit:``."""
        robot = self.require_robot()
        kinds = dict(zip(robot.joint_names, robot.joint_kinds))
        to_model = math.pi / 180 if self.angle_unit == "deg" else 1.0
        return {name: value * (1.0 if kinds[name] == "prismatic" else to_model)
                for name, value in self.fixed_joints.items()}

    def configurations(
        self, joint_log: JointLog, contact: str | None = None
    ) -> NDArray[np.float64]:
        """Pinocchio configurations (n, nq) of ``joint_log`` (`RobotModel.configurations`):
        joints mapped by ``joint_names:``, those the log lacks held at ``fixed_joints:`` or 0,
        only the joints moving the selected contacts' links required."""
        return self.require_robot().configurations(
            joint_log, self.joint_names, fixed=self.fixed_joint_values(),
            frames=self._frames(contact),
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Geometry):
            return NotImplemented
        # compared by meaning: paths absolute, wherever each file lives
        return _same(_document(self, None), _document(other, None))

    __hash__ = None  # type: ignore[assignment]  # mutable-looking contents (arrays): unhashable


def _resolve(base_dir: Path, written: str) -> Path:
    path = Path(written).expanduser()
    return path if path.is_absolute() else (base_dir / path)


def _load_model(path: Path, spec: str, package_dirs: Sequence[Path]) -> RobotModel:
    if spec not in BUILTIN_ROBOTS:
        urdf = _resolve(path.parent, spec)
        if not urdf.is_file():
            raise GeometryError(
                path,
                f"robot: URDF file {urdf} not found (paths are relative to the geometry file; "
                f"built-in robots: {', '.join(BUILTIN_ROBOTS)})",
            )
    return load_robot(spec, path.parent, package_dirs)


def _check_against_model(
    path: Path,
    robot: RobotModel,
    contacts: Sequence[ContactSpec],
    joint_names: Mapping[str, str],
    fixed_joints: Mapping[str, float] | None = None,
) -> None:
    """Links must be frames of the model, mapped and fixed joint names must be its log joints."""
    for index, spec in enumerate(contacts):
        try:
            robot.check_frame(spec.link, str(path))
        except ModelError as exc:
            raise GeometryError(path, f"contacts[{index}].link: {exc.message}") from None
    for log_name, model_name in joint_names.items():
        if model_name not in robot.joint_names:
            raise GeometryError(
                path,
                f"joint_names.{log_name}: {model_name!r} is not a joint of robot {robot.name} "
                f"that takes a log value; {_joint_hint(model_name, robot)}",
            )
    for model_name in fixed_joints or {}:
        if model_name not in robot.joint_names:
            raise GeometryError(
                path, f"fixed_joints.{model_name}: not a joint of robot {robot.name} that takes "
                f"a log value; {_joint_hint(model_name, robot)}",
            )


def _joint_hint(name: str, robot: RobotModel) -> str:
    """``close matches: a, b`` for a name that is not one of ``robot``'s log joints, or the list
    of its joints when none is close."""
    close = difflib.get_close_matches(name, robot.joint_names, n=3, cutoff=0.5)
    return (f"close matches: {', '.join(close)}" if close
            else f"its joints are {', '.join(robot.joint_names)}")


# ------------------------------------------------------------------------------------ loading
class _Checker:
    """Typed access to parsed YAML values, raising `GeometryError` with the key path."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, key: str, problem: str) -> GeometryError:
        return GeometryError(self.path, f"{key}: {problem}")

    def mapping(
        self,
        value: Any,
        key: str,
        allowed: Sequence[str],
        required: Sequence[str] = (),
        extra: Sequence[str] = (),
    ) -> dict[str, Any]:
        """A mapping whose keys are ``allowed`` (or unlisted ``extra``); ``required`` present."""
        if not isinstance(value, dict):
            raise self.fail(key, f"expected a mapping ({', '.join(allowed)}), got "
                            f"{_type_name(value)}")
        for name in value:
            if not isinstance(name, str) or (name not in allowed and name not in extra):
                close = difflib.get_close_matches(str(name), list(allowed), n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise self.fail(
                    _join(key, str(name)),
                    f"unknown key{hint}; expected one of {', '.join(allowed)}",
                )
        for name in required:
            if name not in value:
                raise self.fail(_join(key, name), "missing required key")
        return value

    def text(self, value: Any, key: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise self.fail(key, f"expected non-empty text, got {_type_name(value)} {value!r}")
        return value

    def number(self, value: Any, key: str, *, positive: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"expected a number, got {_type_name(value)} {value!r}")
        number = float(value)
        if not math.isfinite(number):
            raise self.fail(key, f"must be finite, got {number}")
        if positive and number <= 0:
            raise self.fail(key, f"must be positive, got {number}")
        return number

    def vector(self, value: Any, key: str, *, positive: bool = False) -> NDArray[np.float64]:
        """Three finite numbers (metres, radians or a direction)."""
        if not isinstance(value, list) or len(value) != 3:
            shown = f"{len(value)} values" if isinstance(value, list) else _type_name(value)
            raise self.fail(key, f"expected a list of 3 numbers [x, y, z], got {shown}")
        return np.array(
            [self.number(v, f"{key}[{i}]", positive=positive) for i, v in enumerate(value)]
        )

    def direction(self, value: Any, key: str) -> NDArray[np.float64]:
        """A non-zero vector, returned unit length."""
        vector = self.vector(value, key)
        norm = float(np.linalg.norm(vector))
        if not norm > 1e-12:
            raise self.fail(key, "zero-length direction; give a non-zero vector")
        # already unit (as written back by geometry_to_yaml): keep the exact numbers
        return vector if abs(norm - 1.0) <= 4e-16 else vector / norm


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def rpy_matrix(rpy: NDArray[np.float64]) -> NDArray[np.float64]:
    """URDF roll-pitch-yaw (rad, fixed axes x, y, z) -> rotation Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_rpy(rotation: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of `rpy_matrix` (pitch in [-pi/2, pi/2])."""
    pitch = math.atan2(-rotation[2, 0], math.hypot(rotation[0, 0], rotation[1, 0]))
    if math.cos(pitch) > 1e-10:
        roll = math.atan2(rotation[2, 1], rotation[2, 2])
        yaw = math.atan2(rotation[1, 0], rotation[0, 0])
    else:  # gimbal lock: only roll - yaw (or roll + yaw) is defined; put it all in roll
        roll = math.atan2(-rotation[1, 2], rotation[1, 1])
        yaw = 0.0
    return np.array([roll, pitch, yaw])


def _shape(check: _Checker, value: Any, key: str, base_dir: Path,
           package_dirs: Sequence[Path]) -> Shape:
    if not isinstance(value, dict):
        raise check.fail(key, f"expected a mapping with type: one of {', '.join(SHAPE_TYPES)}")
    if "type" not in value:
        raise check.fail(_join(key, "type"), f"missing; one of {', '.join(SHAPE_TYPES)}")
    kind = value["type"]
    if kind not in SHAPE_KEYS:
        close = difflib.get_close_matches(str(kind), SHAPE_TYPES, n=1)
        hint = f" (did you mean {close[0]}?)" if close else ""
        raise check.fail(
            _join(key, "type"),
            f"unknown shape type {kind!r}{hint}; expected one of {', '.join(SHAPE_TYPES)}",
        )
    keys = SHAPE_KEYS[kind]
    required = [k for k in keys if k not in _OPTIONAL_SHAPE_KEYS.get(kind, ())]
    check.mapping(value, key, keys, required, extra=("type",))
    k = lambda name: _join(key, name)  # noqa: E731  # key paths of this shape's fields
    if kind == "edge":
        return Edge(check.vector(value["point"], k("point")),
                    check.direction(value["direction"], k("direction")))
    if kind == "face":
        return Face(check.vector(value["point"], k("point")),
                    check.direction(value["normal"], k("normal")))
    if kind == "point":
        return Point(check.vector(value["point"], k("point")))
    if kind == "capsule":
        return Capsule(
            check.vector(value["point"], k("point")),
            check.direction(value["direction"], k("direction")),
            check.number(value["length"], k("length"), positive=True),
            check.number(value["radius"], k("radius"), positive=True),
        )
    if kind == "sphere":
        return Sphere(check.vector(value["center"], k("center")),
                      check.number(value["radius"], k("radius"), positive=True))
    if kind == "box":
        size = check.vector(value["size"], k("size"), positive=True)
        rotation, xyz = _origin(check, value, k("origin"))
        return Box(size, rotation, xyz)
    # mesh
    written = check.text(value["file"], k("file"))
    mesh_file = _mesh_path(check, written, k("file"), base_dir, package_dirs)
    scale_value = value.get("scale", 1.0)
    if isinstance(scale_value, list):
        scale = check.vector(scale_value, k("scale"), positive=True)
    else:
        scale = np.full(3, check.number(scale_value, k("scale"), positive=True))
    rotation, xyz = _origin(check, value, k("origin"))
    return Mesh(mesh_file, scale, rotation, xyz)


def _origin(
    check: _Checker, shape: Mapping[str, Any], key: str
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A box's or mesh's ``origin: {xyz, rpy}`` (shape frame -> link frame; default identity)."""
    origin = check.mapping(shape.get("origin", {}), key, ("xyz", "rpy"))
    xyz = check.vector(origin.get("xyz", [0.0, 0.0, 0.0]), _join(key, "xyz"))
    rpy = check.vector(origin.get("rpy", [0.0, 0.0, 0.0]), _join(key, "rpy"))
    return rpy_matrix(rpy), xyz


def _mesh_path(check: _Checker, written: str, key: str, base_dir: Path,
               package_dirs: Sequence[Path]) -> Path:
    """A mesh file relative to the YAML, absolute, or ``package://pkg/rel`` via package_dirs."""
    if written.startswith("package://"):
        package, _, rest = written.removeprefix("package://").partition("/")
        candidates = [d / package / rest for d in package_dirs]
        candidates += [d / rest for d in package_dirs if d.name == package]
        for candidate in candidates:
            if candidate.is_file():
                return candidate.resolve()
        searched = ", ".join(str(d) for d in package_dirs) or "no package_dirs given"
        raise check.fail(key, f"mesh {written} not found in package_dirs ({searched})")
    if written.startswith("file://"):
        written = written.removeprefix("file://")
    mesh = _resolve(base_dir, written)
    if not mesh.is_file():
        raise check.fail(key, f"mesh file {mesh} not found (relative to the geometry file)")
    return mesh.resolve()


def _contact(check: _Checker, value: Any, key: str, base_dir: Path,
             package_dirs: Sequence[Path]) -> ContactSpec:
    entry = check.mapping(value, key, CONTACT_KEYS, ("name", "link", "shape", "environment"),
                          extra=METADATA_KEYS)
    name = check.text(entry["name"], _join(key, "name"))
    link = check.text(entry["link"], _join(key, "link"))
    shape = _shape(check, entry["shape"], _join(key, "shape"), base_dir, package_dirs)
    environment = entry["environment"]
    if environment not in ENVIRONMENTS:
        raise check.fail(
            _join(key, "environment"),
            f"unknown environment {environment!r}; expected one of {', '.join(ENVIRONMENTS)}",
        )
    sigma = entry.get("sigma")
    if sigma is not None:
        sigma = check.number(sigma, _join(key, "sigma"), positive=True)
    prior = None
    if entry.get("prior") is not None:
        prior_map = check.mapping(entry["prior"], _join(key, "prior"), PRIOR_KEYS)
        prior = Prior(
            **{
                name_: check.number(v, _join(key, f"prior.{name_}"), positive=True)
                for name_, v in prior_map.items()
                if v is not None
            }
        )
    free = None
    if entry.get("free") is not None:
        free_key = _join(key, "free")
        if not isinstance(entry["free"], list):
            raise check.fail(free_key, f"expected a list of shape parameters, got "
                             f"{_type_name(entry['free'])}")
        allowed = FREE_PARAMETERS[shape.type]
        names = []
        for i, item in enumerate(entry["free"]):
            if item not in allowed:
                raise check.fail(
                    f"{free_key}[{i}]",
                    f"{item!r} is not a parameter of a {shape.type}; expected one of "
                    f"{', '.join(allowed)}",
                )
            if item in names:
                raise check.fail(f"{free_key}[{i}]", f"{item!r} is listed twice")
            names.append(item)
        free = tuple(names)
    metadata = {k: entry[k] for k in METADATA_KEYS if k in entry}
    spec = ContactSpec(name=name, link=link, shape=shape, environment=environment,
                       sigma=sigma, prior=prior, free=free, metadata=metadata)
    if "covariance" in metadata:
        from lcest.geometry_std import check_covariance

        problem = check_covariance(metadata["covariance"], spec)
        if problem is not None:
            raise check.fail(_join(key, "covariance"), problem)
    return spec


def load_geometry(path: str | os.PathLike[str], *, load_model: bool = True) -> Geometry:
    """Load and validate a geometry file.

    Args:
        path: The geometry YAML file (robot, contacts and their shapes).
        load_model: Also load the robot model and check that every named link exists.

    Returns:
        The validated `Geometry`.

    Raises:
        GeometryError: The file is malformed (the message names the key path and the problem).
        ModelError: The robot model itself cannot be loaded (the message names the URDF).
    """
    file = Path(path)
    data = load_yaml_file(file, "geometry")
    check = _Checker(file)
    check.mapping(data, "", TOP_KEYS, ("robot", "contacts"), extra=METADATA_KEYS)
    base_dir = file.parent
    robot_spec = check.text(data["robot"], "robot")

    package_dirs = _package_dirs(check, data.get("package_dirs"), base_dir)

    names_value = data.get("joint_names") or {}
    if not isinstance(names_value, dict):
        raise check.fail("joint_names", "expected a mapping of log joint name: model joint name")
    joint_names: dict[str, str] = {}
    given: dict[str, str] = {}
    for log_name, model_name in names_value.items():
        key = f"joint_names.{log_name}"
        log_text = check.text(log_name, key)
        model_text = check.text(model_name, key)
        if model_text in given:
            raise check.fail(key, f"model joint {model_text!r} is already given by log joint "
                             f"{given[model_text]!r}")
        given[model_text] = log_text
        joint_names[log_text] = model_text

    angle_unit = data.get("angle_unit")
    if angle_unit is not None and angle_unit not in ANGLE_UNITS:
        raise check.fail("angle_unit", f"expected rad or deg, got {angle_unit!r}")
    fixed_value = data.get("fixed_joints") or {}
    if not isinstance(fixed_value, dict):
        raise check.fail("fixed_joints", "expected a mapping of model joint name: value")
    fixed_joints = {
        check.text(name, f"fixed_joints.{name}"): check.number(value, f"fixed_joints.{name}")
        for name, value in fixed_value.items()
    }

    contacts_value = data["contacts"]
    if not isinstance(contacts_value, list) or not contacts_value:
        raise check.fail("contacts", "expected a non-empty list of contacts")
    contacts = []
    seen: dict[str, int] = {}
    for i, entry in enumerate(contacts_value):
        spec = _contact(check, entry, f"contacts[{i}]", base_dir, package_dirs)
        if spec.name in seen:
            raise check.fail(
                f"contacts[{i}].name",
                f"duplicate contact name {spec.name!r} (also contacts[{seen[spec.name]}])",
            )
        seen[spec.name] = i
        contacts.append(spec)

    robot = None
    if load_model:
        robot = _load_model(file, robot_spec, package_dirs)
        _check_against_model(file, robot, contacts, joint_names, fixed_joints)
    metadata = {k: data[k] for k in METADATA_KEYS if k in data}
    return Geometry(
        path=file,
        robot_spec=robot_spec,
        robot=robot,
        package_dirs=tuple(package_dirs),
        joint_names=joint_names,
        contacts=tuple(contacts),
        metadata=metadata,
        angle_unit=angle_unit,
        fixed_joints=fixed_joints,
    )


# ------------------------------------------------------------------------------------ writing
class _Flow(list):  # type: ignore[type-arg]
    """A short list written on one line: [x, y, z]."""


class _Dumper(yaml.SafeDumper):
    """Plain YAML, no anchors/aliases (the loader limits them), vectors on one line."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


_Dumper.add_representer(
    _Flow, lambda dumper, data: dumper.represent_sequence(
        "tag:yaml.org,2002:seq", data, flow_style=True
    )
)


def _plain(value: Any) -> Any:
    """Numpy scalars/arrays, paths and tuples -> plain YAML data (lists of numbers on one line)."""
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        items = [_plain(v) for v in value]
        if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
            return _Flow(items)
        return items
    return value


def _relative(target: Path, base_dir: Path | None) -> str:
    """``target`` relative to ``base_dir`` where possible (so the folder can move as a whole).

    ``base_dir`` None: the absolute path.
    """
    if base_dir is None:
        return str(target.resolve())
    try:
        return os.path.relpath(target.resolve(), base_dir.resolve())
    except ValueError:  # another drive on Windows
        return str(target.resolve())


def _shape_document(shape: Shape, base_dir: Path | None) -> dict[str, Any]:
    if isinstance(shape, Edge):
        return {"type": "edge", "point": shape.point, "direction": shape.direction}
    if isinstance(shape, Face):
        return {"type": "face", "point": shape.point, "normal": shape.normal}
    if isinstance(shape, Point):
        return {"type": "point", "point": shape.point}
    if isinstance(shape, Capsule):
        return {"type": "capsule", "point": shape.point, "direction": shape.direction,
                "length": float(shape.length), "radius": float(shape.radius)}
    if isinstance(shape, Sphere):
        return {"type": "sphere", "center": shape.center, "radius": float(shape.radius)}
    if isinstance(shape, Box):
        return {"type": "box", "size": shape.size,
                "origin": {"xyz": shape.translation, "rpy": matrix_rpy(shape.rotation)}}
    scale = np.asarray(shape.scale, dtype=np.float64)
    document: dict[str, Any] = {
        "type": "mesh", "file": _relative(Path(shape.file), base_dir),
        "scale": float(scale[0]) if bool(np.all(scale == scale[0])) else scale,
    }
    rotation = np.asarray(shape.rotation, dtype=np.float64)
    translation = np.asarray(shape.translation, dtype=np.float64)
    if not (np.array_equal(rotation, np.eye(3)) and not np.any(translation)):
        # written only when set, so files without an origin are written back as they were
        document["origin"] = {"xyz": translation, "rpy": matrix_rpy(rotation)}
    return document


def _document(geometry: Geometry, base_dir: Path | None) -> dict[str, Any]:
    """The geometry as plain YAML data, paths relative to ``base_dir`` (None: absolute)."""
    document: dict[str, Any] = {"lcest": FORMAT_VERSION}
    robot_path = geometry.robot_path
    document["robot"] = (
        geometry.robot_spec if robot_path is None else _relative(robot_path, base_dir)
    )
    if geometry.package_dirs:
        document["package_dirs"] = [_relative(d, base_dir) for d in geometry.package_dirs]
    if geometry.joint_names:
        document["joint_names"] = dict(geometry.joint_names)
    if geometry.angle_unit is not None:
        document["angle_unit"] = geometry.angle_unit
    if geometry.fixed_joints:
        document["fixed_joints"] = {k: float(v) for k, v in geometry.fixed_joints.items()}
    contacts = []
    for spec in geometry.contacts:
        entry: dict[str, Any] = {
            "name": spec.name,
            "link": spec.link,
            "shape": _shape_document(spec.shape, base_dir),
            "environment": spec.environment,
        }
        if spec.sigma is not None:
            entry["sigma"] = float(spec.sigma)
        if spec.prior is not None:
            prior = {k: getattr(spec.prior, k) for k in PRIOR_KEYS}
            entry["prior"] = {k: float(v) for k, v in prior.items() if v is not None}
        if spec.free is not None:
            entry["free"] = list(spec.free)
        for key in METADATA_KEYS:
            if key in spec.metadata:
                entry[key] = spec.metadata[key]
        contacts.append(entry)
    document["contacts"] = contacts
    for key in METADATA_KEYS:
        if key in geometry.metadata:
            document[key] = geometry.metadata[key]
    return _plain(document)  # type: ignore[no-any-return]


def _same(a: Any, b: Any) -> bool:
    """Structural equality with numbers compared to `_ROUND_TRIP_RTOL`."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    numeric = (int, float)
    if (isinstance(a, numeric) and isinstance(b, numeric)
            and not isinstance(a, bool) and not isinstance(b, bool)):
        if math.isnan(a) or math.isnan(b):  # calibrate may record NaN/inf stds in metadata
            return math.isnan(a) and math.isnan(b)
        return math.isclose(a, b, rel_tol=_ROUND_TRIP_RTOL, abs_tol=_ROUND_TRIP_RTOL)
    return bool(a == b)


def geometry_to_yaml(
    geometry: Geometry,
    path: str | os.PathLike[str] | None = None,
    *,
    comment: str | None = None,
) -> str:
    """The geometry file text for ``geometry``, to be written at ``path`` (default: its own).

    Relative paths (URDF, package_dirs, meshes) are re-expressed relative to ``path``'s folder so
    the written file loads from where it is put.  ``comment`` becomes ``#`` lines at the top.
    Numbers are written in full precision; ``load_geometry`` of the result equals ``geometry``.
    """
    target = Path(path) if path is not None else geometry.path
    text = yaml.dump(
        _document(geometry, target.parent),
        Dumper=_Dumper,
        sort_keys=False,
        default_flow_style=False,
        allow_unicode=True,
        width=100,
    )
    if comment:
        header = "".join(f"# {line}".rstrip() + "\n" for line in comment.splitlines())
        text = header + text
    return text


def write_geometry(
    geometry: Geometry, path: str | os.PathLike[str], *, comment: str | None = None
) -> Path:
    """Write ``geometry`` to ``path`` atomically (temporary file + rename); returns the path."""
    from lcest.atomic import atomic_open

    target = Path(path)
    text = geometry_to_yaml(geometry, target, comment=comment)
    with atomic_open(target) as stream:
        stream.write(text)
    return target


def _package_dirs(check: _Checker, value: Any, base_dir: Path) -> list[Path]:
    """``package_dirs:`` (folders relative to the YAML file) as absolute paths."""
    dirs_value = value or []
    if not isinstance(dirs_value, list):
        raise check.fail("package_dirs", f"expected a list of folders, got "
                         f"{_type_name(dirs_value)}")
    package_dirs = []
    for i, entry in enumerate(dirs_value):
        folder = _resolve(base_dir, check.text(entry, f"package_dirs[{i}]"))
        if not folder.is_dir():
            raise check.fail(f"package_dirs[{i}]", f"folder {folder} not found")
        package_dirs.append(folder.resolve())
    return package_dirs


def parse_package_dirs(path: Path | None, value: Any, base_dir: Path) -> list[Path]:
    """A ``package_dirs:`` list of another YAML file (a truth file), validated like here."""
    return _package_dirs(_Checker(path or Path("<truth>")), value, base_dir)


def parse_shape(path: Path | None, value: Any, key: str, base_dir: Path,
                package_dirs: Sequence[Path] = ()) -> Shape:
    """A ``shape:`` mapping of another YAML file (a truth file), validated exactly as in a
    geometry file: did-you-mean for keys and types, meshes by path or ``package://``."""
    return _shape(_Checker(path or Path("<truth>")), value, key, base_dir, package_dirs)

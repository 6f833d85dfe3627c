"""Minimal parametrisations of robot shapes and environment features for calibration.

Every calibration unknown is an *offset from a reference value*, so the zero vector is the nominal
(ruler) geometry and a prior is a zero-mean Gaussian on the offset:

- Directions and normals move by two tangent tilts about their nominal value (the gnomonic chart
  ``u = (u0 + a e1 + b e2) / |u0 + a e1 + b e2|``): unit length by construction, no penalty, and
  ``atan(hypot(a, b))`` is the tilt angle.  For small tilts ``a`` and ``b`` are angles in radians.
- An infinite edge's point moves only perpendicular to the nominal edge: an offset along an
  infinite edge changes nothing (a pure gauge), so it is not a parameter at all.  Likewise a face's
  point moves only along its nominal normal.
- The perpendicular axes ``e1, e2`` are the two link-frame axes least aligned with the nominal
  direction, made orthogonal to it; parameters are named after them (``point.y`` is the edge offset
  along the link's y axis).
- A box or mesh moves as a rigid body about its nominal origin (the geometry file's
  ``origin: {xyz, rpy}``): ``origin.x/y/z`` translate it along the link axes (metres) and
  ``rotation.x/y/z`` are a rotation vector about the link axes through the shape's origin,
  applied to the nominal orientation, ``R = exp([w]) R0`` (radians).  A box also has
  ``size.x/y/z``, offsets of its full side lengths along its own axes (metres), fixed unless named
  with ``--free``/``free:``: touching one face, a side length and the translation along it are
  the same motion of that face.  No gauge is removed: over a whole box or mesh none exists, and
  what the touched part of the surface cannot tell apart (sliding along a face, turning about its
  normal) is left to the identifiability analysis, which holds it at the prior.

Link-frame quantities are in the contact's link frame, environment quantities in the world frame;
lengths are metres, tilts radians (tangent of the tilt angle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from lcest.errors import GeometryError
from lcest.shapes import Box, Capsule, ContactSpec, Edge, Face, Mesh, Point, Shape, Sphere

FloatArray = NDArray[np.float64]

#: Scale of a parameter that has no prior, used to judge whether the data determine it (a
#: combination is undetermined when its std from the data exceeds its prior std or, without a
#: prior, these): a few centimetres is what a ruler measures worse than, a few degrees likewise.
NO_PRIOR_LENGTH = 0.05  # metres
NO_PRIOR_ANGLE = math.radians(5.0)  # radians (tangent tilt)

_AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Parameter:
    """One scalar unknown: its name, unit kind (``length`` m, ``angle`` rad) and prior std."""

    name: str
    kind: str  # "length" | "angle"
    prior_std: float | None = None  # same unit as the parameter; None: no prior

    @property
    def scale(self) -> float:
        """Prior std, or the no-prior scale of its kind: the unit identifiability is judged in."""
        if self.prior_std is not None:
            return self.prior_std
        return NO_PRIOR_LENGTH if self.kind == "length" else NO_PRIOR_ANGLE


def perpendicular_basis(direction: FloatArray) -> tuple[FloatArray, FloatArray, tuple[str, str]]:
    """Two unit axes orthogonal to ``direction`` and to each other, and the link axes they follow.

    They are the two coordinate axes least aligned with ``direction``, Gram-Schmidt orthogonalised,
    so for an edge along z they are exactly x and y.
    """
    u = np.asarray(direction, dtype=np.float64)
    order = np.argsort(np.abs(u), kind="stable")[:2]
    order = np.sort(order)
    axes = np.eye(3)
    e1 = axes[order[0]] - (axes[order[0]] @ u) * u
    e1 /= np.linalg.norm(e1)
    e2 = axes[order[1]] - (axes[order[1]] @ u) * u - (axes[order[1]] @ e1) * e1
    e2 /= np.linalg.norm(e2)
    return e1, e2, (_AXES[order[0]], _AXES[order[1]])


def tilt(nominal: FloatArray, e1: FloatArray, e2: FloatArray, a: float, b: float) -> FloatArray:
    """The unit vector tilted from ``nominal`` by tangents ``a`` along ``e1`` and ``b`` along ``e2``."""
    v = nominal + a * e1 + b * e2
    return np.asarray(v / np.linalg.norm(v), dtype=np.float64)


def tilt_jacobian(
    nominal: FloatArray, e1: FloatArray, e2: FloatArray, a: float, b: float
) -> FloatArray:
    """d(unit vector)/d(a, b) as a 3x2 matrix: ``(I - u u^T) [e1 e2] / |v|``."""
    v = nominal + a * e1 + b * e2
    norm = float(np.linalg.norm(v))
    u = v / norm
    projector = np.eye(3) - np.outer(u, u)
    return np.asarray(projector @ np.column_stack([e1, e2]) / norm, dtype=np.float64)


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_matrix(rotvec: FloatArray) -> FloatArray:
    """``exp([w])``: the rotation by angle ``|w|`` (rad) about ``w`` (Rodrigues' formula)."""
    w = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(w))
    k = _skew(w)
    if angle < 1e-8:  # series: exact to float64 below this angle
        return np.asarray(np.eye(3) + k + 0.5 * k @ k, dtype=np.float64)
    return np.asarray(
        np.eye(3) + math.sin(angle) / angle * k + (1.0 - math.cos(angle)) / angle**2 * k @ k,
        dtype=np.float64,
    )


def rotation_jacobian(rotvec: FloatArray) -> FloatArray:
    """The left Jacobian of SO(3) at ``w``: ``exp([w + dw]) = exp([J dw]) exp([w])`` to first
    order, so ``J dw`` is the small rotation (link axes, rad) a change ``dw`` of the parameters
    makes."""
    w = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(w))
    k = _skew(w)
    if angle < 1e-5:  # series: the next terms are below 1e-20
        return np.asarray(np.eye(3) + 0.5 * k + k @ k / 6.0, dtype=np.float64)
    return np.asarray(
        np.eye(3)
        + (1.0 - math.cos(angle)) / angle**2 * k
        + (angle - math.sin(angle)) / angle**3 * k @ k,
        dtype=np.float64,
    )


# --------------------------------------------------------------------------------------------
# Robot shapes


@dataclass(frozen=True)
class ShapeModel:
    """The parametrised robot shape of one contact.

    ``parameters`` lists every minimal parameter of the shape; ``free`` flags the ones calibration
    may move (the rest stay at their nominal value).  ``features(x)`` gives the link-frame point,
    unit direction/normal and radius of the shape at offsets ``x`` with their Jacobians.
    """

    contact: str
    link: str
    nominal: Shape
    parameters: tuple[Parameter, ...]
    free: tuple[bool, ...]
    e1: FloatArray
    e2: FloatArray

    @property
    def type(self) -> str:
        return self.nominal.type

    @property
    def size(self) -> int:
        return len(self.parameters)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    def shape_at(self, x: FloatArray) -> Shape:
        """The shape (link frame) at parameter offsets ``x``."""
        return self.shape_of(self.features(x))

    def shape_of(self, f: ShapeFeatures) -> Shape:
        """The shape (link frame) with features ``f`` (from `features`)."""
        shape = self.nominal
        if isinstance(shape, Edge):
            return Edge(point=f.point, direction=f.direction)
        if isinstance(shape, Face):
            return Face(point=f.point, normal=f.direction)
        if isinstance(shape, Point):
            return Point(point=f.point)
        if isinstance(shape, Capsule):
            return Capsule(
                point=f.point, direction=f.direction, length=f.length, radius=f.radius
            )
        if isinstance(shape, Sphere):
            return Sphere(center=f.point, radius=f.radius)
        if isinstance(shape, Box):
            assert f.rotation is not None and f.size is not None
            return Box(size=f.size, rotation=f.rotation, translation=f.point)
        if isinstance(shape, Mesh):
            assert f.rotation is not None
            return replace(shape, rotation=f.rotation, translation=f.point)
        raise AssertionError(shape)  # excluded by shape_model()

    def features(self, x: FloatArray) -> ShapeFeatures:
        """Point, direction, radius and length at offsets ``x``, with d/dx of point and direction."""
        shape = self.nominal
        n = self.size
        d_point = np.zeros((3, n))
        d_direction = np.zeros((3, n))
        d_radius = np.zeros(n)
        e1, e2 = self.e1, self.e2
        if isinstance(shape, (Edge, Capsule)):
            p0, u0 = np.asarray(shape.point, float), np.asarray(shape.direction, float)
            point = p0 + x[0] * e1 + x[1] * e2
            d_point[:, 0], d_point[:, 1] = e1, e2
            direction = tilt(u0, e1, e2, x[2], x[3])
            d_direction[:, 2:4] = tilt_jacobian(u0, e1, e2, x[2], x[3])
            radius, length = 0.0, math.inf
            if isinstance(shape, Capsule):
                radius = shape.radius + x[4]
                d_radius[4] = 1.0
                length = shape.length + x[5]
                point = point + x[6] * u0
                d_point[:, 6] = u0
            return ShapeFeatures(point, direction, radius, length, d_point, d_direction, d_radius)
        if isinstance(shape, Face):
            p0, n0 = np.asarray(shape.point, float), np.asarray(shape.normal, float)
            point = p0 + x[0] * n0
            d_point[:, 0] = n0
            normal = tilt(n0, e1, e2, x[1], x[2])
            d_direction[:, 1:3] = tilt_jacobian(n0, e1, e2, x[1], x[2])
            return ShapeFeatures(point, normal, 0.0, math.inf, d_point, d_direction, d_radius)
        if isinstance(shape, Point):
            d_point[:, 0:3] = np.eye(3)
            point = np.asarray(shape.point, float) + x[0:3]
            return ShapeFeatures(point, np.zeros(3), 0.0, 0.0, d_point, d_direction, d_radius)
        if isinstance(shape, Sphere):
            d_point[:, 0:3] = np.eye(3)
            d_radius[3] = 1.0
            point = np.asarray(shape.center, float) + x[0:3]
            return ShapeFeatures(
                point, np.zeros(3), shape.radius + x[3], 0.0, d_point, d_direction, d_radius
            )
        if isinstance(shape, (Box, Mesh)):
            d_point[:, 0:3] = np.eye(3)
            point = np.asarray(shape.translation, float) + x[0:3]
            rotvec = x[3:6]
            rotation = rotation_matrix(rotvec) @ np.asarray(shape.rotation, float)
            size = np.asarray(shape.size, float) + x[6:9] if isinstance(shape, Box) else None
            return ShapeFeatures(
                point, np.zeros(3), 0.0, 0.0, d_point, d_direction, d_radius,
                rotation=rotation, d_rotation=rotation_jacobian(rotvec), size=size,
            )
        raise AssertionError(shape)


@dataclass(frozen=True)
class ShapeFeatures:
    """Link-frame features of a shape at given offsets, with their Jacobians (3 x n_params).

    A box or mesh has its origin in ``point`` (link frame, metres) and also ``rotation`` (shape
    frame -> link frame) with ``d_rotation``, the 3x3 map from its rotation parameters
    (``POSE_ROTATION`` columns) to the small rotation they make (link axes, rad); a box its full
    side lengths ``size`` (metres, parameters ``BOX_SIZE``).
    """

    point: FloatArray
    direction: FloatArray
    radius: float
    length: float
    d_point: FloatArray
    d_direction: FloatArray
    d_radius: FloatArray
    rotation: FloatArray | None = None
    d_rotation: FloatArray | None = None
    size: FloatArray | None = None


#: Where a box's or mesh's pose parameters sit: translation, rotation vector, (box) side lengths.
POSE_TRANSLATION = slice(0, 3)
POSE_ROTATION = slice(3, 6)
BOX_SIZE = slice(6, 9)


#: Shapes calibration can refine.
CALIBRATABLE_SHAPES = ("edge", "face", "point", "capsule", "sphere", "box", "mesh")

#: Parameters that move by default; capsule length and the position along its axis are weakly
#: seen by most motions, and a box's side lengths trade against its translation wherever only one
#: face of a pair is touched, so they stay fixed unless named with ``--free``.
_DEFAULT_FIXED = {
    "capsule": ("length", "point.along"),
    "box": ("size.x", "size.y", "size.z"),
}


def shape_model(
    spec: ContactSpec,
    free: tuple[str, ...] | None = None,
    *,
    source: str | None = None,
) -> ShapeModel:
    """Build the parametrisation of ``spec``'s shape, with priors from ``spec.prior``.

    ``free`` (or ``spec.free``) names the parameters that move: full names (``point.x``,
    ``direction``...) or groups (``point``, ``direction``, ``normal``, ``radius``, ``offset``,
    ``center``, ``length``; for a box or mesh ``origin``, ``rotation``, ``pose`` (both), ``size``;
    ``all``); None keeps the default set.  Unknown names raise
    GeometryError listing the known ones (``source`` names the geometry file).
    """
    shape = spec.shape
    if shape.type not in CALIBRATABLE_SHAPES:
        raise GeometryError(
            source,
            f"contact {spec.name}: calibrate cannot refine a {shape.type} shape; "
            f"supported: {', '.join(CALIBRATABLE_SHAPES)}",
        )
    prior = spec.prior
    point_std = prior.point if prior is not None else None
    angle_std = (
        math.tan(math.radians(prior.direction_deg))
        if prior is not None and prior.direction_deg is not None
        else None
    )
    radius_std = prior.radius if prior is not None else None
    params: list[Parameter]
    if isinstance(shape, (Edge, Capsule)):
        e1, e2, (a1, a2) = perpendicular_basis(np.asarray(shape.direction, float))
        params = [
            Parameter(f"point.{a1}", "length", point_std),
            Parameter(f"point.{a2}", "length", point_std),
            Parameter(f"direction.{a1}", "angle", angle_std),
            Parameter(f"direction.{a2}", "angle", angle_std),
        ]
        if isinstance(shape, Capsule):
            params += [
                Parameter("radius", "length", radius_std),
                Parameter("length", "length", point_std),
                Parameter("point.along", "length", point_std),
            ]
    elif isinstance(shape, Face):
        e1, e2, (a1, a2) = perpendicular_basis(np.asarray(shape.normal, float))
        params = [
            Parameter("offset", "length", point_std),
            Parameter(f"normal.{a1}", "angle", angle_std),
            Parameter(f"normal.{a2}", "angle", angle_std),
        ]
    elif isinstance(shape, (Box, Mesh)):
        e1, e2 = np.eye(3)[0], np.eye(3)[1]
        rotation_std = (
            math.radians(prior.direction_deg)
            if prior is not None and prior.direction_deg is not None
            else None
        )
        params = [Parameter(f"origin.{a}", "length", point_std) for a in _AXES]
        params += [Parameter(f"rotation.{a}", "angle", rotation_std) for a in _AXES]
        if isinstance(shape, Box):
            params += [Parameter(f"size.{a}", "length", point_std) for a in _AXES]
    else:
        e1, e2 = np.eye(3)[0], np.eye(3)[1]
        label = "center" if isinstance(shape, Sphere) else "point"
        params = [Parameter(f"{label}.{a}", "length", point_std) for a in _AXES]
        if isinstance(shape, Sphere):
            params.append(Parameter("radius", "length", radius_std))
    names = [p.name for p in params]
    chosen = free if free is not None else spec.free
    if chosen is None:
        fixed = _DEFAULT_FIXED.get(shape.type, ())
        mask = tuple(name not in fixed for name in names)
    else:
        mask = tuple(any(matches_free(name, want) for want in chosen) for name in names)
        for want in chosen:
            if not any(matches_free(name, want) for name in names):
                raise GeometryError(
                    source,
                    f"contact {spec.name}: free parameter {want!r} is not a parameter of "
                    f"{_article(shape.type)} {shape.type}; expected one of "
                    f"{', '.join(_groups(names))}",
                )
    return ShapeModel(spec.name, spec.link, shape, tuple(params), mask, e1, e2)


def _article(word: str) -> str:
    return "an" if word[0] in "aeiou" else "a"


#: Geometry-file names (``free: [point]``) of parameters whose minimal form is named otherwise:
#: a face's point moves only along its normal, as ``offset``.
_ALIASES = {"point": "offset"}
#: Groups of groups: a box's or mesh's ``pose`` is its translation and its rotation.
_POSE_GROUPS = ("origin", "rotation")


def matches_free(name: str, want: str) -> bool:
    """Whether parameter ``name`` is meant by ``want`` in a --free list (name, group, alias)."""
    head = name.split(".", maxsplit=1)[0]
    return (
        want in ("all", name)
        or head == want
        or (name == "offset" and _ALIASES.get(want) == name)
        or (want == "pose" and head in _POSE_GROUPS)
    )


def _groups(names: list[str]) -> list[str]:
    groups = []
    for name in names:
        head = name.split(".")[0]
        if head not in groups:
            groups.append(head)
    if all(g in groups for g in _POSE_GROUPS):
        groups.append("pose")
    return groups + [n for n in names if "." in n] + ["all"]


# --------------------------------------------------------------------------------------------
# Environment features (one per contact and log, world frame)


@dataclass(frozen=True)
class EnvironmentModel:
    """The parametrised environment feature of one contact in one log, around a reference.

    point: 3 world offsets.  plane ``n.x = h``: offset of ``h`` then two tilts of ``n``.  line: two
    offsets of its point perpendicular to it, then two tilts of its direction.
    """

    kind: str  # "point" | "plane" | "line"
    point: FloatArray  # reference point (point, line) or a point on the plane
    direction: FloatArray  # reference unit normal (plane) or direction (line); zeros for point
    offset: float  # reference plane offset h (plane only)
    e1: FloatArray
    e2: FloatArray

    @property
    def size(self) -> int:
        return {"point": 3, "plane": 3, "line": 4}[self.kind]

    def parameters(self) -> tuple[Parameter, ...]:
        if self.kind == "point":
            return tuple(Parameter(f"point.{a}", "length") for a in _AXES)
        if self.kind == "plane":
            return (
                Parameter("offset", "length"),
                Parameter("normal.1", "angle"),
                Parameter("normal.2", "angle"),
            )
        return (
            Parameter("point.1", "length"),
            Parameter("point.2", "length"),
            Parameter("direction.1", "angle"),
            Parameter("direction.2", "angle"),
        )

    def value(self, y: FloatArray) -> tuple[FloatArray, FloatArray, float]:
        """(point, unit direction or normal, plane offset) at offsets ``y``."""
        if self.kind == "point":
            return self.point + y, self.direction, 0.0
        if self.kind == "plane":
            normal = tilt(self.direction, self.e1, self.e2, y[1], y[2])
            return self.point, normal, self.offset + y[0]
        point = self.point + y[0] * self.e1 + y[1] * self.e2
        return point, tilt(self.direction, self.e1, self.e2, y[2], y[3]), 0.0

    def direction_jacobian(self, y: FloatArray) -> FloatArray:
        """d(unit normal or direction)/d(its two tilts), 3x2."""
        i = 1 if self.kind == "plane" else 2
        return tilt_jacobian(self.direction, self.e1, self.e2, y[i], y[i + 1])


def environment_model(
    kind: str, point: FloatArray, direction: FloatArray | None = None, offset: float = 0.0
) -> EnvironmentModel:
    """An environment model around a reference feature (world frame, metres)."""
    if kind == "point":
        return EnvironmentModel(
            "point", np.asarray(point, float), np.zeros(3), 0.0, np.eye(3)[0], np.eye(3)[1]
        )
    assert direction is not None
    unit = np.asarray(direction, float) / np.linalg.norm(direction)
    e1, e2, _ = perpendicular_basis(unit)
    return EnvironmentModel(kind, np.asarray(point, float), unit, float(offset), e1, e2)

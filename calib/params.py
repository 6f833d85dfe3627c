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

Link-frame quantities are in the contact's link frame, environment quantities in the world frame;
lengths are metres, tilts radians (tangent of the tilt angle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from lcest.errors import GeometryError
from lcest.shapes import Capsule, ContactSpec, Edge, Face, Point, Shape, Sphere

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
        f = self.features(x)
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
        raise AssertionError(shape)


@dataclass(frozen=True)
class ShapeFeatures:
    """Link-frame features of a shape at given offsets, with their Jacobians (3 x n_params)."""

    point: FloatArray
    direction: FloatArray
    radius: float
    length: float
    d_point: FloatArray
    d_direction: FloatArray
    d_radius: FloatArray


#: Shapes calibration can refine (box and mesh have no minimal parametrisation here yet).
CALIBRATABLE_SHAPES = ("edge", "face", "point", "capsule", "sphere")

#: Parameters that move by default; capsule length and the position along its axis are weakly
#: seen by most motions, so they stay fixed unless named with ``--free``.
_DEFAULT_FIXED = {"capsule": ("length", "point.along")}


def shape_model(
    spec: ContactSpec,
    free: tuple[str, ...] | None = None,
    *,
    source: str | None = None,
) -> ShapeModel:
    """Build the parametrisation of ``spec``'s shape, with priors from ``spec.prior``.

    ``free`` (or ``spec.free``) names the parameters that move: full names (``point.x``,
    ``direction``...) or groups (``point``, ``direction``, ``normal``, ``radius``, ``offset``,
    ``center``, ``length``, ``all``); None keeps the default set.  Unknown names raise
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
        mask = tuple(any(_matches(name, want) for want in chosen) for name in names)
        for want in chosen:
            if not any(_matches(name, want) for name in names):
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


def _matches(name: str, want: str) -> bool:
    return (
        want in ("all", name)
        or name.split(".", maxsplit=1)[0] == want
        or (name == "offset" and _ALIASES.get(want) == name)
    )


def _groups(names: list[str]) -> list[str]:
    groups = []
    for name in names:
        head = name.split(".")[0]
        if head not in groups:
            groups.append(head)
    return groups + [n for n in names if "." in n] + ["all"]


def refined_spec(spec: ContactSpec, model: ShapeModel, x: FloatArray) -> ContactSpec:
    """``spec`` with its shape replaced by the shape at offsets ``x``."""
    return replace(spec, shape=model.shape_at(x))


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

"""Robot-side contact shapes, expressed in a link frame (metres), and environment kinds.

These are plain frozen dataclasses: the geometry file loader builds them, the solvers and the
simulator consume them.  Directions and normals are stored unit length.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

import numpy as np
from numpy.typing import NDArray

Vec3 = NDArray[np.float64]
Environment = Literal["point", "plane", "line"]
ENVIRONMENTS: tuple[str, ...] = ("point", "plane", "line")


@dataclass(frozen=True)
class Edge:
    """An infinite straight edge through ``point`` along unit ``direction`` (link frame)."""

    point: Vec3
    direction: Vec3
    type: Literal["edge"] = field(default="edge", init=False)


@dataclass(frozen=True)
class Face:
    """An infinite plane through ``point`` with unit outward ``normal`` (link frame)."""

    point: Vec3
    normal: Vec3
    type: Literal["face"] = field(default="face", init=False)


@dataclass(frozen=True)
class Point:
    """A single robot point: a vertex or a probe tip (link frame)."""

    point: Vec3
    type: Literal["point"] = field(default="point", init=False)


@dataclass(frozen=True)
class Capsule:
    """Segment from ``point`` to ``point + length * direction`` swept by a sphere of ``radius``."""

    point: Vec3
    direction: Vec3
    length: float
    radius: float
    type: Literal["capsule"] = field(default="capsule", init=False)


@dataclass(frozen=True)
class Sphere:
    """A sphere of ``radius`` about ``center`` (link frame)."""

    center: Vec3
    radius: float
    type: Literal["sphere"] = field(default="sphere", init=False)


@dataclass(frozen=True)
class Box:
    """A box of full side lengths ``size`` whose centre frame is ``rotation``, ``translation``."""

    size: Vec3
    rotation: NDArray[np.float64]  # 3x3, box frame -> link frame
    translation: Vec3
    type: Literal["box"] = field(default="box", init=False)


def _identity() -> NDArray[np.float64]:
    return np.eye(3)


def _zero() -> NDArray[np.float64]:
    return np.zeros(3)


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh file (STL/OBJ/DAE via coal's loader), scaled per axis, placed in the link.

    The file's vertices (metres after ``scale``, mesh frame) map to the link frame by
    ``x_link = rotation @ x_mesh + translation`` (the geometry file's ``origin: {xyz, rpy}``, as
    for a box); the default is the identity, the file's own coordinates being link coordinates.
    """

    file: Path
    scale: Vec3
    rotation: NDArray[np.float64] = field(default_factory=_identity)  # 3x3, mesh -> link frame
    translation: Vec3 = field(default_factory=_zero)  # link frame, metres
    type: Literal["mesh"] = field(default="mesh", init=False)


Shape = Union[Edge, Face, Point, Capsule, Sphere, Box, Mesh]
SHAPE_TYPES: tuple[str, ...] = ("edge", "face", "point", "capsule", "sphere", "box", "mesh")


@dataclass(frozen=True)
class Prior:
    """How far the ruler-measured shape may be off: std of points (m) and directions (deg)."""

    point: float | None = None
    direction_deg: float | None = None
    radius: float | None = None


@dataclass(frozen=True)
class ContactSpec:
    """One contact of a geometry file: a robot shape on a link touching an environment feature."""

    name: str
    link: str
    shape: Shape
    environment: Environment
    sigma: float | None = None  # metres; None: estimate from residuals
    prior: Prior | None = None
    free: tuple[str, ...] | None = None  # shape parameters calibrate may move (None: default set)
    # Extra keys calibrate writes per contact (std, held_at_prior, provenance), kept verbatim so a
    # calibrated geometry file is valid input and is written back unchanged.
    metadata: Mapping[str, Any] = field(default_factory=dict)


def unit(vector: NDArray[np.float64]) -> NDArray[np.float64]:
    """``vector`` scaled to unit length (the caller has checked it is not zero)."""
    v = np.asarray(vector, dtype=np.float64)
    return v / np.linalg.norm(v)


def canonical_sign(vector: NDArray[np.float64]) -> NDArray[np.float64]:
    """``vector`` or its negative, whichever has a positive largest-magnitude component.

    Eigenvectors and cross products have an arbitrary sign; this makes reported directions
    reproducible.
    """
    return vector if vector[int(np.argmax(np.abs(vector)))] >= 0 else -vector


def perpendicular_basis(
    vector: NDArray[np.float64], *, canonical: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors ``(e1, e2)`` spanning the plane perpendicular to unit ``vector``.

    ``e1`` is ``vector x a`` normalised, ``a`` the coordinate axis least aligned with ``vector``
    (deterministic, never near-parallel); with ``canonical`` its sign is fixed by
    `canonical_sign`.  ``e2 = vector x e1``, so ``(e1, e2, vector)`` is right-handed.  Same frame
    as ``vector`` (any).
    """
    v = np.asarray(vector, dtype=np.float64)
    helper = np.eye(3)[int(np.argmin(np.abs(v)))]
    first = np.cross(v, helper)
    first /= np.linalg.norm(first)
    if canonical:
        first = canonical_sign(first)
    return first, np.cross(v, first)

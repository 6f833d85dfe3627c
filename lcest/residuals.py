"""Per-sample residuals of a contact: the one definition the solvers, the errors-in-variables bias,
the fit test and the plots use.

Two views of the same miss, both per link pose (rotations (n, 3, 3) mapping link to world,
translations (n, 3), metres):

* the residual **vector** ``r_i`` of the closed forms against an environment point ``p``
  (`point_residuals`): an edge ``(I - u u^T)(p - a)`` (2 free components), a face
  ``n n^T (p - a)`` (1), a robot point ``p - x`` (3); with the gradient ``g_i = J_i^T r_i`` of
  ``1/2 |r_i|^2`` the closed form zeroes and the bias differentiates;
* the **distance** (m) the model predicts (`primitive_point_distances`, `line_distances`):
  signed for a face (positive on the normal's side), unsigned for edges and points, which have no
  inside.  Curved and polyhedral shapes measure theirs in `lcest.nonlinear`.

`residual_components` says how many Gaussian components each residual has (the sigma a
solver estimates is per component).  Pure numpy: no solver imports, so every layer may use it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lcest.common import EPS, FloatArray, rotate_vectors, safe_unit, transform_points
from lcest.shapes import Edge, Face, Point, Shape

if TYPE_CHECKING:
    from lcest.shapes import ContactSpec

#: Residual components per sample of a shape against an environment point.
_POINT_COMPONENTS = {"edge": 2, "face": 1, "point": 3}


def components(shape_type: str, environment: str) -> int:
    """Residual components per sample (k) of a ``shape_type`` against ``environment``.

    An edge misses an environment point in the 2-D normal plane of the edge, a robot point misses
    an environment point in 3-D and a line in 2-D; those distances are unsigned and follow a chi
    distribution with k degrees of freedom scaled by sigma (sigma is per component).  Every other
    pair has one signed component.
    """
    if environment == "point":
        return _POINT_COMPONENTS.get(shape_type, 1)
    if environment == "line" and shape_type == "point":
        return 2
    return 1


def residual_components(spec: ContactSpec) -> int:
    """`components` of ``spec``'s shape/environment pair."""
    return components(spec.shape.type, spec.environment)


def normal_offset(offset: FloatArray, direction: FloatArray) -> FloatArray:
    """``(I - u u^T) r`` per row: the part of offsets ``r`` (n, 3) normal to a unit direction
    ``u``, one (3,) for all rows or one per row (n, 3)."""
    if direction.ndim == 1:
        return offset - np.outer(offset @ direction, direction)
    return offset - direction * np.einsum("na,na->n", direction, offset)[:, None]


def point_residuals(
    shape: Shape, rotations: FloatArray, translations: FloatArray, point: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Per sample ``g_i = J_i^T r_i`` (n, 3) and the residual vector ``r_i`` (n, components) of
    an edge, face or robot point against the environment point ``point`` (world, metres)."""
    if isinstance(shape, Edge):
        edge_point = np.einsum("nab,b->na", rotations, shape.point) + translations
        direction = np.einsum("nab,b->na", rotations, shape.direction)
        residual = normal_offset(point - edge_point, direction)
        return residual, residual  # Q (p - A), Q idempotent: J^T r = r
    if isinstance(shape, Face):
        face_point = np.einsum("nab,b->na", rotations, shape.point) + translations
        normal = np.einsum("nab,b->na", rotations, shape.normal)
        height = np.einsum("na,na->n", normal, point - face_point)
        return normal * height[:, None], height[:, None]
    assert isinstance(shape, Point)
    residual = point - (np.einsum("nab,b->na", rotations, shape.point) + translations)
    return residual, residual


def residual_vectors_at_point(
    shape: Shape, rotations: FloatArray, translations: FloatArray, point: FloatArray
) -> FloatArray:
    """Per-sample residual vectors ``r_i`` (n, components) of an edge, face or robot point against
    the environment point ``point`` (world, metres): what `lcest.fit` tests for whiteness."""
    return point_residuals(shape, rotations, translations, point)[1]


def primitive_point_distances(shape: Edge | Face | Point, q: FloatArray) -> FloatArray:
    """Distance (m) of link-frame points ``q`` (n, 3) to an edge or robot point (unsigned) or a
    face (signed, positive on its normal's side)."""
    if isinstance(shape, Edge):
        return np.linalg.norm(normal_offset(q - shape.point, shape.direction), axis=1)
    if isinstance(shape, Face):
        return (q - shape.point) @ shape.normal
    return np.linalg.norm(q - shape.point, axis=1)


def line_distances(
    shape: Edge | Point, rot: FloatArray, trans: FloatArray, point: FloatArray, direction: FloatArray
) -> FloatArray:
    """Distance (m) of a robot point or an edge to the line through ``point`` along the unit
    ``direction`` (world, metres), per pose."""
    if isinstance(shape, Point):
        rel = transform_points(rot, trans, shape.point) - point
        return np.linalg.norm(normal_offset(rel, direction), axis=1)
    edge_point = transform_points(rot, trans, shape.point)
    edge_dir = rotate_vectors(rot, shape.direction)
    unit_c, norm_c = safe_unit(np.cross(edge_dir, direction))
    rel = edge_point - point
    parallel = norm_c <= EPS
    out = np.abs(np.einsum("ni,ni->n", rel, unit_c))
    if parallel.any():
        out[parallel] = np.linalg.norm(normal_offset(rel[parallel], direction), axis=1)
    return out

"""The geometry's own uncertainty in the contact covariance: ``C = C_noise + J_g Sigma_g J_g^T``.

An estimate takes the robot shape (the geometry file) as given.  When the shape is only known to
a few centimetres (measured with a ruler) the estimated contact inherits that error however many
samples are logged, so the std must carry it.  ``Sigma_g`` is the covariance of the shape's
minimal parameters, those `lcest.calib.params.shape_model` defines for calibration (an edge's
point across the edge and two tilts of its direction, a face's offset along its normal and two
tilts, a point's or sphere centre's coordinates and so on; metres, and radians as tangents of the
tilt), so the prior of a geometry file and the covariance calibrate writes describe the same
numbers:

- ``prior: {point: 0.03, direction_deg: 5}`` gives independent parameters with those std
  (`GEOMETRY_PRIOR`); a parameter the prior does not name is taken as exact;
- a calibrated file's ``covariance: {parameters: [...], matrix: [[...]]}`` gives the full
  covariance of the refined parameters with their correlations (`GEOMETRY_CALIBRATED`); a shape
  parameter it does not list keeps its prior std, if any (calibrate held it fixed);
- no prior and no covariance: the geometry is taken as exact (`GEOMETRY_EXACT`) and the
  estimate says so.

``J_g`` is the derivative of the reported environment parameters with respect to the shape
parameters, by divided differences of the solver's own solution (`geometry_covariance`, which also
keeps the second-order terms that matter at centimetre and degree errors): the closed forms
re-solve from running sums that are exact functions of the shape
(`lcest.linear.LinearAccumulator`), the nonlinear solvers take one Gauss-Newton step of the
converged problem with the perturbed shape (the implicit-function derivative).  The closed forms
cost a few 3x3 solves per parameter pair at the end, independent of the number of samples.

Joint offsets a calibrated covariance lists (``joint_offset.<joint>``, with ``calibrate
--joint-offsets``; the offsets themselves live in the URDF calibrate writes with ``--urdf-out``)
join to first order where the estimate keeps joint values: the closed forms against an environment
point, whose derivative with respect to a common offset of a joint is estimated from the
errors-in-variables reservoir (`lcest.eiv.joint_offset_jacobian`).  Elsewhere the report says
they are not propagated.  Not propagated either: the dependence of the errors-in-variables
correction on the shape (second order).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lcest.shapes import ContactSpec, Shape

FloatArray = NDArray[np.float64]

#: ``ContactEstimate.geometry_uncertainty``: where the geometry term came from.
GEOMETRY_PRIOR = "prior"  # the geometry file's ``prior:`` block
GEOMETRY_CALIBRATED = "calibrated"  # the ``covariance:`` calibrate wrote
GEOMETRY_EXACT = "exact"  # no stated uncertainty: the geometry is taken as exact
GEOMETRY_SOURCES = (GEOMETRY_PRIOR, GEOMETRY_CALIBRATED, GEOMETRY_EXACT)

#: Prefix of joint-offset parameters in a calibrated covariance (``joint_offset.joint2``, rad).
JOINT_OFFSET_PREFIX = "joint_offset."

#: Divided-difference step in whitened parameters (units of std): sqrt(3), the kurtosis of a
#: Gaussian, makes the second-order scheme match its fourth moments (Norgaard et al. 2000).
WHITENED_STEP = float(np.sqrt(3.0))
#: Central-difference step of `first_order_jacobian`, as a fraction of a parameter's scale
#: (its prior, or the no-prior scale: centimetres, degrees): far inside the linear range.
STEP_FRACTION = 1e-3

#: Relative tolerance for a written covariance to count as symmetric and positive semi-definite.
_PSD_TOLERANCE = 1e-9


@dataclass(frozen=True)
class GeometryUncertainty:
    """The covariance ``Sigma_g`` of one contact's shape parameters.

    ``model`` is the `lcest.calib.params.ShapeModel` of the contact's shape; ``covariance`` is
    over all of ``model.parameters`` (zero rows for parameters taken as exact).  ``note`` says
    what a calibrated covariance gave that is not propagated (joint offsets).
    """

    source: str
    model: Any  # lcest.calib.params.ShapeModel (imported lazily: calib depends on lcest)
    covariance: FloatArray
    note: str = ""
    # calibrated joint offsets (model joint names, rad): their covariance and their
    # cross-covariance with the shape parameters (rows: ``model.parameters``)
    offsets: tuple[str, ...] = ()
    offset_covariance: FloatArray | None = None
    offset_cross: FloatArray | None = None

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.model.names)

    @property
    def uncertain(self) -> tuple[str, ...]:
        """Names of the parameters with a non-zero variance (joint offsets as
        ``joint_offset.<joint>``)."""
        shape = tuple(n for n, v in zip(self.names, np.diag(self.covariance)) if v > 0.0)
        return shape + tuple(JOINT_OFFSET_PREFIX + joint for joint in self.offsets)


def geometry_uncertainty(spec: ContactSpec) -> GeometryUncertainty | None:
    """``Sigma_g`` of ``spec``'s shape from its calibrated covariance or its prior; None when the
    geometry states no uncertainty (taken as exact)."""
    from lcest.calib.params import shape_model

    covariance = spec.metadata.get("covariance") if isinstance(spec.metadata, Mapping) else None
    if covariance is None and spec.prior is None:
        return None
    model = shape_model(spec, free=None)
    prior = np.array([p.prior_std or 0.0 for p in model.parameters], dtype=np.float64)
    sigma_g = np.diag(prior**2)
    if covariance is None:
        if not np.any(prior > 0.0):
            return None
        return GeometryUncertainty(GEOMETRY_PRIOR, model, sigma_g)
    names = list(covariance["parameters"])
    matrix = np.asarray(covariance["matrix"], dtype=np.float64)
    index = {name: i for i, name in enumerate(model.names)}
    rows = [k for k, name in enumerate(names) if name in index]
    where = [index[names[k]] for k in rows]
    # listed parameters replace their prior entries (correlations included); the rest keep it
    sigma_g[where, :] = 0.0
    sigma_g[:, where] = 0.0
    sigma_g[np.ix_(where, where)] = matrix[np.ix_(rows, rows)]
    offset_rows = [k for k, name in enumerate(names) if name.startswith(JOINT_OFFSET_PREFIX)]
    offsets = tuple(names[k].removeprefix(JOINT_OFFSET_PREFIX) for k in offset_rows)
    offset_covariance = matrix[np.ix_(offset_rows, offset_rows)] if offsets else None
    offset_cross = np.zeros((model.size, len(offsets))) if offsets else None
    if offset_cross is not None:
        offset_cross[where, :] = matrix[np.ix_(rows, offset_rows)]
    if not np.any(np.diag(sigma_g) > 0.0) and not offsets:
        return None
    return GeometryUncertainty(GEOMETRY_CALIBRATED, model, sigma_g, "", offsets,
                               offset_covariance, offset_cross)


#: ``ContactEstimate.geometry_note`` when calibrated joint offsets cannot be propagated.
OFFSETS_NOT_PROPAGATED = (
    "the calibrated covariance of the joint offsets ({joints}) is not propagated here ({why}): "
    "the std leaves their uncertainty out"
)


def with_joint_offsets(
    uncertainty: GeometryUncertainty,
    covariance: FloatArray,
    shape_jacobian: FloatArray,
    offset_jacobian: FloatArray,
) -> FloatArray:
    """The geometry term with the calibrated joint offsets: ``covariance`` (of the shape
    parameters) plus ``J_o Sigma_oo J_o^T`` and both cross terms ``J_s Sigma_so J_o^T``.

    ``shape_jacobian`` (p, k) is d(solution)/d(shape parameters), ``offset_jacobian`` (p, m)
    d(solution)/d(joint offsets, rad), columns in the order of ``uncertainty.offsets``.
    """
    assert uncertainty.offset_covariance is not None and uncertainty.offset_cross is not None
    cross = shape_jacobian @ uncertainty.offset_cross @ offset_jacobian.T
    total = covariance + offset_jacobian @ uncertainty.offset_covariance @ offset_jacobian.T
    total = total + cross + cross.T
    return np.asarray(0.5 * (total + total.T), dtype=np.float64)


def first_order_jacobian(
    uncertainty: GeometryUncertainty, solution: Callable[[Shape], FloatArray]
) -> FloatArray:
    """d(solution)/d(shape parameters) (p, k) by central differences of `STEP_FRACTION` of each
    parameter's scale (zero columns for a shape taken as exact there)."""
    columns = []
    for index, parameter in enumerate(uncertainty.model.parameters):
        x = np.zeros(uncertainty.model.size)
        h = STEP_FRACTION * parameter.scale
        x[index] = h
        plus = np.asarray(solution(uncertainty.model.shape_at(x)), dtype=np.float64)
        x[index] = -h
        minus = np.asarray(solution(uncertainty.model.shape_at(x)), dtype=np.float64)
        columns.append((plus - minus) / (2.0 * h))
    return np.column_stack(columns)


def geometry_covariance(
    uncertainty: GeometryUncertainty,
    solution: Callable[[Shape], FloatArray],
    *,
    second_order: bool = True,
) -> FloatArray:
    """The geometry term of the covariance: ``E[e e^T]`` of the change ``e`` of
    ``solution(shape)`` (the reported environment parameters solved with ``shape``) when the
    shape parameters move by ``x ~ N(0, Sigma_g)``.

    To first order that is ``J_g Sigma_g J_g^T``.  A ruler-measured shape is off by centimetres
    and degrees, where the contact moves measurably non-linearly (an edge tilted about two axes at
    once: the product of the tilts), so ``solution`` is differentiated by divided differences in
    the whitened parameters ``x = L z`` (``L L^T = Sigma_g``) with steps of `WHITENED_STEP` (the
    second-order divided-difference scheme of Norgaard, Poulsen and Ravn, 2000): gradients ``a_i``
    and second derivatives ``B_ij`` (cross terms included) of a quadratic model, whose second
    moment under ``z ~ N(0, I)`` is ``sum_i a_i a_i^T + 1/2 sum_ij B_ij B_ij^T + m m^T`` with the
    mean change ``m = 1/2 sum_i B_ii``.  Exact for a solution quadratic in the shape parameters;
    for a linear one it is ``J_g Sigma_g J_g^T``.  ``1 + 2 k^2`` solutions for ``k`` uncertain
    parameter directions.

    ``second_order=False`` keeps the first-order term ``sum_i a_i a_i^T`` only (``2 k``
    solutions).  For planes and lines: their tilts are coordinates in a chart whose axes follow
    the swept points, so the products of shape errors that a second derivative in a fixed chart
    sees are not errors of the reported tilts (measured on a PUMA probe against a plane, whose tip
    error tilts the plane a hundred times more about one axis than the other: std 2.2 times the
    Monte Carlo spread of one tilt with them, 0.96 without; bench/bench_geometry_std.py).
    """
    values, vectors = np.linalg.eigh(uncertainty.covariance)
    keep = values > max(float(values[-1]), 0.0) * 1e-12
    if not keep.any():  # only joint offsets are uncertain
        keep = values > 0.0
    root = vectors[:, keep] * np.sqrt(values[keep])
    k = root.shape[1]
    h = WHITENED_STEP

    def at(z: FloatArray) -> FloatArray:
        return np.asarray(solution(uncertainty.model.shape_at(root @ z)), dtype=np.float64)

    eye = np.eye(k)
    centre = at(np.zeros(k))
    plus = [at(h * eye[i]) for i in range(k)]
    minus = [at(-h * eye[i]) for i in range(k)]
    gradients = [(p - m) / (2.0 * h) for p, m in zip(plus, minus)]
    covariance = sum((np.outer(a, a) for a in gradients), np.zeros((len(centre),) * 2))
    if not second_order:
        return np.asarray(0.5 * (covariance + covariance.T), dtype=np.float64)
    second = np.zeros((k, k, len(centre)))
    for i in range(k):
        second[i, i] = (plus[i] + minus[i] - 2.0 * centre) / h**2
        for j in range(i):
            cross = (
                at(h * (eye[i] + eye[j])) - at(h * (eye[i] - eye[j]))
                - at(h * (eye[j] - eye[i])) + at(-h * (eye[i] + eye[j]))
            ) / (4.0 * h**2)
            second[i, j] = second[j, i] = cross
    flat = second.reshape(k * k, -1)
    covariance = covariance + 0.5 * flat.T @ flat
    mean = 0.5 * np.einsum("iia->a", second)
    covariance = covariance + np.outer(mean, mean)
    return np.asarray(0.5 * (covariance + covariance.T), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The ``covariance:`` block of a geometry file


def covariance_document(names: list[str], matrix: FloatArray) -> dict[str, Any]:
    """The ``covariance:`` block calibrate writes: parameter names and the full matrix.

    Units: metres for lengths, radians for tilts (tangents) and joint offsets.  Non-finite
    entries (a parameter neither data nor prior determine) are written as ``.inf``/``.nan``.
    """
    values = np.asarray(matrix, dtype=np.float64)
    return {
        "parameters": list(names),
        "matrix": [[float(v) for v in row] for row in values],
    }


def check_covariance(value: Any, spec: ContactSpec) -> str | None:
    """Why ``value`` is not a valid ``covariance:`` block for ``spec`` (None when it is).

    It must be ``{parameters: [names], matrix: [[numbers]]}``, each name a shape parameter of the
    contact (`lcest.calib.params.shape_model`) or ``joint_offset.<joint>``, listed once, the
    matrix square of that size, finite, symmetric and positive semi-definite.
    """
    from lcest.calib.params import shape_model

    if not isinstance(value, Mapping) or set(value) != {"parameters", "matrix"}:
        return "expected {parameters: [names], matrix: [[numbers]]}"
    names = value["parameters"]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or not names:
        return "parameters: expected a non-empty list of parameter names"
    known = shape_model(spec, free=None).names
    for name in names:
        if name not in known and not name.startswith(JOINT_OFFSET_PREFIX):
            return (
                f"parameters: {name!r} is not a parameter of this {spec.shape.type}; expected "
                f"{', '.join(known)} or {JOINT_OFFSET_PREFIX}<joint>"
            )
    if len(set(names)) != len(names):
        return "parameters: a parameter is listed twice"
    rows = value["matrix"]
    size = len(names)
    if (
        not isinstance(rows, list)
        or len(rows) != size
        or not all(isinstance(r, list) and len(r) == size for r in rows)
    ):
        return f"matrix: expected {size} rows of {size} numbers (one per parameter)"
    try:
        matrix = np.array(
            [[_number(v) for v in row] for row in rows], dtype=np.float64
        )
    except (TypeError, ValueError):
        return "matrix: expected numbers"
    if not np.isfinite(matrix).all():
        return "matrix: every entry must be finite (drop parameters nothing determined)"
    scale = max(float(np.max(np.abs(matrix))), 1e-300)
    if not np.allclose(matrix, matrix.T, rtol=0.0, atol=_PSD_TOLERANCE * scale):
        return "matrix: not symmetric"
    if float(np.linalg.eigvalsh(0.5 * (matrix + matrix.T))[0]) < -_PSD_TOLERANCE * scale:
        return "matrix: not positive semi-definite (not a covariance)"
    return None


def _number(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(value)
    return float(value)


def words(source: str) -> str:
    """Plain words for the report: where the geometry term came from."""
    return {
        GEOMETRY_PRIOR: "from the geometry file's prior",
        GEOMETRY_CALIBRATED: "from the calibrated geometry's covariance",
        GEOMETRY_EXACT: "geometry taken as exact",
    }.get(source, source)


__all__ = [
    "GEOMETRY_CALIBRATED",
    "GEOMETRY_EXACT",
    "GEOMETRY_PRIOR",
    "GEOMETRY_SOURCES",
    "OFFSETS_NOT_PROPAGATED",
    "GeometryUncertainty",
    "check_covariance",
    "covariance_document",
    "first_order_jacobian",
    "geometry_covariance",
    "geometry_uncertainty",
    "with_joint_offsets",
    "words",
]


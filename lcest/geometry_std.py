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
parameters, by central differences of the solver's own solution: the closed forms re-solve from
running sums that are exact functions of the shape (`lcest.linear.LinearAccumulator`), the
nonlinear solvers take one Gauss-Newton step of the converged problem with the perturbed shape
(the implicit-function derivative).  Either costs a few small matrix operations per parameter at
the end, independent of the number of samples for the closed forms.

What is not propagated: joint offsets that a calibrated covariance lists (the estimate does not
apply calibrated offsets itself: they live in the URDF calibrate writes with ``--urdf-out``), and
the dependence of the errors-in-variables correction on the shape (second order).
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

#: Central-difference steps (m for lengths, rad for tilts and rotations).  The closed-form solution
#: is a smooth rational function of the shape: the truncation error is ~step^2 relative to the
#: curvature (1e-10), far below the rounding of the sums.
LENGTH_STEP = 1e-5
ANGLE_STEP = 1e-5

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

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.model.names)

    @property
    def active(self) -> NDArray[np.intp]:
        """Indices of the parameters with a non-zero variance (the only ones differentiated)."""
        return np.flatnonzero(np.diag(self.covariance) > 0.0)

    def step(self, index: int) -> float:
        return LENGTH_STEP if self.model.parameters[index].kind == "length" else ANGLE_STEP

    def shape_at(self, index: int, offset: float) -> Shape:
        """The contact's shape with parameter ``index`` moved by ``offset`` (its unit)."""
        x = np.zeros(self.model.size)
        x[index] = offset
        return self.model.shape_at(x)  # type: ignore[no-any-return]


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
    skipped = [name for name in names if name not in index]
    note = ""
    if skipped:
        note = (
            f"the calibrated covariance of {', '.join(skipped)} is not propagated (apply "
            "calibrated joint offsets through the URDF calibrate writes with --urdf-out)"
        )
    if not np.any(np.diag(sigma_g) > 0.0):
        return None
    return GeometryUncertainty(GEOMETRY_CALIBRATED, model, sigma_g, note)


def shape_jacobian(
    uncertainty: GeometryUncertainty, solution: Callable[[Shape], FloatArray]
) -> FloatArray:
    """``J_g`` (p, k): d(solution)/d(shape parameters) by central differences over the
    parameters with a non-zero variance (zero columns elsewhere).

    ``solution(shape)`` returns the reported environment parameters (p,) solved with ``shape``.
    """
    columns: dict[int, FloatArray] = {}
    for index in uncertainty.active:
        h = uncertainty.step(int(index))
        plus = np.asarray(solution(uncertainty.shape_at(int(index), h)), dtype=np.float64)
        minus = np.asarray(solution(uncertainty.shape_at(int(index), -h)), dtype=np.float64)
        columns[int(index)] = (plus - minus) / (2.0 * h)
    size = len(next(iter(columns.values()))) if columns else 0
    jacobian = np.zeros((size, uncertainty.model.size))
    for index, column in columns.items():
        jacobian[:, index] = column
    return jacobian


def propagated(uncertainty: GeometryUncertainty, jacobian: FloatArray) -> FloatArray:
    """``J_g Sigma_g J_g^T``, symmetrised (units of the reported parameters, squared)."""
    covariance = jacobian @ uncertainty.covariance @ jacobian.T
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
    "GeometryUncertainty",
    "check_covariance",
    "covariance_document",
    "geometry_uncertainty",
    "propagated",
    "shape_jacobian",
    "words",
]


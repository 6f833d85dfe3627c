"""Pieces the closed forms (`lcest.linear`) and the least-squares solvers (`lcest.nonlinear`) share,
as scipy's ``trf`` and ``dogbox`` share ``common.py``: pose transforms, the spread and
identifiability thresholds, the sandwich covariance and pseudo-inverse, sigma resolution and the
`ContactEstimate` every solver ends with.

All positions are world frame, metres; rotations (n, 3, 3) map link to world.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from lcest import units
from lcest.errors import SolverError
from lcest.geometry_std import geometry_uncertainty
from lcest.results import ContactEstimate
from lcest.shapes import ContactSpec, canonical_sign

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Norms below this count as zero (a unit vector of them is undefined).
EPS = 1e-12


def safe_unit(vectors: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Unit vectors along the rows of ``vectors`` and their norms; a row of norm below `EPS`
    stays as it is (its norm tells the caller)."""
    norms = np.linalg.norm(vectors, axis=-1)
    safe = np.where(norms > EPS, norms, 1.0)
    return vectors / safe[..., None], norms


#: Smallest angular spread (rad^2, eigenvalue of S/n) a sweep must give an edge direction or a
#: contact normal in every world direction.  S/n's eigenvalues are the variance of the turning
#: angle: at rest joint noise alone gives (noise angle)^2, about 1e-7 at 0.02 deg and 1e-5 at
#: 0.2 deg, while a 10-degree sweep gives ~2.5e-3.  (0.5 deg)^2 = 7.6e-5 sits well above the
#: jitter of any plausible encoder noise (<= 0.3 deg rms) and well below a deliberate sweep.
MIN_DIRECTION_SPREAD = float(np.deg2rad(0.5) ** 2)

#: Smallest rms spread (m) of swept contact points across a plane or along a line.  Joint noise of
#: a robot at rest jitters a point by well under a millimetre, a sensing sweep moves it by
#: centimetres; this absolute floor matters when sigma is tiny (noise-free simulations).
MIN_SPATIAL_SPREAD = 1e-3

#: The rms spread of swept points must also exceed this many times the jitter joint noise gives
#: them: at rest the spread equals the jitter, so the ratio is ~1; a sweep that fits a plane
#: reliably gives a ratio in the tens.  The jitter is the part of the residuals that is white from
#: sample to sample (`white_scatter`), never sigma: a wrong geometry inflates sigma (the ruler
#: geometry failed a log the true geometry passed), not the jitter, so the verdict is the
#: motion's alone.
SPREAD_PER_SIGMA = 10.0


def white_scatter(residuals: FloatArray) -> float:
    """Per-component std of the part of time-ordered residuals (n,) or (n, k) that is white from
    sample to sample: ``sqrt(sum |r_i - r_(i-1)|^2 / (2 (n - 1) k))`` (von Neumann).  Joint
    noise is white; a misfit of the geometry is smooth along the sweep and barely adds."""
    r = np.asarray(residuals, dtype=np.float64).reshape(len(residuals), -1)
    if len(r) < 2:
        return 0.0
    steps = np.diff(r, axis=0)
    return float(np.sqrt(np.sum(steps * steps) / (2.0 * steps.size)))


def spread_needed(jitter: float) -> float:
    """The rms spread (m) swept points must reach across a plane or along a line, given the
    jitter (m, `white_scatter`) joint noise gives the residuals."""
    return max(MIN_SPATIAL_SPREAD, SPREAD_PER_SIGMA * jitter)

#: An axis (or parameter) whose share of an undetermined direction exceeds sin(10 deg) is reported
#: with an infinite std: a finite number there would be a confident-looking guess.
UNDETERMINED_COMPONENT = float(np.sin(np.deg2rad(10.0)))
#: An undetermined direction leaves every world axis it reaches by more than this undetermined
#: too: along it the error is unbounded, so even a 1 % component is no confident number.
UNDETERMINED_REACH = 0.01

#: A given sigma this many times below the per-component rms residual gets a warning: the model
#: does not fit the data (wrong geometry, slipping contact), so sigma-based figures mislead.
SIGMA_WARNING_RATIO = 3.0



def transform_points(rotations: FloatArray, translations: FloatArray, point: FloatArray) -> FloatArray:
    """World positions ``R_i point + t_i`` (n, 3) of a link-frame point."""
    return rotate_vectors(rotations, point) + translations


def rotate_vectors(rotations: FloatArray, vector: FloatArray) -> FloatArray:
    """World directions ``R_i vector`` (n, 3) of a link-frame vector."""
    # one matrix-vector product over the stacked rows: far faster than a batched matmul
    stacked = np.ascontiguousarray(rotations).reshape(-1, 3)
    return (stacked @ np.asarray(vector, dtype=np.float64)).reshape(-1, 3)


def fmt_vec(vector: FloatArray) -> str:
    """``(+0.00, +1.00, +0.00)``: a direction for messages (`lcest.units.vector`)."""
    return units.vector(vector, digits=2)



@dataclass(frozen=True)
class Spread:
    """Eigen-decomposition of a normal matrix divided by the (weighted) sample count."""

    values: FloatArray  # ascending
    vectors: FloatArray  # columns

    @classmethod
    def of(cls, normal_matrix: FloatArray, count: float) -> Spread:
        values, vectors = np.linalg.eigh(normal_matrix / max(count, 1e-300))
        return cls(np.clip(values, 0.0, None), vectors)

    @property
    def condition(self) -> float:
        if self.values[0] <= 0.0:
            return float("inf")
        return float(self.values[-1] / self.values[0])


def pseudo_inverse(matrix: FloatArray) -> FloatArray:
    """Inverse of a symmetric positive semi-definite matrix, zero on its numerical null space."""
    values, vectors = np.linalg.eigh(matrix)
    tol = max(float(values[-1]), 0.0) * 1e-12
    inv = np.where(values > tol, 1.0 / np.where(values > tol, values, 1.0), 0.0)
    return (vectors * inv) @ vectors.T


def sandwich(bread_inverse: FloatArray, meat: FloatArray, samples: int, parameters: int) -> FloatArray:
    """``B^-1 M B^-1 * n / (n - p)``, symmetrised (the HC1 small-sample correction)."""
    cov = bread_inverse @ meat @ bread_inverse * (samples / (samples - parameters))
    return 0.5 * (cov + cov.T)


def directional_std(covariance: FloatArray, direction: FloatArray) -> float:
    """Standard deviation ``sqrt(d^T C d)`` along a unit ``direction``."""
    return float(np.sqrt(max(float(direction @ covariance @ direction), 0.0)))


def mark_undetermined(
    covariance: FloatArray, weak_vectors: list[FloatArray]
) -> tuple[FloatArray, FloatArray]:
    """Covariance and std with every component an undetermined direction reaches set to inf."""
    cov = covariance.copy()
    if weak_vectors:
        reach = np.max(np.abs(np.column_stack(weak_vectors)), axis=1)
        hit = reach > UNDETERMINED_REACH
        cov[hit, :] = np.inf
        cov[:, hit] = np.inf
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return cov, std


def resolve_sigma(
    sigma: float | None, sse: float, dof: float, components: float, name: str
) -> tuple[float, str]:
    """The sigma to use (given, or sqrt(sse / dof)) and its source; warn on a misfit.

    ``components`` is the number of scalar residual components (samples times components per
    sample); the per-component rms residual is compared with a given sigma.
    """
    estimated = float(np.sqrt(max(sse, 0.0) / dof)) if dof > 0 else 0.0
    if sigma is None:
        return estimated, "residuals"
    if not (np.isfinite(sigma) and sigma > 0.0):
        raise SolverError(None, f"sigma must be a positive number of metres, got {sigma!r}")
    rms_component = float(np.sqrt(max(sse, 0.0) / max(components, 1.0)))
    if rms_component > SIGMA_WARNING_RATIO * sigma:
        log.warning(
            "contact %s: the given sigma %.3g mm is far below the rms residual %.3g mm; the "
            "geometry is probably off or the contact slipped",
            name,
            sigma * 1e3,
            rms_component * 1e3,
        )
    return float(sigma), "given"


def check_samples(count: int, parameters: int, name: str) -> None:
    """`SolverError` unless there are more samples than parameters."""
    if count <= parameters:
        raise SolverError(
            None,
            f"contact {name}: {count} samples cannot determine {parameters} parameters; "
            f"at least {parameters + 1} are needed",
        )


def contact_estimate(
    spec: ContactSpec,
    *,
    samples_used: int,
    parameter_names: tuple[str, ...],
    covariance: FloatArray,
    isotropic: FloatArray,
    spread: Spread,
    weak: list[FloatArray],
    notes: list[str],
    identified: str,
    rms_residual: float,
    sigma: float,
    sigma_source: str,
    weak_direction: FloatArray | None = None,
    position: FloatArray | None = None,
    plane: tuple[FloatArray, float] | None = None,
    line: tuple[FloatArray, FloatArray] | None = None,
    link_point: FloatArray | None = None,
    downweighted: int = 0,
    converged: bool = True,
    iterations: int = 0,
    message: str = "",
    bias: FloatArray | None = None,
    bias_corrected: bool = False,
    bias_std: FloatArray | None = None,
    joint_noise: float | None = None,
    joint_noise_prismatic: float | None = None,
    bias_note: str = "",
    geometry_covariance: FloatArray | None = None,
    joint_offsets_propagated: bool = False,
    spread_needed: float | None = None,
    bound: FloatArray | None = None,
) -> ContactEstimate:
    """The `ContactEstimate` of ``spec`` from a solver's covariances and identifiability checks.

    Every solver ends the same way: components that the ``weak`` (undetermined) parameter-space
    directions reach get an infinite covariance and std, the weak direction is the least
    constrained eigenvector of ``spread`` (unless the caller gives its own, e.g. rescaled), its
    std is infinite when anything is undetermined, and the verdict joins the ``notes`` explaining
    each weak direction, or reads ``"identifiable: " + identified`` when there are none.
    ``covariance`` is the sandwich covariance, ``isotropic`` sigma^2 (J^T J)^-1 (both of the
    parameters in ``parameter_names``); ``rms_residual`` and ``sigma`` are in metres.  The
    ``bias*`` and ``joint_noise`` fields describe the errors-in-variables correction (`lcest.eiv`).
    ``geometry_covariance`` is the geometry term (`lcest.geometry_std.geometry_covariance`, about
    ``J_g Sigma_g J_g^T`` with ``spec``'s `lcest.geometry_std.geometry_uncertainty`); it joins
    ``covariance`` (not ``isotropic``, the paper's noise-only formula).  The verdict does not
    depend on it.  ``joint_offsets_propagated``: whether it includes the calibrated joint offsets
    the geometry lists (if any); if not, the result says so.  ``bound``: the Cramer-Rao bound of
    the parameters for joint noise alone (the inverse Fisher information of the weighted closed
    form, `lcest.weights`), None when not computed.
    """
    geometry = geometry_part(spec, geometry_covariance, joint_offsets_propagated)
    if geometry.covariance is not None:
        covariance = covariance + geometry.covariance
    covariance, std = mark_undetermined(covariance, weak)
    covariance_geometry = geometry.covariance
    if covariance_geometry is not None:
        covariance_geometry, _ = mark_undetermined(covariance_geometry, weak)
    isotropic, _ = mark_undetermined(isotropic, weak)
    if bound is not None:
        bound, _ = mark_undetermined(bound, weak)
    if weak_direction is None:
        weak_direction = canonical_sign(spread.vectors[:, 0])
    return ContactEstimate(
        name=spec.name,
        link=spec.link,
        environment=spec.environment,
        shape_type=spec.shape.type,
        samples_used=samples_used,
        covariance=covariance,
        std=std,
        parameter_names=parameter_names,
        rms_residual=rms_residual,
        sigma=sigma,
        sigma_source=sigma_source,
        condition=spread.condition,
        eigenvalues=spread.values,
        weak_direction=weak_direction,
        weak_std=float("inf") if weak else directional_std(covariance, weak_direction),
        identifiable=not weak,
        identifiability=("not identifiable: " + "; ".join(notes)) if weak else f"identifiable: {identified}",
        position=position,
        plane=plane,
        line=line,
        link_point=link_point,
        downweighted=downweighted,
        converged=converged,
        iterations=iterations,
        covariance_isotropic=isotropic,
        covariance_bound=bound,
        message=message,
        bias=bias,
        bias_corrected=bias_corrected,
        bias_std=bias_std,
        joint_noise=joint_noise,
        joint_noise_prismatic=joint_noise_prismatic,
        bias_note=bias_note,
        covariance_geometry=covariance_geometry,
        geometry_uncertainty=geometry.source,
        geometry_parameters=geometry.parameters,
        geometry_note=geometry.note,
        spread_needed=spread_needed,
    )


@dataclass(frozen=True)
class GeometryPart:
    """The geometry term of a covariance: ``J_g Sigma_g J_g^T`` (None: nothing added), where
    ``Sigma_g`` came from, the shape parameters it covers and what was not propagated."""

    covariance: FloatArray | None
    source: str
    parameters: tuple[str, ...] = ()
    note: str = ""


def geometry_part(
    spec: ContactSpec, covariance: FloatArray | None, joint_offsets_propagated: bool = False
) -> GeometryPart:
    """`GeometryPart` of ``spec`` given the solver's geometry term (None: the solver has none)
    and whether it includes the calibrated joint offsets."""
    from lcest.geometry_std import GEOMETRY_EXACT, JOINT_OFFSET_PREFIX, OFFSETS_NOT_PROPAGATED

    uncertainty = geometry_uncertainty(spec)
    if uncertainty is None:
        return GeometryPart(None, GEOMETRY_EXACT)
    names = uncertainty.uncertain
    note = uncertainty.note
    if uncertainty.offsets and not joint_offsets_propagated:
        names = tuple(n for n in names if not n.startswith(JOINT_OFFSET_PREFIX))
        note = OFFSETS_NOT_PROPAGATED.format(
            joints=", ".join(uncertainty.offsets),
            why="only the closed forms against an environment point, with joint values and the "
            "errors-in-variables correction on, carry them",
        )
    if covariance is None:
        return GeometryPart(
            None,
            uncertainty.source,
            names,
            f"the geometry's uncertainty is not propagated for {spec.shape.type} against "
            f"{spec.environment}: the std covers the joint noise only",
        )
    return GeometryPart(covariance, uncertainty.source, names, note)



#: Tangent-space parameters of an environment plane and line (see the notes below for their meaning).
PLANE_PARAMETERS = ("tilt_1", "tilt_2", "offset")
LINE_PARAMETERS = ("tilt_1", "tilt_2", "shift_1", "shift_2")


def plane_tilt_weak(
    extents: FloatArray,
    axes: tuple[FloatArray, FloatArray],
    needed: float,
    note: Callable[[float, FloatArray], str],
) -> tuple[list[FloatArray], list[str]]:
    """Weak plane parameters: tilt_k is undetermined when the contact spread only ``extents[k]``
    (rms, metres) along world direction ``axes[k]``, under ``needed`` (metres); ``note(extent,
    axis)`` says so for the report.  Returns the weak parameter-space directions and the notes.
    """
    weak: list[FloatArray] = []
    notes: list[str] = []
    for index, (extent, axis) in enumerate(zip(extents, axes, strict=True)):
        if extent < needed:
            vec = np.zeros(3)
            vec[index] = 1.0  # spread along axis_k is what fixes tilt_k
            weak.append(vec)
            notes.append(note(extent, axis))
    return weak, notes


def line_direction_weak() -> list[FloatArray]:
    """The weak parameter-space directions of a line whose direction is undetermined: its tilts."""
    return [np.array([1.0, 0.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0, 0.0])]



def plane_parameter_note(axis_1: FloatArray, axis_2: FloatArray, pivot: FloatArray) -> str:
    """What the plane's tangent-space parameters mean (for the report)."""
    return (
        f"plane parameters: tilt_1, tilt_2 (rad) turn the normal towards world {fmt_vec(axis_1)} "
        f"and {fmt_vec(axis_2)} about the point ({', '.join(f'{v:.4f}' for v in pivot)}); "
        f"offset (m) moves the plane along its normal there"
    )


def line_parameter_note(axis_1: FloatArray, axis_2: FloatArray, pivot: FloatArray) -> str:
    """What the line's tangent-space parameters mean (for the report)."""
    return (
        f"line parameters: tilt_1, tilt_2 (rad) turn the direction towards world "
        f"{fmt_vec(axis_1)} and {fmt_vec(axis_2)} about the line point "
        f"({', '.join(f'{v:.4f}' for v in pivot)}); shift_1, shift_2 (m) move it along them"
    )




def rotate_batch(rotations: FloatArray, vectors: FloatArray) -> FloatArray:
    """World directions ``R_i v_i`` (n, 3) of per-sample link-frame vectors ``v_i`` (n, 3)."""
    return np.einsum("nij,nj->ni", rotations, vectors)


def transform_points_batch(rotations: FloatArray, translations: FloatArray, points: FloatArray) -> FloatArray:
    """World positions ``R_i x_i + t_i`` (n, 3) of per-sample link-frame points ``x_i`` (n, 3)."""
    return np.einsum("nij,nj->ni", rotations, points) + translations

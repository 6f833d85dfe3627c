"""One entry point for every contact pair: closed form where it exists, least squares otherwise.

`solve_contact` takes the world poses of the contact link (rotations (n, 3, 3) mapping link to
world, translations (n, 3), metres) and returns a `ContactEstimate`.  Linear pairs go through
`lcest.linear` (running sums; a robust loss runs iteratively reweighted closed forms), the others
through `lcest.nonlinear`.  `signed_distances` evaluates the model's per-sample distance for any
environment, for plots, calibration and simulation.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import replace
from typing import Any, Union

import numpy as np
from numpy.typing import NDArray

from lcest.errors import SolverError
from lcest.linear import (
    FloatArray,
    LinearAccumulator,
    accumulate,
    is_linear,
    validate_poses,
)
from lcest.losses import Loss, check_loss
from lcest.losses import loss_weights as robust_weights
from lcest.motion import LinkMotion
from lcest.nonlinear import (
    DOWNWEIGHT_LIMIT,
    F_SCALE_SIGMAS,
    is_nonlinear,
    line_distances,
    plane_distances,
    point_distances,
    solve_nonlinear,
)
from lcest.pairs import pair_names, why_unsupported
from lcest.residuals import residual_components
from lcest.results import ContactEstimate
from lcest.shapes import ContactSpec

log = logging.getLogger(__name__)

#: Environment parameters: a point (3,), a plane (unit normal, offset), a line (point, direction),
#: or a `ContactEstimate` carrying one of them.
EnvironmentParams = Union[
    NDArray[np.float64],
    tuple[NDArray[np.float64], float],
    tuple[NDArray[np.float64], NDArray[np.float64]],
    ContactEstimate,
]

#: Iteratively reweighted closed forms stop when the estimate moves less than this (m or rad).
IRLS_TOLERANCE = 1e-10
IRLS_MAX_ITERATIONS = 50

#: Why the robust and the curved-shape solutions carry no errors-in-variables correction.
NO_BIAS_ROBUST = (
    "errors-in-variables bias not estimated with a robust loss: with many samples the std "
    "understates the error"
)
NO_BIAS_NONLINEAR = (
    "errors-in-variables bias not estimated for a {shape} contact: with many samples the std "
    "understates the error"
)

#: Median of |r| for a standard Gaussian residual with k components (chi distribution, k dof):
#: turns the median residual norm into sigma for the robust scale.
_CHI_MEDIAN = {1: 0.6744897501960817, 2: 1.1774100225154747, 3: 1.5381722544550522}

def supported_pairs() -> tuple[str, ...]:
    """``shape-environment`` names of every supported pair, sorted (`lcest.pairs`)."""
    return pair_names()


def solve_contact(
    spec: ContactSpec,
    rotations: FloatArray,
    translations: FloatArray,
    *,
    sigma: float | None = None,
    loss: Loss = "linear",
    f_scale: float | None = None,
    keep_residuals: bool = False,
) -> ContactEstimate:
    """Estimate where the environment feature of ``spec`` is (world frame, metres).

    ``sigma`` (m): the distance noise if known, else it is estimated from the residuals.  ``loss``
    ``huber``/``cauchy`` down-weights residuals beyond ``f_scale`` (m; default 3 sigma, with sigma
    from a median-based estimate when not given).  ``keep_residuals`` stores the per-sample signed
    distances at the estimate.  Raises `SolverError` for unsupported pairs, too few samples and
    NaN/inf poses; non-convergence is reported in the result (``converged``), not raised.
    """
    pair = (spec.shape.type, spec.environment)
    if not (is_linear(spec) or is_nonlinear(spec)):
        why = why_unsupported(*pair)
        raise SolverError(
            None,
            f"{spec.shape.type} against {spec.environment} is not supported: {why}; supported: "
            + ", ".join(supported_pairs()),
        )
    check_loss(loss)
    if f_scale is not None and not (np.isfinite(f_scale) and f_scale > 0):
        raise SolverError(None, f"f_scale must be a positive number of metres, got {f_scale!r}")
    _check_sigma(sigma)
    rot, trans = validate_poses(rotations, translations)
    if is_linear(spec):
        if loss == "linear":
            estimate = accumulate(spec, rot, trans).estimate(sigma=sigma)
        else:
            estimate = _robust_linear(spec, rot, trans, sigma, loss, f_scale)
    else:
        estimate = solve_nonlinear(spec, rot, trans, sigma=sigma, loss=loss, f_scale=f_scale)
        estimate = replace(estimate, bias_note=NO_BIAS_NONLINEAR.format(shape=spec.shape.type))
    _check_finite(estimate)
    if keep_residuals:
        estimate = replace(estimate, residuals=signed_distances(spec, rot, trans, estimate))
    return estimate


def solve_contact_streaming(
    spec: ContactSpec,
    pose_chunks: Iterable[tuple[FloatArray, FloatArray]],
    *,
    sigma: float | None = None,
) -> ContactEstimate:
    """`solve_contact` for a linear pair fed chunk by chunk (constant memory, plain loss).

    ``pose_chunks`` yields (rotations, translations) of consecutive samples; the result equals
    `solve_contact` on all of them up to rounding.
    """
    _check_sigma(sigma)
    accumulator = LinearAccumulator(spec)
    for rotations, translations in pose_chunks:
        accumulator.update(rotations, translations)
    return finish_streaming(accumulator, sigma=sigma)


def finish_streaming(
    accumulator: LinearAccumulator,
    *,
    sigma: float | None = None,
    motion: LinkMotion | None = None,
) -> ContactEstimate:
    """The estimate from a `LinearAccumulator` the caller fed (what `solve_contact_streaming`
    returns for the same poses): ``sigma`` checked, NaN refused as `SolverError`.

    ``motion``: the contact link's kinematics, for the errors-in-variables correction of an
    accumulator fed with configurations (`LinearAccumulator.estimate`).
    """
    _check_sigma(sigma)
    estimate = accumulator.estimate(sigma=sigma, motion=motion)
    _check_finite(estimate)
    return estimate


def _check_sigma(sigma: float | None) -> None:
    if sigma is not None and not (np.isfinite(sigma) and sigma > 0):
        raise SolverError(None, f"sigma must be a positive number of metres, got {sigma!r}")


def _robust_linear(
    spec: ContactSpec,
    rot: FloatArray,
    trans: FloatArray,
    sigma: float | None,
    loss: Loss,
    f_scale: float | None,
) -> ContactEstimate:
    """Iteratively reweighted closed forms: weights rho'((d/f)^2), re-accumulated each round."""
    estimate = accumulate(spec, rot, trans).estimate(sigma=sigma)
    k = residual_components(spec)
    weights = np.ones(len(rot))
    converged = False
    iterations = 0
    scale = float(f_scale) if f_scale is not None else 0.0
    for iterations in range(1, IRLS_MAX_ITERATIONS + 1):  # noqa: B007 (count is reported)
        distances = np.abs(signed_distances(spec, rot, trans, estimate))
        if f_scale is None:
            noise = sigma if sigma is not None else float(np.median(distances)) / _CHI_MEDIAN[k]
            scale = F_SCALE_SIGMAS * max(noise, 1e-12)
        weights = robust_weights(distances, loss, scale)
        updated = accumulate(spec, rot, trans, weights).estimate(sigma=sigma)
        step = _parameter_change(estimate, updated)
        estimate = updated
        if step < IRLS_TOLERANCE:
            converged = True
            break
    distances = np.abs(signed_distances(spec, rot, trans, estimate))
    weights = robust_weights(distances, loss, scale)
    if sigma is None and estimate.sigma > 0:
        # the weighted residuals still carry part of the outliers; the median-based scale does not
        noise = float(np.median(distances)) / _CHI_MEDIAN[k]
        assert estimate.covariance_isotropic is not None
        estimate = replace(
            estimate,
            sigma=noise,
            covariance_isotropic=estimate.covariance_isotropic * (noise / estimate.sigma) ** 2,
        )
    return replace(
        estimate,
        bias_note=NO_BIAS_ROBUST if estimate.environment == "point" else estimate.bias_note,
        downweighted=int(np.sum(weights < DOWNWEIGHT_LIMIT)),
        converged=converged,
        iterations=iterations,
        message=estimate.message
        if converged
        else (estimate.message + "; " if estimate.message else "")
        + f"reweighting did not settle in {IRLS_MAX_ITERATIONS} rounds",
    )


def _parameter_change(old: ContactEstimate, new: ContactEstimate) -> float:
    if new.position is not None and old.position is not None:
        return float(np.max(np.abs(new.position - old.position)))
    if new.plane is not None and old.plane is not None:
        return float(max(np.max(np.abs(new.plane[0] - old.plane[0])), abs(new.plane[1] - old.plane[1])))
    assert new.line is not None and old.line is not None
    return float(max(np.max(np.abs(new.line[0] - old.line[0])), np.max(np.abs(new.line[1] - old.line[1]))))


def _check_finite(estimate: ContactEstimate) -> None:
    """Never hand out NaN: a NaN anywhere means the data were numerically degenerate."""
    parts: list[object] = [estimate.covariance, estimate.std, estimate.eigenvalues]
    parts += [estimate.position, estimate.link_point, estimate.weak_direction]
    parts += [estimate.rms_residual, estimate.sigma, estimate.weak_std, estimate.condition]
    if estimate.plane is not None:
        parts += list(estimate.plane)
    if estimate.line is not None:
        parts += list(estimate.line)
    for part in parts:
        if part is not None and np.isnan(np.asarray(part, dtype=np.float64)).any():
            raise SolverError(
                None,
                f"contact {estimate.name}: the samples are numerically degenerate (the solution "
                f"came out NaN); check the geometry and that the link moved",
            )
    for part in (estimate.position, estimate.link_point):
        if part is not None and not np.isfinite(part).all():
            raise SolverError(None, f"contact {estimate.name}: the solution is not finite")


def signed_distances(
    spec: ContactSpec,
    rotations: FloatArray,
    translations: FloatArray,
    environment_params: EnvironmentParams,
) -> FloatArray:
    """The model's distance d(r, s, q_i) (m) per sample, positive when apart.

    ``environment_params``: for a point environment the world point (3,); for a plane
    ``(unit normal, offset)`` with ``normal . x = offset``; for a line ``(point, unit direction)``;
    or a `ContactEstimate`.  Edges, robot points and lines have no inside, so their distances
    to points and lines are unsigned.
    """
    rot, trans = validate_poses(rotations, translations)
    shape = spec.shape
    params: Any
    if isinstance(environment_params, ContactEstimate):
        est = environment_params
        params = est.position if est.position is not None else est.plane or est.line
    else:
        params = environment_params
    try:
        if spec.environment == "point":
            point = np.asarray(params, dtype=np.float64).reshape(3)
            return point_distances(shape, rot, trans, point)
        if spec.environment == "plane":
            normal_raw, offset = params
            normal = np.asarray(normal_raw, dtype=np.float64).reshape(3)
            return plane_distances(shape, rot, trans, normal / np.linalg.norm(normal), float(offset))
        line_point, line_dir = params
        direction = np.asarray(line_dir, dtype=np.float64).reshape(3)
        return line_distances(
            shape,
            rot,
            trans,
            np.asarray(line_point, dtype=np.float64).reshape(3),
            direction / np.linalg.norm(direction),
        )
    except (TypeError, ValueError) as exc:
        raise SolverError(
            None,
            f"environment parameters for a {spec.environment} do not fit ({exc}); give a point "
            f"(3,), a plane (normal, offset) or a line (point, direction)",
        ) from None

"""Curved and polyhedral contact shapes: trust-region least squares from a linear start.

Pairs solved here (shape against environment):

* capsule, sphere, box, mesh against a **point**: the environment point ``p`` (world, metres) seen
  from the link, ``q_i = R_i^T (p - t_i)``, must lie on the shape surface.  Residual: the signed
  distance of ``q_i`` to the shape (positive outside); its gradient is the unit surface normal.
* capsule, box, mesh against a **plane** ``n.x = offset``: the lowest point of the shape along
  ``-n`` (its support point) touches the plane.  Residual: ``n . X*_i - offset`` with the support
  point ``X*_i`` in the world (minus the capsule radius).  Exact for the mesh's convex hull.
* edge against a **line**: two lines touching; residual the distance between them.

Each problem is started from the nearest linear solution (a capsule's axis as an edge, the sphere
fit ``|p - c|^2 = r^2``, a box's faces and edges, a mesh's bounding box, a plane fitted to support
points, the Pluecker-coordinate line through all edges) and refined with scipy's ``least_squares``
(trf, analytic Jacobians); against a point the polished start is finished by Gauss-Newton on all
samples (two passes over them, typically), the trust region taking over when a step fails.  The
covariance is the sandwich ``B^-1 M B^-1 n/(n-p)`` with the Jacobian at the optimum, as in
`lcest.linear`.

Mesh distances come from coal, signed by the pseudo-normal of the nearest feature (`lcest.mesh`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from lcest.common import (
    EPS,
    LINE_PARAMETERS,
    MIN_DIRECTION_SPREAD,
    PLANE_PARAMETERS,
    FloatArray,
    Spread,
    check_samples,
    contact_estimate,
    fmt_vec,
    line_direction_weak,
    line_parameter_note,
    plane_parameter_note,
    plane_tilt_weak,
    pseudo_inverse,
    resolve_sigma,
    rotate_batch,
    rotate_vectors,
    safe_unit,
    sandwich,
    spread_needed,
    transform_points,
    transform_points_batch,
    white_scatter,
)
from lcest.errors import SolverError
from lcest.linear import accumulate
from lcest.losses import Loss
from lcest.losses import loss_weights as robust_weights
from lcest.mesh import load_mesh, mesh_distance, mesh_pose
from lcest.pairs import NONLINEAR_PAIRS
from lcest.residuals import line_distances as residual_line_distances
from lcest.residuals import normal_offset, primitive_point_distances
from lcest.results import ContactEstimate
from lcest.shapes import (
    Box,
    Capsule,
    ContactSpec,
    Edge,
    Face,
    Mesh,
    Point,
    Shape,
    Sphere,
    canonical_sign,
    perpendicular_basis,
)

log = logging.getLogger(__name__)


#: Weight below which a robust loss counts a sample as down-weighted.
DOWNWEIGHT_LIMIT = 0.5

#: Default robust scale, in sigmas: residuals beyond it lose weight.
F_SCALE_SIGMAS = 3.0

#: 1 / Phi^-1(3/4): median absolute deviation to standard deviation for Gaussian residuals.
MAD_TO_SIGMA = 1.4826

# ----------------------------------------------------------------------------------------------
# Shape geometry in the link frame (vectorised over query points)


def sphere_distance(shape: Sphere, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Signed distance (m), unit outward gradient and nearest surface point of link points ``q``."""
    unit_v, norm = safe_unit(q - shape.center)
    return norm - shape.radius, unit_v, shape.center + shape.radius * unit_v


def capsule_distance(shape: Capsule, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Signed distance, gradient and nearest point for a capsule (link frame, metres)."""
    along = np.clip((q - shape.point) @ shape.direction, 0.0, shape.length)
    foot = shape.point + along[:, None] * shape.direction
    unit_v, norm = safe_unit(q - foot)
    return norm - shape.radius, unit_v, foot + shape.radius * unit_v


def box_distance(shape: Box, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Signed distance, gradient and nearest point for a box (link frame, metres)."""
    local = (q - shape.translation) @ shape.rotation  # box frame
    distance, grad_local = _box_frame_distance(0.5 * np.asarray(shape.size, dtype=np.float64), local)
    grad = grad_local @ shape.rotation.T
    return distance, grad, q - distance[:, None] * grad


def _box_frame_distance(half: FloatArray, local: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Signed distance (m) of box-frame points ``local`` (n, 3) to the box of half sides ``half``,
    and its unit gradient in the box frame (the nearest point is ``local - distance * gradient``).

    Outside: the distance to the clamped point.  Inside: the depth below the nearest face, the
    gradient that face's normal.
    """
    excess = np.abs(local)
    excess -= half
    direction = np.maximum(excess, 0.0)  # the outside part, made the gradient in place
    out_dist = np.sqrt(np.einsum("ni,ni->n", direction, direction))
    inside = out_dist <= 0.0
    direction /= np.where(inside, 1.0, out_dist)[:, None]
    # inside: the deepest face's normal, first on ties (as argmax), from column comparisons (a
    # per-row argmax or fancy indexing over the inside rows costs several times more)
    along_x = (excess[:, 0] >= excess[:, 1]) & (excess[:, 0] >= excess[:, 2])
    along_y = ~along_x & (excess[:, 1] >= excess[:, 2])
    direction += np.column_stack([along_x, along_y, ~(along_x | along_y)]) & inside[:, None]
    depth = np.maximum(np.maximum(excess[:, 0], excess[:, 1]), excess[:, 2])
    return np.where(inside, depth, out_dist), np.copysign(direction, local, out=direction)


def shape_distance(shape: Shape, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Signed distance of link-frame points ``q`` to a solid shape, gradient, nearest point."""
    if isinstance(shape, Sphere):
        return sphere_distance(shape, q)
    if isinstance(shape, Capsule):
        return capsule_distance(shape, q)
    if isinstance(shape, Box):
        return box_distance(shape, q)
    if isinstance(shape, Mesh):
        return mesh_distance(shape, q)
    raise SolverError(None, f"{shape.type} is not a solid shape")


def support_points(shape: Shape, normals: FloatArray) -> FloatArray:
    """Per row of link-frame unit ``normals``: the shape's point furthest along ``-normal``."""
    if isinstance(shape, Capsule):
        ends = np.stack([shape.point, shape.point + shape.length * shape.direction])
        lower = np.argmin(normals @ ends.T, axis=1)
        return ends[lower] - shape.radius * normals
    if isinstance(shape, Sphere):
        return shape.center - shape.radius * normals
    if isinstance(shape, Box):
        half = 0.5 * np.asarray(shape.size, dtype=np.float64)
        local = normals @ shape.rotation
        corner = -np.where(local >= 0.0, 1.0, -1.0) * half
        return corner @ shape.rotation.T + shape.translation
    if isinstance(shape, Mesh):
        rotation, translation = mesh_pose(shape)
        hull = load_mesh(shape).hull @ rotation.T + translation  # link frame
        out = np.empty_like(normals)
        step = max(1, 4_000_000 // len(hull))
        for start in range(0, len(normals), step):
            part = normals[start : start + step]
            out[start : start + step] = hull[np.argmin(part @ hull.T, axis=1)]
        return out
    raise SolverError(None, f"{shape.type} has no support function")


def shape_centre(shape: Shape) -> FloatArray:
    """A point inside the shape (link frame): orients fitted plane normals away from it."""
    if isinstance(shape, Capsule):
        return np.asarray(shape.point + 0.5 * shape.length * shape.direction, dtype=np.float64)
    if isinstance(shape, Sphere):
        return np.asarray(shape.center, dtype=np.float64)
    if isinstance(shape, Box):
        return np.asarray(shape.translation, dtype=np.float64)
    if isinstance(shape, Mesh):
        rotation, translation = mesh_pose(shape)
        return np.asarray(rotation @ load_mesh(shape).hull.mean(axis=0) + translation,
                          dtype=np.float64)
    raise SolverError(None, f"{shape.type} has no centre")


# ----------------------------------------------------------------------------------------------
# Robust loss


def robust_scale(residuals: FloatArray) -> float:
    """Noise estimate (m) insensitive to outliers: 1.4826 times the median absolute residual."""
    return float(MAD_TO_SIGMA * np.median(np.abs(residuals)))


# ----------------------------------------------------------------------------------------------
# Environment parameterisations: local coordinates about a reference, re-centred at the optimum


@dataclass
class _Problem:
    """Residuals r(theta) (n,) and Jacobian (n, p) of one contact in local parameters."""

    evaluate: Callable[[FloatArray], tuple[FloatArray, FloatArray]]
    size: int

    def __post_init__(self) -> None:
        self._cache: tuple[bytes, tuple[FloatArray, FloatArray]] | None = None

    def _get(self, theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        key = np.asarray(theta, dtype=np.float64).tobytes()
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, self.evaluate(np.asarray(theta, dtype=np.float64)))
        return self._cache[1]

    def residuals(self, theta: FloatArray) -> FloatArray:
        return self._get(theta)[0]

    def jacobian(self, theta: FloatArray) -> FloatArray:
        return self._get(theta)[1]


@dataclass(frozen=True)
class _Fit:
    theta: FloatArray
    residuals: FloatArray
    jacobian: FloatArray
    weights: FloatArray
    converged: bool
    iterations: int
    message: str
    f_scale: float
    robust: bool = False


#: Gauss-Newton stops once its next step is shorter than this many standard deviations of the
#: estimate (in the isotropic metric ``J^T J / sigma^2``); the step is then applied and the
#: residuals moved with it to first order.  What is left (the next step, of the order of this one
#: squared over the curvature radius) is far below anything the std could show.
NEWTON_STEP_STDS = 1e-2

#: Gauss-Newton passes over the samples before trust-region least squares takes over.
NEWTON_MAX_PASSES = 6


def _gauss_newton(problem: _Problem, start: FloatArray) -> tuple[_Fit | None, FloatArray]:
    """Undamped Gauss-Newton from a start already in the basin: one residual and Jacobian pass
    over the samples per step, steps solved on the 3x3 normal equations.

    Returns the fit, or None with the best point reached when a step fails to lower the cost or
    `NEWTON_MAX_PASSES` are not enough (far start, unidentified direction, a kink of a mesh or box
    surface between the samples' nearest features): the trust region then finishes from there.
    """
    theta = np.asarray(start, dtype=np.float64)
    residuals, jacobian = problem._get(theta)
    cost = float(residuals @ residuals)
    dof = max(len(residuals) - problem.size, 1)
    for passes in range(1, NEWTON_MAX_PASSES + 1):
        gradient = jacobian.T @ residuals
        step = -pseudo_inverse(jacobian.T @ jacobian) @ gradient
        decrement = -float(gradient @ step)  # |J step|^2: the cost decrease the step predicts
        if not np.all(np.isfinite(step)):
            return None, theta
        if decrement <= NEWTON_STEP_STDS**2 * cost / dof:
            moved = residuals + jacobian @ step
            fit = _Fit(theta + step, moved, jacobian, np.ones(len(moved)), True, passes,
                       "Gauss-Newton step below 0.01 std", 1.0)
            return fit, fit.theta
        trial = theta + step
        trial_residuals, trial_jacobian = problem._get(trial)
        trial_cost = float(trial_residuals @ trial_residuals)
        if not trial_cost < cost:
            return None, theta
        theta, residuals, jacobian, cost = trial, trial_residuals, trial_jacobian, trial_cost
    return None, theta


def _run(
    problem: _Problem,
    start: FloatArray,
    loss: Loss,
    f_scale: float | None,
    sigma: float | None,
    max_nfev: int = 200,
    newton: bool = False,
) -> _Fit:
    """least_squares (trf) from ``start``; a robust loss is run after a plain fit sets its scale.

    With ``newton`` the plain fit is first tried by `_gauss_newton` (a start already polished in
    its basin), least_squares taking over from where it stopped when it does not converge.
    """
    from scipy.optimize import least_squares

    def fit(theta0: FloatArray, kind: Loss, scale: float) -> tuple[FloatArray, bool, int, str]:
        result = least_squares(
            problem.residuals,
            theta0,
            jac=problem.jacobian,
            method="trf",
            loss=kind,
            f_scale=scale,
            x_scale="jac",
            xtol=1e-12,
            ftol=1e-12,
            gtol=1e-12,
            max_nfev=max_nfev,
        )
        return np.asarray(result.x), bool(result.status > 0), int(result.nfev), str(result.message)

    newton_fit, start = _gauss_newton(problem, start) if newton else (None, start)
    if newton_fit is not None and loss == "linear":
        return newton_fit
    if newton_fit is not None:
        theta, converged, iterations, message = (
            newton_fit.theta, True, newton_fit.iterations, newton_fit.message
        )
    else:
        theta, converged, iterations, message = fit(start, "linear", 1.0)
    scale = 1.0
    if loss != "linear":
        if f_scale is None:
            noise = sigma if sigma is not None else robust_scale(problem.residuals(theta))
            scale = F_SCALE_SIGMAS * max(noise, 1e-12)
        else:
            scale = float(f_scale)
        theta, converged, more, message = fit(theta, loss, scale)
        iterations += more
    residuals, jacobian = problem._get(theta)  # least_squares' last evaluation, usually cached
    weights = robust_weights(residuals, loss, scale)
    return _Fit(theta, residuals, jacobian, weights, converged, iterations, message, scale, loss != "linear")


def _recentred(fit: _Fit, residuals: FloatArray, jacobian: FloatArray, loss: Loss) -> _Fit:
    """The same fit, evaluated about re-centred parameters (theta = 0 is the optimum there):
    ``residuals`` (metres) and ``jacobian`` are the re-centred problem's at zero."""
    return replace(
        fit,
        theta=np.zeros(fit.theta.shape),
        residuals=residuals,
        jacobian=jacobian,
        weights=robust_weights(residuals, loss, fit.f_scale),
    )


def _with_fit_message(note: str, fit: _Fit) -> str:
    """``note`` followed by the solver's message when the fit did not converge."""
    return note + ("" if fit.converged else f"; {fit.message}")


def _uncertainty(
    fit: _Fit, sigma: float | None, name: str
) -> tuple[FloatArray, FloatArray, float, str, FloatArray, float]:
    """Sandwich and isotropic covariance, sigma and its source, bread, weight sum."""
    w, r, J = fit.weights, fit.residuals, fit.jacobian
    n, size = J.shape
    bread = J.T @ (J * w[:, None])
    score = J * (w * r)[:, None]
    meat = score.T @ score
    bread_inv = pseudo_inverse(bread)
    covariance = sandwich(bread_inv, meat, n, size)
    weight = float(w.sum())
    sigma_used, source = resolve_sigma(sigma, float(w @ r**2), weight - size, weight, name)
    if fit.robust and sigma is None:
        # the weighted residuals still carry part of the outliers; the median-based scale does not
        sigma_used = robust_scale(r)
    return covariance, sigma_used**2 * bread_inv, sigma_used, source, bread, weight


def _geometry_covariance(
    spec: ContactSpec, fit: _Fit, bread: FloatArray, residuals_with: Callable[[Shape], FloatArray]
) -> FloatArray | None:
    """The geometry term of a converged fit (`lcest.geometry_std.geometry_covariance`) with the
    solution of a perturbed shape taken as the Gauss-Newton step ``-B^-1 J^T W r(shape)`` of the
    re-centred problem (to first order the implicit-function derivative of the optimum); None
    when the geometry is taken as exact.  ``residuals_with(shape)`` evaluates the re-centred
    problem's residuals with ``shape``.
    """
    from lcest.geometry_std import geometry_covariance, geometry_uncertainty

    uncertainty = geometry_uncertainty(spec)
    if uncertainty is None:
        return None
    step = pseudo_inverse(bread) @ (fit.jacobian * fit.weights[:, None]).T
    return geometry_covariance(
        uncertainty, lambda shape: -(step @ residuals_with(shape)),
        second_order=spec.environment == "point",  # tilts of planes and lines: first order
    )


# ----------------------------------------------------------------------------------------------
# Solid shape against an environment point


def _point_problem(shape: Shape, rot: FloatArray, shifted: FloatArray, reference: FloatArray) -> _Problem:
    """Signed distances of the environment point ``reference + theta`` (shifted world frame) to
    the shape in every link pose, and their gradients (unit surface normals, world frame).

    A sphere, a capsule and a box are placed in the world once per problem (centre; axis point and
    direction; centre and axes), so that an evaluation is a few row-wise products over the
    samples rather than a rotation of every query into its link frame and of every gradient back.
    """
    if isinstance(shape, Sphere):
        centres = transform_points(rot, shifted, shape.center) - reference

        def sphere(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
            offset = theta - centres
            norm = np.sqrt(np.einsum("ni,ni->n", offset, offset))
            return norm - shape.radius, offset / np.where(norm > EPS, norm, 1.0)[:, None]

        return _Problem(sphere, 3)
    if isinstance(shape, Capsule):
        starts = transform_points(rot, shifted, shape.point) - reference
        axes = rotate_vectors(rot, shape.direction)

        def capsule(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
            offset = theta - starts
            along = np.clip(np.einsum("ni,ni->n", offset, axes), 0.0, shape.length)
            offset -= along[:, None] * axes
            norm = np.sqrt(np.einsum("ni,ni->n", offset, offset))
            return norm - shape.radius, offset / np.where(norm > EPS, norm, 1.0)[:, None]

        return _Problem(capsule, 3)
    if isinstance(shape, Box):
        half = 0.5 * np.asarray(shape.size, dtype=np.float64)
        centres = transform_points(rot, shifted, shape.translation) - reference
        box_axes = [rotate_vectors(rot, shape.rotation[:, k]) for k in range(3)]  # world, per pose

        def box(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
            offset = theta - centres
            local = np.column_stack([np.einsum("ni,ni->n", offset, axis) for axis in box_axes])
            distance, grad_local = _box_frame_distance(half, local)
            grad = grad_local[:, :1] * box_axes[0]
            grad += grad_local[:, 1:2] * box_axes[1]
            grad += grad_local[:, 2:] * box_axes[2]
            return distance, grad

        return _Problem(box, 3)

    def evaluate(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        q = np.einsum("nji,nj->ni", rot, reference + theta - shifted)
        distance, grad_link, _ = shape_distance(shape, q)
        return distance, rotate_batch(rot, grad_link)

    return _Problem(evaluate, 3)


def _point_starts(spec: ContactSpec, rot: FloatArray, shifted: FloatArray) -> list[FloatArray]:
    """Initial environment points (shifted world frame) from the nearest linear problems."""
    shape = spec.shape
    if isinstance(shape, Sphere):
        # |p - c_i|^2 = r^2 for all i; differences between samples are linear in p
        centres = transform_points(rot, shifted, shape.center)
        mean = centres.mean(axis=0)
        lhs = 2.0 * (centres - mean)
        rhs = np.einsum("na,na->n", centres, centres) - np.mean(np.sum(centres**2, axis=1))
        solution, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
        return [solution]
    if isinstance(shape, Capsule):
        axis = Edge(shape.point, shape.direction)
        centre = _linear_point(spec, axis, rot, shifted)
        offsets = [np.zeros(3)] + [s * shape.radius * e for e in np.eye(3) for s in (1.0, -1.0)]
        return [centre + offset for offset in offsets]
    if isinstance(shape, Box):
        return _box_starts(spec, shape, rot, shifted)
    assert isinstance(shape, Mesh)
    return _box_starts(spec, mesh_bounding_box(shape), rot, shifted)


def mesh_bounding_box(shape: Mesh) -> Box:
    """The mesh's bounding box in its own (file) frame, placed in the link frame like the mesh."""
    vertices = load_mesh(shape).vertices
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    rotation, translation = mesh_pose(shape)
    return Box(size=high - low, rotation=rotation,
               translation=rotation @ (0.5 * (low + high)) + translation)


def _linear_point(spec: ContactSpec, shape: Edge | Face, rot: FloatArray, shifted: FloatArray) -> FloatArray:
    """Closed-form environment point for a linear stand-in shape (shifted world frame)."""
    proxy = ContactSpec(name=spec.name, link=spec.link, shape=shape, environment="point")
    estimate = accumulate(proxy, rot, shifted).estimate()
    assert estimate.position is not None
    return estimate.position


def _box_starts(spec: ContactSpec, box: Box, rot: FloatArray, shifted: FloatArray) -> list[FloatArray]:
    """Points from each face of the box (as a face-point problem) and each of its edges."""
    half = 0.5 * np.asarray(box.size, dtype=np.float64)
    starts = []
    for axis in range(3):
        for sign in (1.0, -1.0):
            local_normal = np.zeros(3)
            local_normal[axis] = sign
            normal = box.rotation @ local_normal
            point = box.translation + box.rotation @ (local_normal * half)
            starts.append(_linear_point(spec, Face(point, normal), rot, shifted))
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        for s1 in (1.0, -1.0):
            for s2 in (1.0, -1.0):
                corner = np.zeros(3)
                corner[others[0]] = s1 * half[others[0]]
                corner[others[1]] = s2 * half[others[1]]
                direction = box.rotation[:, axis]
                point = box.translation + box.rotation @ corner
                starts.append(_linear_point(spec, Edge(point, direction), rot, shifted))
    return starts


#: Samples (evenly spaced in time, so they span the sweep) on which the candidate starts are
#: solved and polished before the best is refined on all samples.
START_SAMPLES = 64

#: Evaluations every candidate gets on those samples (enough to show which basin it is in), and
#: how many of the best then get `START_EVALUATIONS` more to settle in theirs.
START_PROBE_EVALUATIONS = 8
START_FINALISTS = 3
START_EVALUATIONS = 30

#: A box's candidates are the exact solutions of its own faces and edges: a contact that stays on
#: one feature is solved by that feature's candidate, whose cost on the start samples is then the
#: lowest.  Only the candidates this low in that ranking are probed (a mesh's bounding-box
#: candidates are not on its surface, and are all probed).
BOX_PROBED = 6


def _polished_start(
    spec: ContactSpec, rot: FloatArray, shifted: FloatArray, sigma: float | None
) -> FloatArray:
    """The best of the candidate starts: curved shapes and meshes have local minima.

    The candidates (`_point_starts`) are solved and polished on `START_SAMPLES` of the samples
    only (a mesh distance costs a coal query per sample), so trying every face and edge of a box
    or of a mesh's bounding box costs a fraction of one full fit, however long the log.
    """
    if isinstance(spec.shape, Sphere):
        # one candidate, the closed-form sphere fit: on every sample, it is the better start
        return _point_starts(spec, rot, shifted)[0]
    subset = np.unique(np.linspace(0, len(rot) - 1, min(len(rot), START_SAMPLES)).astype(np.intp))
    rot, shifted = rot[subset], shifted[subset]
    starts = _point_starts(spec, rot, shifted)
    problem = _point_problem(spec.shape, rot, shifted, np.zeros(3))

    def cost(fit: _Fit) -> float:
        return float(np.sum(fit.residuals**2))

    if isinstance(spec.shape, Box):
        start_costs = [float(np.sum(problem.residuals(start) ** 2)) for start in starts]
        starts = [starts[k] for k in np.argsort(start_costs)[:BOX_PROBED]]
    probed = sorted(
        (_run(problem, start, "linear", None, sigma, max_nfev=START_PROBE_EVALUATIONS)
         for start in starts),
        key=cost,
    )
    finalists = [
        _run(problem, fit.theta, "linear", None, sigma, max_nfev=START_EVALUATIONS, newton=True)
        for fit in probed[:START_FINALISTS]
    ]
    return min(finalists, key=cost).theta


def _mean_nearest(shape: Shape, rot: FloatArray, shifted: FloatArray, fit: _Fit) -> FloatArray:
    """Mean over the samples of the shape's surface point nearest the fitted environment point
    (link frame).  For a sphere, capsule or box that point is the query moved back along the
    gradient by the distance, ``q_i - d_i R_i^T g_i`` with ``q_i = R_i^T (p - t_i)``: its mean is
    one reduction over the samples, with no second distance pass."""
    if isinstance(shape, Mesh):
        return shape_distance(shape, np.einsum("nji,nj->ni", rot, fit.theta - shifted))[2].mean(axis=0)
    moved = fit.theta - shifted - fit.residuals[:, None] * fit.jacobian
    return np.asarray(np.tensordot(rot, moved, axes=([0, 1], [0, 1])) / len(rot), dtype=np.float64)


def _solve_point(
    spec: ContactSpec,
    rot: FloatArray,
    trans: FloatArray,
    sigma: float | None,
    loss: Loss,
    f_scale: float | None,
) -> ContactEstimate:
    origin = trans[0].copy()
    shifted = trans - origin
    n = len(rot)
    check_samples(n, 3, spec.name)
    problem = _point_problem(spec.shape, rot, shifted, np.zeros(3))
    start = _polished_start(spec, rot, shifted, sigma)
    fit = _run(problem, start, loss, f_scale, sigma, newton=True)
    covariance, isotropic, sigma_used, source, bread, weight = _uncertainty(fit, sigma, spec.name)
    spread = Spread.of(bread, weight)
    weak: list[FloatArray] = []
    notes: list[str] = []
    needed = np.rad2deg(np.sqrt(MIN_DIRECTION_SPREAD))
    for value, vector in zip(spread.values, spread.vectors.T, strict=True):
        if value < MIN_DIRECTION_SPREAD:
            direction = canonical_sign(vector)
            weak.append(direction)
            notes.append(
                f"the contact normal on the {spec.shape.type} tilted by only "
                f"{np.rad2deg(np.sqrt(value)):.2g} deg (rms) towards world direction "
                f"{fmt_vec(direction)}; the contact position along it is undetermined (roll or "
                f"tilt the link further, at least {needed:.2g} deg rms)"
            )
    geometry_covariance = _geometry_covariance(
        spec, fit, bread,
        lambda shape: _point_problem(shape, rot, shifted, np.zeros(3)).evaluate(fit.theta)[0],
    )
    # a rolling contact wanders over the surface: report the surface point nearest its mean
    link_point = shape_distance(spec.shape, _mean_nearest(spec.shape, rot, shifted, fit)[None, :])[2][0]
    return contact_estimate(
        spec,
        samples_used=n,
        parameter_names=("x", "y", "z"),
        covariance=covariance,
        isotropic=isotropic,
        spread=spread,
        weak=weak,
        notes=notes,
        identified=(
            f"the contact normal turned by {np.rad2deg(np.sqrt(spread.values[0])):.2g} deg rms in "
            f"its least explored direction (needs {needed:.2g} deg)"
        ),
        rms_residual=float(np.sqrt(np.mean(fit.residuals**2))),
        sigma=sigma_used,
        sigma_source=source,
        position=fit.theta + origin,
        link_point=link_point,
        downweighted=int(np.sum(fit.weights < DOWNWEIGHT_LIMIT)),
        converged=fit.converged,
        iterations=fit.iterations,
        message="" if fit.converged else fit.message,
        geometry_covariance=geometry_covariance,
    )


# ----------------------------------------------------------------------------------------------
# Solid shape against an environment plane


def _plane_problem(
    shape: Shape,
    rot: FloatArray,
    shifted: FloatArray,
    normal: FloatArray,
    axes: tuple[FloatArray, FloatArray],
    pivot: FloatArray,
) -> _Problem:
    """Parameters (tilt_1, tilt_2, offset): normal unit(n0 + a e1 + b e2), plane through pivot."""

    def evaluate(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        raw = normal + theta[0] * axes[0] + theta[1] * axes[1]
        length = float(np.linalg.norm(raw))
        current = raw / length
        support = transform_points_batch(
            rot, shifted, support_points(shape, np.einsum("nji,j->ni", rot, current))
        )
        rel = support - pivot
        jac = np.empty((len(rot), 3))
        for k in range(2):
            tangent = (axes[k] - current * (current @ axes[k])) / length
            jac[:, k] = rel @ tangent
        jac[:, 2] = -1.0
        return rel @ current - theta[2], jac

    return _Problem(evaluate, 3)


def _fit_plane(points: FloatArray, inside: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Unit normal (pointing to ``inside`` points) and centroid of a plane fitted to ``points``."""
    centroid = points.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov((points - centroid).T))
    normal = vectors[:, 0]
    if float(np.mean((inside - points) @ normal)) < 0:
        normal = -normal
    return normal, centroid


def _plane_start(shape: Shape, rot: FloatArray, shifted: FloatArray) -> FloatArray:
    """Plane normal from alternating support-point plane fits, over several starting normals."""
    centres = transform_points(rot, shifted, shape_centre(shape))
    candidates = [np.eye(3)[k] * s for k in range(3) for s in (1.0, -1.0)]
    if len(centres) >= 3:
        candidates.append(_fit_plane(centres, centres + 1.0)[0])
    best: tuple[float, FloatArray] | None = None
    for candidate in candidates:
        normal = candidate
        for _ in range(6):
            support = transform_points_batch(
                rot, shifted, support_points(shape, np.einsum("nji,j->ni", rot, normal))
            )
            normal, centroid = _fit_plane(support, centres)
        cost = float(np.sum(((support - centroid) @ normal) ** 2))
        if best is None or cost < best[0]:
            best = (cost, normal)
    assert best is not None
    return best[1]


def _solve_plane(
    spec: ContactSpec,
    rot: FloatArray,
    trans: FloatArray,
    sigma: float | None,
    loss: Loss,
    f_scale: float | None,
) -> ContactEstimate:
    origin = trans[0].copy()
    shifted = trans - origin
    n = len(rot)
    check_samples(n, 3, spec.name)
    shape = spec.shape
    normal = _plane_start(shape, rot, shifted)
    axes = perpendicular_basis(normal, canonical=True)
    support = transform_points_batch(rot, shifted, support_points(shape, np.einsum("nji,j->ni", rot, normal)))
    pivot = support.mean(axis=0)
    fit = _run(_plane_problem(shape, rot, shifted, normal, axes, pivot), np.zeros(3), loss, f_scale, sigma)
    # re-centre the parameters at the optimum so the covariance is about the reported plane:
    # new normal, pivot at the mean support point projected onto the fitted plane
    raw = normal + fit.theta[0] * axes[0] + fit.theta[1] * axes[1]
    normal = raw / np.linalg.norm(raw)
    on_plane = pivot + fit.theta[2] * normal
    support = transform_points_batch(rot, shifted, support_points(shape, np.einsum("nji,j->ni", rot, normal)))
    mean_support = support.mean(axis=0)
    pivot_plane = mean_support - normal * float(normal @ (mean_support - on_plane))
    in_plane = support - mean_support
    in_plane = normal_offset(in_plane, normal)
    values, vectors = np.linalg.eigh(in_plane.T @ in_plane / n)
    axis_1 = canonical_sign(vectors[:, 2])
    axes = (axis_1, np.cross(normal, axis_1))
    problem = _plane_problem(shape, rot, shifted, normal, axes, pivot_plane)
    residuals, jacobian = problem.evaluate(np.zeros(3))
    final = _recentred(fit, residuals, jacobian, loss)
    covariance, isotropic, sigma_used, source, bread, weight = _uncertainty(final, sigma, spec.name)
    spread = Spread.of(bread, weight)
    extents = np.sqrt(np.clip(values[1:], 0.0, None))[::-1]
    needed = spread_needed(white_scatter(residuals.reshape(n, -1)))
    weak, notes = plane_tilt_weak(
        extents,
        axes,
        needed,
        lambda extent, axis: (
            f"the contact points on the {shape.type} spread only {extent * 1e3:.3g} mm (rms) "
            f"along world direction {fmt_vec(axis)}; the plane's tilt towards it is "
            f"undetermined (roll the {shape.type} over at least {needed * 1e3:.3g} mm)"
        ),
    )
    world_pivot = pivot_plane + origin
    return contact_estimate(
        spec,
        samples_used=n,
        parameter_names=PLANE_PARAMETERS,
        covariance=covariance,
        isotropic=isotropic,
        spread=spread,
        weak=weak,
        notes=notes,
        identified=(
            f"the contact points spread {extents[1] * 1e3:.3g} mm (rms) in their narrowest "
            f"in-plane direction (needs {needed * 1e3:.3g} mm)"
        ),
        rms_residual=float(np.sqrt(np.mean(residuals**2))),
        sigma=sigma_used,
        sigma_source=source,
        plane=(normal, float(normal @ world_pivot)),
        downweighted=int(np.sum(final.weights < DOWNWEIGHT_LIMIT)),
        converged=fit.converged,
        iterations=fit.iterations,
        message=_with_fit_message(plane_parameter_note(axes[0], axes[1], world_pivot), fit),
        geometry_covariance=_geometry_covariance(
            spec, final, bread,
            lambda moved: _plane_problem(moved, rot, shifted, normal, axes, pivot_plane).evaluate(
                np.zeros(3)
            )[0],
        ),
        spread_needed=needed,
    )


# ----------------------------------------------------------------------------------------------
# Edge against an environment line


def _line_problem(
    edge_point: FloatArray,
    edge_dir: FloatArray,
    direction: FloatArray,
    axes: tuple[FloatArray, FloatArray],
    pivot: FloatArray,
) -> _Problem:
    """Parameters (tilt_1, tilt_2, shift_1, shift_2); residual: distance between the lines."""

    def evaluate(theta: FloatArray) -> tuple[FloatArray, FloatArray]:
        raw = direction + theta[0] * axes[0] + theta[1] * axes[1]
        length = float(np.linalg.norm(raw))
        current = raw / length
        point = pivot + theta[2] * axes[0] + theta[3] * axes[1]
        common = np.cross(edge_dir, current)  # common normal of the two lines
        unit_c, norm_c = safe_unit(common)
        rel = edge_point - point
        distance = np.einsum("ni,ni->n", rel, unit_c)
        jac = np.empty((len(rel), 4))
        safe_norm = np.where(norm_c > EPS, norm_c, 1.0)
        for k in range(2):
            tangent = (axes[k] - current * (current @ axes[k])) / length
            d_common = np.cross(edge_dir, tangent)
            d_unit = (d_common - unit_c * np.einsum("ni,ni->n", unit_c, d_common)[:, None]) / safe_norm[
                :, None
            ]
            jac[:, k] = np.einsum("ni,ni->n", rel, d_unit)
            jac[:, 2 + k] = -(unit_c @ axes[k])
        return distance, jac

    return _Problem(evaluate, 4)


def _line_start(edge_point: FloatArray, edge_dir: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The line meeting all edge lines, from their Pluecker coordinates (linear, then projected).

    Lines (u, m) and (U_i, M_i) meet when ``U_i . m + u . M_i = 0``: linear and homogeneous in the
    unknown (u, m); the smallest right singular vector solves it, then ``u . m = 0`` is enforced.
    """
    moments = np.cross(edge_point, edge_dir)
    system = np.hstack([moments, edge_dir])
    _, _, vt = np.linalg.svd(system, full_matrices=False)
    # coplanar edges leave a larger null space whose smallest vector may be the plane's line at
    # infinity (u = 0); take the first of the smallest three with a real direction
    for candidate in vt[::-1][:3]:
        direction, moment = candidate[:3], candidate[3:]
        scale = float(np.linalg.norm(direction))
        if scale > 0.1:
            break
    else:
        raise SolverError(None, "the edges are all parallel: no line through them is determined")
    direction, moment = direction / scale, moment / scale
    moment = moment - direction * float(direction @ moment)
    return canonical_sign(direction), np.cross(direction, moment)


def _solve_edge_line(
    spec: ContactSpec,
    rot: FloatArray,
    trans: FloatArray,
    sigma: float | None,
    loss: Loss,
    f_scale: float | None,
) -> ContactEstimate:
    shape = spec.shape
    assert isinstance(shape, Edge)
    origin = trans[0].copy()
    n = len(rot)
    check_samples(n, 4, spec.name)
    edge_point = transform_points(rot, trans - origin, shape.point)
    edge_dir = rotate_vectors(rot, shape.direction)
    direction, point = _line_start(edge_point, edge_dir)
    axes = perpendicular_basis(direction, canonical=True)
    fit = _run(_line_problem(edge_point, edge_dir, direction, axes, point), np.zeros(4), loss, f_scale, sigma)
    raw = direction + fit.theta[0] * axes[0] + fit.theta[1] * axes[1]
    direction = canonical_sign(raw / np.linalg.norm(raw))
    point = point + fit.theta[2] * axes[0] + fit.theta[3] * axes[1]
    # contact points on the line: where the common normal meets it
    common = np.cross(edge_dir, direction)
    denom = np.einsum("ni,ni->n", common, common)
    rel = edge_point - point
    along = np.einsum("ni,ni->n", np.cross(rel, edge_dir), common) / np.where(denom > EPS, denom, 1.0)
    pivot = point + direction * float(along.mean())
    along = along - along.mean()
    reach = float(np.sqrt(np.mean(along**2)))
    axis_1 = perpendicular_basis(direction, canonical=True)[0]
    axes = (axis_1, np.cross(direction, axis_1))
    residuals, jacobian = _line_problem(edge_point, edge_dir, direction, axes, pivot).evaluate(np.zeros(4))
    final = _recentred(fit, residuals, jacobian, loss)
    covariance, isotropic, sigma_used, source, bread, weight = _uncertainty(final, sigma, spec.name)
    # tilts scaled by the reach of the contact along the line: every column is then a unit-like
    # normal component, so the spread threshold of point contacts applies
    scale = np.array([max(reach, EPS), max(reach, EPS), 1.0, 1.0])
    spread = Spread.of(bread / np.outer(scale, scale), weight)
    needed_mm = spread_needed(white_scatter(residuals.reshape(len(rot), -1)))
    weak: list[FloatArray] = []
    notes: list[str] = []
    if reach < needed_mm:
        weak = line_direction_weak()
        notes.append(
            f"the contact moved only {reach * 1e3:.3g} mm (rms) along the line; its direction is "
            f"undetermined (slide the edge at least {needed_mm * 1e3:.3g} mm along the line)"
        )
    for value, vector in zip(spread.values, spread.vectors.T, strict=True):
        if value < MIN_DIRECTION_SPREAD and not weak:
            weak.append(canonical_sign(vector))
            notes.append(
                f"the edge never turned out of one plane (spread {value:.2g}, needs "
                f"{MIN_DIRECTION_SPREAD:.2g}); every line in that plane fits (turn the edge about "
                f"the line as well as along it)"
            )
    def line_residuals(moved: Shape) -> FloatArray:
        """The re-centred problem's residuals with the edge ``moved`` (geometry term)."""
        assert isinstance(moved, Edge)
        return _line_problem(
            transform_points(rot, trans - origin, moved.point), rotate_vectors(rot, moved.direction),
            direction, axes, pivot,
        ).evaluate(np.zeros(4))[0]

    # the least constrained direction in the unscaled parameters (tilts in rad, shifts in m)
    weak_direction = canonical_sign(spread.vectors[:, 0] / scale)
    weak_direction /= np.linalg.norm(weak_direction)
    world_pivot = pivot + origin
    return contact_estimate(
        spec,
        samples_used=n,
        parameter_names=LINE_PARAMETERS,
        covariance=covariance,
        isotropic=isotropic,
        spread=spread,
        weak=weak,
        notes=notes,
        identified=(
            f"the contact moved {reach * 1e3:.3g} mm (rms) along the line and the edge turned "
            f"out of plane (spread {spread.values[0]:.2g})"
        ),
        rms_residual=float(np.sqrt(np.mean(residuals**2))),
        sigma=sigma_used,
        sigma_source=source,
        weak_direction=weak_direction,
        line=(world_pivot, direction),
        downweighted=int(np.sum(final.weights < DOWNWEIGHT_LIMIT)),
        converged=fit.converged,
        iterations=fit.iterations,
        message=_with_fit_message(line_parameter_note(axes[0], axes[1], world_pivot), fit),
        geometry_covariance=_geometry_covariance(spec, final, bread, line_residuals),
        spread_needed=needed_mm,
    )


# ----------------------------------------------------------------------------------------------
# Entry points


def is_nonlinear(spec: ContactSpec) -> bool:
    """True when ``spec``'s pair is solved by nonlinear least squares here."""
    return (spec.shape.type, spec.environment) in NONLINEAR_PAIRS


def solve_nonlinear(
    spec: ContactSpec,
    rotations: FloatArray,
    translations: FloatArray,
    *,
    sigma: float | None = None,
    loss: Loss = "linear",
    f_scale: float | None = None,
) -> ContactEstimate:
    """Estimate the environment feature of a curved/polyhedral contact (validated poses)."""
    if spec.environment == "point":
        return _solve_point(spec, rotations, translations, sigma, loss, f_scale)
    if spec.environment == "plane":
        return _solve_plane(spec, rotations, translations, sigma, loss, f_scale)
    if spec.shape.type == "edge" and spec.environment == "line":
        return _solve_edge_line(spec, rotations, translations, sigma, loss, f_scale)
    raise SolverError(None, f"{spec.shape.type} against {spec.environment} is not solved here")


def point_distances(shape: Shape, rot: FloatArray, trans: FloatArray, point: FloatArray) -> FloatArray:
    """Signed distance (m) of a world point to the shape, per link pose."""
    q = np.einsum("nji,nj->ni", rot, point - trans)
    if isinstance(shape, Edge | Face | Point):
        return primitive_point_distances(shape, q)
    return shape_distance(shape, q)[0]


def plane_distances(
    shape: Shape, rot: FloatArray, trans: FloatArray, normal: FloatArray, offset: float
) -> FloatArray:
    """Signed distance (m) of the shape to the plane ``normal . x = offset``, per link pose."""
    if isinstance(shape, Point):
        return transform_points(rot, trans, shape.point) @ normal - offset
    support = transform_points_batch(rot, trans, support_points(shape, np.einsum("nji,j->ni", rot, normal)))
    return support @ normal - offset


def line_distances(
    shape: Shape, rot: FloatArray, trans: FloatArray, point: FloatArray, direction: FloatArray
) -> FloatArray:
    """Distance (m) of the shape to the line through ``point`` along ``direction``, per pose
    (`lcest.residuals.line_distances`; a robot point or an edge only)."""
    if isinstance(shape, Point | Edge):
        return residual_line_distances(shape, rot, trans, point, direction)
    raise SolverError(None, f"{shape.type} against line is not supported")

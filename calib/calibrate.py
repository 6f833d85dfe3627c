"""The calibration driver: linear start, joint MAP refinement, hold what the data cannot see.

1. Each log's environment feature is solved with the nominal (ruler) geometry (the paper's start).
2. Shape parameters, environment features (and joint offsets) are refined jointly by scipy's
   trust-region reflective ``least_squares`` with the analytic Jacobian, bounds from the priors
   (``PRIOR_BOUND`` prior stds) and ``x_scale`` from the priors; where the affine unknowns (every
   environment point, the shape's offsets) can be solved in closed form inside it, over the
   nonlinear ones only (variable projection, :mod:`lcest.calib.varpro`), with the same optimum.
   Without a given sigma the noise is re-estimated from the residuals over a few warm-started
   passes (it sets the weight of the data against the priors).  With ``whiten`` (the default)
   every sample's residual is weighed by the inverse square root of its joint-noise covariance
   (:mod:`lcest.calib.whitening`), computed at the plain fit's geometry and recomputed before
   each of `WHITEN_PASSES` solves (not per evaluation): the maximum-likelihood fit under joint
   noise.
   Identifiability, covariance and the bias correction then all see the whitened problem.
3. The identifiability analysis (:mod:`lcest.calib.identifiability`) finds the directions the
   motion does not explore and the shared combinations the data do not determine.  The samples
   are then made blind to those directions and the problem re-solved, so references and priors
   alone set them: without a reference, an undetermined parameter stays at its prior (the
   nominal value) instead of being fitted to joint noise, which would otherwise pull it by
   centimetres (errors in the joint angles act like information there).
4. Errors-in-variables correction (:mod:`lcest.calib.bias`): joint noise enters the link poses
   nonlinearly, which moves the optimum itself along weakly explored directions by several std
   with many samples; the estimated second-order bias is subtracted (the blinding kept) and
   parameters biased by more than half a std are named.
5. Covariance: the sandwich (bread = weighted normal matrix incl. priors; meat = per-sample outer
   products of residual gradients plus the prior/reference information), as for estimate, plus
   the variance of the bias estimate itself.
6. Leave-one-log-out: each log re-estimated with geometry calibrated on the others.
7. Misfit check (:mod:`lcest.fit`, before leave-one-out): every log's residuals at the optimum are
   tested against the joint-noise model; a log that fails (a slip, another contact) is left out
   and the rest refitted while such logs are a minority (``excluded``).

Gauges are removed by construction (see :mod:`lcest.calib.params`): the position along an
infinite edge and within an infinite face are not parameters.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from lcest.calib.bias import eiv_bias
from lcest.calib.identifiability import (
    Confound,
    EnvironmentGap,
    Identifiability,
    analyse,
    at_rest,
    correlated_pairs,
    describe_slot,
)
from lcest.calib.params import (
    EnvironmentModel,
    Parameter,
    ShapeModel,
    environment_model,
    matches_free,
    shape_model,
)
from lcest.calib.problem import CalibrationProblem, ReferencePoint, Session
from lcest.calib.residuals import PAIRS, BlockPoses, block_residual, check_pair
from lcest.calib.start import nominal_environment
from lcest.calib.varpro import FTOL, GTOL, XTOL, blinding_projection, solve_separable
from lcest.calib.whitening import whitening_matrices
from numpy.typing import NDArray
from scipy.optimize import least_squares

from lcest.cluster import ordered_map
from lcest.errors import Setting, SolverError
from lcest.fit import CALIBRATE_ALPHA, FitCheck, series_check
from lcest.losses import Loss, curvature_weights, loss_weights
from lcest.nonlinear import F_SCALE_SIGMAS
from lcest.progress import advance
from lcest.shapes import ContactSpec

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

#: Bounds are the prior mean +- this many prior stds: "how far the ruler can be off", with room.
PRIOR_BOUND = 5.0
#: Sigma re-estimation stops when it changes by less than this fraction.
SIGMA_TOLERANCE = 0.1
SIGMA_PASSES = 4
#: A log whose leave-one-out prediction is further than this many combined std from its
#: calibrated feature is named in a warning.
LOO_DISAGREES = 3.0
#: ... and whose excess is at least this share of the largest one (`loo_disagreeing`).
LOO_WORST = 0.5
#: Default joint-offset prior (deg) when ``--joint-offsets`` is on.
JOINT_OFFSET_PRIOR_DEG = 0.5
#: Solves with recomputed whitening after the plain first one (`CalibrationOptions.whiten`).
#: Two: on the PUMA edge one pass gives the same Monte Carlo spread (within 1 %), but where the
#: plain fit lands far off (a box on a stage with joint offsets, tests/calib/
#: test_report_confounds.py) weights from there leave the identifiability analysis finding
#: three confounds where there is one; weights from the first whitened fit find it.
WHITEN_PASSES = 2


@dataclass(frozen=True)
class CalibrationOptions:
    """How to calibrate.  ``f_scale`` is the robust loss scale in metres, as for estimate (None:
    :data:`lcest.nonlinear.F_SCALE_SIGMAS` times each contact's sigma)."""

    free: tuple[str, ...] | None = None  # parameter names/groups; qualified "contact.name" too
    loss: Loss = "linear"
    f_scale: float | None = None
    sigma: float | None = None  # metres; overrides every contact's sigma
    joint_offsets: bool = False
    joint_offset_prior_deg: float = JOINT_OFFSET_PRIOR_DEG
    jacobian: Literal["analytic", "2-point"] = "analytic"
    # "separable": variable projection over the nonlinear unknowns where it applies
    # (calib.varpro), else the joint problem; "joint": always the joint problem.
    solver: Literal["separable", "joint"] = "separable"
    max_nfev: int = 200
    hold_undetermined: bool = True
    leave_one_out: bool = True
    explicit_free: tuple[str, ...] = ()  # names the user gave: undetermined -> quality gate
    correct_bias: bool = True  # remove the errors-in-variables bias of the optimum (calib.bias)
    # weigh each sample by its joint-noise covariance (calib.whitening): the efficient fit
    whiten: bool = True
    # test every log's residuals after the fit (lcest.fit) and refit without the logs that fail
    # while they are a minority (`_calibrate_checked`)
    check_fit: bool = True
    # the misfit test's failures do not fail the quality gate (calib.report.quality_gate)
    allow_misfit: bool = False
    # a dask.distributed scheduler address: the per-log linear starts and the leave-one-out
    # solves run on its workers (lcest.cluster); None runs them here
    dask: str | None = None


@dataclass(frozen=True)
class ParameterResult:
    """One shared parameter after calibration (offset from nominal, and its std)."""

    label: str
    contact: str | None
    name: str
    kind: str  # "length" (m) | "angle" (rad, tangent tilt)
    offset: float
    std: float  # inf when neither data nor prior determine it
    prior_std: float | None
    free: bool
    held: bool = False
    reason: str = ""
    bias: float = 0.0  # estimated errors-in-variables bias, removed from offset (same unit)
    note: str = ""  # plain words when the bias exceeded half a std


@dataclass(frozen=True)
class LogResult:
    """One contact in one log: its environment before and after, residuals, leave-one-out."""

    log: str
    contact: str
    environment: str
    samples: int
    before: FloatArray  # environment point (or plane [n, h] / line [q, m]) with nominal geometry
    after: FloatArray
    after_std: FloatArray
    rms_before: float  # metres
    rms_after: float
    downweighted: int
    reference: FloatArray | None = None
    loo: FloatArray | None = None  # environment from geometry calibrated on the other logs
    loo_rms: float | None = None
    fit: FitCheck | None = None  # misfit test of the residuals after the fit (lcest.fit)
    # distance (m) of ``loo`` from the log's feature solved the same way with the geometry
    # calibrated on every log, and its std (m) from both calibrations (`_loo_std`)
    loo_shift: float | None = None
    loo_std: float | None = None

    @property
    def loo_z(self) -> float | None:
        """``loo_shift`` in units of its std (None without a leave-one-out check)."""
        if self.loo_shift is None or self.loo_std is None:
            return None
        return self.loo_shift / self.loo_std if self.loo_std > 0 else math.inf


def loo_disagreeing(logs: Sequence[LogResult]) -> list[LogResult]:
    """The logs whose leave-one-out prediction disagrees with the others: beyond LOO_DISAGREES
    combined std, and among the worst (at least LOO_WORST of the largest excess of the same
    contact).  One inconsistent log also moves the geometry the others are predicted with, so
    they show a smaller excess; naming them too would blame the consistent logs."""
    out = []
    for item in logs:
        z = item.loo_z
        if z is None or not z > LOO_DISAGREES:
            continue
        worst = max((o.loo_z or 0.0) for o in logs if o.contact == item.contact)
        if z >= LOO_WORST * worst:
            out.append(item)
    return out


@dataclass(frozen=True)
class CalibrationResult:
    """Everything calibrate found; ``contacts`` are the refined specs, ready to write."""

    contacts: tuple[ContactSpec, ...]
    shapes: tuple[ShapeModel, ...]
    parameters: tuple[ParameterResult, ...]
    logs: tuple[LogResult, ...]
    identifiability: Identifiability
    confounds: tuple[Confound, ...]
    environment_gaps: tuple[EnvironmentGap, ...]
    correlations: tuple[tuple[str, str, float], ...]
    sigmas: Mapping[str, float]
    sigma_source: str  # "given" | "residuals"
    converged: bool
    status: int
    message: str
    nfev: int
    cost: float
    joint_offsets: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    undetermined_explicit: tuple[str, ...] = ()
    joint_noise: Mapping[str, float] = field(default_factory=dict)  # contact -> sigma_q, rad
    # logs left out of the fit because their residuals failed the misfit test (with that test's
    # result in ``fit``, from the fit that still included them); empty when none was
    excluded: tuple[LogResult, ...] = ()
    # contact -> noise std of the prismatic joints moving it, m (absent when none moves it)
    joint_noise_prismatic: Mapping[str, float] = field(default_factory=dict)
    # the full posterior covariance of the free parameters (shape, joint offsets and environment,
    # in the units of ``parameters``), labelled like `ParameterResult.label`: what the calibrated
    # geometry file's ``covariance:`` blocks are cut from (lcest.geometry_std)
    covariance_labels: tuple[str, ...] = ()
    covariance: FloatArray | None = None
    # logs left out because the robot did not move in them: log -> words (calib.identifiability)
    motionless: Mapping[str, str] = field(default_factory=dict)
    allow_misfit: bool = False  # CalibrationOptions.allow_misfit, for the quality gate

    def parameter(self, label: str) -> ParameterResult:
        return next(p for p in self.parameters if p.label == label)


@dataclass
class _Fit:
    theta: FloatArray
    status: int
    message: str
    nfev: int
    cost: float
    jac_columns: NDArray[np.int64]


def _free_for(
    spec: ContactSpec, free: tuple[str, ...] | None, contacts: set[str]
) -> tuple[str, ...] | None:
    """The ``--free`` names that apply to ``spec``: ``contact.name`` for it, or bare names."""
    if free is None:
        return None
    mine = []
    for name in free:
        head, _, rest = name.partition(".")
        if head in contacts:
            if head == spec.name:
                mine.append(rest or "all")
        else:
            mine.append(name)
    return tuple(mine)


def build_shapes(
    specs: Sequence[ContactSpec], free: tuple[str, ...] | None, source: str | None
) -> list[ShapeModel]:
    """Shape parametrisations of every contact, with ``--free`` applied."""
    names = {s.name for s in specs}
    return [shape_model(spec, _free_for(spec, free, names), source=source) for spec in specs]


#: Median of a chi distribution with k degrees of freedom: the median sample distance is this
#: times sigma when each of the k independent residual components is N(0, sigma^2).
_CHI_MEDIAN = {1: 0.6744897501960817, 2: 1.1774100225154747, 3: 1.5381722544550522}


def _sigma_of(
    problem: CalibrationProblem, theta: FloatArray, columns: int, *, robust: bool = False
) -> list[float]:
    """Per contact noise std from the residuals (per independent component).

    Plain: root mean square, corrected for the fitted parameters.  ``robust`` (with a robust
    loss): from the median sample distance, so outliers do not inflate it.
    """
    residuals = problem.whitened_block_residuals(theta)
    out = []
    for c, shape in enumerate(problem.shapes):
        total, count = 0.0, 0
        distances = []
        info = 1
        for b, r in zip(problem.blocks, residuals):
            if b.contact != c:
                continue
            env = problem.environments[(b.contact, b.session)]
            info = PAIRS[(shape.type, env.kind)][1]
            total += float(np.sum(r * r))
            count += r.shape[0] * info
            distances.append(np.linalg.norm(r, axis=1))
        if robust:
            median = float(np.median(np.concatenate(distances)))
            out.append(median / _CHI_MEDIAN[info] if median > 0 else 1e-9)
            continue
        dof = max(count - columns, 1)
        out.append(math.sqrt(total / dof) if total > 0 else 1e-9)
    return out


def _robust_scale(problem: CalibrationProblem, f_scale: float | None, contact: int) -> float:
    """The robust loss scale of one contact's samples in units of its sigma (the residuals are
    whitened by it); ``f_scale`` is in metres (None: F_SCALE_SIGMAS sigmas)."""
    if f_scale is None:
        return F_SCALE_SIGMAS
    return float(f_scale / problem.sigmas[contact])


def _scipy_loss(problem: CalibrationProblem, loss: Loss, f_scale: float | None) -> Callable[
        [FloatArray], FloatArray]:
    """``loss`` for least_squares with a scale per residual row: each contact's samples get
    :func:`_robust_scale`, references and priors (in their own std) F_SCALE_SIGMAS.

    ``rho_c(z) = c^2 rho(z / c^2)`` with ``z = f^2`` (least_squares then runs with f_scale 1)."""
    scale = np.full(problem.rows, F_SCALE_SIGMAS)
    for b in problem.blocks:
        scale[b.rows] = _robust_scale(problem, f_scale, b.contact)
    c2 = scale**2

    def rho(z: FloatArray) -> FloatArray:
        u = z / c2
        out = np.empty((3, z.size))
        if loss == "huber":
            inside = u <= 1.0
            root = np.sqrt(np.where(inside, 1.0, u))  # only used beyond the scale (u > 1)
            out[0] = np.where(inside, u, 2.0 * root - 1.0)
            out[1] = np.where(inside, 1.0, 1.0 / root)
            out[2] = np.where(inside, 0.0, -0.5 / root**3)
        else:
            out[0] = np.log1p(u)
            out[1] = 1.0 / (1.0 + u)
            out[2] = -1.0 / (1.0 + u) ** 2
        out[0] *= c2
        out[2] /= c2
        return out

    return rho


def _sample_weights(
    problem: CalibrationProblem, theta: FloatArray, options: CalibrationOptions
) -> list[FloatArray] | None:
    """Information weight of every sample per block under the robust loss (None: plain loss)."""
    if options.loss == "linear":
        return None
    out = []
    for b, r in zip(problem.blocks, problem.whitened_block_residuals(theta)):
        distance = np.linalg.norm(r, axis=1) / problem.sigmas[b.contact]
        out.append(curvature_weights(distance, options.loss,
                                      _robust_scale(problem, options.f_scale, b.contact)))
    return out


def _run(
    problem: CalibrationProblem,
    start: FloatArray,
    columns: NDArray[np.int64],
    options: CalibrationOptions,
) -> _Fit:
    """One trust-region solve over ``columns`` of theta, the rest held at ``start``."""
    base = start.copy()

    def theta_of(z: FloatArray) -> FloatArray:
        theta = base.copy()
        theta[columns] = z
        return theta

    evaluations = [0]

    def fun(z: FloatArray) -> FloatArray:
        evaluations[0] += 1
        advance("solver evaluations", evaluations[0])
        return problem.residuals(theta_of(z))

    def jac(z: FloatArray) -> FloatArray:
        return problem.jacobian(theta_of(z), columns)

    params = [problem.slots[i].parameter for i in columns]
    lower, upper = _bounds(problem, columns)
    scale = np.array([p.scale for p in params])
    z0 = np.clip(base[columns], lower + 1e-12 * scale, upper - 1e-12 * scale)
    if columns.size == 0:
        r = fun(z0)
        return _Fit(base, 1, "nothing to refine", 1, 0.5 * float(r @ r), columns)
    nfev = 0
    if options.solver == "separable" and options.jacobian == "analytic" and options.loss == "linear":
        reduced = solve_separable(problem, base, columns, lower, upper, scale, options.max_nfev)
        if reduced is not None and reduced.within_bounds:
            return _Fit(reduced.theta, reduced.status, reduced.message, reduced.nfev,
                        reduced.cost, columns)
        if reduced is not None:  # defensive: the inner solve keeps the affine parameters within
            # their bounds; were one outside, finish jointly from there, within them
            nfev = reduced.nfev
            base = reduced.theta.copy()
            z0 = np.clip(base[columns], lower + 1e-12 * scale, upper - 1e-12 * scale)
    fit = least_squares(
        fun,
        z0,
        jac=jac if options.jacobian == "analytic" else "2-point",
        bounds=(lower, upper),
        method="trf",
        x_scale=scale,
        loss=options.loss if options.loss == "linear" else _scipy_loss(problem, options.loss,
                                                                       options.f_scale),
        max_nfev=options.max_nfev,
        xtol=XTOL,
        ftol=FTOL,
        gtol=GTOL,
    )
    log.debug("least_squares over %d unknowns: %d evaluations, cost %.6g, %s", columns.size,
              fit.nfev, fit.cost, fit.message)
    return _Fit(theta_of(fit.x), int(fit.status), str(fit.message), nfev + int(fit.nfev),
                float(fit.cost), columns)


def _information(
    problem: CalibrationProblem, theta: FloatArray, columns: NDArray[np.int64], loss: Loss,
    f_scale: float | None,
) -> tuple[FloatArray, FloatArray, FloatArray, int]:
    """Bread (weighted normal matrix incl. priors and references, from the loss curvature), the
    samples' meat (per-sample outer products of residual gradients), the prior/reference
    information (their part of both) and the number of samples, over ``theta[columns]``.

    All in weighted units (the inverse square of the parameters' units)."""
    jac = problem.jacobian(theta, columns)
    residuals = problem.residuals(theta)
    p = columns.size
    bread = np.zeros((p, p))
    meat = np.zeros((p, p))
    samples = 0
    for b, rows in zip(problem.blocks, problem.block_jacobian_rows(jac)):
        r = residuals[b.rows].reshape(b.poses.count, b.components)
        distance = np.linalg.norm(r, axis=1)
        # M-estimator sandwich: bread from the loss curvature, meat from its gradient rho'.
        scale = _robust_scale(problem, f_scale, b.contact)
        curvature = curvature_weights(distance, loss, scale)
        weight = loss_weights(distance, loss, scale)
        flat = rows.reshape(-1, p) * np.repeat(np.sqrt(curvature), b.components)[:, None]
        bread += flat.T @ flat
        gradients = np.einsum("nk,nkp->np", r * weight[:, None], rows)
        meat += gradients.T @ gradients
        samples += b.poses.count
    extra = jac[problem.sample_rows :]
    prior = extra.T @ extra
    bread += prior
    return bread, meat, prior, samples


def _sandwich(
    problem: CalibrationProblem, theta: FloatArray, columns: NDArray[np.int64], loss: Loss,
    f_scale: float | None, bias_covariance: FloatArray | None = None,
) -> FloatArray:
    """Sandwich covariance of ``theta[columns]`` (units of the parameters).

    The samples' meat gets the small-sample factor ``samples / (samples - unknowns)`` (their
    gradients are taken at the fitted parameters); the priors and references are measurements
    with the stated std and enter as they are.  ``bias_covariance`` is the covariance of the
    errors-in-variables bias estimate subtracted from the fit (:mod:`lcest.calib.bias`): the
    correction is a random variable too, and its variance adds.
    """
    bread, meat, prior, samples = _information(problem, theta, columns, loss, f_scale)
    inverse = np.linalg.pinv(bread, rcond=1e-12, hermitian=True)
    correction = samples / max(samples - columns.size, 1)
    covariance = inverse @ (meat * correction + prior) @ inverse
    if bias_covariance is not None:
        covariance = covariance + bias_covariance
    return np.asarray(covariance, dtype=np.float64)


def _bounds(problem: CalibrationProblem, columns: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
    """Lower and upper bounds of ``theta[columns]``: the prior mean +- PRIOR_BOUND prior stds."""
    params = [problem.slots[i].parameter for i in columns]
    lower = np.array([-PRIOR_BOUND * p.prior_std if p.prior_std else -np.inf for p in params])
    return lower, -lower


def _correct_bias(
    problem: CalibrationProblem, fit: _Fit, columns: NDArray[np.int64], options: CalibrationOptions
) -> tuple[_Fit, FloatArray, FloatArray, dict[str, float], dict[str, float]]:
    """The fit moved by minus its errors-in-variables bias (clipped to the bounds), the bias over
    ``columns`` (zeros when it cannot be estimated), the covariance of that bias estimate (for
    :func:`_sandwich`) and the joint noise per contact: revolute joints' (rad), prismatic
    joints' (m).

    The blinding stays as it is, so the directions the motion does not explore keep their
    reference/prior values."""
    bread, _, _, _ = _information(problem, fit.theta, columns, options.loss, options.f_scale)
    # With a robust loss its weights rho' stay in the gradient, as in the fit.
    rho: list[FloatArray] | None = None
    if options.loss != "linear":
        rho = []
        for b, r in zip(problem.blocks, problem.whitened_block_residuals(fit.theta)):
            scaled = np.linalg.norm(r, axis=1) / problem.sigmas[b.contact]
            rho.append(loss_weights(scaled, options.loss,
                                     _robust_scale(problem, options.f_scale, b.contact)))
    estimate = eiv_bias(problem, fit.theta, columns, bread, loss_weights=rho)
    if estimate is None:
        return fit, np.zeros(columns.size), np.zeros((columns.size, columns.size)), {}, {}
    log.debug("errors-in-variables bias over %d unknowns; joint noise %s deg", columns.size,
              {c: round(math.degrees(s), 4) for c, s in estimate.joint_std.items()})
    lower, upper = _bounds(problem, columns)
    theta = fit.theta.copy()
    theta[columns] = np.clip(theta[columns] - estimate.bias, lower, upper)
    return (replace(fit, theta=theta), estimate.bias, estimate.covariance,
            dict(estimate.joint_std), dict(estimate.prismatic_std))


#: A parameter whose estimated bias exceeds this many std is named in words.  (No share of the
#: bias is added to the std: what is left after the correction is a bias of the second-order
#: formula, not a variance; the Monte Carlo in BENCHMARKS.md, Calibrate, measures it.  The bias
#: estimate's own variance is propagated instead, see :func:`_sandwich`.)
BIAS_NOTE = 0.5


def _bias_note(words: str, kind: str, bias: float, std: float) -> str:
    """Plain words for a parameter that joint noise biased by more than BIAS_NOTE std."""
    if not (std > 0.0 and abs(bias) > BIAS_NOTE * std):
        return ""
    amount = f"{abs(bias) * 1000:.1f} mm" if kind == "length" else f"{math.degrees(abs(bias)):.2f} deg"
    return (
        f"{words} is weakly determined: joint noise biased it by {amount} "
        f"({abs(bias) / std:.0f} sigma); corrected"
    )


def calibrate(
    specs: Sequence[ContactSpec],
    sessions: Sequence[Session],
    references: Sequence[ReferencePoint] = (),
    options: CalibrationOptions | None = None,
    *,
    source: str | None = None,
    joint_names: Sequence[str] = (),
    near_starts: Mapping[tuple[str, str], EnvironmentModel] | None = None,
) -> CalibrationResult:
    """Refine the shapes of ``specs`` and every log's environment jointly (see module docstring).

    ``sessions`` carry the link poses per contact (world frame); ``joint_names`` lists the joints
    whose encoder offsets are calibrated when ``options.joint_offsets`` is on (then every session
    needs its ``kinematics``).  ``near_starts``: per (log, contact), a feature close to its
    nominal-geometry start, which is then polished from there (leave-one-out passes the full
    run's starts).  Raises SolverError for an unsupported shape/environment pair or
    too few samples; non-convergence is reported in the result, not raised.
    """
    options = options or CalibrationOptions()
    if not sessions:
        raise SolverError(source, "calibrate needs at least one log")
    # A log at rest locates nothing and, left in, lets its contact point and the shape drift
    # (kilometres): it is left out and named, unless a reference point makes it informative.
    sessions, motionless = _without_motionless(specs, sessions, references, source)
    if options.check_fit:
        return replace(
            _calibrate_checked(specs, sessions, references, options, source, joint_names,
                               near_starts),
            motionless=motionless,
        )
    shapes = build_shapes(specs, options.free, source)
    for spec in specs:
        check_pair(spec.shape.type, spec.environment, spec.name, source)
    offsets: list[Parameter] = []
    if options.joint_offsets:
        if any(s.kinematics is None for s in sessions):
            raise SolverError(source, [Setting("joint_offsets"),
                                       " needs the robot kinematics of every log"])
        prior = math.radians(options.joint_offset_prior_deg)
        offsets = [Parameter(name, "angle", prior) for name in joint_names]
    # 1. the paper's start: each log solved with the nominal geometry (per log, on the dask
    # workers with options.dask)
    environments: dict[tuple[int, int], EnvironmentModel] = {}
    for spec in specs:
        for session in sessions:
            if spec.name not in session.poses:
                raise SolverError(session.log, f"no link poses for contact {spec.name}")
            poses = BlockPoses.from_poses(*session.poses[spec.name])
            if poses.count < 3:
                raise SolverError(session.log, f"contact {spec.name}: {poses.count} samples; need more")
    starts = ordered_map(_session_starts, sessions, options.dask, specs=specs, shapes=shapes,
                         near=near_starts or {})
    for j, found in enumerate(starts):
        if isinstance(found, _Failure):
            raise SolverError(found.path, found.message)
        for c, environment in enumerate(found):
            environments[(c, j)] = environment
    given = options.sigma
    sigmas = [given if given is not None else spec.sigma for spec in specs]
    sigma_source = "given" if all(s is not None for s in sigmas) else "residuals"
    start_problem = CalibrationProblem(
        shapes, sessions, environments, [1.0] * len(specs), (), offsets
    )
    theta0 = np.zeros(start_problem.size)
    # The first pass weighs by the plain rms of the nominal fit (inflated by the geometry error,
    # so a robust loss starts out nearly quadratic); later passes use the robust estimate.
    robust = options.loss != "linear"
    estimated = _sigma_of(start_problem, theta0, 0)
    current = [s if s is not None else e for s, e in zip(sigmas, estimated)]
    free_mask = _free_mask(start_problem, shapes)
    before = start_problem.block_residuals(theta0)

    columns = np.flatnonzero(free_mask)
    whitening: list[FloatArray] | None = None

    def make_problem(noise: list[float]) -> CalibrationProblem:
        made = CalibrationProblem(
            shapes, sessions, environments, noise, references, offsets, free_mask.tolist()
        )
        made.whiten(whitening)
        return made

    # 2. the joint MAP fit; the noise estimate (it weighs the data against the priors) settles
    # over a few warm-started passes.  Whitened: the weights from the plain fit's geometry, then
    # from each whitened fit's (the sigma re-estimated from the whitened residuals each time).
    problem = make_problem(current)
    fit = _run(problem, theta0, columns, options)
    for _ in range(WHITEN_PASSES if options.whiten else 0):
        whitening = whitening_matrices(problem, fit.theta)
        if whitening is None:
            break
        problem = make_problem(current)
        if sigma_source == "residuals":
            fresh = _sigma_of(problem, fit.theta, columns.size, robust=robust)
            current = [s if s is not None else f for s, f in zip(sigmas, fresh)]
            problem = make_problem(current)
        fit = _run(problem, fit.theta, columns, options)
    for _ in range(SIGMA_PASSES if sigma_source == "residuals" else 0):
        fresh = _sigma_of(problem, fit.theta, columns.size, robust=robust)
        updated = [s if s is not None else f for s, f in zip(sigmas, fresh)]
        change = max(abs(u / c - 1.0) for u, c in zip(updated, current))
        current = updated
        problem = make_problem(current)
        if change < SIGMA_TOLERANCE:
            break
        fit = _run(problem, fit.theta, columns, options)
    # 3. what the motion cannot see: blind the samples to it and re-solve, so references and
    # priors alone set it (held at the prior when there is no reference), twice to follow the
    # anchor of the blinding.
    ident = analyse(problem, fit.theta, columns, _sample_weights(problem, fit.theta, options))
    if options.hold_undetermined and ident.blind.shape[1]:
        projection = None
        if options.solver == "separable":  # blind directions within the affine unknowns
            projection = blinding_projection(problem, ident.blind, ident.columns, ident.scales)
        if projection is None:
            projection = ident.projection(problem.size)
        for _ in range(2):
            problem.blind(projection, fit.theta)
            fit = _run(problem, fit.theta, columns, options)
    held = list(ident.hold) if options.hold_undetermined else []
    final_ident = ident
    # Held means held: the blinding keeps each undetermined combination at the prior, yet the
    # parameter named for it could still move within the determined ones (by millimetres with one
    # log).  Moving along the undetermined combinations (shape change and the environment change
    # absorbing it) sets each held parameter to its prior (nominal) value; the data barely see it.
    fitted = columns
    if held:
        fit = replace(fit, theta=_at_prior(fit.theta, ident, held))
        fitted = np.array([c for c in columns if c not in held], dtype=np.int64)
    # the least-squares optimum, where the misfit test reads the residuals (the bias correction
    # below moves off it on purpose, which a log's residuals would show as a smooth part)
    optimum = fit.theta.copy()
    # 4. the errors-in-variables bias of the optimum (joint noise through nonlinear kinematics)
    bias = np.zeros(columns.size)
    bias_covariance = np.zeros((columns.size, columns.size))
    joint_noise: dict[str, float] = {}
    prismatic_noise: dict[str, float] = {}
    if options.correct_bias:
        fit, fitted_bias, fitted_covariance, joint_noise, prismatic_noise = _correct_bias(
            problem, fit, fitted, options
        )
        at = np.searchsorted(columns, fitted)
        bias[at] = fitted_bias
        bias_covariance[np.ix_(at, at)] = fitted_covariance
    covariance = _sandwich(problem, fit.theta, columns, options.loss, options.f_scale, bias_covariance)
    raw_std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
    std_of = dict(zip(columns.tolist(), raw_std))
    bias_of = dict(zip(columns.tolist(), bias))
    raw_std_of = dict(zip(columns.tolist(), raw_std))
    reasons = dict(zip(ident.hold, ident.confounds))
    params = []
    for slot in problem.slots:
        if slot.group == "environment":
            continue
        i = slot.index
        prior_std = slot.parameter.prior_std
        # The posterior std (data, references and priors): for a held parameter it is about
        # its prior std, less where the data pin the combination it belongs to.
        std = float(std_of[i]) if i in std_of else 0.0
        reason = ""
        if i in held:
            confound = reasons[i]
            reason = f"{confound.words}; {confound.recommendation}"
        b = float(bias_of.get(i, 0.0))
        note = _bias_note(describe_slot(problem, slot), slot.parameter.kind, b,
                          float(raw_std_of.get(i, 0.0)))
        params.append(
            ParameterResult(
                slot.label, slot.contact, slot.parameter.name, slot.parameter.kind,
                float(fit.theta[i]), std, prior_std, bool(free_mask[i]), i in held, reason,
                bias=b, note=note,
            )
        )
    labels = [problem.slots[int(i)].label for i in columns]
    correlations = tuple(correlated_pairs(covariance, labels))
    logs = _log_results(problem, fit.theta, before, std_of, references, options)
    logs = _with_fit(problem, optimum, logs)
    refined = tuple(
        replace(spec, shape=shape.shape_at(fit.theta[problem.shape_slices[c]]))
        for c, (spec, shape) in enumerate(zip(specs, shapes))
    )
    explicit = _explicit_undetermined(problem, held, options.explicit_free)
    joint_result = {
        problem.slots[i].parameter.name: (float(fit.theta[i]), float(std_of.get(i, math.inf)))
        for i in range(problem.offset_slice.start, problem.offset_slice.stop)
    }
    result = CalibrationResult(
        contacts=refined,
        shapes=tuple(shapes),
        parameters=tuple(params),
        logs=tuple(logs),
        identifiability=final_ident,
        confounds=ident.confounds,
        environment_gaps=final_ident.environment_gaps,
        correlations=correlations,
        sigmas={spec.name: float(s) for spec, s in zip(specs, current)},
        sigma_source=sigma_source,
        converged=fit.status > 0,
        status=fit.status,
        message=fit.message,
        nfev=fit.nfev,
        cost=fit.cost,
        joint_offsets=joint_result,
        undetermined_explicit=explicit,
        joint_noise=joint_noise,
        joint_noise_prismatic=prismatic_noise,
        covariance_labels=tuple(labels),
        covariance=covariance,
        motionless=motionless,
        allow_misfit=options.allow_misfit,
    )
    if options.leave_one_out and len(sessions) >= 2:
        result = replace(result, logs=tuple(_leave_one_out(
            specs, sessions, references, options, logs, source, joint_names, result)))
    return result


def _without_motionless(
    specs: Sequence[ContactSpec], sessions: Sequence[Session],
    references: Sequence[ReferencePoint], source: str | None,
) -> tuple[list[Session], dict[str, str]]:
    """The sessions in which the robot moved, and log -> words for those at rest (kept when a
    reference point makes them informative).  SolverError when no log moved."""
    with_reference = {r.log for r in references}
    links = {spec.name: spec.link for spec in specs}
    motionless: dict[str, str] = {}
    for session in sessions:
        if session.log not in with_reference:
            words = at_rest({c: p for c, p in session.poses.items() if c in links}, links)
            if words:
                motionless[session.log] = words
    if motionless and len(motionless) == len(sessions):
        raise SolverError(source, "no log moved the robot: " + "; ".join(
            f"{name}: {words}" for name, words in motionless.items())
            + "; log a sensing sweep while the contact holds")
    for name, words in motionless.items():
        log.info("%s: %s; left out of the calibration", name, words)  # the gate says it
    return [s for s in sessions if s.log not in motionless], motionless


def _at_prior(theta: FloatArray, ident: Identifiability, held: Sequence[int]) -> FloatArray:
    """``theta`` moved along the undetermined combinations until every held parameter is 0."""
    directions = np.column_stack([c.direction for c in ident.confounds if c.direction is not None])
    rows = [int(np.flatnonzero(ident.columns == i)[0]) for i in held]
    out = theta.copy()
    if directions.shape[1] == len(held):
        amounts = np.linalg.lstsq(directions[rows], theta[list(held)], rcond=None)[0]
        out[ident.columns] -= directions @ amounts
    out[list(held)] = 0.0
    return out


def _calibrate_checked(specs: Sequence[ContactSpec], sessions: Sequence[Session],
                       references: Sequence[ReferencePoint], options: CalibrationOptions,
                       source: str | None, joint_names: Sequence[str],
                       near_starts: Mapping[tuple[str, str], EnvironmentModel] | None = None,
                       ) -> CalibrationResult:
    """`calibrate`, then the misfit test (`lcest.fit`) on every log's residuals; while the logs
    that fail are fewer than half of all logs, the one that fails worst (largest statistic) is
    left out and the rest refitted.  The logs left out are in ``excluded``; failing logs that are
    not a minority stay in (the geometry or contact model, not one log, is then suspect: the
    caller's quality gate names them).  Leave-one-out runs once, on the final fit."""
    options = replace(options, check_fit=False)
    kept = list(sessions)
    excluded: list[LogResult] = []

    def run(chosen: Sequence[Session]) -> CalibrationResult:
        names = {s.log for s in chosen}
        return calibrate(specs, chosen, [r for r in references if r.log in names],
                         replace(options, leave_one_out=False), source=source,
                         joint_names=joint_names, near_starts=near_starts)

    result = run(kept)
    while True:
        failing = [item for item in result.logs if item.fit is not None and not item.fit.consistent]
        failing_logs = {item.log for item in failing}
        if not failing or 2 * (len(failing_logs) + len(excluded)) >= len(sessions):
            break
        worst = max(failing, key=lambda item: item.fit.statistic if item.fit else 0.0)
        log.info("%s: %s; calibrating without it", worst.log, worst.fit.verdict() if worst.fit else "")
        excluded.extend(item for item in failing if item.log == worst.log)
        kept = [s for s in kept if s.log != worst.log]
        result = run(kept)
    if options.leave_one_out and len(kept) >= 2:
        names = {s.log for s in kept}
        logs = _leave_one_out(specs, kept, [r for r in references if r.log in names], options,
                              list(result.logs), source, joint_names, result)
        result = replace(result, logs=tuple(logs))
    return replace(result, excluded=tuple(excluded))
@dataclass(frozen=True)
class _Failure:
    """A `SolverError` as a value, so it comes back from a worker process (LcestError's own
    constructor does not survive pickling)."""

    path: str | None
    message: str


def _session_starts(
    session: Session, specs: Sequence[ContactSpec], shapes: Sequence[ShapeModel],
    near: Mapping[tuple[str, str], EnvironmentModel],
) -> list[EnvironmentModel] | _Failure:
    """The paper's start of one log: each contact's environment with the nominal shape
    (polished from ``near[(log, contact)]`` where given: `nominal_environment`)."""
    out = []
    for spec, shape in zip(specs, shapes):
        poses = BlockPoses.from_poses(*session.poses[spec.name])
        try:
            out.append(nominal_environment(shape, spec.environment, poses, log=session.log,
                                           near=near.get((session.log, spec.name))))
        except SolverError as exc:
            return _Failure(exc.path, exc.message)
    return out


def _free_mask(problem: CalibrationProblem, shapes: Sequence[ShapeModel]) -> NDArray[np.bool_]:
    mask = np.ones(problem.size, dtype=bool)
    for shape, where in zip(shapes, problem.shape_slices):
        mask[where] = shape.free
    return mask


def _explicit_undetermined(
    problem: CalibrationProblem, held: list[int], explicit: tuple[str, ...]
) -> tuple[str, ...]:
    """Held parameters the user named explicitly with --free (they want them determined)."""
    out = []
    for i in held:
        slot = problem.slots[i]
        name = slot.parameter.name
        for want in explicit:
            bare = want.split(".", 1)[1] if want.startswith(f"{slot.contact}.") else want
            if matches_free(name, bare):
                out.append(slot.label)
                break
    return tuple(out)


def _env_vector(env: EnvironmentModel, y: FloatArray) -> FloatArray:
    point, direction, offset = env.value(y)
    if env.kind == "point":
        return point
    if env.kind == "plane":
        return np.concatenate([direction, [offset]])
    return np.concatenate([point, direction])


def _env_model(kind: str, vector: FloatArray) -> EnvironmentModel:
    """The environment model of a feature vector of `_env_vector` (a point; a plane's normal and
    offset; a line's point and direction)."""
    if kind == "point":
        return environment_model("point", vector[:3])
    if kind == "plane":
        return environment_model("plane", vector[:3] * vector[3], vector[:3], float(vector[3]))
    return environment_model("line", vector[:3], vector[3:])


def _rms(r: FloatArray) -> float:
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))


def _log_results(
    problem: CalibrationProblem,
    theta: FloatArray,
    before: list[FloatArray],
    std_of: Mapping[int, float],
    references: Sequence[ReferencePoint],
    options: CalibrationOptions,
) -> list[LogResult]:
    after = problem.block_residuals(theta)
    refs = {(r.log, r.contact): r.point for r in references}
    out = []
    for j, (b, r0, r1) in enumerate(zip(problem.blocks, before, after)):
        shape = problem.shapes[b.contact]
        session = problem.sessions[b.session]
        env = problem.environments[(b.contact, b.session)]
        distance = np.linalg.norm(problem.whitened(j, r1), axis=1) / problem.sigmas[b.contact]
        weights = loss_weights(distance, options.loss,
                                _robust_scale(problem, options.f_scale, b.contact))
        std = np.array([std_of.get(i, math.inf) for i in range(b.env_slice.start, b.env_slice.stop)])
        out.append(
            LogResult(
                log=session.log,
                contact=shape.contact,
                environment=env.kind,
                samples=b.poses.count,
                before=_env_vector(env, np.zeros(env.size)),
                after=_env_vector(env, theta[b.env_slice]),
                after_std=std,
                rms_before=_rms(r0),
                rms_after=_rms(r1),
                downweighted=int(np.count_nonzero(weights < 0.5)),
                reference=refs.get((session.log, shape.contact)),
            )
        )
    return out


def _loo_std(
    item: LogResult,
    predicted: FloatArray,
    baseline: FloatArray,
    spec: ContactSpec,
    sub: CalibrationResult,
    full: CalibrationResult,
    poses: BlockPoses,
    source: str | None,
    env: EnvironmentModel,
) -> float:
    """Std (m) of ``loo_shift``: the distance between a log's leave-one-out prediction and its
    feature ``baseline`` solved the same way with the geometry calibrated on every log.

    Both come from the same samples of the log through two geometries, the one calibrated
    without the log (``sub``) and the one with it (``full``), so only the geometries' difference
    moves it.  For efficient estimates ``Cov(theta_sub - theta_full) = Cov(theta_sub) -
    Cov(theta_full)`` (Hausman); carried to the distance by the feature's sensitivity to each
    shape parameter (the log's feature re-solved with that parameter moved by its std).  The
    log's own noise, ``sigma^2 (J^T J)^-1`` of its feature, is added as a floor (it is common to
    both and mostly cancels).  Infinite when a parameter's std is.  ``env``: the log's feature
    solved with the geometry calibrated without it (``predicted``), where the sensitivities start."""
    kind = item.environment
    nominal = shape_model(spec, source=source)
    labels = [p.label for p in sub.parameters if p.contact == spec.name and p.free]
    if not labels or sub.covariance is None or full.covariance is None:
        return math.inf
    sub_at = [sub.covariance_labels.index(label) for label in labels]
    full_at = [full.covariance_labels.index(label) for label in labels]
    difference = (sub.covariance[np.ix_(sub_at, sub_at)]
                  - full.covariance[np.ix_(full_at, full_at)])
    if not np.all(np.isfinite(difference)):
        return math.inf
    # direction of the distance: a point's move, a plane's normal (its offset), a line's move
    # across it
    step = np.asarray(predicted[:3] - baseline[:3], dtype=np.float64)
    if kind == "line":
        along = baseline[3:] / np.linalg.norm(baseline[3:])
        step = step - (step @ along) * along
    u = step / max(float(np.linalg.norm(step)), 1e-300)
    here = _env_vector(env, np.zeros(env.size))

    def along_distance(vector: FloatArray) -> float:
        if kind == "plane":  # signed offset change with the normals turned the same way
            sign = 1.0 if float(vector[:3] @ here[:3]) >= 0 else -1.0
            return float(sign * vector[3] - here[3])
        return float(u @ (vector[:3] - here[:3]))

    sensitivity = np.zeros(len(labels))
    for k, label in enumerate(labels):
        scale = math.sqrt(max(float(sub.covariance[sub_at[k], sub_at[k]]), 0.0))
        if scale == 0.0:
            continue
        x = np.zeros(nominal.size)
        x[nominal.names.index(sub.parameter(label).name)] = scale
        moved = shape_model(replace(spec, shape=nominal.shape_at(x)), source=source)
        shifted = nominal_environment(moved, spec.environment, poses, log=item.log, near=env)
        sensitivity[k] = along_distance(_env_vector(shifted, np.zeros(shifted.size))) / scale
    geometry = max(float(sensitivity @ difference @ sensitivity), 0.0)
    res = block_residual(nominal, np.zeros(nominal.size), env, np.zeros(env.size), poses,
                         jacobian=True)
    assert res.d_env is not None
    jac = res.d_env.reshape(-1, env.size)
    sigma2 = float(np.sum(res.residuals**2)) / max(jac.shape[0] - env.size, 1)
    noise = sigma2 * np.linalg.pinv(jac.T @ jac)
    if kind == "point":
        own = float(u @ noise @ u)
    elif kind == "plane":
        own = float(noise[0, 0])
    else:
        own = 0.5 * float(noise[0, 0] + noise[1, 1])
    return math.sqrt(geometry + own)


def _with_fit(problem: CalibrationProblem, theta: FloatArray, logs: list[LogResult]) -> list[LogResult]:
    """``logs`` (in block order) with the misfit test (`lcest.fit`, at `CALIBRATE_ALPHA`) of
    each block's residuals at ``theta`` (time order; the session's times say where a jump is)."""
    out = []
    for b, residuals, item in zip(problem.blocks, problem.block_residuals(theta), logs):
        times = problem.sessions[b.session].times_s
        usable = times is not None and len(times) == len(residuals)
        check = series_check(residuals, times if usable else None, alpha=CALIBRATE_ALPHA)
        out.append(replace(item, fit=check))
    return out


def _calibrate_without(
    j: int,
    specs: Sequence[ContactSpec],
    sessions: Sequence[Session],
    references: Sequence[ReferencePoint],
    options: CalibrationOptions,
    source: str | None,
    joint_names: Sequence[str],
    near_starts: Mapping[tuple[str, str], EnvironmentModel],
) -> CalibrationResult | _Failure:
    """Leave-one-out task: the calibration on every log but the ``j``-th."""
    others = [s for k, s in enumerate(sessions) if k != j]
    refs = [r for r in references if r.log != sessions[j].log]
    try:
        return calibrate(specs, others, refs, options, source=source, joint_names=joint_names,
                         near_starts=near_starts)
    except SolverError as exc:
        return _Failure(exc.path, exc.message)


def _leave_one_out(
    specs: Sequence[ContactSpec],
    sessions: Sequence[Session],
    references: Sequence[ReferencePoint],
    options: CalibrationOptions,
    logs: list[LogResult],
    source: str | None,
    joint_names: Sequence[str],
    full: CalibrationResult | None = None,
) -> list[LogResult]:
    """Each log's environment re-estimated with geometry calibrated on the other logs.

    With the calibration on every log (``full``) each prediction is also compared with the log's
    feature solved the same way with that geometry (``loo_shift``, ``loo_std``: `_loo_std`), so
    that a log the others disagree with is named."""

    sub_options = replace(options, leave_one_out=False, explicit_free=(), dask=None)
    out = list(logs)
    # the other logs' starts are the full run's (same logs, same nominal geometry): a box's or a
    # mesh's is a search over candidate starts, redone only as a polish from there
    searched = {spec.name for spec in specs if spec.shape.type in ("box", "mesh")}
    near_starts = {(item.log, item.contact): _env_model(item.environment, item.before)
                   for item in logs if item.contact in searched}
    solves = ordered_map(
        _calibrate_without, range(len(sessions)), options.dask, specs=specs, sessions=sessions,
        references=references, options=sub_options, source=source, joint_names=joint_names,
        near_starts=near_starts,
    )
    for session, sub in zip(sessions, solves):
        if isinstance(sub, _Failure):
            log.info("leave-one-out without %s failed: %s", session.log,
                     SolverError(sub.path, sub.message))
            continue
        for c, spec in enumerate(sub.contacts):
            nominal = shape_model(spec, source=source)
            if sub.joint_offsets and session.kinematics is not None:
                values = np.array([v for v, _ in sub.joint_offsets.values()])
                poses = BlockPoses.from_poses(*session.kinematics.poses(spec.link, values))
            else:
                poses = BlockPoses.from_poses(*session.poses[spec.name])
            index = next(
                k for k, item in enumerate(out) if item.log == session.log and item.contact == specs[c].name
            )
            # polished from the log's feature with the geometry calibrated on every log: the two
            # geometries differ by about their std
            env = nominal_environment(nominal, spec.environment, poses, log=session.log,
                                      near=_env_model(spec.environment, out[index].after))
            r = block_residual(
                nominal, np.zeros(nominal.size), env, np.zeros(env.size), poses, jacobian=False
            ).residuals
            predicted = _env_vector(env, np.zeros(env.size))
            out[index] = replace(out[index], loo=predicted, loo_rms=_rms(r))
            mine = [s for s in (full.contacts if full else ()) if s.name == spec.name]
            if full is not None and mine:
                from lcest.calib.report import feature_change

                # the same solve with the calibrated geometry: both without the joint-noise
                # bias correction, so only the geometries differ
                with_all = nominal_environment(shape_model(mine[0], source=source),
                                               spec.environment, poses, log=session.log, near=env)
                baseline = _env_vector(with_all, np.zeros(with_all.size))
                shift = feature_change(spec.environment, baseline, predicted)
                out[index] = replace(
                    out[index], loo_shift=abs(shift.distance),
                    loo_std=_loo_std(out[index], predicted, baseline, spec, sub, full, poses,
                                     source, env),
                )
    return out

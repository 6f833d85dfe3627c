"""Joint noise through the kinematics: the arithmetic both errors-in-variables corrections share.

``lcest estimate`` (`lcest.eiv`: the closed-form environment point) and ``lcest calibrate``
(`lcest.calib.bias`: the whole parameter vector) estimate the same second-order bias of a least
squares solution whose samples' link poses are evaluated at noisy joint values:

    E[g(theta_0)] = 1/2 * sum_k sigma_k^2 d^2 g / d q_k^2,      bias = -H^-1 E[g],

with ``g`` the gradient of the sample part of the objective and ``H`` its normal matrix.  Both
shift each joint that moves the contact link by ``+-JOINT_STEP`` in every sample at once
(`lcest.motion`), read the joint's kind from the shifted poses (`turns_link`), take central
second differences of the gradient (the curvature) and first differences of the residuals (the
sensitivity, `second_difference`), and fit one noise variance per joint kind to residual scatter
(`joint_noise_fit`), and take the final step ``-H^-1 E[g]`` with the bias's covariance from the
variances' (`bias_step`).  What the gradient is, where the scatter comes from (estimate: successive
differences, as its fixed geometry leaves a misfit; calibrate: the residuals themselves) and how
``H`` is formed stay with each caller.

Units: ``sigma_q`` in rad (revolute) and m (prismatic).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lcest import units

FloatArray = NDArray[np.float64]

#: Joint step (rad or m) of the second differences: the gradient is smooth on the scale of the
#: link geometry, so the truncation error (~h^2 relative) is negligible while the difference of
#: gradients stays far above float64 rounding.
JOINT_STEP = 1e-3
#: Samples beyond this many predicted stds are left out of the joint-noise estimate (a Gaussian
#: sample is beyond it 6e-5 of the time), so a few joint jumps do not inflate it.
NOISE_INLIER = 4.0
NOISE_PASSES = 8
#: Median of a chi-square with one degree of freedom (the start of the inlier iteration).
CHI2_1_MEDIAN = 0.45493642311957283
#: A shifted joint whose shift turns the link by less than this fraction of the step is prismatic
#: (a revolute joint turns it by the step itself, a prismatic one not at all).
_TURN_FRACTION = 0.1


def turns_link(plus: FloatArray, minus: FloatArray, step: float) -> bool:
    """Whether a joint is angular, from the link rotations (n, 3, 3) with it shifted by +-``step``.

    A revolute (or continuous) joint turns the link by ``2 step`` between the two, which changes
    some rotation entry by about ``step`` or more; a prismatic joint turns nothing.
    """
    if len(plus) == 0:
        return False
    return bool(np.max(np.abs(plus - minus)) > _TURN_FRACTION * abs(step))


@dataclass(frozen=True)
class JointNoise:
    """Joint-noise variances per kind, fitted to residual scatter (`joint_noise_fit`).

    ``revolute`` rad^2 and ``prismatic`` m^2, None for a kind that does not move the contact link;
    ``covariance`` (2, 2) their estimate's sampling covariance (rad^4, rad^2 m^2, m^4; rows and
    columns of a kind without joints are zero).  ``inside``: the samples within `NOISE_INLIER`
    predicted stds that the fit used.
    """

    revolute: float | None
    prismatic: float | None
    covariance: FloatArray
    inside: NDArray[np.bool_]

    @property
    def variances(self) -> FloatArray:
        """(revolute, prismatic) variances, zero for a kind without joints."""
        return np.array([self.revolute or 0.0, self.prismatic or 0.0])

    def predicted(self, sensitivity: FloatArray) -> FloatArray:
        """Expected per-sample scatter from (n, 2) per-kind sensitivities."""
        return np.asarray(sensitivity @ self.variances, dtype=np.float64)

    def words(self) -> str:
        """``0.020 deg`` / ``0.020 mm`` / ``0.020 deg, 0.020 mm``: the stds per kind."""
        parts = []
        if self.revolute is not None:
            parts.append(units.deg(float(np.rad2deg(np.sqrt(self.revolute))), significant=True))
        if self.prismatic is not None:
            parts.append(units.mm(float(np.sqrt(self.prismatic)), significant=True))
        return ", ".join(parts) or "none"


def joint_noise_fit(
    scatter: FloatArray, sensitivity: FloatArray, *, components: int = 1, fitted: int = 0
) -> JointNoise:
    """Joint-noise variances per kind from per-sample scatter ``|r_i|^2`` (m^2) and per-kind
    sensitivities ``sensitivity[i] = (sum_revolute |d r_i / d q_k|^2, sum_prismatic ...)`` (n, 2),
    so that ``E|r_i|^2 = sigma_revolute^2 s_i,rev + sigma_prismatic^2 s_i,pri``.

    Non-negative weighted least squares (scipy.optimize.nnls) of the scatter on the sensitivities,
    weighted by the inverse predicted scatter (with one kind this is the ratio of sums), over the
    samples within `NOISE_INLIER` predicted stds, iterated from a common-variance median start
    (an over-estimate for more than one component, so the first cut is loose).  A kind whose
    sensitivity is zero in every sample is not fitted (None).  ``components`` independent residual
    components per sample and ``fitted`` parameters correct the degrees of freedom; the
    covariance is the heteroscedasticity-robust one of the weighted fit.
    """
    scatter = np.asarray(scatter, dtype=np.float64)
    sensitivity = np.asarray(sensitivity, dtype=np.float64).reshape(len(scatter), 2)
    kinds = [k for k in range(2) if np.any(sensitivity[:, k] > 0.0)]

    def result(variances: FloatArray, covariance: FloatArray, inside: NDArray[np.bool_]) -> JointNoise:
        full = np.zeros(2)
        full[kinds] = variances
        cov = np.zeros((2, 2))
        cov[np.ix_(kinds, kinds)] = covariance
        return JointNoise(
            revolute=float(full[0]) if 0 in kinds else None,
            prismatic=float(full[1]) if 1 in kinds else None,
            covariance=cov,
            inside=inside,
        )

    nothing = np.zeros(len(scatter), dtype=bool)
    if not kinds:
        return result(np.zeros(0), np.zeros((0, 0)), nothing)
    X = sensitivity[:, kinds]
    total = X.sum(axis=1)
    usable = total > 0.0
    variance = np.full(len(kinds), float(np.median(scatter[usable] / total[usable])) / CHI2_1_MEDIAN)
    inside = usable
    weighted = np.zeros((0, len(kinds)))
    error = np.zeros(0)
    for _ in range(NOISE_PASSES):
        predicted = X @ variance
        inside = usable & (predicted > 0.0) & (scatter <= NOISE_INLIER**2 * predicted)
        count = int(np.count_nonzero(inside)) * components
        if count <= fitted:
            return result(np.zeros(len(kinds)), np.zeros((len(kinds), len(kinds))), nothing)
        root = 1.0 / np.sqrt(predicted[inside])
        weighted = X[inside] * root[:, None]
        target = scatter[inside] * root
        if len(kinds) == 1:  # closed form, non-negative already (and no scipy import: ~0.35 s)
            fresh = np.array([float(weighted[:, 0] @ target) / float(weighted[:, 0] @ weighted[:, 0])])
        else:
            from scipy.optimize import nnls

            scale = np.linalg.norm(weighted, axis=0)
            scale[scale == 0.0] = 1.0
            solution, _ = nnls(weighted / scale, target)
            fresh = solution / scale
        error = target - weighted @ fresh
        fresh = fresh * count / (count - fitted)
        converged = bool(np.all(np.abs(fresh - variance) <= 1e-9 * np.max(np.abs(variance))))
        variance = fresh
        if converged:
            break
    # sandwich covariance of the weighted fit, over the kinds left positive (a zero is a bound)
    free = variance > 0.0
    covariance = np.zeros((len(kinds), len(kinds)))
    if np.any(free):
        A = weighted[:, free]
        bread = np.linalg.pinv(A.T @ A)
        meat = (A * (error * error)[:, None]).T @ A
        covariance[np.ix_(free, free)] = bread @ meat @ bread
    return result(variance, covariance, inside)


def second_difference(
    g0: FloatArray, g_plus: FloatArray, g_minus: FloatArray, r_plus: FloatArray,
    r_minus: FloatArray, step: float,
) -> tuple[FloatArray, FloatArray]:
    """One joint's central differences at ``+-step``: the gradient's curvature
    ``(g+ + g- - 2 g0) / step^2`` (shape of ``g0``) and the per-sample sensitivity
    ``|d r / d q|^2`` (n,) from the residuals (n, c) at the two shifts."""
    slope = (r_plus - r_minus) / (2.0 * step)
    return (g_plus + g_minus - 2.0 * g0) / step**2, np.einsum("nc,nc->n", slope, slope)


def bias_step(
    inverse: ArrayLike, curvature: ArrayLike, noise: JointNoise
) -> tuple[FloatArray, FloatArray]:
    """The final step of the bias, ``bias = -H^-1 E[g]`` with ``E[g] = 1/2 sum_kind sigma_kind^2
    curvature_kind``, and the bias's covariance from the variances' sampling covariance.

    ``inverse`` (p, p) the (pseudo-)inverse of the normal matrix ``H``; ``curvature`` (2, p) per
    joint kind (revolute, prismatic) the curvature of the gradient summed over the samples
    (`second_difference`, summed over the kind's joints and the samples); ``noise`` the fitted
    variances.  The bias is linear in the variances, so ``noise.covariance`` carries over to it:
    returns ``(bias (p,), covariance (p, p))``.
    """
    per_kind = -0.5 * np.asarray(inverse, dtype=np.float64) @ np.asarray(curvature, dtype=np.float64).T
    bias = np.asarray(per_kind @ noise.variances, dtype=np.float64)
    covariance = np.asarray(per_kind @ noise.covariance @ per_kind.T, dtype=np.float64)
    return bias, covariance

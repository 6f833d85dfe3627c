"""Second-order errors-in-variables bias of the calibration's MAP estimate, and its estimate.

The joint angles, not the distances, carry the noise: each sample's link pose is evaluated at
``q_i + eps_i`` with ``eps_i ~ N(0, sigma_q^2 I)`` on every joint that moves the contact link.
The residuals are nonlinear in the joint values, so the expected gradient of the sample part of
the objective at the true parameters is not zero:

    E[g(theta_0)] = sigma_q^2 / 2 * sum_k d^2 g / d q_k^2,      g = J_s^T r_s  (sample rows),

and the optimum moves by ``b = -H^-1 E[g]`` with ``H`` the (blinded) normal matrix including the
priors and references.  ``b`` grows with ``sigma_q^2`` while the std shrinks with
``sigma_q / sqrt(N)``, so with many samples a weakly explored direction (an edge offset within the
motion plane traded against its tilt) ends several std off.  The second derivatives are taken at
the estimate by central second differences in each moving joint, shifting that joint in every
sample at once; ``sigma_q`` comes from the residuals themselves,

    E|r_i|^2 = sigma_q^2 * sum_k |d r_i / d q_k|^2,

corrected for the fitted parameters.  This attributes all residual scatter to the joints, with
the same std on every joint (encoders of one kind).

The bias estimate is itself a random variable, and its variance is reported with it
(``BiasEstimate.covariance``) for the covariance of the corrected estimate.  Its dominant part is
the sampling error of ``sigma_q^2`` (``b`` is proportional to it): relative variance
``sum_i (|r_i|^2 - sigma_q^2 s_i^2)^2 / (sum_i |r_i|^2)^2`` over the inlier samples (``2 / (n k)``
for Gaussian residuals with ``k`` equal components; measured heteroscedastic).  The other parts
are smaller by orders of magnitude and left out: the curvature sum is evaluated at noisy
configurations (a relative error ``O(sigma_q)`` per sample that averages out over the samples),
and the correction's dependence on the estimate it is evaluated at (relative ``O(error / link
size)``).  Monte Carlo (BENCHMARKS.md, Calibrate): the corrected estimate's spread is within 2 %
of the uncorrected one's.

Units: ``sigma_q`` in rad (m for a prismatic joint); the bias in the units of each parameter.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from lcest.calib.problem import CalibrationProblem, JointMotion, Session
from lcest.calib.residuals import PAIRS
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Joint step (rad) of the second differences: the gradient's curvature in the joint values is
#: smooth on the scale of the link geometry, so 1e-3 rad keeps the truncation error (~h^2
#: relative) negligible while the difference of gradients stays far above float64 rounding.
JOINT_STEP = 1e-3
#: Samples beyond this many predicted stds are left out of the joint-noise estimate (a Gaussian
#: sample is beyond it 6e-5 of the time).
NOISE_INLIER = 4.0
#: Passes of the inlier / mean iteration of the joint-noise estimate.
NOISE_PASSES = 8
#: Median of a chi-square with one degree of freedom: the start of the joint-noise estimate
#: (an overestimate for more components, so the first inlier cut is loose).
CHI2_1_MEDIAN = 0.45493642311957283


@dataclass(frozen=True)
class BiasEstimate:
    """The estimated bias over the solved columns and the joint noise it was computed with."""

    bias: FloatArray  # (columns,) parameter units; the estimate minus this is unbiased
    joint_std: Mapping[str, float]  # contact -> sigma_q, rad
    joints: tuple[str, ...]  # the joints shifted
    covariance: FloatArray  # (columns, columns) of ``bias`` itself (sampling error of sigma_q^2)


class _ShiftedKinematics:
    """Joint-offset kinematics of a log whose joint ``joint`` reads ``step`` more in every sample."""

    def __init__(self, motion: JointMotion, names: tuple[str, ...], joint: str, step: float) -> None:
        self._motion = motion
        self._names = names
        self._joint = joint
        self._step = step

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    def poses(self, link: str, offsets: FloatArray) -> tuple[FloatArray, FloatArray]:
        shifts = {name: float(v) for name, v in zip(self._names, np.asarray(offsets, float))}
        shifts[self._joint] = shifts.get(self._joint, 0.0) + self._step
        return self._motion.poses(link, shifts)


def _shifted(session: Session, links: Mapping[str, str], joint: str, step: float) -> Session:
    """``session`` with ``joint`` shifted by ``step`` in every sample (contacts it moves only)."""
    motion = session.motion
    assert motion is not None
    poses = dict(session.poses)
    for contact, link in links.items():
        if contact in poses and joint in motion.moving(link):
            poses[contact] = motion.poses(link, {joint: step})
    kinematics = session.kinematics
    if kinematics is not None:
        kinematics = _ShiftedKinematics(motion, kinematics.joint_names, joint, step)
    return replace(session, poses=poses, kinematics=kinematics)


def _block_terms(
    problem: CalibrationProblem,
    theta: FloatArray,
    columns: NDArray[np.int64],
    weights: Sequence[FloatArray] | None,
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Per block: its weighted sample residuals (n, k) and its gradient ``J_b^T W r_b``."""
    residuals = problem.residuals(theta)
    jac = problem.jacobian(theta, columns)
    out_r, out_g = [], []
    for j, (b, rows) in enumerate(zip(problem.blocks, problem.block_jacobian_rows(jac))):
        r = residuals[b.rows].reshape(b.poses.count, b.components)
        w = r if weights is None else r * weights[j][:, None]
        out_r.append(r)
        out_g.append(np.einsum("nk,nkp->p", w, rows))
    return out_r, out_g


def joint_noise_variance(
    scatter: FloatArray, sensitivity: FloatArray, components: int, fitted: int
) -> float:
    """sigma_q^2 from per-sample ``|r_i|^2`` and ``sum_k |d r_i / d q_k|^2`` (rad^2).

    Mean ratio over the samples within NOISE_INLIER predicted stds (``|r_i|^2 < NOISE_INLIER^2
    sigma_q^2 s_i^2``), iterated from a median start, so that a few joint jumps do not inflate it
    a thousandfold (the correction is for Gaussian noise; jumps are the robust loss's business).
    ``components`` independent residual components per sample and ``fitted`` parameters
    correct the degrees of freedom.
    """
    return joint_noise_estimate(scatter, sensitivity, components, fitted)[0]


def joint_noise_estimate(
    scatter: FloatArray, sensitivity: FloatArray, components: int, fitted: int
) -> tuple[float, float]:
    """:func:`joint_noise_variance` (rad^2) and the relative variance of that estimate.

    The relative variance is the empirical one of the ratio estimator over the inlier samples,
    ``sum_i (|r_i|^2 - sigma_q^2 s_i^2)^2 / (sum_i |r_i|^2)^2`` (dimensionless): about
    ``2 / (samples * components)`` for Gaussian residuals, more when the per-sample scatter is
    uneven.  Zero when the noise cannot be estimated (then neither can the bias).
    """
    usable = sensitivity > 0.0
    if not np.any(usable):
        return 0.0, 0.0
    variance = float(np.median(scatter[usable] / sensitivity[usable])) / CHI2_1_MEDIAN
    inside = usable
    for _ in range(NOISE_PASSES):
        inside = usable & (scatter <= NOISE_INLIER**2 * variance * sensitivity)
        count = int(np.count_nonzero(inside)) * components
        if count <= fitted:
            return 0.0, 0.0
        fresh = float(np.sum(scatter[inside]) / np.sum(sensitivity[inside])) * count / (count - fitted)
        converged = abs(fresh - variance) <= 1e-6 * variance
        variance = fresh
        if converged:
            break
    total = float(np.sum(scatter[inside]))
    if not total > 0.0:
        return variance, 0.0
    mean_ratio = total / float(np.sum(sensitivity[inside]))
    deviation = scatter[inside] - mean_ratio * sensitivity[inside]
    return variance, float(np.sum(deviation * deviation)) / total**2


def eiv_bias(
    problem: CalibrationProblem,
    theta: FloatArray,
    columns: NDArray[np.int64],
    bread: FloatArray,
    *,
    loss_weights: Sequence[FloatArray] | None = None,
    step: float = JOINT_STEP,
) -> BiasEstimate | None:
    """The errors-in-variables bias of ``theta[columns]`` (a MAP solution of ``problem``).

    ``bread`` is the normal matrix of the solution (blinded samples, references and priors), the
    one the covariance uses.  With a robust loss, ``loss_weights`` (rho' per sample and block) are
    held fixed in the gradient.  None when a session has no joint motion to shift.
    """
    sessions = problem.sessions
    if not sessions or any(s.motion is None for s in sessions) or columns.size == 0:
        return None
    links = {shape.contact: shape.link for shape in problem.shapes}
    joints: list[str] = []
    for s in sessions:
        assert s.motion is not None
        for link in links.values():
            joints += [n for n in s.motion.moving(link) if n not in joints]
    if not joints:
        return None
    r0, g0 = _block_terms(problem, theta, columns, loss_weights)
    n_blocks = len(problem.blocks)
    curvature = [np.zeros(columns.size) for _ in range(n_blocks)]
    sensitivity = [np.zeros(b.poses.count) for b in problem.blocks]
    for joint in joints:
        plus = problem.with_sessions([_shifted(s, links, joint, step) for s in sessions])
        minus = problem.with_sessions([_shifted(s, links, joint, -step) for s in sessions])
        r_plus, g_plus = _block_terms(plus, theta, columns, loss_weights)
        r_minus, g_minus = _block_terms(minus, theta, columns, loss_weights)
        for j in range(n_blocks):
            curvature[j] += (g_plus[j] + g_minus[j] - 2.0 * g0[j]) / step**2
            slope = (r_plus[j] - r_minus[j]) / (2.0 * step)
            sensitivity[j] += np.sum(slope * slope, axis=1)
    # sigma_q per contact, dof-corrected by the columns that belong to it (shape, environments)
    joint_std: dict[str, float] = {}
    inverse = np.linalg.pinv(bread, rcond=1e-12, hermitian=True)
    bias = np.zeros(columns.size)
    covariance = np.zeros((columns.size, columns.size))
    owners = [problem.slots[int(i)].contact for i in columns]
    for c, shape in enumerate(problem.shapes):
        mine = [j for j, b in enumerate(problem.blocks) if b.contact == c]
        if not mine:
            continue
        first = problem.blocks[mine[0]]
        components = PAIRS[(shape.type, problem.environments[(c, first.session)].kind)][1]
        variance, relative = joint_noise_estimate(
            np.concatenate([np.sum(r0[j] ** 2, axis=1) for j in mine]),
            np.concatenate([sensitivity[j] for j in mine]),
            components,
            sum(1 for owner in owners if owner == shape.contact),
        )
        joint_std[shape.contact] = float(np.sqrt(variance))
        # this contact's share of the bias is proportional to its sigma_q^2, so the relative
        # sampling error of sigma_q^2 carries over to it (contacts' noise estimates independent)
        share = -(inverse @ (0.5 * variance * np.sum([curvature[j] for j in mine], axis=0)))
        bias += share
        covariance += relative * np.outer(share, share)
    return BiasEstimate(
        np.asarray(bias, dtype=np.float64), joint_std, tuple(joints),
        np.asarray(covariance, dtype=np.float64),
    )

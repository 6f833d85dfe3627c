"""Second-order errors-in-variables bias of the calibration's MAP estimate, and its estimate.

The joint angles, not the distances, carry the noise: each sample's link pose is evaluated at
``q_i + eps_i`` with ``eps_i ~ N(0, sigma_k^2)`` on every joint ``k`` that moves the contact link,
one ``sigma`` for the revolute joints (rad) and one for the prismatic joints (m).
The residuals are nonlinear in the joint values, so the expected gradient of the sample part of
the objective at the true parameters is not zero:

    E[g(theta_0)] = 1/2 * sum_k sigma_k^2 d^2 g / d q_k^2,      g = J_s^T r_s  (sample rows),

and the optimum moves by ``b = -H^-1 E[g]`` with ``H`` the (blinded) normal matrix including the
priors and references.  ``b`` grows with ``sigma_q^2`` while the std shrinks with
``sigma_q / sqrt(N)``, so with many samples a weakly explored direction (an edge offset within the
motion plane traded against its tilt) ends several std off.  The second derivatives are taken at
the estimate by central second differences in each moving joint, shifting that joint in every
sample at once; the two variances come from the residuals themselves,

    E|r_i|^2 = sigma_rev^2 * sum_revolute |d r_i / d q_k|^2 + sigma_pri^2 * sum_prismatic ...,

fitted by non-negative least squares (:func:`lcest.jointnoise.joint_noise_fit`, one kind when only one
moves the link) and corrected for the fitted parameters.  (One variance for both kinds read
0.0016 deg on a stage with 0.02 deg and 0.02 mm, and the revolute part of the bias came out ~150
times too small.)  A joint's kind is read from the shifted poses: a revolute joint turns the
link.  This attributes all residual scatter to the joints: the geometry is fitted here, unlike in
``lcest estimate`` (:mod:`lcest.eiv`), whose residuals also carry the misfit of a fixed geometry.

The bias estimate is itself a random variable, and its variance is reported with it
(``BiasEstimate.covariance``) for the covariance of the corrected estimate.  Its dominant part is
the sampling error of the variances (``b`` is linear in them): their heteroscedasticity-robust
covariance from the fit (for one kind the relative variance ``sum_i (|r_i|^2 - sigma_q^2
s_i)^2 / (sum_i |r_i|^2)^2`` over the inlier samples, ``2 / (n k)`` for Gaussian residuals with
``k`` equal components).  The other parts
are smaller by orders of magnitude and left out: the curvature sum is evaluated at noisy
configurations (a relative error ``O(sigma_q)`` per sample that averages out over the samples),
and the correction's dependence on the estimate it is evaluated at (relative ``O(error / link
size)``).  Monte Carlo (BENCHMARKS.md, Calibrate): the corrected estimate's spread is within 2 %
of the uncorrected one's.

Units: ``sigma`` in rad (revolute) and m (prismatic); the bias in the units of each parameter.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from lcest.calib.problem import CalibrationProblem, Session
from lcest.calib.residuals import PAIRS
from numpy.typing import NDArray

from lcest.jointnoise import JOINT_STEP, bias_step, joint_noise_fit, second_difference, turns_link
from lcest.motion import JointMotion

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

@dataclass(frozen=True)
class BiasEstimate:
    """The estimated bias over the solved columns and the joint noise it was computed with.

    ``joint_std``: per contact moved by a revolute joint, the revolute joints' noise std (rad);
    ``prismatic_std``: per contact moved by a prismatic joint, theirs (m).
    """

    bias: FloatArray  # (columns,) parameter units; the estimate minus this is unbiased
    joint_std: Mapping[str, float]  # contact -> revolute sigma, rad
    joints: tuple[str, ...]  # the joints shifted
    covariance: FloatArray  # (columns, columns) of ``bias`` itself (sampling error of sigma^2)
    prismatic_std: Mapping[str, float] = field(default_factory=dict)  # contact -> sigma, m
    revolute: tuple[str, ...] = ()  # the shifted joints that turn a contact link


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


def joints_to_shift(problem: CalibrationProblem) -> tuple[dict[str, str], list[str]] | None:
    """Contact -> link, and the joints that move a contact link in some session (robot order),
    for shifting them in every sample; None when a session has no joint motion or none moves."""
    sessions = problem.sessions
    if not sessions or any(s.motion is None for s in sessions):
        return None
    links = {shape.contact: shape.link for shape in problem.shapes}
    joints: list[str] = []
    for s in sessions:
        assert s.motion is not None
        for link in links.values():
            joints += [n for n in s.motion.moving(link) if n not in joints]
    return (links, joints) if joints else None


@dataclass(frozen=True)
class JointShift:
    """``problem`` with one joint shifted by plus and minus the step in every sample of every
    session (the contacts it moves only), and whether it turns a link (revolute) or not."""

    joint: str
    up: CalibrationProblem
    down: CalibrationProblem
    revolute: bool


def joint_shifts(problem: CalibrationProblem, step: float) -> Iterator[JointShift] | None:
    """One `JointShift` per joint that moves a contact link (`joints_to_shift`), one at a time
    (each holds shifted poses of every sample), for central differences in the joints (the bias
    here, the whitening's residual Jacobians); None when a session has no joint motion or none
    moves."""
    moving = joints_to_shift(problem)
    if moving is None:
        return None
    links, joints = moving
    sessions = problem.sessions

    def each() -> Iterator[JointShift]:
        for joint in joints:
            up = [_shifted(s, links, joint, step) for s in sessions]
            down = [_shifted(s, links, joint, -step) for s in sessions]
            yield JointShift(joint, problem.with_sessions(up), problem.with_sessions(down),
                             _turns_a_link(up, down, sessions, step))

    return each()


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
    shifts = joint_shifts(problem, step) if columns.size else None
    if shifts is None:
        return None
    joints: list[str] = []
    r0, g0 = _block_terms(problem, theta, columns, loss_weights)
    n_blocks = len(problem.blocks)
    # per block and joint kind (0 revolute, 1 prismatic): the curvature sum and the sensitivities
    curvature = [np.zeros((2, columns.size)) for _ in range(n_blocks)]
    sensitivity = [np.zeros((b.poses.count, 2)) for b in problem.blocks]
    revolute: list[str] = []
    for shift in shifts:
        joints.append(shift.joint)
        kind = 0 if shift.revolute else 1
        if kind == 0:
            revolute.append(shift.joint)
        r_plus, g_plus = _block_terms(shift.up, theta, columns, loss_weights)
        r_minus, g_minus = _block_terms(shift.down, theta, columns, loss_weights)
        for j in range(n_blocks):
            curve, sense = second_difference(g0[j], g_plus[j], g_minus[j], r_plus[j], r_minus[j], step)
            curvature[j][kind] += curve
            sensitivity[j][:, kind] += sense
    # the noise per contact, dof-corrected by the columns that belong to it (shape, environments)
    joint_std: dict[str, float] = {}
    prismatic_std: dict[str, float] = {}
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
        noise = joint_noise_fit(
            np.concatenate([np.sum(r0[j] ** 2, axis=1) for j in mine]),
            np.concatenate([sensitivity[j] for j in mine]),
            components=components,
            fitted=sum(1 for owner in owners if owner == shape.contact),
        )
        if noise.revolute is not None:
            joint_std[shape.contact] = math.sqrt(noise.revolute)
        if noise.prismatic is not None:
            prismatic_std[shape.contact] = math.sqrt(noise.prismatic)
        log.debug("contact %s: joint noise %s", shape.contact, noise.words())
        # this contact's share of the bias (contacts' noise estimates independent)
        share, share_covariance = bias_step(
            inverse, np.sum([curvature[j] for j in mine], axis=0), noise)
        bias += share
        covariance += share_covariance
    return BiasEstimate(
        np.asarray(bias, dtype=np.float64), joint_std, tuple(joints),
        np.asarray(0.5 * (covariance + covariance.T), dtype=np.float64),
        prismatic_std, tuple(revolute),
    )


def _turns_a_link(
    up: Sequence[Session], down: Sequence[Session], sessions: Sequence[Session], step: float
) -> bool:
    """Whether shifting a joint turned some contact link it moves (revolute) or none (prismatic).

    The shifted sessions replace the poses of exactly the contacts the joint moves.
    """
    for plus, minus, base in zip(up, down, sessions):
        for contact, (rotations, _) in plus.poses.items():
            if rotations is not base.poses[contact][0] and turns_link(
                rotations, minus.poses[contact][0], step
            ):
                return True
    return False

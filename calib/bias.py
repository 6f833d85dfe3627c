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


@dataclass(frozen=True)
class BiasEstimate:
    """The estimated bias over the solved columns and the joint noise it was computed with."""

    bias: FloatArray  # (columns,) parameter units; the estimate minus this is unbiased
    joint_std: Mapping[str, float]  # contact -> sigma_q, rad
    joints: tuple[str, ...]  # the joints shifted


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


def eiv_bias(
    problem: CalibrationProblem,
    theta: FloatArray,
    columns: NDArray[np.int64],
    bread: FloatArray,
    *,
    loss_weights: Sequence[FloatArray] | None = None,
    info_weights: Sequence[FloatArray] | None = None,
    step: float = JOINT_STEP,
) -> BiasEstimate | None:
    """The errors-in-variables bias of ``theta[columns]`` (a MAP solution of ``problem``).

    ``bread`` is the normal matrix of the solution (blinded samples, references and priors), the
    one the covariance uses.  With a robust loss, ``loss_weights`` (rho' per sample and block) are
    held fixed in the gradient and ``info_weights`` (its curvature weights) select the samples the
    joint noise is estimated from.  None when a session has no joint motion to shift.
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
    sensitivity = [0.0] * n_blocks
    for joint in joints:
        plus = problem.with_sessions([_shifted(s, links, joint, step) for s in sessions])
        minus = problem.with_sessions([_shifted(s, links, joint, -step) for s in sessions])
        r_plus, g_plus = _block_terms(plus, theta, columns, loss_weights)
        r_minus, g_minus = _block_terms(minus, theta, columns, loss_weights)
        for j in range(n_blocks):
            curvature[j] += (g_plus[j] + g_minus[j] - 2.0 * g0[j]) / step**2
            slope = (r_plus[j] - r_minus[j]) / (2.0 * step)
            w = 1.0 if info_weights is None else info_weights[j][:, None]
            sensitivity[j] += float(np.sum(w * slope * slope))
    # sigma_q per contact: the residual scatter over the joint sensitivity, dof-corrected by the
    # columns that belong to the contact (its shape and its environments).
    joint_std: dict[str, float] = {}
    expected = np.zeros(columns.size)
    owners = [problem.slots[int(i)].contact for i in columns]
    for c, shape in enumerate(problem.shapes):
        mine = [j for j, b in enumerate(problem.blocks) if b.contact == c]
        scatter = total = 0.0
        count = 0.0
        for j in mine:
            b = problem.blocks[j]
            env = problem.environments[(b.contact, b.session)]
            w = np.ones(b.poses.count) if info_weights is None else info_weights[j]
            scatter += float(np.sum(w[:, None] * r0[j] ** 2))
            total += sensitivity[j]
            count += float(np.sum(w)) * PAIRS[(shape.type, env.kind)][1]
        fitted = sum(1 for owner in owners if owner == shape.contact)
        if total <= 0.0 or count <= fitted:
            joint_std[shape.contact] = 0.0
            continue
        variance = scatter / total * count / (count - fitted)
        joint_std[shape.contact] = float(np.sqrt(variance))
        for j in mine:
            expected += 0.5 * variance * curvature[j]
    inverse = np.linalg.pinv(bread, rcond=1e-12, hermitian=True)
    bias = -(inverse @ expected)
    return BiasEstimate(np.asarray(bias, dtype=np.float64), joint_std, tuple(joints))

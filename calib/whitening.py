"""Whitened sample residuals: each sample weighed by the inverse of its joint-noise covariance.

Joint noise, not distance noise, is what the samples carry.  Sample ``i``'s residual (k-vector)
moves with the joints as ``G_i = d r_i / d q`` (k x joints), so its covariance is

    Sigma_i = G_i Sigma_q G_i^T,        Sigma_q = diag(sigma_k^2),

one variance for the revolute joints (rad^2) and one for the prismatic ones (m^2) that move the
contact link.  Lever arms change along a sweep, so ``Sigma_i`` differs from sample to sample (in
size and, for an edge's two components, in shape); the maximum-likelihood fit minimises
``sum_i r_i^T pinv(Sigma_i) r_i``, which `CalibrationProblem.whiten` gives with
``A_i = c pinv(Sigma_i)^(1/2)``.

* ``G_i`` by central differences of the block residuals in each moving joint, every sample at
  once (`lcest.calib.bias` shifts the joints the same way), at the current geometry and contact
  point.  The calibration computes the matrices per outer pass (at the plain fit, then before
  each whitened re-solve: `lcest.calib.calibrate.WHITEN_PASSES`), not per evaluation: inside a
  solve they are constants, so the analytic Jacobian is the plain one times ``A_i``.
* ``Sigma_i`` and its floored symmetric inverse square root come from `lcest.weights`
  (`residual_covariances`, `whitening`), as for the estimate's weighted closed forms.  The
  residuals here are already in their own subspace (an edge's two components across it), except
  a point against a line (a 3-vector normal to the line, rank 2): its third direction gets the
  floor's large weight, but residual and derivatives are zero along it.
* ``c`` keeps metres: per contact ``c^2 = mean_i tr Sigma_i / info`` (``info`` independent
  components, `lcest.calib.residuals.PAIRS`), the plain residuals' mean variance per component.
  The whitened residuals then have about the size of the plain ones and each contact's sigma
  keeps its meaning (metres, estimated from the whitened residuals, or given).
* The joint variances come from the residuals at ``theta`` as in the bias correction
  (`lcest.jointnoise.joint_noise_fit`, per contact and joint kind; a kind it cannot resolve
  takes the other's).  Only their ratio shapes ``A_i`` (``c`` rescales), but the absolute floor
  of `lcest.weights` needs them in physical units; residuals without noise are not whitened.

What reads the whitened residuals: the solve, each contact's sigma, identifiability (singular
values of the whitened Jacobian), the sandwich covariance, the robust-loss weights and the bias
correction.  The per-log misfit test (`lcest.fit.series_check`) and the reported rms stay on the
plain residuals: they are in metres for the user, and the test looks for a smooth part in the
time series, which a per-sample scale would not remove.

The weights depend on the noisy configurations, as the weighted closed form of ``lcest
estimate`` evaluates them.  The errors-in-variables correction (`lcest.calib.bias`) carries over
to the whitened objective as it stands: its gradient ``g = J^T A^T A r`` and the residuals it fits
the joint noise to are the whitened ones (`CalibrationProblem.residuals` and ``jacobian`` apply
``A_i``, and `CalibrationProblem.with_sessions` keeps them while the joints are shifted), so
``E[g] = 1/2 sum_k sigma_k^2 d^2 g / d q_k^2`` is taken with the weights held at their values.
Left out: the weights' own dependence on the same joint noise (``A_i`` is evaluated at the noisy
configurations), a term ``sum_k sigma_k^2 J^T (d A^T A / d q_k)(d r / d q_k)`` of the same order.
Measured (tests/calib/test_bias.py, test_uncertainty.py; BENCHMARKS.md): the corrected whitened
estimate is as unbiased as the corrected plain one (mean z 0.47 / -0.61 against 0.55 / -0.66 on
the in-plane offset and tilt at 0.15 deg, where the bias before the correction is 5 std), and the
correction still predicts the uncorrected whitened fit's mean error within its tolerance.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from lcest.calib.bias import joint_shifts
from lcest.calib.problem import CalibrationProblem
from lcest.calib.residuals import PAIRS
from numpy.typing import NDArray

from lcest.jointnoise import JOINT_STEP, joint_noise_fit
from lcest.weights import joint_variances, kind_sensitivity, residual_covariances, whitening

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


def joint_jacobians(
    problem: CalibrationProblem, theta: FloatArray, step: float = JOINT_STEP
) -> tuple[list[FloatArray], list[bool], tuple[str, ...]] | None:
    """Per block, ``d r_i / d q_k`` (n, k, joints) at ``theta`` (unweighted residuals, metres per
    rad or m), which joints are revolute, and the joints; None without joint motions."""
    shifts = joint_shifts(problem, step)
    if shifts is None:
        return None
    columns: list[list[FloatArray]] = [[] for _ in problem.blocks]
    revolute: list[bool] = []
    joints: list[str] = []
    for shift in shifts:
        revolute.append(shift.revolute)
        joints.append(shift.joint)
        plus = shift.up.block_residuals(theta)
        minus = shift.down.block_residuals(theta)
        for j, (a, b) in enumerate(zip(plus, minus, strict=True)):
            columns[j].append((a - b) / (2.0 * step))
    return [np.stack(c, axis=2) for c in columns], revolute, tuple(joints)


def whitening_matrices(problem: CalibrationProblem, theta: FloatArray) -> list[FloatArray] | None:
    """Per block, every sample's whitening matrix ``A_i`` (n, k, k; see the module docstring) at
    ``theta``; None when the sessions carry no joint motion (the plain weights stay)."""
    found = joint_jacobians(problem, theta)
    if found is None:
        return None
    jacobians, revolute, _joints = found
    joint_kinds = ["revolute" if r else "prismatic" for r in revolute]
    residuals = problem.block_residuals(theta)
    variances = {}
    for c, shape in enumerate(problem.shapes):
        mine = [j for j, b in enumerate(problem.blocks) if b.contact == c]
        if not mine:
            continue
        kind = problem.environments[(c, problem.blocks[mine[0]].session)].kind
        noise = joint_noise_fit(
            np.concatenate([np.sum(residuals[j] ** 2, axis=1) for j in mine]),
            np.concatenate([kind_sensitivity(jacobians[j], joint_kinds) for j in mine]),
            components=PAIRS[(shape.type, kind)][1], fitted=0,
        )
        # a kind the fit could not resolve counts as the other; without any noise in the
        # residuals (the floors of lcest.weights are absolute) there is nothing to weigh by
        known = [v for v in (noise.revolute, noise.prismatic) if v is not None and v > 0.0]
        if not known:
            log.debug("contact %s: no joint noise in the residuals; not whitened", shape.contact)
            return None
        variances[c] = joint_variances(joint_kinds, noise.revolute or known[0],
                                       noise.prismatic or known[0])
    out = []
    spread: dict[int, list[FloatArray]] = {c: [] for c in variances}
    for j, b in enumerate(problem.blocks):
        covariance = residual_covariances(jacobians[j], variances[b.contact])
        info = PAIRS[(problem.shapes[b.contact].type,
                      problem.environments[(b.contact, b.session)].kind)][1]
        spread[b.contact].append(np.einsum("nkk->n", covariance) / info)
        out.append(whitening(covariance))
    # per contact: scaled to the mean residual variance per component (metres are kept)
    for c, traces in spread.items():
        scale = math.sqrt(max(float(np.mean(np.concatenate(traces))), 0.0))
        for j, b in enumerate(problem.blocks):
            if b.contact == c:
                out[j] = out[j] * scale
    return out

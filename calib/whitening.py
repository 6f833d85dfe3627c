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
  point.  The calibration recomputes the matrices once per outer pass (after each solve, before
  the next), not per evaluation: inside a solve they are constants, so the analytic Jacobian is
  the plain one times ``A_i``.
* ``Sigma_i`` is inverted on the residual's own subspace (its ``info`` largest eigenvalues,
  `lcest.calib.residuals.PAIRS`): a point-against-line residual is a 3-vector in the plane normal
  to the line, rank 2.  Eigenvalues below `WEIGHT_FLOOR` times the block's median are raised to
  it, so a sample the joints barely move cannot take all the weight.
* ``c`` keeps metres: it is chosen per contact so that ``A_i`` has the mean eigenvalue of
  ``Sigma_i`` as its scale (``c^2 = mean_i tr Sigma_i / info``).  The whitened residuals then
  have about the size of the plain ones and each contact's sigma keeps its meaning (metres,
  estimated from the whitened residuals, or given).
* The revolute-to-prismatic variance ratio comes from the residuals as in the bias correction
  (`lcest.jointnoise.joint_noise_fit`); with one joint kind only the ratio does not matter.

The weights depend on the noisy configurations, as the weighted closed form of ``lcest
estimate`` evaluates them; the bias correction (`lcest.calib.bias`) differentiates the whitened
objective with the weights held at their values, the same objective the solver minimised.
"""

from __future__ import annotations

import logging

import numpy as np
from lcest.calib.bias import _shifted, _turns_a_link
from lcest.calib.problem import CalibrationProblem
from lcest.calib.residuals import PAIRS
from numpy.typing import NDArray

from lcest.jointnoise import JOINT_STEP, joint_noise_fit

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Smallest eigenvalue of a sample's covariance that is inverted, relative to the median of the
#: block's samples (larger ones are kept as they are).
WEIGHT_FLOOR = 1e-4


def joint_jacobians(
    problem: CalibrationProblem, theta: FloatArray, step: float = JOINT_STEP
) -> tuple[list[FloatArray], list[bool], tuple[str, ...]] | None:
    """Per block, ``d r_i / d q_k`` (n, k, joints) at ``theta`` (unweighted residuals, metres per
    rad or m), which joints are revolute, and the joints; None without joint motions."""
    sessions = problem.sessions
    if not sessions or any(s.motion is None for s in sessions):
        return None
    links = {shape.contact: shape.link for shape in problem.shapes}
    joints: list[str] = []
    for s in sessions:
        assert s.motion is not None
        for link in links.values():
            joints += [n for n in s.motion.moving(link) if n not in joints]
    if not joints:
        return None
    columns: list[list[FloatArray]] = [[] for _ in problem.blocks]
    revolute: list[bool] = []
    for joint in joints:
        up = [_shifted(s, links, joint, step) for s in sessions]
        down = [_shifted(s, links, joint, -step) for s in sessions]
        revolute.append(_turns_a_link(up, down, sessions, step))
        plus = problem.with_sessions(up).block_residuals(theta)
        minus = problem.with_sessions(down).block_residuals(theta)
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
    kinds = np.array([0 if r else 1 for r in revolute])
    residuals = problem.block_residuals(theta)
    variances = {}
    for c, shape in enumerate(problem.shapes):
        mine = [j for j, b in enumerate(problem.blocks) if b.contact == c]
        if not mine:
            continue
        kind = problem.environments[(c, problem.blocks[mine[0]].session)].kind
        sensitivity = np.concatenate([
            np.stack([np.sum(jacobians[j][:, :, kinds == k] ** 2, axis=(1, 2)) for k in (0, 1)],
                     axis=1)
            for j in mine
        ])
        noise = joint_noise_fit(
            np.concatenate([np.sum(residuals[j] ** 2, axis=1) for j in mine]), sensitivity,
            components=PAIRS[(shape.type, kind)][1], fitted=0,
        )
        # only the ratio matters (c rescales): one kind absent or unresolved counts as equal
        fitted = [noise.revolute, noise.prismatic]
        known = [v for v in fitted if v is not None and v > 0.0]
        fill = known[0] if known else 1.0
        variances[c] = np.array([v if v is not None and v > 0.0 else fill for v in fitted])
    out = []
    for j, b in enumerate(problem.blocks):
        g = jacobians[j] * np.sqrt(variances[b.contact][kinds])[None, None, :]
        covariance = np.einsum("nkj,nlj->nkl", g, g)
        info = PAIRS[(problem.shapes[b.contact].type,
                      problem.environments[(b.contact, b.session)].kind)][1]
        out.append(_inverse_root(covariance, info))
    # per contact: scale to the mean residual variance per component (metres are kept)
    for c in variances:
        mine = [j for j, b in enumerate(problem.blocks) if b.contact == c]
        scale = np.mean(np.concatenate([_mean_variance(out[j]) for j in mine]))
        for j in mine:
            out[j] = out[j] * np.sqrt(scale)
    return out


def _inverse_root(covariance: FloatArray, info: int) -> FloatArray:
    """``pinv(Sigma_i)^(1/2)`` (n, k, k) on each sample's ``info`` largest eigen-directions, its
    eigenvalues floored at `WEIGHT_FLOOR` times the median of the block's (see module doc)."""
    values, vectors = np.linalg.eigh(covariance)  # ascending
    kept = values[:, -info:]
    floor = WEIGHT_FLOOR * max(float(np.median(kept)), np.finfo(float).tiny)
    root = np.zeros_like(values)
    root[:, -info:] = 1.0 / np.sqrt(np.maximum(kept, floor))
    return np.asarray(np.einsum("nka,na,nla->nkl", vectors, root, vectors), dtype=np.float64)


def _mean_variance(root: FloatArray) -> FloatArray:
    """Per sample, the mean nonzero eigenvalue of ``Sigma_i`` that ``root`` whitens (its
    inverse square, averaged over the kept directions)."""
    values = np.linalg.eigvalsh(np.einsum("nkl,nml->nkm", root, root))
    kept = values > values.max(axis=1, keepdims=True) * 1e-12
    return np.asarray(np.sum(np.where(kept, 1.0 / np.where(kept, values, 1.0), 0.0), axis=1)
                      / kept.sum(axis=1), dtype=np.float64)

"""Errors-in-variables bias of the closed-form environment-point estimates, from a sample reservoir.

The joint angles carry the noise, not the distances: every sample's link pose is evaluated at
``q_i + eps_i`` with ``eps_i ~ N(0, sigma_q^2 I)`` on the joints that move the contact link.  The
per-sample gradient ``g_i(p) = J_i^T r_i(p)`` of ``1/2 sum |r_i|^2`` is nonlinear in the joint
values, so its expectation at the true point is not zero:

    E[g_i(p_0)] = sigma_q^2 / 2 * sum_k d^2 g_i / d q_k^2,

and the closed-form solution ``p = S^-1 b`` moves by ``bias = -S^-1 sum_i E[g_i]``.  The bias is
a mean effect that grows like ``N sigma_q^2 / N`` (constant) while the std shrinks like
``sigma_q / sqrt(N)``: at 0.02 deg joint noise on the PUMA forearm edge it is about 0.5 std at
10k samples and several std at 1M.  (The same second-order formula `lcest.calib.bias` uses for
calibration.)

The mean is estimated from a bounded reservoir, not from every sample: the `RESERVOIR_SIZE`
samples whose index hashes lowest (`SampleReservoir`), which depends only on the sample index,
never on how the samples were chunked, so batch and streamed estimates keep the same reservoir.
The second derivatives are central second differences in each moving joint at the estimate;
``sigma_q`` comes from the reservoir's residuals, ``E|r_i|^2 = sigma_q^2 sum_k |d r_i / d q_k|^2``,
which attributes all residual scatter to the joints, with one std for every moving joint
(encoders of one kind).  The uncertainty of the correction is kept in the covariance: the
reservoir's sampling error of the mean, plus `BIAS_UNCERTAINTY` of the bias itself.

Units: ``sigma_q`` in rad (m for a prismatic joint); positions world frame, metres.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from lcest.shapes import Edge, Face, Point, Shape

if TYPE_CHECKING:
    from lcest.robot import RobotModel

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Samples kept for the bias estimate.  The bias is a mean over samples of a smooth function of
#: the pose; 4096 samples estimate it to a few per cent of itself on a sensing sweep, and cost
#: 7 x 4096 link poses (three moving joints, two shifts each) at the end, about 10 ms.
RESERVOIR_SIZE = 4096
#: Joint step (rad or m) of the second differences: the gradient is smooth on the scale of the
#: link geometry, so the truncation error (~h^2 relative) is negligible while the difference of
#: gradients stays far above float64 rounding.  The value `lcest.calib.bias` uses.
JOINT_STEP = 1e-3
#: Fraction of the bias kept as uncertainty after the correction (the second-order formula and the
#: equal-noise-per-joint model are approximations): the covariance gains
#: ``(BIAS_UNCERTAINTY * bias)(BIAS_UNCERTAINTY * bias)^T``.  Monte Carlo on the PUMA sample
#: sessions (bench/bench_estimate_bias.py) found the corrected bias within 3-4 % of the true one
#: at 0.2 deg joint noise and within its 7 % resolution at 0.02 deg.
BIAS_UNCERTAINTY = 0.10
#: A bias larger than this many std on some axis is named in the report.
BIAS_NOTE = 0.5
#: Samples beyond this many predicted stds are left out of the joint-noise estimate (a Gaussian
#: sample is beyond it 6e-5 of the time), so a few joint jumps do not inflate it.
NOISE_INLIER = 4.0
NOISE_PASSES = 8
#: Median of a chi-square with one degree of freedom (the start of the inlier iteration).
CHI2_1_MEDIAN = 0.45493642311957283

_COMPONENTS = {"edge": 2, "face": 1, "point": 3}

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX_1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX_2 = np.uint64(0x94D049BB133111EB)


def sample_priority(indices: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """A fixed pseudo-random 64-bit priority per sample index (the splitmix64 finaliser).

    A bijection of the 64-bit integers, so priorities never tie; the reservoir keeps the lowest.
    """
    z = indices * _GOLDEN  # uint64 arrays wrap around, as the mixer wants
    z = (z ^ (z >> np.uint64(30))) * _MIX_1
    z = (z ^ (z >> np.uint64(27))) * _MIX_2
    return z ^ (z >> np.uint64(31))


class SampleReservoir:
    """The ``size`` samples with the lowest `sample_priority` of their index: a thinned subset
    of bounded size that depends only on the sample indices, never on the chunking.

    Each sample is one row (a configuration); ``add`` takes consecutive rows starting at a given
    sample index.
    """

    def __init__(self, size: int = RESERVOIR_SIZE) -> None:
        self.size = int(size)
        self._priority = np.empty(0, dtype=np.uint64)
        self._index = np.empty(0, dtype=np.int64)
        self._rows: FloatArray | None = None

    def add(self, first_index: int, rows: FloatArray) -> None:
        """Offer ``rows`` (n, k), samples ``first_index .. first_index + n - 1``."""
        n = len(rows)
        if n == 0:
            return
        index = np.arange(first_index, first_index + n, dtype=np.int64)
        priority = sample_priority(index.astype(np.uint64))
        if len(self._priority) == self.size:  # full: only lower priorities can enter
            keep = priority < self._priority.max()
            index, priority, rows = index[keep], priority[keep], rows[keep]
            if len(index) == 0:
                return
        all_rows = np.asarray(rows, dtype=np.float64) if self._rows is None else np.concatenate(
            [self._rows, rows]
        )
        all_priority = np.concatenate([self._priority, priority])
        all_index = np.concatenate([self._index, index])
        if len(all_priority) > self.size:
            chosen = np.argpartition(all_priority, self.size - 1)[: self.size]
            all_rows, all_priority, all_index = all_rows[chosen], all_priority[chosen], all_index[chosen]
        self._rows, self._priority, self._index = all_rows, all_priority, all_index

    def __len__(self) -> int:
        return len(self._index)

    def rows(self) -> FloatArray:
        """The kept rows in sample order (so sums over them do not depend on the chunking)."""
        if self._rows is None:
            return np.empty((0, 0))
        return self._rows[np.argsort(self._index, kind="stable")]


class LinkMotion:
    """Poses of one link at pinocchio configurations, and the configurations with one moving
    joint's value shifted (what the second differences need)."""

    def __init__(self, robot: RobotModel, link: str) -> None:
        self.robot = robot
        self.link = link
        self.moving: tuple[int, ...] = tuple(
            robot.joint_names.index(name) for name in robot.joints_moving(link)
        )

    def poses(self, q: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World rotations (n, 3, 3) and translations (n, 3) of the link."""
        return self.robot.frame_poses(self.link, q)

    def shifted_poses(self, q: FloatArray, joint: int, step: float) -> tuple[FloatArray, FloatArray]:
        """`poses` with joint ``joint`` (column of ``robot.joint_names``) ``step`` higher."""
        values = self.robot.joint_values_from_q(q)
        values[:, joint] += step
        return self.poses(self.robot.q_from_joint_values(values))


@dataclass(frozen=True)
class PointBias:
    """The estimated bias of an environment point and what it was computed from."""

    bias: FloatArray  # (3,) world frame, metres: the estimate minus this is unbiased
    covariance: FloatArray  # (3, 3) m^2: uncertainty of ``bias`` (reservoir sampling + model)
    joint_std: float  # sigma_q, rad (m for prismatic joints)
    samples: int  # reservoir samples used


def _gradients_and_residuals(
    shape: Shape, rotations: FloatArray, translations: FloatArray, point: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Per sample ``g_i = J_i^T r_i`` (n, 3) and the residual ``r_i`` (n, components)."""
    if isinstance(shape, Edge):
        edge_point = np.einsum("nab,b->na", rotations, shape.point) + translations
        direction = np.einsum("nab,b->na", rotations, shape.direction)
        offset = point - edge_point
        residual = offset - direction * np.einsum("na,na->n", direction, offset)[:, None]
        return residual, residual  # Q (p - A), Q idempotent: J^T r = r
    if isinstance(shape, Face):
        face_point = np.einsum("nab,b->na", rotations, shape.point) + translations
        normal = np.einsum("nab,b->na", rotations, shape.normal)
        height = np.einsum("na,na->n", normal, point - face_point)
        return normal * height[:, None], height[:, None]
    assert isinstance(shape, Point)
    residual = point - (np.einsum("nab,b->na", rotations, shape.point) + translations)
    return residual, residual


def joint_noise_variance(scatter: FloatArray, sensitivity: FloatArray, components: int) -> float:
    """sigma_q^2 (rad^2) from per-sample ``|r_i|^2`` and ``sum_k |d r_i / d q_k|^2``.

    Ratio of sums over the samples within `NOISE_INLIER` predicted stds, iterated from a median
    start (the median of the per-sample ratios over-estimates for ``components`` > 1, so the first
    cut is loose).
    """
    usable = sensitivity > 0.0
    if not np.any(usable):
        return 0.0
    variance = float(np.median(scatter[usable] / sensitivity[usable])) / CHI2_1_MEDIAN
    for _ in range(NOISE_PASSES):
        inside = usable & (scatter <= NOISE_INLIER**2 * variance * sensitivity)
        if not np.any(inside):
            return 0.0
        fresh = float(np.sum(scatter[inside]) / np.sum(sensitivity[inside]))
        if abs(fresh - variance) <= 1e-9 * variance:
            return fresh
        variance = fresh
    return variance


def point_bias(
    shape: Shape,
    point: FloatArray,
    normal_inverse: FloatArray,
    samples: int,
    configurations: FloatArray,
    motion: LinkMotion,
    *,
    step: float = JOINT_STEP,
) -> PointBias:
    """The errors-in-variables bias of the environment point ``point`` (world, metres).

    ``normal_inverse`` is the (pseudo-)inverse of the normal matrix ``S`` over all ``samples``;
    ``configurations`` (K, nq) the reservoir's pinocchio configurations, a thinned subset of them.
    """
    kept = len(configurations)
    rot, trans = motion.poses(configurations)
    g0, r0 = _gradients_and_residuals(shape, rot, trans, point)
    curvature = np.zeros((kept, 3))  # per sample sum_k d^2 g / d q_k^2
    sensitivity = np.zeros(kept)  # per sample sum_k |d r / d q_k|^2
    for joint in motion.moving:
        g_plus, r_plus = _gradients_and_residuals(
            shape, *motion.shifted_poses(configurations, joint, step), point
        )
        g_minus, r_minus = _gradients_and_residuals(
            shape, *motion.shifted_poses(configurations, joint, -step), point
        )
        curvature += (g_plus + g_minus - 2.0 * g0) / step**2
        slope = (r_plus - r_minus) / (2.0 * step)
        sensitivity += np.einsum("nc,nc->n", slope, slope)
    variance = joint_noise_variance(
        np.einsum("nc,nc->n", r0, r0), sensitivity, _COMPONENTS[shape.type]
    )
    # sum_i E[g_i] ~ samples * sigma_q^2 / 2 * mean over the reservoir of the curvature
    scale = 0.5 * variance * samples
    bias = -normal_inverse @ (scale * curvature.mean(axis=0))
    covariance = np.outer(BIAS_UNCERTAINTY * bias, BIAS_UNCERTAINTY * bias)
    if kept > 1 and kept < samples:
        # sampling error of the reservoir mean (without replacement from the samples)
        spread = np.cov(curvature, rowvar=False) * (1.0 - kept / samples) / kept
        covariance += scale**2 * normal_inverse @ spread @ normal_inverse
    log.debug(
        "errors-in-variables bias %s mm from %d of %d samples, joint noise %.3g deg",
        np.round(bias * 1e3, 4),
        kept,
        samples,
        np.rad2deg(np.sqrt(variance)),
    )
    return PointBias(
        bias=np.asarray(bias, dtype=np.float64),
        covariance=0.5 * (covariance + covariance.T),
        joint_std=float(np.sqrt(variance)),
        samples=kept,
    )

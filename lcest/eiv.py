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
calibration; the arithmetic both share is `lcest.jointnoise`, the joint shifts `lcest.motion`.)

The mean is estimated from a bounded reservoir, not from every sample: the `RESERVOIR_SIZE`
samples whose index hashes lowest (`SampleReservoir`), each kept with the sample before it, which
depends only on the sample index, never on how the samples were chunked, so batch and streamed
estimates keep the same reservoir.  The second derivatives are central second differences in each
moving joint at the estimate.

The joint noise comes from what in the residuals is white.  A geometry or contact-model misfit
leaves residuals too, but they are smooth in sample order, and attributing them to the joints
inflated ``sigma_q`` (0.042 deg read for 0.02 on a ruler-measured PUMA edge, so a 4.4 times too
large "correction").  So ``sigma_q`` comes from the successive differences of the residuals
(von Neumann): for white joint noise ``E|r_i - r_{i-1}|^2 = sigma_q^2 (s_i + s_{i-1})`` with
``s_i = sum_k |d r_i / d q_k|^2``, taken as ``2 s_i`` (consecutive poses are close), while a
smooth misfit changes little from one sample to the next.  (Joint noise that is itself correlated
in time, from filtered encoders, reads low here.)  The ratio of the differenced scatter to the
plain one, ``white_fraction`` (1 for white residuals), says how much of the residual is joint
noise; when it is mostly not (`MIN_WHITE_FRACTION`), the geometry or the contact model does not
fit, the note says so and the correction is kept in the covariance at its full size.

Revolute (rad) and prismatic (m) joints get one variance each, fitted by non-negative least
squares to the scatter on the two kinds' sensitivities (`lcest.jointnoise.joint_noise_fit`,
which `lcest.calib.bias` uses too); a joint's kind is read from the shifted poses (a revolute joint
turns the link, a prismatic one only moves it).  The uncertainty of the correction is kept in the
covariance: the reservoir's sampling error of the mean, plus `BIAS_UNCERTAINTY` of the bias itself.

Units: ``sigma_q`` in rad (revolute) and m (prismatic); positions world frame, metres.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from lcest import jointnoise, units
from lcest.jointnoise import JOINT_STEP, JointNoise, joint_noise_fit, second_difference, turns_link
from lcest.motion import LinkMotion
from lcest.residuals import components, point_residuals
from lcest.shapes import Shape

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Samples kept for the bias estimate (each with its predecessor, for the joint noise).  The bias
#: is a mean over samples of a smooth function of the pose; 4096 samples estimate it to a few per
#: cent of itself on a sensing sweep, and cost 8 x 4096 link poses (three moving joints, two
#: shifts each, the samples and their predecessors) at the end, about 10 ms.
RESERVOIR_SIZE = 4096
#: Fraction of the bias kept as uncertainty after the correction (the second-order formula and the
#: equal-noise-per-joint-kind model are approximations): the covariance gains
#: ``(BIAS_UNCERTAINTY * bias)(BIAS_UNCERTAINTY * bias)^T``.  Monte Carlo on the PUMA sample
#: sessions (bench/bench_estimate_bias.py) found the corrected bias within 3-4 % of the true one
#: at 0.2 deg joint noise and within its 7 % resolution at 0.02 deg.
BIAS_UNCERTAINTY = 0.10
#: A bias larger than this many std on some axis is named in the report.
BIAS_NOTE = 0.5
#: Below this `PointBias.white_fraction` most of the residual scatter is not joint noise: the
#: geometry or the contact model does not fit, and the bias estimate is not trusted (it is kept in
#: the covariance at its full size).  White residuals give 1 within a few per cent at 4096 pairs;
#: the ruler-measured PUMA edge of the sample logs gives 0.23.
MIN_WHITE_FRACTION = 0.5
#: ... unless the residual that is not white is below this rms (m): a misfit under a micrometre
#: (a simulator's contact tolerance, rounding) is below the table's resolution and any contact
#: model's accuracy, and not worth a warning.
MISFIT_FLOOR = 1e-6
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
    """The ``size`` samples with the lowest `sample_priority` of their index, each with the sample
    before it: a thinned subset of consecutive pairs, of bounded size, that depends only on the
    sample indices, never on the chunking.

    Each sample is one row (a configuration); ``add`` takes consecutive rows starting at a given
    sample index and remembers the last row, so the first row of the next chunk has its
    predecessor.  A sample without one (the first, or after a gap in the indices) is not kept.
    """

    def __init__(self, size: int = RESERVOIR_SIZE) -> None:
        self.size = int(size)
        self._priority = np.empty(0, dtype=np.uint64)
        self._index = np.empty(0, dtype=np.int64)
        self._rows: FloatArray | None = None
        self._previous: FloatArray | None = None
        self._last_index = -2
        self._last_row: FloatArray | None = None

    def add(self, first_index: int, rows: FloatArray) -> None:
        """Offer ``rows`` (n, k), samples ``first_index .. first_index + n - 1``."""
        rows = np.asarray(rows, dtype=np.float64)
        n = len(rows)
        if n == 0:
            return
        position = np.arange(n)
        if self._last_row is None or self._last_index != first_index - 1:
            position = position[1:]  # the first row has no predecessor
        before = self._last_row
        self._last_index, self._last_row = first_index + n - 1, rows[-1].copy()
        index = first_index + position.astype(np.int64)
        priority = sample_priority(index.astype(np.uint64))
        if len(self._priority) == self.size:  # full: only lower priorities can enter
            keep = priority < self._priority.max()
            position, index, priority = position[keep], index[keep], priority[keep]
        if len(index) == 0:
            return
        current = rows[position]
        previous = rows[np.maximum(position - 1, 0)]
        if position[0] == 0:
            assert before is not None
            previous[0] = before
        if self._rows is not None and self._previous is not None:
            current = np.concatenate([self._rows, current])
            previous = np.concatenate([self._previous, previous])
        all_priority = np.concatenate([self._priority, priority])
        all_index = np.concatenate([self._index, index])
        if len(all_priority) > self.size:
            chosen = np.argpartition(all_priority, self.size - 1)[: self.size]
            current, previous = current[chosen], previous[chosen]
            all_priority, all_index = all_priority[chosen], all_index[chosen]
        self._rows, self._previous = current, previous
        self._priority, self._index = all_priority, all_index

    def __len__(self) -> int:
        return len(self._index)

    def rows(self) -> FloatArray:
        """The kept rows in sample order (so sums over them do not depend on the chunking)."""
        return self.pairs()[1]

    def pairs(self) -> tuple[FloatArray, FloatArray]:
        """The kept rows' predecessors and the kept rows, both in the kept rows' sample order."""
        if self._rows is None or self._previous is None:
            return np.empty((0, 0)), np.empty((0, 0))
        order = np.argsort(self._index, kind="stable")
        return self._previous[order], self._rows[order]


@dataclass(frozen=True)
class PointBias:
    """The estimated bias of an environment point and what it was computed from."""

    bias: FloatArray  # (3,) world frame, metres: the estimate minus this is unbiased
    covariance: FloatArray  # (3, 3) m^2: uncertainty of ``bias`` (reservoir sampling + model)
    joint_std: float | None  # revolute joints' sigma_q, rad (None: no revolute joint moves)
    prismatic_std: float | None  # prismatic joints' sigma_q, m (None: no prismatic joint moves)
    samples: int  # reservoir samples used
    # share of the residual scatter that is white (differenced / plain scatter / 2): about 1 when
    # the residuals are joint noise, far less when the geometry or contact model does not fit
    white_fraction: float
    misfit_rms: float  # m: rms per sample of the residual that is not white
    noise: JointNoise

    @property
    def trusted(self) -> bool:
        """Whether the residuals are mostly joint noise, or the rest is negligible (else the
        geometry or contact model does not fit and the bias estimate is not trusted)."""
        return self.white_fraction >= MIN_WHITE_FRACTION or self.misfit_rms < MISFIT_FLOOR


def white_noise_fit(
    residuals: FloatArray, previous_residuals: FloatArray, sensitivity: FloatArray, components: int
) -> tuple[JointNoise, float, float]:
    """Joint noise per kind from the successive differences of the residuals, the white
    fraction of the residual scatter and the rms of the rest (m).

    ``residuals`` (n, c) at the reservoir's samples, ``previous_residuals`` (n, c) at the samples
    just before them (same point, metres), ``sensitivity`` (n, 2) per kind at the samples.  The
    differences scatter like ``2 sigma^2 s_i`` for white joint noise (`joint_noise_fit` on half
    of them); the white fraction is their sum over the fit's inliers divided by twice the plain
    scatter's sum there (1 when the residuals are white; 1 when there is no scatter at all); the
    rest's rms is per sample, over the same samples.
    """
    difference = residuals - previous_residuals
    scatter = np.einsum("nc,nc->n", difference, difference)
    noise = joint_noise_fit(0.5 * scatter, sensitivity, components=components)
    plain = float(np.einsum("nc,nc->", residuals[noise.inside], residuals[noise.inside]))
    white = 0.5 * float(np.sum(scatter[noise.inside]))
    fraction = white / plain if plain > 0.0 else 1.0
    rest = np.sqrt(max(plain - white, 0.0) / max(int(np.count_nonzero(noise.inside)), 1))
    return noise, fraction, float(rest)


def joint_offset_jacobian(
    motion: LinkMotion, joints: tuple[int, ...], shape: Shape, point: FloatArray,
    reservoir: SampleReservoir, scaled_inverse: FloatArray, *, step: float = JOINT_STEP,
) -> FloatArray:
    """d(environment point)/d(a common offset of each of ``joints``) (3, len(joints)), metres per
    rad (or per metre for a prismatic joint): the closed form's implicit derivative
    ``-S^-1 sum_i d g_i / d q_j`` at ``point`` (world, metres), the sum over all samples taken as
    their count times the mean over the reservoir (a smooth function of the pose, like the bias:
    `RESERVOIR_SIZE` samples give it to a few per cent); ``scaled_inverse`` is that count times
    ``S^-1``.  ``joints`` are columns of ``motion.robot.joint_names``; a joint that does not move
    the link gives a zero column.
    """
    _, configurations = reservoir.pairs()
    columns = []
    for joint in joints:
        if joint not in motion.moving:
            columns.append(np.zeros(3))
            continue
        g_plus, _ = point_residuals(
            shape, *motion.shifted_poses(configurations, joint, step), point)
        g_minus, _ = point_residuals(
            shape, *motion.shifted_poses(configurations, joint, -step), point)
        slope = (g_plus - g_minus) / (2.0 * step)
        columns.append(-scaled_inverse @ slope.mean(axis=0))
    return np.column_stack(columns) if columns else np.zeros((3, 0))


def point_bias(
    shape: Shape,
    point: FloatArray,
    normal_inverse: FloatArray,
    samples: int,
    reservoir: SampleReservoir,
    motion: LinkMotion,
    *,
    step: float = JOINT_STEP,
    gradient: Callable[[FloatArray], FloatArray] | None = None,
) -> PointBias:
    """The errors-in-variables bias of the environment point ``point`` (world, metres).

    ``normal_inverse`` is the (pseudo-)inverse of the normal matrix ``S`` over all ``samples``;
    ``reservoir`` a thinned subset of their pinocchio configurations, each with its predecessor.

    ``gradient`` maps configurations (m, nq) to the per-sample gradient of the estimating
    equation (m, 3); None: the unweighted ``g_i = J_i^T r_i``.  The weighted closed form
    (`lcest.linear`, weights ``W_i(q)`` from the joint noise, `lcest.weights`) solves
    ``sum_i W_i(q_i) (p - A_i(q_i)) = 0``; with ``g_i(q) = W_i(q) (p - A_i(q))`` the same
    second-order expansion holds,

        E[g_i(p_0)] = 1/2 sum_k sigma_k^2 d^2 g_i / d q_k^2
                    = 1/2 sum_k sigma_k^2 (W'' r + 2 W' r' + W r'')_k,

    with ``H = sum W_i`` (``normal_inverse`` its inverse): ``bias = -H^-1 sum_i E[g_i]``.  Beside
    the curvature of the residual (``W r''``, the unweighted term reweighted) it has the
    correlation of a sample's weight with its own residual (``2 W' r'``: a weight evaluated at the
    noisy configuration); ``W'' r`` vanishes at the true point to this order.  The weights also
    depend on the environment point through the link point, but they are evaluated at the
    estimate from the samples before their epoch (`lcest.linear.WEIGHT_EPOCH`), independent of
    the samples they weigh, so that adds no term.  A weight held from an earlier stride sample
    (`lcest.linear.WEIGHT_STRIDE`) has no ``2 W' r'`` term: the accumulator's ``gradient`` mixes
    the two kinds of sample by their share (`LinearAccumulator.weighted_gradient`).  The second
    differences of ``g_i`` in each joint
    are taken numerically, as for the unweighted form (docs/efficiency.md derives it in full).
    """
    previous, configurations = reservoir.pairs()
    kept = len(configurations)
    rot, trans = motion.poses(configurations)
    g0, r0 = point_residuals(shape, rot, trans, point)
    if gradient is not None:
        g0 = gradient(configurations)
    _, r_before = point_residuals(shape, *motion.poses(previous), point)
    curvature = np.zeros((2, kept, 3))  # per kind and sample sum_k d^2 g / d q_k^2
    sensitivity = np.zeros((kept, 2))  # per sample and kind sum_k |d r / d q_k|^2
    for joint in motion.moving:
        plus = motion.shifted_poses(configurations, joint, step)
        minus = motion.shifted_poses(configurations, joint, -step)
        kind = 0 if turns_link(plus[0], minus[0], step) else 1
        g_plus, r_plus = point_residuals(shape, *plus, point)
        g_minus, r_minus = point_residuals(shape, *minus, point)
        if gradient is not None:
            g_plus = gradient(motion.shifted_configurations(configurations, joint, step))
            g_minus = gradient(motion.shifted_configurations(configurations, joint, -step))
        curve, sense = second_difference(g0, g_plus, g_minus, r_plus, r_minus, step)
        curvature[kind] += curve
        sensitivity[:, kind] += sense
    noise, white_fraction, misfit = white_noise_fit(
        r0, r_before, sensitivity, components(shape.type, "point"))
    # sum_i E[g_i] ~ samples / 2 * mean over the reservoir of sum_kind sigma_kind^2 curvature_kind
    weighted = np.einsum("k,knc->nc", noise.variances, curvature)
    scale = 0.5 * samples
    bias, _ = jointnoise.bias_step(normal_inverse, samples * curvature.mean(axis=1), noise)
    found = PointBias(
        bias=np.asarray(bias, dtype=np.float64),
        covariance=np.zeros((3, 3)),
        joint_std=None if noise.revolute is None else float(np.sqrt(noise.revolute)),
        prismatic_std=None if noise.prismatic is None else float(np.sqrt(noise.prismatic)),
        samples=kept,
        white_fraction=white_fraction,
        misfit_rms=misfit,
        noise=noise,
    )
    share = BIAS_UNCERTAINTY if found.trusted else 1.0
    covariance = np.outer(share * bias, share * bias)
    if kept > 1 and kept < samples:
        # sampling error of the reservoir mean (without replacement from the samples)
        spread = np.cov(weighted, rowvar=False) * (1.0 - kept / samples) / kept
        covariance += scale**2 * normal_inverse @ spread @ normal_inverse
    log.debug(
        "errors-in-variables bias %s mm from %d of %d samples, joint noise %s, %.0f %% of the "
        "residual scatter white",
        np.round(bias * 1e3, 4),
        kept,
        samples,
        noise.words(),
        100.0 * white_fraction,
    )
    return replace(found, covariance=0.5 * (covariance + covariance.T))


def describe_bias(found: PointBias, std: FloatArray) -> str:
    """Plain words for the table's bias line; empty when there is nothing worth saying.

    A residual scatter that is mostly not white is always named (the geometry or the contact
    model does not fit, so the bias estimate is not trusted); otherwise a corrected bias larger
    than `BIAS_NOTE` std on an axis.  ``std`` per world axis, metres (before the correction).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(std > 0.0, np.abs(found.bias) / std, 0.0)
    size = float(np.linalg.norm(found.bias))
    amount = units.mm(size, significant=True)  # mm like every length in the table
    worst = int(np.argmax(ratio))
    if not found.trusted:
        # the misfit verdict itself is `ContactEstimate.fit` (lcest.fit); this says what it
        # means for the bias
        return (
            f"errors-in-variables bias estimate not trusted ({amount} from joint noise "
            f"{found.noise.words()}; subtracted, its full size kept in the std): only "
            f"{100.0 * found.white_fraction:.0f} % of the residual scatter is white, the "
            f"geometry or the contact model does not fit (see fit)"
        )
    if not np.any(ratio > BIAS_NOTE):
        return ""
    return (
        f"joint noise {found.noise.words()} biased the position by {amount} "
        f"({ratio[worst]:.1f} std along {'xyz'[worst]}); corrected"
    )

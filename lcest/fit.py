"""Does the geometry fit the log?  A test of the residuals against the joint-noise model.

With the right geometry and contact model the residuals are joint noise pushed through the
kinematics: independent from one sample to the next, zero mean, with a variance that changes along
the sweep (the lever arms change).  A wrong geometry or contact model (a ruler-measured edge, a
slip, a second contact) adds a part that is smooth in time: it changes little between consecutive
samples, whatever its size.  The test looks for that part.

Test (``test = "lag-1 whiteness"``): over pairs of consecutive samples ``(i - 1, i)`` with residual
vectors ``r`` (m, one row per sample, one column per residual component), the lag-1 products
``c_i = r_i . r_{i-1}`` have mean zero when the residuals are independent and zero mean, however
their variance changes along the sweep (heteroscedasticity does not matter), and they are
uncorrelated with each other (a martingale difference sequence), so the self-normalised sum

    z = sum c_i / sqrt(sum c_i^2)

is asymptotically standard normal under the noise model.  A smooth part ``s`` adds ``|s|^2`` to
every ``c_i``: ``z`` grows like ``sqrt(pairs) |s|^2 / noise^2``.  The test is one-sided (a smooth
misfit makes ``z`` large and positive; a negative ``z`` is noise that alternates in sign, never
a misfit), ``p_value = P(N(0, 1) >= z)``, and a log fails at ``p_value < ALPHA``.  The residuals
are those of the least-squares solution (an errors-in-variables correction, which moves off it
on purpose, is added back first).
The smooth part's size is ``smooth_rms = sqrt(max(mean c_i, 0))`` (m): the rms per sample of what
consecutive residuals share.  A smooth part below `lcest.eiv.MISFIT_FLOOR` (a micrometre) never
fails the test: it is below any contact model's accuracy.

Pairs come from `lcest.eiv.SampleReservoir` (the bias correction's bounded sample of consecutive
pairs, chosen by a hash of the sample index): all pairs of a log of up to `RESERVOIR_SIZE + 1`
samples, a fixed pseudo-random subset of that many pairs of a longer one, so a streamed estimate
needs no residual kept per sample and gives the same answer as a whole-log one.  The pairs of a
longer log do not overlap (in practice), which keeps the ``c_i`` independent.  False-alarm and
detection rates are measured in ``bench/bench_misfit.py`` (figures in BENCHMARKS.md).

When the user states the joint noise (``--joint-noise``), `rms_check` also tests the residuals'
size against what that noise makes through the kinematics (``E|r_i|^2 = sigma_q^2 s_i``, ``s_i``
the residual's squared sensitivity to the moving joints), self-normalised and one-sided the same
way; each test then runs at ``ALPHA / 2``.

calibrate tests each log at `CALIBRATE_ALPHA` and says where the residuals jump (`find_jump`).

What the test assumes: joint noise that is white in time.  Encoder values filtered before logging
(correlated noise) read as a smooth part too; ``--allow-misfit`` keeps the exit code 0 for them.

A slip (the contact point moving on the object in the middle of a log) leaves a step in the
residual time series; `find_jump` locates it where the whole series is at hand.

Units: residuals and rms in metres, times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lcest import units
from lcest.eiv import MISFIT_FLOOR, RESERVOIR_SIZE, SampleReservoir
from lcest.errors import Setting, spell
from lcest.jointnoise import JOINT_STEP, turns_link
from lcest.motion import LinkMotion
from lcest.residuals import normal_offset, residual_vectors_at_point

if TYPE_CHECKING:
    from lcest.results import ContactEstimate
    from lcest.shapes import ContactSpec

FloatArray = NDArray[np.float64]

#: Name of the test, as JSON ``fit.test`` gives it.
TEST_NAME = "lag-1 whiteness"
#: ... and of the size test against ``--joint-noise`` (`rms_check`), when the user states it.
RMS_TEST_NAME = "rms against the stated joint noise"
#: One-sided level of the test: a log fails when ``p_value < ALPHA``.  The statistic is
#: asymptotically normal; 1e-3 keeps false alarms with the true geometry below 1 % with margin
#: for the finite-sample and fitted-parameter corrections (bench/bench_misfit.py measured them).
ALPHA = 1e-3
#: The level calibrate uses on each log after the fit (`lcest.calib.calibrate`): stricter, because
#: a calibrated geometry is a MAP fit over all logs with priors and held parameters, not each
#: log's own least-squares fit, so a log that sees a held or prior-pulled parameter keeps a small
#: smooth part (z up to about 4 in 60 runs at 0.15 deg joint noise on the calib test sessions);
#: a slip gives z near 20.
CALIBRATE_ALPHA = 1e-6
#: Fewer pairs than this and the normal approximation is not trusted: no test (``fit`` null).
MIN_PAIRS = 20
#: `find_jump`: a step counts when it is this many times the largest step elsewhere in the log
#: (outside the jump's own window), and this many noise stds of a window mean difference.
JUMP_DOMINANCE = 3.0
JUMP_SIGNIFICANCE = 10.0
#: `find_jump`: window (samples each side) of the mean difference: a fiftieth of the log, at
#: least 5 samples and at most 200.
JUMP_WINDOW = (5, 200, 50)


@dataclass(frozen=True)
class Jump:
    """A step in the residual time series (a slip?).

    ``sample``: index of the first sample after the step (0-based, in the samples used);
    ``time_s``: its time from the log's first sample used (None when the times are unknown);
    ``size``: the step's size, the norm of the difference of the residual means on either side
    (m).
    """

    sample: int
    time_s: float | None
    size: float

    def to_json(self) -> dict[str, Any]:
        return {"sample": int(self.sample), "time_s": self.time_s, "size": float(self.size)}

    def words(self) -> str:
        """``the residuals jump by 6.1 mm at 1.5 s: a slip?``"""
        where = f"at {self.time_s:.3g} s" if self.time_s is not None else f"at sample {self.sample}"
        return f"the residuals jump by {units.mm(self.size, significant=True)} {where}: a slip?"


@dataclass(frozen=True)
class RmsCheck:
    """The residuals' size against the joint noise the user stated (`rms_check`): ``statistic``
    standard-normal ``z``, one-sided ``p_value``, the residual ``rms`` and the ``expected_rms``
    that noise makes (m, per sample), ``consistent`` when not significantly larger."""

    statistic: float
    p_value: float
    rms: float
    expected_rms: float
    consistent: bool

    def to_json(self) -> dict[str, Any]:
        return {"statistic": float(self.statistic), "p_value": float(self.p_value),
                "rms": float(self.rms), "expected_rms": float(self.expected_rms),
                "consistent": bool(self.consistent)}


@dataclass(frozen=True)
class FitCheck:
    """The result of the misfit test on one contact in one log (see the module docstring).

    ``consistent``: the residuals are what joint noise makes (the test passed); ``statistic`` the
    standard-normal ``z``; ``p_value`` its one-sided p-value (small: a smooth part is there);
    ``smooth_rms`` the smooth part's rms per sample (m, 0 when there is none); ``pairs`` the
    consecutive-sample pairs it used; ``jump`` a step found in the residual time series (only
    computed where the whole series is at hand, as in calibrate; None otherwise or when none);
    ``alpha`` the level (`ALPHA`, or `CALIBRATE_ALPHA` in calibrate).
    """

    consistent: bool
    test: str
    statistic: float
    p_value: float
    smooth_rms: float
    pairs: int
    jump: Jump | None = None
    alpha: float = ALPHA  # the level it was run at: inconsistent when p_value < alpha
    rms: RmsCheck | None = None  # the size test against --joint-noise (None: no noise stated)

    def to_json(self) -> dict[str, Any]:
        """JSON ``fit`` object: every field set (``jump`` null when none was found)."""
        return {
            "consistent": bool(self.consistent),
            "test": self.test,
            "statistic": float(self.statistic),
            "p_value": float(self.p_value),
            "smooth_rms": float(self.smooth_rms),
            "pairs": int(self.pairs),
            "alpha": float(self.alpha),
            "rms": None if self.rms is None else self.rms.to_json(),
            "jump": None if self.jump is None else self.jump.to_json(),
            "verdict": self.verdict(),
        }

    def evidence(self) -> str:
        """``lag-1 whiteness z = 45.1, p < 1e-300`` (and the rms test's, when it ran)."""
        words = f"{TEST_NAME} z = {self.statistic:.3g}, {_p_words(self.p_value)}"
        if self.rms is not None:
            words += (f"; {RMS_TEST_NAME} z = {self.rms.statistic:.3g}, "
                      f"{_p_words(self.rms.p_value)}")
        return words

    def verdict(self) -> str:
        """One line in plain words: the misfit verdict, or that the residuals are joint noise."""
        if self.consistent:
            return f"the residuals are consistent with joint noise ({self.evidence()})"
        if self.jump is not None:
            return f"{self.jump.words()} ({self.evidence()})"
        white_failed = self.p_value < self.alpha and self.smooth_rms >= MISFIT_FLOOR
        if self.rms is not None and not self.rms.consistent and not white_failed:
            times = (f"{self.rms.rms / self.rms.expected_rms:.2g} times"
                     if self.rms.expected_rms > 0 else "larger than")
            return (
                f"the residuals are {times} the rms the "
                f"stated joint noise makes ({units.mm(self.rms.rms, digits=2, significant=True)} "
                f"against {units.mm(self.rms.expected_rms, digits=2, significant=True)}; "
                f"{self.evidence()}): the geometry does not "
                f"fit this log, or the noise is larger than {spell(Setting('joint_noise'))}; run "
                "lcest calibrate"
            )
        return (
            f"the geometry does not fit this log: the residuals have a "
            f"{units.mm(self.smooth_rms, digits=2, significant=True)} smooth part "
            f"({self.evidence()}); run lcest calibrate, or, if the window holds no single "
            f"stationary contact (free motion, a slip), find the episodes with lcest segment"
        )


def normal_sf(z: float) -> float:
    """P(Z > z) for a standard normal Z (scipy's ``ndtr(-z)`` to ~1e-13 relative, down to 1e-300).

    From the standard library: importing ``scipy.special`` for it cost about 0.3 s per
    process, a fifth of reading a million-message log.
    """
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def _p_words(p_value: float) -> str:
    return "p < 1e-300" if p_value < 1e-300 else f"p = {p_value:.2g}"


def whiteness_check(
    residuals: FloatArray, previous_residuals: FloatArray, *, alpha: float = ALPHA
) -> FitCheck | None:
    """The lag-1 whiteness test on residual pairs: ``residuals`` (n, c) at samples ``i`` and
    ``previous_residuals`` (n, c) at the samples ``i - 1`` just before them (m).

    None with fewer than `MIN_PAIRS` pairs (no test).
    """
    current = np.asarray(residuals, dtype=np.float64)
    before = np.asarray(previous_residuals, dtype=np.float64)
    if current.ndim == 1:
        current, before = current[:, None], before[:, None]
    pairs = len(current)
    if pairs < MIN_PAIRS:
        return None
    lag = np.einsum("nc,nc->n", current, before)
    total = float(lag.sum())
    spread = math.sqrt(float(lag @ lag))
    statistic = total / spread if spread > 0.0 else 0.0
    p_value = normal_sf(statistic)
    smooth = math.sqrt(max(total / pairs, 0.0))
    consistent = not (p_value < alpha and smooth >= MISFIT_FLOOR)
    return FitCheck(consistent, TEST_NAME, float(statistic), p_value, smooth, pairs, alpha=alpha)


def series_check(
    residuals: FloatArray, times_s: FloatArray | None = None, *, alpha: float = ALPHA
) -> FitCheck | None:
    """`whiteness_check` of a time-ordered residual series (n, c) over the same pairs a streamed
    estimate uses (`SampleReservoir`), plus `find_jump` over the whole series when it fails.

    ``times_s`` (n,): sample times (s from the first), to say where a jump is.
    """
    series = np.asarray(residuals, dtype=np.float64)
    if series.ndim == 1:
        series = series[:, None]
    reservoir = SampleReservoir(RESERVOIR_SIZE)
    reservoir.add(0, series)
    before, current = reservoir.pairs()
    check = whiteness_check(current, before, alpha=alpha)
    if check is None or check.consistent:
        return check
    jump = find_jump(series, times_s)
    return check if jump is None else replace(check, jump=jump)


def find_jump(residuals: FloatArray, times_s: FloatArray | None = None) -> Jump | None:
    """The step in a time-ordered residual series (n, c), if one dominates it (a slip), else None.

    At each sample the mean of the ``w`` residuals after it minus the mean of the ``w`` before
    (`JUMP_WINDOW`); a step is its largest norm when that is `JUMP_SIGNIFICANCE` times the noise
    of such a difference (from the successive differences, robustly) and `JUMP_DOMINANCE` times
    the largest difference more than ``w`` samples away (a smooth misfit changes the window means
    gradually, a slip at once).
    """
    series = np.asarray(residuals, dtype=np.float64)
    if series.ndim == 1:
        series = series[:, None]
    n = len(series)
    low, high, share = JUMP_WINDOW
    window = int(min(high, max(low, n // share)))
    if n < 4 * window:
        return None
    cumulative = np.vstack([np.zeros((1, series.shape[1])), np.cumsum(series, axis=0)])
    centre = np.arange(window, n - window + 1)
    after = (cumulative[centre + window] - cumulative[centre]) / window
    before = (cumulative[centre] - cumulative[centre - window]) / window
    step = np.linalg.norm(after - before, axis=1)
    best = int(np.argmax(step))
    # noise std of one component from the successive differences (median: robust to the step)
    difference = np.diff(series, axis=0)
    noise = float(np.median(np.abs(difference))) / (0.6744897501960817 * math.sqrt(2.0))
    step_noise = noise * math.sqrt(2.0 * series.shape[1] / window)
    far = np.abs(np.arange(len(step)) - best) > window
    elsewhere = float(step[far].max()) if np.any(far) else 0.0
    if step[best] < JUMP_SIGNIFICANCE * step_noise or step[best] < JUMP_DOMINANCE * elsewhere:
        return None
    # the first sample after the step: the largest single successive difference near the peak
    near = slice(max(int(centre[best]) - window, 1), min(int(centre[best]) + window, n))
    sample = near.start + int(np.argmax(np.linalg.norm(difference[near.start - 1:near.stop - 1],
                                                        axis=1)))
    time = None if times_s is None else float(np.asarray(times_s)[sample])
    return Jump(sample, time, float(step[best]))


def residual_vectors(
    spec: ContactSpec, estimate: ContactEstimate, rotations: FloatArray, translations: FloatArray
) -> FloatArray:
    """Per-sample residual vectors (n, c) of ``estimate`` at link poses (world, metres), whose
    components are zero-mean under the noise model; at the least-squares solution (a corrected
    errors-in-variables bias added back).

    Edge, face and robot point against an environment point: the residual vector of the closed
    form (`lcest.eiv`); a robot point against a line: its offset normal to the line; anything
    else: the signed distance (`lcest.solve.signed_distances`), less its mean where the model's
    distance is unsigned (an edge or a point has no inside).
    """
    from lcest.common import transform_points
    from lcest.shapes import Point
    from lcest.solve import signed_distances

    if estimate.bias_corrected and estimate.bias is not None and estimate.position is not None:
        # at the least-squares point: the correction moves off it on purpose
        estimate = replace(estimate, position=estimate.position + estimate.bias)
    if estimate.position is not None and spec.shape.type in ("edge", "face", "point"):
        return residual_vectors_at_point(spec.shape, rotations, translations, estimate.position)
    if estimate.line is not None and isinstance(spec.shape, Point):
        point, direction = estimate.line
        offset = transform_points(rotations, translations, spec.shape.point) - point
        return np.asarray(normal_offset(offset, direction), dtype=np.float64)
    distance = signed_distances(spec, rotations, translations, estimate)
    if spec.environment != "plane" and spec.shape.type in ("edge", "point"):
        distance = distance - distance.mean()
    return np.asarray(distance, dtype=np.float64)[:, None]


def check_estimate(
    spec: ContactSpec,
    estimate: ContactEstimate,
    configurations: FloatArray,
    motion: LinkMotion,
    *,
    joint_noise: JointNoiseStd | None = None,
) -> FitCheck | None:
    """`check_reservoir` over every sample's configuration (n, nq), in time order: the same
    pairs a streamed estimate keeps."""
    reservoir = SampleReservoir(RESERVOIR_SIZE)
    reservoir.add(0, np.asarray(configurations, dtype=np.float64))
    return check_reservoir(spec, estimate, reservoir, motion, joint_noise=joint_noise)


def check_reservoir(
    spec: ContactSpec,
    estimate: ContactEstimate,
    reservoir: SampleReservoir,
    motion: LinkMotion,
    *,
    joint_noise: JointNoiseStd | None = None,
) -> FitCheck | None:
    """`whiteness_check` of ``estimate``'s residuals at a reservoir of consecutive
    configuration pairs (what a streamed estimate keeps), and with ``joint_noise`` (the stds
    the user states) `rms_check` too, each at half of `ALPHA` (so that together they keep it).
    ``motion`` is the contact link's kinematics (`lcest.motion.LinkMotion`)."""
    previous, current = reservoir.pairs()
    if len(current) < MIN_PAIRS:
        return None
    residuals = residual_vectors(spec, estimate, *motion.poses(current))
    before = residual_vectors(spec, estimate, *motion.poses(previous))
    if joint_noise is None:
        return whiteness_check(residuals, before)
    white = whiteness_check(residuals, before, alpha=ALPHA / 2)
    assert white is not None
    sensitivity = joint_sensitivity(spec, estimate, current, motion)
    return rms_check(white, residuals, sensitivity, joint_noise, alpha=ALPHA / 2)


@dataclass(frozen=True)
class JointNoiseStd:
    """Joint-noise stds the user states: ``revolute`` rad, ``prismatic`` m."""

    revolute: float
    prismatic: float

    @classmethod
    def from_deg_mm(cls, value: float) -> JointNoiseStd:
        """``--joint-noise VALUE``: degrees for revolute joints, millimetres for prismatic ones
        (the convention of ``lcest simulate --noise-deg``)."""
        return cls(math.radians(value), value * 1e-3)


def joint_sensitivity(
    spec: ContactSpec, estimate: ContactEstimate, configurations: FloatArray, motion: LinkMotion,
    *, step: float = JOINT_STEP,
) -> FloatArray:
    """Per sample and joint kind ``sum_k |d r_i / d q_k|^2`` (n, 2: revolute in m^2/rad^2,
    prismatic in m^2/m^2), central differences in each joint that moves the link."""
    sensitivity = np.zeros((len(configurations), 2))
    for joint in motion.moving:
        plus = motion.shifted_poses(configurations, joint, step)
        minus = motion.shifted_poses(configurations, joint, -step)
        kind = 0 if turns_link(plus[0], minus[0], step) else 1
        slope = (residual_vectors(spec, estimate, *plus)
                 - residual_vectors(spec, estimate, *minus)) / (2.0 * step)
        sensitivity[:, kind] += np.einsum("nc,nc->n", slope, slope)
    return sensitivity


def rms_check(
    white: FitCheck,
    residuals: FloatArray,
    sensitivity: FloatArray,
    joint_noise: JointNoiseStd,
    *,
    alpha: float = ALPHA / 2,
) -> FitCheck:
    """``white`` (the whiteness test) combined with a test of the residuals' size against the
    stated joint noise: ``E|r_i|^2 = sigma_rev^2 s_i,rev + sigma_pri^2 s_i,pri`` under the noise
    model (``sensitivity`` (n, 2) from `joint_sensitivity`), so ``u_i = |r_i|^2 - E|r_i|^2`` has
    mean zero and ``z = sum u_i / sqrt(sum u_i^2)`` is standard normal, however the expected
    size changes along the sweep.  One-sided: residuals larger than the noise makes fail (smaller
    ones mean the stated noise is pessimistic, not that the geometry is wrong).  The result keeps
    the whiteness test's ``statistic`` and ``p_value``, adds this one as ``rms`` and names both
    in ``test``; it is inconsistent when either fails.
    """
    squared = np.einsum("nc,nc->n", residuals, residuals)
    variances = np.array([joint_noise.revolute**2, joint_noise.prismatic**2])
    expected = sensitivity @ variances
    excess = squared - expected
    spread = math.sqrt(float(excess @ excess))
    statistic = float(excess.sum()) / spread if spread > 0.0 else 0.0
    p_value = normal_sf(statistic)
    rms, expected_rms = math.sqrt(float(squared.mean())), math.sqrt(float(expected.mean()))
    size = RmsCheck(statistic, p_value, rms, expected_rms,
                    not (p_value < alpha and rms - expected_rms >= MISFIT_FLOOR))
    return replace(white, consistent=white.consistent and size.consistent,
                   test=f"{TEST_NAME} and {RMS_TEST_NAME}", rms=size)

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
misfit makes ``z`` large and positive; negative ``z`` is the alternating noise of a filter or
noise, never a misfit), ``p_value = P(N(0, 1) >= z)``, and a log fails at ``p_value < ALPHA``.
The smooth part's size is ``smooth_rms = sqrt(max(mean c_i, 0))`` (m): the rms per sample of what
consecutive residuals share.  A smooth part below `lcest.eiv.MISFIT_FLOOR` (a micrometre) never
fails the test: it is below any contact model's accuracy.

Pairs come from `lcest.eiv.SampleReservoir` (the bias correction's bounded sample of consecutive
pairs, chosen by a hash of the sample index): all pairs of a log of up to `RESERVOIR_SIZE + 1`
samples, a fixed pseudo-random subset of that many pairs of a longer one, so a streamed estimate
needs no residual kept per sample and gives the same answer as a whole-log one.  The pairs of a
longer log do not overlap (in practice), which keeps the ``c_i`` independent.  False-alarm and
detection rates are measured in ``bench/bench_misfit.py`` (figures in BENCHMARKS.md).

What the test assumes: joint noise that is white in time.  Encoder values filtered before logging
(correlated noise) read as a smooth part too; ``--allow-misfit`` keeps the exit code 0 for them.

A slip (the contact point moving on the object in the middle of a log) leaves a step in the
residual time series; `find_jump` locates it, for calibrate's per-log check.

Units: residuals and rms in metres, times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from lcest.eiv import MISFIT_FLOOR, RESERVOIR_SIZE, SampleReservoir, residual_vectors_at_point

if TYPE_CHECKING:
    from lcest.results import ContactEstimate
    from lcest.shapes import ContactSpec

FloatArray = NDArray[np.float64]

#: Name of the test, as JSON ``fit.test`` gives it.
TEST_NAME = "lag-1 whiteness"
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
        return f"the residuals jump by {self.size * 1e3:.3g} mm {where}: a slip?"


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
            "jump": None if self.jump is None else self.jump.to_json(),
            "verdict": self.verdict(),
        }

    def evidence(self) -> str:
        """``z = 45.1, p < 1e-300`` / ``z = 0.41, p = 0.34``."""
        p = "p < 1e-300" if self.p_value < 1e-300 else f"p = {self.p_value:.2g}"
        return f"{self.test} z = {self.statistic:.3g}, {p}"

    def verdict(self) -> str:
        """One line in plain words: the misfit verdict, or that the residuals are joint noise."""
        if self.consistent:
            return f"the residuals are consistent with joint noise ({self.evidence()})"
        if self.jump is not None:
            return f"{self.jump.words()} ({self.evidence()})"
        return (
            f"the geometry does not fit this log: the residuals have a "
            f"{self.smooth_rms * 1e3:.2g} mm smooth part ({self.evidence()}); run lcest calibrate"
        )


def whiteness_check(
    residuals: FloatArray, previous_residuals: FloatArray, *, alpha: float = ALPHA
) -> FitCheck | None:
    """The lag-1 whiteness test on residual pairs: ``residuals`` (n, c) at samples ``i`` and
    ``previous_residuals`` (n, c) at the samples ``i - 1`` just before them (m).

    None with fewer than `MIN_PAIRS` pairs (no test).
    """
    from scipy.special import ndtr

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
    p_value = float(ndtr(-statistic))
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
    from lcest.linear import transform_points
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
        return np.asarray(offset - np.outer(offset @ direction, direction), dtype=np.float64)
    distance = signed_distances(spec, rotations, translations, estimate)
    if spec.environment != "plane" and spec.shape.type in ("edge", "point"):
        distance = distance - distance.mean()
    return np.asarray(distance, dtype=np.float64)[:, None]


def check_estimate(
    spec: ContactSpec,
    estimate: ContactEstimate,
    rotations: FloatArray,
    translations: FloatArray,
) -> FitCheck | None:
    """`series_check` of ``estimate``'s residuals at every sample's link pose (time order)."""
    return series_check(residual_vectors(spec, estimate, rotations, translations))


def check_reservoir(
    spec: ContactSpec,
    estimate: ContactEstimate,
    reservoir: SampleReservoir,
    link_poses: Any,
) -> FitCheck | None:
    """`whiteness_check` of ``estimate``'s residuals at a reservoir of consecutive
    configuration pairs (what a streamed estimate keeps); ``link_poses(q)`` gives the link's
    world (rotations, translations) at configurations ``q``."""
    previous, current = reservoir.pairs()
    if len(current) < MIN_PAIRS:
        return None
    return whiteness_check(
        residual_vectors(spec, estimate, *link_poses(current)),
        residual_vectors(spec, estimate, *link_poses(previous)),
    )

"""Contact episodes in a long log (`lcest segment`): where the motion fits one stationary contact.

A session's log holds approaches, touches (maybe at several points, maybe the same point again),
slips, releases and free motion between them.  This module splits it into *episodes* (windows in
which every sample is consistent with one stationary contact of the chosen shape) and *free*
stretches, and estimates each episode with the same library function as
``lcest estimate --start/--end`` (`lcest.estimate.estimate_joint_log`).

Window costs in O(1)
--------------------
The closed forms of `lcest.linear` need only sums over samples.  Here the per-sample terms are
kept as prefix sums, so for any window ``[a, b)`` the sums are two subtractions and the minimised
sum of squared residuals (SSE) follows in O(1):

* environment point (edge, face, robot point against it): with ``S = sum G^T G``,
  ``b = sum G^T h`` and ``c = sum h^T h`` (`LinearAccumulator`'s sums),
  ``SSE = c - b^T S^+ b``;
* environment plane (robot point or sphere swept over it): ``SSE = n * lambda_min`` of the swept
  points' scatter; environment line: ``n * (lambda_0 + lambda_1)``.

The identifiability test of `lcest.linear` (the motion turned the edge or face by at least
`MIN_DIRECTION_SPREAD`, or swept the point over `MIN_SPATIAL_SPREAD` and ``SPREAD_PER_SIGMA``
sigma) comes from the same sums.

The model and its penalty
-------------------------
Each sample is either explained by a contact episode (a Gaussian distance residual of std sigma,
the estimate's own model) or by *free motion*.  In units of ``SSE / sigma^2`` (minus twice the
log-likelihood) the cost of a labelling is

* per contact episode ``[a, b)``: ``SSE(a, b) / sigma^2 + penalty``, allowed only when it holds at
  least ``--min-duration`` of samples and each of its halves makes the contact identifiable on
  its own (a robot at rest fits any point on its edge below the noise; joined to a short approach
  it would otherwise pass as an episode);
* per free sample: ``FREE_RATIO^2 * k`` (``k`` residual components per sample).

So a stretch is free when its best single-contact fit has an rms residual per component above
``FREE_RATIO`` (2) sigma, or when it does not determine a contact at all (the robot at rest, or
moving too little).  The penalty per episode is BIC's: ``(p + 1) * log(n)`` for an episode's
``p`` parameters and its boundary, i.e. ``(p + 1) sigma^2 log n`` in SSE units.  It keeps one
stationary contact from being cut in two (splitting an episode gains a chi-squared with ``p``
degrees of freedom, far below ``4 log n``) while a slip of a few noise levels is worth many times
more.  Two more rules make an episode *one stationary contact*: every window of it must fit the
episode's own feature within ``FREE_RATIO`` sigma (what does not is cut out as free,
`_consistent`), and neighbouring episodes whose estimates agree within `GROUP_STDS` combined std
are joined (`_merge_same_feature`; over tens of thousands of samples the penalty no longer covers
the model's small imperfections).

sigma is the user's (``--sigma`` or the geometry file) or estimated robustly (`robust_sigma`):
in windows of `window_samples` samples that determine a contact, ``SSE / (k w - p)`` estimates
sigma^2 in contact and overestimates it in free motion, so the lower quartile of these, divided
by the lower quartile of ``chi2(k w - p) / (k w - p)``, is unbiased while at least a quarter of
them are in contact.  A log mostly in free motion would inflate it, so it is capped at
`SIGMA_CAP` times the same quartile of `SIGMA_WINDOW`-sample blocks fitted with a linearly
drifting point, which fit free motion about as well as contact.

Contact-like motion
-------------------
Free motion can keep the contact shape within the noise of one point for a whole leg (the PUMA
forearm turned in one plane about the joint-3 axis, its edge within 0.2 mm of one point), and
the search above takes it for an episode.  Its residuals are smooth in time, which the misfit
test of its estimate (`lcest.fit`, lag-1 whiteness) sees: z 5-12 against 3.09.  So every
episode's estimate is tested, and when the test decides (`misfit_decides`: the geometry is taken
as exact or is calibrated) a piece that fails is free motion, recorded as `ContactLike` with a
warning.  When the geometry file states the shape was measured (a ``prior:`` without
calibrate's covariance) a wrong shape makes every real episode fail the test the same way, so
the piece stays an episode marked not confirmed (`Episode.confirmed`): ``lcest calibrate``
needs its boundaries.

The search
----------
`ruptures` offers PELT with custom costs, but its interface calls a Python ``error(start, end)``
method for every (candidate, end) pair, and PELT only prunes a candidate when a change point
beats it: inside an episode of L samples none does, so its candidate set grows to L and the
search becomes O(L^2) Python calls (10^10 for a 1M-sample log of a few long episodes).  Instead
the search here is an exact dynamic programme over a small set of candidate boundaries:

1. the log is covered by windows of ``w`` samples at a step of ``w / 2``; a window *fits* when its
   rms residual is below ``FREE_RATIO`` sigma.  Every episode boundary (a touch, a release, a
   slip) lies where windows stop fitting or start fitting again, so the ends of runs of fitting
   windows are the candidates; inside a run, binary segmentation adds the best split wherever it
   gains more than the penalty (a contact that drifts without slipping);
2. the optimal labelling over those candidates (free, or episode with its penalty) is found by
   dynamic programming, exactly, in O(K^2) for K candidates (a few per episode);
3. each boundary is then moved to the best sample within a window of it, with the O(1) costs;
   then the consistency cut and the joining above, and the boundaries are refined once more.

All of it is vectorised: the work is O(n) numpy for the prefix sums and windows plus O(K^2) for
the programme, independent of how long the episodes are.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from lcest.common import (
    MIN_DIRECTION_SPREAD,
    MIN_SPATIAL_SPREAD,
    SPREAD_PER_SIGMA,
    rotate_vectors,
    transform_points,
)
from lcest.errors import LcestError, Setting, SolverError, spell
from lcest.linear import is_linear, validate_poses
from lcest.results import EpisodeSpan, LogEstimate
from lcest.shapes import ContactSpec, Edge, Face, Point, Sphere

if TYPE_CHECKING:
    from lcest.estimate import EstimateOptions
    from lcest.geometry import Geometry
    from lcest.jointlog import JointLog

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: A stretch is free motion when its best single-contact fit leaves an rms residual per component
#: above this many sigma.  Contact episodes sit at 1.0 +- 0.1 (noise that varies along the sweep
#: included); an approach or release whose motion happens to keep the edge in the sensing plane
#: fits a stationary point to 2.5-2.8 sigma over half a second (PUMA forearm edge, measured),
#: so 2 separates them with a margin both ways.
FREE_RATIO = 2.0
#: Shortest episode when the user does not say (seconds): a sensing motion lasts seconds.
DEFAULT_MIN_DURATION_S = 2.0
#: Fewest samples of a noise window and of an episode, whatever the rate.
MIN_WINDOW = 10
#: Samples per window of the sigma estimate: short, so that even free motion fits to its noise
#: over most of them (its misfit grows with the window's length; see `robust_sigma`).
SIGMA_WINDOW = 12
#: The drifting-point blocks' sigma, which fits free motion too, bounds the estimate from above
#: by this factor: on the PUMA forearm edge it measured 0.6 of the contact noise in contact and
#: 0.7-1.0 in fast free motion, where stationary windows overestimate it 5-30 times.
SIGMA_CAP = 2.0
#: Quantile of the window variances that estimates sigma^2 (see the module docstring).
SIGMA_QUANTILE = 0.25
#: Episodes whose points differ by less than this many combined std on every axis are grouped.
GROUP_STDS = 3.0
#: Passes of the sample-level boundary refinement.
REFINE_PASSES = 3
#: Depth of the binary segmentation inside one run of fitting windows.
MAX_SPLIT_DEPTH = 6

Kind = Literal["contact", "free"]


# ----------------------------------------------------------------------------------------------
# O(1) window costs from prefix sums


def _pair_products(vectors: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """Per row the 6 unique products (xx, xy, xz, yy, yz, zz) of a 3-vector."""
    out = np.empty((len(vectors), 6)) if out is None else out
    for column, (j, k) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        np.multiply(vectors[:, j], vectors[:, k], out=out[:, column])
    return out


def _symmetric(six: FloatArray) -> FloatArray:
    """(m, 3, 3) symmetric matrices from their 6 unique entries (m, 6)."""
    out = np.empty((len(six), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = six[:, 0], six[:, 1], six[:, 2]
    out[:, 1, 1], out[:, 1, 2], out[:, 2, 2] = six[:, 3], six[:, 4], six[:, 5]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = six[:, 1], six[:, 2], six[:, 4]
    return out


@dataclass(frozen=True)
class WindowFit:
    """Best single-contact fit of many windows at once: SSE (m^2), identifiable, samples."""

    sse: FloatArray
    identifiable: NDArray[np.bool_]
    samples: IntArray


class WindowCosts:
    """Prefix sums of one linear contact's per-sample terms: any window's fit in O(1).

    Rotations (n, 3, 3) map link to world, translations (n, 3) are world metres.  The terms are
    those `lcest.linear.LinearAccumulator` sums (environment point: ``G^T G`` through the
    direction products, ``G^T h`` and ``h^T h``; plane and line: the moments of the swept
    points), in coordinates shifted by the mean link origin so the sums stay small.
    """

    def __init__(self, spec: ContactSpec, rotations: FloatArray, translations: FloatArray) -> None:
        if not is_linear(spec):
            raise SolverError(
                None,
                f"contact {spec.name}: segmenting needs a closed form; {spec.shape.type} against "
                f"{spec.environment} has none (use an edge, face or point against a point, or a "
                "point or sphere against a plane or line)",
            )
        rot, trans = validate_poses(rotations, translations)
        self.spec = spec
        self.size = len(rot)
        self.origin = trans.mean(axis=0) if len(trans) else np.zeros(3)
        shifted = trans - self.origin
        shape = spec.shape
        # the per-sample terms are written into the prefix-sum array and summed in place: on
        # a million samples every extra (n, 10) array costs as much as the sums themselves
        if spec.environment == "point":
            self.components = {"edge": 2, "face": 1, "point": 3}[shape.type]
            self.parameters = 3
            self._prefix = np.zeros((self.size + 1, 10))
            self._point_terms(shape, rot, shifted, self._prefix[1:])
        else:
            self.components = 1 if spec.environment == "plane" else 2
            self.parameters = 3 if spec.environment == "plane" else 4
            centre = shape.center if isinstance(shape, Sphere) else shape.point  # type: ignore[union-attr]
            points = transform_points(rot, shifted, np.asarray(centre, dtype=np.float64))
            self._prefix = np.zeros((self.size + 1, 9))
            _pair_products(points, out=self._prefix[1:, :6])
            self._prefix[1:, 6:9] = points
        self._noise = self._noise_variances(self._prefix[1:], min(SIGMA_WINDOW, max(self.size, 1)))
        np.cumsum(self._prefix[1:], axis=0, out=self._prefix[1:])

    @staticmethod
    def _point_terms(shape: Any, rot: FloatArray, shifted: FloatArray, terms: FloatArray) -> None:
        """Fill ``terms`` (n, 10): 6 direction products, g = G^T h (3), h^T h (1)."""
        if isinstance(shape, Point):
            x = transform_points(rot, shifted, shape.point)
            terms[:, 6:9] = x
            terms[:, 9] = np.einsum("na,na->n", x, x)
            return
        assert isinstance(shape, (Edge, Face))
        vector = shape.direction if isinstance(shape, Edge) else shape.normal
        point = transform_points(rot, shifted, shape.point)
        direction = rotate_vectors(rot, vector)
        _pair_products(direction, out=terms[:, :6])
        along = np.einsum("na,na->n", direction, point)
        if isinstance(shape, Edge):
            # g = (I - U U^T) A, h^T h = |A|^2 - (U.A)^2
            np.subtract(point, direction * along[:, None], out=terms[:, 6:9])
            terms[:, 9] = np.einsum("na,na->n", point, point) - along**2
        else:
            # g = N (N.X), h^T h = (N.X)^2
            np.multiply(direction, along[:, None], out=terms[:, 6:9])
            terms[:, 9] = along**2

    def fit(self, starts: IntArray, stops: IntArray, sigma: float) -> WindowFit:
        """Fits of the windows ``[starts[i], stops[i])`` (sample indices, stops > starts)."""
        a = np.asarray(starts, dtype=np.intp)
        b = np.asarray(stops, dtype=np.intp)
        sums = self._prefix[b] - self._prefix[a]
        n = (b - a).astype(np.float64)
        if self.spec.environment == "point":
            return self._fit_point(sums, n, b - a)
        return self._fit_swept(sums, n, b - a, sigma)

    def _fit_point(self, sums: FloatArray, n: FloatArray, samples: IntArray) -> WindowFit:
        kind = self.spec.shape.type
        eye = np.eye(3)[None]
        products = _symmetric(sums[:, :6])
        if kind == "edge":
            normal = n[:, None, None] * eye - products
        elif kind == "face":
            normal = products
        else:
            normal = n[:, None, None] * eye
        b, c = sums[:, 6:9], sums[:, 9]
        values, vectors = np.linalg.eigh(normal)
        # the closed form's pseudo-inverse (`lcest.common.pseudo_inverse`): every direction is
        # fitted, so a window at rest fits below the noise (the point slides along the edge to
        # where the noise turns it least); `_Problem.halves_identifiable` keeps rest out of
        # episodes
        tol = np.maximum(values[:, -1:], 0.0) * 1e-12
        projected = np.einsum("mij,mi->mj", vectors, b)
        safe = np.where(values > tol, values, 1.0)
        explained = np.where(values > tol, projected**2 / safe, 0.0).sum(axis=1)
        sse = np.maximum(c - explained, 0.0)
        if kind == "point":
            identifiable = np.ones(len(n), dtype=bool)
        else:
            identifiable = values[:, 0] / np.maximum(n, 1.0) >= MIN_DIRECTION_SPREAD
        return WindowFit(sse, identifiable, samples)

    def _fit_swept(self, sums: FloatArray, n: FloatArray, samples: IntArray,
                   sigma: float) -> WindowFit:
        safe_n = np.maximum(n, 1.0)
        mean = sums[:, 6:9] / safe_n[:, None]
        scatter = _symmetric(sums[:, :6]) / safe_n[:, None, None] - np.einsum("mi,mj->mij", mean, mean)
        values = np.clip(np.linalg.eigvalsh(scatter), 0.0, None)
        needed = max(MIN_SPATIAL_SPREAD, SPREAD_PER_SIGMA * sigma)
        if self.spec.environment == "plane":
            sse = n * values[:, 0]
            identifiable = np.sqrt(values[:, 1]) >= needed
        else:
            sse = n * (values[:, 0] + values[:, 1])
            identifiable = np.sqrt(values[:, 2]) >= needed
        return WindowFit(sse, identifiable, samples)

    def noise_variances(self) -> tuple[FloatArray, int]:
        """`_noise_variances` of `SIGMA_WINDOW`-sample blocks (computed with the sums)."""
        return self._noise

    def _noise_variances(self, per_sample: FloatArray, window: int) -> tuple[FloatArray, int]:
        """Residual variance (m^2) of each block of ``window`` samples under a model that fits
        any smooth motion, and its degrees of freedom.

        Environment point: the point may drift linearly in time within the block (6 parameters),
        which a free motion's instantaneous best point does to first order, so even fast free
        motion fits to about its noise; a plane or a line is fitted as it is (a swept curve is
        planar to second and straight to first order over a few samples).  The blocks are
        summed directly, with time centred in each, not through the prefix sums: centring
        global time sums would cancel most of their digits.
        """
        blocks = max(self.size // window, 1)
        terms = per_sample[:blocks * window].reshape(blocks, window, -1)
        if self.spec.environment != "point":
            sums = terms.sum(axis=1)
            mean = sums[:, 6:9] / window
            scatter = _symmetric(sums[:, :6]) / window - np.einsum("mi,mj->mij", mean, mean)
            values = np.clip(np.linalg.eigvalsh(scatter), 0.0, None)
            sse = window * (values[:, 0] if self.spec.environment == "plane"
                            else values[:, 0] + values[:, 1])
            dof = self.components * window - self.parameters
            return sse / dof, dof
        t = (np.arange(window) - 0.5 * (window - 1)) / window
        sums = [np.einsum("w,bwc->bc", t**power, terms) for power in range(3)]
        kind = self.spec.shape.type
        eye = np.eye(3)[None]
        weights = [float((t**power).sum()) for power in range(3)]

        def normal(k: int) -> FloatArray:
            products = _symmetric(sums[k][:, :6])
            if kind == "edge":
                return weights[k] * eye - products
            if kind == "face":
                return products
            return np.broadcast_to(weights[k] * eye, (blocks, 3, 3))

        matrix = np.empty((blocks, 6, 6))
        matrix[:, :3, :3], matrix[:, :3, 3:] = normal(0), normal(1)
        matrix[:, 3:, :3], matrix[:, 3:, 3:] = normal(1), normal(2)
        rhs = np.hstack([sums[0][:, 6:9], sums[1][:, 6:9]])
        values, vectors = np.linalg.eigh(matrix)
        # directions the block's motion does not determine are left out, not fitted to noise
        kept = values > window * MIN_DIRECTION_SPREAD
        projected = np.einsum("mij,mi->mj", vectors, rhs)
        explained = np.where(kept, projected**2 / np.where(kept, values, 1.0), 0.0).sum(axis=1)
        dof = self.components * window - kept.sum(axis=1)
        return np.maximum(sums[0][:, 9] - explained, 0.0) / dof, int(np.median(dof))

    def best_feature(self, start: int, stop: int) -> tuple[FloatArray, ...]:
        """The best-fitting feature of ``[start, stop)`` in shifted coordinates: ``(point,)``,
        ``(normal, offset)`` or ``(point, direction)``."""
        sums = self._prefix[stop] - self._prefix[start]
        n = float(stop - start)
        if self.spec.environment == "point":
            kind = self.spec.shape.type
            products = _symmetric(sums[None, :6])[0]
            normal = {"edge": n * np.eye(3) - products, "face": products}.get(kind, n * np.eye(3))
            return (np.linalg.pinv(normal, rcond=1e-12, hermitian=True) @ sums[6:9],)
        mean = sums[6:9] / n
        scatter = _symmetric(sums[None, :6])[0] / n - np.outer(mean, mean)
        vectors = np.linalg.eigh(scatter)[1]
        if self.spec.environment == "plane":
            return (vectors[:, 0], np.array(vectors[:, 0] @ mean))
        return (mean, vectors[:, 2])

    def sse_against(self, starts: IntArray, stops: IntArray,
                    feature: tuple[FloatArray, ...]) -> FloatArray:
        """SSE (m^2) of windows ``[starts, stops)`` against a fixed feature (`best_feature`)."""
        sums = self._prefix[np.asarray(stops)] - self._prefix[np.asarray(starts)]
        n = (np.asarray(stops) - np.asarray(starts)).astype(np.float64)
        if self.spec.environment == "point":
            (point,) = feature
            kind = self.spec.shape.type
            products = _symmetric(sums[:, :6])
            eye = np.eye(3)[None]
            normal = {"edge": n[:, None, None] * eye - products, "face": products}.get(
                kind, n[:, None, None] * eye)
            quadratic = np.einsum("i,mij,j->m", point, normal, point)
            return np.maximum(sums[:, 9] - 2.0 * sums[:, 6:9] @ point + quadratic, 0.0)
        moments = _symmetric(sums[:, :6])
        if self.spec.environment == "plane":
            normal_vector, offset = feature
            h = float(offset)
            value = (np.einsum("i,mij,j->m", normal_vector, moments, normal_vector)
                     - 2.0 * h * sums[:, 6:9] @ normal_vector + h * h * n)
            return np.maximum(value, 0.0)
        point, direction = feature
        projector = np.eye(3) - np.outer(direction, direction)
        value = (np.einsum("ij,mji->m", projector, moments)
                 - 2.0 * sums[:, 6:9] @ (projector @ point) + n * float(point @ projector @ point))
        return np.maximum(value, 0.0)

    def centroid(self, start: int, stop: int) -> FloatArray:
        """World position (m) of the mean swept point of ``[start, stop)`` (plane, line): the
        pivot of a plane's offset std.  Environment points need none: the log's mean link
        origin is returned."""
        if self.spec.environment == "point":
            return np.asarray(self.origin, dtype=np.float64)
        sums = self._prefix[stop] - self._prefix[start]
        return np.asarray(sums[6:9] / max(stop - start, 1) + self.origin, dtype=np.float64)

    def sse(self, start: int, stop: int) -> float:
        """Minimised SSE (m^2) of one window ``[start, stop)``."""
        return float(self.fit(np.array([start]), np.array([stop]), 1.0).sse[0])


def window_samples(min_samples: int) -> int:
    """Samples per fit window: half the shortest episode, at least `MIN_WINDOW`."""
    return max(MIN_WINDOW, min_samples // 2)


def robust_sigma(costs: WindowCosts, window: int) -> float:
    """sigma (m) of the distance residual, robustly from the log itself (module docstring).

    The lower quartile of the residual variances of windows of ``window`` samples that
    determine a stationary contact, over the same quartile of ``chi2(dof) / dof``: unbiased
    while at least a quarter of those windows are in contact.  A log mostly in free motion has
    few such windows and their quartile is far above the noise, so the estimate is capped at
    `SIGMA_CAP` times the same quartile of `SIGMA_WINDOW`-sample blocks fitted with a drifting
    point (`WindowCosts.noise_variances`), which fit free motion about as well as contact.
    """
    if costs.size < window:
        raise SolverError(None, f"contact {costs.spec.name}: {costs.size} samples are too few to "
                          f"segment (need at least {window})")
    starts = np.arange(0, costs.size - window + 1, max(window // 2, 1))
    fit = costs.fit(starts, starts + window, 1.0)
    stationary = fit.sse[fit.identifiable] / (costs.components * window - costs.parameters)
    drifting, dof = costs.noise_variances()
    cap = SIGMA_CAP * _quartile_sigma(drifting, dof)
    if len(stationary) == 0:
        return cap
    return min(_quartile_sigma(stationary, costs.components * window - costs.parameters), cap)


def _quartile_sigma(variances: FloatArray, dof: int) -> float:
    """sigma from the `SIGMA_QUANTILE` quantile of residual variances with ``dof`` each."""
    from scipy.special import gammaincinv  # the chi2 quantile without importing scipy.stats

    quantile = float(np.quantile(variances, SIGMA_QUANTILE))
    chi2_quantile = 2.0 * float(gammaincinv(0.5 * dof, SIGMA_QUANTILE))
    return math.sqrt(max(quantile / (chi2_quantile / dof), 0.0))


# ----------------------------------------------------------------------------------------------
# The search


@dataclass(frozen=True)
class _Problem:
    costs: WindowCosts
    sigma: float
    free_cost: float  # per sample, units of SSE / sigma^2
    penalty: float  # per episode, same units
    min_samples: int

    def segment_cost(self, kind: Kind, starts: IntArray, stops: IntArray) -> FloatArray:
        """Cost of segments ``[starts, stops)`` labelled ``kind`` (inf where not allowed)."""
        starts = np.asarray(starts, dtype=np.intp)
        stops = np.asarray(stops, dtype=np.intp)
        length = (stops - starts).astype(np.float64)
        if kind == "free":
            return np.where(length >= 0, self.free_cost * length, np.inf)
        out = np.full(len(starts), np.inf)
        ok = (stops - starts) >= self.min_samples
        if ok.any():
            fit = self.costs.fit(starts[ok], stops[ok], self.sigma)
            value = fit.sse / self.sigma**2 + self.penalty
            out[ok] = np.where(fit.identifiable & self.halves_identifiable(starts[ok], stops[ok]),
                               value, np.inf)
        return out

    def halves_identifiable(self, starts: IntArray, stops: IntArray) -> NDArray[np.bool_]:
        """Whether each half of every window determines the contact on its own.

        An episode must be identifiable throughout, not only as a whole: a stretch at rest fits
        any point on the edge (any plane through the point) to below the noise, so rest joined
        to a short approach or release would otherwise pass as an episode, identifiable only
        thanks to the approach's turn.
        """
        middle = (starts + stops) // 2
        first = self.costs.fit(starts, middle, self.sigma).identifiable
        return first & self.costs.fit(middle, stops, self.sigma).identifiable


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(first, last + 1) index pairs of the runs of True in ``mask``."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(edges[i]), int(edges[i + 1])) for i in range(0, len(edges), 2)]


def _split_candidates(problem: _Problem, start: int, stop: int, step: int, depth: int,
                      out: list[int]) -> None:
    """Binary segmentation of ``[start, stop)``: add the best split while it beats the penalty.

    Splits may fall anywhere (a step from either end): a run of fitting windows can begin with
    the last samples of an approach, and the split that cuts them off leaves a piece too short
    for an episode, which the programme then labels free.
    """
    if depth >= MAX_SPLIT_DEPTH or stop - start < 2 * step:
        return
    splits = np.arange(start + step, stop - step + 1, step)
    if len(splits) == 0:
        return
    costs = problem.costs
    whole = costs.sse(start, stop)
    left = costs.fit(np.full(len(splits), start), splits, problem.sigma).sse
    right = costs.fit(splits, np.full(len(splits), stop), problem.sigma).sse
    gain = (whole - left - right) / problem.sigma**2
    best = int(np.argmax(gain))
    if gain[best] <= problem.penalty:
        return
    split = int(splits[best])
    out.append(split)
    _split_candidates(problem, start, split, step, depth + 1, out)
    _split_candidates(problem, split, stop, step, depth + 1, out)


def _candidates(problem: _Problem, window: int) -> IntArray:
    """Sample indices where a boundary may lie (0 and n included), step 1 of the search."""
    n = problem.costs.size
    step = max(window // 2, 1)
    starts = np.arange(0, max(n - window, 0) + 1, step)
    fit = problem.costs.fit(starts, starts + window, problem.sigma)
    fits = fit.sse / problem.sigma**2 < problem.free_cost * window
    found = [0, n]
    for first, last in _runs(fits):
        run_start, run_stop = int(starts[first]), int(starts[last - 1] + window)
        if last == len(starts):
            run_stop = n
        found += [run_start, run_stop]
        _split_candidates(problem, run_start, run_stop, step, 0, found)
    return np.unique(np.clip(np.asarray(found, dtype=np.intp), 0, n))


def _programme(problem: _Problem, candidates: IntArray) -> list[tuple[int, int, Kind]]:
    """Optimal labelling over the candidate boundaries (exact dynamic programme, O(K^2))."""
    count = len(candidates)
    best = np.full(count, np.inf)
    best[0] = 0.0
    back = np.zeros(count, dtype=np.intp)
    label: list[Kind] = ["free"] * count
    for j in range(1, count):
        previous = candidates[:j]
        stops = np.full(j, candidates[j])
        free = best[:j] + problem.segment_cost("free", previous, stops)
        contact = best[:j] + problem.segment_cost("contact", previous, stops)
        i_free, i_contact = int(np.argmin(free)), int(np.argmin(contact))
        if contact[i_contact] < free[i_free]:
            best[j], back[j], label[j] = contact[i_contact], i_contact, "contact"
        else:
            best[j], back[j], label[j] = free[i_free], i_free, "free"
    pieces: list[tuple[int, int, Kind]] = []
    j = count - 1
    while j > 0:
        i = int(back[j])
        pieces.append((int(candidates[i]), int(candidates[j]), label[j]))
        j = i
    return _merge_free(pieces[::-1])


def _merge_free(pieces: list[tuple[int, int, Kind]]) -> list[tuple[int, int, Kind]]:
    """Neighbouring free pieces as one; empty pieces dropped."""
    merged: list[tuple[int, int, Kind]] = []
    for start, stop, kind in pieces:
        if stop <= start:
            continue
        if merged and kind == "free" and merged[-1][2] == "free":
            merged[-1] = (merged[-1][0], stop, "free")
        else:
            merged.append((start, stop, kind))
    return merged


def _refine(problem: _Problem, pieces: list[tuple[int, int, Kind]],
            reach: int) -> list[tuple[int, int, Kind]]:
    """Move every boundary to the best sample within ``reach`` of it (step 3 of the search)."""
    pieces = list(pieces)
    for _ in range(REFINE_PASSES):
        moved = False
        for k in range(len(pieces) - 1):
            (a, x, left), (_, b, right) = pieces[k], pieces[k + 1]
            low = max(a + (problem.min_samples if left == "contact" else 0), x - reach)
            high = min(b - (problem.min_samples if right == "contact" else 0), x + reach)
            if high <= low:
                continue
            trial = np.arange(low, high + 1)
            total = (problem.segment_cost(left, np.full(len(trial), a), trial)
                     + problem.segment_cost(right, trial, np.full(len(trial), b)))
            if not np.isfinite(total).any():
                continue
            best = int(trial[int(np.argmin(total))])
            if best != x:
                pieces[k], pieces[k + 1] = (a, best, left), (best, b, right)
                moved = True
        pieces = _merge_free(pieces)
        if not moved:
            break
    return pieces


def _consistent(problem: _Problem, start: int, stop: int, window: int,
                depth: int = 0) -> list[tuple[int, int]]:
    """The parts of a contact piece in which every window fits the piece's own feature.

    A piece's total cost can hide a stretch that does not fit it: samples at rest fit any point
    on the edge almost exactly, so a rest after a release makes the release look like part of an
    episode.  So the residual of every window of ``window`` samples (at a step of a quarter
    window) is measured against the piece's best feature, in O(1) from the prefix sums; windows
    above `FREE_RATIO` sigma are cut out and what remains is checked again (feature re-fitted)
    as long as it keeps the minimum length and is identifiable.
    """
    if stop - start < problem.min_samples or depth > MAX_SPLIT_DEPTH:
        return []
    costs = problem.costs
    if not np.isfinite(problem.segment_cost("contact", np.array([start]), np.array([stop]))[0]):
        return []
    feature = costs.best_feature(start, stop)
    width = min(window, stop - start)
    starts = np.arange(start, stop - width + 1, max(width // 4, 1))
    sse = costs.sse_against(starts, starts + width, feature)
    limit = (FREE_RATIO * problem.sigma) ** 2 * costs.components * width
    good = sse <= limit
    if good.all():
        return [(start, stop)]
    parts: list[tuple[int, int]] = []
    for first, last in _runs(good):
        part_start = start if first == 0 else int(starts[first])
        part_stop = stop if last == len(starts) else int(starts[last - 1] + width)
        parts += _consistent(problem, part_start, part_stop, window, depth + 1)
    return parts


def _check_pieces(problem: _Problem, pieces: list[tuple[int, int, Kind]],
                  window: int) -> list[tuple[int, int, Kind]]:
    """`_consistent` on every contact piece; what it cuts out becomes free motion."""
    out: list[tuple[int, int, Kind]] = []
    for start, stop, kind in pieces:
        if kind == "free":
            out.append((start, stop, kind))
            continue
        cursor = start
        parts = _consistent(problem, start, stop, window)
        for k, (part_start, part_end) in enumerate(parts):
            stop_here = part_end
            # neighbouring parts around one misfitting window overlap: meet half way
            if k + 1 < len(parts) and parts[k + 1][0] < part_end:
                stop_here = (parts[k + 1][0] + part_end) // 2
                parts[k + 1] = (stop_here, parts[k + 1][1])
            out += [(cursor, max(part_start, cursor), "free"),
                    (max(part_start, cursor), stop_here, "contact")]
            cursor = stop_here
        out.append((cursor, stop, "free"))
    return _merge_free(out)


# ----------------------------------------------------------------------------------------------
# Which contact-like stretches are episodes


def misfit_decides(geometry_source: str) -> bool:
    """Whether a failed misfit test makes a contact-like stretch free motion.

    ``geometry_source`` is the contact's `lcest.geometry_std` source.  Yes, unless the geometry
    file states the shape is a measurement not yet fitted (``prior:`` and no calibrated
    ``covariance:``, `GEOMETRY_PRIOR`): with the shape taken as exact, or calibrated (its fit
    passed the same test on contact logs), residuals smooth in time mean motion that only kept
    the shape near one point; with a shape known to centimetres they are what every real episode
    shows, and its boundaries are what ``lcest calibrate`` needs.
    """
    from lcest.geometry_std import GEOMETRY_PRIOR

    return geometry_source != GEOMETRY_PRIOR


def _geometry_source(spec: ContactSpec) -> str:
    """``spec``'s geometry uncertainty source: prior, calibrated or exact."""
    from lcest.geometry_std import GEOMETRY_EXACT, geometry_uncertainty

    uncertainty = geometry_uncertainty(spec)
    return GEOMETRY_EXACT if uncertainty is None else uncertainty.source


def _reject_unconfirmed(
    pieces: list[tuple[int, int, Kind]],
    estimates: list[LogEstimate | None],
    times: FloatArray,
    geometry_source: str,
) -> tuple[list[tuple[int, int, Kind]], list[LogEstimate | None], list[ContactLike]]:
    """Contact pieces whose residuals fail the misfit test become free motion when the test
    decides (`misfit_decides`); returns the pieces, their estimates (None for free ones) and
    the stretches rejected."""
    if not misfit_decides(geometry_source):
        return pieces, estimates, []
    kept: list[tuple[int, int, Kind]] = []
    kept_estimates: list[LogEstimate | None] = []
    rejected: list[ContactLike] = []
    for (start, stop, piece_kind), piece_estimate in zip(pieces, estimates, strict=True):
        kind, result = piece_kind, piece_estimate
        fit = None if result is None else result.contacts[0].fit
        if kind == "contact" and fit is not None and not fit.consistent:
            rejected.append(ContactLike(start, stop, float(times[start]), float(times[stop - 1]),
                                        fit.statistic, fit.smooth_rms, geometry_source))
            kind, result = "free", None
        if kind == "free" and kept and kept[-1][2] == "free":
            kept[-1] = (kept[-1][0], stop, "free")
            continue
        kept.append((start, stop, kind))
        kept_estimates.append(result)
    return kept, kept_estimates, rejected


# ----------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class Segment:
    """A stretch of the log: ``kind`` free or contact, samples ``[start_index, stop_index)``,
    times in seconds from the first sample of the log (``end_s`` is the last sample's time),
    and the index of its episode (None for free motion)."""

    kind: Kind
    start_index: int
    stop_index: int
    start_s: float
    end_s: float
    episode: int | None

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, **_span_json(self), "episode": self.episode}


def _span_json(span: Segment | ContactLike) -> dict[str, Any]:
    """The JSON of a stretch's times (s) and samples ``[start_index, stop_index)``."""
    return {"start": span.start_s, "end": span.end_s, "start_index": span.start_index,
            "stop_index": span.stop_index, "samples": span.stop_index - span.start_index}


@dataclass(frozen=True)
class ContactLike:
    """A stretch the search took for a contact whose residuals failed the misfit test with a
    geometry the test decides for (`misfit_decides`): free motion, not an episode.  Samples
    ``[start_index, stop_index)``, times in seconds as `Segment`'s, the test's ``statistic``
    (standard-normal z) and ``smooth_rms`` (m), and the contact's ``geometry_source`` (exact or
    calibrated)."""

    start_index: int
    stop_index: int
    start_s: float
    end_s: float
    statistic: float
    smooth_rms: float
    geometry_source: str

    def note(self) -> str:
        """The warning that says what was set aside and why."""
        from lcest.geometry_std import GEOMETRY_EXACT

        why = ("the geometry states no uncertainty; if it was measured by hand, give the "
               "contact a prior: (as for lcest calibrate) to keep such stretches as unconfirmed "
               "episodes" if self.geometry_source == GEOMETRY_EXACT else "the geometry is "
               "calibrated")
        return (f"contact-like motion at {self.start_s:.3f}-{self.end_s:.3f} s "
                f"({self.stop_index - self.start_index} samples), residuals not white "
                f"(misfit z {self.statistic:.1f}, smooth part {self.smooth_rms * 1e3:.2g} mm): "
                f"not an episode ({why})")

    def to_json(self) -> dict[str, Any]:
        return {**_span_json(self), "statistic": float(self.statistic),
                "smooth_rms": float(self.smooth_rms)}


@dataclass(frozen=True)
class Episode:
    """One contact episode and its estimate (`LogEstimate` of its window, with ``episode`` set)."""

    span: EpisodeSpan
    contact: str
    start_index: int
    stop_index: int
    estimate: LogEstimate
    rms_ratio: float  # rms residual per component over sigma of the segmentation

    @property
    def confirmed(self) -> bool | None:
        """Whether the episode's own residuals pass the misfit test of its estimate
        (`lcest.fit`, the lag-1 whiteness test): True for a stationary contact with the right
        geometry (false alarms at the test's ``ALPHA``); False for *contact-like motion, not
        confirmed*, kept only with a geometry stated as measured (`misfit_decides`; otherwise
        the stretch is free motion, `ContactLike`): every real episode with a geometry that
        does not fit leaves smooth residuals, and so does free motion that kept the contact
        shape near one point (see `unconfirmed_warning`); None when the test did not run."""
        fit = self.estimate.contacts[0].fit
        return None if fit is None else fit.consistent

    def to_json(self) -> dict[str, Any]:
        out = self.span.to_json()
        out.update({"contact": self.contact, "start_index": self.start_index,
                    "stop_index": self.stop_index, "rms_ratio": self.rms_ratio,
                    "confirmed": self.confirmed,
                    "estimate": self.estimate.contacts[0].to_json()})
        return out


def unconfirmed_warning(episodes: Sequence[Episode]) -> str | None:
    """The warning for episodes whose residuals fail the misfit test (`Episode.confirmed`), or
    None when there are none.

    Only a geometry stated as measured, not fitted (`misfit_decides` false) keeps such episodes:
    with it every real episode fails the test, and its boundaries are what ``lcest calibrate``
    needs.  Free motion that only looks stationary (the PUMA forearm turned in one plane about
    the joint-3 axis, its edge within the noise of one point) fails it too, so when only some
    episodes fail they are most likely not contacts; when all do, the geometry is the likely
    cause.
    """
    failed = [e.span.index for e in episodes if e.confirmed is False]
    if not failed:
        return None
    names = ", ".join(str(i) for i in failed)
    plural = len(failed) != 1
    if len(failed) == len(episodes) and len(episodes) > 1:
        cause = ("every episode fails it, so the geometry most likely does not fit: run "
                 "lcest calibrate on the episodes")
    else:
        kept = "they stay episodes" if plural else "it stays an episode"
        cause = (f"the geometry file gives the contact a prior (a measured shape), so {kept}: "
                 "either the geometry does not fit (then every real episode fails: run lcest "
                 "calibrate) or free motion kept the contact shape near one point (not a "
                 "contact)")
    return (f"episode{'s' * plural} {names}: contact-like motion, not confirmed: "
            f"{'their' if plural else 'its'} residuals fail the misfit test "
            f"(smooth in time); {cause}")


@dataclass(frozen=True)
class Segmentation:
    """Episodes and free stretches of one contact in one log."""

    log: str
    topic: str | None
    contact: str
    samples: int
    duration_s: float
    sigma: float  # metres
    sigma_source: str  # "given" | "windows"
    penalty: float  # per episode, units of SSE / sigma^2
    free_ratio: float
    min_samples: int
    window: int
    segments: tuple[Segment, ...]
    episodes: tuple[Episode, ...]
    # the contact's geometry uncertainty source (`lcest.geometry_std`): decides whether a failed
    # misfit test rejects a stretch (`misfit_decides`)
    geometry_source: str = "exact"
    rejected: tuple[ContactLike, ...] = ()  # contact-like stretches that are free motion
    warnings: tuple[str, ...] = ()

    def groups(self) -> list[list[int]]:
        """Episode indices per group (groups numbered by their first episode)."""
        members: dict[int, list[int]] = {}
        for episode in self.episodes:
            members.setdefault(episode.span.group, []).append(episode.span.index)
        return [members[g] for g in sorted(members)]

    def to_json(self) -> dict[str, Any]:
        return {
            "log": self.log,
            "topic": self.topic,
            "contact": self.contact,
            "samples": self.samples,
            "duration": self.duration_s,
            "sigma": self.sigma,
            "sigma_source": self.sigma_source,
            "penalty": self.penalty,
            "free_ratio": self.free_ratio,
            "min_samples": self.min_samples,
            "window_samples": self.window,
            "segments": [s.to_json() for s in self.segments],
            "episodes": [e.to_json() for e in self.episodes],
            "groups": [{"index": i, "episodes": g} for i, g in enumerate(self.groups())],
            "geometry_uncertainty": self.geometry_source,
            "misfit_decides": misfit_decides(self.geometry_source),
            "rejected": [r.to_json() for r in self.rejected],
            "warnings": list(self.warnings),
        }


def _same_feature(first: LogEstimate, second: LogEstimate,
                  pivots: tuple[FloatArray, FloatArray] | None = None) -> bool:
    """Whether two episodes touched the same environment feature within `GROUP_STDS` combined std.

    Points: every world axis within the combined std.  Planes: normals within the combined tilt
    std, and the two planes' heights at the midpoint of their ``pivots`` (the centroids of the
    swept points, where each offset std holds; world metres) within the combined std there.
    Lines: directions within the combined tilt std and each line's point within the combined
    shift std of the other line.
    """
    a, b = first.contacts[0], second.contacts[0]
    combined = np.sqrt(a.std**2 + b.std**2)
    if not np.isfinite(combined).all():
        return False
    if a.position is not None and b.position is not None:
        return bool(np.all(np.abs(a.position - b.position) <= GROUP_STDS * combined))
    if a.plane is not None and b.plane is not None:
        angle = math.acos(float(np.clip(a.plane[0] @ b.plane[0], -1.0, 1.0)))
        if angle > GROUP_STDS * float(np.hypot(combined[0], combined[1])):
            return False
        if pivots is None:
            return abs(a.plane[1] - b.plane[1]) <= GROUP_STDS * float(combined[2])
        middle = 0.5 * (pivots[0] + pivots[1])
        gap = float((a.plane[1] - a.plane[0] @ middle) - (b.plane[1] - b.plane[0] @ middle))
        lever = [float(np.linalg.norm(middle - pivot)) for pivot in pivots]
        variance = sum(float(e.std[2]) ** 2 + (arm * float(max(e.std[0], e.std[1]))) ** 2
                       for e, arm in zip((a, b), lever, strict=True))
        return abs(gap) <= GROUP_STDS * math.sqrt(variance)
    if a.line is not None and b.line is not None:
        angle = math.acos(float(np.clip(abs(a.line[1] @ b.line[1]), 0.0, 1.0)))
        offset = b.line[0] - a.line[0]
        distance = float(np.linalg.norm(offset - a.line[1] * (offset @ a.line[1])))
        return (angle <= GROUP_STDS * float(np.hypot(combined[0], combined[1]))
                and distance <= GROUP_STDS * float(np.hypot(combined[2], combined[3])))
    return False


def _merge_same_feature(
    pieces: list[tuple[int, int, Kind]],
    estimate: Callable[[int, int], LogEstimate],
    centroid: Callable[[int, int], FloatArray],
) -> tuple[list[tuple[int, int, Kind]], list[LogEstimate | None]]:
    """Estimate the contact pieces; join neighbours without free motion between them whose
    estimates agree (`_same_feature`): one stationary contact, cut only because with tens of
    thousands of samples the penalty no longer covers the model's small imperfections (the
    sweep-dependent errors-in-variables bias).  A slip moves the point by far more than the std.
    Returns the pieces and their estimates (None for free pieces)."""
    results: list[LogEstimate | None] = [
        estimate(a, b) if kind == "contact" else None for a, b, kind in pieces]
    k = 0
    while k + 1 < len(pieces):
        first, second = results[k], results[k + 1]
        pivots = (centroid(*pieces[k][:2]), centroid(*pieces[k + 1][:2]))
        if first is not None and second is not None and _same_feature(first, second, pivots):
            pieces[k:k + 2] = [(pieces[k][0], pieces[k + 1][1], "contact")]
            results[k:k + 2] = [estimate(pieces[k][0], pieces[k][1])]
        else:
            k += 1
    return pieces, results


def group_episodes(estimates: Sequence[LogEstimate],
                   pivots: Sequence[FloatArray] | None = None) -> list[int]:
    """Group index per episode: episodes at the same feature (`_same_feature`, with each
    episode's swept-point centroid as pivot when given), transitively, share a group; groups are
    numbered in the order of their first episode."""
    parent = list(range(len(estimates)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(len(estimates)):
        for j in range(i + 1, len(estimates)):
            pair = None if pivots is None else (pivots[i], pivots[j])
            if _same_feature(estimates[i], estimates[j], pair):
                parent[root(j)] = root(i)
    numbers: dict[int, int] = {}
    return [numbers.setdefault(root(i), len(numbers)) for i in range(len(estimates))]


# ----------------------------------------------------------------------------------------------
# Entry points


@dataclass(frozen=True)
class SegmentOptions:
    """How to segment: the estimate options (reader, contact, window, sigma) and the shortest
    episode in seconds."""

    estimate: EstimateOptions | None = None
    min_duration_s: float = DEFAULT_MIN_DURATION_S


def _rate_hz(stamps_ns: NDArray[np.int64]) -> float:
    if len(stamps_ns) < 2:
        return 1.0
    period = float(np.median(np.diff(stamps_ns))) * 1e-9
    return 1.0 / period if period > 0 else 1.0


def segment_contact(
    joint_log: JointLog,
    geometry: Geometry,
    contact: ContactSpec,
    options: SegmentOptions | None = None,
    *,
    origin_ns: int | None = None,
) -> Segmentation:
    """Episodes of ``contact`` in ``joint_log`` (read and windowed), each estimated.

    Times are seconds from ``origin_ns`` (default: the first sample), the clock of
    ``lcest estimate --start/--end``.  Raises `SolverError` for contacts without a closed form
    and logs too short to segment.
    """
    from lcest.estimate import EstimateOptions, estimate_joint_log

    options = options or SegmentOptions()
    estimate_options = replace(options.estimate or EstimateOptions(), contact=contact.name,
                               start_s=None, end_s=None)
    if not (math.isfinite(options.min_duration_s) and options.min_duration_s >= 0):
        raise LcestError(None, [Setting("min_duration_s"),
                                f" must be >= 0 seconds, got {options.min_duration_s}"])
    robot = geometry.require_robot()
    q = robot.configurations(joint_log, geometry.joint_names)
    rotations, translations = robot.frame_poses(contact.link, q)
    costs = WindowCosts(contact, rotations, translations)
    del rotations, translations
    rate = _rate_hz(joint_log.stamps_ns)
    min_samples = max(MIN_WINDOW, math.ceil(options.min_duration_s * rate))
    window = window_samples(min_samples)
    sigma = estimate_options.sigma if estimate_options.sigma is not None else contact.sigma
    if sigma is not None:
        sigma_source = "given"
        if costs.size < window:
            raise SolverError(None, f"contact {contact.name}: {costs.size} samples are too few "
                              f"to segment (need at least {window})")
    else:
        sigma_source = "windows"
        sigma = robust_sigma(costs, window)
    warnings: list[str] = list(joint_log.warnings)
    if not sigma > 0:
        # noise-free data: any positive floor keeps the costs finite; misfits are still infinite
        sigma = 1e-12
        warnings.append("the residuals of short windows are zero (noise-free data); sigma set "
                        "to 1e-12 m")
    problem = _Problem(
        costs=costs,
        sigma=float(sigma),
        free_cost=FREE_RATIO**2 * costs.components,
        penalty=(costs.parameters + 1) * math.log(max(costs.size, 2)),
        min_samples=min_samples,
    )
    candidates = _candidates(problem, window)
    pieces = _refine(problem, _programme(problem, candidates), reach=window)
    pieces = _refine(problem, _check_pieces(problem, pieces, window), reach=window)
    log.info("contact %s: %d candidate boundaries, %d pieces, sigma %.3g mm (%s)", contact.name,
             len(candidates), len(pieces), problem.sigma * 1e3, sigma_source)

    origin = int(joint_log.stamps_ns[0]) if origin_ns is None else origin_ns
    times = (joint_log.stamps_ns - origin).astype(np.float64) * 1e-9

    def estimate_piece(start: int, stop: int) -> LogEstimate:
        return estimate_joint_log(joint_log.take(np.arange(start, stop)), geometry,
                                  estimate_options)

    pieces, piece_estimates = _merge_same_feature(pieces, estimate_piece, costs.centroid)
    geometry_source = _geometry_source(contact)
    pieces, piece_estimates, rejected = _reject_unconfirmed(pieces, piece_estimates, times,
                                                            geometry_source)
    estimates: list[LogEstimate] = []
    spans: list[tuple[int, int, float]] = []
    for (start, stop, _), result in zip(pieces, piece_estimates, strict=True):
        if result is None:
            continue
        estimates.append(result)
        sse = costs.sse(start, stop)
        rms = math.sqrt(sse / max(costs.components * (stop - start), 1))
        spans.append((start, stop, rms / problem.sigma))
    pivots = [costs.centroid(start, stop) for start, stop, _ in spans]
    groups = group_episodes(estimates, pivots)
    episodes: list[Episode] = []
    for index, ((start, stop, ratio), result, group) in enumerate(
            zip(spans, estimates, groups, strict=True)):
        span = EpisodeSpan(index=index, start_s=float(times[start]), end_s=float(times[stop - 1]),
                           samples=stop - start, group=group)
        episodes.append(Episode(span, contact.name, start, stop,
                                replace(result, episode=span), ratio))
    warnings.extend(stretch.note() for stretch in rejected)
    unconfirmed = unconfirmed_warning(episodes)
    if unconfirmed is not None:
        warnings.append(unconfirmed)
    segments: list[Segment] = []
    episode_index = 0
    for start, stop, kind in pieces:
        number = None
        if kind == "contact":
            number, episode_index = episode_index, episode_index + 1
        segments.append(Segment(kind, start, stop, float(times[start]), float(times[stop - 1]),
                                number))
    return Segmentation(
        log=joint_log.source.path,
        topic=joint_log.source.topic,
        contact=contact.name,
        samples=len(joint_log),
        duration_s=float(times[-1] - times[0]) if len(times) else 0.0,
        sigma=problem.sigma,
        sigma_source=sigma_source,
        penalty=problem.penalty,
        free_ratio=FREE_RATIO,
        min_samples=min_samples,
        window=window,
        segments=tuple(segments),
        episodes=tuple(episodes),
        geometry_source=geometry_source,
        rejected=tuple(rejected),
        warnings=tuple(warnings),
    )


def segment_joint_log(
    joint_log: JointLog,
    geometry: Geometry,
    options: SegmentOptions | None = None,
    *,
    origin_ns: int | None = None,
) -> list[Segmentation]:
    """`segment_contact` for every selected contact (``options.estimate.contact`` or all)."""
    from lcest.estimate import EstimateOptions, selected_contacts

    options = options or SegmentOptions()
    name = (options.estimate or EstimateOptions()).contact
    results = []
    for contact in selected_contacts(geometry, name):
        try:
            results.append(segment_contact(joint_log, geometry, contact, options,
                                           origin_ns=origin_ns))
        except SolverError as exc:
            prefix = f"contact {contact.name}: "
            message = exc.message if exc.message.startswith(prefix) else prefix + exc.message
            raise SolverError(joint_log.source.path, message) from None
    return results


def read_for_segmenting(path: str, options: SegmentOptions | None = None) -> tuple[JointLog, int]:
    """The log at ``path`` cut to ``options.estimate``'s --start/--end, and the stamp (ns) of
    the whole log's first sample, from which episode times are measured."""
    from lcest.estimate import EstimateOptions, load_window, window_words
    from lcest.formats import read_log

    estimate_options = (options or SegmentOptions()).estimate or EstimateOptions()
    whole = read_log(path, estimate_options.read)
    if len(whole) == 0:
        return load_window(path, estimate_options), 0  # raises its "no samples" error
    joint_log = whole.window(estimate_options.start_s, estimate_options.end_s)
    if len(joint_log) == 0:
        raise LcestError(path, ["no samples between ", *window_words(estimate_options),
                                f" (the log spans 0 to {whole.duration_s:.3f} s)"])
    return joint_log, int(whole.stamps_ns[0])


def segment_log(
    path: str,
    geometry: Geometry,
    options: SegmentOptions | None = None,
) -> list[Segmentation]:
    """Read ``path`` (cut to ``options.estimate``'s --start/--end) and segment it.

    Times stay measured from the first sample of the whole log, so an episode's ``start`` and
    ``end`` given to ``lcest estimate --start/--end`` select exactly its samples.
    """
    joint_log, origin = read_for_segmenting(path, options)
    return segment_joint_log(joint_log, geometry, options, origin_ns=origin)


def episode_estimates(
    paths: Sequence[str],
    geometry: Geometry,
    options: SegmentOptions | None = None,
) -> Iterator[LogEstimate]:
    """``lcest estimate --segments auto``: one `LogEstimate` per episode of every log, in order.

    Each has ``episode`` set and one contact.  A log without an episode gives one result without
    contacts that says so in its warnings; a log that fails gives one with ``error`` set (as
    `lcest.estimate.estimate_many` does), so batch runs go on.
    """
    for path in paths:
        try:
            segmentations = segment_log(path, geometry, options)
        except LcestError as exc:
            yield LogEstimate(log=path, topic=None, samples_used=0, contacts=(), error=str(exc),
                              failure=exc)
            continue
        found = False
        for segmentation in segmentations:
            for episode in segmentation.episodes:
                found = True
                yield replace(episode.estimate, log=path)
        if not found:
            first = segmentations[0]
            names = ", ".join(s.contact for s in segmentations)
            rejected = sum(len(s.rejected) for s in segmentations)
            aside = "" if not rejected else (
                f"; {rejected} contact-like stretch{'es' * (rejected != 1)} failed the misfit "
                "test (see the notes)")
            yield LogEstimate(
                log=path, topic=first.topic, samples_used=first.samples, contacts=(),
                warnings=(*first.warnings, f"{NO_EPISODE}: no stretch of the log is consistent "
                          f"with one stationary contact ({names}){aside}"),
            )


#: Warning (and quality-gate reason) of a log in which segmenting found no contact episode.
NO_EPISODE = "no contact episode found"


def format_segmentations(results: Sequence[Segmentation]) -> str:
    """The human table of ``lcest segment``: the timeline, then each episode's estimate."""
    from lcest.report import format_contact

    blocks = []
    for result in results:
        source = "given" if result.sigma_source == "given" else "from short windows"
        groups = len(result.groups())
        lines = [
            f"{result.log}  contact {result.contact}: {result.samples} samples over "
            f"{result.duration_s:.3f} s, sigma {result.sigma * 1e3:.3f} mm ({source}); "
            f"{len(result.episodes)} episode{'s' * (len(result.episodes) != 1)} in {groups} "
            f"group{'s' * (groups != 1)}"
        ]
        for segment in result.segments:
            inside = [r for r in result.rejected
                      if segment.start_index <= r.start_index and r.stop_index <= segment.stop_index]
            what = "free motion" + "".join(
                f", contact-like at {r.start_s:.3f}-{r.end_s:.3f} s (not an episode)"
                for r in inside) if segment.episode is None else (
                f"episode {segment.episode} (group "
                f"{result.episodes[segment.episode].span.group})"
                + (", contact-like motion, not confirmed"
                   if result.episodes[segment.episode].confirmed is False else ""))
            lines.append(f"  {segment.start_s:10.3f} - {segment.end_s:10.3f} s  "
                         f"{segment.stop_index - segment.start_index:8d} samples  {what}")
        for episode in result.episodes:
            span = episode.span
            lines.append("")
            lines.append(f"  episode {span.index}: "
                         + spell(Setting("start_s", float(_floor_us(span.start_s))), " ",
                                 Setting("end_s", float(_ceil_us(span.end_s))))
                         + " "
                         f"({span.samples} samples, group {span.group}, rms residual "
                         f"{episode.rms_ratio:.2f} sigma)")
            lines.extend("  " + line for line in format_contact(episode.estimate.contacts[0]))
        lines.extend(f"  warning: {w}" for w in result.warnings)
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _floor_us(seconds: float) -> str:
    """``seconds`` rounded down to the microsecond: as ``--start`` it keeps the episode's first
    sample (a shorter figure than the float's repr, the same samples at any rate below 1 MHz)."""
    value = math.floor(seconds * 1e6) / 1e6
    if value > seconds:
        value -= 1e-6
    return f"{value:.6f}".rstrip("0").rstrip(".")


def _ceil_us(seconds: float) -> str:
    """``seconds`` rounded up to the microsecond (for ``--end``, see `_floor_us`)."""
    value = math.ceil(seconds * 1e6) / 1e6
    if value < seconds:
        value += 1e-6
    return f"{value:.6f}".rstrip("0").rstrip(".")

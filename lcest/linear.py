"""Closed-form contact solutions from running sums (the paper's "eigenvalue method").

Every linear shape/environment pair reduces to sums over samples that are updated chunk by chunk
in one vectorised pass and never grow with the number of samples:

* environment **point** (edge, face or robot point against it): each sample gives ``G_i p ~= h_i``.
  The normal equations use ``S = sum G^T G`` and ``b = sum G^T h``.  The heteroscedasticity-robust
  ("sandwich") covariance needs the meat ``sum (Q_i p - g_i)(Q_i p - g_i)^T`` with
  ``Q_i = G_i^T G_i`` and ``g_i = G_i^T h_i``; it is quadratic in ``p``, so the sums of
  ``Q_i (x) Q_i``, ``Q_i (x) g_i`` and ``g_i g_i^T`` give it at any ``p`` in O(1).
* environment **plane** or **line** (robot point or sphere centre swept over it): the fit only
  needs the first and second moments of the swept points.  The sandwich meat is of fourth order in
  the points, so the sums of ``x (x) x (x) x (x) x`` over homogeneous points ``x = (X, 1)`` are kept
  as well (256 numbers).

World coordinates are shifted by the first link origin seen before summing, so the raw moments
stay of the size of the workspace and the cancellation in ``c - 2 p.b + p.S.p`` costs few digits.

All positions are world frame, metres; rotations map link to world.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from lcest.common import (
    LINE_PARAMETERS,
    MIN_DIRECTION_SPREAD,
    MIN_SPATIAL_SPREAD,
    PLANE_PARAMETERS,
    UNDETERMINED_COMPONENT,
    FloatArray,
    Spread,
    check_samples,
    contact_estimate,
    fmt_vec,
    line_direction_weak,
    line_parameter_note,
    plane_parameter_note,
    plane_tilt_weak,
    pseudo_inverse,
    resolve_sigma,
    rotate_vectors,
    sandwich,
    spread_needed,
    transform_points,
)
from lcest.eiv import SampleReservoir, describe_bias, joint_offset_jacobian, point_bias
from lcest.errors import SolverError
from lcest.geometry_std import (
    first_order_jacobian,
    geometry_covariance,
    geometry_uncertainty,
    with_joint_offsets,
)
from lcest.jointlog import CHUNK_SAMPLES
from lcest.jointnoise import JointNoise
from lcest.motion import LinkMotion
from lcest.pairs import LINEAR_PAIRS, pair_names
from lcest.residuals import components, point_residuals
from lcest.results import ContactEstimate
from lcest.shapes import ContactSpec, Edge, Face, Point, Shape, Sphere, canonical_sign
from lcest.weights import (
    ResidualSubspace,
    fit_joint_noise,
    information_weights,
    joint_variances,
    plane_subspace,
    point_subspace,
    residual_base_rows,
    residual_covariances,
    residual_jacobians,
    world_weights,
)

if TYPE_CHECKING:
    from lcest.fit import JointNoiseStd

log = logging.getLogger(__name__)

#: Why an estimate carries no errors-in-variables correction (``ContactEstimate.bias_note``).
NO_JOINT_VALUES = (
    "errors-in-variables bias not estimated (link poses without joint values): with many samples "
    "the std understates the error"
)
NO_BIAS_FOR_ENVIRONMENT = (
    "errors-in-variables bias not estimated for an environment {environment}: with many samples "
    "the std understates the error"
)
NO_BIAS_UNDETERMINED = "errors-in-variables bias not estimated: the contact is not identifiable"

#: Samples per weighting epoch of the efficient (weighted) closed form: the samples of epoch e
#: (indices ``[e E, (e + 1) E)``) are weighted at the estimate from the samples before it, the
#: first epoch at its own unweighted estimate (kept in memory until it is complete).  Fixed by
#: sample index, never by how the samples arrive, so chunked and whole-log sums are the same.
WEIGHT_EPOCH = CHUNK_SAMPLES
#: Stride of the weights after the first epoch: there ``W_i`` is evaluated at every
#: ``WEIGHT_STRIDE``-th sample (counted from the epoch's start, so every epoch starts on one)
#: and held, in the residual's own basis (which still turns with each sample's link), for the
#: ``WEIGHT_STRIDE - 1`` samples after it; the first epoch (every log of up to `WEIGHT_EPOCH`
#: samples) is weighted exactly.  The frame Jacobians are only needed at those samples
#: (`LinearAccumulator.jacobian_rows`).
WEIGHT_STRIDE = 16
#: Environments whose closed form is weighted by the residual covariance (`lcest.weights`).
WEIGHTED_ENVIRONMENTS = ("point", "plane")


def _pair_index(dim: int) -> tuple[list[tuple[int, int]], NDArray[np.intp]]:
    """Unique index pairs (j <= k) of a symmetric dim x dim matrix and the map back to them."""
    pairs = [(j, k) for j in range(dim) for k in range(j, dim)]
    index = np.empty((dim, dim), dtype=np.intp)
    for m, (j, k) in enumerate(pairs):
        index[j, k] = index[k, j] = m
    return pairs, index


_PAIRS3, _INDEX3 = _pair_index(3)
_UNIQUE3 = np.array([3 * j + k for j, k in _PAIRS3])  # flat indices of the unique entries
_PAIRS4, _INDEX4 = _pair_index(4)


def _tensor4(sums: FloatArray) -> FloatArray:
    """The (4, 4, 4, 4) fourth moment from the (10, 10) sums of products of unique pairs."""
    return np.asarray(sums[_INDEX4[:, :, None, None], _INDEX4[None, None, :, :]], dtype=np.float64)


def column_sums(rows: FloatArray) -> FloatArray:
    """``rows.sum(axis=0)`` of an (n, k) array as one BLAS product: numpy's strided axis-0
    reduction is several times slower on the tall, narrow chunks the accumulator sees."""
    return np.ones(len(rows)) @ rows


def _products(vectors: FloatArray, pairs: list[tuple[int, int]]) -> FloatArray:
    """Per row, the unique products ``v_j v_k`` (n, len(pairs)): the entries of ``v v^T``."""
    out = np.empty((len(vectors), len(pairs)))
    for m, (j, k) in enumerate(pairs):
        np.multiply(vectors[:, j], vectors[:, k], out=out[:, m])
    return out


def is_linear(spec: ContactSpec) -> bool:
    """True when ``spec``'s shape/environment pair has a closed-form solution here."""
    return (spec.shape.type, spec.environment) in LINEAR_PAIRS


def validate_poses(rotations: object, translations: object) -> tuple[FloatArray, FloatArray]:
    """Link poses as float arrays (n, 3, 3), (n, 3); `SolverError` on bad shapes or NaN/inf."""
    try:
        rot = np.asarray(rotations, dtype=np.float64)
        trans = np.asarray(translations, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise SolverError(None, f"link poses are not numeric arrays ({exc})") from None
    if rot.ndim != 3 or rot.shape[1:] != (3, 3) or trans.shape != (len(rot), 3):
        raise SolverError(
            None,
            f"link poses must be rotations (n, 3, 3) and translations (n, 3); got {rot.shape} "
            f"and {trans.shape}",
        )
    finite = np.isfinite(rot).all(axis=(1, 2)) & np.isfinite(trans).all(axis=1)
    if not finite.all():
        first = int(np.flatnonzero(~finite)[0])
        raise SolverError(
            None,
            f"{int((~finite).sum())} of {len(rot)} link poses contain NaN or inf (first at sample "
            f"{first}); drop those samples before solving",
        )
    return rot, trans




def plane_normal_side(normal: FloatArray, centroid: FloatArray, link_origin: FloatArray) -> FloatArray:
    """Orient a fitted plane normal towards the robot (the free side of the surface).

    The swept points do not say which side is free, so the mean link origin (inside the robot)
    decides; when it lies in the plane, the normal with a positive z (else largest component) wins.
    """
    side = float(normal @ (link_origin - centroid))
    if abs(side) > MIN_SPATIAL_SPREAD:
        return normal if side > 0 else -normal
    if abs(normal[2]) > UNDETERMINED_COMPONENT:
        return normal if normal[2] > 0 else -normal
    return canonical_sign(normal)


# ----------------------------------------------------------------------------------------------
# The efficient (weighted) closed forms


@dataclass
class WeightedPointSums:
    """Running sums of the weighted environment-point closed form (shifted world frame).

    Each sample contributes its world weight ``W_i`` (3 x 3, 1/m^2, zero outside the residual's
    subspace: `lcest.weights.world_weights`) and its shape's reference point ``A_i``: the
    estimating equation is ``sum_i W_i (p - A_i) = 0``, so ``S = sum W_i`` (also the Fisher
    information: the Cramer-Rao bound is ``S^-1``), ``b = sum W_i A_i``; the sandwich meat
    ``sum (W_i p - g_i)(W_i p - g_i)^T`` with ``g_i = W_i A_i`` comes from the sums of the unique
    entries of ``W_i`` and their products, as the unweighted face's from its normals.
    """

    S: FloatArray
    b: FloatArray
    c: float
    v4: FloatArray  # sum w6 w6^T, w6 the unique entries of W
    vg: FloatArray  # sum w6 g^T
    gg: FloatArray  # sum g g^T

    @classmethod
    def empty(cls) -> WeightedPointSums:
        return cls(np.zeros((3, 3)), np.zeros(3), 0.0, np.zeros((6, 6)), np.zeros((6, 3)),
                   np.zeros((3, 3)))

    def add(self, basis: FloatArray, weights: FloatArray, anchors: FloatArray) -> None:
        """Add samples: residual bases (n, 3, k), their weights (n, k, k) and reference points
        (n, 3); the world weight ``B W B^T`` (`lcest.weights.world_weights`) is only formed as
        its 6 unique entries."""
        self.add_rows(np.ascontiguousarray(basis.transpose(1, 2, 0)),
                      np.ascontiguousarray(weights.transpose(1, 2, 0)),
                      np.ascontiguousarray(anchors.T))

    def add_rows(self, rows: FloatArray, w: FloatArray, anchor_rows: FloatArray) -> None:
        """`add` with rows over samples: bases (3, k, n), weights (k, k, n), points (3, n)."""
        k, n = rows.shape[1], rows.shape[2]
        # B W, rows over samples, then its products with B: the unique entries of B W B^T
        bw = np.empty((3, k, n))
        scratch = np.empty(n)
        for r in range(3):
            for d in range(k):
                np.multiply(rows[r, 0], w[0, d], out=bw[r, d])
                for c in range(1, k):
                    bw[r, d] += np.multiply(rows[r, c], w[c, d], out=scratch)
        stacked = np.empty((9, n))  # the unique entries w6 of B W B^T, then g = W_world A
        w6, g_rows = stacked[:6], stacked[6:]
        for m, (row, col) in enumerate(_PAIRS3):
            np.multiply(bw[row, 0], rows[col, 0], out=w6[m])
            for d in range(1, k):
                w6[m] += np.multiply(bw[row, d], rows[col, d], out=scratch)
        for a in range(3):
            np.multiply(w6[_INDEX3[a, 0]], anchor_rows[0], out=g_rows[a])
            for b in range(1, 3):
                g_rows[a] += np.multiply(w6[_INDEX3[a, b]], anchor_rows[b], out=scratch)
        products = stacked @ stacked.T  # w6 w6^T, w6 g^T and g g^T in one product
        totals = column_sums(stacked.T)
        self.S += totals[:6][_INDEX3]
        self.v4 += products[:6, :6]
        self.vg += products[:6, 6:]
        self.gg += products[6:, 6:]
        self.b += totals[6:]
        self.c += float(np.vdot(anchor_rows, g_rows))

    def meat(self, p: FloatArray) -> FloatArray:
        """``sum (W_i p - g_i)(W_i p - g_i)^T`` at ``p`` (shifted world frame)."""
        QQ = self.v4[_INDEX3[:, :, None, None], _INDEX3[None, None, :, :]]
        Qg = self.vg[_INDEX3]
        cross = np.einsum("ajb,j->ab", Qg, p)
        return np.asarray(np.einsum("ajbk,j,k->ab", QQ, p, p) - cross - cross.T + self.gg,
                          dtype=np.float64)


@dataclass
class WeightedMoments:
    """Running moments of the weighted plane fit: ``sum w x x^T`` and ``sum w^2 x(x)x(x)x(x)x``
    of homogeneous swept points ``x = (X, 1)`` with ``w_i = 1 / sigma_i^2`` (1/m^2)."""

    m2: FloatArray  # 10 unique products
    m4: FloatArray  # (10, 10)

    @classmethod
    def empty(cls) -> WeightedMoments:
        return cls(np.zeros(10), np.zeros((10, 10)))

    def add(self, points: FloatArray, w: FloatArray) -> None:
        products = _products(np.hstack([points, np.ones((len(points), 1))]), _PAIRS4)
        self.m2 += w @ products
        self.m4 += (products * (w * w)[:, None]).T @ products

    @property
    def moment2(self) -> FloatArray:
        return self.m2[_INDEX4]

    @property
    def moment4(self) -> FloatArray:
        return _tensor4(self.m4)


@dataclass(frozen=True)
class ChunkKinematics:
    """One chunk's link poses (shifted world frame) and frame Jacobians (n, 6, nv), kept while
    the first weighting epoch fills."""

    rotations: FloatArray
    shifted: FloatArray
    jacobians: FloatArray


@dataclass
class _Provisional:
    """The pending first epoch's weighted sums, as last weighted: at ``count`` samples (its
    first ``chunks`` pending pieces) at ``reference`` with joint ``variances``; later pieces
    join it at the same reference (``chunks`` grows) until it is weighted afresh."""

    count: int
    chunks: int
    reference: FloatArray
    variances: FloatArray
    known: bool
    point_sums: WeightedPointSums
    plane_sums: WeightedMoments


# ----------------------------------------------------------------------------------------------
# The accumulator


class LinearAccumulator:
    """Running sums for one linear shape/environment pair; constant memory, any chunk size.

    ``update`` takes link poses (world frame, metres) and optional per-sample weights (the robust
    loss uses them: bread sums are weighted by ``w``, meat sums by ``w^2``).  With the link's
    frame Jacobians as well, an environment point or plane is solved by the efficient weighted
    closed form (`WeightedPointSums`, `WeightedMoments`; ``weighted=False``: the paper's
    unweighted one); ``joint_noise`` (stated stds) then replaces the noise fitted to the first
    `WEIGHT_EPOCH` samples.  ``estimate`` solves
    from the sums alone, so chunked accumulation equals one batch solve up to rounding.
    """

    def __init__(
        self, spec: ContactSpec, *, joint_noise: JointNoiseStd | None = None, weighted: bool = True
    ) -> None:
        if not is_linear(spec):
            raise SolverError(
                None,
                f"contact {spec.name}: {spec.shape.type} against {spec.environment} has no closed "
                f"form; closed forms exist for " + ", ".join(pair_names("closed form")),
            )
        self.spec = spec
        self._swept = spec.environment != "point"
        # joint configurations of a bounded, index-determined subset of the samples, for the
        # errors-in-variables bias (lcest.eiv); dropped for good once a chunk comes without them
        self._reservoir: SampleReservoir | None = None
        self._joint_values_missing = False
        self._origin: FloatArray | None = None
        self._count = 0
        self._weight = 0.0
        self._link_origin = np.zeros(3)  # sum of shifted link origins
        self._rot_sum = np.zeros((3, 3))  # sum R_i^T
        self._rot_trans = np.zeros(3)  # sum R_i^T (t_i - origin)
        # environment point: normal equations (weighted by w) and plain sums for the rms
        self._S = np.zeros((3, 3))
        self._b = np.zeros(3)
        self._c = 0.0
        self._S0 = np.zeros((3, 3))
        self._b0 = np.zeros(3)
        self._c0 = 0.0
        # meat sums, as moments of the unique products v6 of the edge direction / face normal:
        # Q = I - U U^T (edge), N N^T (face) or I (point) is rebuilt from them in `_meat_terms`
        self._m0 = 0.0  # sum w^2
        self._g1 = np.zeros(3)  # sum w^2 g
        self._v2 = np.zeros(6)  # sum w^2 v6
        self._v4 = np.zeros((6, 6))  # sum w^2 v6 v6^T
        self._vg = np.zeros((6, 3))  # sum w^2 v6 g^T
        self._gg = np.zeros((3, 3))  # sum w^2 g g^T
        # environment plane/line: moments of homogeneous swept points x = (X, 1), kept as sums of
        # their 10 unique products x_j x_k
        self._p1w = np.zeros(10)  # sum w x_j x_k
        self._p1 = np.zeros(10)  # sum x_j x_k
        self._p2 = np.zeros((10, 10))  # sum w^2 (x_j x_k)(x_l x_m)
        # the geometry's uncertainty (lcest.geometry_std): sums over weighted poses from which the
        # closed-form solution can be re-solved exactly for any shape, kept only when the
        # geometry states an uncertainty
        self._geometry = geometry_uncertainty(spec)
        self._gw = 0.0  # sum w
        self._gR = np.zeros((3, 3))  # sum w R
        self._gt = np.zeros(3)  # sum w t
        self._gRR = np.zeros((9, 9))  # sum w vec(R) vec(R)^T  (vec row-major: [a*3 + j])
        self._gRx = np.zeros((9, 3))  # sum w vec(R) (R^T t)^T (point), vec(R) t^T (plane, line)
        self._gtt = np.zeros((3, 3))  # sum w t t^T (plane, line)
        # successive differences of the swept points (time order, across chunks): the white
        # jitter the plane/line verdict compares the spread with (`white_scatter`)
        self._last_point: FloatArray | None = None
        self._steps = np.zeros((3, 3))  # sum of d d^T, d = x_i - x_(i-1)
        self._step_count = 0
        # the efficient closed form (lcest.weights): sums weighted by each sample's residual
        # covariance, kept while every chunk comes with its frame Jacobians; the first
        # WEIGHT_EPOCH samples wait in memory for their own unweighted estimate and noise fit
        self._stated_noise = joint_noise
        self._weighting = weighted and spec.environment in WEIGHTED_ENVIRONMENTS
        self._joint_kinds: tuple[str, ...] = ()
        self._pending: list[ChunkKinematics] = []
        # the pending first epoch weighted at a provisional estimate, for updates that do not
        # re-weigh it (`estimate(reweigh=False)`: a follow between its recomputations)
        self._provisional: _Provisional | None = None
        self._variances: FloatArray | None = None  # Sigma_q diagonal, fixed by the first epoch
        self._bound_known = False
        self._point_sums = WeightedPointSums.empty()
        self._plane_sums = WeightedMoments.empty()
        self._reference: FloatArray | None = None  # the current epoch's point or plane normal
        self._reference_epoch = -1
        self._held: FloatArray | None = None  # W of the last stride sample seen (k, k)

    @property
    def count(self) -> int:
        """Samples accumulated so far."""
        return self._count

    @property
    def weighted(self) -> bool:
        """Whether the closed form is still weighted by the residual covariance (an environment
        point or plane, every chunk so far with its frame Jacobians and without sample weights)."""
        return self._weighting

    @property
    def reservoir(self) -> SampleReservoir | None:
        """The kept consecutive configuration pairs (`lcest.eiv.SampleReservoir`), None when a
        chunk came without configurations; the misfit test (`lcest.fit`) reads them too."""
        return self._reservoir

    def update(
        self,
        rotations: FloatArray,
        translations: FloatArray,
        weights: FloatArray | None = None,
        *,
        configurations: FloatArray | None = None,
        jacobians: FloatArray | None = None,
        joint_kinds: tuple[str, ...] = (),
    ) -> None:
        """Add a chunk of link poses (rotations (n, 3, 3), translations (n, 3), world, metres).

        ``configurations`` (n, nq): the pinocchio configurations the poses came from.  Given with
        every chunk (and no weights), a bounded reservoir of them lets `estimate` correct the
        errors-in-variables bias of an environment point.

        ``jacobians`` (n, 6, nv): the link's frame Jacobians at those configurations
        (`lcest.robot.RobotModel.frame_jacobians`), ``joint_kinds`` the kind of each velocity
        column (`RobotModel.joint_kinds`).  Given with every chunk (and no weights), an
        environment point or plane is solved by the efficient closed form: each sample weighted
        by the inverse of its residual covariance from joint noise (`lcest.weights`), the samples
        of each `WEIGHT_EPOCH` at the estimate from the samples before it (the first epoch at its
        own unweighted estimate), and the Cramer-Rao bound is reported beside the std.
        """
        rot, trans = validate_poses(rotations, translations)
        if jacobians is None or weights is not None or not self._weighting:
            self._weighting = False
            self._pending, self._provisional = [], None
            self._add(rot, trans, weights, configurations)
            return
        jac = np.asarray(jacobians, dtype=np.float64)
        rows = self.jacobian_rows(len(rot))
        if jac.ndim != 3 or len(jac) not in (len(rot), len(rows)) or jac.shape[1] != 6 \
                or jac.shape[2] != len(joint_kinds):
            raise SolverError(None, f"frame Jacobians must be ({len(rot)}, 6, {len(joint_kinds)}) "
                                    f"or ({len(rows)}, 6, {len(joint_kinds)}) (the rows "
                                    f"`jacobian_rows` names; one column per joint kind given); "
                                    f"got {jac.shape}")
        if len(jac) != len(rows):  # every sample's Jacobian given: keep those the weights use
            jac = jac[rows]
        self._joint_kinds = tuple(joint_kinds)
        start = 0
        while start < len(rot):  # pieces that never straddle a weighting epoch
            if self._count and self._count % WEIGHT_EPOCH == 0 and not self._determined():
                # the epochs so far leave the contact's place undetermined: the next epoch's
                # weights would sit at a wrong link point (biased, less efficient than none)
                self._weighting = False
                self._pending, self._provisional = [], None
                self._add(rot[start:], trans[start:], None,
                          None if configurations is None else configurations[start:])
                return
            stop = min(len(rot), start + WEIGHT_EPOCH - self._count % WEIGHT_EPOCH)
            piece = slice(start, stop)
            first, last = np.searchsorted(rows, [start, stop])
            self._add(rot[piece], trans[piece], None,
                      None if configurations is None else configurations[piece])
            self._weigh(rot[piece], trans[piece], jac[first:last])
            start = stop

    def jacobian_rows(self, n: int) -> NDArray[np.intp]:
        """Which of the next ``n`` samples (indices into the coming chunk) the weights need frame
        Jacobians of: all of them within the first `WEIGHT_EPOCH`, every `WEIGHT_STRIDE`-th
        sample of each later epoch (counted from the epoch's start).  `update` takes the
        Jacobians of these rows only, or of every sample."""
        pieces, start = [], 0
        while start < n:  # per epoch met: all rows in the first, every stride-th in the others
            within = (self._count + start) % WEIGHT_EPOCH
            stop = min(n, start + WEIGHT_EPOCH - within)
            first = self._count + start < WEIGHT_EPOCH
            pieces.append(np.arange(start if first else start + (-within) % WEIGHT_STRIDE, stop,
                                    1 if first else WEIGHT_STRIDE))
            start = stop
        return np.concatenate(pieces) if pieces else np.zeros(0, dtype=np.intp)

    # -------------------------------------------------------------- the efficient closed form
    def _determined(self) -> bool:
        """Whether the (unweighted) sums so far place the contact in every direction, by the
        identifiability verdict's test: each sample's weight hangs on its epoch's estimate
        through the link point (an edge's foot, a face's foot), wrong along a direction the
        motion has not explored.  A robot point's link point is fixed, a plane's weight needs
        only the normal: always determined."""
        if self._swept or self.spec.shape.type == "point":
            return True
        return bool(np.all(Spread.of(self._S, self._weight).values >= MIN_DIRECTION_SPREAD))

    def _weigh(self, rot: FloatArray, trans: FloatArray, jac: FloatArray) -> None:
        """Add a piece of one epoch (already in the unweighted sums) to the weighted sums."""
        assert self._origin is not None
        chunk = ChunkKinematics(rot, trans - self._origin, jac)
        if self._variances is None:  # the first epoch waits until it is complete
            self._pending.append(chunk)
            if self._count >= WEIGHT_EPOCH:
                self._point_sums, self._plane_sums, self._variances, self._bound_known = (
                    self._first_epoch())
                self._pending, self._provisional = [], None
            return
        epoch = (self._count - 1) // WEIGHT_EPOCH
        if epoch != self._reference_epoch:
            self._reference = self._weighted_reference(self._point_sums, self._plane_sums)
            self._reference_epoch = epoch
        assert self._reference is not None
        self._add_strided(chunk, self._reference, self._variances)

    def _add_strided(self, chunk: ChunkKinematics, reference: FloatArray, variances: FloatArray) -> None:
        """Add a piece of a later epoch (``chunk.jacobians`` at its stride samples only) to the
        weighted sums: ``W`` from each stride sample, held in the residual's basis for the
        samples up to the next one (across pieces: the last one is carried)."""
        n = len(chunk.rotations)
        start = (self._count - n) % WEIGHT_EPOCH  # the piece's first sample, within its epoch
        stride_rows = np.flatnonzero((start + np.arange(n)) % WEIGHT_STRIDE == 0)
        at = ChunkKinematics(chunk.rotations[stride_rows], chunk.shifted[stride_rows],
                             chunk.jacobians)
        subspace = self._subspace(at, reference)
        g = residual_jacobians(subspace, at.jacobians, at.shifted)
        weights = information_weights(residual_covariances(g, variances))
        if start % WEIGHT_STRIDE:  # the piece starts inside a stride: the held weight before it
            assert self._held is not None
            weights = np.concatenate([self._held[None], weights])
        self._held = weights[-1]
        blocks = (start + np.arange(n)) // WEIGHT_STRIDE
        blocks -= blocks[0]
        if self._swept:
            points = plane_subspace(self.spec.shape, chunk.rotations, chunk.shifted,
                                    reference).link_points
            self._plane_sums.add(points, weights[blocks, 0, 0])
            return
        rows, anchor_rows = residual_base_rows(self.spec.shape, chunk.rotations, chunk.shifted)
        held = np.ascontiguousarray(weights.transpose(1, 2, 0))[:, :, blocks]  # (k, k, n)
        self._point_sums.add_rows(rows, held, anchor_rows)

    def _first_epoch(self) -> tuple[WeightedPointSums, WeightedMoments, FloatArray, bool]:
        """The weighted sums of the pending first epoch, weighted at its unweighted estimate,
        the joint variances (stated, or fitted to its successive residual differences) and
        whether they describe real noise (False: none found, the weights are relative only)."""
        weighed = self._weigh_first_epoch()
        return weighed.point_sums, weighed.plane_sums, weighed.variances, weighed.known

    def _weigh_first_epoch(self) -> _Provisional:
        """`_first_epoch`, with the estimate it weighted at, for later pieces to join it."""
        chunk = ChunkKinematics(
            np.concatenate([c.rotations for c in self._pending]),
            np.concatenate([c.shifted for c in self._pending]),
            np.concatenate([c.jacobians for c in self._pending]),
        )
        if self._swept:
            _, scatter = self._centroid_scatter()
            reference = np.linalg.eigh(scatter)[1][:, 0]
        else:
            reference = pseudo_inverse(self._S) @ self._b
        variances, known = self._joint_variances(chunk, reference)
        point_sums, plane_sums = WeightedPointSums.empty(), WeightedMoments.empty()
        self._add_weighted(chunk, reference, variances, point_sums, plane_sums)
        return _Provisional(self._count, len(self._pending), reference, variances, known,
                            point_sums, plane_sums)

    def _joint_variances(self, chunk: ChunkKinematics, reference: FloatArray) -> tuple[FloatArray, bool]:
        kinds = self._joint_kinds
        if self._stated_noise is not None:
            stated = self._stated_noise
            variances = joint_variances(kinds, stated.revolute**2, stated.prismatic**2)
            if np.any(variances > 0.0):
                return variances, True
            # stated as none: every Sigma_i would be its floor, a bound of nanometres
            return joint_variances(kinds, 1.0, 1.0), False
        subspace = self._subspace(chunk, reference)
        g = residual_jacobians(subspace, chunk.jacobians, chunk.shifted)
        if self._swept:
            heights = subspace.link_points @ reference
            residuals = (heights - heights.mean())[:, None]
        else:
            residuals = point_residuals(self.spec.shape, chunk.rotations, chunk.shifted, reference)[1]
        noise: JointNoise = fit_joint_noise(residuals, g, kinds)
        variances = joint_variances(kinds, noise.revolute, noise.prismatic)
        if not np.any(variances > 0.0):  # no noise seen: equal weights per kind, no bound
            return joint_variances(kinds, 1.0, 1.0), False
        return variances, True

    def _subspace(self, chunk: ChunkKinematics, reference: FloatArray) -> ResidualSubspace:
        if self._swept:
            return plane_subspace(self.spec.shape, chunk.rotations, chunk.shifted, reference)
        return point_subspace(self.spec.shape, chunk.rotations, chunk.shifted, reference)

    def _add_weighted(
        self, chunk: ChunkKinematics, reference: FloatArray, variances: FloatArray,
        point_sums: WeightedPointSums, plane_sums: WeightedMoments,
    ) -> None:
        subspace = self._subspace(chunk, reference)
        g = residual_jacobians(subspace, chunk.jacobians, chunk.shifted)
        weights = information_weights(residual_covariances(g, variances))
        if self._swept:
            plane_sums.add(subspace.link_points, weights[:, 0, 0])
        else:
            # W_i (p - X_i) = W_i (p - A_i): the link point differs from the shape's reference
            # point only outside the residual's subspace
            point_sums.add(subspace.basis, weights, subspace.link_points)

    def _weighted_reference(self, point_sums: WeightedPointSums, plane_sums: WeightedMoments) -> FloatArray:
        """The estimate (shifted point, or plane normal) from weighted sums."""
        if not self._swept:
            return np.asarray(pseudo_inverse(point_sums.S) @ point_sums.b, dtype=np.float64)
        moment = plane_sums.moment2
        centroid = moment[:3, 3] / moment[3, 3]
        scatter = moment[:3, :3] / moment[3, 3] - np.outer(centroid, centroid)
        return np.asarray(np.linalg.eigh(0.5 * (scatter + scatter.T))[1][:, 0], dtype=np.float64)

    def _weighted_totals(
        self, reweigh: bool = True
    ) -> tuple[WeightedPointSums, WeightedMoments, FloatArray, bool] | None:
        """The weighted sums over every sample so far (the pending first epoch weighted at its
        own estimate, without committing it), the joint variances and whether the bound holds;
        None when the closed form is not weighted.

        Without ``reweigh`` the pending first epoch is not weighted afresh: the samples that
        came since it last was join it at that estimate and joint noise (constant work per new
        sample, for a follow's frequent updates; the samples before are not re-weighted)."""
        if not self._weighting or self._count == 0 or (self._variances is None and not self._pending):
            return None
        if self._variances is None:  # a short log: weighted at its own estimate, if it has one
            if not self._determined():
                return None
            weighed = self._provisional
            if weighed is None or (reweigh and weighed.count != self._count):
                weighed = self._provisional = self._weigh_first_epoch()
            else:
                for chunk in self._pending[weighed.chunks:]:
                    self._add_weighted(chunk, weighed.reference, weighed.variances,
                                       weighed.point_sums, weighed.plane_sums)
                weighed.chunks = len(self._pending)
            return weighed.point_sums, weighed.plane_sums, weighed.variances, weighed.known
        return self._point_sums, self._plane_sums, self._variances, self._bound_known

    def weighted_gradient(
        self, motion: LinkMotion, point: FloatArray, variances: FloatArray
    ) -> Callable[[FloatArray], FloatArray]:
        """Per sample the weighted closed form's gradient ``W_i(q) (p - A_i(q))`` (m, 3) at
        configurations q (m, nq), ``point`` world metres: what `lcest.eiv.point_bias`
        differentiates for the weighted estimating equation.

        A sample whose weight is held from an earlier stride sample (`WEIGHT_STRIDE`) has
        ``B_i(q) W_j B_i(q)^T (p - A_i(q))`` with ``W_j`` independent of its own noise, so no
        ``2 W' r'`` term: the gradient returned is the mix ``f g_exact + (1 - f) g_held`` (``f``
        the share of samples weighted at their own configuration, `exact_weight_share`), the
        held one with ``W`` fixed at the reservoir's configurations (the rows `point_bias` passes,
        shifted or not)."""
        shape = self.spec.shape
        # the columns the accumulator was fed: every joint, or those moving the link
        columns = None if len(variances) == len(motion.robot.joint_names) else motion.moving
        share = self.exact_weight_share()

        def exact(q: FloatArray) -> tuple[ResidualSubspace, FloatArray]:
            rot, trans, jac = motion.robot.frame_jacobians(motion.link, q, columns)
            subspace = point_subspace(shape, rot, trans, point)
            g = residual_jacobians(subspace, jac, trans)
            return subspace, information_weights(residual_covariances(g, variances))

        held: list[FloatArray] = []
        if share < 1.0 and self._reservoir is not None:
            held.append(exact(self._reservoir.pairs()[1])[1])

        def gradient(q: FloatArray) -> FloatArray:
            subspace, weights = exact(q)
            mixed = world_weights(subspace, weights)
            if held and len(held[0]) == len(q):
                mixed = share * mixed + (1.0 - share) * world_weights(subspace, held[0])
            return np.asarray(np.einsum("nab,nb->na", mixed, point - subspace.link_points),
                              dtype=np.float64)

        return gradient

    def exact_weight_share(self) -> float:
        """The share of the samples so far weighted at their own configuration: all of the first
        `WEIGHT_EPOCH`, one in `WEIGHT_STRIDE` of each later epoch."""
        n = self._count
        if n <= WEIGHT_EPOCH:
            return 1.0
        later, per_epoch = n - WEIGHT_EPOCH, -(-WEIGHT_EPOCH // WEIGHT_STRIDE)
        exact = (WEIGHT_EPOCH + later // WEIGHT_EPOCH * per_epoch
                 + -(-(later % WEIGHT_EPOCH) // WEIGHT_STRIDE))
        return exact / n

    def _add(
        self,
        rot: FloatArray,
        trans: FloatArray,
        weights: FloatArray | None,
        configurations: FloatArray | None = None,
    ) -> None:
        """`update` on poses already validated."""
        n = len(rot)
        if n == 0:
            return
        self._keep_configurations(n, weights, configurations)
        if weights is None:
            w = np.ones(n)
        else:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != (n,) or not np.isfinite(w).all() or (w < 0).any():
                raise SolverError(None, "sample weights must be n finite non-negative numbers")
        if self._origin is None:
            self._origin = trans[0].copy()
        shifted = trans - self._origin
        self._count += n
        self._weight += float(w.sum())
        origin_sum = column_sums(shifted)
        rotation_sum = column_sums(rot.reshape(n, 9))
        self._link_origin += origin_sum
        self._rot_sum += rotation_sum.reshape(3, 3).T
        self._rot_trans += shifted.reshape(-1) @ rot.reshape(-1, 3)  # sum R_i^T t_i
        if self._swept:
            self._update_moments(self._swept_points(rot, shifted), w)
        else:
            self._update_normal(rot, shifted, w)
        if self._geometry is not None:
            self._update_geometry(rot, shifted, w, rotation_sum, origin_sum)

    def _update_geometry(
        self, rot: FloatArray, shifted: FloatArray, w: FloatArray, rotation_sum: FloatArray,
        origin_sum: FloatArray,
    ) -> None:
        """Add a chunk to the pose sums the shape derivative is solved from (``rotation_sum``
        and ``origin_sum``: the chunk's unweighted sums of R and t, already computed)."""
        flat = rot.reshape(len(rot), 9)
        unit = bool(np.all(w == 1.0))
        weighted = flat if unit else flat * w[:, None]
        self._gw += float(len(rot)) if unit else float(w.sum())
        self._gR += (rotation_sum if unit else column_sums(weighted)).reshape(3, 3)
        self._gt += origin_sum if unit else w @ shifted
        self._gRR += weighted.T @ flat
        if self._swept:
            self._gRx += weighted.T @ shifted
            self._gtt += (shifted if unit else shifted * w[:, None]).T @ shifted
        else:
            local = np.einsum("nji,nj->ni", rot, shifted)  # R^T t
            self._gRx += weighted.T @ local

    def _point_from_sums(self, shape: Shape) -> FloatArray:
        """The closed-form environment point (shifted world frame) with ``shape`` instead of the
        contact's own, from the pose sums: exact, whatever the shape."""
        if isinstance(shape, Point):
            return np.asarray((self._gR @ shape.point + self._gt) / self._gw, dtype=np.float64)
        if isinstance(shape, Edge):
            u, a = np.asarray(shape.direction, dtype=np.float64), shape.point
        else:
            assert isinstance(shape, Face)
            u, a = np.asarray(shape.normal, dtype=np.float64), shape.point
        # [a, j, b, k] = sum w R_aj R_bk, contracted with u over k then j: sum w (R u)(R u)^T
        turned = (self._gRR.reshape(3, 3, 3, 3) @ u).transpose(0, 2, 1) @ u
        seen = (self._gRx @ u).reshape(3, 3) @ u  # sum w (R u)(u . R^T t)
        if isinstance(shape, Edge):
            normal = self._gw * np.eye(3) - turned
            rhs = self._gR @ a + self._gt - (self._gR @ u) * float(u @ a) - seen
        else:
            normal = turned
            rhs = (self._gR @ u) * float(u @ a) + seen
        try:
            return np.asarray(np.linalg.solve(normal, rhs), dtype=np.float64)
        except np.linalg.LinAlgError:  # a motion that leaves a direction entirely free
            return np.asarray(pseudo_inverse(normal) @ rhs, dtype=np.float64)

    def _moments_from_sums(self, shape: Shape) -> tuple[FloatArray, FloatArray, float]:
        """Centroid, scatter (shifted world frame) and radius of the swept points of ``shape``
        (a robot point or sphere centre), from the pose sums."""
        if isinstance(shape, Sphere):
            a, radius = np.asarray(shape.center, dtype=np.float64), float(shape.radius)
        else:
            assert isinstance(shape, Point)
            a, radius = np.asarray(shape.point, dtype=np.float64), 0.0
        rr = self._gRR.reshape(3, 3, 3, 3)
        cross = np.einsum("ajb,j->ab", self._gRx.reshape(3, 3, 3), a)  # sum w (R a) t^T
        second = np.einsum("ajbk,j,k->ab", rr, a, a) + cross + cross.T + self._gtt
        centroid = (self._gR @ a + self._gt) / self._gw
        scatter = second / self._gw - np.outer(centroid, centroid)
        return centroid, 0.5 * (scatter + scatter.T), radius

    def _plane_from_sums(
        self, shape: Shape, normal: FloatArray, axes: tuple[FloatArray, FloatArray],
        centroid: FloatArray, radius: float,
    ) -> FloatArray:
        """(tilt_1, tilt_2, offset) of the plane fitted with ``shape``, in the chart of the
        estimate (``normal``, ``axes`` about ``centroid``, offset of a sphere's ``radius``)."""
        moved, scatter, moved_radius = self._moments_from_sums(shape)
        fitted = np.linalg.eigh(scatter)[1][:, 0]
        scaled = fitted / float(fitted @ normal)  # normal + tilt_1 axis_1 + tilt_2 axis_2
        return np.array([
            scaled @ axes[0],
            scaled @ axes[1],
            float(scaled @ (moved - centroid)) - (moved_radius - radius),
        ])

    def _line_from_sums(
        self, shape: Shape, direction: FloatArray, axes: tuple[FloatArray, FloatArray],
        centroid: FloatArray,
    ) -> FloatArray:
        """(tilt_1, tilt_2, shift_1, shift_2) of the line fitted with ``shape``, in the chart of
        the estimate (``direction``, ``axes`` about ``centroid``)."""
        moved, scatter, _ = self._moments_from_sums(shape)
        fitted = np.linalg.eigh(scatter)[1][:, 2]
        scaled = fitted / float(fitted @ direction)
        tilts = np.array([scaled @ axes[0], scaled @ axes[1]])
        along = float(direction @ (moved - centroid))
        shifts = np.array([axes[0] @ (moved - centroid), axes[1] @ (moved - centroid)]) - along * tilts
        return np.concatenate([tilts, shifts])

    def _point_geometry(
        self, p_raw: FloatArray, normal_inverse: FloatArray, samples: int, motion: LinkMotion | None
    ) -> tuple[FloatArray | None, bool]:
        """The geometry term of an environment point (shifted world frame ``p_raw``, before any
        bias correction) and whether it includes the calibrated joint offsets: those need the
        reservoir of joint values and the link's kinematics (``motion``)."""
        term = self._geometry_covariance(self._point_from_sums)
        uncertainty = self._geometry
        if (
            term is None or uncertainty is None or not uncertainty.offsets or motion is None
            or self._reservoir is None or not len(self._reservoir)
        ):
            return term, False
        assert self._origin is not None
        names = motion.robot.joint_names
        joints = tuple(names.index(j) if j in names else -1 for j in uncertainty.offsets)
        offset_jacobian = joint_offset_jacobian(
            motion, joints, self.spec.shape, p_raw + self._origin, self._reservoir,
            samples * normal_inverse,
        )
        shape_jacobian = first_order_jacobian(uncertainty, self._point_from_sums)
        return with_joint_offsets(uncertainty, term, shape_jacobian, offset_jacobian), True

    def _geometry_covariance(self, solution: Callable[[Shape], FloatArray]) -> FloatArray | None:
        """The geometry term of the closed form ``solution`` (None: geometry taken as exact);
        to second order for an environment point, to first for a plane's or line's tilts
        (`lcest.geometry_std.geometry_covariance`)."""
        if self._geometry is None:
            return None
        return geometry_covariance(self._geometry, solution, second_order=not self._swept)

    def _keep_configurations(
        self, n: int, weights: FloatArray | None, configurations: FloatArray | None
    ) -> None:
        """Offer a chunk's configurations to the reservoir (before ``_count`` moves on)."""
        if self._joint_values_missing:
            return
        if configurations is None or weights is not None:
            self._joint_values_missing, self._reservoir = True, None
            return
        q = np.asarray(configurations, dtype=np.float64)
        if q.ndim != 2 or len(q) != n:
            raise SolverError(None, f"configurations must be ({n}, nq); got {q.shape}")
        if self._reservoir is None:
            self._reservoir = SampleReservoir()
        self._reservoir.add(self._count, q)

    def _swept_points(self, rot: FloatArray, shifted: FloatArray) -> FloatArray:
        shape = self.spec.shape
        if isinstance(shape, Point):
            return transform_points(rot, shifted, shape.point)
        assert isinstance(shape, Sphere)
        return transform_points(rot, shifted, shape.center)

    def _update_normal(self, rot: FloatArray, shifted: FloatArray, w: FloatArray) -> None:
        shape = self.spec.shape
        n = len(rot)
        unit = bool(np.all(w == 1.0))  # the common unweighted case skips the weight products
        # per sample: g = G^T h, hh = h^T h and the direction whose products build Q; S from
        # closed forms (Q is never materialised per sample)
        w2 = w if unit else w * w
        if isinstance(shape, Edge):
            edge_point = transform_points(rot, shifted, shape.point)
            direction = rotate_vectors(rot, shape.direction)
            along = np.einsum("na,na->n", direction, edge_point)
            g = edge_point - direction * along[:, None]  # P A
            hh = np.einsum("na,na->n", edge_point, edge_point) - along**2  # A^T P A
            weighted = direction if unit else direction * w[:, None]
            self._S += float(w.sum()) * np.eye(3) - weighted.T @ direction
            self._S0 += n * np.eye(3) - direction.T @ direction
        elif isinstance(shape, Face):
            face_point = transform_points(rot, shifted, shape.point)
            direction = rotate_vectors(rot, shape.normal)
            offset = np.einsum("na,na->n", direction, face_point)
            g = direction * offset[:, None]
            hh = offset**2
            weighted = direction if unit else direction * w[:, None]
            self._S += weighted.T @ direction
            self._S0 += direction.T @ direction
        else:
            assert isinstance(shape, Point)
            g = transform_points(rot, shifted, shape.point)
            hh = np.einsum("na,na->n", g, g)
            direction = None
            self._S += float(w.sum()) * np.eye(3)
            self._S0 += n * np.eye(3)
        self._b += w @ g
        self._c += float(w @ hh)
        self._b0 += column_sums(g)
        self._c0 += float(hh.sum())
        gw = g if unit else g * w2[:, None]
        self._m0 += float(w2.sum())
        self._g1 += column_sums(gw)
        self._gg += gw.T @ g
        if direction is not None:
            v6 = _products(direction, _PAIRS3)
            vw = v6 if unit else v6 * w2[:, None]
            self._v2 += column_sums(vw)
            self._v4 += vw.T @ v6
            self._vg += vw.T @ g

    def _meat_terms(self) -> tuple[FloatArray, FloatArray]:
        """``sum w^2 Q (x) Q`` as [a,j,b,k] and ``sum w^2 Q (x) g`` as [a,j,b]."""
        eye = np.eye(3)
        kind = self.spec.shape.type
        if kind == "point":
            QQ = self._m0 * np.einsum("aj,bk->ajbk", eye, eye)
            return QQ, np.einsum("aj,b->ajb", eye, self._g1)
        uu = self._v2[_INDEX3]  # sum w^2 d d^T
        uuuu = self._v4[_INDEX3[:, :, None, None], _INDEX3[None, None, :, :]]
        uug = self._vg[_INDEX3]  # [a,j,b] = sum w^2 d_a d_j g_b
        if kind == "face":
            return uuuu, uug
        QQ = (
            self._m0 * np.einsum("aj,bk->ajbk", eye, eye)
            - np.einsum("aj,bk->ajbk", eye, uu)
            - np.einsum("aj,bk->ajbk", uu, eye)
            + uuuu
        )
        return QQ, np.einsum("aj,b->ajb", eye, self._g1) - uug

    def _update_moments(self, points: FloatArray, w: FloatArray) -> None:
        chain = points if self._last_point is None else np.vstack([self._last_point, points])
        steps = np.diff(chain, axis=0)
        self._steps += steps.T @ steps
        self._step_count += len(steps)
        self._last_point = points[-1].copy()
        x = np.hstack([points, np.ones((len(points), 1))])
        products = _products(x, _PAIRS4)
        unit = bool(np.all(w == 1.0))
        self._p1w += w @ products
        self._p1 += column_sums(products)
        weighted = products if unit else products * (w * w)[:, None]
        self._p2 += weighted.T @ products

    @property
    def _moment2(self) -> FloatArray:
        """sum w x x^T of homogeneous swept points (4, 4)."""
        return self._p1w[_INDEX4]

    @property
    def _moment2_plain(self) -> FloatArray:
        """sum x x^T (4, 4), unweighted."""
        return self._p1[_INDEX4]

    @property
    def _moment4(self) -> FloatArray:
        """sum w^2 x (x) x (x) x (x) x (4, 4, 4, 4)."""
        return _tensor4(self._p2)

    # ------------------------------------------------------------------------------------------

    def estimate(
        self, *, sigma: float | None = None, motion: LinkMotion | None = None,
        reweigh: bool = True,
    ) -> ContactEstimate:
        """Solve from the sums.  ``sigma`` (m): given noise, or None to estimate from residuals.

        ``reweigh=False`` (a follow between recomputations) does not weigh the pending first
        weighting epoch afresh at its current estimate: new samples join it at the estimate it
        was last weighted at (see `_weighted_totals`); the default weighs it as batch does.

        With ``motion`` (the link's kinematics) and configurations given with every chunk, an
        identifiable environment point is corrected for its errors-in-variables bias
        (`lcest.eiv`) and the correction's uncertainty is added to the covariance; otherwise the
        result says the bias was not estimated (``bias_note``).
        """
        if self._origin is None or self._count == 0:
            raise SolverError(None, f"contact {self.spec.name}: no samples to estimate from")
        if self.spec.environment == "point":
            return self._estimate_point(sigma, motion, reweigh)
        note = NO_BIAS_FOR_ENVIRONMENT.format(environment=self.spec.environment)
        if self.spec.environment == "plane":
            return replace(self._estimate_plane(sigma, reweigh), bias_note=note)
        return replace(self._estimate_line(sigma), bias_note=note)

    def _mean_link_point(self, world_point_shifted: FloatArray) -> FloatArray:
        """Mean over samples of ``R_i^T (p - t_i)``: a world point seen from the link frame."""
        return (self._rot_sum @ world_point_shifted - self._rot_trans) / self._count

    def _estimate_point(
        self, sigma: float | None, motion: LinkMotion | None, reweigh: bool = True
    ) -> ContactEstimate:
        spec, n, origin = self.spec, self._count, self._origin
        assert origin is not None
        check_samples(n, 3, spec.name)
        S_inv = pseudo_inverse(self._S)
        weighted = self._weighted_totals(reweigh)
        bound: FloatArray | None = None
        gradient: Callable[[FloatArray], FloatArray] | None = None
        if weighted is None:
            p = S_inv @ self._b
            bias_inverse = S_inv
        else:
            # the efficient closed form: bread and Fisher information sum W_i
            sums, _, _, known = weighted
            bias_inverse = pseudo_inverse(sums.S)
            p = bias_inverse @ sums.b
            bound = bias_inverse if known else None
        sse0 = max(float(self._c0 - 2.0 * p @ self._b0 + p @ self._S0 @ p), 0.0)
        sse_w = max(float(self._c - 2.0 * p @ self._b + p @ self._S @ p), 0.0)
        k = components(spec.shape.type, "point")
        sigma_used, source = resolve_sigma(sigma, sse_w, k * self._weight - 3, k * self._weight, spec.name)
        if weighted is None:
            QQ, Qg = self._meat_terms()
            cross = np.einsum("ajb,j->ab", Qg, p)
            meat = np.einsum("ajbk,j,k->ab", QQ, p, p) - cross - cross.T + self._gg
            covariance = sandwich(S_inv, meat, n, 3)
        else:
            covariance = sandwich(bias_inverse, weighted[0].meat(p), n, 3)
            if motion is not None:
                gradient = self.weighted_gradient(motion, p + origin, weighted[2])
        isotropic = sigma_used**2 * S_inv
        spread = Spread.of(self._S, self._weight)

        weak: list[FloatArray] = []
        notes: list[str] = []
        if spec.shape.type != "point":
            for value, vector in zip(spread.values, spread.vectors.T, strict=True):
                if value < MIN_DIRECTION_SPREAD:
                    weak.append(canonical_sign(vector))
                    notes.append(_direction_note(spec.shape.type, value, weak[-1]))
        geometry_term, offsets_propagated = self._point_geometry(p, S_inv, n, motion)
        found = None
        note = NO_BIAS_UNDETERMINED if weak else NO_JOINT_VALUES
        if not weak and motion is not None and self._reservoir is not None and len(self._reservoir):
            # errors-in-variables correction; its own uncertainty joins both covariances
            found = point_bias(spec.shape, p + origin, bias_inverse, n, self._reservoir, motion,
                               gradient=gradient)
            note = describe_bias(found, np.sqrt(np.clip(np.diag(covariance), 0.0, None)))
            p = p - found.bias
            covariance = covariance + found.covariance
            isotropic = isotropic + found.covariance
        if spec.shape.type == "point":
            identified = "a robot point pins the environment point directly"
        else:
            identified = (
                f"the motion turned the {_turned(spec.shape.type)} by "
                f"{np.rad2deg(np.sqrt(spread.values[0])):.2g} deg rms in its least explored "
                f"direction (needs {np.rad2deg(np.sqrt(MIN_DIRECTION_SPREAD)):.2g} deg)"
            )
        return contact_estimate(
            spec,
            samples_used=n,
            parameter_names=("x", "y", "z"),
            covariance=covariance,
            isotropic=isotropic,
            spread=spread,
            weak=weak,
            notes=notes,
            identified=identified,
            rms_residual=float(np.sqrt(sse0 / n)),
            sigma=sigma_used,
            sigma_source=source,
            position=p + origin,
            link_point=self._link_point(p),
            bias=None if found is None else found.bias,
            bias_corrected=found is not None,
            bias_std=None if found is None else np.sqrt(np.clip(np.diag(found.covariance), 0.0, None)),
            joint_noise=None if found is None else found.joint_std,
            joint_noise_prismatic=None if found is None else found.prismatic_std,
            bias_note=note,
            geometry_covariance=geometry_term,
            joint_offsets_propagated=offsets_propagated,
            bound=bound,
        )

    def link_point_at(self, position: FloatArray) -> FloatArray:
        """The link point (link frame, m) of an environment point at ``position`` (world, m):
        the shape's point nearest the mean over the samples so far of ``R_i^T (p - t_i)``."""
        if self._origin is None:
            raise SolverError(None, f"contact {self.spec.name}: no samples to estimate from")
        return self._link_point(np.asarray(position, dtype=np.float64) - self._origin)

    def _link_point(self, p_shifted: FloatArray) -> FloatArray:
        shape = self.spec.shape
        seen = self._mean_link_point(p_shifted)
        if isinstance(shape, Edge):
            along = float(shape.direction @ (seen - shape.point))
            return np.asarray(shape.point + along * shape.direction, dtype=np.float64)
        if isinstance(shape, Face):
            height = float(shape.normal @ (seen - shape.point))
            return np.asarray(seen - height * shape.normal, dtype=np.float64)
        assert isinstance(shape, Point)
        return np.asarray(shape.point, dtype=np.float64).copy()

    def _jitter(self, *directions: FloatArray) -> float:
        """Per-component white jitter (m) of the swept points along ``directions`` (unit)."""
        if self._step_count == 0:
            return 0.0
        total = sum(float(d @ self._steps @ d) for d in directions)
        return float(np.sqrt(max(total, 0.0) / (2.0 * self._step_count * len(directions))))

    def _centroid_scatter(self) -> tuple[FloatArray, FloatArray]:
        W = self._moment2[3, 3]
        centroid = self._moment2[:3, 3] / W
        scatter = self._moment2[:3, :3] / W - np.outer(centroid, centroid)
        return centroid, 0.5 * (scatter + scatter.T)

    def _estimate_plane(self, sigma: float | None, reweigh: bool = True) -> ContactEstimate:
        spec, n, origin = self.spec, self._count, self._origin
        assert origin is not None
        check_samples(n, 3, spec.name)
        weighted = self._weighted_totals(reweigh)
        if weighted is None:
            moment2, moment4 = self._moment2, self._moment4
            centroid, scatter = self._centroid_scatter()
        else:  # the efficient fit: every swept point weighted by 1 / its height variance
            moment2, moment4 = weighted[1].moment2, weighted[1].moment4
            centroid = moment2[:3, 3] / moment2[3, 3]
            scatter = moment2[:3, :3] / moment2[3, 3] - np.outer(centroid, centroid)
            scatter = 0.5 * (scatter + scatter.T)
        values, vectors = np.linalg.eigh(scatter)
        link_origin = self._link_origin / n
        normal = plane_normal_side(vectors[:, 0], centroid, link_origin)
        axis_1 = canonical_sign(vectors[:, 2])
        axis_2 = np.cross(normal, axis_1)
        radius = spec.shape.radius if isinstance(spec.shape, Sphere) else 0.0
        # homogeneous linear forms: residual, and the two in-plane coordinates about the centroid
        residual_form = np.append(normal, -normal @ centroid)
        form_1 = np.append(axis_1, -axis_1 @ centroid)
        form_2 = np.append(axis_2, -axis_2 @ centroid)
        unit_form = np.array([0.0, 0.0, 0.0, 1.0])
        sse0 = max(float(residual_form @ self._moment2_plain @ residual_form), 0.0)
        sse_w = max(float(residual_form @ self._moment2 @ residual_form), 0.0)
        sigma_used, source = resolve_sigma(sigma, sse_w, self._weight - 3, self._weight, spec.name)
        # parameters (tilt_1, tilt_2, offset): d = x.residual + a x.form_1 + b x.form_2 - offset
        jac_forms = np.array([form_1, form_2, -unit_form])
        bread = jac_forms @ moment2 @ jac_forms.T
        score_forms = np.array(
            [
                np.outer(form_1, residual_form),
                np.outer(form_2, residual_form),
                -np.outer(residual_form, unit_form),
            ]
        )
        meat = np.einsum("ajk,blm,jklm->ab", score_forms, score_forms, moment4)
        bread_inv = pseudo_inverse(bread)
        covariance = sandwich(bread_inv, meat, n, 3)
        # the verdict reads the motion: the unweighted moments' spread, weighted or not
        plain_bread = jac_forms @ self._moment2 @ jac_forms.T
        isotropic = sigma_used**2 * pseudo_inverse(plain_bread)
        spread = Spread.of(plain_bread, self._weight)
        # with weights 1/sigma_i^2 the weighted bread is the Fisher information itself
        bound = bread_inv if weighted is not None and weighted[3] else None

        if weighted is not None:  # the verdict reads the motion: the unweighted spread
            values = np.linalg.eigvalsh(self._centroid_scatter()[1])
        in_plane = np.sqrt(np.clip(values[1:], 0.0, None))[::-1]  # rms along axis_1, axis_2
        needed = spread_needed(self._jitter(normal))
        what = "sphere centres" if radius else "swept points"
        weak, notes = plane_tilt_weak(
            in_plane,
            (axis_1, axis_2),
            needed,
            lambda extent, axis: (
                f"the {what} spread only {extent * 1e3:.3g} mm (rms) along world direction "
                f"{fmt_vec(axis)}; the plane's tilt towards it is undetermined (sweep the "
                f"contact over at least {needed * 1e3:.3g} mm in that direction)"
            ),
        )
        world_centroid = centroid + origin
        offset = float(normal @ world_centroid) - radius
        return contact_estimate(
            spec,
            samples_used=n,
            parameter_names=PLANE_PARAMETERS,
            covariance=covariance,
            isotropic=isotropic,
            spread=spread,
            weak=weak,
            notes=notes,
            identified=(
                f"the {what} spread {in_plane[1] * 1e3:.3g} mm (rms) in their narrowest in-plane "
                f"direction (needs {needed * 1e3:.3g} mm)"
            ),
            rms_residual=float(np.sqrt(sse0 / n)),
            sigma=sigma_used,
            sigma_source=source,
            plane=(normal, offset),
            link_point=_robot_point(spec),
            message=plane_parameter_note(axis_1, axis_2, world_centroid),
            geometry_covariance=self._geometry_covariance(
                lambda shape: self._plane_from_sums(shape, normal, (axis_1, axis_2), centroid, radius)
            ),
            spread_needed=needed,
            bound=bound,
        )

    def _estimate_line(self, sigma: float | None) -> ContactEstimate:
        spec, n, origin = self.spec, self._count, self._origin
        assert origin is not None
        check_samples(n, 4, spec.name)
        centroid, scatter = self._centroid_scatter()
        values, vectors = np.linalg.eigh(scatter)
        direction = canonical_sign(vectors[:, 2])
        axis_1 = canonical_sign(vectors[:, 1])
        axis_2 = np.cross(direction, axis_1)
        along = np.append(direction, -direction @ centroid)
        form_1 = np.append(axis_1, -axis_1 @ centroid)
        form_2 = np.append(axis_2, -axis_2 @ centroid)
        unit_form = np.array([0.0, 0.0, 0.0, 1.0])
        sse0 = max(float(form_1 @ self._moment2_plain @ form_1 + form_2 @ self._moment2_plain @ form_2), 0.0)
        sse_w = max(float(form_1 @ self._moment2 @ form_1 + form_2 @ self._moment2 @ form_2), 0.0)
        sigma_used, source = resolve_sigma(sigma, sse_w, 2 * self._weight - 4, 2 * self._weight, spec.name)
        # parameters (tilt_1, tilt_2, shift_1, shift_2); residual k: r_k - t_k tau - s_k
        zero = np.zeros(4)
        jac_1 = np.array([-along, zero, -unit_form, zero])  # forms of dr_1/dtheta
        jac_2 = np.array([zero, -along, zero, -unit_form])
        bread = jac_1 @ self._moment2 @ jac_1.T + jac_2 @ self._moment2 @ jac_2.T
        score = np.array(
            [
                -np.outer(along, form_1),
                -np.outer(along, form_2),
                -np.outer(form_1, unit_form),
                -np.outer(form_2, unit_form),
            ]
        )
        meat = np.einsum("ajk,blm,jklm->ab", score, score, self._moment4)
        bread_inv = pseudo_inverse(bread)
        covariance = sandwich(bread_inv, meat, n, 4)
        isotropic = sigma_used**2 * bread_inv
        spread = Spread.of(bread, self._weight)

        extent = float(np.sqrt(max(values[2], 0.0)))
        needed = spread_needed(self._jitter(axis_1, axis_2))
        weak: list[FloatArray] = []
        notes: list[str] = []
        if extent < needed:
            weak = line_direction_weak()
            notes.append(
                f"the swept points spread only {extent * 1e3:.3g} mm (rms) along world direction "
                f"{fmt_vec(direction)}; the line's direction is undetermined (slide the contact "
                f"at least {needed * 1e3:.3g} mm along the line)"
            )
        world_centroid = centroid + origin
        return contact_estimate(
            spec,
            samples_used=n,
            parameter_names=LINE_PARAMETERS,
            covariance=covariance,
            isotropic=isotropic,
            spread=spread,
            weak=weak,
            notes=notes,
            identified=(
                f"the swept points spread {extent * 1e3:.3g} mm (rms) along the line (needs "
                f"{needed * 1e3:.3g} mm)"
            ),
            rms_residual=float(np.sqrt(sse0 / n)),
            sigma=sigma_used,
            sigma_source=source,
            line=(world_centroid, direction),
            link_point=_robot_point(spec),
            message=line_parameter_note(axis_1, axis_2, world_centroid),
            geometry_covariance=self._geometry_covariance(
                lambda shape: self._line_from_sums(shape, direction, (axis_1, axis_2), centroid)
            ),
            spread_needed=needed,
        )



def _robot_point(spec: ContactSpec) -> FloatArray | None:
    """The link-frame contact point of a robot point shape (metres), None for any other shape."""
    return np.asarray(spec.shape.point, dtype=np.float64).copy() if isinstance(spec.shape, Point) else None


def _turned(shape_type: str) -> str:
    return {"edge": "edge", "face": "face normal"}.get(shape_type, "contact normal")


def _direction_note(shape_type: str, spread: float, direction: FloatArray) -> str:
    degrees = np.rad2deg(np.sqrt(max(spread, 0.0)))
    needed = np.rad2deg(np.sqrt(MIN_DIRECTION_SPREAD))
    if shape_type == "edge":
        return (
            f"the motion turned the edge by only {degrees:.2g} deg (rms) away from world "
            f"direction {fmt_vec(direction)}; the contact position along it is undetermined "
            f"(move the link through a larger angle, at least {needed:.2g} deg rms)"
        )
    return (
        f"the {_turned(shape_type)} tilted by only {degrees:.2g} deg (rms) towards world "
        f"direction {fmt_vec(direction)}; the contact position along it is undetermined "
        f"(tilt the link further, at least {needed:.2g} deg rms)"
    )


def accumulate(
    spec: ContactSpec,
    rotations: FloatArray,
    translations: FloatArray,
    weights: FloatArray | None = None,
) -> LinearAccumulator:
    """A `LinearAccumulator` fed with all poses in blocks of `lcest.jointlog.CHUNK_SAMPLES`
    samples (validated once)."""
    rot, trans = validate_poses(rotations, translations)
    acc = LinearAccumulator(spec)
    acc._weighting = False  # poses alone: no Jacobians to weigh them with
    for start in range(0, len(rot), CHUNK_SAMPLES):
        stop = start + CHUNK_SAMPLES
        acc._add(rot[start:stop], trans[start:stop], None if weights is None else weights[start:stop])
    return acc

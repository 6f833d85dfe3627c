"""Variable projection: solve the calibration over its nonlinear parameters only.

Most calibration unknowns enter the residuals *affinely*: every log's environment point, the
edge's perpendicular offsets, a face's offset, a plane's offset, a sphere's radius.  Only the
directions (tilts), joint offsets and the curved shapes' centres are truly nonlinear.  For fixed
nonlinear parameters ``n`` the affine ones ``l`` have a closed form (linear least squares), so
the problem can be solved over ``n`` alone with the residual ``r(n, l*(n))`` (Golub & Pereyra's
variable projection) and Kaufman's Jacobian ``(I - A A^+) J_n``, where ``A = dr/dl``.  At the
solution the gradient is exact (``A^T r = 0``), so the optimum is the joint problem's.

Why: scipy's trust-region solver takes a dense SVD of the Jacobian at every iteration, which
with every log's environment among the unknowns costs ``rows x unknowns^2`` and dominates the
whole solve.  Here the SVD is of a ``rows x (a few tilts)`` matrix, the affine parameters come
from a small normal matrix, and the reduced problem converges in fewer iterations.  The
optimiser is still scipy's ``least_squares`` (trf, bounds and ``x_scale`` on the nonlinear
parameters).

For edges against points (the paper's contact) the evaluation does not even pass over the
samples: every product the reduced problem needs is a quadratic form in the affine unknowns whose
coefficients are fixed moments of the link poses (`_EdgeMoments`), one BLAS product per log and
solve; an evaluation then costs the same for a thousand samples as for a million, and the
optimiser sees the residual compressed to a few rows with the same Gram matrix.

The solve stops like scipy's ``ftol`` test, but taken on the Gauss-Newton model (`_converged`):
near the optimum the measured change of the cost is below its rounding.

Where it does not apply the caller solves the joint problem as before: a robust loss (the inner
problem would not be linear), no affine free parameter, a blinding that mixes affine and
nonlinear parameters (see `blinding_projection`), joint offsets, or an inner normal matrix too
ill-conditioned to invert reliably.  The affine parameters' prior bounds are honoured by the
inner solve itself (the caller still checks them, and would finish jointly from there).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Union

import numpy as np
from lcest.calib.params import ShapeModel
from lcest.calib.problem import CalibrationProblem
from lcest.calib.residuals import BlockPoses, block_residual, edge_frame
from numpy.typing import NDArray
from scipy.optimize import least_squares, lsq_linear

from lcest.progress import advance
from lcest.shapes import Edge

FloatArray = NDArray[np.float64]
log = logging.getLogger(__name__)

#: Per (shape, environment) pair: the shape and environment parameter groups (name before the
#: dot) that enter its residual affinely, jointly (see calib.residuals for the residuals).
#: Pairs not listed have no affine parameter (the capsule; shapes added without an entry).
AFFINE_GROUPS: dict[tuple[str, str], tuple[tuple[str, ...], tuple[str, ...]]] = {
    # r = B(u)^T (R^T s - R^T t - p): affine in the edge point p and the environment point s
    ("edge", "point"): (("point",), ("point",)),
    # r = n^T (R^T s - R^T t - p0 - offset n0)
    ("face", "point"): (("offset",), ("point",)),
    ("point", "point"): (("point",), ("point",)),
    # r = N^T (R p + t) - h - radius: affine in p and h (not in the normal's tilts)
    ("point", "plane"): (("point",), ("offset",)),
    ("sphere", "plane"): (("center", "radius"), ("offset",)),
    # r = (I - m m^T)(R p + t - q): affine in p and the line's point q
    ("point", "line"): (("point",), ("point",)),
    # r = |R^T s - R^T t - c| - radius
    ("sphere", "point"): (("radius",), ()),
}

#: Smallest eigenvalue of the scaled inner normal matrix, relative to its largest, that is
#: inverted; below it the joint solver (whose trust region copes with near-singular directions)
#: takes over.
MIN_RELATIVE_EIGENVALUE = 1e-12
#: A blind direction's nonlinear part below this fraction of it is dropped (`blinding_projection`).
CLEAN_TOLERANCE = 1e-3
#: least_squares tolerances, the same for every calibration solve (see calib.calibrate).
XTOL, FTOL, GTOL = 1e-12, 1e-12, 1e-10


def _group(name: str) -> str:
    return name.split(".", maxsplit=1)[0]


def affine_mask(problem: CalibrationProblem) -> NDArray[np.bool_]:
    """Which entries of ``theta`` enter every residual row affinely (for the other entries fixed).

    Samples, references (environment points) and priors are all affine in these.  Joint offsets
    never are: they move the link poses.
    """
    mask = np.zeros(problem.size, dtype=bool)
    for c, shape in enumerate(problem.shapes):
        kinds = {problem.environments[(c, j)].kind for j in range(len(problem.sessions))}
        if len(kinds) != 1:
            continue
        shape_groups, _ = AFFINE_GROUPS.get((shape.type, kinds.pop()), ((), ()))
        for i in range(problem.shape_slices[c].start, problem.shape_slices[c].stop):
            mask[i] = _group(problem.slots[i].parameter.name) in shape_groups
    for b in problem.blocks:
        shape = problem.shapes[b.contact]
        env = problem.environments[(b.contact, b.session)]
        _, env_groups = AFFINE_GROUPS.get((shape.type, env.kind), ((), ()))
        for i in range(b.env_slice.start, b.env_slice.stop):
            mask[i] = _group(problem.slots[i].parameter.name) in env_groups
    return mask


@dataclass(frozen=True)
class SeparableFit:
    """The reduced solve's outcome over the whole ``theta`` (same meaning as least_squares')."""

    theta: FloatArray
    status: int
    message: str
    nfev: int
    cost: float
    within_bounds: bool  # every affine parameter inside its bounds


_Index = Union[slice, NDArray[np.int64]]


def _compact(index: NDArray[np.int64]) -> _Index:
    """A slice where the indices are consecutive (a view instead of a copy), else themselves."""
    if index.size and np.all(np.diff(index) == 1):
        return slice(int(index[0]), int(index[-1]) + 1)
    return index


@dataclass(frozen=True)
class _BlockColumns:
    """Where one block's Jacobian columns go: local columns of its shape's and its environment's
    Jacobians that are free and affine / nonlinear, and their positions among those unknowns."""

    shape_linear: _Index
    env_linear: _Index
    n_shape_linear: int
    linear_at: NDArray[np.int64]  # positions of shape_linear then env_linear among the affine
    linear_pairs: tuple[NDArray[np.intp], ...]  # np.ix_(linear_at, linear_at)
    linear_weight: FloatArray  # 1 / sigma times each one's scale
    shape_nonlinear: _Index
    shape_nonlinear_at: _Index
    env_nonlinear: _Index
    env_nonlinear_at: _Index
    # blinded problems: d(sample parameters of this block's affine columns) / d(scaled affine
    # unknowns) / sigma, (local, all affine); linear_at then covers all of them
    mix: FloatArray | None = None



class _Reduced:
    """The variable-projection residual and Kaufman Jacobian over the free nonlinear unknowns.

    Evaluated block by block from the per-pair analytic Jacobians (calib.residuals): the affine
    unknowns' normal matrix is accumulated from each block's few columns, so nothing of size
    rows x unknowns is ever formed.
    """

    def __init__(
        self, problem: CalibrationProblem, start: FloatArray, columns: NDArray[np.int64],
        mask: NDArray[np.bool_], scale: FloatArray, lower: FloatArray, upper: FloatArray,
    ) -> None:
        self.problem = problem
        self.theta = start.copy()
        self.linear = columns[mask[columns]]
        self.nonlinear = columns[~mask[columns]]
        self.linear_scale = scale[mask[columns]]
        self.linear_lower = lower[mask[columns]]
        self.linear_upper = upper[mask[columns]]
        lin_at = np.full(problem.size, -1, dtype=np.int64)
        lin_at[self.linear] = np.arange(self.linear.size)
        non_at = np.full(problem.size, -1, dtype=np.int64)
        non_at[self.nonlinear] = np.arange(self.nonlinear.size)
        self.lin_at, self.non_at = lin_at, non_at
        # Blinded (calib.identifiability): the samples see theta through the projection, which
        # here keeps affine and nonlinear unknowns apart (`_blinding_separable`) but mixes the
        # affine ones: d(sample parameters)/d(scaled affine unknowns).
        self.mixing = (
            None if problem.projection is None
            else problem.projection[:, self.linear] * self.linear_scale[None, :]
        )
        everything = np.arange(self.linear.size)
        self.blocks = []
        for b in problem.blocks:
            shape_index = np.arange(problem.shape_slices[b.contact].start,
                                    problem.shape_slices[b.contact].stop)
            env_index = np.arange(b.env_slice.start, b.env_slice.stop)
            shape_lin = np.flatnonzero(lin_at[shape_index] >= 0)
            env_lin = np.flatnonzero(lin_at[env_index] >= 0)
            shape_non = np.flatnonzero(non_at[shape_index] >= 0)
            env_non = np.flatnonzero(non_at[env_index] >= 0)
            at = np.r_[lin_at[shape_index[shape_lin]], lin_at[env_index[env_lin]]]
            inverse_sigma = 1.0 / float(problem.sigmas[b.contact])
            mix = None
            if self.mixing is not None:
                local = np.r_[shape_index[shape_lin], env_index[env_lin]]
                mix = self.mixing[local] * inverse_sigma
                at = everything
            self.blocks.append(_BlockColumns(
                _compact(shape_lin), _compact(env_lin), shape_lin.size, at, np.ix_(at, at),
                self.linear_scale[at] * inverse_sigma,
                _compact(shape_non), _compact(non_at[shape_index[shape_non]]),
                _compact(env_non), _compact(non_at[env_index[env_non]]), mix,
            ))
        # Rows that see one unknown each: references (environment points) and priors; a row's
        # residual is weight * (theta[index] - target).
        rows, index, weight, target = [], [], [], []
        for ref_rows, env_slice, env, ref in problem.reference_rows:
            for axis in range(3):
                rows.append(ref_rows.start + axis)
                index.append(env_slice.start + axis)
                weight.append(1.0 / ref.std)
                target.append(ref.point[axis] - env.point[axis])
        for k, i in enumerate(problem.prior_index):
            rows.append(problem.data_rows + k)
            index.append(int(i))
            weight.append(1.0 / problem.prior_std[k])
            target.append(0.0)
        self.single_rows = np.array(rows, dtype=np.int64)
        self.single_index = np.array(index, dtype=np.int64)
        self.single_weight = np.array(weight)
        self.single_target = np.array(target)
        lin_of, non_of = lin_at[self.single_index], non_at[self.single_index]
        self.single_affine = np.zeros((self.single_rows.size, self.linear.size))
        on = np.flatnonzero(lin_of >= 0)
        self.single_affine[on, lin_of[on]] = self.single_weight[on] * self.linear_scale[lin_of[on]]
        self.single_nonlinear = np.zeros((self.single_rows.size, self.nonlinear.size))
        on = np.flatnonzero(non_of >= 0)
        self.single_nonlinear[on, non_of[on]] = self.single_weight[on]
        self._row_groups: list[tuple[slice | NDArray[np.int64], NDArray[np.int64]]] = [
            (b.rows, cols.linear_at) for b, cols in zip(problem.blocks, self.blocks)
        ]
        self._row_groups.append((self.single_rows, np.arange(self.linear.size)))
        # the bounded inner solve's last active set: +1 at the upper bound, -1 lower, 0 free
        self._at_upper: NDArray[np.int64] | None = None

    def evaluate(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """(theta with the optimal affine part, residuals there, Kaufman Jacobian) at ``z``;
        None when the affine unknowns' normal matrix is too ill-conditioned to invert.

        One pass over the blocks at the previous evaluation's affine values: the affine columns
        ``A`` do not depend on them, so the closed-form optimum and the residuals there
        (``r + A step``) are exact.  The nonlinear columns do depend on them and are taken from
        the same pass, one evaluation behind; the lag vanishes as the solve converges (the
        affine values stop moving), so the stationary point is the joint problem's."""
        theta = self.theta.copy()
        theta[self.nonlinear] = z
        affine, gram, gradient, residuals, jac = self._pass(theta)
        solved = self._affine_step(theta, gram, gradient)
        if solved is None:
            return None
        step, free = solved
        # Kaufman: the nonlinear columns projected off the free affine ones (those at a bound
        # stay there, locally constant)
        cross = np.zeros((step.size, jac.shape[1]))  # A^T J_n
        for (rows, at), a in zip(self._row_groups, affine):
            cross[at] += a.T @ jac[rows]
        solution = np.zeros_like(cross)
        if np.any(free):
            solution[free] = np.linalg.solve(gram[np.ix_(free, free)], cross[free])
        for (rows, at), a in zip(self._row_groups, affine):
            residuals[rows] += a @ step[at]
            jac[rows] -= a @ solution[at]
        return theta, residuals, jac

    def _pass(
        self, theta: FloatArray
    ) -> tuple[list[FloatArray], FloatArray, FloatArray, FloatArray, FloatArray]:
        """At ``theta``: the scaled affine columns per row group (blocks, then references and
        priors), ``A^T A``, ``A^T r``, the weighted residuals and the nonlinear columns."""
        problem = self.problem
        n_lin = self.linear.size
        gram = np.zeros((n_lin, n_lin))
        gradient = np.zeros(n_lin)
        residuals = np.empty(problem.rows)
        jac = np.zeros((problem.rows, self.nonlinear.size))
        affine = []
        seen = problem.sample_theta(theta)
        for j, (b, cols) in enumerate(zip(problem.blocks, self.blocks)):
            res = block_residual(
                problem.shapes[b.contact], seen[problem.shape_slices[b.contact]],
                problem.environments[(b.contact, b.session)], seen[b.env_slice], b.poses,
                jacobian=True,
            )
            assert res.d_shape is not None and res.d_env is not None
            rows = b.rows.stop - b.rows.start
            # each sample's whitening (calib.whitening), as CalibrationProblem.residuals applies it
            d_shape = problem.whitened(j, res.d_shape).reshape(rows, -1)
            d_env = problem.whitened(j, res.d_env).reshape(rows, -1)
            weight = 1.0 / problem.sigmas[b.contact]
            r = residuals[b.rows]
            np.multiply(problem.whitened(j, res.residuals).ravel(), weight, out=r)
            part = jac[b.rows]
            part[:, cols.shape_nonlinear_at] = d_shape[:, cols.shape_nonlinear] * weight
            part[:, cols.env_nonlinear_at] = d_env[:, cols.env_nonlinear] * weight
            if cols.mix is None:
                a = np.empty((rows, cols.linear_at.size))
                a[:, : cols.n_shape_linear] = d_shape[:, cols.shape_linear]
                a[:, cols.n_shape_linear :] = d_env[:, cols.env_linear]
                a *= cols.linear_weight
            else:
                a = np.concatenate([d_shape[:, cols.shape_linear], d_env[:, cols.env_linear]],
                                   axis=1) @ cols.mix
            gram[cols.linear_pairs] += a.T @ a
            gradient[cols.linear_at] += a.T @ r
            affine.append(a)
        single = self.single_weight * (theta[self.single_index] - self.single_target)
        residuals[self.single_rows] = single
        jac[self.single_rows] = self.single_nonlinear
        affine.append(self.single_affine)
        gram += self.single_affine.T @ self.single_affine
        gradient += self.single_affine.T @ single
        return affine, gram, gradient, residuals, jac

    def _affine_step(
        self, theta: FloatArray, gram: FloatArray, gradient: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_]] | None:
        """Move ``theta``'s affine unknowns (and the next evaluation's start) to their optimum
        for the normal matrix ``gram`` and gradient ``A^T r`` (scaled units), within their
        bounds; returns the step and which of them are free (not at a bound), or None when the
        normal matrix is too ill-conditioned to invert."""
        eigenvalues, vectors = np.linalg.eigh(gram)
        if not eigenvalues[-1] > 0.0 or eigenvalues[0] < MIN_RELATIVE_EIGENVALUE * eigenvalues[-1]:
            return None
        step = -(vectors @ ((vectors.T @ gradient) / eigenvalues))
        values = theta[self.linear]
        moved = values + self.linear_scale * step
        free = np.ones(step.size, dtype=bool)
        if np.any(moved < self.linear_lower) or np.any(moved > self.linear_upper):
            step, free = self._bounded(values, gram, gradient)
        theta[self.linear] = values + self.linear_scale * step
        self.theta[self.linear] = theta[self.linear]
        return step, free

    def _bounded(
        self, values: FloatArray, gram: FloatArray, gradient: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """The affine step (scaled units) within the affine unknowns' bounds, and which of them
        are free (not at a bound).

        The previous evaluation's active set is tried first (its KKT conditions checked: the
        free ones inside their bounds, the held ones pushing outward); otherwise a
        box-constrained linear least squares on the Cholesky factor
        (``|A d + r|^2 = |L^T d + L^-1 A^T r|^2 + const``)."""
        lo = (self.linear_lower - values) / self.linear_scale
        hi = (self.linear_upper - values) / self.linear_scale
        if self._at_upper is not None:
            step = _kkt_step(gram, gradient, lo, hi, self._at_upper)
            if step is not None:
                return step, self._at_upper == 0
        factor = np.linalg.cholesky(gram)
        target = -np.linalg.solve(factor, gradient)
        step = np.clip(lsq_linear(factor.T, target, bounds=(lo, hi), method="bvls", tol=1e-14).x,
                       lo, hi)
        free = (step > lo + 1e-12) & (step < hi - 1e-12)
        self._at_upper = np.where(free, 0, np.where(step >= hi - 1e-12, 1, -1))
        return step, free


class _EdgeMoments(_Reduced):
    """The same reduced problem for edge-against-point contacts, from per-log moments.

    An edge sample's residual is ``r_i = w B^T W_i xi`` (``w = 1/sigma``): ``B`` the two unit axes
    across the edge (from its tilts), ``W_i`` fixed by the link pose and ``xi`` the environment
    and edge offsets (see `_moment_tensor`).  Its tilt derivatives are ``w D_k^T W_i xi`` with
    ``D_k = d b_k / d tilts``.  So every sum of products the solve needs is
    ``xi^T (sum_i W_i^T P W_i) xi`` for a few 3x3 ``P``: linear in the per-log tensor
    ``K = sum_i W_i (x) W_i`` (3 x 3 x 7 x 7), formed once per solve, so each evaluation costs the
    same for a thousand samples as for a million.  The optimiser sees the residual compressed to
    ``k + 1`` rows with the same ``J^T J``, ``J^T r`` and ``r^T r`` (a Cholesky factor of the
    projected Gram matrix), hence the same steps; the affine part is solved at each evaluation's
    own nonlinear values, so the Kaufman Jacobian has no lag.
    """

    def __init__(
        self, problem: CalibrationProblem, start: FloatArray, columns: NDArray[np.int64],
        mask: NDArray[np.bool_], scale: FloatArray, lower: FloatArray, upper: FloatArray,
    ) -> None:
        super().__init__(problem, start, columns, mask, scale, lower, upper)
        self.moments = []
        for b in problem.blocks:
            shape = problem.shapes[b.contact]
            env = problem.environments[(b.contact, b.session)]
            first = problem.shape_slices[b.contact].start
            index = np.r_[np.arange(b.env_slice.start, b.env_slice.stop), first, first + 1]
            lin = self.lin_at[index]
            free = np.flatnonzero(lin >= 0)
            tilts = self.non_at[[first + 2, first + 3]]
            edge = shape.nominal
            assert isinstance(edge, Edge)  # solve_separable picks this class for edges only
            tensor, along, unwhiten = _moment_tensor(
                b.poses, env.point, np.asarray(edge.point, float),
                np.asarray(edge.direction, float), shape.e1, shape.e2,
            )
            unwhiten_free, linear_at = unwhiten[:, free], lin[free]
            scale_at = self.linear_scale[lin[free]]
            if self.mixing is not None:  # blinded: every affine unknown may move this block
                unwhiten_free = unwhiten[:, free] @ (self.mixing[index[free]] / self.linear_scale)
                linear_at = np.arange(self.linear.size)
                scale_at = self.linear_scale
            self.moments.append(_BlockMoments(
                tensor, along, unwhiten, unwhiten_free, index, free, linear_at, scale_at,
                np.flatnonzero(tilts >= 0), tilts[tilts >= 0],
                1.0 / float(problem.sigmas[b.contact]),
            ))

    def evaluate(self, z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        problem = self.problem
        theta = self.theta.copy()
        theta[self.nonlinear] = z
        k, n_lin = self.nonlinear.size, self.linear.size
        seen = problem.sample_theta(theta)
        frames = {c: _edge_projectors(shape, seen[problem.shape_slices[c]])
                  for c, shape in enumerate(problem.shapes)}
        gram = np.zeros((n_lin, n_lin))
        gradient = np.zeros(n_lin)
        quads = []
        for b, m in zip(problem.blocks, self.moments):
            # (6 x 6) sums of W^T P W over the samples, for each P of _edge_projectors
            q = (frames[b.contact] @ m.tensor).reshape(-1, 7, 7) * m.weight**2
            quads.append(q)
            xi = m.unwhiten @ np.r_[seen[m.index], 1.0, m.along]
            gram[np.ix_(m.linear_at, m.linear_at)] += (
                m.unwhiten_free.T @ q[0] @ m.unwhiten_free * np.outer(m.scale, m.scale)
            )
            gradient[m.linear_at] += m.unwhiten_free.T @ (q[0] @ xi) * m.scale
        single = self.single_weight * (theta[self.single_index] - self.single_target)
        gram += self.single_affine.T @ self.single_affine
        gradient += self.single_affine.T @ single
        solved = self._affine_step(theta, gram, gradient)
        if solved is None:
            return None
        _, free = solved
        # Gram of Z = [J_n, r] and Z^T A at the new affine values
        zz = np.zeros((k + 1, k + 1))
        za = np.zeros((k + 1, n_lin))
        seen = problem.sample_theta(theta)
        for m, q in zip(self.moments, quads):
            xi = m.unwhiten @ np.r_[seen[m.index], 1.0, m.along]
            rows = np.r_[m.tilt_at, k]  # where this block's tilt columns and r go in Z
            tl = m.tilts
            t = tl.size
            # q[0]: B B^T; q[1 + j]: D_j B^T (tilt j against r); q[3 + 2 j + l]: D_j D_l^T
            against_r = q[1 + tl]
            pairs = q[3 + 2 * tl[:, None] + tl[None, :]]
            right = np.empty((t + 1, 7))  # xi^T Q(P): with r, with a tilt
            right[:t] = np.einsum("a,jab->jb", xi, against_r)
            right[t] = xi @ q[0]
            block = np.empty((t + 1, t + 1))
            block[t, t] = right[t] @ xi
            block[:t, t] = block[t, :t] = right[:t] @ xi
            block[:t, :t] = np.einsum("a,jlab,b->jl", xi, pairs, xi)
            zz[np.ix_(rows, rows)] += block
            # Z^T A: an affine column a is (B^T W e_a), so tilt j against it is xi^T Q(D_j B^T) e_a
            za[np.ix_(rows, m.linear_at)] += right @ m.unwhiten_free * m.scale
        single = self.single_weight * (theta[self.single_index] - self.single_target)
        z_single = np.column_stack([self.single_nonlinear, single])
        zz += z_single.T @ z_single
        za += z_single.T @ self.single_affine
        if np.any(free):
            za_free = za[:, free]
            zz -= za_free @ np.linalg.solve(gram[np.ix_(free, free)], za_free.T)
        return theta, *_square_root(zz, k)


def _square_root(gram: NDArray[np.floating], k: int) -> tuple[FloatArray, FloatArray]:
    """``(r, J)`` with ``[J r]^T [J r] = gram`` ((k+1) x (k+1), r last): the Cholesky factor,
    which keeps ``r^T r`` exactly the Gram matrix's last entry (the cost), or an eigenvalue
    square root where the matrix is only semi-definite (a perfect fit)."""
    symmetric = (0.5 * (gram + gram.T)).astype(np.float64)
    try:
        root = np.linalg.cholesky(symmetric).T  # upper triangular, root^T root = gram
    except np.linalg.LinAlgError:
        values, vectors = np.linalg.eigh(symmetric)
        root = np.sqrt(np.clip(values, 0.0, None))[:, None] * vectors.T
    return np.asarray(root[:, k]), np.asarray(root[:, :k])


@dataclass(frozen=True)
class _BlockMoments:
    """One edge block's moment tensor and where its unknowns sit."""

    tensor: FloatArray  # (9, 49): sum_i V_i[j, a] V_i[l, b], rows (j, l), columns (a, b)
    along: float  # the mean along-edge part taken out of W's constant column (metres)
    unwhiten: FloatArray  # (7, 7) U with W_i xi = V_i (U xi), V_i the whitened W_i
    unwhiten_free: FloatArray  # its columns of the free affine unknowns
    index: NDArray[np.int64]  # theta indices of xi[0:5] (environment point, edge offsets)
    free: NDArray[np.int64]  # which of xi[0:5] are free affine unknowns
    linear_at: NDArray[np.int64]  # their positions among the affine unknowns
    scale: FloatArray  # their scales
    tilts: NDArray[np.int64]  # which of the edge's two tilts are free
    tilt_at: NDArray[np.int64]  # their positions among the nonlinear unknowns
    weight: float  # 1 / sigma


def _moment_tensor(
    poses: BlockPoses, s0: FloatArray, p0: FloatArray, u0: FloatArray, e1: FloatArray,
    e2: FloatArray,
) -> tuple[FloatArray, float, FloatArray]:
    """The moments of one edge block (see `_EdgeMoments`): ``sum_i V_i[j, a] V_i[l, b]`` as a
    (9, 49) matrix, the mean along-edge offset ``m`` and the (7, 7) map ``U``.

    ``W_i = [R_i^T, -e1, -e2, c_i - m u0, u0]`` with ``c_i = R_i^T s0 - R_i^T t_i - p0`` and
    ``xi = (offsets, 1, m)`` give the edge-to-point vector ``W_i xi`` of sample i.  Its columns are
    far from orthogonal (an edge offset and the contact points along the joint axis nearly cancel,
    and may both sit centimetres from the start), so ``xi^T (sum W^T P W) xi`` would cancel large
    terms and leave the cost ~1e-10 rough.  The moments are therefore taken of the whitened
    ``V_i = W_i U^-1`` (columns orthonormal over the samples) with ``U xi`` as the unknowns: the
    quadratic forms then add terms of the size of the result, about as exact as a float64 pass
    over the samples, at the cost of two BLAS products per log and solve."""
    n = poses.count
    constant = poses.rotations_t @ s0 - poses.local_origin - p0
    along = float(np.mean(constant @ u0))
    w = np.empty((n, 3, 7))
    w[:, :, 0:3] = poses.rotations_t
    w[:, :, 3] = -e1
    w[:, :, 4] = -e2
    w[:, :, 5] = constant - along * u0
    w[:, :, 6] = u0
    flat = w.reshape(n * 3, 7)
    values, vectors = np.linalg.eigh(flat.T @ flat)
    values = np.maximum(values, values[-1] * 1e-30)
    whitened = (flat @ (vectors / np.sqrt(values))).reshape(n, 21)
    product = whitened.T @ whitened  # rows (j, a), columns (l, b)
    tensor = product.reshape(3, 7, 3, 7).transpose(0, 2, 1, 3).reshape(9, 49)
    return tensor, along, (vectors * np.sqrt(values)).T


def _edge_projectors(shape: ShapeModel, x: FloatArray) -> FloatArray:
    """The 3x3 matrices P (flattened, as rows) whose moments an edge block needs at offsets
    ``x``: ``B B^T``, then ``D_j B^T`` per tilt j, then ``D_j D_i^T`` per pair (j, i) of tilts
    (all tilts, free or not; `_EdgeMoments` picks)."""
    f = shape.features(x)
    b1, b2, db1, db2 = edge_frame(f.direction, shape.e1)
    d1, d2 = db1 @ f.d_direction[:, 2:4], db2 @ f.d_direction[:, 2:4]  # (3, 2) per axis
    out = [np.outer(b1, b1) + np.outer(b2, b2)]
    out += [np.outer(d1[:, j], b1) + np.outer(d2[:, j], b2) for j in range(2)]
    out += [np.outer(d1[:, j], d1[:, i]) + np.outer(d2[:, j], d2[:, i])
            for j in range(2) for i in range(2)]
    return np.array([p.ravel() for p in out])


def _kkt_step(
    gram: FloatArray, gradient: FloatArray, lo: FloatArray, hi: FloatArray,
    side: NDArray[np.int64],
) -> FloatArray | None:
    """The minimiser of ``d^T G d / 2 + g^T d`` within ``lo <= d <= hi`` if ``side`` (+1 at the
    upper bound, -1 at the lower, 0 free) is its active set, else None (convex: KKT suffice)."""
    free = side == 0
    step = np.where(side > 0, hi, np.where(side < 0, lo, 0.0))
    if np.any(free):
        rhs = -(gradient[free] + gram[np.ix_(free, ~free)] @ step[~free])
        try:
            step[free] = np.linalg.solve(gram[np.ix_(free, free)], rhs)
        except np.linalg.LinAlgError:
            return None
        if np.any(step[free] <= lo[free]) or np.any(step[free] >= hi[free]):
            return None
    slope = gram @ step + gradient  # d(objective)/d(step): a held one must push out
    if np.any(slope[side > 0] > 0.0) or np.any(slope[side < 0] < 0.0):
        return None
    return np.asarray(step, dtype=np.float64)


def solve_separable(
    problem: CalibrationProblem,
    start: FloatArray,
    columns: NDArray[np.int64],
    lower: FloatArray,
    upper: FloatArray,
    scale: FloatArray,
    max_nfev: int,
) -> SeparableFit | None:
    """Minimise the weighted squared residuals over ``theta[columns]`` by variable projection.

    ``lower``, ``upper`` and ``scale`` are per entry of ``columns`` (bounds and ``x_scale``); the
    bounds are enforced on the nonlinear parameters and checked on the affine ones.  Returns None
    where variable projection does not apply (see the module docstring); the caller then solves
    the joint problem.
    """
    if not _rows_supported(problem, start, columns):
        return None
    mask = affine_mask(problem)
    if not _blinding_separable(problem, mask):
        return None
    linear = mask[columns]
    if not np.any(linear):
        return None
    nonlinear = ~linear
    # the moments sum plain products over the samples: no per-sample whitening in them
    edges = problem.whitening is None and all(
        problem.shapes[b.contact].type == "edge"
        and problem.environments[(b.contact, b.session)].kind == "point"
        for b in problem.blocks
    )
    kind = _EdgeMoments if edges else _Reduced
    reduced = kind(problem, start, columns, mask, scale, lower, upper)
    first = reduced.evaluate(start[columns[nonlinear]])
    if first is None:
        log.debug("variable projection: inner normal matrix near singular; joint solve instead")
        return None
    if not np.any(nonlinear):  # affine in every free parameter: the inner solve is the answer
        best, residuals, _ = first
        residuals = problem.residuals(best)
        return _fit(best, 1, "affine in every free parameter: solved in closed form", 1,
                    residuals, columns[linear], lower[linear], upper[linear])
    # Only the Jacobian of the last evaluation is kept: trf asks for it at the point it has just
    # evaluated (and accepted).
    cache: dict[str, FloatArray] = {}
    count = [2]  # the evaluations before and after least_squares'

    def fun(z: FloatArray) -> FloatArray:
        out = reduced.evaluate(z)
        count[0] += 1
        advance("solver evaluations", count[0])
        if out is None:  # the inner problem became singular on the way: give up cleanly
            raise _Singular
        cache["z"], cache["r"], cache["jac"] = z.copy(), out[1], out[2]
        return out[1]

    def jac(z: FloatArray) -> FloatArray:
        if "z" not in cache or not np.array_equal(z, cache["z"]):
            fun(z)
        if _converged(cache["r"], cache["jac"]):
            raise _Converged(z)
        return cache["jac"]

    lo, hi, sc = lower[nonlinear], upper[nonlinear], scale[nonlinear]
    z0 = np.clip(start[columns[nonlinear]], lo + 1e-12 * sc, hi - 1e-12 * sc)
    try:
        fit = least_squares(fun, z0, jac=jac, bounds=(lo, hi), method="trf", x_scale=sc,
                            max_nfev=max_nfev, xtol=XTOL, ftol=FTOL, gtol=GTOL)
        x, status, message = fit.x, int(fit.status), str(fit.message)
    except _Singular:
        log.debug("variable projection: inner normal matrix turned singular; joint solve instead")
        return None
    except _Converged as done:
        x, status = done.z, 2
        message = "a Gauss-Newton step would lower the cost by less than ftol"
    final = reduced.evaluate(x)
    if final is None:
        return None
    best, residuals, _ = final
    if kind is _EdgeMoments:  # its residuals are compressed: report the cost of the real ones
        residuals = problem.residuals(best)
    log.debug("variable projection over %d nonlinear + %d affine unknowns: %d evaluations, %s",
              int(np.count_nonzero(nonlinear)), int(np.count_nonzero(linear)), count[0], message)
    return _fit(best, status, message, count[0], residuals, columns[linear], lower[linear],
                upper[linear])


def _blinding_separable(problem: CalibrationProblem, mask: NDArray[np.bool_]) -> bool:
    """True when the blinding projection (if any) leaves the nonlinear unknowns alone: then the
    samples' parameters are the nonlinear ones plus an affine map of the affine ones, and the
    residuals stay affine in those (see `blinding_projection`)."""
    projection = problem.projection
    if projection is None:
        return True
    nonlinear = ~mask
    return bool(
        np.array_equal(projection[np.ix_(nonlinear, nonlinear)], np.eye(int(nonlinear.sum())))
        and not np.any(projection[np.ix_(mask, nonlinear)])
        and not np.any(projection[np.ix_(nonlinear, mask)])
    )


def blinding_projection(
    problem: CalibrationProblem, blind: FloatArray, columns: NDArray[np.int64], scales: FloatArray
) -> FloatArray | None:
    """The projection of `Identifiability.projection` for blind directions that lie in the
    affine unknowns, their negligible nonlinear components dropped; None when one has a real
    nonlinear part (below ``CLEAN_TOLERANCE`` of the direction counts as negligible).

    The directions a motion does not explore are found numerically: a combination of affine
    unknowns (an edge offset and every contact point along a joint axis) comes out with ~1e-5 of
    tilt in it from noise and the finite motion.  Without that the blinded problem keeps the
    affine/nonlinear split exactly, and its re-solves can use variable projection too.
    """
    full = np.eye(problem.size)
    if blind.shape[1] == 0:
        return full
    affine = affine_mask(problem)[columns]
    for j in range(blind.shape[1]):
        if np.linalg.norm(blind[~affine, j]) > CLEAN_TOLERANCE * np.linalg.norm(blind[:, j]):
            return None
    basis, _ = np.linalg.qr(blind[affine])
    inside = columns[affine]
    local = np.eye(inside.size) - basis @ basis.T
    full[np.ix_(inside, inside)] = scales[affine, None] * local / scales[None, affine]
    return full


def _rows_supported(
    problem: CalibrationProblem, start: FloatArray, columns: NDArray[np.int64]
) -> bool:
    """Joint offsets (differenced through the kinematics; the evaluators use the stored link
    poses, so also fixed non-zero ones) and references on anything but an environment point are
    left to the joint solver."""
    offsets = np.arange(problem.offset_slice.start, problem.offset_slice.stop)
    if np.isin(offsets, columns).any() or np.any(start[offsets]):
        return False
    return all(env.kind == "point" for _, _, env, _ in problem.reference_rows)


def _converged(residuals: FloatArray, jac: FloatArray) -> bool:
    """True when even a full Gauss-Newton step from here would lower the cost by less than
    ``FTOL`` of it: scipy's ``ftol`` test, taken on the model rather than on the change of the
    cost, which near the optimum is below the cost's rounding (trf would otherwise spend its
    last evaluations shrinking the trust region on rounding noise)."""
    gradient = jac.T @ residuals
    try:
        step = np.linalg.lstsq(jac, residuals, rcond=None)[0]
    except np.linalg.LinAlgError:
        return False
    predicted = 0.5 * float(gradient @ step)
    return predicted <= FTOL * 0.5 * float(residuals @ residuals)


class _Converged(Exception):
    """Raised from the Jacobian callback when the solve has converged (see `_converged`)."""

    def __init__(self, z: FloatArray) -> None:
        super().__init__("converged")
        self.z = z.copy()


class _Singular(Exception):
    """The inner normal matrix is too ill-conditioned at a point the optimiser tried."""


def _fit(
    theta: FloatArray, status: int, message: str, nfev: int, residuals: FloatArray,
    linear_columns: NDArray[np.int64], lower: FloatArray, upper: FloatArray,
) -> SeparableFit:
    values = theta[linear_columns]
    inside = bool(np.all(values >= lower) and np.all(values <= upper))
    return SeparableFit(theta, status, message, nfev, 0.5 * float(residuals @ residuals), inside)

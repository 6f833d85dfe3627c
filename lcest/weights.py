"""Per-sample residual covariance from joint noise: the weights of the efficient closed forms.

The joint angles carry the noise (``q_i + eps_i``, ``eps_i ~ N(0, Sigma_q)``, one variance per
joint), so a sample's residual ``r_i`` (k components, `lcest.residuals.components`) has, to first
order, the covariance

    Sigma_i = G_i Sigma_q G_i^T,        G_i = d r_i / d q   (k x nv),

where ``G_i`` is the motion of the contact's *link point* (the point of the robot shape that
touches, `ResidualSubspace.link_points`) projected on the residual's own subspace
(`ResidualSubspace.basis`): the plane normal to the edge for an edge, the face normal for a face,
all of space for a robot point against a point, the environment plane's normal for a swept point.
The projection is the trap `/work/shared/method.md` names: differentiating the 3-vector
``(I - u u^T)(p - A)`` instead gives a third direction (along the edge) that vanishes only at the
exact answer; its pseudo-inverse then leaks a huge weight into the residual plane.  Here the
residual is written in its k-dimensional basis, so ``Sigma_i`` is k x k and never has that
spurious direction.

``W_i = Sigma_i^-1`` (k x k) weights sample i in the efficient (Gauss-Markov) estimator; the
Fisher information of the environment parameters is ``F = sum_i M_i^T W_i M_i`` (``M_i`` the
residual's derivative with respect to them) and ``F^-1`` the Cramer-Rao bound for joint noise
alone (`lcest.linear.LinearAccumulator` builds both).  A degenerate sample (a pose where the joints
do not move the residual in some direction, a singular arm) would get an infinite weight: every
``Sigma_i`` is floored by ``RELATIVE_FLOOR * trace(Sigma_i) / k + ABSOLUTE_FLOOR`` on its diagonal
before inverting, which caps one sample's anisotropy at ``1 / RELATIVE_FLOOR`` and its weight at
``1 / ABSOLUTE_FLOOR``.

Public API (the consumers: the batch closed forms in `lcest.linear`, ``--follow`` through the same
accumulator, calibrate's whitened residuals):

* `ResidualSubspace` and its constructors `point_subspace` (edge/face/point against an
  environment point), `plane_subspace` (robot point or sphere centre against a plane),
  `line_subspace` (robot point against a line), `normal_subspace` (any scalar distance along
  given normals, e.g. a capsule's or a mesh's contact normal);
* `residual_base_rows`: a point subspace's basis and the shape's reference points alone;
* `residual_jacobians` (``G_i``, n x k x nv, from `lcest.robot.RobotModel.frame_jacobians`);
* `joint_variances` (``Sigma_q`` diagonal per joint from the per-kind noise) and
  `fit_joint_noise` (the per-kind noise from the successive differences of the residuals);
* `residual_covariances` (``Sigma_i``), `information_weights` (``W_i``, floored),
  `whitening` (``L_i`` with ``L_i Sigma_i L_i^T = I``, for whitened residuals ``L_i r_i``),
  `world_weights` (``B_i W_i B_i^T``, the 3 x 3 world-frame weight of a point residual);
* `sample_weights`: all of it for one chunk of a closed-form contact.

Units: joint variances rad^2 (revolute, continuous) and m^2 (prismatic); positions world frame,
metres; ``Sigma_i`` m^2, ``W_i`` 1/m^2.  Pure numpy, vectorised over samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lcest.common import FloatArray
from lcest.eiv import white_noise_fit
from lcest.jointnoise import JointNoise
from lcest.shapes import Edge, Face, Point, Shape, Sphere

#: Diagonal floor of every ``Sigma_i``, relative to its mean eigenvalue ``trace / k``: caps a
#: sample's anisotropy at 1e6 (the PUMA edge sessions reach about 300 between the two in-plane
#: directions), so a pose where the joints cannot move the residual along some direction gets a
#: large, finite weight there instead of an infinite one.
RELATIVE_FLOOR = 1e-6
#: Absolute diagonal floor of every ``Sigma_i`` (m^2): a sample the joints do not move at all
#: (or a log without joint noise) weighs at most 1e18 per m^2 instead of infinitely.
ABSOLUTE_FLOOR = 1e-18


@dataclass(frozen=True)
class ResidualSubspace:
    """Where each sample's residual lives and which link point moves it.

    ``basis`` (n, 3, k): orthonormal world columns spanning the residual's own subspace (the
    residual in components is ``basis_i^T`` times its world vector); ``link_points`` (n, 3): the
    world position, per sample, of the point of the robot shape whose motion moves the residual;
    ``sign``: +1 when the residual grows with the link point's motion (robot minus environment,
    as for a swept point against a plane), -1 when it shrinks (environment minus robot, the
    closed forms' ``p - A`` against an environment point).  ``G_i = sign basis_i^T J_i`` with
    ``J_i`` the link point's linear velocity Jacobian.
    """

    basis: FloatArray
    link_points: FloatArray
    sign: float

    @property
    def components(self) -> int:
        """k, the residual components per sample."""
        return int(self.basis.shape[2])


def _unit(vectors: FloatArray) -> FloatArray:
    return np.asarray(vectors / np.linalg.norm(vectors, axis=1, keepdims=True), dtype=np.float64)


def _rotate(rotations: FloatArray, vector: object) -> FloatArray:
    """``R_i v`` (n, 3) for one link-frame vector, by columns (faster than a batched matmul)."""
    v = np.asarray(vector, dtype=np.float64)
    return np.asarray(rotations[:, :, 0] * v[0] + rotations[:, :, 1] * v[1]
                      + rotations[:, :, 2] * v[2], dtype=np.float64)


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """Row-wise cross products of (n, 3) arrays (numpy's np.cross is several times slower)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def normal_plane_basis(directions: FloatArray) -> FloatArray:
    """Two orthonormal world vectors normal to each unit direction (n, 3) -> (n, 3, 2)."""
    helper = np.zeros_like(directions)
    use_x = np.abs(directions[:, 0]) < 0.9
    helper[use_x, 0] = 1.0
    helper[~use_x, 1] = 1.0
    first = _unit(_cross(directions, helper))
    second = _cross(directions, first)
    return np.stack([first, second], axis=2)


def point_subspace(
    shape: Shape, rotations: FloatArray, translations: FloatArray, point: FloatArray
) -> ResidualSubspace:
    """The residual subspace of an edge, face or robot point against the environment point
    ``point`` (world, metres), with link poses rotations (n, 3, 3), translations (n, 3).

    The link point is the point of the shape nearest to ``point`` in each pose: the foot of the
    perpendicular on the edge or the face, the robot point itself.
    """
    point = np.asarray(point, dtype=np.float64)
    n = len(rotations)
    if isinstance(shape, Edge):
        anchor = _rotate(rotations, shape.point) + translations
        direction = _rotate(rotations, shape.direction)
        along = np.einsum("na,na->n", direction, point - anchor)
        basis = _edge_basis(shape, rotations)
        return ResidualSubspace(basis, anchor + direction * along[:, None], -1.0)
    if isinstance(shape, Face):
        anchor = _rotate(rotations, shape.point) + translations
        normal = _rotate(rotations, shape.normal)
        height = np.einsum("na,na->n", normal, point - anchor)
        return ResidualSubspace(normal[:, :, None], point - normal * height[:, None], -1.0)
    if not isinstance(shape, Point):
        raise TypeError(f"no closed-form residual subspace for a {shape.type} against a point")
    anchor = _rotate(rotations, shape.point) + translations
    return ResidualSubspace(np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), anchor, -1.0)


def _edge_basis(shape: Edge, rotations: FloatArray) -> FloatArray:
    """The plane normal to the edge (n, 3, 2): it turns with the link, a fixed link-frame basis
    rotated."""
    link_basis = normal_plane_basis(np.asarray(shape.direction, dtype=np.float64)[None])[0]
    return np.stack([_rotate(rotations, link_basis[:, 0]), _rotate(rotations, link_basis[:, 1])],
                    axis=2)


def residual_base_rows(
    shape: Shape, rotations: FloatArray, translations: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """`point_subspace`'s basis and the shape's reference point ``A_i`` of an edge, face or
    robot point, as rows over samples: (3, k, n) and (3, n), without the link point.
    ``B_i^T (p - A_i)`` equals ``B_i^T (p - X_i)`` (the two differ only outside the residual's
    subspace), so the weighted sums need no more: the cheap half of `point_subspace`, for the
    samples whose ``G_i`` is not evaluated (`lcest.linear.WEIGHT_STRIDE`).  All link-frame
    vectors are rotated in one matrix product (rounding differs from `point_subspace` by an ulp)."""
    n = len(rotations)
    if isinstance(shape, Edge):
        link_basis = normal_plane_basis(np.asarray(shape.direction, dtype=np.float64)[None])[0]
        vectors = np.column_stack([np.asarray(shape.point, dtype=np.float64), link_basis])
    elif isinstance(shape, Face):
        vectors = np.column_stack([shape.point, shape.normal]).astype(np.float64)
    elif isinstance(shape, Point):
        vectors = np.asarray(shape.point, dtype=np.float64)[:, None]
    else:
        raise TypeError(f"no closed-form residual subspace for a {shape.type} against a point")
    # (m, 3, n): [m, r, i] = (R_i v_m)_r, from the rotations laid out (a, r, i)
    turned = (vectors.T @ np.ascontiguousarray(rotations.transpose(2, 1, 0)).reshape(3, -1))
    turned = turned.reshape(len(vectors[0]), 3, n)
    anchor_rows = turned[0] + translations.T
    if isinstance(shape, Point):
        return np.broadcast_to(np.eye(3)[:, :, None], (3, 3, n)), anchor_rows
    return np.ascontiguousarray(turned[1:].transpose(1, 0, 2)), anchor_rows


def swept_point(shape: Shape) -> FloatArray:
    """The link-frame point a plane or line environment sweeps: a robot point, a sphere centre."""
    if isinstance(shape, Sphere):
        return np.asarray(shape.center, dtype=np.float64)
    if isinstance(shape, Point):
        return np.asarray(shape.point, dtype=np.float64)
    raise TypeError(f"a {shape.type} sweeps no single point")


def plane_subspace(
    shape: Shape, rotations: FloatArray, translations: FloatArray, normal: FloatArray
) -> ResidualSubspace:
    """The residual subspace (the plane's unit ``normal``, world) of a robot point or sphere
    centre swept over an environment plane: ``r_i = normal . X_i - offset``."""
    points = _rotate(rotations, swept_point(shape)) + translations
    basis = np.broadcast_to(np.asarray(normal, dtype=np.float64)[None, :, None], (len(points), 3, 1))
    return ResidualSubspace(basis.copy(), points, 1.0)


def line_subspace(
    shape: Shape, rotations: FloatArray, translations: FloatArray, direction: FloatArray
) -> ResidualSubspace:
    """The residual subspace (the plane normal to the line's unit ``direction``, world) of a
    robot point swept along an environment line."""
    points = _rotate(rotations, swept_point(shape)) + translations
    line = np.broadcast_to(np.asarray(direction, dtype=np.float64), points.shape)
    return ResidualSubspace(normal_plane_basis(np.ascontiguousarray(line)), points, 1.0)


def normal_subspace(normals: FloatArray, link_points: FloatArray, sign: float = 1.0) -> ResidualSubspace:
    """A scalar distance per sample along unit world ``normals`` (n, 3), moved by the world
    ``link_points`` (n, 3) (a curved or mesh shape's nearest point): ``G_i = sign n_i^T J_i``."""
    normals = np.asarray(normals, dtype=np.float64)
    return ResidualSubspace(normals[:, :, None].copy(), np.asarray(link_points, dtype=np.float64),
                            float(sign))


def residual_jacobians(
    subspace: ResidualSubspace, jacobians: FloatArray, translations: FloatArray
) -> FloatArray:
    """``G_i = d r_i / d q`` (n, k, nv) in the subspace's basis, from the link's frame Jacobians
    ``(n, 6, nv)`` (`lcest.robot.RobotModel.frame_jacobians`, world axes) and origins (n, 3)."""
    # b . (v + omega x d) = b . v + (d x b) . omega, d the lever from the frame origin: no
    # (n, 3, nv) point Jacobian is formed.  Computed on rows over samples (layout (k, nv, n),
    # returned as an (n, k, nv) view): elementwise row products beat batched 3x3 matmuls.
    basis = np.ascontiguousarray(subspace.basis.transpose(1, 2, 0))  # (3, k, n)
    lever = np.ascontiguousarray((subspace.link_points - translations).T)  # (3, n)
    rows = jacobians.transpose(1, 2, 0)  # (6, nv, n): contiguous for frame_jacobians' output
    k, nv = basis.shape[1], jacobians.shape[2]
    out = np.zeros((k, nv, len(lever[0])))
    for c in range(k):
        b = basis[:, c]
        turned = (lever[1] * b[2] - lever[2] * b[1], lever[2] * b[0] - lever[0] * b[2],
                  lever[0] * b[1] - lever[1] * b[0])
        for j in range(nv):
            row = out[c, j]
            for a in range(3):
                row += b[a] * rows[a, j]
                row += turned[a] * rows[3 + a, j]
    if subspace.sign != 1.0:
        out *= subspace.sign
    return np.asarray(out.transpose(2, 0, 1), dtype=np.float64)


def joint_variances(
    joint_kinds: Sequence[str], revolute: float | None, prismatic: float | None
) -> FloatArray:
    """``Sigma_q``'s diagonal (nv,): ``revolute`` (rad^2) for revolute and continuous joints,
    ``prismatic`` (m^2) for prismatic ones, in ``joint_kinds`` order (`RobotModel.joint_kinds`);
    None counts as 0."""
    return np.array([(prismatic if kind == "prismatic" else revolute) or 0.0
                     for kind in joint_kinds], dtype=np.float64)


def kind_sensitivity(residual_jacobian: FloatArray, joint_kinds: Sequence[str]) -> FloatArray:
    """Per sample and joint kind ``sum_k |d r_i / d q_k|^2`` (n, 2: revolute, prismatic), the
    sensitivities `lcest.jointnoise.joint_noise_fit` takes."""
    squared = np.einsum("nkj,nkj->nj", residual_jacobian, residual_jacobian)
    prismatic = np.array([kind == "prismatic" for kind in joint_kinds])
    return np.column_stack([squared[:, ~prismatic].sum(axis=1), squared[:, prismatic].sum(axis=1)])


def fit_joint_noise(
    residuals: FloatArray, residual_jacobian: FloatArray, joint_kinds: Sequence[str]
) -> JointNoise:
    """Joint noise per kind from consecutive samples' residual vectors (n, c), world metres,
    and their ``G_i`` (n, k, nv): `lcest.eiv.white_noise_fit` on the successive differences
    (the white part of the residuals, so a smooth geometry misfit does not inflate it)."""
    if len(residuals) < 2:
        return JointNoise(None, None, np.zeros((2, 2)), np.zeros(0, dtype=bool))
    sensitivity = kind_sensitivity(residual_jacobian, joint_kinds)
    noise, _, _ = white_noise_fit(residuals[1:], residuals[:-1], sensitivity[1:],
                                  residual_jacobian.shape[1])
    return noise


def residual_covariances(residual_jacobian: FloatArray, variances: FloatArray) -> FloatArray:
    """``Sigma_i = G_i diag(variances) G_i^T`` (n, k, k), m^2."""
    rows = residual_jacobian.transpose(1, 2, 0)  # (k, nv, n), contiguous for our G
    variances = np.asarray(variances, dtype=np.float64)
    k, nv = rows.shape[0], rows.shape[1]
    out = np.zeros((k, k, rows.shape[2]))
    for a in range(k):
        for b in range(a, k):
            for j in range(nv):
                if variances[j] != 0.0:
                    out[a, b] += variances[j] * rows[a, j] * rows[b, j]
            if b != a:
                out[b, a] = out[a, b]
    return np.asarray(out.transpose(2, 0, 1), dtype=np.float64)


def floored(covariances: FloatArray) -> FloatArray:
    """``Sigma_i`` (n, k, k) with `RELATIVE_FLOOR` and `ABSOLUTE_FLOOR` added to its diagonal."""
    k = covariances.shape[1]
    trace = np.einsum("nkk->n", covariances)
    ridge = RELATIVE_FLOOR * np.maximum(trace, 0.0) / k + ABSOLUTE_FLOOR
    out = covariances.copy()
    out[:, np.arange(k), np.arange(k)] += ridge[:, None]
    return out


def information_weights(covariances: FloatArray) -> FloatArray:
    """``W_i = Sigma_i^-1`` (n, k, k), 1/m^2, after the floor (`floored`): closed-form inverses
    for k = 1 and 2, batched LAPACK for k = 3."""
    sigma = floored(covariances)
    k = sigma.shape[1]
    if k == 1:
        return 1.0 / sigma
    if k == 2:
        a, b, d = sigma[:, 0, 0], sigma[:, 0, 1], sigma[:, 1, 1]
        det = a * d - b * b
        out = np.empty_like(sigma)
        out[:, 0, 0], out[:, 1, 1] = d / det, a / det
        out[:, 0, 1] = out[:, 1, 0] = -b / det
        return out
    return np.asarray(np.linalg.inv(sigma), dtype=np.float64)


def whitening(covariances: FloatArray) -> FloatArray:
    """``L_i`` (n, k, k) with ``L_i Sigma_i L_i^T = I`` (after the floor): the symmetric inverse
    square root, so ``L_i r_i`` (r_i in the subspace's basis) are unit-variance residuals whose
    sum of squares is ``sum r_i^T W_i r_i``."""
    values, vectors = np.linalg.eigh(floored(covariances))
    return np.asarray(np.einsum("nak,nk,nbk->nab", vectors, 1.0 / np.sqrt(values), vectors),
                      dtype=np.float64)


def world_weights(subspace: ResidualSubspace, weights: FloatArray) -> FloatArray:
    """``B_i W_i B_i^T`` (n, 3, 3), 1/m^2: the world-frame weight of a point residual, zero
    outside the residual's subspace (along the edge, in the face's plane)."""
    basis = subspace.basis
    return np.asarray(np.matmul(np.matmul(basis, weights), basis.transpose(0, 2, 1)),
                      dtype=np.float64)


@dataclass(frozen=True)
class SampleWeights:
    """One chunk's weighting: its `ResidualSubspace`, ``G_i`` (n, k, nv), ``Sigma_i`` and
    ``W_i`` (n, k, k)."""

    subspace: ResidualSubspace
    residual_jacobian: FloatArray
    covariances: FloatArray
    weights: FloatArray


def sample_weights(
    subspace: ResidualSubspace, jacobians: FloatArray, translations: FloatArray,
    variances: FloatArray,
) -> SampleWeights:
    """`residual_jacobians`, `residual_covariances` and `information_weights` of one chunk:
    frame Jacobians (n, 6, nv) and origins (n, 3) of the contact link, ``variances`` (nv,)."""
    g = residual_jacobians(subspace, jacobians, translations)
    sigma = residual_covariances(g, variances)
    return SampleWeights(subspace, g, sigma, information_weights(sigma))

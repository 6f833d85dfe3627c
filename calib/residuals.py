"""Per-sample residuals of one contact in one log, and their Jacobians.

The residual of sample i is the model's distance d(r, s, q_i) between robot shape and environment,
as a vector where the distance is the length of a perpendicular (edge against a point: its two
components across the edge; a point against a line: the 3-vector; smooth where the scalar
distance is not) and as a scalar otherwise (signed).  Everything is vectorised over samples.

Edge, face, point, box and mesh shapes against points work in the link frame: the environment
point seen from the link, ``y_i = R_i^T (s - t_i)``, so the shape parameters enter without any
per-sample rotation.  Jacobians are analytic for every pair except the capsule, whose clamped
segment makes a central difference the honest choice.

Box and mesh (rigid pose offsets, see :mod:`lcest.calib.params`) reuse estimate's distance and
support functions (:mod:`lcest.nonlinear`: the box's closed form, the mesh's coal BVH query signed
by the winding number), evaluated once per sample at the shape's current pose.  The Jacobian
follows from the unit outward normal ``n`` at the nearest surface point (the distance gradient):
with ``w = y - t`` the environment point relative to the shape's origin,

    d d / d t = -n,    d d / d w_rot = (n x w)^T J_l,    d d / d s = (R_i n)^T,

and a box's side lengths ``-|R^T n| / 2`` (their half moves the touched face).  Against a plane
the support point ``X`` (lowest point of the shape along the plane normal, exact for a mesh's
convex hull) moves rigidly: ``d/dt = n_link``, ``d/dw_rot = ((X - t) x n_link)^T J_l``.  No
parameter is differenced, so a mesh costs one coal query per sample per evaluation.

Units: metres; tilts in radians (tangents, see :mod:`lcest.calib.params`).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from lcest.calib.params import (
    BOX_SIZE,
    POSE_ROTATION,
    POSE_TRANSLATION,
    EnvironmentModel,
    ShapeFeatures,
    ShapeModel,
)
from numpy.typing import NDArray

from lcest.errors import SolverError
from lcest.nonlinear import shape_distance, support_points
from lcest.shapes import Mesh, Shape

FloatArray = NDArray[np.float64]

#: Supported (shape, environment) pairs and the number of residual components per sample, with
#: the number of those components that carry independent information (for the noise estimate).
PAIRS: dict[tuple[str, str], tuple[int, int]] = {
    ("edge", "point"): (2, 2),
    ("face", "point"): (1, 1),
    ("point", "point"): (3, 3),
    ("point", "plane"): (1, 1),
    ("point", "line"): (3, 2),
    ("sphere", "point"): (1, 1),
    ("sphere", "plane"): (1, 1),
    ("capsule", "point"): (1, 1),
    ("capsule", "plane"): (1, 1),
    ("box", "point"): (1, 1),
    ("box", "plane"): (1, 1),
    ("mesh", "point"): (1, 1),
    ("mesh", "plane"): (1, 1),
}

#: Central-difference step for the capsule pairs (metres or radians): small against millimetre
#: geometry, large against float64 rounding of metre-scale coordinates.
NUMERIC_STEP = 1e-7


def check_pair(shape_type: str, environment: str, contact: str, source: str | None) -> None:
    """Refuse a pair calibration has no residual for, listing the supported ones."""
    if (shape_type, environment) not in PAIRS:
        supported = ", ".join(f"{s}-{e}" for s, e in PAIRS)
        raise SolverError(
            source,
            f"contact {contact}: calibrate does not support a {shape_type} against a "
            f"{environment}; supported: {supported}",
        )


@dataclass(frozen=True)
class BlockPoses:
    """Link poses of one contact in one log, with the products every residual evaluation reuses."""

    rotations: FloatArray  # (n, 3, 3) link -> world
    translations: FloatArray  # (n, 3) world, metres
    rotations_t: FloatArray  # (n, 3, 3) R_i^T, contiguous
    local_origin: FloatArray  # (n, 3) R_i^T t_i

    @classmethod
    def from_poses(cls, rotations: FloatArray, translations: FloatArray) -> BlockPoses:
        rotations = np.ascontiguousarray(rotations, dtype=np.float64)
        translations = np.ascontiguousarray(translations, dtype=np.float64)
        rotations_t = np.ascontiguousarray(np.swapaxes(rotations, 1, 2))
        local_origin = np.einsum("nij,nj->ni", rotations_t, translations)
        return cls(rotations, translations, rotations_t, local_origin)

    @property
    def count(self) -> int:
        return int(self.translations.shape[0])


@dataclass(frozen=True)
class BlockResidual:
    """Residuals (n, k) of one block and, when asked, d/d(shape offsets) and d/d(env offsets)."""

    residuals: FloatArray
    d_shape: FloatArray | None  # (n, k, n_shape)
    d_env: FloatArray | None  # (n, k, n_env)


def block_residual(
    shape: ShapeModel,
    x: FloatArray,
    env: EnvironmentModel,
    y: FloatArray,
    poses: BlockPoses,
    *,
    jacobian: bool,
) -> BlockResidual:
    """Residuals of ``shape`` at offsets ``x`` against ``env`` at offsets ``y`` for every sample."""
    key = (shape.type, env.kind)
    if key[0] == "capsule":
        return _numeric(shape, x, env, y, poses, jacobian=jacobian)
    return _ANALYTIC[key](_Block.at(shape, x, env, y, poses), jacobian)


@dataclass(frozen=True)
class _Block:
    """What every pair's residual starts from: the shape's link-frame features at its offsets,
    the environment model and offsets ``y``, and the link poses of the block's samples."""

    shape: ShapeModel
    f: ShapeFeatures
    env: EnvironmentModel
    y: FloatArray
    poses: BlockPoses

    @classmethod
    def at(
        cls, shape: ShapeModel, x: FloatArray, env: EnvironmentModel, y: FloatArray, poses: BlockPoses
    ) -> _Block:
        return cls(shape, shape.features(x), env, y, poses)

    def env_from_shape(self) -> FloatArray:
        """The environment point relative to the shape's point, link frame, (n, 3) metres."""
        return _local_env_point(self.env, self.y, self.poses) - self.f.point

    def shape_in_world(self) -> FloatArray:
        """The shape's point in the world frame for every sample, (n, 3) metres."""
        return _world_points(self.f.point, self.poses)

    @property
    def count(self) -> int:
        return self.poses.count


def _local_env_point(env: EnvironmentModel, y: FloatArray, poses: BlockPoses) -> FloatArray:
    point, _, _ = env.value(y)
    local = (poses.rotations_t.reshape(-1, 3) @ point).reshape(poses.count, 3)
    return np.asarray(local - poses.local_origin)


def _world_points(point: FloatArray, poses: BlockPoses) -> FloatArray:
    return np.einsum("nij,j->ni", poses.rotations, point) + poses.translations


def _skew(v: FloatArray) -> FloatArray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def edge_frame(u: FloatArray, a: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Unit axes b1, b2 across the edge direction ``u`` and their derivatives d b / d u (3x3).

    ``b1`` is the fixed link axis ``a`` (orthogonal to the nominal direction) made orthogonal to
    ``u``, ``b2 = u x b1``: smooth in ``u`` for any tilt short of 90 degrees.
    """
    v = a - (a @ u) * u
    norm = float(np.linalg.norm(v))
    b1 = v / norm
    dv = -(np.outer(u, a) + (a @ u) * np.eye(3))
    db1 = (np.eye(3) - np.outer(b1, b1)) @ dv / norm
    b2 = np.cross(u, b1)
    db2 = _skew(u) @ db1 - _skew(b1)
    return b1, b2, db1, db2


def _edge_point(b: _Block, jacobian: bool) -> BlockResidual:
    # Two rows per sample: the components of the perpendicular from the edge to the point along
    # two unit axes across the edge (its length is the distance; the third, along-edge
    # component of a 3-vector form would carry nothing).
    f = b.f
    b1, b2, db1, db2 = edge_frame(f.direction, b.shape.e1)
    w = b.env_from_shape()  # (n, 3) env point relative to the edge point
    across = np.column_stack([b1, b2])  # (3, 2)
    r = w @ across
    if not jacobian:
        return BlockResidual(r, None, None)
    # r_k = b_k(u) . (y - p): d/dp = -b_k^T; d/du = w^T db_k/du; d/ds = b_k^T R^T = (R b_k)^T.
    d_shape = np.empty((b.count, 2, b.shape.size))
    d_shape[:, 0, :] = w @ (db1 @ f.d_direction) - b1 @ f.d_point
    d_shape[:, 1, :] = w @ (db2 @ f.d_direction) - b2 @ f.d_point
    turned = (b.poses.rotations.reshape(-1, 3) @ across).reshape(b.count, 3, 2)
    d_env = np.ascontiguousarray(np.swapaxes(turned, 1, 2))
    return BlockResidual(r, d_shape, d_env)


def _face_point(b: _Block, jacobian: bool) -> BlockResidual:
    f = b.f
    n = f.direction
    w = b.env_from_shape()
    r = (w @ n)[:, None]
    if not jacobian:
        return BlockResidual(r, None, None)
    # r = n.(y - p): d/dp = -n^T; d/dn = (y - p)^T; d/ds = n^T R^T = (R n)^T.
    d_shape = (w @ f.d_direction - (n @ f.d_point)[None, :])[:, None, :]
    d_env = np.einsum("nij,j->ni", b.poses.rotations, n)[:, None, :]
    return BlockResidual(r, d_shape, d_env)


def _point_point(b: _Block, jacobian: bool) -> BlockResidual:
    r = -b.env_from_shape()  # shape point minus environment point, link frame
    if not jacobian:
        return BlockResidual(r, None, None)
    d_shape = np.broadcast_to(b.f.d_point, (b.count, 3, b.shape.size)).copy()
    return BlockResidual(r, d_shape, -b.poses.rotations_t)


def _point_plane(b: _Block, jacobian: bool) -> BlockResidual:
    f = b.f
    _, normal, offset = b.env.value(b.y)
    radius = f.radius  # zero for a point; the sphere's centres sit one radius off the plane
    world = b.shape_in_world()
    r = (world @ normal - offset - radius)[:, None]
    if not jacobian:
        return BlockResidual(r, None, None)
    # d/dp = N^T R; d/dradius = -1; d/dh = -1; d/dN = X^T.
    d_shape = np.einsum("j,njk->nk", normal, b.poses.rotations) @ f.d_point - f.d_radius[None, :]
    d_env = np.empty((b.count, 3))
    d_env[:, 0] = -1.0
    d_env[:, 1:3] = world @ b.env.direction_jacobian(b.y)
    return BlockResidual(r, d_shape[:, None, :], d_env[:, None, :])


def _point_line(b: _Block, jacobian: bool) -> BlockResidual:
    env = b.env
    line_point, m, _ = env.value(b.y)
    w = b.shape_in_world() - line_point
    along = w @ m
    r = w - along[:, None] * m
    if not jacobian:
        return BlockResidual(r, None, None)
    projector = np.eye(3) - np.outer(m, m)
    d_shape = np.einsum("ij,njk->nik", projector, b.poses.rotations) @ b.f.d_point
    dm = env.direction_jacobian(b.y)
    d_env = np.empty((b.count, 3, 4))
    d_env[:, :, 0:2] = -(projector @ np.column_stack([env.e1, env.e2]))[None]
    d_env[:, :, 2:4] = -(m[None, :, None] * (w @ dm)[:, None, :] + along[:, None, None] * dm[None])
    return BlockResidual(r, d_shape, d_env)


def _sphere_point(b: _Block, jacobian: bool) -> BlockResidual:
    f = b.f
    v = b.env_from_shape()
    distance = np.linalg.norm(v, axis=1)
    r = (distance - f.radius)[:, None]
    if not jacobian:
        return BlockResidual(r, None, None)
    if np.any(distance == 0.0):
        raise SolverError(None, "an environment point sits exactly at a sphere centre")
    v_hat = v / distance[:, None]
    d_shape = -(v_hat @ f.d_point) - f.d_radius[None, :]
    d_env = np.einsum("nij,nj->ni", b.poses.rotations, v_hat)
    return BlockResidual(r, d_shape[:, None, :], d_env[:, None, :])


def _pose_columns(
    b: _Block, normal: FloatArray, arm: FloatArray, sign: float
) -> FloatArray:
    """d(residual)/d(box or mesh parameters), (n, n_shape), from the link-frame ``normal`` the
    residual grows along when the shape moves by ``-sign`` along it, and the ``arm`` from the
    shape's origin to the point where it acts (link frame, metres).

    A rigid motion (translation ``dt``, small rotation ``dr`` about the origin) moves the surface
    point by ``dt + dr x arm``; the residual changes by ``-sign`` times its normal component.
    """
    f = b.f
    assert f.rotation is not None and f.d_rotation is not None
    d_shape = np.zeros((b.count, b.shape.size))
    d_shape[:, POSE_TRANSLATION] = -sign * normal
    d_shape[:, POSE_ROTATION] = -sign * np.cross(arm, normal) @ f.d_rotation
    if f.size is not None:
        # a side length moves the two faces across it by half its change each, outwards; the
        # residual falls by that (a point outside) or the support point drops by it (a plane)
        d_shape[:, BOX_SIZE] = -0.5 * np.abs(normal @ f.rotation)
    return d_shape


#: Mesh queries remembered (see `_distance`): the solver asks for the residuals and then the
#: Jacobian at the same parameters, the bias correction too, so each query would run twice.
MESH_QUERY_MEMORY = 8
_mesh_queries: OrderedDict[tuple[object, ...], tuple[FloatArray, FloatArray]] = OrderedDict()


def _distance(shape: Shape, local: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Signed distance and unit outward normal of link-frame points to ``shape``
    (:func:`lcest.nonlinear.shape_distance`); a mesh's last few answers are kept, keyed by the
    exact query (points, file, scale and pose), since its query is a coal loop over the samples."""
    if not isinstance(shape, Mesh):
        distance, normal, _ = shape_distance(shape, local)
        return distance, normal
    key = (
        str(shape.file),
        *(np.ascontiguousarray(a, dtype=np.float64).tobytes()
          for a in (shape.scale, shape.rotation, shape.translation, local)),
    )
    hit = _mesh_queries.get(key)
    if hit is not None:
        _mesh_queries.move_to_end(key)
        return hit
    distance, normal, _ = shape_distance(shape, local)
    _mesh_queries[key] = (distance, normal)
    while len(_mesh_queries) > MESH_QUERY_MEMORY:
        _mesh_queries.popitem(last=False)
    return distance, normal


def _pose_point(b: _Block, jacobian: bool) -> BlockResidual:
    # signed distance of the environment point to the box or mesh at its current pose
    local = _local_env_point(b.env, b.y, b.poses)
    distance, normal = _distance(b.shape.shape_of(b.f), local)
    r = distance[:, None]
    if not jacobian:
        return BlockResidual(r, None, None)
    # the point stays, the surface moves: moving it by v along n lowers the distance by n.v
    d_shape = _pose_columns(b, normal, local - b.f.point, 1.0)
    d_env = np.einsum("nij,nj->ni", b.poses.rotations, normal)
    return BlockResidual(r, d_shape[:, None, :], d_env[:, None, :])


def _pose_plane(b: _Block, jacobian: bool) -> BlockResidual:
    # height of the shape's lowest point (along the plane normal) above the plane
    _, normal, offset = b.env.value(b.y)
    down = np.einsum("nji,j->ni", b.poses.rotations, normal)  # plane normal, link frame
    support = support_points(b.shape.shape_of(b.f), down)
    world = np.einsum("nij,nj->ni", b.poses.rotations, support) + b.poses.translations
    r = (world @ normal - offset)[:, None]
    if not jacobian:
        return BlockResidual(r, None, None)
    # moving the support point by v raises it by n_link.v: sign -1 in `_pose_columns` terms
    d_shape = _pose_columns(b, down, support - b.f.point, -1.0)
    d_env = np.empty((b.count, 3))
    d_env[:, 0] = -1.0
    d_env[:, 1:3] = world @ b.env.direction_jacobian(b.y)  # envelope: the support point's height
    return BlockResidual(r, d_shape[:, None, :], d_env[:, None, :])


def _capsule_distance(
    shape: ShapeModel, x: FloatArray, env: EnvironmentModel, y: FloatArray, poses: BlockPoses
) -> FloatArray:
    b = _Block.at(shape, x, env, y, poses)
    f = b.f
    if env.kind == "point":
        local = b.env_from_shape()
        along = np.clip(local @ f.direction, 0.0, f.length)
        gap = np.linalg.norm(local - along[:, None] * f.direction, axis=1)
        return gap - f.radius
    _, normal, offset = env.value(y)
    ends = [f.point, f.point + f.length * f.direction]
    heights = np.stack([_world_points(end, poses) @ normal - offset for end in ends])
    return np.asarray(heights.min(axis=0) - f.radius)


def _numeric(
    shape: ShapeModel,
    x: FloatArray,
    env: EnvironmentModel,
    y: FloatArray,
    poses: BlockPoses,
    *,
    jacobian: bool,
) -> BlockResidual:
    r = _capsule_distance(shape, x, env, y, poses)[:, None]
    if not jacobian:
        return BlockResidual(r, None, None)

    def column(vector: FloatArray, k: int, plus: bool) -> FloatArray:
        step = np.zeros_like(vector)
        step[k] = NUMERIC_STEP if plus else -NUMERIC_STEP
        return vector + step

    d_shape = np.empty((poses.count, 1, shape.size))
    for k in range(shape.size):  # loop over parameters, each evaluation vectorised over samples
        high = _capsule_distance(shape, column(x, k, True), env, y, poses)
        low = _capsule_distance(shape, column(x, k, False), env, y, poses)
        d_shape[:, 0, k] = (high - low) / (2 * NUMERIC_STEP)
    d_env = np.empty((poses.count, 1, env.size))
    for k in range(env.size):
        high = _capsule_distance(shape, x, env, column(y, k, True), poses)
        low = _capsule_distance(shape, x, env, column(y, k, False), poses)
        d_env[:, 0, k] = (high - low) / (2 * NUMERIC_STEP)
    return BlockResidual(r, d_shape, d_env)


_ANALYTIC = {
    ("edge", "point"): _edge_point,
    ("face", "point"): _face_point,
    ("point", "point"): _point_point,
    ("point", "plane"): _point_plane,
    ("point", "line"): _point_line,
    ("sphere", "point"): _sphere_point,
    ("sphere", "plane"): _point_plane,
    ("box", "point"): _pose_point,
    ("box", "plane"): _pose_plane,
    ("mesh", "point"): _pose_point,
    ("mesh", "plane"): _pose_plane,
}

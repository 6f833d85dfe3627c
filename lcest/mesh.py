"""Triangle meshes as contact shapes: loading, and signed distances from coal.

coal answers the nearest point of a mesh to a query point (a BVH of the triangles against a tiny
probe sphere) but treats the mesh as a triangle soup: its distance is positive inside too.  The
sign comes from the angle-weighted pseudo-normal of the nearest feature (Baerentzen and Aanaes,
"Signed distance computation using the angle weighted pseudonormal", IEEE TVCG 2005): for a
closed, consistently oriented mesh, ``(q - x) . n_feature`` is positive exactly when ``q`` lies
outside, where ``x`` is the nearest point and ``n_feature`` the pseudo-normal of the face, edge or
vertex that ``x`` lies on.  It costs a few vector operations per query after coal's nearest-point
query, independent of the triangle count.

Real meshes are often several closed shells that overlap (the UR5 forearm collision mesh is six):
there a point outside the shell of its nearest triangle can still lie inside another shell, so
the union's sign asks each other shell whose bounding box holds the point (a coal query on that
shell alone).  The distance is always to the nearest triangle of the whole mesh: exact outside
the union; inside it, a triangle of one shell buried in another can be nearer than the outer
surface.

Where the nearest feature touches a hole in the mesh (an edge used by one triangle only, as in
many visual meshes) the pseudo-normal says nothing reliable; those queries alone take the
generalised winding number of the whole mesh (Jacobson et al. 2013), which degrades gracefully
with holes.  On a closed mesh no query needs it.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from lcest.errors import GeometryError
from lcest.shapes import Mesh

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

#: Radius (m) of the probe sphere coal measures mesh distances with; far below any contact noise.
PROBE_RADIUS = 1e-9

#: Barycentric coordinate below which the nearest point counts as lying on the opposite edge.
#: coal's nearest points on an edge or a vertex carry rounding of about 1e-16 relative.
FEATURE_TOLERANCE = 1e-9

#: Vertices closer than this (m) are one vertex when the topology is built (STL repeats them).
WELD_TOLERANCE = 1e-9

_EPS = 1e-12


@dataclass(frozen=True)
class Shell:
    """One connected part of a mesh: its own coal BVH, its triangles' indices in the whole mesh,
    its axis-aligned bounding box (file frame, metres), and ``orientation``: +1 for a solid, -1
    for a cavity (a part stored against the mesh's orientation)."""

    bvh: object
    triangle_ids: NDArray[np.int64]
    low: FloatArray
    high: FloatArray
    orientation: int


@dataclass(frozen=True)
class MeshData:
    """A loaded mesh in its file's frame (metres, after scaling).

    ``vertices`` (V, 3) and ``triangles`` (T, 3) as coal loaded them; ``hull`` the convex-hull
    vertices.  The sign structure: ``face_normals`` (T, 3) pointing out of the volume each
    triangle's part encloses, ``triangle_edges`` (T, 3) the edge index of each triangle's side
    ``k -> k+1``, ``edge_normals`` (E, 3) and ``vertex_normals`` (V, 3) the angle-weighted
    pseudo-normals, and ``open_edges`` / ``open_vertices`` marking features on a hole or where
    neighbouring triangles disagree in orientation (there the pseudo-normal cannot decide and the
    winding number does).  ``triangle_shell`` (T,) numbers each triangle's connected part;
    ``shells`` holds them when there are several (empty for a mesh in one piece);
    ``winding_sign`` (T,) turns each stored triangle to the mesh's outward orientation.
    """

    bvh: object
    vertices: FloatArray
    triangles: NDArray[np.int64]
    hull: FloatArray
    face_normals: FloatArray
    triangle_edges: NDArray[np.int64]
    edge_normals: FloatArray
    vertex_normals: FloatArray
    open_edges: NDArray[np.bool_]
    open_vertices: NDArray[np.bool_]
    triangle_shell: NDArray[np.int64]
    shells: tuple[Shell, ...]
    winding_sign: float

    @property
    def closed(self) -> bool:
        """Every edge is shared by exactly two triangles of the same orientation."""
        return not bool(self.open_edges.any())


def _unit_rows(vectors: FloatArray) -> tuple[FloatArray, FloatArray]:
    norms = np.linalg.norm(vectors, axis=-1)
    return vectors / np.where(norms > _EPS, norms, 1.0)[..., None], norms


def _shell_bvh(vertices: FloatArray, triangles: NDArray[np.int64]) -> object:
    """A coal BVH of one part's triangles (indices local to ``vertices``)."""
    import coal

    points = coal.StdVec_Vec3s()
    for vertex in vertices:
        points.append(vertex)
    faces = coal.StdVec_Triangle()
    for a, b, c in triangles.tolist():
        faces.append(coal.Triangle(a, b, c))
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(faces), len(points))
    bvh.addSubModel(points, faces)
    bvh.endModel()
    return bvh


def _build(bvh: object, vertices: FloatArray, triangles: NDArray[np.int64], hull: FloatArray) -> MeshData:
    """The sign structure of a mesh: parts, their orientation, and the pseudo-normals."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    # weld repeated vertices so that neighbouring triangles share their edges
    keys = np.round(vertices / WELD_TOLERANCE).astype(np.int64)
    _, welded = np.unique(keys, axis=0, return_inverse=True)
    welded = welded.ravel()
    tri = welded[triangles]
    count = int(welded.max()) + 1
    links = coo_matrix(
        (np.ones(tri.size), (tri.ravel(), np.roll(tri, -1, axis=1).ravel())), shape=(count, count)
    )
    parts, label = connected_components(links, directed=False)
    triangle_shell = label[tri[:, 0]].astype(np.int64)

    corners = vertices[triangles]  # (T, 3, 3)
    face_normals, _ = _unit_rows(
        np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    )
    # a closed part has positive signed volume when its normals point out of what it encloses
    volumes = np.bincount(
        triangle_shell,
        np.einsum("ti,ti->t", corners[:, 0], np.cross(corners[:, 1], corners[:, 2])) / 6.0,
        minlength=parts,
    )
    part_sign = np.where(volumes < 0.0, -1.0, 1.0)
    winding_sign = -1.0 if volumes.sum() < 0.0 else 1.0  # the whole mesh stored inside out
    face_normals = face_normals * part_sign[triangle_shell][:, None]
    # edges: side k of a triangle runs from corner k to corner k+1
    sides = np.stack([tri, np.roll(tri, -1, axis=1)], axis=2)  # (T, 3, 2)
    edge_keys = np.sort(sides.reshape(-1, 2), axis=1)
    _, edge_index, edge_uses = np.unique(edge_keys, axis=0, return_inverse=True, return_counts=True)
    edge_index = edge_index.ravel()
    edge_normals = np.zeros((len(edge_uses), 3))
    np.add.at(edge_normals, edge_index, np.repeat(face_normals, 3, axis=0))
    # a side traversed the same way by both of its triangles: the orientation flips there
    direction = np.where(sides[..., 0] < sides[..., 1], 1, -1).ravel()
    turns = np.zeros(len(edge_uses), dtype=np.int64)
    np.add.at(turns, edge_index, direction)
    open_edges = (edge_uses != 2) | (turns != 0)
    # vertices: incident face normals weighted by the triangle's angle at the vertex
    vertex_normals = np.zeros((count, 3))
    for k in range(3):
        a, _ = _unit_rows(corners[:, (k + 1) % 3] - corners[:, k])
        b, _ = _unit_rows(corners[:, (k + 2) % 3] - corners[:, k])
        angle = np.arccos(np.clip(np.einsum("ti,ti->t", a, b), -1.0, 1.0))
        np.add.at(vertex_normals, tri[:, k], angle[:, None] * face_normals)
    open_welded = np.zeros(count, dtype=bool)
    open_welded[edge_keys[open_edges[edge_index]].ravel()] = True

    shells: list[Shell] = []
    if parts > 1:
        for part in range(parts):
            ids = np.flatnonzero(triangle_shell == part)
            used, local = np.unique(triangles[ids], return_inverse=True)
            part_vertices = vertices[used]
            shells.append(Shell(
                _shell_bvh(part_vertices, local.reshape(-1, 3)), ids,
                part_vertices.min(axis=0), part_vertices.max(axis=0),
                int(part_sign[part] * winding_sign),
            ))
    return MeshData(
        bvh, vertices, triangles, hull, face_normals, edge_index.reshape(-1, 3), edge_normals,
        vertex_normals[welded], open_edges, open_welded[welded], triangle_shell, tuple(shells),
        winding_sign,
    )


@lru_cache(maxsize=8)
def _load_mesh_cached(path: str, scale: tuple[float, float, float]) -> MeshData:
    import coal
    from scipy.spatial import ConvexHull, QhullError

    if not os.path.isfile(path):
        raise GeometryError(path, "mesh file not found")
    try:
        # kIOS bounding volumes answer point queries about a third faster than the default OBBRSS
        bvh = coal.MeshLoader(coal.NODE_TYPE.BV_kIOS).load(path, np.asarray(scale, dtype=np.float64))
        vertices = np.array(bvh.vertices(), dtype=np.float64)
        triangles = np.array(
            [[int(tri[k]) for k in range(3)] for tri in map(bvh.tri_indices, range(bvh.num_tris))],
            dtype=np.int64,
        ).reshape(-1, 3)
    except (RuntimeError, ValueError, IndexError) as exc:
        raise GeometryError(path, f"coal could not load the mesh ({exc})") from None
    if len(triangles) == 0 or not np.isfinite(vertices).all():
        raise GeometryError(path, "the mesh has no triangles or non-finite vertices")
    try:
        hull = vertices[ConvexHull(vertices).vertices]
    except (QhullError, ValueError) as exc:
        raise GeometryError(path, f"the mesh is flat or degenerate ({exc})") from None
    mesh = _build(bvh, vertices, triangles, hull)
    if not mesh.closed:
        log.info(
            "mesh %s is not closed (%d edges on holes): inside/outside near the holes comes from "
            "the winding number",
            path,
            int(mesh.open_edges.sum()),
        )
    return mesh


def load_mesh(shape: Mesh) -> MeshData:
    """The mesh of ``shape`` loaded with coal (cached by file and scale)."""
    scale = tuple(float(v) for v in np.broadcast_to(np.asarray(shape.scale, dtype=np.float64), 3))
    return _load_mesh_cached(os.fspath(shape.file), (scale[0], scale[1], scale[2]))


def winding_number(mesh: MeshData, q: FloatArray, chunk_cells: int = 2_000_000) -> FloatArray:
    """Generalised winding number of a mesh at points ``q`` (1 inside, 0 outside a closed mesh).

    Sum of the triangles' signed solid angles (Van Oosterom and Strackee) over 4 pi, turned by
    ``mesh.winding_sign`` for a mesh stored inside out; a cavity counts negatively.
    """
    tri = mesh.vertices[mesh.triangles]  # (T, 3, 3)
    out = np.empty(len(q))
    step = max(1, chunk_cells // max(len(tri), 1))
    for start in range(0, len(q), step):
        rel = tri[None, :, :, :] - q[start : start + step, None, None, :]  # (m, T, 3, 3)
        a, b, c = rel[:, :, 0], rel[:, :, 1], rel[:, :, 2]
        la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
        det = np.einsum("mti,mti->mt", a, np.cross(b, c))
        den = (
            la * lb * lc
            + np.einsum("mti,mti->mt", a, b) * lc
            + np.einsum("mti,mti->mt", b, c) * la
            + np.einsum("mti,mti->mt", c, a) * lb
        )
        out[start : start + step] = np.arctan2(det, den).sum(axis=1) * mesh.winding_sign / (2.0 * np.pi)
    return out


def nearest_points(bvh: object, q: FloatArray) -> tuple[FloatArray, NDArray[np.int64]]:
    """coal's nearest point of a BVH (file frame) to each row of ``q``, and its triangle index.

    One coal query per point: coal has no batched point query; its BVH makes each one
    logarithmic in the triangle count.  The queries go through one `coal.ComputeDistance`
    functor (the pair's distance function looked up once, a quarter faster than
    `coal.distance` per call) and one cleared result.
    """
    import coal

    query = coal.ComputeDistance(bvh, coal.Sphere(PROBE_RADIUS))
    request = coal.DistanceRequest()
    identity = coal.Transform3s()
    place = coal.Transform3s()
    result = coal.DistanceResult()
    nearest = np.empty_like(q)
    triangle = np.empty(len(q), dtype=np.int64)
    for index, point in enumerate(q):
        place.setTranslation(point)
        result.clear()
        query(identity, place, request, result)
        nearest[index] = result.getNearestPoint1()
        triangle[index] = result.b1
    return nearest, triangle


def feature_normals(
    mesh: MeshData, nearest: FloatArray, triangle: NDArray[np.int64]
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The pseudo-normal of the feature each nearest point lies on, and whether that is a hole.

    The feature follows from the barycentric coordinates of the point in its triangle: all
    positive, the face; one zero, the side opposite that corner; two zero, the remaining corner.
    """
    corners = mesh.vertices[mesh.triangles[triangle]]  # (n, 3, 3)
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    rel = nearest - corners[:, 0]
    d11 = np.einsum("ni,ni->n", e1, e1)
    d12 = np.einsum("ni,ni->n", e1, e2)
    d22 = np.einsum("ni,ni->n", e2, e2)
    r1 = np.einsum("ni,ni->n", rel, e1)
    r2 = np.einsum("ni,ni->n", rel, e2)
    det = d11 * d22 - d12**2
    det = np.where(np.abs(det) > _EPS**2, det, 1.0)
    w1 = (d22 * r1 - d12 * r2) / det
    w2 = (d11 * r2 - d12 * r1) / det
    weights = np.stack([1.0 - w1 - w2, w1, w2], axis=1)  # per corner
    on_zero = weights < FEATURE_TOLERANCE
    zeros = on_zero.sum(axis=1)
    normals = mesh.face_normals[triangle].copy()
    hole = np.zeros(len(triangle), dtype=bool)
    edge_rows = np.flatnonzero(zeros == 1)
    if edge_rows.size:
        # the side opposite corner k runs from corner k+1 to k+2: side index (k + 1) % 3
        opposite = np.argmax(on_zero[edge_rows], axis=1)
        edge = mesh.triangle_edges[triangle[edge_rows], (opposite + 1) % 3]
        normals[edge_rows] = mesh.edge_normals[edge]
        hole[edge_rows] = mesh.open_edges[edge]
    vertex_rows = np.flatnonzero(zeros >= 2)
    if vertex_rows.size:
        corner = np.argmax(weights[vertex_rows], axis=1)
        vertex = mesh.triangles[triangle[vertex_rows], corner]
        normals[vertex_rows] = mesh.vertex_normals[vertex]
        hole[vertex_rows] = mesh.open_vertices[vertex]
    return normals, hole


def mesh_pose(shape: Mesh) -> tuple[FloatArray, FloatArray]:
    """The mesh's origin: rotation (mesh -> link frame) and translation (link frame, metres)."""
    return (np.asarray(shape.rotation, dtype=np.float64),
            np.asarray(shape.translation, dtype=np.float64))


def mesh_distance(shape: Mesh, q: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Signed distance (m, negative inside), unit outward gradient and nearest point for a mesh.

    ``q`` and the results are in the link frame; the query runs in the mesh file's frame (``q``
    moved by the inverse of the mesh origin), the gradient and nearest point are turned back.
    """
    mesh = load_mesh(shape)
    rotation, translation = mesh_pose(shape)
    q = (np.asarray(q, dtype=np.float64) - translation) @ rotation  # R^T (q - t), mesh frame
    nearest, triangle = nearest_points(mesh.bvh, q)
    unit_v, unsigned = _unit_rows(q - nearest)
    normals, hole = feature_normals(mesh, nearest, triangle)
    enclosed = np.einsum("ni,ni->n", q - nearest, normals) < 0.0
    if mesh.shells:
        # the union's winding: +1 for each solid part that encloses the point, -1 per cavity
        owner = mesh.triangle_shell[triangle]
        orientation = np.array([shell.orientation for shell in mesh.shells])
        winding = orientation[owner] * enclosed
        for index, shell in enumerate(mesh.shells):
            rows = np.flatnonzero(
                (owner != index) & ~hole
                & np.all(q >= shell.low, axis=1) & np.all(q <= shell.high, axis=1)
            )
            if rows.size:
                shell_nearest, local = nearest_points(shell.bvh, q[rows])
                shell_normals, shell_hole = feature_normals(
                    mesh, shell_nearest, shell.triangle_ids[local]
                )
                within = np.einsum("ni,ni->n", q[rows] - shell_nearest, shell_normals) < 0.0
                winding[rows] += shell.orientation * within
                hole[rows] |= shell_hole
        inside = winding > 0
    else:
        inside = enclosed
    if hole.any():
        inside[hole] = winding_number(mesh, q[hole]) > 0.5
    sign = np.where(inside, -1.0, 1.0)
    # outside the gradient points away from the surface; inside towards it (distance rises there)
    return sign * unsigned, (sign[:, None] * unit_v) @ rotation.T, nearest @ rotation.T + translation

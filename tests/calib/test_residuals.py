"""Analytic Jacobians of every supported pair agree with central differences."""

from __future__ import annotations

import numpy as np
import pytest
from lcest.calib.params import environment_model, shape_model
from lcest.calib.residuals import PAIRS, BlockPoses, block_residual
from scipy.spatial.transform import Rotation

from lcest.shapes import Box, Capsule, ContactSpec, Edge, Face, Point, Sphere

SHAPES = {
    "edge": Edge(point=np.array([0.06, -0.04, 0.0]), direction=np.array([0.1, 0.0, 1.0]) / np.hypot(0.1, 1)),
    "face": Face(point=np.array([0.0, 0.02, 0.1]), normal=np.array([0.0, 0.6, 0.8])),
    "point": Point(point=np.array([0.02, 0.0, 0.3])),
    "sphere": Sphere(center=np.array([0.0, 0.05, 0.2]), radius=0.03),
    "capsule": Capsule(point=np.array([0.0, 0.03, 0.0]), direction=np.array([0.0, 0.0, 1.0]),
                       length=0.3, radius=0.04),
    "box": Box(size=np.array([0.1, 0.06, 0.3]), rotation=Rotation.from_rotvec([0.1, 0, 0.2]).as_matrix(),
               translation=np.array([0.0, 0.02, 0.1])),
}


def poses(n: int, seed: int) -> BlockPoses:
    rng = np.random.default_rng(seed)
    rotations = Rotation.from_rotvec(rng.normal(scale=0.4, size=(n, 3))).as_matrix()
    translations = rng.normal(scale=0.2, size=(n, 3)) + np.array([0.4, 0.0, 0.6])
    return BlockPoses.from_poses(rotations, translations)


def environment(kind: str) -> object:
    if kind == "point":
        return environment_model("point", np.array([0.5, 0.1, 0.7]))
    if kind == "plane":
        return environment_model("plane", np.zeros(3), np.array([0.1, 0.2, 1.0]), 0.65)
    return environment_model("line", np.array([0.4, 0.0, 0.7]), np.array([1.0, 0.3, 0.1]))


# the mesh pairs need a mesh file: tests/calib/test_mesh_box.py checks them
@pytest.mark.parametrize(("shape_type", "kind"), sorted(p for p in PAIRS if p[0] != "mesh"))
def test_jacobian_matches_central_differences(shape_type: str, kind: str) -> None:
    spec = ContactSpec("c", "link", SHAPES[shape_type], kind)  # type: ignore[arg-type]
    model = shape_model(spec)
    env = environment(kind)
    block = poses(50, seed=len(shape_type) + len(kind))
    rng = np.random.default_rng(3)
    x = rng.normal(scale=0.01, size=model.size)
    y = rng.normal(scale=0.01, size=env.size)  # type: ignore[attr-defined]
    res = block_residual(model, x, env, y, block, jacobian=True)  # type: ignore[arg-type]
    assert res.d_shape is not None and res.d_env is not None
    h = 1e-6
    for k in range(model.size):
        step = np.zeros(model.size)
        step[k] = h
        hi = block_residual(model, x + step, env, y, block, jacobian=False).residuals  # type: ignore[arg-type]
        lo = block_residual(model, x - step, env, y, block, jacobian=False).residuals  # type: ignore[arg-type]
        assert np.allclose(res.d_shape[:, :, k], (hi - lo) / (2 * h), atol=1e-6), k
    for k in range(env.size):  # type: ignore[attr-defined]
        step = np.zeros(env.size)  # type: ignore[attr-defined]
        step[k] = h
        hi = block_residual(model, x, env, y + step, block, jacobian=False).residuals  # type: ignore[arg-type]
        lo = block_residual(model, x, env, y - step, block, jacobian=False).residuals  # type: ignore[arg-type]
        assert np.allclose(res.d_env[:, :, k], (hi - lo) / (2 * h), atol=1e-6), k


def test_edge_residual_length_is_the_point_to_line_distance() -> None:
    spec = ContactSpec("c", "link", SHAPES["edge"], "point")
    model = shape_model(spec)
    env = environment_model("point", np.array([0.5, 0.1, 0.7]))
    block = poses(20, seed=1)
    r = block_residual(model, np.zeros(4), env, np.zeros(3), block, jacobian=False).residuals
    edge = SHAPES["edge"]
    anchors = np.einsum("nij,j->ni", block.rotations, edge.point) + block.translations
    dirs = np.einsum("nij,j->ni", block.rotations, edge.direction)
    w = env.point - anchors
    expected = np.linalg.norm(w - (w * dirs).sum(1)[:, None] * dirs, axis=1)
    assert np.allclose(np.linalg.norm(r, axis=1), expected, atol=1e-14)

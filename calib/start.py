"""The paper's starting point: each log's environment feature solved with the nominal geometry.

Closed forms for the linear pairs (method.md "Estimate"), then a few trust-region steps on the
environment parameters alone (shape held at nominal), which makes the start the exact
nominal-geometry optimum and also covers the curved shapes.  A box or mesh starts from estimate's
own solver (:func:`lcest.nonlinear.solve_nonlinear`: the best of its face, edge and bounding-box
starts, refined), since no closed form exists and a poor start lands on the wrong face.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from lcest.calib.params import EnvironmentModel, ShapeModel, environment_model
from lcest.calib.residuals import BlockPoses, block_residual
from numpy.typing import NDArray
from scipy.optimize import least_squares

from lcest.errors import SolverError
from lcest.shapes import ContactSpec, Environment

FloatArray = NDArray[np.float64]


def _world(point: FloatArray, poses: BlockPoses) -> FloatArray:
    return np.einsum("nij,j->ni", poses.rotations, point) + poses.translations


def _lstsq(matrix: FloatArray, rhs: FloatArray) -> FloatArray:
    solution, *_ = np.linalg.lstsq(matrix, rhs, rcond=None)
    return np.asarray(solution, dtype=np.float64)


def closed_form(shape: ShapeModel, kind: str, poses: BlockPoses) -> EnvironmentModel:
    """A first environment feature from the nominal shape (world frame, metres)."""
    f = shape.features(np.zeros(shape.size))
    if shape.type in ("box", "mesh"):
        return _estimated(shape, kind, poses)
    if kind == "point":
        if shape.type in ("edge", "capsule"):
            # Edge lines A_i + t U_i: p = S^-1 b with S = sum P_i, b = sum P_i A_i.
            anchors = _world(f.point, poses)
            dirs = np.einsum("nij,j->ni", poses.rotations, f.direction)
            projectors = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]
            s_matrix = projectors.sum(axis=0)
            b = np.einsum("nij,nj->i", projectors, anchors)
            return environment_model("point", _lstsq(s_matrix, b))
        if shape.type == "face":
            normals = np.einsum("nij,j->ni", poses.rotations, f.direction)
            offsets = np.einsum("ni,ni->n", normals, _world(f.point, poses))
            return environment_model("point", _lstsq(normals, offsets))
        centres = _world(f.point, poses)
        if shape.type == "sphere":
            # |c_i - s|^2 = r^2 is linear in (s, |s|^2): 2 c_i.s - |s|^2 = |c_i|^2 - r^2.
            matrix = np.column_stack([2 * centres, -np.ones(poses.count)])
            rhs = np.einsum("ni,ni->n", centres, centres) - f.radius**2
            return environment_model("point", _lstsq(matrix, rhs)[:3])
        return environment_model("point", centres.mean(axis=0))
    points = _world(f.point, poses)
    if shape.type == "capsule":
        points = np.vstack([points, _world(f.point + f.length * f.direction, poses)])
    mean = points.mean(axis=0)
    centred = points - mean
    _, vectors = np.linalg.eigh(centred.T @ centred)
    if kind == "plane":
        normal = vectors[:, 0]
        return environment_model("plane", mean, normal, float(normal @ mean) - f.radius)
    return environment_model("line", mean, vectors[:, 2])


def _estimated(shape: ShapeModel, kind: str, poses: BlockPoses) -> EnvironmentModel:
    """The environment estimate finds with the nominal shape (world frame, metres).

    A mesh is solved as itself: its bounding box's solution (the candidate starts estimate tries
    first) lies off the surface wherever the mesh does not fill its box, centimetres on a robot
    link, and a trust region polishing it against the mesh lands on the wrong part of the surface
    (3 x 1000 samples of the UR5 forearm: 1.5 mm rms after calibrating, 36 s).  Estimate's
    candidates are probed on 64 samples and finished by Gauss-Newton, a few coal passes over
    the log.
    """
    from lcest.nonlinear import solve_nonlinear

    spec = ContactSpec(name=shape.contact, link=shape.link, shape=shape.nominal,
                       environment=cast(Environment, kind))
    estimate = solve_nonlinear(spec, poses.rotations, poses.translations)
    if estimate.position is not None:
        return environment_model("point", estimate.position)
    assert estimate.plane is not None
    normal, offset = estimate.plane
    return environment_model("plane", normal * offset, normal, offset)


def nominal_environment(
    shape: ShapeModel, kind: str, poses: BlockPoses, *, log: str, max_nfev: int = 50,
    near: EnvironmentModel | None = None,
) -> EnvironmentModel:
    """The environment feature that best fits this log with the nominal shape.

    ``near``: a feature known to be close to the answer (this log's, solved with a slightly
    different shape), polished from directly instead of from `closed_form`, which for a mesh
    costs a search over its candidate starts.  Returned re-centred so that its offsets are zero
    at the optimum.
    """
    env = near if near is not None else closed_form(shape, kind, poses)
    x = np.zeros(shape.size)

    def fun(y: FloatArray) -> FloatArray:
        return block_residual(shape, x, env, y, poses, jacobian=False).residuals.ravel()

    def jac(y: FloatArray) -> FloatArray:
        res = block_residual(shape, x, env, y, poses, jacobian=True)
        assert res.d_env is not None
        return res.d_env.reshape(-1, env.size)

    start = np.zeros(env.size)
    if not np.all(np.isfinite(fun(start))):
        raise SolverError(log, f"contact {shape.contact}: non-finite residuals at the start")
    fit = least_squares(fun, start, jac=jac, method="lm" if fun(start).size > env.size else "trf",
                        max_nfev=max_nfev * (env.size + 1))
    point, direction, offset = env.value(fit.x)
    if kind == "point":
        return environment_model("point", point)
    if kind == "plane":
        return environment_model("plane", point, direction, offset)
    return environment_model("line", point, direction)

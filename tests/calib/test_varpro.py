"""Variable projection (calib.varpro) solves the same problem as the joint solver.

Every pair with affine parameters is simulated from synthetic link poses that keep the true
contact (plus noise along it), solved from a ruler geometry a few millimetres and degrees off by
both solvers, and the optima compared; the affine table itself is checked numerically against
the residuals.
"""

from __future__ import annotations

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, _bounds, _run, build_shapes, calibrate
from lcest.calib.problem import CalibrationProblem, ReferencePoint, Session
from lcest.calib.residuals import BlockPoses
from lcest.calib.start import nominal_environment
from lcest.calib.varpro import AFFINE_GROUPS, affine_mask, solve_separable
from scipy.spatial.transform import Rotation

from lcest.shapes import ContactSpec, Edge, Face, Point, Prior, Sphere

NOISE = 2e-4  # metres, along the contact's normal
SAMPLES = 400
RADIUS = 0.03

TRUE_SHAPES = {
    "edge": Edge(point=np.array([0.06, -0.04, 0.0]), direction=np.array([0.0, 0.0, 1.0])),
    "face": Face(point=np.array([0.0, 0.02, 0.1]), normal=np.array([0.0, 0.6, 0.8])),
    "point": Point(point=np.array([0.02, -0.01, 0.15])),
    "sphere": Sphere(center=np.array([0.0, 0.05, 0.2]), radius=RADIUS),
}
RULER_SHAPES = {
    "edge": Edge(point=np.array([0.064, -0.037, 0.0]),
                 direction=np.array([0.03, -0.02, 1.0]) / np.linalg.norm([0.03, -0.02, 1.0])),
    "face": Face(point=np.array([0.0, 0.023, 0.104]),
                 normal=np.array([0.02, 0.62, 0.78]) / np.linalg.norm([0.02, 0.62, 0.78])),
    "point": Point(point=np.array([0.024, -0.013, 0.146])),
    "sphere": Sphere(center=np.array([0.003, 0.047, 0.204]), radius=RADIUS + 0.002),
}


def _rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return Rotation.from_rotvec(rng.normal(scale=0.5, size=(n, 3))).as_matrix()


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def pair_session(shape_type: str, kind: str, seed: int) -> tuple[Session, np.ndarray]:
    """Link poses (world) that keep the true shape on a true feature, with noise along the
    contact normal; returns the session and the feature's defining point (world)."""
    rng = np.random.default_rng(seed)
    n = SAMPLES
    rot = _rotations(rng, n)
    shape = TRUE_SHAPES[shape_type]
    world_point = np.array([0.5, 0.1, 0.7]) + rng.normal(scale=0.05, size=3)
    if kind == "point":
        # the link-frame point of the shape that touches the environment point
        if isinstance(shape, Edge):
            local = shape.point + rng.uniform(-0.2, 0.2, size=(n, 1)) * shape.direction
            across = _unit(np.cross(shape.direction, rng.normal(size=(n, 3))))
        elif isinstance(shape, Face):
            in_face = np.cross(shape.normal, rng.normal(size=(n, 3)))
            local = shape.point + 0.1 * in_face
            across = np.broadcast_to(shape.normal, (n, 3))
        elif isinstance(shape, Sphere):
            across = _unit(rng.normal(size=(n, 3)))
            local = shape.center + RADIUS * across
        else:
            local = np.broadcast_to(shape.point, (n, 3))
            across = _unit(rng.normal(size=(n, 3)))
        local = local + rng.normal(scale=NOISE, size=(n, 1)) * across
        translations = world_point - np.einsum("nij,nj->ni", rot, local)
        return Session(f"{shape_type}-{kind}-{seed}", {"c": (rot, translations)}), world_point
    centre = shape.center if isinstance(shape, Sphere) else shape.point
    if kind == "plane":
        normal = _unit(np.array([0.1, 0.2, 1.0]) + rng.normal(scale=0.3, size=3))
        basis = np.linalg.svd(normal[None])[2][1:]
        on = world_point + rng.uniform(-0.1, 0.1, size=(n, 2)) @ basis
        lift = (RADIUS if isinstance(shape, Sphere) else 0.0) + rng.normal(scale=NOISE, size=(n, 1))
        tips = on + lift * normal
    else:  # line
        direction = _unit(np.array([1.0, 0.3, 0.1]) + rng.normal(scale=0.3, size=3))
        tips = world_point + rng.uniform(-0.1, 0.1, size=(n, 1)) * direction
        tips = tips + rng.normal(scale=NOISE, size=(n, 3)) * 0.5
    translations = tips - np.einsum("nij,j->ni", rot, centre)
    return Session(f"{shape_type}-{kind}-{seed}", {"c": (rot, translations)}), world_point


def problem_for(shape_type: str, kind: str, logs: int = 3,
                references: bool = False) -> tuple[CalibrationProblem, np.ndarray]:
    spec = ContactSpec("c", "link", RULER_SHAPES[shape_type], kind,  # type: ignore[arg-type]
                       prior=Prior(point=0.01, direction_deg=3.0, radius=0.005))
    shapes = build_shapes([spec], ("all",), None)
    made = [pair_session(shape_type, kind, seed) for seed in range(logs)]
    sessions = [s for s, _ in made]
    envs = {(0, j): nominal_environment(shapes[0], kind, BlockPoses.from_poses(*s.poses["c"]),
                                        log=s.log) for j, s in enumerate(sessions)}
    refs = [ReferencePoint(sessions[0].log, "c", made[0][1], 1e-3)] if references else []
    problem = CalibrationProblem(shapes, sessions, envs, [NOISE], refs, (),
                                 None)
    return problem, np.zeros(problem.size)


def both(problem: CalibrationProblem, start: np.ndarray) -> tuple[object, object]:
    columns = np.arange(problem.size)
    separable = _run(problem, start, columns, CalibrationOptions(solver="separable"))
    joint = _run(problem, start, columns, CalibrationOptions(solver="joint"))
    return separable, joint


@pytest.mark.parametrize(("shape_type", "kind"), sorted(AFFINE_GROUPS))
def test_same_optimum_as_the_joint_solver(shape_type: str, kind: str) -> None:
    problem, start = problem_for(shape_type, kind, references=kind == "point")
    separable, joint = both(problem, start)
    assert separable.status > 0 and joint.status > 0  # type: ignore[attr-defined]
    # the same minimum: cost to float rounding, parameters to a small fraction of their std
    # (the joint solver's own stopping tolerance sets the floor)
    assert separable.cost == pytest.approx(joint.cost, rel=1e-9, abs=1e-9)  # type: ignore[attr-defined]
    columns = np.arange(problem.size)
    jac = problem.jacobian(joint.theta, columns)  # type: ignore[attr-defined]
    std = np.sqrt(np.diag(np.linalg.pinv(jac.T @ jac)))
    assert np.all(np.abs(separable.theta - joint.theta) < 1e-4 * std)  # type: ignore[attr-defined]


@pytest.mark.parametrize(("shape_type", "kind"), sorted(AFFINE_GROUPS))
def test_affine_parameters_enter_affinely(shape_type: str, kind: str) -> None:
    problem, start = problem_for(shape_type, kind, logs=2, references=kind == "point")
    mask = affine_mask(problem)
    assert mask.any()
    rng = np.random.default_rng(7)
    theta = start + rng.normal(scale=0.005, size=problem.size)
    step = np.where(mask, rng.normal(scale=0.01, size=problem.size), 0.0)
    jac = problem.jacobian(theta)
    moved = problem.residuals(theta + step)
    predicted = problem.residuals(theta) + jac @ step
    assert np.max(np.abs(moved - predicted)) < 1e-9 * max(1.0, np.max(np.abs(moved)))
    # and the nonlinear ones do not (else they belong in the table)
    other = np.where(~mask, rng.normal(scale=0.01, size=problem.size), 0.0)
    if other.any():
        moved = problem.residuals(theta + other)
        predicted = problem.residuals(theta) + jac @ other
        assert np.max(np.abs(moved - predicted)) > 1e-6


def test_bounds_on_affine_parameters_are_honoured() -> None:
    """A tight prior on the edge point puts its bound in the way: the reduced solve keeps the
    point at the bound and lands on the joint solver's (bounded) optimum."""
    problem, start = problem_for("edge", "point")
    columns = np.arange(problem.size)
    lower, upper = _bounds(problem, columns)
    # the ruler point is 3-4 mm off; bounds of +-1 mm on it must stop it
    names = [problem.slots[i].parameter.name for i in columns]
    shape_point = np.array([problem.slots[i].group == "shape" and n.startswith("point")
                            for i, n in zip(columns, names)])
    lower[shape_point], upper[shape_point] = -1e-3, 1e-3
    scale = np.array([problem.slots[i].parameter.scale for i in columns])
    fit = solve_separable(problem, start, columns, lower, upper, scale, 200)
    assert fit is not None and fit.within_bounds
    at_bound = np.isclose(np.abs(fit.theta[columns][shape_point]), 1e-3, rtol=0, atol=1e-9)
    assert at_bound.any()
    # the joint solver with the same bounds
    from scipy.optimize import least_squares

    def fun(z: np.ndarray) -> np.ndarray:
        return problem.residuals(z)

    joint = least_squares(fun, np.clip(start, lower + 1e-9, upper - 1e-9),
                          jac=problem.jacobian, bounds=(lower, upper), x_scale=scale,
                          xtol=1e-12, ftol=1e-12, gtol=1e-10)
    assert fit.cost == pytest.approx(joint.cost, rel=1e-8)


def test_falls_back_where_it_does_not_apply() -> None:
    problem, start = problem_for("edge", "point")
    columns = np.arange(problem.size)
    lower, upper = _bounds(problem, columns)
    scale = np.array([problem.slots[i].parameter.scale for i in columns])
    assert solve_separable(problem, start, columns, lower, upper, scale, 200) is not None
    # nothing affine among the free columns
    tilts = np.flatnonzero(~affine_mask(problem))
    assert solve_separable(problem, start, tilts, lower[tilts], upper[tilts], scale[tilts], 200) is None
    # a blinding that mixes a tilt with an affine unknown goes to the joint solver
    mask = affine_mask(problem)
    tilt, offset = int(np.flatnonzero(~mask)[0]), int(np.flatnonzero(mask)[0])
    mixing = np.eye(problem.size)
    mixing[tilt, offset] = mixing[offset, tilt] = 0.1
    problem.blind(mixing, start)
    assert solve_separable(problem, start, columns, lower, upper, scale, 200) is None


@pytest.mark.parametrize(("shape_type", "kind"), [("edge", "point"), ("face", "point")])
def test_blinded_problem_same_optimum_as_the_joint_solver(shape_type: str, kind: str) -> None:
    """A blinding within the affine unknowns (as calibrate's hold of an undetermined edge offset
    and the contact points along an axis): both evaluators solve it, to the joint optimum."""
    from lcest.calib.varpro import blinding_projection

    problem, start = problem_for(shape_type, kind)
    columns = np.arange(problem.size)
    mask = affine_mask(problem)
    scales = np.array([problem.slots[i].parameter.scale for i in columns])
    rng = np.random.default_rng(5)
    direction = np.where(mask, rng.normal(size=problem.size), 0.0)
    direction[~mask] = 1e-6  # the numerical residue a real analysis leaves in the tilts
    direction /= np.linalg.norm(direction)
    projection = blinding_projection(problem, direction[:, None], columns, scales)
    assert projection is not None
    anchor = start + rng.normal(scale=1e-3, size=problem.size) * mask
    problem.blind(projection, anchor)
    separable, joint = both(problem, anchor)
    assert separable.cost == pytest.approx(joint.cost, rel=1e-9)  # type: ignore[attr-defined]
    jac = problem.jacobian(joint.theta, columns)  # type: ignore[attr-defined]
    std = np.sqrt(np.diag(np.linalg.pinv(jac.T @ jac)))
    assert np.all(np.abs(separable.theta - joint.theta) < 1e-4 * std)  # type: ignore[attr-defined]
    # a direction with a real tilt part is not cleaned: the caller keeps the whole projection
    direction[~mask] = 0.3
    assert blinding_projection(problem, direction[:, None] / np.linalg.norm(direction), columns,
                               scales) is None


def test_affine_only_problem_is_solved_in_closed_form() -> None:
    problem, start = problem_for("point", "point", references=True)
    separable, joint = both(problem, start)
    assert separable.nfev == 1  # type: ignore[attr-defined]
    assert separable.cost == pytest.approx(joint.cost, rel=1e-9)  # type: ignore[attr-defined]


def test_calibrate_result_does_not_depend_on_the_solver(puma_sessions: list[object],
                                                       puma_experiment: object) -> None:
    """The whole pipeline (sigma passes, blinding, bias correction, covariance) on the paper's
    experiment: both solvers give the same calibration to a small fraction of its std."""
    from lcest.geometry import load_geometry

    ruler = load_geometry(puma_experiment.ruler_yaml)  # type: ignore[attr-defined]
    results = {
        solver: calibrate(ruler.contacts, puma_sessions[:3], [],  # type: ignore[arg-type]
                          CalibrationOptions(leave_one_out=False, solver=solver))
        for solver in ("separable", "joint")
    }
    for a, b in zip(results["separable"].parameters, results["joint"].parameters):
        assert a.name == b.name
        assert abs(a.offset - b.offset) < 0.01 * max(a.std, 1e-9), a.name
        assert a.std == pytest.approx(b.std, rel=0.01)
    for a, b in zip(results["separable"].logs, results["joint"].logs):
        assert np.allclose(a.after, b.after, atol=0.01 * float(np.max(a.after_std)))


@pytest.mark.parametrize("fixed_tilt", [False, True])
def test_edge_moments_match_the_per_sample_evaluation(fixed_tilt: bool) -> None:
    """The moment form of an edge block (any sample count at the cost of one) gives the affine
    optimum, the cost, J^T J and J^T r of the per-sample evaluation."""
    from lcest.calib import varpro

    problem, start = problem_for("edge", "point", references=True)
    columns = np.arange(problem.size)
    if fixed_tilt:  # one of the edge's tilts held: its column leaves the nonlinear set
        columns = columns[columns != 3]
    lower, upper = _bounds(problem, columns)
    scale = np.array([problem.slots[i].parameter.scale for i in columns])
    mask = affine_mask(problem)
    moments = varpro._EdgeMoments(problem, start, columns, mask, scale, lower, upper)
    samples = varpro._Reduced(problem, start, columns, mask, scale, lower, upper)
    rng = np.random.default_rng(11)
    for _ in range(3):
        z = rng.normal(scale=0.02, size=int(np.count_nonzero(~mask[columns])))
        for _ in range(2):  # the per-sample form lags one evaluation in its nonlinear columns
            exact = samples.evaluate(z)
        compressed = moments.evaluate(z)
        assert exact is not None and compressed is not None
        theta_e, r_e, jac_e = exact
        theta_m, r_m, jac_m = compressed
        assert np.allclose(theta_m, theta_e, rtol=0, atol=1e-12)
        assert r_m @ r_m == pytest.approx(r_e @ r_e, rel=1e-9)
        assert np.allclose(jac_m.T @ r_m, jac_e.T @ r_e, rtol=1e-7, atol=1e-6)
        assert np.allclose(jac_m.T @ jac_m, jac_e.T @ jac_e, rtol=1e-7)

"""Calibrating the pose of a box and of a mesh (issue 5: "mesh pose offset").

The robot: a Cartesian stage (prismatic x, y, z) carrying a yaw-pitch-roll wrist; the tool link
holds a box, or the same box as an STL mesh, 20 x 16 x 12 cm, its centre 5 cm ahead of and 2 cm
above the wrist centre.  Each seeded log presses one face against a fixed point: the stage slides
the face under the point (two in-plane translations), the wrist tilts it (two rotations) and the
translation along the face normal keeps the contact.  Three logs touch three faces (top, side,
end).  The ruler pose is a few millimetres and one to two degrees off.  Every parameter the data
determine must come back within 3 of its reported std of the truth; touching one face only, the
slide along it and the turn about its normal are reported as undetermined and held at the prior.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from lcest.calib.calibrate import CalibrationOptions, CalibrationResult, calibrate
from lcest.calib.params import environment_model, rotation_matrix, shape_model
from lcest.calib.residuals import PAIRS, BlockPoses, block_residual, check_pair
from lcest.calib.sessions import session_from_joint_log
from scipy.spatial.transform import Rotation

from lcest.errors import GeometryError
from lcest.geometry import load_geometry, rpy_matrix
from lcest.jointlog import JointLog, LogSource
from lcest.shapes import Box, ContactSpec, Mesh, Prior
from lcest.simulate import SimulationOptions, simulate, truth_from_dict, write_simulated

HALF = np.array([0.1, 0.08, 0.06])  # half side lengths, metres
TRUE_XYZ = np.array([0.05, 0.0, 0.02])  # box centre in the tool frame
TRUE_RPY = np.zeros(3)
RULER_XYZ = TRUE_XYZ + np.array([0.003, -0.002, 0.0025])
RULER_RPY = np.radians([1.0, -1.5, 1.2])
NOISE_DEG = 0.02  # and 0.02 mm on the prismatic joints
SAMPLES = 800
SLIDE, TILT = 0.03, 0.2  # metres, radians
# (face centre in the tool frame, stage start, swept joints, the joint keeping the contact)
FACES = {
    "top": ([0.05, 0.0, 0.08], {"x": [-SLIDE, SLIDE], "y": [-SLIDE, SLIDE],
                                 "rx": [-TILT, TILT], "ry": [-TILT, TILT]}, "z"),
    "side": ([0.05, 0.08, 0.02], {"x": [-SLIDE, SLIDE], "z": [-SLIDE, SLIDE],
                                   "rx": [-TILT, TILT], "rz": [-TILT, TILT]}, "y"),
    "end": ([0.15, 0.0, 0.02], {"y": [-SLIDE, SLIDE], "z": [-SLIDE, SLIDE],
                                 "ry": [-TILT, TILT], "rz": [-TILT, TILT]}, "x"),
}
THREE_FACES = [("top", {"x": 0.1}), ("side", {"x": -0.1}), ("end", {"y": 0.1})]
TOP_ONLY = [("top", {"x": 0.1}), ("top", {"x": -0.2, "y": 0.1}), ("top", {"y": -0.3})]


def write_box_stl(path: Path, half: np.ndarray) -> Path:
    """A closed box mesh centred on its frame's origin (ASCII STL, outward normals)."""
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    corners *= half
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = ["solid box"]
    for a, b, c, d in quads:
        for triangle in ((a, b, c), (a, c, d)):
            p = corners[list(triangle)]
            n = np.cross(p[1] - p[0], p[2] - p[0])
            n /= np.linalg.norm(n)
            lines += [f"facet normal {n[0]} {n[1]} {n[2]}", " outer loop"]
            lines += [f"  vertex {x} {y} {z}" for x, y, z in p]
            lines += [" endloop", "endfacet"]
    path.write_text("\n".join([*lines, "endsolid box"]) + "\n")
    return path


def shape_text(kind: str, xyz: np.ndarray, rpy: np.ndarray) -> str:
    origin = f"origin: {{xyz: {list(map(float, xyz))}, rpy: {list(map(float, rpy))}}}"
    if kind == "box":
        return f"{{type: box, size: {(2 * HALF).tolist()}, {origin}}}"
    return f"{{type: mesh, file: box.stl, {origin}}}"


def write_geometry(folder: Path, name: str, kind: str, xyz: np.ndarray, rpy: np.ndarray) -> Path:
    path = folder / name
    path.write_text(
        "lcest: 1\nrobot: stage.urdf\ncontacts:\n  - name: tool\n    link: tool\n"
        f"    shape: {shape_text(kind, xyz, rpy)}\n    environment: point\n"
        "    prior: {point: 0.01, direction_deg: 3}\n"
    )
    return path


@pytest.fixture(scope="module")
def stage(tmp_path_factory: pytest.TempPathFactory, stage_urdf: str) -> Path:
    folder = tmp_path_factory.mktemp("stage")
    (folder / "stage.urdf").write_text(stage_urdf)
    write_box_stl(folder / "box.stl", HALF)
    for kind in ("box", "mesh"):
        write_geometry(folder, f"{kind}_true.yaml", kind, TRUE_XYZ, TRUE_RPY)
        write_geometry(folder, f"{kind}_ruler.yaml", kind, RULER_XYZ, RULER_RPY)
    return folder


def simulated_logs(folder: Path, kind: str, plan: list[tuple[str, dict[str, float]]]) -> list:
    """Seeded logs of the true shape, one per (face, stage start) of ``plan``."""
    true = load_geometry(folder / f"{kind}_true.yaml")
    out = []
    for k, (face, start) in enumerate(plan):
        centre, sweep, solve = FACES[face]
        # the face centre at the start, in the world (the wrist is not turned at the start)
        point = np.array(centre) + [start.get(axis, 0.0) for axis in "xyz"]
        truth = truth_from_dict({"lcest": 1, "sessions": [{
            "name": f"{face}{k}", "environment": {"point": point.tolist()},
            "motion": {"start": start, "sweep": sweep, "solve": [solve], "cycles": 2},
        }]})
        out.append(simulate(true, truth, SimulationOptions(
            samples=SAMPLES, noise_deg=NOISE_DEG, seed=40 + k)))
    return out


def sessions_of(folder: Path, kind: str, logs: list) -> list:
    ruler = load_geometry(folder / f"{kind}_ruler.yaml")
    sessions = []
    for k, sim in enumerate(logs):
        joint_log = JointLog(
            stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=sim.position,
            velocity=None, effort=None, source=LogSource(path=f"log{k}", format="csv"),
        )
        sessions.append(session_from_joint_log(joint_log, ruler, name=f"log{k}"))
    return sessions


def true_offsets() -> dict[str, float]:
    """The true pose in the ruler's parametrisation: translation and rotation vector offsets."""
    rotvec = Rotation.from_matrix(rpy_matrix(TRUE_RPY) @ rpy_matrix(RULER_RPY).T).as_rotvec()
    shift = TRUE_XYZ - RULER_XYZ
    out = {f"origin.{a}": float(v) for a, v in zip("xyz", shift)}
    out.update({f"rotation.{a}": float(v) for a, v in zip("xyz", rotvec)})
    return out


def run(folder: Path, kind: str, plan: list[tuple[str, dict[str, float]]]) -> CalibrationResult:
    ruler = load_geometry(folder / f"{kind}_ruler.yaml")
    sessions = sessions_of(folder, kind, simulated_logs(folder, kind, plan))
    return calibrate(list(ruler.contacts), sessions, [], CalibrationOptions(leave_one_out=False))


# ------------------------------------------------------------------------------ residuals
def _spec(shape: Box | Mesh, environment: str) -> ContactSpec:
    return ContactSpec("tool", "tool", shape, environment,  # type: ignore[arg-type]
                       prior=Prior(point=0.01, direction_deg=3))


@pytest.mark.parametrize("kind", ["box", "mesh"])
@pytest.mark.parametrize("environment", ["point", "plane"])
def test_residual_jacobian_matches_central_differences(
    stage: Path, kind: str, environment: str
) -> None:
    rng = np.random.default_rng(7)
    rotation = rpy_matrix(np.array([0.1, -0.2, 0.3]))
    translation = np.array([0.01, 0.02, -0.01])
    shape: Box | Mesh = (
        Box(2 * HALF, rotation, translation) if kind == "box"
        else Mesh(stage / "box.stl", np.ones(3), rotation, translation)
    )
    n = 40
    link_rotations = Rotation.from_rotvec(rng.normal(0.0, 0.3, (n, 3))).as_matrix()
    if environment == "point":
        # world points near the surface, inside and outside, seen from random link poses
        surface = np.einsum("ij,nj->ni", rotation, rng.uniform(-1, 1, (n, 3)) * HALF)
        env_point = np.array([0.02, -0.01, 0.03])
        link_translations = env_point - np.einsum("nij,nj->ni", link_rotations,
                                                  surface + translation)
        link_translations += rng.normal(0.0, 0.005, (n, 3))
        env = environment_model("point", env_point)
    else:
        link_translations = rng.normal(0.0, 0.01, (n, 3))
        env = environment_model("plane", np.array([0, 0, -0.05]), np.array([0.1, 0.2, 1.0]), -0.05)
    poses = BlockPoses.from_poses(link_rotations, link_translations)
    model = shape_model(_spec(shape, environment), ("all",))
    assert model.size == (9 if kind == "box" else 6)
    assert PAIRS[(kind, environment)] == (1, 1)
    x = rng.normal(0.0, 0.01, model.size)
    y = rng.normal(0.0, 0.003, env.size)
    analytic = block_residual(model, x, env, y, poses, jacobian=True)
    assert analytic.d_shape is not None and analytic.d_env is not None
    if environment == "point":  # the samples straddle the surface: both signs are checked
        assert np.any(analytic.residuals < 0) and np.any(analytic.residuals > 0)

    def residual(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        return block_residual(model, xs, env, ys, poses, jacobian=False).residuals[:, 0]

    step = 1e-7
    for k in range(model.size):
        e = np.zeros(model.size)
        e[k] = step
        numeric = (residual(x + e, y) - residual(x - e, y)) / (2 * step)
        # truncation ~ step^2 / curvature radius; rounding ~ 1e-16 m / step
        np.testing.assert_allclose(analytic.d_shape[:, 0, k], numeric, atol=2e-7, err_msg=model.names[k])
    for k in range(env.size):
        e = np.zeros(env.size)
        e[k] = step
        numeric = (residual(x, y + e) - residual(x, y - e)) / (2 * step)
        np.testing.assert_allclose(analytic.d_env[:, 0, k], numeric, atol=2e-7)


def test_rotation_parameters_are_a_rotation_vector_about_link_axes() -> None:
    spec = _spec(Box(2 * HALF, np.eye(3), TRUE_XYZ), "point")
    model = shape_model(spec)
    x = np.zeros(model.size)
    x[4] = math.radians(10.0)  # rotation.y
    box = model.shape_at(x)
    assert isinstance(box, Box)
    np.testing.assert_allclose(box.rotation, Rotation.from_euler("y", 10, degrees=True).as_matrix(),
                               atol=1e-15)
    np.testing.assert_allclose(box.translation, TRUE_XYZ)  # turned about its own origin
    np.testing.assert_allclose(rotation_matrix(np.array([0.0, 0.0, 1e-9])),
                               Rotation.from_rotvec([0, 0, 1e-9]).as_matrix(), atol=1e-18)


def test_free_groups_and_defaults(stage: Path) -> None:
    box = _spec(Box(2 * HALF, np.eye(3), TRUE_XYZ), "point")
    model = shape_model(box)
    free = dict(zip(model.names, model.free))
    assert [n for n, f in free.items() if f] == [
        "origin.x", "origin.y", "origin.z", "rotation.x", "rotation.y", "rotation.z"
    ]  # side lengths fixed unless named
    assert shape_model(box, ("size",)).free == (False,) * 6 + (True,) * 3
    assert shape_model(box, ("origin",)).free == (True,) * 3 + (False,) * 6
    assert shape_model(box, ("pose",)).free == (True,) * 6 + (False,) * 3
    assert shape_model(box, ("rotation.z",)).free == (False,) * 5 + (True,) + (False,) * 3
    priors = {p.name: p.prior_std for p in model.parameters}
    assert priors["origin.x"] == 0.01 and priors["size.y"] == 0.01
    assert priors["rotation.z"] == pytest.approx(math.radians(3.0))
    mesh = _spec(Mesh(stage / "box.stl", np.ones(3)), "point")
    assert shape_model(mesh).names == model.names[:6]
    with pytest.raises(GeometryError, match=r"'scale' is not a parameter of a mesh.*pose"):
        shape_model(mesh, ("scale",))
    check_pair("mesh", "plane", "tool", None)


# --------------------------------------------------------------------------- calibration
@pytest.mark.parametrize("kind", ["box", "mesh"])
def test_pose_recovered_within_three_std(stage: Path, kind: str) -> None:
    result = run(stage, kind, THREE_FACES)
    assert result.converged
    truth = true_offsets()
    ruler_error = 0.0
    for p in result.parameters:
        if not p.free:
            continue
        assert not p.held, (p.name, p.reason)  # three faces see the whole pose
        error = p.offset - truth[p.name]
        assert abs(error) < 3 * p.std, (p.name, p.offset, truth[p.name], p.std)
        # the data, not the prior, set it: far tighter than the ruler's error
        assert p.std < 0.1 * p.prior_std
        ruler_error = max(ruler_error, abs(truth[p.name]) / p.prior_std)
    assert ruler_error > 0.2  # the test has something to correct
    refined = result.contacts[0].shape
    assert isinstance(refined, Box if kind == "box" else Mesh)
    assert np.linalg.norm(refined.translation - TRUE_XYZ) < 5e-4
    angle = Rotation.from_matrix(refined.rotation @ rpy_matrix(TRUE_RPY).T).magnitude()
    assert math.degrees(angle) < 0.05
    for item in result.logs:
        assert item.rms_after < 0.5 * item.rms_before


def test_one_face_holds_the_slide_along_it_and_the_turn_about_its_normal(stage: Path) -> None:
    result = run(stage, "box", TOP_ONLY)
    assert result.converged
    truth = true_offsets()
    held = {p.name: p for p in result.parameters if p.held}
    assert set(held) == {"origin.x", "origin.y", "rotation.z"}
    for p in held.values():
        assert "not excited by the motion" in p.reason
        assert abs(p.offset) < 0.01 * p.prior_std  # at the prior mean: the ruler value
        assert p.std == pytest.approx(p.prior_std, rel=0.05)
    for p in result.parameters:
        if p.free and not p.held:
            assert abs(p.offset - truth[p.name]) < 3 * p.std, (p.name, p.offset, truth[p.name])


# ----------------------------------------------------------------------------------- CLI
def test_cli_calibrate_then_estimate_reproduces_contact_points(
    stage: Path, run_cli: object, tmp_path: Path
) -> None:
    plan = THREE_FACES
    logs = simulated_logs(stage, "mesh", plan)
    csvs = []
    for k, sim in enumerate(logs):
        csvs.append(str(write_simulated(sim, tmp_path / f"log{k}.csv")))
    out = tmp_path / "calibrated.yaml"
    report = tmp_path / "report"
    result = run_cli(  # type: ignore[operator]
        "calibrate", *csvs, "--geometry", str(stage / "mesh_ruler.yaml"), "-o", str(out),
        "--report", str(report), "--no-leave-one-out",
    )
    assert result.exit_code == 0, result.stderr
    assert "tool.rotation.z" in result.stdout
    contact = yaml.safe_load(out.read_text())["contacts"][0]
    assert set(contact["shape"]) == {"type", "file", "scale", "origin"}
    assert set(contact["std"]) == {"origin", "rotation_deg"}
    assert contact["held_at_prior"] == []
    calibrated = load_geometry(out).contacts[0].shape
    assert isinstance(calibrated, Mesh)
    assert np.linalg.norm(calibrated.translation - TRUE_XYZ) < 5e-4
    after = {item["log"]: np.array(item["after"])
             for item in json.loads((report / "report.json").read_text())["logs"]}
    estimate = run_cli("estimate", *csvs, "--geometry", str(out), "--json")  # type: ignore[operator]
    assert estimate.exit_code == 0, estimate.stderr
    for k, item in enumerate(json.loads(estimate.stdout)["results"]):
        position = np.array(item["contacts"][0]["position"])
        assert np.linalg.norm(position - after[item["log"]]) < 1e-4
        truth = np.array(logs[k].environment.point)
        assert np.linalg.norm(position - truth) < 5e-4

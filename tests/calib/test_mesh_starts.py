"""Where calibrate starts a mesh contact: the mesh's own solve, and leave-one-out's warm starts.

A robot link's mesh does not fill its bounding box (the UR5 forearm's tube lies 2 cm inside the
box its elbow and wrist housings span), so a start solved on the box is centimetres off and a
polish against the mesh from there can settle on the wrong part of the surface.  Leave-one-out
re-solves the other logs' starts from the full run's, which must change nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lcest.calib import start
from lcest.calib.calibrate import CalibrationOptions, _env_model, calibrate
from lcest.calib.params import environment_model, shape_model
from lcest.calib.residuals import BlockPoses
from lcest.calib.sessions import session_from_joint_log
from lcest.calib.start import nominal_environment

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulatedLog, SimulationOptions, simulate, truth_from_dict

from .test_mesh_box import (  # noqa: F401  (stage: fixture)
    NOISE_DEG,
    THREE_FACES,
    TRUE_RPY,
    TRUE_XYZ,
    sessions_of,
    simulated_logs,
    stage,
)

# Three sides of the UR5 forearm collision STL pressed against a point by the stage: the side
# (mesh frame, metres), the stage joints swept (offsets), the one solved to keep the contact, the
# stage start.  The tube's side at 20 cm, the elbow housing's side, the wrist housing's far side.
FOREARM_SIDES = [
    ((0.038, 0.0, 0.2), {"y": [-0.01, 0.01], "z": [-0.03, 0.03], "ry": [-0.1, 0.1],
                         "rz": [-0.1, 0.1]}, "x", {"x": 0.1}),
    ((0.0, 0.054, 0.0), {"x": [-0.01, 0.01], "z": [-0.01, 0.01], "rx": [-0.1, 0.1],
                         "rz": [-0.1, 0.1]}, "y", {"x": -0.1}),
    ((0.0, -0.057, 0.4), {"x": [-0.01, 0.01], "z": [-0.01, 0.01], "rx": [-0.1, 0.1],
                          "rz": [-0.1, 0.1]}, "y", {"y": 0.1}),
]


def write_forearm_geometry(folder: Path, name: str, stl: Path, xyz: np.ndarray, rpy: np.ndarray) -> Path:
    """A geometry file (robot ``stage.urdf`` in ``folder``) with the forearm STL on the tool."""
    origin = f"origin: {{xyz: {list(map(float, xyz))}, rpy: {list(map(float, rpy))}}}"
    path = folder / name
    path.write_text(
        "lcest: 1\nrobot: stage.urdf\ncontacts:\n  - name: tool\n    link: tool\n"
        f"    shape: {{type: mesh, file: {stl}, {origin}}}\n    environment: point\n"
        "    prior: {point: 0.01, direction_deg: 3}\n"
    )
    return path


def forearm_logs(true_geometry: Path, samples: int, sides: int = 3) -> list[SimulatedLog]:
    """Seeded logs of the first ``sides`` of `FOREARM_SIDES`, the tool at its true pose."""
    true = load_geometry(true_geometry)
    out = []
    for k, (side, sweep, solve, begin) in enumerate(FOREARM_SIDES[:sides]):
        # the stage's wrist is not turned at the start: the side sits at start + true origin
        point = np.array(side) + TRUE_XYZ + [begin.get(axis, 0.0) for axis in "xyz"]
        truth = truth_from_dict({"lcest": 1, "sessions": [{
            "name": f"side{k}", "environment": {"point": point.tolist()},
            "motion": {"start": begin, "sweep": sweep, "solve": [solve], "cycles": 2},
        }]})
        out.append(simulate(true, truth, SimulationOptions(samples=samples, noise_deg=NOISE_DEG,
                                                           seed=40 + k)))
    return out


def test_mesh_start_is_on_the_mesh_not_its_bounding_box(
    stage: Path, example_robot_data: Path  # noqa: F811
) -> None:
    stl = example_robot_data / "ur_description/meshes/ur5/collision/forearm.stl"
    geometry = write_forearm_geometry(stage, "forearm_true.yaml", stl, TRUE_XYZ, TRUE_RPY)
    sim = forearm_logs(geometry, 300, sides=1)[0]
    spec = load_geometry(geometry).contacts[0]
    joint_log = JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names,
                         position=sim.position, velocity=None, effort=None,
                         source=LogSource(path="side0", format="csv"))
    poses = BlockPoses.from_poses(*session_from_joint_log(
        joint_log, load_geometry(geometry), name="side0").poses[spec.name])
    env = nominal_environment(shape_model(spec), "point", poses, log="side0")
    # 0.02 deg joint noise over 300 samples: a std of a few hundredths of a millimetre
    assert np.linalg.norm(env.point - np.asarray(sim.environment.point)) < 1e-4


def test_leave_one_out_warm_starts_change_nothing(
    stage: Path, monkeypatch: pytest.MonkeyPatch  # noqa: F811
) -> None:
    ruler = load_geometry(stage / "mesh_ruler.yaml")
    sessions = sessions_of(stage, "mesh", simulated_logs(stage, "mesh", THREE_FACES))
    options = CalibrationOptions(leave_one_out=False)
    full = calibrate(list(ruler.contacts), sessions, [], options)
    # the full run's starts, each 2 mm off along x: the polish must bring them back
    shift = np.array([0.002, 0.0, 0.0])
    near = {(item.log, item.contact): environment_model(
                "point", _env_model(item.environment, item.before).point + shift)
            for item in full.logs}
    fresh = calibrate(list(ruler.contacts), sessions[1:], [], options)

    def no_search(*args: object) -> None:
        raise AssertionError("a warm-started log searched its start again")

    monkeypatch.setattr(start, "closed_form", no_search)
    warm = calibrate(list(ruler.contacts), sessions[1:], [], options, near_starts=near)
    assert warm.converged and fresh.converged
    for a, b in zip(fresh.parameters, warm.parameters, strict=True):
        assert a.name == b.name
        if a.free:
            assert b.offset == pytest.approx(a.offset, abs=1e-3 * a.std)
    for a, b in zip(fresh.logs, warm.logs, strict=True):
        np.testing.assert_allclose(b.before, a.before, atol=1e-9)
        np.testing.assert_allclose(b.after, a.after, atol=1e-9)

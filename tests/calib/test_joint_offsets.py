"""Joint encoder offsets: recovered where the motion sees them, held where they are confounded,
and folded into a URDF that reproduces the corrected kinematics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, calibrate
from lcest.calib.report import corrected_urdf, robot_urdf_path
from lcest.calib.sessions import offset_joints_for, session_from_joint_log

from lcest.errors import ModelError
from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.robot import load_robot

from .conftest import PumaExperiment

ELBOW_OFFSET = math.radians(0.3)  # true joint3 = logged joint3 + this


@pytest.mark.slow
def test_elbow_offset_recovered_and_base_offsets_held(puma_experiment: PumaExperiment) -> None:
    true = load_geometry(puma_experiment.true_yaml)
    joints = offset_joints_for(true)
    assert joints == ("joint1", "joint2", "joint3")
    sessions = []
    for name, sim in zip(puma_experiment.names, puma_experiment.simulated):
        logged = sim.position.copy()  # type: ignore[attr-defined]
        logged[:, sim.joint_names.index("joint3")] -= ELBOW_OFFSET  # type: ignore[attr-defined]
        joint_log = JointLog(sim.stamps_ns, sim.joint_names, logged, None, None,  # type: ignore[attr-defined]
                             LogSource(path=name, format="csv"))
        sessions.append(session_from_joint_log(joint_log, true, name=name, offset_joints=joints))
    result = calibrate(
        true.contacts, sessions, [],
        CalibrationOptions(free=(), joint_offsets=True, leave_one_out=False),
        joint_names=joints,
    )
    assert result.converged
    value, std = result.joint_offsets["joint3"]
    assert abs(value - ELBOW_OFFSET) < 3 * std
    assert std < 0.1 * ELBOW_OFFSET
    held = {p.name for p in result.parameters if p.held}
    # a constant turn about the base or shoulder axis moves every log's contact point rigidly:
    # indistinguishable from the points themselves
    assert held == {"joint1", "joint2"}
    assert all("encoder offset" in c.words for c in result.confounds)
    assert any("confounded with each log's contact point" in c.words for c in result.confounds)
    for log, truth in zip(result.logs, puma_experiment.truth_points):
        assert np.linalg.norm(log.after - truth) < 0.002


def test_corrected_urdf_reproduces_the_offset_kinematics(tmp_path: Path,
                                                          puma_experiment: PumaExperiment) -> None:
    geometry = load_geometry(puma_experiment.true_yaml)
    offsets = {"joint2": math.radians(0.7), "joint3": math.radians(-1.1)}
    path = tmp_path / "corrected.urdf"
    path.write_text(corrected_urdf(robot_urdf_path(geometry), offsets))
    original = geometry.require_robot()
    corrected = load_robot(str(path), tmp_path)
    rng = np.random.default_rng(3)
    values = rng.uniform(-1.0, 1.0, size=(20, len(original.joint_names)))
    shifted = values.copy()
    for name, offset in offsets.items():
        shifted[:, original.joint_names.index(name)] += offset
    for frame in ("link3", "link6"):
        r0, t0 = original.frame_poses(frame, original.q_from_joint_values(shifted))
        r1, t1 = corrected.frame_poses(frame, corrected.q_from_joint_values(values))
        assert np.allclose(r0, r1, atol=1e-12) and np.allclose(t0, t1, atol=1e-12)


#: Real URDFs whose <transmission> blocks repeat the joint names (robots folder of
#: example-robot-data), and further kinematic joints to offset besides the transmissions' ones.
TRANSMISSION_URDFS = {
    "ur_description/urdf/ur5_robot.urdf": (),
    "kinova_description/robots/kinova.urdf": (),  # continuous joints among them
    "baxter_description/urdf/baxter.urdf": ("left_s0", "left_e1", "right_w2"),  # prismatic fingers
}


@pytest.mark.parametrize("relative", list(TRANSMISSION_URDFS))
def test_corrected_real_urdf_moves_the_kinematic_joints_and_keeps_the_rest(
    relative: str, example_robot_data: Path, tmp_path: Path
) -> None:
    """The written URDF's kinematics at q equal the input's at q + offset, for every frame;
    transmissions, comments and namespace declarations are untouched."""
    import re

    import pinocchio as pin

    source = example_robot_data / relative
    text = source.read_text(encoding="utf-8")
    model = pin.buildModelFromUrdf(str(source))
    transmitted = [name for name in re.findall(r"<transmission\b.*?<joint\s+name=\"([^\"]+)\"",
                                               text, re.DOTALL) if model.existJointName(name)]
    assert transmitted
    rng = np.random.default_rng(11)
    offsets = {}
    for name in (*transmitted, *TRANSMISSION_URDFS[relative]):
        joint = model.joints[model.getJointId(name)]
        prismatic = joint.shortname().startswith("JointModelP")
        offsets[name] = float(rng.uniform(0.002, 0.01) if prismatic else rng.uniform(0.01, 0.05))
    written = corrected_urdf(source, offsets)
    path = tmp_path / "corrected.urdf"
    path.write_text(written, encoding="utf-8")
    corrected = pin.buildModelFromUrdf(str(path))
    assert corrected.names.tolist() == model.names.tolist()
    shift = np.zeros(model.nv)
    for name, offset in offsets.items():
        shift[model.joints[model.getJointId(name)].idx_v] = offset
    data, data_corrected = model.createData(), corrected.createData()
    for _ in range(10):
        q = pin.integrate(model, pin.neutral(model), rng.uniform(-1.0, 1.0, model.nv))
        pin.framesForwardKinematics(model, data, pin.integrate(model, q, shift))
        pin.framesForwardKinematics(corrected, data_corrected, q)
        for frame in range(model.nframes):
            expected, got = data.oMf[frame], data_corrected.oMf[frame]
            assert np.allclose(expected.homogeneous, got.homogeneous, atol=1e-9), \
                model.frames[frame].name
    # nothing else changed: every line without an <origin> is as it was (comments, namespaces,
    # transmissions, formatting), and the <origin> lines that changed belong to offset joints
    unchanged = [line for line in text.splitlines() if "<origin" not in line]
    assert [line for line in written.splitlines() if "<origin" not in line] == unchanged
    assert written.count("<!--") == text.count("<!--") > 0
    assert re.findall(r"xmlns(?::\w+)?=\"[^\"]*\"", written) == \
        re.findall(r"xmlns(?::\w+)?=\"[^\"]*\"", text) != []
    changed = sum(a != b for a, b in zip(text.splitlines(), written.splitlines()))
    assert changed == len(offsets)


def test_corrected_urdf_refuses_a_joint_that_is_only_in_a_transmission(tmp_path: Path) -> None:
    source = tmp_path / "robot.urdf"
    source.write_text(
        '<?xml version="1.0"?>\n<robot name="r">\n  <link name="a"/>\n  <link name="b"/>\n'
        '  <joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
        '<axis xyz="0 0 1"/></joint>\n'
        '  <transmission name="t"><joint name="ghost"/></transmission>\n</robot>\n',
        encoding="utf-8",
    )
    with pytest.raises(ModelError, match="joint ghost is not a joint of the URDF's <robot>"):
        corrected_urdf(source, {"ghost": 0.1})
    # a joint without <origin> gets one, right after its start tag
    written = corrected_urdf(source, {"j": 0.25})
    assert '<joint name="j" type="revolute"><origin xyz="0.0 0.0 0.0" rpy="0.0 0.0 0.25"/>' \
        in written

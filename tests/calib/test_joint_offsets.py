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

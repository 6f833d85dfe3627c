"""How calibrate words an encoder offset that a shape rotation can stand in for.

With --joint-offsets and a box on the tool link of the stage of test_mesh_box.py, an offset of
rx (the last joint, axis x of the tool link) turns the box exactly as a rotation of the box about
x (plus an origin shift) does.  No reference point or further log can separate the two, so the
report must say so, name both, and tell the user to hold one with a prior, not to add a
reference contact point.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from lcest.calib.calibrate import CalibrationOptions, CalibrationResult, calibrate
from lcest.calib.report import render_text
from lcest.calib.sessions import offset_joints_for, session_from_joint_log

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource

from .test_mesh_box import THREE_FACES, simulated_logs, stage  # noqa: F401  (stage: fixture)


@pytest.fixture(scope="module")
def offsets_result(stage: Path) -> CalibrationResult:  # noqa: F811
    ruler = load_geometry(stage / "box_ruler.yaml")
    joints = offset_joints_for(ruler)
    sessions = []
    for k, sim in enumerate(simulated_logs(stage, "box", THREE_FACES)):
        joint_log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                             LogSource(path=f"log{k}", format="csv"))
        sessions.append(session_from_joint_log(joint_log, ruler, name=f"log{k}",
                                               offset_joints=joints))
    return calibrate(list(ruler.contacts), sessions, [],
                     CalibrationOptions(joint_offsets=True, leave_one_out=False),
                     joint_names=joints)


def test_last_joint_offset_is_worded_as_a_twin_of_the_shape_rotation(
    offsets_result: CalibrationResult,
) -> None:
    twins = [c for c in offsets_result.confounds if "joint_offset.rx" in c.parameters]
    assert len(twins) == 1
    twin = twins[0]
    assert twin.words.startswith(
        "tool box rotation about x is confounded with rx encoder offset: hold one (give it a "
        "tight prior)"
    ), twin.words
    assert "contact point" not in twin.words.split(":")[0]
    # the library names its parameters (the CLI spells them --joint-offset-prior, --reference)
    assert ("joint_offset_prior_deg" in twin.recommendation
            and "direction_deg" in twin.recommendation)
    assert "references" not in twin.recommendation and "--" not in twin.recommendation
    # the algebra: the joint turns by as much as the box turns back (physical units, rad)
    scales = {p.label: p.prior_std for p in offsets_result.parameters}
    weight = dict(zip(twin.parameters, twin.weights))
    joint = weight["joint_offset.rx"] * scales["joint_offset.rx"]
    shape = weight["tool.rotation.x"] * scales["tool.rotation.x"]
    assert shape / joint == pytest.approx(-1.0, abs=0.05)
    # one of the two is held at its prior, and the text says what to do
    held = {p.label for p in offsets_result.parameters if p.held}
    assert held & {"joint_offset.rx", "tool.rotation.x"}
    assert f"not determined: {twin.words}" in render_text(offsets_result)


def test_offsets_of_joints_far_from_the_tool_stay_confounded_with_the_contact_points(
    offsets_result: CalibrationResult,
) -> None:
    """The stage's prismatic joints shift every contact point: that wording is kept."""
    others = [c for c in offsets_result.confounds if "joint_offset.rx" not in c.parameters]
    assert others and all("contact point" in c.words for c in others)
    assert all("(references)" in c.recommendation for c in others)

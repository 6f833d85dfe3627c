"""Tests for lcest/robot.py: the built-in PUMA 560, URDF loading and batch link poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from lcest.errors import ModelError
from lcest.jointlog import JointLog, LogSource
from lcest.robot import RobotModel, load_robot

# Standard DH of the PUMA 560 (Corke), method.md.
DH_D = np.array([0.0, 0.0, 0.15005, 0.4318, 0.0, 0.0])
DH_A = np.array([0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0])
BASE_HEIGHT = 0.672
QN = np.array([0.0, np.pi / 4, np.pi, 0.0, np.pi / 4, 0.0])  # Corke's nominal pose

# A small robot with every supported joint kind: continuous (nq 2), prismatic along a skew axis,
# revolute about a skew axis, a mimic joint (revolute driven by j_rev) and fixed joints.
TEST_URDF = """<?xml version="1.0"?>
<robot name="kinds">
  <link name="base_link"/>
  <link name="turntable"/>
  <link name="slider"/>
  <link name="arm"/>
  <link name="finger"/>
  <link name="tool"/>
  <link name="camera"/>
  <joint name="j_cont" type="continuous">
    <parent link="base_link"/><child link="turntable"/>
    <origin xyz="0 0 0.3" rpy="0 0 0.2"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="j_pris" type="prismatic">
    <parent link="turntable"/><child link="slider"/>
    <origin xyz="0.1 0 0" rpy="0.1 0.2 0.3"/><axis xyz="1 1 0"/>
    <limit lower="-0.2" upper="0.5" effort="1" velocity="1"/>
  </joint>
  <joint name="j_rev" type="revolute">
    <parent link="slider"/><child link="arm"/>
    <origin xyz="0 0.2 0" rpy="0 0.4 0"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="j_mimic" type="revolute">
    <parent link="arm"/><child link="finger"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2" upper="2" effort="1" velocity="1"/>
    <mimic joint="j_rev" multiplier="-2.0" offset="0.1"/>
  </joint>
  <joint name="j_tool" type="fixed">
    <parent link="finger"/><child link="tool"/>
    <origin xyz="0 0 0.05" rpy="0 1.57 0"/>
  </joint>
  <joint name="j_camera" type="fixed">
    <parent link="base_link"/><child link="camera"/>
    <origin xyz="0.5 0 1.0" rpy="0 0.5 0"/>
  </joint>
</robot>
"""

# Two branches covering the remaining pinocchio joint models: continuous about a skew axis
# (RevoluteUnboundedUnaligned) and about x (RUBX), aligned prismatic (PY) and revolute (RY, RX),
# a prismatic mimic joint (scaled and offset) and a fixed joint at the end of each branch.
BRANCH_URDF = """<?xml version="1.0"?>
<robot name="branches">
  <link name="root"/>
  <link name="a1"/><link name="a2"/><link name="a3"/><link name="a4"/><link name="a_tip"/>
  <link name="b1"/><link name="b2"/><link name="b_tip"/>
  <joint name="a_cont" type="continuous">
    <parent link="root"/><child link="a1"/>
    <origin xyz="0.1 0.2 0.3" rpy="0.3 -0.2 0.1"/><axis xyz="0.3 -0.4 0.866"/>
  </joint>
  <joint name="a_slide" type="prismatic">
    <parent link="a1"/><child link="a2"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.3" upper="0.3" effort="1" velocity="1"/>
  </joint>
  <joint name="a_mimic_slide" type="prismatic">
    <parent link="a2"/><child link="a3"/>
    <origin xyz="0 0 0.1" rpy="0 0 1.0"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
    <mimic joint="a_slide" multiplier="1.5" offset="-0.05"/>
  </joint>
  <joint name="a_pitch" type="revolute">
    <parent link="a3"/><child link="a4"/>
    <origin xyz="0.05 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="a_fixed" type="fixed">
    <parent link="a4"/><child link="a_tip"/>
    <origin xyz="0 0 0.12" rpy="0.5 0 0"/>
  </joint>
  <joint name="b_roll" type="continuous">
    <parent link="root"/><child link="b1"/>
    <origin xyz="-0.2 0 0.1" rpy="0 0 0"/><axis xyz="1 0 0"/>
  </joint>
  <joint name="b_twist" type="revolute">
    <parent link="b1"/><child link="b2"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="-1 0 0"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="b_fixed" type="fixed">
    <parent link="b2"/><child link="b_tip"/>
    <origin xyz="0 0.1 0" rpy="0 0 0"/>
  </joint>
</robot>
"""


def dh_frames(q: np.ndarray) -> list[np.ndarray]:
    """World poses (4x4) of DH frames 1..6 by the textbook product, base at BASE_HEIGHT."""
    T = np.eye(4)
    T[2, 3] = BASE_HEIGHT
    frames = []
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        A = np.array(
            [
                [ct, -st * ca, st * sa, DH_A[i] * ct],
                [st, ct * ca, -ct * sa, DH_A[i] * st],
                [0.0, sa, ca, DH_D[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        T = T @ A
        frames.append(T.copy())
    return frames


@pytest.fixture(scope="module")
def puma() -> RobotModel:
    return load_robot("puma560", Path("."))


@pytest.fixture
def kinds(tmp_path: Path) -> RobotModel:
    (tmp_path / "kinds.urdf").write_text(TEST_URDF)
    return load_robot("kinds.urdf", tmp_path)


def joint_log(names: tuple[str, ...], position: np.ndarray, path: str = "session.csv") -> JointLog:
    n = position.shape[0]
    return JointLog(
        stamps_ns=np.arange(n, dtype=np.int64) * 1_000_000,
        joint_names=names,
        position=position,
        velocity=None,
        effort=None,
        source=LogSource(path=path, format="csv"),
    )


def pinocchio_poses(robot: RobotModel, frame: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio's own framesForwardKinematics + oMf, one sample at a time."""
    model = robot.model
    data = model.createData()
    fid = robot.frame_id(frame)
    rotations = np.empty((len(q), 3, 3))
    translations = np.empty((len(q), 3))
    for i, qi in enumerate(q):
        pin.framesForwardKinematics(model, data, qi)
        rotations[i] = data.oMf[fid].rotation
        translations[i] = data.oMf[fid].translation
    return rotations, translations


# ------------------------------------------------------------------------------- built-in PUMA
def test_puma_flange_at_nominal_pose_matches_method_check(puma: RobotModel) -> None:
    q = puma.q_from_joint_values(QN[None, :])
    _, translation = puma.frame_poses("link6", q)
    expected = np.array([0.5963, -0.15005, -0.01435 + BASE_HEIGHT])
    # method.md quotes the flange to 4-5 digits
    np.testing.assert_allclose(translation[0], expected, atol=5e-5)
    _, flange = puma.frame_poses("flange", q)
    np.testing.assert_allclose(flange[0], translation[0], atol=1e-15)


def test_puma_link_frames_equal_dh_frames(puma: RobotModel) -> None:
    rng = np.random.default_rng(11)
    values = rng.uniform(-np.pi, np.pi, size=(50, 6))
    q = puma.q_from_joint_values(values)
    poses = {f"link{i}": puma.frame_poses(f"link{i}", q) for i in range(1, 7)}
    for k, sample in enumerate(values):
        for i, T in enumerate(dh_frames(sample), start=1):
            R, t = poses[f"link{i}"]
            np.testing.assert_allclose(R[k], T[:3, :3], atol=1e-12)
            np.testing.assert_allclose(t[k], T[:3, 3], atol=1e-12)


def test_puma_link3_axes_forearm_along_z_joint23_axis_along_y(puma: RobotModel) -> None:
    q = puma.q_from_joint_values(QN[None, :])
    R3, t3 = puma.frame_poses("link3", q)
    _, t4 = puma.frame_poses("link4", q)  # the wrist centre sits d4 along link3's z
    forearm = (t4[0] - t3[0]) / np.linalg.norm(t4[0] - t3[0])
    np.testing.assert_allclose(R3[0][:, 2], forearm, atol=1e-12)
    # joint 3 turns about z of link2; link3's y axis is that axis (alpha3 = -pi/2)
    R2, _ = puma.frame_poses("link2", q)
    np.testing.assert_allclose(np.abs(R3[0][:, 1] @ R2[0][:, 2]), 1.0, atol=1e-12)


def test_puma_names_limits_and_moving_joints(puma: RobotModel) -> None:
    assert puma.name == "puma560"
    assert puma.joint_names == tuple(f"joint{i}" for i in range(1, 7))
    for frame in ("world", "base", "link0", "flange", *(f"link{i}" for i in range(1, 7))):
        assert puma.has_frame(frame), frame
    assert puma.joints_moving("link3") == ("joint1", "joint2", "joint3")
    assert puma.joints_moving("link2") == ("joint1", "joint2")
    assert puma.joints_moving("base") == ()
    assert puma.joints_moving("flange") == puma.joint_names
    assert puma.lower_limits.shape == puma.upper_limits.shape == (6,)
    assert np.all(puma.lower_limits < puma.upper_limits)
    # Corke's nominal pose lies inside the limits
    assert np.all(puma.lower_limits <= QN)
    assert np.all(puma.upper_limits >= QN)
    world_R, world_t = puma.frame_poses("world", np.zeros((3, 6)))
    np.testing.assert_array_equal(world_R, np.broadcast_to(np.eye(3), (3, 3, 3)))
    np.testing.assert_array_equal(world_t, np.zeros((3, 3)))
    _, link0 = puma.frame_poses("link0", np.zeros((1, 6)))
    np.testing.assert_allclose(link0[0], [0.0, 0.0, BASE_HEIGHT], atol=1e-15)


def test_batch_poses_equal_pinocchio_for_every_puma_frame(puma: RobotModel) -> None:
    rng = np.random.default_rng(3)
    q = puma.q_from_joint_values(rng.uniform(-4.0, 4.0, size=(300, 6)))
    for frame in puma.frame_names():
        R, t = puma.frame_poses(frame, q)
        R_ref, t_ref = pinocchio_poses(puma, frame, q)
        np.testing.assert_allclose(R, R_ref, atol=1e-12, err_msg=frame)
        np.testing.assert_allclose(t, t_ref, atol=1e-12, err_msg=frame)


def test_batch_poses_across_block_boundaries(puma: RobotModel) -> None:
    rng = np.random.default_rng(5)
    n = 20_000  # more than two blocks of the batch composition
    q = puma.q_from_joint_values(rng.uniform(-3.0, 3.0, size=(n, 6)))
    R, t = puma.frame_poses("link6", q)
    pick = rng.choice(n, size=40, replace=False)
    R_ref, t_ref = pinocchio_poses(puma, "link6", q[pick])
    np.testing.assert_allclose(R[pick], R_ref, atol=1e-12)
    np.testing.assert_allclose(t[pick], t_ref, atol=1e-12)
    assert puma.frame_poses("link3", np.empty((0, 6)))[0].shape == (0, 3, 3)


# ----------------------------------------------------------------------- URDF with all joint kinds
def test_joint_kinds_names_limits_and_q_layout(kinds: RobotModel) -> None:
    assert kinds.joint_names == ("j_cont", "j_pris", "j_rev")  # mimic and fixed take no value
    assert kinds.nq == 4  # continuous (cos, sin) + prismatic + revolute
    np.testing.assert_array_equal(kinds.lower_limits, [-np.inf, -0.2, -1.0])
    np.testing.assert_array_equal(kinds.upper_limits, [np.inf, 0.5, 1.0])
    values = np.array([[0.3, 0.1, -0.5], [-3.0, -0.2, 0.9]])
    q = kinds.q_from_joint_values(values)
    np.testing.assert_allclose(q[:, 0], np.cos(values[:, 0]))
    np.testing.assert_allclose(q[:, 1], np.sin(values[:, 0]))
    np.testing.assert_allclose(kinds.joint_values_from_q(q), values, atol=1e-15)
    # a continuous joint's angle comes back wrapped to (-pi, pi]
    wrapped = kinds.joint_values_from_q(kinds.q_from_joint_values(np.array([[7.0, 0.0, 0.0]])))
    np.testing.assert_allclose(wrapped[0, 0], 7.0 - 2 * np.pi, atol=1e-12)
    with pytest.raises(ValueError, match="expected"):
        kinds.q_from_joint_values(np.zeros((2, 4)))


def test_batch_poses_equal_pinocchio_for_every_frame_of_all_joint_kinds(kinds: RobotModel) -> None:
    rng = np.random.default_rng(7)
    q = np.array([pin.randomConfiguration(kinds.model) for _ in range(300)])
    q[:, 2] = rng.uniform(-0.5, 0.5, size=300)  # prismatic: also outside the limits
    for frame in kinds.frame_names():
        R, t = kinds.frame_poses(frame, q)
        R_ref, t_ref = pinocchio_poses(kinds, frame, q)
        np.testing.assert_allclose(R, R_ref, atol=1e-12, err_msg=frame)
        np.testing.assert_allclose(t, t_ref, atol=1e-12, err_msg=frame)


def test_mimic_joint_follows_its_master(kinds: RobotModel, tmp_path: Path) -> None:
    # Independent check of the mimic semantics: the same URDF without mimic support, with the
    # mimic joint set by hand to multiplier * master + offset, must give the same tool pose.
    plain = pin.buildModelFromUrdf(str(tmp_path / "kinds.urdf"), mimic=False)
    data = plain.createData()
    rng = np.random.default_rng(9)
    values = np.column_stack(
        [rng.uniform(-3, 3, 50), rng.uniform(-0.2, 0.5, 50), rng.uniform(-1, 1, 50)]
    )
    R, t = kinds.frame_poses("tool", kinds.q_from_joint_values(values))
    fid = plain.getFrameId("tool")
    for k, (cont, pris, rev) in enumerate(values):
        q_plain = np.array([np.cos(cont), np.sin(cont), pris, rev, -2.0 * rev + 0.1])
        pin.framesForwardKinematics(plain, data, q_plain)
        np.testing.assert_allclose(R[k], data.oMf[fid].rotation, atol=1e-12)
        np.testing.assert_allclose(t[k], data.oMf[fid].translation, atol=1e-12)
    assert kinds.joints_moving("finger") == ("j_cont", "j_pris", "j_rev")
    assert kinds.joints_moving("slider") == ("j_cont", "j_pris")
    assert kinds.joints_moving("camera") == ()


def test_batch_poses_equal_pinocchio_for_remaining_joint_models(tmp_path: Path) -> None:
    (tmp_path / "branches.urdf").write_text(BRANCH_URDF)
    robot = load_robot("branches.urdf", tmp_path)
    shortnames = {j.shortname() for j in robot.model.joints}
    assert {"JointModelRevoluteUnboundedUnaligned", "JointModelRUBX", "JointModelPY",
            "JointModelRY", "JointModelMimic"} <= shortnames
    assert "a_mimic_slide" not in robot.joint_names
    assert robot.joints_moving("a_tip") == ("a_cont", "a_slide", "a_pitch")
    assert robot.joints_moving("b_tip") == ("b_roll", "b_twist")
    q = np.array([pin.randomConfiguration(robot.model) for _ in range(300)])
    for frame in robot.frame_names():
        R, t = robot.frame_poses(frame, q)
        R_ref, t_ref = pinocchio_poses(robot, frame, q)
        np.testing.assert_allclose(R, R_ref, atol=1e-12, err_msg=frame)
        np.testing.assert_allclose(t, t_ref, atol=1e-12, err_msg=frame)


def test_reference_path_equals_batch_path(kinds: RobotModel) -> None:
    q = np.array([pin.randomConfiguration(kinds.model) for _ in range(20)])
    for frame in ("tool", "camera", "j_rev"):
        R, t = kinds.frame_poses(frame, q)
        R_ref, t_ref = kinds.frame_poses_reference(frame, q)
        np.testing.assert_allclose(R, R_ref, atol=1e-12)
        np.testing.assert_allclose(t, t_ref, atol=1e-12)


# --------------------------------------------------------------------------------- configurations
def test_configurations_map_log_order_and_names(puma: RobotModel) -> None:
    rng = np.random.default_rng(1)
    values = rng.uniform(-1, 1, size=(10, 6))
    # log order shuffled, one extra joint, two names mapped through joint_names:
    order = [3, 0, 5, 1, 4, 2]
    renamed = {0: "shoulder", 1: "upper_arm"}
    log_names = (*(renamed.get(i, f"joint{i + 1}") for i in order), "gripper")
    position = np.column_stack([values[:, order], rng.uniform(size=10)])
    log = joint_log(log_names, position)
    q = puma.configurations(log, {"shoulder": "joint1", "upper_arm": "joint2"})
    np.testing.assert_allclose(q, puma.q_from_joint_values(values))


def test_configurations_continuous_joint_in_log_order(kinds: RobotModel) -> None:
    values = np.array([[2.5, 0.1, 0.2], [-2.5, 0.0, -0.3]])
    log = joint_log(("j_rev", "j_cont", "j_pris", "j_mimic"), values[:, [2, 0, 1, 2]])
    np.testing.assert_allclose(kinds.configurations(log), kinds.q_from_joint_values(values))


def test_configurations_missing_joint_is_named(puma: RobotModel) -> None:
    log = joint_log(tuple(f"joint{i}" for i in (1, 2, 3, 5)), np.zeros((3, 4)), "s1.bag")
    with pytest.raises(ModelError, match=r"joint4, joint6") as info:
        puma.configurations(log)
    assert info.value.path == "s1.bag"
    with pytest.raises(ModelError, match=r"joint1 \(mapped from shoulder\)"):
        puma.configurations(
            joint_log(tuple(f"joint{i}" for i in range(2, 7)), np.zeros((3, 5))),
            {"shoulder": "joint1"},
        )


def test_configurations_refuses_two_log_joints_for_one_model_joint(puma: RobotModel) -> None:
    names = ("shoulder", *(f"joint{i}" for i in range(1, 7)))
    log = joint_log(names, np.zeros((2, 7)))
    with pytest.raises(ModelError, match="both give model joint 'joint1'"):
        puma.configurations(log, {"shoulder": "joint1"})


def test_check_frame_lists_close_matches(puma: RobotModel) -> None:
    puma.check_frame("link3", "g.yaml")
    with pytest.raises(ModelError, match="close matches: link3") as info:
        puma.check_frame("lnk3", "g.yaml")
    assert info.value.path == "g.yaml"
    with pytest.raises(ModelError, match="its links are: world, base"):
        puma.check_frame("zzzzzzzz", "g.yaml")
    with pytest.raises(ModelError, match="forearm"):
        puma.frame_poses("forearm", np.zeros((1, 6)))


# ----------------------------------------------------------------------------------- load errors
def test_load_relative_urdf_against_base_dir(tmp_path: Path) -> None:
    (tmp_path / "robots").mkdir()
    (tmp_path / "robots" / "kinds.urdf").write_text(TEST_URDF)
    robot = load_robot("robots/kinds.urdf", tmp_path, package_dirs=[tmp_path])
    assert robot.name == "robots/kinds.urdf"
    assert robot.has_frame("tool") and robot.has_frame("world")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "URDF file not found"),
        ("<robot name='x'><link name='a'></robot>", "XML error"),
        ("<sdf version='1.6'/>", "root element is <sdf>"),
        ("<robot name='x'><link name='a'/></robot>", "no movable joints"),
        (
            TEST_URDF.replace('<mimic joint="j_rev"', '<mimic joint="j_cont"'),
            "pinocchio cannot load this URDF",
        ),
        (
            TEST_URDF.replace('type="prismatic"', 'type="floating"'),
            "j_pris is a FreeFlyer joint",
        ),
        (
            TEST_URDF.replace('<parent link="slider"/>', '<parent link="nowhere"/>'),
            "pinocchio cannot load this URDF",
        ),
    ],
)
def test_bad_urdf_is_a_model_error_naming_the_file(
    tmp_path: Path, content: str | None, message: str
) -> None:
    urdf = tmp_path / "bad.urdf"
    if content is not None:
        urdf.write_text(content)
    with pytest.raises(ModelError, match=message) as info:
        load_robot("bad.urdf", tmp_path)
    assert info.value.path == str(urdf)
    assert "\n" not in str(info.value)


def test_package_dir_must_be_a_folder(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="not a folder"):
        load_robot("puma560", tmp_path, package_dirs=[tmp_path / "missing"])


def test_batch_path_makes_no_per_sample_pinocchio_calls(
    puma: RobotModel, kinds: RobotModel, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The throughput of frame_poses rests on never calling pinocchio per sample.
    def refuse(*args: object) -> None:
        raise AssertionError("per-sample pinocchio call on the batch path")

    for name in ("forwardKinematics", "framesForwardKinematics", "updateFramePlacement"):
        monkeypatch.setattr(pin, name, refuse)
    q = puma.q_from_joint_values(np.zeros((5, 6)))
    assert puma.frame_poses("flange", q)[1].shape == (5, 3)
    assert kinds.frame_poses("tool", np.tile(pin.neutral(kinds.model), (5, 1)))[1].shape == (5, 3)


def test_continuous_mimic_falls_back_to_pinocchio_per_sample(tmp_path: Path) -> None:
    # pinocchio maps a continuous mimic of a continuous joint through its (cos, sin) Lie group,
    # which the batch path does not compose: such chains take the per-sample pinocchio path.
    urdf = TEST_URDF.replace(
        '<joint name="j_mimic" type="revolute">', '<joint name="j_mimic" type="continuous">'
    ).replace('<mimic joint="j_rev"', '<mimic joint="j_cont"')
    (tmp_path / "cc.urdf").write_text(urdf)
    robot = load_robot("cc.urdf", tmp_path)
    assert robot.joint_names == ("j_cont", "j_pris", "j_rev")
    assert robot.joints_moving("finger") == ("j_cont", "j_pris", "j_rev")
    q = np.array([pin.randomConfiguration(robot.model) for _ in range(30)])
    for frame in ("tool", "arm"):  # "arm" is before the mimic joint: still the batch path
        R, t = robot.frame_poses(frame, q)
        R_ref, t_ref = pinocchio_poses(robot, frame, q)
        np.testing.assert_allclose(R, R_ref, atol=1e-12)
        np.testing.assert_allclose(t, t_ref, atol=1e-12)


# ------------------------------------------------------------------------- batch frame Jacobians
def pinocchio_jacobians(robot: RobotModel, frame: str, q: np.ndarray) -> np.ndarray:
    """pin.computeFrameJacobian (LOCAL_WORLD_ALIGNED) per sample: the independent reference."""
    data = robot.model.createData()
    fid = robot.frame_id(frame)
    return np.array([pin.computeFrameJacobian(robot.model, data, qi, fid, pin.LOCAL_WORLD_ALIGNED)
                     for qi in q])


def check_jacobians(robot: RobotModel, q: np.ndarray, frames: tuple[str, ...] | None = None) -> None:
    for frame in frames or robot.frame_names():
        R, t, J = robot.frame_jacobians(frame, q)
        R_ref, t_ref = pinocchio_poses(robot, frame, q)
        np.testing.assert_allclose(R, R_ref, atol=1e-12, err_msg=frame)
        np.testing.assert_allclose(t, t_ref, atol=1e-12, err_msg=frame)
        np.testing.assert_allclose(J, pinocchio_jacobians(robot, frame, q), atol=1e-11,
                                   err_msg=frame)
        moving = robot.moving_columns(frame)  # only the joints that move the frame, in order
        np.testing.assert_array_equal(robot.frame_jacobians(frame, q, moving)[2], J[:, :, moving])
        others = [c for c in range(J.shape[2]) if c not in moving]
        np.testing.assert_array_equal(J[:, :, others], 0.0)


def test_batch_jacobians_equal_pinocchio_for_every_puma_frame(puma: RobotModel) -> None:
    rng = np.random.default_rng(11)
    check_jacobians(puma, puma.q_from_joint_values(rng.uniform(-4.0, 4.0, size=(60, 6))))


def test_batch_jacobians_equal_pinocchio_with_continuous_prismatic_and_mimic_joints(
    kinds: RobotModel, tmp_path: Path
) -> None:
    q = np.array([pin.randomConfiguration(kinds.model) for _ in range(60)])
    check_jacobians(kinds, q)
    (tmp_path / "branches.urdf").write_text(BRANCH_URDF)
    branches = load_robot("branches.urdf", tmp_path)  # a prismatic mimic, scaled and offset
    check_jacobians(branches, np.array([pin.randomConfiguration(branches.model) for _ in range(60)]))


@pytest.mark.parametrize(("urdf", "frames"), [
    ("ur_description/urdf/ur5_robot.urdf", ("forearm_link", "wrist_3_link", "tool0")),
    ("panda_description/urdf/panda.urdf", ("panda_link4", "panda_link7", "panda_leftfinger",
                                           "panda_rightfinger")),
])
def test_batch_jacobians_equal_pinocchio_on_example_robot_data(
    example_robot_data: Path, urdf: str, frames: tuple[str, ...]
) -> None:
    robot = load_robot(str(example_robot_data / urdf), example_robot_data)
    q = np.array([pin.randomConfiguration(robot.model) for _ in range(40)])
    check_jacobians(robot, q, frames)


def test_point_jacobian_is_the_derivative_of_the_point(puma: RobotModel) -> None:
    from lcest.robot import point_jacobian

    rng = np.random.default_rng(12)
    values = rng.uniform(-2.0, 2.0, size=(30, 6))
    offset = np.array([0.06, -0.045, 0.3])  # a link-3 point off the frame origin
    R, t, J = puma.frame_jacobians("link3", puma.q_from_joint_values(values))
    moving = point_jacobian(J, t, np.einsum("nab,b->na", R, offset) + t)
    step = 1e-6
    for joint in range(6):
        shifted = values.copy()
        shifted[:, joint] += step
        R_plus, t_plus = puma.frame_poses("link3", puma.q_from_joint_values(shifted))
        shifted[:, joint] -= 2 * step
        R_minus, t_minus = puma.frame_poses("link3", puma.q_from_joint_values(shifted))
        slope = (np.einsum("nab,b->na", R_plus - R_minus, offset) + t_plus - t_minus) / (2 * step)
        np.testing.assert_allclose(moving[:, :, joint], slope, atol=1e-8)

"""Joint values and joint sets (lcest/robot.py, lcest/jointlog.py, geometry angle_unit: and
fixed_joints:): degrees logs, logs that lack joints the contact does not need, joints that appear
partway through a log.  Real URDFs come from example-robot-data, loaded through lcest's loader."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from lcest.errors import ModelError
from lcest.jointlog import JointBatch, JointLog, LogSource, normalise
from lcest.robot import PLAUSIBLE_TURNS, RobotModel, load_robot

ROS2 = get_typestore(Stores.LATEST)
JOINT_STATE = "sensor_msgs/msg/JointState"
PUMA_JOINTS = tuple(f"joint{i}" for i in range(1, 7))


@pytest.fixture(scope="module")
def panda(example_robot_data: Path) -> RobotModel:
    urdf = example_robot_data / "panda_description" / "urdf" / "panda.urdf"
    return load_robot(str(urdf), urdf.parent)


@pytest.fixture(scope="module")
def ur5(example_robot_data: Path) -> RobotModel:
    urdf = example_robot_data / "ur_description" / "urdf" / "ur5_robot.urdf"
    return load_robot(str(urdf), urdf.parent)


@pytest.fixture(scope="module")
def baxter(example_robot_data: Path) -> RobotModel:
    urdf = example_robot_data / "baxter_description" / "urdf" / "baxter.urdf"
    return load_robot(str(urdf), urdf.parent)


def joint_log(names: tuple[str, ...], position: np.ndarray, path: str = "arm.csv") -> JointLog:
    n = position.shape[0]
    return JointLog(
        stamps_ns=np.arange(n, dtype=np.int64) * 10_000_000, joint_names=names,
        position=np.asarray(position, dtype=np.float64), velocity=None, effort=None,
        source=LogSource(path=path, format="csv"),
    )


def random_values(robot: RobotModel, names: tuple[str, ...], n: int, seed: int) -> np.ndarray:
    """Values inside the limits of joints ``names`` (continuous joints: within +-pi)."""
    rng = np.random.default_rng(seed)
    index = [robot.joint_names.index(name) for name in names]
    low = np.maximum(robot.lower_limits[index], -np.pi)
    high = np.minimum(robot.upper_limits[index], np.pi)
    return low + (high - low) * rng.random((n, len(names)))


def reference_pose(robot: RobotModel, frame: str, values: dict[str, np.ndarray], n: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio's own pose of ``frame`` with every model joint set (absent: 0)."""
    full = np.zeros((n, len(robot.joint_names)))
    for name, column in values.items():
        full[:, robot.joint_names.index(name)] = column
    return robot.frame_poses_reference(frame, robot.q_from_joint_values(full))


# ---------------------------------------------------------------------------------- joint sets
def test_panda_log_without_finger_joints(panda: RobotModel) -> None:
    arm = tuple(f"panda_joint{i}" for i in range(1, 8))
    assert set(panda.joint_names) == {*arm, "panda_finger_joint1"}  # finger 2 mimics 1
    values = random_values(panda, arm, 40, seed=1)
    log = joint_log(arm, values)
    q = panda.configurations(log, frames=["panda_link7"])
    rotations, translations = panda.frame_poses("panda_link7", q)
    ref_r, ref_t = reference_pose(panda, "panda_link7", dict(zip(arm, values.T)), 40)
    np.testing.assert_allclose(rotations, ref_r, atol=1e-12)
    np.testing.assert_allclose(translations, ref_t, atol=1e-12)
    # a finger link is moved by its finger joint: the log must carry it for a finger contact
    with pytest.raises(ModelError, match=r"arm.csv: .*lacks model joint\(s\) panda_finger_joint1"
                       r" of robot .*, which move panda_leftfinger"):
        panda.configurations(log, frames=["panda_leftfinger"])
    # a finger held where fixed_joints: says: its link is where pinocchio puts it there
    q = panda.configurations(log, fixed={"panda_finger_joint1": 0.03}, frames=["panda_link7"])
    _, finger_t = panda.frame_poses("panda_leftfinger", q)
    _, ref_finger = reference_pose(
        panda, "panda_leftfinger", {**dict(zip(arm, values.T)),
                                   "panda_finger_joint1": np.full(40, 0.03)}, 40)
    np.testing.assert_allclose(finger_t, ref_finger, atol=1e-12)
    held_zero = panda.frame_poses("panda_leftfinger", panda.configurations(log, frames=[
        "panda_link7"]))[1]
    # 3 cm of finger travel moves the finger link 3 cm: the held value is used, not ignored
    np.testing.assert_allclose(np.linalg.norm(finger_t - held_zero, axis=1), 0.03, atol=1e-12)


def test_a_needed_joint_that_is_missing_is_still_an_error(ur5: RobotModel, panda: RobotModel) -> None:
    names = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint")
    log = joint_log(names, random_values(ur5, names, 10, seed=2))
    ur5.configurations(log, frames=["forearm_link"])  # the wrist does not move the forearm
    with pytest.raises(ModelError, match=r"lacks model joint\(s\) wrist_1_joint, wrist_2_joint, "
                       r"wrist_3_joint of robot .*, which move wrist_3_link"):
        ur5.configurations(log, frames=["wrist_3_link"])
    arm = tuple(f"panda_joint{i}" for i in range(1, 8) if i != 4)
    with pytest.raises(ModelError, match=r"lacks model joint\(s\) panda_joint4 "):
        panda.configurations(joint_log(arm, random_values(panda, arm, 5, 3)),
                             frames=["panda_link7"])
    with pytest.raises(ModelError, match=r"lacks model joint\(s\) wrist_1_joint"):
        ur5.configurations(log)  # no frames given: every joint is needed, as before


def test_baxter_log_with_one_arm(baxter: RobotModel) -> None:
    left = baxter.joints_moving("left_wrist")
    assert left and all(name.startswith("left_") for name in left)
    values = random_values(baxter, left, 30, seed=4)
    q = baxter.configurations(joint_log(left, values), frames=["left_wrist"])
    rotations, translations = baxter.frame_poses("left_wrist", q)
    ref_r, ref_t = reference_pose(baxter, "left_wrist", dict(zip(left, values.T)), 30)
    np.testing.assert_allclose(rotations, ref_r, atol=1e-12)
    np.testing.assert_allclose(translations, ref_t, atol=1e-12)


def test_puma_link3_log_without_joints_4_to_6_estimates_as_the_full_log(
    simulate_session: Any, forearm_edge_sweep: dict[str, Any], run_cli: Any, tmp_path: Path
) -> None:
    import json

    import yaml

    session = simulate_session(yaml.safe_dump(forearm_edge_sweep), "full.csv", samples=300,
                               seed=5)
    full = np.loadtxt(session.log, delimiter=",", skiprows=1)
    header = session.log.read_text().splitlines()[0].split(",")
    keep = [0] + [header.index(j) for j in ("joint1", "joint2", "joint3")]
    short = tmp_path / "j123.csv"
    np.savetxt(short, full[:, keep], delimiter=",", comments="", fmt="%.17g",
               header=",".join(header[i] for i in keep))
    results = []
    for log in (session.log, short):
        result = run_cli("estimate", log, "--geometry", session.geometry_file, "--json")
        assert result.exit_code == 0, result
        results.append(json.loads(result.stdout)["results"][0]["contacts"][0])
    # joints 4-6 do not move link 3: the estimate is the same to rounding, and near the truth
    np.testing.assert_allclose(results[1]["position"], results[0]["position"], atol=1e-12)
    truth = session.simulated.environment.point
    error = np.abs(np.asarray(results[1]["position"]) - truth)
    assert np.all(error < 5 * np.asarray(results[0]["std"])), (error, results[0]["std"])


# ------------------------------------------------------------------------------------ degrees
def test_degrees_log_is_refused_and_read_with_angle_unit_deg(
    simulate_session: Any, forearm_edge_sweep: dict[str, Any], run_cli: Any, tmp_path: Path
) -> None:
    import json

    import yaml

    session = simulate_session(yaml.safe_dump(forearm_edge_sweep), "rad.csv", samples=300, seed=6)
    data = np.loadtxt(session.log, delimiter=",", skiprows=1)
    header = session.log.read_text().splitlines()[0]
    degrees = data.copy()
    degrees[:, 1:] = np.rad2deg(degrees[:, 1:])
    deg_log = tmp_path / "deg.csv"
    np.savetxt(deg_log, degrees, delimiter=",", comments="", fmt="%.17g", header=header)
    geo = ["--geometry", session.geometry_file]

    refused = run_cli("estimate", deg_log, *geo)
    assert refused.exit_code == 1 and refused.stdout == ""
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1, refused
    assert lines[0].startswith(f"lcest: error: {deg_log}: joint joint")
    assert "not an angle in radians" in lines[0] and "--angle-unit deg" in lines[0]

    rad = json.loads(run_cli("estimate", session.log, *geo, "--json").stdout)
    deg = run_cli("estimate", deg_log, *geo, "--json", "--angle-unit", "deg")
    assert deg.exit_code == 0, deg
    np.testing.assert_allclose(json.loads(deg.stdout)["results"][0]["contacts"][0]["position"],
                               rad["results"][0]["contacts"][0]["position"], atol=1e-9)

    # angle_unit: in the geometry file does the same; --angle-unit rad overrides it
    geo_deg = tmp_path / "geo_deg.yaml"
    geo_deg.write_text(session.geometry_file.read_text() + "angle_unit: deg\n")
    by_file = run_cli("estimate", deg_log, "--geometry", geo_deg, "--json")
    assert by_file.exit_code == 0, by_file
    np.testing.assert_allclose(
        json.loads(by_file.stdout)["results"][0]["contacts"][0]["position"],
        rad["results"][0]["contacts"][0]["position"], atol=1e-9)
    overridden = run_cli("estimate", deg_log, "--geometry", geo_deg, "--angle-unit", "rad")
    assert overridden.exit_code == 1 and "--angle-unit deg" in overridden.stderr

    # every command that reads logs with a model refuses it the same way, in one line
    out = tmp_path / "out"
    for args in (
        ("estimate", deg_log, *geo, "--follow", "--timeout", "0.2"),
        ("calibrate", deg_log, *geo, "-o", out.with_suffix(".yaml")),
        ("plot", deg_log, *geo, "--kind", "sensing", "-o", out.with_suffix(".png")),
    ):
        result = run_cli(*args)
        assert result.exit_code == 1, (args, result)
        assert len(result.stderr.strip().splitlines()) == 1, (args, result)
        assert "--angle-unit deg" in result.stderr, (args, result)
        assert not list(tmp_path.glob("out*")), args
    # and accepts it with --angle-unit deg
    follow = run_cli("estimate", deg_log, *geo, "--follow", "--timeout", "0.2", "--angle-unit", "deg")
    assert follow.exit_code == 0, follow
    last = json.loads(follow.stdout.splitlines()[-1])
    np.testing.assert_allclose(last["contacts"][0]["position"],
                               rad["results"][0]["contacts"][0]["position"], atol=1e-6)
    converted = run_cli("convert", deg_log, "-o", "-", "--angle-unit", "deg")
    assert converted.exit_code == 0, converted
    back = np.loadtxt(converted.stdout.splitlines()[1:], delimiter=",")
    np.testing.assert_allclose(back[:, 1:], data[:, 1:], rtol=1e-12, atol=1e-15)
    info = run_cli("info", deg_log, "--angle-unit", "deg")
    assert info.exit_code == 0, info


def test_plausible_range_rules(ur5: RobotModel, tmp_path: Path) -> None:
    names = ur5.joint_names
    values = random_values(ur5, names, 100, seed=7)
    ur5.configurations(joint_log(names, values))  # radians within the limits pass
    # the elbow in degrees (read as radians): far beyond its +-pi in most samples
    bad = values.copy()
    bad[:, 2] = np.linspace(20.0, 57.0, 100)
    with pytest.raises(ModelError, match=r"^arm.csv: joint elbow_joint reaches 57 rad, far outside "
                       r"its limits \[-3.14, 3.14\] rad in 100% of the samples: not an angle in "
                       r"radians; if the log is in degrees, read it with angle_unit=\"deg\" \(or "
                       r"angle_unit: deg in the geometry file\)$"):
        ur5.configurations(joint_log(names, bad))
    # a few spikes (the real PlotJuggler export has one of 10 rad) are outliers, not a unit
    spiky = values.copy()
    spiky[[3, 50, 90], 2] = 10.0
    ur5.configurations(joint_log(names, spiky))
    spiky[:6, 2] = 10.0  # 6 % of the samples: refused
    with pytest.raises(ModelError, match=r"joint elbow_joint reaches 10 rad, .* in 8% of"):
        ur5.configurations(joint_log(names, spiky))
    # a continuous joint has no limit: only the few-turns rule applies
    urdf = tmp_path / "wheel.urdf"
    urdf.write_text("""<?xml version="1.0"?><robot name="wheel"><link name="base"/>
      <link name="rim"/><link name="arm"/>
      <joint name="spin" type="continuous"><parent link="base"/><child link="rim"/>
        <axis xyz="0 0 1"/></joint>
      <joint name="lift" type="revolute"><parent link="rim"/><child link="arm"/>
        <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
      </robot>""")
    wheel = load_robot(str(urdf), tmp_path)
    wheel.configurations(joint_log(("spin", "lift"), np.array([[15.0, 0.5], [-15.0, 1.2]])))
    assert 15.0 < PLAUSIBLE_TURNS * 2 * np.pi < 25.0
    with pytest.raises(ModelError, match=r"joint spin reaches 25 rad \(3\.98 turns; more than 3 "
                       r"turns in 100% of the samples\): not an angle"):
        wheel.configurations(joint_log(("spin", "lift"), np.array([[25.0, 0.5]])))
    # a limited joint: far (more than 90 deg) beyond its limit is refused, slightly beyond not
    wheel.configurations(joint_log(("spin", "lift"), np.array([[0.0, 1.0 + np.pi / 2 - 0.01]])))
    with pytest.raises(ModelError, match=r"joint lift reaches 2\.6 rad, far outside its limits "
                       r"\[-1, 1\] rad in 100% of the samples"):
        wheel.configurations(joint_log(("spin", "lift"), np.array([[0.0, 2.6]])))


def test_prismatic_joints_are_never_converted(stage_urdf: str, tmp_path: Path, run_cli: Any) -> None:
    (tmp_path / "stage.urdf").write_text(stage_urdf)
    stage = load_robot("stage.urdf", tmp_path)
    from lcest.formats.base import ReadOptions

    read = stage.read_options(ReadOptions(angle_unit="deg"), {"X": "x"}, ["tool"])
    assert read.linear_joints == frozenset({"X", "y", "z"})
    assert read.required_joints == frozenset({"X", "y", "z", "rz", "ry", "rx"})
    batch = JointBatch(
        names=("X", "y", "z", "rz", "ry", "rx"), header_ns=np.array([1, 2], dtype=np.int64),
        log_ns=np.array([1, 2], dtype=np.int64),
        position=np.array([[0.5, -0.25, 0.125, 90.0, -45.0, 30.0],
                           [0.1, 0.2, 0.3, 180.0, 0.0, -60.0]]),
        velocity=np.array([[0.01, 0.02, 0.03, 9.0, 18.0, 36.0]] * 2),
    )
    out = normalise([batch], LogSource("stage.csv", "csv"), angle_unit=read.angle_unit,
                    linear_joints=read.linear_joints)
    np.testing.assert_array_equal(out.position[:, :3], batch.position[:, :3])
    np.testing.assert_allclose(out.position[:, 3:], np.deg2rad(batch.position[:, 3:]))
    assert out.velocity is not None
    np.testing.assert_array_equal(out.velocity[:, :3], batch.velocity[:, :3])  # type: ignore[index]
    np.testing.assert_allclose(out.velocity[:, 3:], np.deg2rad(batch.velocity[:, 3:]))  # type: ignore[index]
    # a prismatic joint at 2.5 m is not taken for degrees (its values are never angles)
    stage.configurations(joint_log(("x", "y", "z", "rz", "ry", "rx"),
                                   np.array([[2.5, -30.0, 0.0, 0.1, 0.2, 0.3]])))


def test_geometry_keys_angle_unit_and_fixed_joints(stage_urdf: str, tmp_path: Path) -> None:
    from lcest.errors import GeometryError
    from lcest.geometry import geometry_to_yaml, load_geometry

    (tmp_path / "stage.urdf").write_text(stage_urdf)
    base = """lcest: 1
robot: stage.urdf
contacts:
  - {name: tip, link: pitch, shape: {type: point, point: [0, 0, 0.1]}, environment: plane}
"""
    path = tmp_path / "g.yaml"
    path.write_text(base + "angle_unit: deg\nfixed_joints: {rx: 90, z: 0.25}\n")
    geometry = load_geometry(path)
    assert geometry.angle_unit == "deg"
    # rx is revolute: from degrees; z is prismatic: metres whatever the angle unit
    assert geometry.fixed_joint_values() == pytest.approx({"rx": np.pi / 2, "z": 0.25})
    again = tmp_path / "again.yaml"
    again.write_text(geometry_to_yaml(geometry, again))
    assert load_geometry(again) == geometry
    assert load_geometry(again).fixed_joints == {"rx": 90.0, "z": 0.25}
    # the log lacks rx (it does not move `pitch`): held at 90 deg
    log = joint_log(("x", "y", "z", "rz", "ry"), np.zeros((2, 5)))
    q = geometry.configurations(log)
    np.testing.assert_allclose(q[:, geometry.require_robot().joint_names.index("rx")], np.pi / 2)
    for text, message in (
        ("angle_unit: degrees\n", r"g.yaml: angle_unit: expected rad or deg, got 'degrees'"),
        ("fixed_joints: {r_x: 1}\n", r"g.yaml: fixed_joints.r_x: not a joint of robot stage.urdf "
         r"that takes a log value; close matches: rx"),
        ("fixed_joints: {rx: high}\n", r"g.yaml: fixed_joints.rx: "),
        ("fixed_joints: [rx]\n", r"g.yaml: fixed_joints: expected a mapping"),
    ):
        path.write_text(base + text)
        with pytest.raises(GeometryError, match=message):
            load_geometry(path)


# ------------------------------------------------------------------------- joints appearing late
def write_growing_bag(path: Path, stamps: np.ndarray, position: np.ndarray,
                      late: tuple[str, ...]) -> None:
    """A ROS 2 bag (rosbags writer) of PUMA joint ``position`` (n, 6) whose first half carries
    joints 1-3, the rest 1-3 + ``late`` (a wrist driver started after the arm driver)."""
    n = len(stamps)
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.SQLITE3)
    with writer:
        connection = writer.add_connection("/joint_states", JOINT_STATE, typestore=ROS2)
        for i, stamp in enumerate(stamps):
            names = PUMA_JOINTS[:3] + (late if i >= n // 2 else ())
            columns = [PUMA_JOINTS.index(name) for name in names]
            t = ROS2.types["builtin_interfaces/msg/Time"](int(stamp // 10**9), int(stamp % 10**9))
            header = ROS2.types["std_msgs/msg/Header"](t, "base")
            message = ROS2.types[JOINT_STATE](header, list(names), position[i, columns],
                                              np.zeros(0), np.zeros(0))
            writer.write(connection, int(stamp), bytes(ROS2.serialize_cdr(message, JOINT_STATE)))


def test_joint_appearing_mid_log_keeps_the_samples_the_contact_needs(
    tmp_path: Path, run_cli: Any, simulate_session: Any, forearm_edge_sweep: dict[str, Any]
) -> None:
    import json

    import yaml
    from lcest.formats import read_log
    from lcest.formats.base import ReadOptions

    session = simulate_session(yaml.safe_dump(forearm_edge_sweep), "sweep.csv", samples=200,
                               seed=8)
    simulated = session.simulated
    assert simulated.joint_names == PUMA_JOINTS and len(simulated.stamps_ns) == 200
    stamps = simulated.stamps_ns - simulated.stamps_ns[0] + 1_700_000_000 * 10**9
    position = simulated.position
    bag = tmp_path / "growing"
    write_growing_bag(bag, stamps, position, PUMA_JOINTS[3:])
    # nothing said about which joints are needed: all are, the first half is dropped, loudly
    whole = read_log(bag)
    assert len(whole) == 100 and whole.joint_names == PUMA_JOINTS
    assert ("dropped 100 samples that lack joint4, joint5, joint6, from 0.000 s to 0.990 s after "
            "the first message") in whole.warnings
    # the forearm (link 3) needs joints 1-3 only: every sample is kept, the late joints left out
    kept = read_log(bag, ReadOptions(required_joints=frozenset(PUMA_JOINTS[:3])))
    assert len(kept) == 200 and kept.joint_names == PUMA_JOINTS[:3]
    np.testing.assert_allclose(kept.position, position[:, :3], atol=1e-12)
    assert ("left out joint joint4: logged only from 1.000 s to 1.990 s after the first message, "
            "and not needed here") in kept.warnings

    geometry = session.geometry_file
    result = run_cli("estimate", bag, "--geometry", geometry, "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)["results"][0]
    assert document["samples_used"] == 200
    # the same estimate as from the complete CSV log of the session
    full = json.loads(run_cli("estimate", session.log, "--geometry", geometry, "--json").stdout)
    np.testing.assert_allclose(document["contacts"][0]["position"],
                               full["results"][0]["contacts"][0]["position"], atol=1e-9)
    # a contact on link 6 needs the wrist: the first half is dropped and the warning says so
    probe = tmp_path / "probe.yaml"
    probe.write_text(geometry.read_text().replace("link: link3", "link: link6"))
    result = run_cli("estimate", bag, "--geometry", probe, "--json")  # (no contact there: exit 3)
    document = json.loads(result.stdout)["results"][0]
    assert document["samples_used"] == 100
    assert any("dropped 100 samples that lack joint4, joint5, joint6" in w
               for w in document["warnings"])
    info = run_cli("info", bag)
    assert info.exit_code == 0, info
    assert "warning      dropped 100 samples that lack joint4, joint5, joint6" in info.stdout
    # convert --joints needs only the joints it writes
    out = tmp_path / "arm.csv"
    converted = run_cli("convert", bag, "-o", out, "--joints", "joint1,joint2")
    assert converted.exit_code == 0, converted
    assert len(out.read_text().splitlines()) == 201
    assert "left out joint joint3" not in converted.stderr  # joint3 covers the whole log
    assert "left out joint joint4" in converted.stderr


def test_name_order_changing_between_messages_is_not_out_of_order(tmp_path: Path) -> None:
    from lcest.formats import read_log

    rng = np.random.default_rng(9)
    n = 60
    position = rng.normal(size=(n, 3))
    stamps = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 10_000_000
    bag = tmp_path / "shuffled"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connection = writer.add_connection("/joint_states", JOINT_STATE, typestore=ROS2)
        for i, stamp in enumerate(stamps):
            order = rng.permutation(3)
            names = [("a", "b", "c")[k] for k in order]
            t = ROS2.types["builtin_interfaces/msg/Time"](int(stamp // 10**9), int(stamp % 10**9))
            header = ROS2.types["std_msgs/msg/Header"](t, "base")
            message = ROS2.types[JOINT_STATE](header, names, position[i, order], np.zeros(0),
                                              np.zeros(0))
            writer.write(connection, int(stamp), bytes(ROS2.serialize_cdr(message, JOINT_STATE)))
    log = read_log(bag)
    assert log.counts.out_of_order == 0 and not any("out-of-order" in w for w in log.warnings)
    np.testing.assert_array_equal(log.stamps_ns, stamps)
    columns = [log.joint_names.index(name) for name in ("a", "b", "c")]
    np.testing.assert_array_equal(log.position[:, columns], position)
    from lcest.formats import iter_log_chunks

    chunks = list(iter_log_chunks(bag, chunk_messages=16))  # estimate's streaming read
    assert len(chunks) == 4 and not chunks[-1].warnings
    assert chunks[-1].counts.out_of_order == 0 and chunks[-1].counts.stale_across_chunks == 0
    np.testing.assert_array_equal(np.concatenate([c.stamps_ns for c in chunks]), stamps)
    # a sample that really arrives late is still counted (and sorted)
    late = normalise(
        [JointBatch(("a", "b"), np.array([10, 30], dtype=np.int64), np.array([1, 2]),
                    np.zeros((2, 2))),
         JointBatch(("b", "a"), np.array([20, 25], dtype=np.int64), np.array([3, 4]),
                    np.ones((2, 2)))],
        LogSource("x.csv", "csv"))
    assert late.counts.out_of_order == 1
    np.testing.assert_array_equal(late.stamps_ns, [10, 20, 25, 30])


def test_pinocchio_agrees_that_fingers_do_not_move_link7(panda: RobotModel) -> None:
    """The requirement comes from pinocchio's supports: cross-check with its own Jacobian."""
    model = panda.model
    data = model.createData()
    q = pin.neutral(model)
    frame = model.getFrameId("panda_link7")
    jacobian = pin.computeFrameJacobian(model, data, q, frame)
    moving = set(panda.joints_moving("panda_link7"))
    for name in panda.joint_names:
        column = model.joints[model.getJointId(name)].idx_v
        assert (np.abs(jacobian[:, column]).max() > 1e-9) == (name in moving), name


def test_panda_estimate_from_a_log_without_fingers_and_wrist(tmp_path: Path, run_cli: Any,
                                                             example_robot_data: Path) -> None:
    """End to end on the real Panda URDF: a log carrying joints 1-5 only estimates a contact on
    link 5 (fingers and joints 6-7 held at 0), near the simulated truth."""
    import csv
    import json

    urdf = example_robot_data / "panda_description" / "urdf" / "panda.urdf"
    geometry = tmp_path / "panda.yaml"
    geometry.write_text(f"""lcest: 1
robot: {urdf}
contacts:
  - name: forearm_edge
    link: panda_link5
    shape: {{type: edge, point: [0.0, 0.05, 0.0], direction: [0, 0, 1]}}
    environment: point
""")
    (tmp_path / "truth.yaml").write_text("""lcest: 1
sessions:
  - contact: forearm_edge
    environment: {touch: {along: -0.1}}
    motion:
      start: {panda_joint1: 0.1, panda_joint2: 0.3, panda_joint3: 0.0, panda_joint4: -1.8}
      sweep: {panda_joint4: [-0.3, 0.3]}
      solve: [panda_joint2]
""")
    full = tmp_path / "panda.csv"
    made = run_cli("simulate", "--geometry", geometry, "--truth", tmp_path / "truth.yaml",
                   "-o", full, "--samples", 300, "--seed", 3)
    assert made.exit_code == 0, made
    rows = list(csv.reader(full.open()))
    keep = [i for i, name in enumerate(rows[0])
            if "finger" not in name and name not in ("panda_joint6", "panda_joint7")]
    assert [rows[0][i] for i in keep] == ["time", *(f"panda_joint{j}" for j in range(1, 6))]
    short = tmp_path / "arm5.csv"
    with short.open("w", newline="") as handle:
        csv.writer(handle).writerows([[row[i] for i in keep] for row in rows])
    # the touch point is derived by simulate: read it back from its summary line
    summary = made.stdout + made.stderr
    point = np.array([float(v) for v in summary.split("against point [")[1].split("]")[0]
                      .split(",")])
    result = run_cli("estimate", short, "--geometry", geometry, "--json")
    assert result.exit_code == 0, result
    contact = json.loads(result.stdout)["results"][0]["contacts"][0]
    error = np.abs(np.asarray(contact["position"]) - point)
    assert np.all(error < 5 * np.asarray(contact["std"])), (error, contact["std"])
    # a log without joint 4, which moves link 5, is refused naming it
    no4 = tmp_path / "no4.csv"
    with no4.open("w", newline="") as handle:
        csv.writer(handle).writerows([[row[i] for i in keep if rows[0][i] != "panda_joint4"]
                                      for row in rows])
    refused = run_cli("estimate", no4, "--geometry", geometry)
    assert refused.exit_code == 1
    lines = refused.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"lcest: error: {no4}: the log lacks model "
                                                   "joint(s) panda_joint4 of robot"), refused

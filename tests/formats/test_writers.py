"""Log writers: bulk serialisation equals the dependencies' serialisers; every format reads back."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from lcest.formats import writers
from lcest.formats.writers import format_for_path, serialized_messages, write_log
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from lcest.errors import OutputError

NAMES = ("joint1", "joint2", "joint3", "gripper_finger_joint")
JS = "sensor_msgs/msg/JointState"


def _log(n: int = 50, seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    # Irregular stamps crossing second boundaries, so both sec and nanosec fields vary.
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(1, 40_000_000, n))
    position = rng.normal(size=(n, len(NAMES)))
    return stamps, position, rng.normal(size=(n, len(NAMES))), rng.normal(size=(n, len(NAMES)))


def _reference(store_name: Stores, encoding: str, stamps, position, velocity, effort):
    store = get_typestore(store_name)
    types = store.types
    out = []
    for i, stamp in enumerate(stamps.tolist()):
        time = types["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
        header_args = {"seq": i} if encoding == "ros1" else {}
        header = types["std_msgs/msg/Header"](stamp=time, frame_id="", **header_args)
        empty = np.zeros(0)
        message = types[JS](
            header=header,
            name=list(NAMES),
            position=position[i],
            velocity=empty if velocity is None else velocity[i],
            effort=empty if effort is None else effort[i],
        )
        blob = (store.serialize_ros1 if encoding == "ros1" else store.serialize_cdr)(message, JS)
        out.append(bytes(blob))
    return out


@pytest.mark.parametrize("encoding", ["cdr", "ros1"])
@pytest.mark.parametrize("with_velocity,with_effort", [(False, False), (True, False), (True, True),
                                                       (False, True)])
def test_bulk_serialisation_is_byte_identical(encoding, with_velocity, with_effort):
    stamps, position, velocity, effort = _log()
    velocity = velocity if with_velocity else None
    effort = effort if with_effort else None
    arrays = {"position": position, "velocity": velocity, "effort": effort}
    rows = np.concatenate(list(serialized_messages(stamps, NAMES, arrays, encoding)))  # type: ignore[arg-type]
    store = Stores.ROS1_NOETIC if encoding == "ros1" else Stores.ROS2_HUMBLE
    expected = _reference(store, encoding, stamps, position, velocity, effort)
    assert [row.tobytes() for row in rows] == expected


def test_bulk_serialisation_spans_blocks(monkeypatch):
    monkeypatch.setattr(writers, "_BLOCK", 7)
    stamps, position, _, _ = _log(n=30)
    arrays = {"position": position, "velocity": None, "effort": None}
    blocks = list(serialized_messages(stamps, NAMES, arrays, "ros1"))  # type: ignore[arg-type]
    assert [b.shape[0] for b in blocks] == [7, 7, 7, 7, 2]
    expected = _reference(Stores.ROS1_NOETIC, "ros1", stamps, position, None, None)
    assert [row.tobytes() for row in np.concatenate(blocks)] == expected


def test_mcap_payload_matches_mcap_ros2_encoder():
    from mcap_ros2._dynamic import serialize_dynamic

    stamps, position, velocity, _ = _log(n=5)
    store = get_typestore(Stores.ROS2_HUMBLE)
    msgdef, _ = store.generate_msgdef(JS, ros_version=2)
    encode = serialize_dynamic(JS, msgdef)[JS]
    arrays = {"position": position, "velocity": velocity, "effort": None}
    rows = next(serialized_messages(stamps, NAMES, arrays, "cdr"))  # type: ignore[arg-type]
    for i, stamp in enumerate(stamps.tolist()):
        message = {
            "header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": ""},
            "name": list(NAMES),
            "position": position[i].tolist(),
            "velocity": velocity[i].tolist(),
            "effort": [],
        }
        assert encode(message) == rows[i].tobytes()


def _read_with_rosbags(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str], str]:
    with AnyReader([path]) as reader:
        connections = reader.connections
        assert len(connections) == 1
        stamps, log_times, positions = [], [], []
        for connection, log_time, raw in reader.messages(connections=connections):
            message = reader.deserialize(raw, connection.msgtype)
            stamps.append(message.header.stamp.sec * 10**9 + message.header.stamp.nanosec)
            log_times.append(log_time)
            positions.append(message.position)
            names = list(message.name)
        return (np.array(stamps), np.array(log_times), np.array(positions), names,
                connections[0].topic)


@pytest.mark.parametrize(
    "name,fmt,storage",
    [("log.bag", "bag", "mcap"), ("bag_mcap", "ros2", "mcap"), ("bag_sqlite", "ros2", "sqlite3")],
)
def test_bags_read_back_with_rosbags(tmp_path, name, fmt, storage):
    stamps, position, velocity, _ = _log()
    out = write_log(tmp_path / name, stamps, NAMES, position, velocity, format=fmt,
                    topic="/arm/joint_states", ros2_storage=storage)
    got_stamps, log_times, got_position, names, topic = _read_with_rosbags(out)
    np.testing.assert_array_equal(got_stamps, stamps)
    np.testing.assert_array_equal(log_times, stamps)
    np.testing.assert_array_equal(got_position, position)
    assert names == list(NAMES)
    assert topic == "/arm/joint_states"
    if fmt == "ros2":
        assert (out / "metadata.yaml").is_file()
        suffix = ".mcap" if storage == "mcap" else ".db3"
        assert [p.suffix for p in out.iterdir() if p.name != "metadata.yaml"] == [suffix]
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # no temporary left over


def test_bare_mcap_reads_back_with_mcap_ros2(tmp_path):
    from mcap_ros2.reader import read_ros2_messages

    stamps, position, _, effort = _log()
    out = write_log(tmp_path / "log.mcap", stamps, NAMES, position, effort=effort, format="mcap")
    messages = list(read_ros2_messages(str(out)))
    assert [m.channel.topic for m in messages] == ["/joint_states"] * len(stamps)
    assert messages[0].schema.name == JS and messages[0].channel.message_encoding == "cdr"
    np.testing.assert_array_equal([m.log_time_ns for m in messages], stamps)
    header = [m.ros_msg.header.stamp for m in messages]
    np.testing.assert_array_equal([h.sec * 10**9 + h.nanosec for h in header], stamps)
    np.testing.assert_array_equal([m.ros_msg.position for m in messages], position)
    np.testing.assert_array_equal([m.ros_msg.effort for m in messages], effort)
    assert all(len(m.ros_msg.velocity) == 0 for m in messages)


def test_csv_is_wide_and_exact(tmp_path):
    stamps, position, _, _ = _log(n=20)
    out = write_log(tmp_path / "log.csv", stamps, NAMES, position, format="csv")
    lines = out.read_text().splitlines()
    assert lines[0] == "time," + ",".join(NAMES)
    assert len(lines) == 21
    seconds, fraction = lines[1].split(",")[0].split(".")
    assert int(seconds) * 10**9 + int(fraction) == stamps[0]
    values = np.array([[float(x) for x in line.split(",")[1:]] for line in lines[1:]])
    np.testing.assert_array_equal(values, position)


@pytest.mark.parametrize(
    "name,fmt,storage",
    [
        ("log.csv", "csv", "mcap"),
        ("log.bag", "bag", "mcap"),
        ("bag_mcap", "ros2", "mcap"),
        ("bag_sqlite", "ros2", "sqlite3"),
        ("log.mcap", "mcap", "mcap"),
    ],
)
def test_every_format_reads_back_through_lcest(tmp_path, name, fmt, storage):
    from lcest.formats import read_log

    stamps, position, velocity, _ = _log()
    out = write_log(tmp_path / name, stamps, NAMES, position, velocity, format=fmt,
                    ros2_storage=storage)
    joint_log = read_log(out)
    assert joint_log.joint_names == NAMES
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, position)
    if fmt == "csv":
        assert joint_log.velocity is None
    else:
        np.testing.assert_array_equal(joint_log.velocity, velocity)
        assert joint_log.time_source == "header"


def test_format_from_suffix(tmp_path):
    assert format_for_path("a.csv") == "csv"
    assert format_for_path("a.BAG") == "bag"
    assert format_for_path("a.mcap") == "mcap"
    assert format_for_path("session_bag") == "ros2"
    assert format_for_path("a.txt", "csv") == "csv"
    with pytest.raises(OutputError, match=r"suffix '\.txt'"):
        format_for_path("a.txt")
    with pytest.raises(OutputError, match="unknown log format 'rosbag'"):
        format_for_path("a.bag", "rosbag")


@pytest.mark.parametrize("name,fmt", [("a.bag", "bag"), ("a.mcap", "mcap"), ("a_bag", "ros2"),
                                      ("a.csv", "csv")])
def test_failed_write_leaves_nothing(tmp_path, monkeypatch, name, fmt):
    def explode(*_args, **_kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(writers, "_write_all", explode)
    monkeypatch.setattr("lcest.csvout.write_rows", explode)
    stamps, position, _, _ = _log()
    with pytest.raises((OutputError, RuntimeError)):
        write_log(tmp_path / name, stamps, NAMES, position, format=fmt)
    assert list(tmp_path.iterdir()) == []


def test_bad_inputs_are_output_errors(tmp_path):
    stamps, position, _, _ = _log()
    with pytest.raises(OutputError, match="does not exist"):
        write_log(tmp_path / "missing" / "a.bag", stamps, NAMES, position, format="bag")
    with pytest.raises(OutputError, match=r"position has shape \(50, 3\)"):
        write_log(tmp_path / "a.bag", stamps, NAMES, position[:, :3], format="bag")
    with pytest.raises(OutputError, match="no samples"):
        write_log(tmp_path / "a.bag", stamps[:0], NAMES, position[:0], format="bag")
    (tmp_path / "existing").mkdir()
    with pytest.raises(OutputError, match="already exists"):
        write_log(tmp_path / "existing", stamps, NAMES, position, format="ros2")
    with pytest.raises(OutputError, match="is a directory"):
        write_log(tmp_path / "existing", stamps, NAMES, position, format="mcap")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing"]

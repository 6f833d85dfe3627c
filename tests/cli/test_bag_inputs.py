"""``lcest info`` and ``lcest convert`` on ROS 1 and ROS 2 bags: real, generated and damaged."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats import read_log
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

TYPE = "sensor_msgs/msg/JointState"
ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.LATEST)


def assert_refused(result: Any, path: Path | str, *fragments: str) -> str:
    """Exit 1, exactly one ``lcest: error: <path>: ...`` line, no traceback."""
    assert result.exit_code == 1, result
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("lcest: error:")]
    assert len(errors) == 1, result.stderr
    assert errors[0].startswith(f"lcest: error: {path}: "), errors[0]
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


def convert_refused(run_cli: Any, path: Path, tmp_path: Path, *fragments: str) -> None:
    out = tmp_path / "refused.csv"
    result = run_cli("convert", path, "-o", out)
    assert_refused(result, path, *fragments)
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".refused")], "temp file left"


def ros1_bag(path: Path, n: int = 80) -> tuple[Path, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(31)
    stamps = 1_650_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 10_000_000
    position = rng.normal(size=(n, 2))
    time_cls, header_cls = ROS1.types["builtin_interfaces/msg/Time"], ROS1.types["std_msgs/msg/Header"]
    writer = Writer1(path)
    writer.set_compression(Writer1.CompressionFormat.LZ4)
    with writer:
        connection = writer.add_connection("/joint_states", TYPE, typestore=ROS1)
        for i, t in enumerate(stamps):
            message = ROS1.types[TYPE](
                header_cls(i, time_cls(int(t) // 10**9, int(t) % 10**9), ""),
                ["hip", "knee"], position[i], np.zeros(0), np.zeros(0),
            )
            writer.write(connection, int(t), bytes(ROS1.serialize_ros1(message, TYPE)))
    return path, stamps, position


def ros2_bag(path: Path, storage: StoragePlugin, n: int = 80) -> tuple[Path, np.ndarray,
                                                                        np.ndarray]:
    rng = np.random.default_rng(32)
    stamps = 1_650_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 10_000_000
    position = rng.normal(size=(n, 3))
    time_cls, header_cls = ROS2.types["builtin_interfaces/msg/Time"], ROS2.types["std_msgs/msg/Header"]
    with Writer2(path, version=9, storage_plugin=storage) as writer:
        connection = writer.add_connection("/arm/joint_states", TYPE, typestore=ROS2)
        for i, t in enumerate(stamps):
            message = ROS2.types[TYPE](
                header_cls(time_cls(int(t) // 10**9, int(t) % 10**9), ""),
                ["j1", "j2", "j3"], position[i], np.zeros(0), np.zeros(0),
            )
            writer.write(connection, int(t), bytes(ROS2.serialize_cdr(message, TYPE)))
    return path, stamps, position


def test_info_on_the_real_ros1_bag(run_cli: Any, real_logs: Path) -> None:
    path = real_logs / "ros1" / "plotjuggler_fake_joint_state.bag"
    result = run_cli("info", path)
    assert result.exit_code == 0, result
    assert "rosbag1" in result.stdout
    assert "/fake_joints_state" in result.stdout and "2725" in result.stdout
    assert "joint_0, joint_1, joint_2, joint_3, joint_4, joint_5" in result.stdout
    as_json = run_cli("info", path, "--json")
    assert as_json.exit_code == 0, as_json
    (summary,) = json.loads(as_json.stdout)["logs"]
    assert summary["format"] == "rosbag1" and summary["storage"] == "none"
    assert summary["samples"] == 2725
    assert summary["topics"] == [{"name": "/fake_joints_state", "type": "sensor_msgs/JointState",
                                  "count": 2725, "encoding": "ros1"}]
    assert summary["has_velocity"] and summary["has_effort"]


def test_convert_the_real_ros1_bag_round_trips(run_cli: Any, real_logs: Path,
                                               tmp_path: Path) -> None:
    path = real_logs / "ros1" / "plotjuggler_fake_joint_state.bag"
    out = tmp_path / "fake.csv"
    result = run_cli("convert", path, "-o", out)
    assert result.exit_code == 0, result
    lines = out.read_text().splitlines()
    assert lines[0] == "time," + ",".join(f"joint_{i}" for i in range(6))
    assert len(lines) == 2726
    bag, csv = read_log(path), read_log(out)
    np.testing.assert_array_equal(csv.stamps_ns, bag.stamps_ns)
    np.testing.assert_array_equal(csv.position, bag.position)


@pytest.mark.parametrize("relative", [
    "ros2/rosbagsrs_test_bag_sqlite3",
    "ros2/rosbagsrs_test_bag_mcap",
    "ros2/rosbagsrs_test_bag_sqlite3/test_bag_sqlite3.db3",
])
def test_info_and_convert_on_real_ros2_bags(run_cli: Any, real_logs: Path, tmp_path: Path,
                                            relative: str) -> None:
    path = real_logs / relative
    result = run_cli("info", path, "--json")
    assert result.exit_code == 0, result
    (summary,) = json.loads(result.stdout)["logs"]
    assert summary["format"] == "rosbag2"
    assert summary["topic"] == "/test/sensor_msgs/joint_state"
    assert summary["joint_names"] == ["joint1", "joint2", "joint3"]
    assert summary["samples"] == 2
    out = tmp_path / "out.csv"
    converted = run_cli("convert", path, "-o", out)
    assert converted.exit_code == 0, converted
    assert out.read_text().splitlines()[0] == "time,joint1,joint2,joint3"


@pytest.mark.parametrize("relative", [
    "ros2/rosbag2_talker_sqlite3", "ros2/rosbag2_talker_sqlite3/talker.db3",
])
def test_real_talker_bag_has_no_joint_state(run_cli: Any, real_logs: Path, tmp_path: Path,
                                            relative: str) -> None:
    path = real_logs / relative
    line = assert_refused(run_cli("info", path), path, "no sensor_msgs/JointState topic",
                          "/topic (std_msgs/msg/String, 10 messages)")
    assert "empty" not in line
    convert_refused(run_cli, path, tmp_path, "no sensor_msgs/JointState topic")


def test_real_empty_and_message_less_ros1_bags(run_cli: Any, real_logs: Path,
                                               tmp_path: Path) -> None:
    empty = real_logs / "ros1" / "rosbagjs_empty-file.bag"
    assert_refused(run_cli("info", empty), empty, "empty")
    convert_refused(run_cli, empty, tmp_path, "empty")
    none = real_logs / "ros1" / "rosbagjs_no-messages.bag"
    assert_refused(run_cli("info", none), none, "no sensor_msgs/JointState messages")
    convert_refused(run_cli, none, tmp_path, "no sensor_msgs/JointState messages")


def test_directory_without_a_bag(run_cli: Any, tmp_path: Path) -> None:
    folder = tmp_path / "not_a_bag"
    folder.mkdir()
    (folder / "notes.txt").write_text("hello\n")
    assert_refused(run_cli("info", folder), folder, "no ROS 2 bag")
    convert_refused(run_cli, folder, tmp_path, "no ROS 2 bag")


def test_generated_bags_convert_exactly(run_cli: Any, tmp_path: Path) -> None:
    cases = [
        ros1_bag(tmp_path / "lz4.bag"),
        ros2_bag(tmp_path / "sqlite_bag", StoragePlugin.SQLITE3),
        ros2_bag(tmp_path / "mcap_bag", StoragePlugin.MCAP),
    ]
    for index, (path, stamps, position) in enumerate(cases):
        out = tmp_path / f"out{index}.csv"
        result = run_cli("convert", path, "-o", out)
        assert result.exit_code == 0, result
        back = read_log(out)
        np.testing.assert_array_equal(back.stamps_ns, stamps)
        np.testing.assert_array_equal(back.position, position)
    info = run_cli("info", tmp_path / "lz4.bag", "--json")
    assert json.loads(info.stdout)["logs"][0]["storage"] == "lz4"


def test_unknown_topic_and_metadata_disagreement(run_cli: Any, tmp_path: Path) -> None:
    bag, _, _ = ros2_bag(tmp_path / "bag", StoragePlugin.SQLITE3)
    assert_refused(run_cli("info", bag, "--topic", "/nope"), bag, "/nope does not exist",
                   "/arm/joint_states (sensor_msgs/msg/JointState, 80 messages)")
    metadata = bag / "metadata.yaml"
    metadata.write_text(metadata.read_text().replace("message_count: 80", "message_count: 81"))
    assert_refused(run_cli("info", bag), bag, "metadata.yaml disagrees with the data")
    convert_refused(run_cli, bag, tmp_path, "metadata.yaml disagrees with the data")


def test_unindexed_ros1_bag_gets_a_reindex_hint(run_cli: Any, tmp_path: Path) -> None:
    path, _, _ = ros1_bag(tmp_path / "ok.bag")
    data = bytearray(path.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at : at + 8] = bytes(8)
    broken = tmp_path / "interrupted.bag"
    broken.write_bytes(bytes(data))
    convert_refused(run_cli, broken, tmp_path, "not indexed", "rosbag reindex")


def _damaged_copies(data: bytes, seed: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    copies = [data[:cut] for cut in (16, len(data) // 3, len(data) - 50)]
    for _ in range(6):
        flipped = bytearray(data)
        flipped[int(rng.integers(len(data)))] ^= 0xFF
        copies.append(bytes(flipped))
    return copies


@pytest.mark.parametrize("kind", ["ros1", "ros2-db3", "ros2-mcap-dir"])
def test_truncated_and_bit_flipped_copies_via_the_cli(run_cli: Any, tmp_path: Path,
                                                      kind: str) -> None:
    if kind == "ros1":
        good, _, _ = ros1_bag(tmp_path / "good.bag")
        source = good
    else:
        plugin = StoragePlugin.SQLITE3 if kind == "ros2-db3" else StoragePlugin.MCAP
        good, _, _ = ros2_bag(tmp_path / "good", plugin)
        source = next(p for p in good.iterdir() if p.suffix in (".db3", ".mcap"))
    outcomes = []
    for index, copy in enumerate(_damaged_copies(source.read_bytes(), seed=len(kind))):
        if kind == "ros2-mcap-dir":
            target = tmp_path / f"copy{index}"
            shutil.copytree(good, target)
            (target / source.name).write_bytes(copy)
        else:
            target = tmp_path / f"copy{index}{source.suffix}"
            target.write_bytes(copy)
        out = tmp_path / f"copy{index}.csv"
        result = run_cli("convert", target, "-o", out)
        assert "Traceback" not in result.stderr
        assert "internal error" not in result.stderr, result.stderr
        if result.exit_code == 0:
            assert out.exists()
        else:
            assert_refused(result, target)
            assert not out.exists()
        outcomes.append(result.exit_code)
        if kind == "ros2-mcap-dir" and index < 3:
            # an interrupted recording: the folder reads what the bare file reads
            bare = tmp_path / f"bare{index}.mcap"
            bare.write_bytes(copy)
            bare_out = tmp_path / f"bare{index}.csv"
            bare_result = run_cli("convert", bare, "-o", bare_out)
            assert bare_result.exit_code == result.exit_code, (bare_result, result)
            if result.exit_code == 0:
                assert out.read_text() == bare_out.read_text()
                assert "was not closed (an interrupted recording)" in result.stderr
    if kind == "ros2-mcap-dir":
        assert outcomes[:2] == [1, 1] and outcomes[2] == 0  # complete chunks recovered
    else:
        assert outcomes[:3] == [1, 1, 1]  # truncations are always refused

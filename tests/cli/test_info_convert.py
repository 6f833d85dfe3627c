"""``lcest info`` and ``lcest convert`` on real and generated CSV and mcap logs, and on bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats import ReadOptions, read_log
from lcest.formats.csv import CsvReader
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

JOINT_STATE = "sensor_msgs/msg/JointState"


def write_mcap(path: Path, n: int = 40, seed: int = 0, topic: str = "/joint_states",
               chunk_size: int = 1024 * 1024) -> dict[str, np.ndarray]:
    """A cdr JointState mcap through mcap-ros2's writer; returns what was written."""
    rng = np.random.default_rng(seed)
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(900_000, 1_100_000, n))
    position = rng.normal(size=(n, 3))
    msgdef = get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(JOINT_STATE, ros_version=2)[0]
    with path.open("wb") as handle:
        writer = Ros2Writer(handle, chunk_size=chunk_size)
        schema = writer.register_msgdef(JOINT_STATE, msgdef)
        for i in range(n):
            sec, nsec = divmod(int(stamps[i]), 1_000_000_000)
            writer.write_message(topic, schema, {
                "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""},
                "name": ["j1", "j2", "j3"], "position": position[i].tolist(),
                "velocity": [], "effort": [],
            }, log_time=int(stamps[i]) + 1000)
        writer.finish()
    return {"stamps": stamps.astype(np.int64), "position": position}


def assert_failure(result: Any, path: Path | str, match: str, output: Path | None = None) -> None:
    """Exit 1, exactly one stderr line ``lcest: error: <path>: ...``, no traceback, no output."""
    assert result.exit_code == 1, result
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"lcest: error: {path}: "), lines[0]
    assert re.search(match, lines[0]), lines[0]
    assert "Traceback" not in result.stderr + result.stdout
    if output is not None:
        assert not output.exists()
        leftovers = [p.name for p in output.parent.iterdir() if p.name.startswith(output.name)]
        assert leftovers == [], leftovers


# ------------------------------------------------------------------------------------------
# info


def test_info_human_on_real_echo_csv(run_cli: Any, real_logs: Path) -> None:
    path = real_logs / "csv" / "plotjuggler_fake_joints.csv"
    result = run_cli("info", path)
    assert result.exit_code == 0, result
    out = result.stdout
    assert "format       csv (rostopic echo -p)" in out
    assert "samples      2725" in out
    assert "joints       joint_0, joint_1, joint_2, joint_3, joint_4, joint_5" in out
    assert "time source  header" in out
    assert "velocity, effort" in out
    assert result.stderr == ""


def test_info_json_on_generated_mcap_and_csv(run_cli: Any, tmp_path: Path) -> None:
    mcap_path = tmp_path / "arm.mcap"
    write_mcap(mcap_path, n=40)
    csv_path = tmp_path / "arm.csv"
    csv_path.write_text("time,a,b\n0.5,1,2\n1.0,3,4\n1.5,5,6\n")
    result = run_cli("info", mcap_path, csv_path, "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)
    assert document["lcest"] == 1
    first, second = document["logs"]
    assert first["format"] == "mcap"
    assert first["topics"] == [
        {"name": "/joint_states", "type": JOINT_STATE, "count": 40, "encoding": "cdr"}
    ]
    assert first["topic"] == "/joint_states"
    assert first["joint_names"] == ["j1", "j2", "j3"]
    assert first["samples"] == 40
    assert first["time_source"] == "header"
    assert second["format"] == "csv" and second["storage"] == "wide"
    assert second["samples"] == 3
    assert second["start"] == 0.5 and second["end"] == 1.5
    assert second["rate_hz"] == pytest.approx(2.0, rel=1e-12)
    assert second["time_source"] == "file"


def test_info_lists_skipped_channels_and_fails_without_joint_state(
    run_cli: Any, real_logs: Path
) -> None:
    for name, skipped in (("pjplugins_test_unsupported_encoding.mcap", "/proto/data"),
                          ("pjplugins_test_bad_schema.mcap", "/bad/data")):
        path = real_logs / "mcap" / name
        result = run_cli("info", path)
        assert_failure(result, path, rf"no sensor_msgs/JointState topic; topics: .*{skipped}")
        assert f"skipped as undecodable: {skipped}" in result.stderr


def test_info_on_a_truncated_mcap_warns(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "arm.mcap"
    write_mcap(path, n=200, chunk_size=2000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    result = run_cli("info", cut, "--json")
    assert result.exit_code == 0, result
    summary = json.loads(result.stdout)["logs"][0]
    assert 0 < summary["samples"] < 200
    assert any("truncated" in w for w in summary["warnings"])
    assert "truncated" in result.stderr


# ------------------------------------------------------------------------------------------
# convert


def test_convert_round_trip_is_bit_identical(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "arm.mcap"
    written = write_mcap(path, n=60, seed=1)
    out = tmp_path / "arm.csv"
    result = run_cli("convert", path, "-o", out)
    assert result.exit_code == 0, result
    assert result.stdout == ""
    back = CsvReader().read(out, ReadOptions())
    np.testing.assert_array_equal(back.stamps_ns, written["stamps"])
    np.testing.assert_array_equal(back.position, written["position"])
    assert back.joint_names == ("j1", "j2", "j3")
    # And converting the CSV again gives the same bytes.
    again = tmp_path / "again.csv"
    assert run_cli("convert", out, "-o", again).exit_code == 0
    assert again.read_bytes() == out.read_bytes()


def test_convert_real_echo_csv_round_trip(run_cli: Any, real_logs: Path, tmp_path: Path) -> None:
    path = real_logs / "csv" / "plotjuggler_fake_joints.csv"
    out = tmp_path / "wide.csv"
    result = run_cli("convert", path, "-o", out, "--joints", "joint_3,joint_0")
    assert result.exit_code == 0, result
    original = read_log(path)
    back = read_log(out)
    assert back.joint_names == ("joint_3", "joint_0")
    np.testing.assert_array_equal(back.stamps_ns, original.stamps_ns)
    np.testing.assert_array_equal(back.position, original.position[:, [3, 0]])


def test_convert_to_stdout(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "arm.mcap"
    written = write_mcap(path, n=12, seed=2)
    result = run_cli("convert", path, "-o", "-")
    assert result.exit_code == 0, result
    lines = result.stdout.splitlines()
    assert lines[0] == "time,j1,j2,j3"
    assert len(lines) == 13
    copy = tmp_path / "stdout.csv"
    copy.write_text(result.stdout)
    back = read_log(copy)
    np.testing.assert_array_equal(back.stamps_ns, written["stamps"])
    np.testing.assert_array_equal(back.position, written["position"])


def test_stdin_as_input(run_cli: Any, tmp_path: Path) -> None:
    text = "time,a,b\n1.000000001,0.25,-1.5\n2.000000002,0.5,-3\n"
    out = tmp_path / "from_stdin.csv"
    result = run_cli("convert", "-", "-o", out, stdin=text)
    assert result.exit_code == 0, result
    assert out.read_text() == "time,a,b\n1.000000001,0.25,-1.5\n2.000000002,0.5,-3.0\n"
    result = run_cli("info", "-", "--json", stdin=text)
    assert result.exit_code == 0, result
    summary = json.loads(result.stdout)["logs"][0]
    assert (summary["format"], summary["samples"], summary["joint_names"]) == ("csv", 2, ["a", "b"])
    result = run_cli("info", "-", stdin="time,a\n0,1\n1,oops\n")
    assert_failure(result, "<stdin>", r"line 3, column 'a': 'oops' is not a number")


def test_angle_unit_deg(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "deg.csv"
    path.write_text("time,a\n0,180\n1,-90\n")
    result = run_cli("convert", path, "-o", "-", "--angle-unit", "deg")
    assert result.exit_code == 0, result
    rows = [line.split(",") for line in result.stdout.splitlines()[1:]]
    assert [float(r[1]) for r in rows] == [np.pi, -np.pi / 2]


def test_truncated_mcap_converts_what_is_complete(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "arm.mcap"
    written = write_mcap(path, n=200, chunk_size=2000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "cut.csv"
    result = run_cli("convert", cut, "-o", out)
    assert result.exit_code == 0, result
    assert re.search(r"lcest: warning: .*truncated.*read the \d+ messages", result.stderr)
    back = read_log(out)
    assert 0 < len(back) < 200
    np.testing.assert_array_equal(back.stamps_ns, written["stamps"][: len(back)])


# ------------------------------------------------------------------------------------------
# Bad input: one error line, exit 1, no output file


def test_missing_topic_lists_the_topics(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "arm.mcap"
    write_mcap(path, n=5)
    out = tmp_path / "out.csv"
    result = run_cli("convert", path, "-o", out, "--topic", "/nope")
    assert_failure(
        result, path,
        r"topic /nope does not exist; topics: /joint_states \(sensor_msgs/msg/JointState, 5 "
        r"messages\)",
        out,
    )
    assert_failure(run_cli("info", path, "--topic", "/nope"), path, "/nope does not exist")


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("picture.png", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(50), "unknown log format"),
        ("noise.bin", bytes(np.random.default_rng(3).integers(0, 256, 500, dtype=np.uint8)),
         "unknown log format"),
        ("picture.csv", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR" + bytes(50),
         r"has suffix \.csv but its contents are not a csv log"),
        ("notes.mcap", b"this is a text file, not an mcap\n",
         r"has suffix \.mcap but its contents are not a mcap log"),
        ("empty.mcap", b"", "file is empty"),
        ("magic_only.mcap", b"\x89MCAP0\r\n",
         r"no sensor_msgs/JointState messages; the log holds no messages \(the file is truncated"),
    ],
)
def test_unreadable_files(run_cli: Any, tmp_path: Path, name: str, content: bytes,
                          match: str) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    out = tmp_path / "out.csv"
    assert_failure(run_cli("convert", path, "-o", out), path, match, out)
    assert_failure(run_cli("info", path), path, match)
    assert_failure(run_cli("info", path, "--json"), path, match)


def test_missing_file(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "nowhere.mcap"
    out = tmp_path / "out.csv"
    assert_failure(run_cli("convert", path, "-o", out), path, "no such file", out)
    assert_failure(run_cli("info", path), path, "no such file")


@pytest.mark.parametrize(
    ("name", "match"),
    [
        ("pjplugins_test_wrong_column_count.csv", r"line 3: 2 cells but the header has 3"),
        ("pjplugins_test_duplicate_columns.csv", r"duplicate column name\(s\) value"),
    ],
)
def test_real_bad_csv(run_cli: Any, real_logs: Path, tmp_path: Path, name: str,
                      match: str) -> None:
    path = real_logs / "csv" / name
    out = tmp_path / "out.csv"
    assert_failure(run_cli("convert", path, "-o", out), path, match, out)
    assert_failure(run_cli("info", path), path, match)


def test_real_non_monotonic_csv_converts_sorted(run_cli: Any, real_logs: Path,
                                                tmp_path: Path) -> None:
    path = real_logs / "csv" / "pjplugins_test_non_monotonic.csv"
    out = tmp_path / "sorted.csv"
    result = run_cli("convert", path, "-o", out)
    assert result.exit_code == 0, result
    assert "sorted 2 out-of-order samples" in result.stderr
    times = [float(line.split(",")[0]) for line in out.read_text().splitlines()[1:]]
    assert times == sorted(times) == [1.0, 1.5, 2.0, 2.8, 3.0, 4.0]


def test_corrupt_mcap_chunk_fails_cleanly(run_cli: Any, tmp_path: Path) -> None:
    path = tmp_path / "arm.mcap"
    write_mcap(path, n=50)
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the (zstd) chunk
    path.write_bytes(bytes(data))
    out = tmp_path / "out.csv"
    assert_failure(run_cli("convert", path, "-o", out), path, "corrupt mcap file", out)


def test_mcap_with_raw_writer_and_no_summary(run_cli: Any, tmp_path: Path) -> None:
    """A file still being written has no summary: info counts by scanning."""
    from mcap.writer import IndexType

    msgdef = get_typestore(Stores.ROS1_NOETIC).generate_msgdef(JOINT_STATE, ros_version=1)[0]
    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    path = tmp_path / "live.mcap"
    with path.open("wb") as handle:
        writer = McapWriter(handle, index_types=IndexType.NONE, use_statistics=False,
                            repeat_channels=False, repeat_schemas=False,
                            use_summary_offsets=False)
        writer.start(profile="ros1", library="tests")
        schema = writer.register_schema("sensor_msgs/JointState", "ros1msg", msgdef.encode())
        channel = writer.register_channel("/joint_states", "ros1", schema)
        for i in range(7):
            message = types[JOINT_STATE](
                header=types["std_msgs/msg/Header"](
                    seq=i, stamp=types["builtin_interfaces/msg/Time"](sec=100 + i, nanosec=0),
                    frame_id=""),
                name=["q"], position=np.array([0.1 * i]), velocity=np.zeros(0),
                effort=np.zeros(0))
            writer.add_message(channel, log_time=10**9 * (100 + i), publish_time=0,
                               data=bytes(store.serialize_ros1(message, JOINT_STATE)))
        writer.finish()
    result = run_cli("info", path, "--json")
    assert result.exit_code == 0, result
    summary = json.loads(result.stdout)["logs"][0]
    assert summary["topics"][0]["count"] == 7
    assert summary["topics"][0]["type"] == "sensor_msgs/JointState"
    assert summary["samples"] == 7 and summary["warnings"] == []


def test_info_lists_a_skipped_channel_once(run_cli: Any, tmp_path: Path) -> None:
    """A protobuf channel beside JointState: read succeeds, the skip is reported once."""
    stamps = 1_700_000_000_000_000_000 + np.arange(5, dtype=np.int64) * 1_000_000
    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    msgdef = store.generate_msgdef(JOINT_STATE, ros_version=1)[0]
    path = tmp_path / "mixed.mcap"
    with path.open("wb") as handle:
        writer = McapWriter(handle)
        writer.start(profile="", library="tests")
        joint = writer.register_channel(
            "/joint_states", "ros1",
            writer.register_schema("sensor_msgs/JointState", "ros1msg", msgdef.encode()))
        proto = writer.register_channel(
            "/camera/meta", "protobuf",
            writer.register_schema("foxglove.CameraCalibration", "protobuf", b"\x0a\x01x"))
        for i, stamp in enumerate(stamps.tolist()):
            sec, nsec = divmod(stamp, 1_000_000_000)
            message = types[JOINT_STATE](
                header=types["std_msgs/msg/Header"](
                    seq=i, stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    frame_id=""),
                name=["q"], position=np.array([0.5 * i]), velocity=np.zeros(0),
                effort=np.zeros(0))
            writer.add_message(joint, log_time=stamp, publish_time=stamp,
                               data=bytes(store.serialize_ros1(message, JOINT_STATE)))
            writer.add_message(proto, log_time=stamp, publish_time=stamp, data=b"\x08\x01")
        writer.finish()
    result = run_cli("info", path, "--json")
    assert result.exit_code == 0, result
    summary = json.loads(result.stdout)["logs"][0]
    assert summary["samples"] == 5
    skipped = [w for w in summary["warnings"] if "/camera/meta" in w]
    assert len(skipped) == 1 and "protobuf" in skipped[0]
    assert result.stderr.count("/camera/meta") == 1


def test_convert_round_trips_negative_stamps(run_cli, tmp_path):
    """Times before the epoch (simulators, relative clocks) keep their sign and digits."""
    source = tmp_path / "negative.csv"
    source.write_text("time,a\n-1.250000000,0.5\n-0.500000000,0.25\n0.000000001,0.125\n")
    out = tmp_path / "out.csv"
    result = run_cli("convert", source, "-o", out)
    assert result.exit_code == 0, result
    lines = out.read_text().splitlines()
    assert [line.split(",")[0] for line in lines[1:]] == ["-1.250000000", "-0.500000000", "0.000000001"]


def test_global_flags_after_the_subcommand(run_cli, tmp_path):
    """`lcest info LOG -q` works like `lcest -q info LOG` (users type flags at the end)."""
    log = tmp_path / "log.csv"
    log.write_text("time,a\n1.0,0.5\n2.0,0.25\n2.0,0.25\n")
    loud = run_cli("info", log)
    quiet = run_cli("info", log, "-q")
    assert loud.exit_code == quiet.exit_code == 0
    assert "duplicate" in loud.stderr
    assert quiet.stderr == ""


def _degrees_csv(path: Path, largest_deg: float) -> Path:
    """A wide CSV whose joints sweep up to ``largest_deg`` (degrees, written as the values)."""
    rows = ["time,joint1,joint2"]
    for k, angle in enumerate(np.linspace(-largest_deg, largest_deg, 50)):
        rows.append(f"{k * 0.01:.2f},{float(angle)!r},{0.5 * float(angle)!r}")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_info_and_convert_warn_about_a_log_in_degrees(run_cli: Any, tmp_path: Path) -> None:
    """Without a robot model neither can refuse (a prismatic joint in metres is not an angle),
    but values beyond 3 turns as radians are said, with the fix; not in degrees, not below."""
    degrees = _degrees_csv(tmp_path / "deg.csv", 120.0)
    info = run_cli("info", degrees, "--json")
    assert info.exit_code == 0
    warnings = json.loads(info.stdout)["logs"][0]["warnings"]
    assert any("probably in degrees" in w and "--angle-unit deg" in w and "joint1 120" in w
               for w in warnings), warnings
    converted = run_cli("convert", degrees, "-o", tmp_path / "out.csv")
    assert converted.exit_code == 0 and "probably in degrees" in converted.stderr
    # read as degrees: no warning; a radian log of the same shape: none either
    as_degrees = run_cli("info", degrees, "--json", "--angle-unit", "deg")
    assert not any("degrees" in w for w in json.loads(as_degrees.stdout)["logs"][0]["warnings"])
    radians = _degrees_csv(tmp_path / "rad.csv", 3.0)
    assert "probably in degrees" not in run_cli("convert", radians, "-o", tmp_path / "r.csv").stderr
    assert not any("degrees" in w for w in json.loads(run_cli("info", radians, "--json").stdout)
                   ["logs"][0]["warnings"])

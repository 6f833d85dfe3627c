"""Readers on logs as others write them (issue 14, section 7): metadata.yaml mistakes named as
such, an interrupted mcap recording inside a ROS 2 bag folder, logs without JointState listed in
full by ``lcest info``, damage described in words.  Fixtures are written with rosbags' writer
(through ``lcest.formats.writers``, which uses it) in ``tmp_path``."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats import iter_log_chunks, read_log
from lcest.formats.base import describe_damage
from lcest.formats.writers import write_log
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

ROS2 = get_typestore(Stores.LATEST)
NAMES = ("joint1", "joint2", "joint3")


def ros2_bag(path: Path, n: int, storage: str = "mcap", seed: int = 1) -> tuple[Path, np.ndarray]:
    rng = np.random.default_rng(seed)
    position = rng.normal(size=(n, len(NAMES))) * 0.3
    stamps = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 10_000_000
    write_log(path, stamps, NAMES, position, format="ros2", ros2_storage=storage)  # type: ignore[arg-type]
    return path, position


def one_line_error(result: Any, path: Path) -> str:
    assert result.exit_code == 1, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result
    assert lines[0].startswith(f"lcest: error: {path}: "), result
    return lines[0].removeprefix(f"lcest: error: {path}: ")


# ------------------------------------------------------------------------------- metadata.yaml
FIX = "; fix metadata.yaml, or read the storage file inside the folder directly"


@pytest.mark.parametrize(("storage", "edit", "problem"), [
    ("mcap", ("serialization_format: cdr", "serialization_format: protobuf"),
     "metadata.yaml says topic /joint_states has serialization_format: 'protobuf'; lcest reads "
     "only cdr"),
    ("mcap", ("  version: 9", "  version: 99"),
     "metadata.yaml says version: 99; ROS 2 bags go up to version 9"),
    ("mcap", ("storage_identifier: mcap", "storage_identifier: sqlite3"),
     "metadata.yaml says storage_identifier: sqlite3, but bag.mcap is an mcap file"),
    ("sqlite3", ("storage_identifier: sqlite3", "storage_identifier: mcap"),
     "metadata.yaml says storage_identifier: mcap, but bag.db3 is an sqlite3 file"),
    ("sqlite3", ("storage_identifier: sqlite3", "storage_identifier: rosbag_v2"),
     "metadata.yaml says storage_identifier: 'rosbag_v2'; expected sqlite3 or mcap"),
    ("sqlite3", ("- bag.db3", "- bag_0.db3"),
     "metadata.yaml lists storage file bag_0.db3, which is not in the folder"),
    ("sqlite3", ("  version: 9\n", ""), "metadata.yaml lacks version"),
    ("sqlite3", ("rosbag2_bagfile_information:", "rosbag2_bagfile_information: ["),
     "metadata.yaml is not valid YAML at line 3 (expected ',' or ']', but got '<scalar>')"),
])
def test_metadata_mistakes_are_named(tmp_path: Path, run_cli: Any, storage: str,
                                     edit: tuple[str, str], problem: str) -> None:
    bag, _ = ros2_bag(tmp_path / "bag", 20, storage)
    meta = bag / "metadata.yaml"
    text = meta.read_text()
    assert edit[0] in text
    meta.write_text(text.replace(edit[0], edit[1]))
    for command in (("info", bag), ("convert", bag, "-o", tmp_path / "out.csv")):
        message = one_line_error(run_cli(*command), bag)
        assert message.startswith(problem), message
        assert message.endswith(FIX) and "record it again" not in message
    assert not (tmp_path / "out.csv").exists()


def test_metadata_that_is_not_utf8(tmp_path: Path, run_cli: Any) -> None:
    bag, _ = ros2_bag(tmp_path / "bag", 20, "sqlite3")
    meta = bag / "metadata.yaml"
    data = meta.read_bytes()
    meta.write_bytes(data[:40] + b"\xff" + data[41:])
    message = one_line_error(run_cli("info", bag), bag)
    assert message == "metadata.yaml is not UTF-8 text (byte 40 is 0xff)" + FIX


# ------------------------------------------------------------------- interrupted mcap recording
def test_interrupted_mcap_recording_in_a_bag_folder_reads_like_the_bare_file(
    tmp_path: Path, run_cli: Any
) -> None:
    # 18000 messages: rosbags' mcap writer closes a chunk every MiB, so the file has three
    bag, position = ros2_bag(tmp_path / "rec", 18000)
    storage = bag / "rec.mcap"
    data = storage.read_bytes()
    storage.write_bytes(data[: int(len(data) * 0.8)])  # the recorder was killed
    bare = tmp_path / "bare.mcap"
    bare.write_bytes(storage.read_bytes())
    from_folder, from_file = read_log(bag), read_log(bare)
    assert 0 < len(from_folder) < 18000
    np.testing.assert_array_equal(from_folder.stamps_ns, from_file.stamps_ns)
    np.testing.assert_array_equal(from_folder.position, position[: len(from_folder)])
    assert from_folder.source.path == str(bag) and from_folder.source.format == "rosbag2"
    note = ("rec.mcap was not closed (an interrupted recording): read it as a bare mcap file, "
            "without metadata.yaml")
    assert from_folder.warnings == (note, *from_file.warnings)
    assert any("truncated" in w for w in from_file.warnings)
    # chunked reads (estimate's streaming path) give the same samples
    chunks = list(iter_log_chunks(bag, chunk_messages=2000))
    np.testing.assert_array_equal(np.concatenate([c.stamps_ns for c in chunks]),
                                  from_folder.stamps_ns)
    assert chunks[-1].warnings[0] == note
    info = run_cli("info", bag, "--json")
    assert info.exit_code == 0, info
    summary = json.loads(info.stdout)["logs"][0]
    assert summary["samples"] == len(from_folder) and note in summary["warnings"]
    # a truncation before the first complete chunk is refused, naming the folder and the file
    storage.write_bytes(data[:100])
    message = one_line_error(run_cli("convert", bag, "-o", tmp_path / "x.csv"), bag)
    assert message.startswith("rec.mcap (not closed: an interrupted recording): no "
                              "sensor_msgs/JointState messages"), message


def test_a_closed_mcap_bag_is_read_through_its_metadata(tmp_path: Path) -> None:
    bag, position = ros2_bag(tmp_path / "ok", 50)
    joint_log = read_log(bag)
    np.testing.assert_array_equal(joint_log.position, position)
    assert not any("not closed" in w for w in joint_log.warnings)
    # and a count disagreement there is still refused (the metadata is checked)
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("message_count: 50", "message_count: 51"))
    with pytest.raises(Exception, match=r"metadata\.yaml says 51 messages, the data holds 50"):
        read_log(bag)


# ------------------------------------------------------------------------------ no JointState
def test_info_lists_every_topic_of_a_log_without_joint_state(tmp_path: Path, run_cli: Any) -> None:
    bag = tmp_path / "chatter"
    topics = [f"/chatter{i}" for i in range(11)]
    with Writer(bag, version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        for name in topics:
            connection = writer.add_connection(name, "std_msgs/msg/String", typestore=ROS2)
            raw = ROS2.serialize_cdr(ROS2.types["std_msgs/msg/String"]("hi"), "std_msgs/msg/String")
            writer.write(connection, 1, bytes(raw))
    convert = one_line_error(run_cli("convert", bag, "-o", tmp_path / "x.csv"), bag)
    assert convert.endswith("and 3 more (lcest info lists them all)")
    result = run_cli("info", bag)
    message = one_line_error(result, bag)
    assert message.endswith("and 3 more (all listed above)"), message
    for name in topics:
        assert f"     {name}  std_msgs/msg/String  1 messages" in result.stdout
    # --json: stdout stays empty (one JSON document or nothing), the listing goes to stderr
    # above the one short error line
    as_json = run_cli("info", bag, "--json")
    assert as_json.stdout == "" and as_json.exit_code == 1
    assert as_json.stderr.splitlines()[-1].endswith("and 3 more (all listed above)")
    for name in topics:
        assert f"     {name}  std_msgs/msg/String  1 messages" in as_json.stderr
    # a --topic that does not exist: the same full listing
    missing = run_cli("info", bag, "--topic", "/joint_states")
    message = one_line_error(missing, bag)
    assert message.startswith("topic /joint_states does not exist; topics: ")
    assert message.endswith("and 3 more (all listed above)"), message
    assert "  topics (no topic /joint_states)" in missing.stdout
    assert all(f"     {name}  std_msgs/msg/String" in missing.stdout for name in topics)


# ---------------------------------------------------------------------------- damage in words
def test_parser_failures_are_said_as_what_is_wrong_with_the_file() -> None:
    try:
        struct.unpack_from("<I", b"\x00" * 10, 16726548)
    except struct.error as exc:
        assert describe_damage(exc) == ("a record claims more bytes than the file holds (a "
                                        "length field is damaged)")
    try:
        b"\xb1".decode("utf-8")
    except UnicodeDecodeError as exc:
        assert describe_damage(exc) == "a name or message definition is not valid UTF-8 text"
    assert describe_damage(AssertionError()) == (
        "its records are inconsistent (a header, length or index entry is damaged)")
    assert describe_damage(RuntimeError("LZ4F_decompress failed with code: ERROR_frameSize")) == (
        "a compressed chunk does not decompress (its bytes are damaged)")
    from rosbags.rosbag1 import ReaderError

    wrapped = ReaderError("Bag index looks damaged: ('Header could not be read from file.',)")
    assert describe_damage(wrapped) == "Bag index looks damaged: Header could not be read from file"

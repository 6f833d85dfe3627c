"""ROS 2 bag reader: real bags, rosbags-written round trips, metadata disagreements, damage."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from lcest.formats.base import ReadOptions
from lcest.formats.rosbag2 import Rosbag2Reader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from lcest.errors import LogReadError, TopicError

ROS2 = get_typestore(Stores.LATEST)
TYPE = "sensor_msgs/msg/JointState"
NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist")
PLUGINS = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}


def joint_state(stamp_ns: int, names: tuple[str, ...], position: np.ndarray,
                velocity: np.ndarray | None = None, effort: np.ndarray | None = None) -> bytes:
    t = ROS2.types["builtin_interfaces/msg/Time"](stamp_ns // 10**9, stamp_ns % 10**9)
    header = ROS2.types["std_msgs/msg/Header"](t, "base_link")
    empty = np.zeros(0)
    message = ROS2.types[TYPE](
        header, list(names), position,
        empty if velocity is None else velocity, empty if effort is None else effort,
    )
    return bytes(ROS2.serialize_cdr(message, TYPE))


def sweep(n: int, seed: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = 1_700_000_000 * 10**9 + np.arange(n, dtype=np.int64) * 4_000_000
    k = len(NAMES)
    return stamps, rng.normal(size=(n, k)), rng.normal(size=(n, k)), rng.normal(size=(n, k))


def write_bag(path: Path, storage: str, topics: dict[str, list[tuple[int, bytes]]], *,
              msgtypes: dict[str, str] | None = None,
              compression: CompressionMode | None = None) -> Path:
    """Write ``{topic: [(log time, raw CDR), ...]}`` with rosbags' ROS 2 writer."""
    writer = Writer(path, version=9, storage_plugin=PLUGINS[storage])
    if compression is not None:
        writer.set_compression(compression, CompressionFormat.ZSTD)
    with writer:
        for topic, messages in topics.items():
            msgtype = (msgtypes or {}).get(topic, TYPE)
            connection = writer.add_connection(topic, msgtype, typestore=ROS2)
            for stamp, raw in messages:
                writer.write(connection, stamp, raw)
    return path


def sweep_messages(n: int, seed: int = 2) -> tuple[list[tuple[int, bytes]], tuple[np.ndarray, ...]]:
    stamps, pos, vel, eff = sweep(n, seed)
    messages = [(int(t), joint_state(int(t), NAMES, pos[i], vel[i], eff[i]))
                for i, t in enumerate(stamps)]
    return messages, (stamps, pos, vel, eff)


def storage_file(bag: Path) -> Path:
    (file,) = [p for p in bag.iterdir() if p.suffix in (".db3", ".mcap")]
    return file


@pytest.fixture
def reader() -> Rosbag2Reader:
    return Rosbag2Reader()


def truth_from_rosbags(path: Path, topic: str) -> dict[str, np.ndarray]:
    """Header stamps and arrays, deserialized message by message by rosbags."""
    with Reader(path) as bag:
        connections = [c for c in bag.connections if c.topic == topic]
        messages = [ROS2.deserialize_cdr(raw, TYPE)
                    for _, _, raw in bag.messages(connections=connections)]
    out = {f: np.array([getattr(m, f) for m in messages])
           for f in ("position", "velocity", "effort")}
    out["stamps"] = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # type: ignore[attr-defined]
                              for m in messages])
    return out


@pytest.mark.parametrize("relative", [
    "ros2/rosbagsrs_test_bag_sqlite3",
    "ros2/rosbagsrs_test_bag_mcap",
    "ros2/rosbagsrs_test_bag_sqlite3/test_bag_sqlite3.db3",
])
def test_real_rosbags_rs_bags(real_logs: Path, reader: Rosbag2Reader, relative: str) -> None:
    path = real_logs / relative
    info = reader.inspect(path)
    assert info.format == "rosbag2"
    assert info.storage == ("mcap" if "mcap" in relative else "sqlite3")
    assert info.warnings == ()
    types = {t.name: t.msgtype for t in info.topics}
    assert types["/test/sensor_msgs/multi_dof_joint_state"] == "sensor_msgs/msg/MultiDOFJointState"
    assert [t.name for t in info.topics if t.is_joint_state] == ["/test/sensor_msgs/joint_state"]
    joint_log = reader.read(path, ReadOptions())
    assert joint_log.source.topic == "/test/sensor_msgs/joint_state"
    assert joint_log.joint_names == ("joint1", "joint2", "joint3")
    truth = truth_from_rosbags(path, "/test/sensor_msgs/joint_state")
    np.testing.assert_array_equal(joint_log.stamps_ns, truth["stamps"])
    np.testing.assert_array_equal(joint_log.position, truth["position"])
    np.testing.assert_array_equal(joint_log.velocity, truth["velocity"])  # type: ignore[arg-type]
    np.testing.assert_array_equal(joint_log.effort, truth["effort"])  # type: ignore[arg-type]


def test_real_talker_directory_says_no_joint_state_after_looking_at_the_data(
        real_logs: Path, reader: Rosbag2Reader) -> None:
    path = real_logs / "ros2" / "rosbag2_talker_sqlite3"
    # rosbags' directory reader yields nothing here: its metadata QoS differs from the database.
    with Reader(path) as bag:
        assert sum(1 for _ in bag.messages()) == 0
    info = reader.inspect(path)
    counts = {t.name: t.count for t in info.topics}
    assert counts == {"/rosout": 10, "/parameter_events": 0, "/topic": 10}
    assert any("metadata.yaml disagrees" in w and "/topic" in w for w in info.warnings)
    with pytest.raises(LogReadError) as error:
        reader.read(path, ReadOptions())
    message = error.value.message
    assert "no sensor_msgs/JointState topic" in message
    assert "/topic (std_msgs/msg/String, 10 messages)" in message
    assert "empty" not in message and "no messages" not in message
    with pytest.raises(LogReadError, match="no sensor_msgs/JointState topic"):
        reader.read(path / "talker.db3", ReadOptions())


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
@pytest.mark.parametrize("compression", [None, CompressionMode.FILE, CompressionMode.MESSAGE])
def test_round_trip_through_rosbags_writer(tmp_path: Path, reader: Rosbag2Reader, storage: str,
                                           compression: CompressionMode | None) -> None:
    messages, (stamps, pos, vel, eff) = sweep_messages(600)
    bag = write_bag(tmp_path / "bag", storage, {"/joint_states": messages},
                    compression=compression)
    info = reader.inspect(bag)
    assert info.storage == storage
    assert [(t.name, t.count, t.encoding) for t in info.topics] == [("/joint_states", 600, "cdr")]
    joint_log = reader.read(bag, ReadOptions())
    assert joint_log.joint_names == NAMES
    assert joint_log.source.format == "rosbag2" and joint_log.source.storage == storage
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, pos)
    np.testing.assert_array_equal(joint_log.velocity, vel)  # type: ignore[arg-type]
    np.testing.assert_array_equal(joint_log.effort, eff)  # type: ignore[arg-type]
    assert joint_log.counts.skipped_layout_fallbacks == 0


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bare_storage_file_and_directory_without_metadata(tmp_path: Path, reader: Rosbag2Reader,
                                                          storage: str) -> None:
    messages, (stamps, pos, _, _) = sweep_messages(50)
    bag = write_bag(tmp_path / "bag", storage, {"/joint_states": messages})
    if storage == "sqlite3":
        bare = reader.read(storage_file(bag), ReadOptions())
        np.testing.assert_array_equal(bare.position, pos)
    (bag / "metadata.yaml").unlink()
    assert Rosbag2Reader.sniff(bag, b"")
    info = reader.inspect(bag)
    assert any("no metadata.yaml" in w for w in info.warnings)
    joint_log = reader.read(bag, ReadOptions())
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, pos)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_metadata_count_disagreeing_with_data_is_refused(tmp_path: Path, reader: Rosbag2Reader,
                                                         storage: str) -> None:
    messages, _ = sweep_messages(40)
    bag = write_bag(tmp_path / "bag", storage, {"/joint_states": messages})
    metadata = bag / "metadata.yaml"
    text = metadata.read_text()
    assert "message_count: 40" in text
    metadata.write_text(text.replace("message_count: 40", "message_count: 55"))
    info = reader.inspect(bag)
    assert info.topics[0].count == 40  # counted in the data
    assert any("says 55 messages, the data holds 40" in w for w in info.warnings)
    with pytest.raises(LogReadError, match=r"metadata\.yaml disagrees with the data for topic "
                                           r"/joint_states .*read the storage file"):
        reader.read(bag, ReadOptions())


def test_metadata_qos_disagreeing_with_data_is_refused(tmp_path: Path,
                                                       reader: Rosbag2Reader) -> None:
    messages, (_, pos, _, _) = sweep_messages(30)
    bag = write_bag(tmp_path / "bag", "sqlite3", {"/joint_states": messages})
    metadata = bag / "metadata.yaml"
    text = metadata.read_text()
    assert "offered_qos_profiles: ''" in text or "offered_qos_profiles: []" in text
    # Written the way ros2 bag writes it: one double-quoted YAML string with escaped newlines.
    qos = ('offered_qos_profiles: "- history: 3\\n  depth: 0\\n  reliability: 1\\n  '
           'durability: 2\\n  deadline:\\n    sec: 0\\n    nsec: 0\\n  lifespan:\\n    sec: 0'
           '\\n    nsec: 0\\n  liveliness: 1\\n  liveliness_lease_duration:\\n    sec: 0\\n'
           '    nsec: 0\\n  avoid_ros_namespace_conventions: false"')

    metadata.write_text(text.replace("offered_qos_profiles: ''", qos)
                        .replace("offered_qos_profiles: []", qos))
    with Reader(bag) as rosbags_reader:  # the silent failure this guards against
        assert sum(1 for _ in rosbags_reader.messages()) == 0
    with pytest.raises(LogReadError, match=r"QoS profiles .* differ .*yields 0 of its 30"):
        reader.read(bag, ReadOptions())
    # The storage file itself reads.
    np.testing.assert_array_equal(reader.read(storage_file(bag), ReadOptions()).position, pos)


def test_old_database_schema_without_message_definitions(tmp_path: Path,
                                                         reader: Rosbag2Reader) -> None:
    messages, (stamps, pos, vel, eff) = sweep_messages(25)
    path = tmp_path / "old.db3"
    with sqlite3.connect(path) as db:
        db.executescript(
            "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,"
            " serialization_format TEXT NOT NULL);"
            "CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL,"
            " timestamp INTEGER NOT NULL, data BLOB NOT NULL);"
        )
        db.execute("INSERT INTO topics VALUES (1, '/joint_states', ?, 'cdr')", (TYPE,))
        db.executemany("INSERT INTO messages(topic_id, timestamp, data) VALUES (1, ?, ?)",
                       messages)
    db.close()
    assert Rosbag2Reader.sniff(path, path.read_bytes()[:64])
    joint_log = reader.read(path, ReadOptions())
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, pos)
    np.testing.assert_array_equal(joint_log.velocity, vel)  # type: ignore[arg-type]
    np.testing.assert_array_equal(joint_log.effort, eff)  # type: ignore[arg-type]


def test_sqlite_file_that_is_not_a_bag(tmp_path: Path, reader: Rosbag2Reader) -> None:
    path = tmp_path / "notes.sqlite"
    with sqlite3.connect(path) as db:
        db.execute("CREATE TABLE notes(text TEXT)")
    db.close()
    assert Rosbag2Reader.sniff(path, path.read_bytes()[:64])
    with pytest.raises(LogReadError, match=r"notes\.sqlite: cannot read the ROS 2 bag"):
        reader.inspect(path)


def test_topic_choice_and_multidof(tmp_path: Path, reader: Rosbag2Reader) -> None:
    messages, (_, pos, _, _) = sweep_messages(12)
    multidof = ROS2.types["sensor_msgs/msg/MultiDOFJointState"](
        ROS2.types["std_msgs/msg/Header"](ROS2.types["builtin_interfaces/msg/Time"](1, 0), ""),
        ["x"], [], [], [],
    )
    raw = bytes(ROS2.serialize_cdr(multidof, "sensor_msgs/msg/MultiDOFJointState"))
    bag = write_bag(tmp_path / "bag", "mcap", {
        "/multi": [(t, raw) for t, _ in messages],
        "/left": messages,
        "/right": messages,
    }, msgtypes={"/multi": "sensor_msgs/msg/MultiDOFJointState"})
    with pytest.raises(TopicError, match=r"several JointState topics \(/left, /right\)"):
        reader.read(bag, ReadOptions())
    np.testing.assert_array_equal(reader.read(bag, ReadOptions(topic="/left")).position, pos)
    with pytest.raises(TopicError, match="not sensor_msgs/JointState"):
        reader.read(bag, ReadOptions(topic="/multi"))
    with pytest.raises(TopicError, match=r"/gone does not exist; topics: /left .*/right .*/multi"):
        reader.read(bag, ReadOptions(topic="/gone"))


def test_partial_names_zero_stamps_out_of_order_and_duplicates(tmp_path: Path,
                                                               reader: Rosbag2Reader) -> None:
    t0 = 1_700_000_000 * 10**9
    arm = [(t0 + 2 * i * 10**6, joint_state(t0 + 2 * i * 10**6, ("a", "b"),
                                            np.array([0.003 * 2 * i, 1.0 - 0.001 * 2 * i])))
           for i in range(40)]
    grip = [(t0 + (2 * i + 1) * 10**6, joint_state(t0 + (2 * i + 1) * 10**6, ("g",),
                                                   np.array([0.02 * (2 * i + 1)])))
            for i in range(40)]
    merged_bag = write_bag(tmp_path / "merged", "sqlite3",
                           {"/joint_states": sorted(arm + grip)})
    merged = reader.read(merged_bag, ReadOptions())
    ms = (merged.stamps_ns - t0) / 1e6
    col = merged.joint_names.index
    np.testing.assert_allclose(merged.position[:, col("a")], 0.003 * ms, atol=1e-12)
    np.testing.assert_allclose(merged.position[:, col("g")], 0.02 * ms, atol=1e-12)
    assert merged.counts.merged_messages == 80

    stamps, pos, _, _ = sweep(30)
    zero = write_bag(tmp_path / "zero", "mcap", {
        "/js": [(int(t), joint_state(0, NAMES, pos[i])) for i, t in enumerate(stamps)]})
    zero_log = reader.read(zero, ReadOptions())
    assert zero_log.time_source == "log" and zero_log.counts.zero_stamps == 30
    np.testing.assert_array_equal(zero_log.stamps_ns, stamps)

    order = list(range(30))
    order[3], order[4] = order[4], order[3]
    messy = [(int(stamps[j]), joint_state(int(stamps[i]), NAMES, pos[i]))
             for j, i in enumerate(order)]
    messy.append((int(stamps[-1]) + 5, joint_state(int(stamps[7]), NAMES, pos[7])))
    messy_log = reader.read(write_bag(tmp_path / "messy", "sqlite3", {"/js": messy}),
                            ReadOptions())
    assert messy_log.counts.out_of_order >= 1 and messy_log.counts.duplicates == 1
    np.testing.assert_array_equal(messy_log.stamps_ns, stamps)
    np.testing.assert_array_equal(messy_log.position, pos)


def test_sniff_claims_directories_and_sqlite_only(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert not Rosbag2Reader.sniff(empty, b"")
    (empty / "metadata.yaml").write_text("x: 1\n")
    assert Rosbag2Reader.sniff(empty, b"")
    mcap = tmp_path / "log.mcap"
    mcap.write_bytes(b"\x89MCAP0\r\n" + bytes(30))
    assert not Rosbag2Reader.sniff(mcap, mcap.read_bytes()[:64])
    assert Rosbag2Reader.sniff(tmp_path / "x.bin", b"SQLite format 3\x00rest")


def test_broken_metadata_yaml(tmp_path: Path, reader: Rosbag2Reader) -> None:
    messages, _ = sweep_messages(5)
    bag = write_bag(tmp_path / "bag", "sqlite3", {"/js": messages})
    for text, problem in (
        ("rosbag2_bagfile_information: [", r"metadata.yaml is not valid YAML at line 1 \(expected "
         r"the node content, but found '<stream end>'\)"),
        ("something_else: 1\n", "metadata.yaml has no rosbag2_bagfile_information mapping"),
        ("", "metadata.yaml has no rosbag2_bagfile_information mapping"),
    ):
        (bag / "metadata.yaml").write_text(text)
        with pytest.raises(LogReadError, match=f"^{bag}: {problem}; fix metadata.yaml, or read "
                           "the storage file inside the folder directly$"):
            reader.read(bag, ReadOptions())


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_truncated_and_bit_flipped_storage_files(tmp_path: Path, reader: Rosbag2Reader,
                                                 storage: str) -> None:
    messages, (stamps, pos, _, _) = sweep_messages(150, seed=9)
    good = write_bag(tmp_path / "good", storage, {"/joint_states": messages})
    data = storage_file(good).read_bytes()
    rng = np.random.default_rng(23)
    cuts = [10, 100, len(data) // 4, len(data) // 2, len(data) - 300, len(data) - 10]
    copies: list[tuple[bytes, bool]] = [(data[:cut], True) for cut in cuts]
    for _ in range(40):
        flipped = bytearray(data)
        flipped[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
        copies.append((bytes(flipped), False))
    errors = 0
    for index, (copy, truncated) in enumerate(copies):
        bag = tmp_path / f"copy{index}"
        shutil.copytree(good, bag)
        storage_file(bag).write_bytes(copy)
        for target in (bag, storage_file(bag)):
            try:
                joint_log = reader.read(target, ReadOptions())
            except LogReadError as exc:
                assert exc.path == str(target)
                errors += 1
                continue
            assert joint_log.position.shape == (len(joint_log), len(joint_log.joint_names))
            if truncated:
                # sqlite pages past the cut may hold nothing this query needs; what was read
                # must still be exactly what was written.
                keep = np.isin(stamps, joint_log.stamps_ns)
                np.testing.assert_array_equal(joint_log.position, pos[keep])
    assert errors >= len(cuts)


@pytest.mark.parametrize("compression", [None, CompressionMode.STORAGE])
def test_mcap_chunk_scan_matches_rosbags_across_overlapping_chunks(
        tmp_path: Path, compression: CompressionMode | None) -> None:
    # ~10k messages: several 1 MiB chunks; log times jitter, so chunks overlap in time and the
    # chunk-by-chunk scan must merge them by log time exactly like rosbags' heap merge.
    rng = np.random.default_rng(41)
    n = 10_000
    slots = np.arange(n, dtype=np.int64)
    for start in range(0, n, 6000):  # shuffle within windows wider than one chunk
        rng.shuffle(slots[start : start + 6000])
    log_times = 10**18 + slots * 1000
    template = joint_state(1, NAMES, np.arange(4.0), np.arange(4.0), np.arange(4.0))
    topics: dict[str, list[tuple[int, bytes]]] = {"/a": [], "/b": []}
    for i, t in enumerate(log_times):
        raw = bytearray(template)
        raw[-8:] = np.float64(i).tobytes()  # the last effort value tells messages apart
        topics["/a" if i % 3 else "/b"].append((int(t), bytes(raw)))
    bag = write_bag(tmp_path / "bag", "mcap", topics, compression=compression)
    from lcest.formats.rosbag2 import _opened

    with _opened(bag) as opened:
        assert len(opened.storages[0].chunks) >= 3
        for topic in ("/a", "/b"):
            log_ns, blobs = opened.raw_messages(topic)
            with Reader(bag) as rosbags_reader:
                connections = [c for c in rosbags_reader.connections if c.topic == topic]
                expected = [(t, bytes(raw)) for _, t, raw
                            in rosbags_reader.messages(connections=connections)]
            assert list(zip(log_ns.tolist(), map(bytes, blobs), strict=True)) == expected

"""ROS 1 bag reader: real bags, round trips through rosbags' own writer, damaged copies."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats.base import ReadOptions
from lcest.formats.rosbag1 import Rosbag1Reader
from rosbags.rosbag1 import Reader, Writer
from rosbags.typesys import Stores, get_typestore

from lcest.errors import LogReadError, TopicError

ROS1 = get_typestore(Stores.ROS1_NOETIC)
TYPE = "sensor_msgs/msg/JointState"
NAMES = ("joint_a", "joint_b", "joint_c")


def joint_state(stamp_ns: int, names: tuple[str, ...], position: np.ndarray,
                velocity: np.ndarray | None = None, effort: np.ndarray | None = None,
                seq: int = 0) -> bytes:
    t = ROS1.types["builtin_interfaces/msg/Time"](stamp_ns // 10**9, stamp_ns % 10**9)
    header = ROS1.types["std_msgs/msg/Header"](seq, t, "base")
    empty = np.zeros(0)
    message = ROS1.types[TYPE](
        header, list(names), position,
        empty if velocity is None else velocity, empty if effort is None else effort,
    )
    return bytes(ROS1.serialize_ros1(message, TYPE))


def write_bag(path: Path, topics: dict[str, list[tuple[Any, ...]]], *,
              compression: str | None = None, msgtype: str = TYPE,
              chunk_threshold: int | None = None) -> Path:
    """Write ``{topic: [(log time, raw message), ...]}`` with rosbags' ROS 1 writer."""
    writer = Writer(path)
    if compression:
        writer.set_compression(Writer.CompressionFormat[compression.upper()])
    if chunk_threshold:
        writer.chunk_threshold = chunk_threshold
    with writer:
        for topic, messages in topics.items():
            callerids = sorted({m[2] for m in messages}) if messages and len(messages[0]) > 2 \
                else [None]
            connections = {
                c: writer.add_connection(topic, msgtype, typestore=ROS1, callerid=c)
                for c in callerids
            }
            for message in messages:
                caller = message[2] if len(message) > 2 else None
                writer.write(connections[caller], message[0], message[1])
    return path


def sweep(n: int, seed: int = 1, start_ns: int = 1_600_000_000 * 10**9
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = start_ns + np.arange(n, dtype=np.int64) * 2_000_000
    return stamps, rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), rng.normal(size=(n, 3))


@pytest.fixture
def reader() -> Rosbag1Reader:
    return Rosbag1Reader()


def test_real_plotjuggler_bag(real_logs: Path, reader: Rosbag1Reader) -> None:
    path = real_logs / "ros1" / "plotjuggler_fake_joint_state.bag"
    info = reader.inspect(path)
    assert info.format == "rosbag1"
    assert info.storage == "none"
    assert [(t.name, t.msgtype, t.count) for t in info.topics] == [
        ("/fake_joints_state", "sensor_msgs/JointState", 2725)
    ]
    joint_log = reader.read(path, ReadOptions())
    assert joint_log.joint_names == tuple(f"joint_{i}" for i in range(6))
    assert len(joint_log) == 2725
    assert joint_log.time_source == "header"
    assert joint_log.source.topic == "/fake_joints_state"
    # Truth: rosbags' own reader and deserializer, message by message.
    with Reader(path) as bag:
        messages = [ROS1.deserialize_ros1(raw, TYPE) for _, _, raw in bag.messages()]
    stamps = np.array([m.header.stamp.sec * 10**9 + m.header.stamp.nanosec  # type: ignore[attr-defined]
                       for m in messages])
    order = np.argsort(stamps, kind="stable")
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps[order])
    for field in ("position", "velocity", "effort"):
        truth = np.array([getattr(m, field) for m in messages])[order]
        np.testing.assert_array_equal(getattr(joint_log, field), truth)


def test_real_bag_without_messages(real_logs: Path, reader: Rosbag1Reader) -> None:
    path = real_logs / "ros1" / "rosbagjs_no-messages.bag"
    assert reader.inspect(path).topics == ()
    with pytest.raises(LogReadError, match="no sensor_msgs/JointState messages"):
        reader.read(path, ReadOptions())


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_round_trip_through_rosbags_writer(tmp_path: Path, reader: Rosbag1Reader,
                                           compression: str | None) -> None:
    stamps, pos, vel, eff = sweep(700)
    messages = [(int(t), joint_state(int(t), NAMES, pos[i], vel[i], eff[i], seq=i))
                for i, t in enumerate(stamps)]
    # A small chunk threshold: many chunks, so chunk boundaries are crossed.
    path = write_bag(tmp_path / "sweep.bag", {"/joint_states": messages},
                     compression=compression, chunk_threshold=8192)
    info = reader.inspect(path)
    assert info.storage == (compression or "none")
    assert info.topics[0].count == 700
    joint_log = reader.read(path, ReadOptions())
    assert joint_log.joint_names == NAMES
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, pos)
    np.testing.assert_array_equal(joint_log.velocity, vel)  # type: ignore[arg-type]
    np.testing.assert_array_equal(joint_log.effort, eff)  # type: ignore[arg-type]
    assert joint_log.source.storage == (compression or "none")
    assert joint_log.source.encoding == "ros1"


def test_multidof_topic_is_not_joint_data(tmp_path: Path, reader: Rosbag1Reader) -> None:
    stamps, pos, _, _ = sweep(20)
    multidof = ROS1.types["sensor_msgs/msg/MultiDOFJointState"](
        ROS1.types["std_msgs/msg/Header"](0, ROS1.types["builtin_interfaces/msg/Time"](1, 0), ""),
        ["x"], [], [], [],
    )
    raw = bytes(ROS1.serialize_ros1(multidof, "sensor_msgs/msg/MultiDOFJointState"))
    path = tmp_path / "mixed.bag"
    with Writer(path) as writer:
        other = writer.add_connection("/multi", "sensor_msgs/msg/MultiDOFJointState",
                                      typestore=ROS1)
        joints = writer.add_connection("/joints", TYPE, typestore=ROS1)
        for i, t in enumerate(stamps):
            writer.write(other, int(t), raw)
            writer.write(joints, int(t), joint_state(int(t), NAMES, pos[i]))
    types = {t.name: t.msgtype for t in reader.inspect(path).topics}
    assert types == {"/multi": "sensor_msgs/MultiDOFJointState", "/joints": "sensor_msgs/JointState"}
    joint_log = reader.read(path, ReadOptions())
    assert joint_log.source.topic == "/joints"
    np.testing.assert_array_equal(joint_log.position, pos)
    assert joint_log.velocity is None and joint_log.effort is None
    with pytest.raises(TopicError, match="/multi is sensor_msgs/MultiDOFJointState"):
        reader.read(path, ReadOptions(topic="/multi"))


def test_topic_choice(tmp_path: Path, reader: Rosbag1Reader) -> None:
    stamps, pos, _, _ = sweep(10)
    left = [(int(t), joint_state(int(t), NAMES, pos[i])) for i, t in enumerate(stamps)]
    right = [(int(t), joint_state(int(t), NAMES, -pos[i])) for i, t in enumerate(stamps)]
    path = write_bag(tmp_path / "two.bag", {"/left/joint_states": left,
                                            "/right/joint_states": right})
    with pytest.raises(TopicError, match=r"several JointState topics .*/left/joint_states, "
                                         r"/right/joint_states.*pick one with topic$"):
        reader.read(path, ReadOptions())
    chosen = reader.read(path, ReadOptions(topic="/right/joint_states"))
    np.testing.assert_array_equal(chosen.position, -pos)
    with pytest.raises(TopicError, match=r"/nope does not exist; topics: /left/joint_states "
                                         r"\(sensor_msgs/JointState, 10 messages\)"):
        reader.read(path, ReadOptions(topic="/nope"))


def test_partial_name_lists_from_two_publishers_are_merged(tmp_path: Path,
                                                           reader: Rosbag1Reader) -> None:
    # Arm joints at even milliseconds, gripper at odd ones; positions linear in time, so the
    # linear interpolation onto the common time base is exact up to rounding.
    t0 = 1_600_000_000 * 10**9
    arm = [(t0 + 2 * i * 10**6, joint_state(t0 + 2 * i * 10**6, ("a", "b"),
                                            np.array([0.001 * 2 * i, -0.002 * 2 * i])), "arm")
           for i in range(50)]
    grip = [(t0 + (2 * i + 1) * 10**6, joint_state(t0 + (2 * i + 1) * 10**6, ("g",),
                                                   np.array([0.5 + 0.01 * (2 * i + 1)])), "grip")
            for i in range(50)]
    path = write_bag(tmp_path / "partial.bag", {"/joint_states": arm + grip})
    assert reader.inspect(path).topics[0].count == 100
    joint_log = reader.read(path, ReadOptions())
    assert set(joint_log.joint_names) == {"a", "b", "g"}
    assert joint_log.counts.merged_messages == 100
    ms = (joint_log.stamps_ns - t0) / 1e6
    assert ms[0] == 1 and ms[-1] == 98  # the span where every joint has data
    col = joint_log.joint_names.index
    np.testing.assert_allclose(joint_log.position[:, col("a")], 0.001 * ms, atol=1e-12)
    np.testing.assert_allclose(joint_log.position[:, col("b")], -0.002 * ms, atol=1e-12)
    np.testing.assert_allclose(joint_log.position[:, col("g")], 0.5 + 0.01 * ms, atol=1e-12)


def test_zero_header_stamps_use_log_time(tmp_path: Path, reader: Rosbag1Reader) -> None:
    stamps, pos, _, _ = sweep(30)
    messages = [(int(t), joint_state(0, NAMES, pos[i])) for i, t in enumerate(stamps)]
    joint_log = reader.read(write_bag(tmp_path / "zero.bag", {"/js": messages}), ReadOptions())
    assert joint_log.time_source == "log"
    assert joint_log.counts.zero_stamps == 30
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)


def test_out_of_order_and_duplicate_messages(tmp_path: Path, reader: Rosbag1Reader) -> None:
    stamps, pos, _, _ = sweep(40)
    order = list(range(40))
    order[10], order[11] = order[11], order[10]  # header stamps out of order once
    log_times = stamps  # the recorder's clock is monotonic
    messages = [(int(log_times[j]), joint_state(int(stamps[i]), NAMES, pos[i]))
                for j, i in enumerate(order)]
    messages.append((int(stamps[-1]) + 1, joint_state(int(stamps[20]), NAMES, pos[20])))
    joint_log = reader.read(write_bag(tmp_path / "messy.bag", {"/js": messages}), ReadOptions())
    assert joint_log.counts.out_of_order >= 1
    assert joint_log.counts.duplicates == 1
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, pos)


def _unindex(path: Path) -> Path:
    """Set the bag header's index_pos to 0, as an interrupted recorder leaves it."""
    data = bytearray(path.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at : at + 8] = bytes(8)
    out = path.with_name("unindexed.bag")
    out.write_bytes(bytes(data))
    return out


def test_unindexed_bag_gives_a_reindex_hint(tmp_path: Path, reader: Rosbag1Reader) -> None:
    stamps, pos, _, _ = sweep(10)
    messages = [(int(t), joint_state(int(t), NAMES, pos[i])) for i, t in enumerate(stamps)]
    path = _unindex(write_bag(tmp_path / "ok.bag", {"/js": messages}))
    for call in (reader.inspect, lambda p: reader.read(p, ReadOptions())):
        with pytest.raises(LogReadError, match=r"not indexed.*rosbag reindex") as info:
            call(path)
        assert info.value.path == str(path)


def test_other_bag_versions_are_refused(tmp_path: Path, reader: Rosbag1Reader) -> None:
    path = tmp_path / "old.bag"
    path.write_bytes(b"#ROSBAG V1.2\n" + bytes(100))
    assert Rosbag1Reader.sniff(path, path.read_bytes()[:64])
    with pytest.raises(LogReadError, match=r"bag format 2\.0"):
        reader.inspect(path)


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_truncated_and_bit_flipped_copies(tmp_path: Path, reader: Rosbag1Reader,
                                          compression: str | None) -> None:
    stamps, pos, vel, _ = sweep(120, seed=4)
    messages = [(int(t), joint_state(int(t), NAMES, pos[i], vel[i], seq=i))
                for i, t in enumerate(stamps)]
    good = write_bag(tmp_path / "good.bag", {"/js": messages}, compression=compression,
                     chunk_threshold=4096)
    data = good.read_bytes()
    rng = np.random.default_rng(17)
    damaged = tmp_path / "damaged.bag"
    cuts = [13, 20, 100, len(data) // 3, len(data) // 2, len(data) - 200, len(data) - 1]
    copies: list[tuple[bytes, int | None]] = [(data[:cut], None) for cut in cuts]
    for _ in range(40):
        flipped = bytearray(data)
        at = int(rng.integers(len(data)))
        flipped[at] ^= 1 << int(rng.integers(8))
        copies.append((bytes(flipped), at))
    # Where the serialized messages sit in an uncompressed bag: a flip there changes joint data
    # undetectably (ROS 1 bags carry no checksums), a flip anywhere else must not.
    spans = []
    if compression is None:
        for _, blob in messages:
            start = data.index(blob)
            spans.append((start, start + len(blob)))
    errors = 0
    for copy, flipped_at in copies:
        damaged.write_bytes(copy)
        try:
            joint_log = reader.read(damaged, ReadOptions())
        except LogReadError as exc:
            assert exc.path == str(damaged)
            errors += 1
            continue
        assert flipped_at is not None, "a truncated bag must not read"
        assert joint_log.position.shape == (len(joint_log), len(joint_log.joint_names))
        assert np.all(np.diff(joint_log.stamps_ns) > 0)
        in_message = any(lo <= flipped_at < hi for lo, hi in spans)
        if compression == "bz2" or (compression is None and not in_message):
            # bz2 chunks carry a CRC (lz4 frames as rosbags writes them do not), and a flip
            # outside the messages (index, record headers) must not change joint data.
            assert joint_log.joint_names == NAMES
            np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
            np.testing.assert_array_equal(joint_log.position, pos)
    assert errors >= len(cuts)


def test_sniff_only_claims_ros1_magic(tmp_path: Path) -> None:
    assert Rosbag1Reader.sniff(tmp_path / "x.bag", b"#ROSBAG V2.0\nrest")
    assert not Rosbag1Reader.sniff(tmp_path / "x.bag", b"SQLite format 3\x00")
    assert not Rosbag1Reader.sniff(tmp_path / "x.bag", b"\x89MCAP0\r\n")


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_raw_message_walk_matches_rosbags(tmp_path: Path, compression: str | None) -> None:
    # Two publishers on one topic plus another topic, many small chunks, log times that go
    # back and forth: the walk must give exactly rosbags' (time, bytes) sequence.
    from lcest.formats.rosbag1 import _opened, raw_messages

    rng = np.random.default_rng(12)
    stamps, pos, _, _ = sweep(600)
    jitter = rng.permutation(600) * 1000
    messages: dict[str, list[tuple[Any, ...]]] = {"/js": [], "/other": []}
    for i, t in enumerate(stamps):
        raw = joint_state(int(t), NAMES, pos[i], seq=i)
        log_time = int(t) + int(jitter[i])
        if i % 5 == 0:
            messages["/other"].append((log_time, raw))
        else:
            messages["/js"].append((log_time, raw, "left" if i % 2 else "right"))
    path = write_bag(tmp_path / "walk.bag", messages, compression=compression,
                     chunk_threshold=2048)
    with _opened(path) as bag, Reader(path) as truth:
        assert len(truth.chunk_infos) > 10
        for topic in ("/js", "/other"):
            connections = [c for c in bag.connections if c.topic == topic]
            log_ns, blobs = raw_messages(bag, connections)
            expected = [(t, bytes(raw)) for _, t, raw in truth.messages(
                connections=[c for c in truth.connections if c.topic == topic])]
            assert list(zip(log_ns.tolist(), blobs, strict=True)) == expected


@pytest.mark.parametrize("compression", [None, "lz4"])
def test_walk_keeps_rosbags_order_for_equal_times_and_overlapping_chunks(
        tmp_path: Path, compression: str | None) -> None:
    # Log times repeat (10 messages per ms) across two publishers of one topic, and every 50th
    # message is stamped 0.2 s late, so chunks overlap in time and ties fall across chunk
    # boundaries: rosbags breaks ties by connection, then by index record order.
    from lcest.formats.rosbag1 import _opened, raw_message_groups, raw_messages

    stamps, pos, _, _ = sweep(900)
    log_times = stamps[0] + (np.arange(900) // 10) * 1_000_000
    log_times[::50] += 200_000_000
    messages: dict[str, list[tuple[Any, ...]]] = {"/js": [], "/other": []}
    for i in range(900):
        raw = joint_state(int(stamps[i]), NAMES, pos[i], seq=i)
        if i % 7 == 0:
            messages["/other"].append((int(log_times[i]), raw))
        messages["/js"].append((int(log_times[i]), raw, "left" if i % 3 else "right"))
    path = write_bag(tmp_path / "ties.bag", messages, compression=compression,
                     chunk_threshold=3000)
    with _opened(path) as bag, Reader(path) as truth:
        assert len(truth.chunk_infos) > 20
        for topics in (["/js"], ["/js", "/other"], ["/other"]):
            connections = [c for c in bag.connections if c.topic in topics]
            expected = [(t, bytes(raw)) for _, t, raw in truth.messages(
                connections=[c for c in truth.connections if c.topic in topics])]
            log_ns, blobs = raw_messages(bag, connections)
            assert list(zip(log_ns.tolist(), blobs, strict=True)) == expected
            groups = list(raw_message_groups(bag, connections, 64))
            assert [len(b) for _, b in groups[:-1]] == [64] * (len(groups) - 1)
            joined = [(t, b) for times, group in groups
                      for t, b in zip(times.tolist(), group, strict=True)]
            assert joined == expected


def test_index_is_kept_per_index_record_not_per_message(tmp_path: Path) -> None:
    # rosbags keeps one tuple per message; the compact index one row per (chunk, connection).
    from lcest.formats.rosbag1 import _opened

    stamps, pos, _, _ = sweep(3000)
    messages = [(int(t), joint_state(int(t), NAMES, pos[i])) for i, t in enumerate(stamps)]
    path = write_bag(tmp_path / "many.bag", {"/js": messages}, chunk_threshold=20_000)
    with _opened(path) as bag, Reader(path) as truth:
        chunks = len(truth.chunk_infos)
        assert 10 < chunks < 300
        assert len(bag.summary.conn) == chunks
        assert sum(truth.indexes[c.id].__len__() for c in truth.connections) == 3000
        assert [c.msgcount for c in bag.connections] == [c.msgcount for c in truth.connections]
        assert not any(bag.reader.indexes.values())

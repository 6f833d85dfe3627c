"""Bare mcap reader: files written with mcap's and mcap-ros2's own writers, compared exactly."""

from __future__ import annotations

import io
import itertools
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats import ReadOptions, detect_reader, inspect_log, read_log
from lcest.formats.mcap import (
    MAGIC,
    McapChannel,
    McapReader,
    McapStream,
    RawMessages,
    decode_joint_messages,
)
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer
from rosbags.typesys import Stores, get_typestore

from lcest.errors import LogReadError, TopicError

JOINT_STATE_2 = "sensor_msgs/msg/JointState"
JOINT_STATE_1 = "sensor_msgs/JointState"


@dataclass
class Truth:
    """What a fixture wrote: header stamps and log times (ns) and the arrays."""

    names: tuple[str, ...]
    header_ns: np.ndarray
    log_ns: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray


def make_truth(n: int = 50, k: int = 3, seed: int = 0) -> Truth:
    rng = np.random.default_rng(seed)
    header = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(900_000, 1_100_000, n))
    log_ns = header + rng.integers(10_000, 90_000, n)  # the recorder sees each message later
    return Truth(
        names=tuple(f"joint_{i}" for i in range(k)),
        header_ns=header.astype(np.int64),
        log_ns=log_ns.astype(np.int64),
        position=rng.normal(size=(n, k)),
        velocity=rng.normal(size=(n, k)),
        effort=rng.normal(size=(n, k)),
    )


def msgdef(version: int) -> str:
    store = get_typestore(Stores.ROS2_HUMBLE if version == 2 else Stores.ROS1_NOETIC)
    return store.generate_msgdef(JOINT_STATE_2, ros_version=version)[0]


def write_cdr(path: Path, truth: Truth, topic: str = "/joint_states", **options: Any) -> None:
    """ROS 2 JointState through mcap-ros2's writer (cdr, ros2msg schema)."""
    with path.open("wb") as handle:
        writer = Ros2Writer(handle, **options)
        schema = writer.register_msgdef(JOINT_STATE_2, msgdef(2))
        for i in range(len(truth.log_ns)):
            sec, nsec = divmod(int(truth.header_ns[i]), 1_000_000_000)
            writer.write_message(
                topic,
                schema,
                {
                    "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "base"},
                    "name": list(truth.names),
                    "position": truth.position[i].tolist(),
                    "velocity": truth.velocity[i].tolist(),
                    "effort": truth.effort[i].tolist(),
                },
                log_time=int(truth.log_ns[i]),
            )
        writer.finish()


def ros1_payloads(truth: Truth) -> list[bytes]:
    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    out = []
    for i in range(len(truth.log_ns)):
        sec, nsec = divmod(int(truth.header_ns[i]), 1_000_000_000)
        message = types[JOINT_STATE_2](
            header=types["std_msgs/msg/Header"](
                seq=i, stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                frame_id="base",
            ),
            name=list(truth.names),
            position=truth.position[i].copy(),
            velocity=truth.velocity[i].copy(),
            effort=truth.effort[i].copy(),
        )
        out.append(bytes(store.serialize_ros1(message, JOINT_STATE_2)))
    return out


def json_payloads(truth: Truth, ros1_names: bool = False) -> list[bytes]:
    sec_key, nsec_key = ("secs", "nsecs") if ros1_names else ("sec", "nanosec")
    out = []
    for i in range(len(truth.log_ns)):
        sec, nsec = divmod(int(truth.header_ns[i]), 1_000_000_000)
        out.append(json.dumps({
            "header": {"stamp": {sec_key: sec, nsec_key: nsec}, "frame_id": "base"},
            "name": list(truth.names),
            "position": truth.position[i].tolist(),
            "velocity": truth.velocity[i].tolist(),
            "effort": truth.effort[i].tolist(),
        }).encode())
    return out


def write_raw(path: Path, channels: list[dict[str, Any]], **options: Any) -> None:
    """Channels given as dicts: topic, message_encoding, schema (name, encoding, data) or None,
    payloads and log_ns; written interleaved in log-time order with mcap's own writer."""
    with path.open("wb") as handle:
        writer = McapWriter(handle, **options)
        writer.start(profile="", library="lcest-tests")
        events: list[tuple[int, int, bytes]] = []
        for spec in channels:
            schema_id = 0
            if spec.get("schema") is not None:
                name, encoding, data = spec["schema"]
                schema_id = writer.register_schema(name=name, encoding=encoding, data=data)
            channel_id = writer.register_channel(
                topic=spec["topic"], message_encoding=spec["message_encoding"], schema_id=schema_id
            )
            events.extend((int(t), channel_id, p) for t, p in zip(spec["log_ns"], spec["payloads"]))
        for log_time, channel_id, payload in sorted(events, key=lambda e: e[0]):
            writer.add_message(channel_id=channel_id, log_time=log_time, data=payload,
                               publish_time=log_time)
        writer.finish()


def joint_channel(truth: Truth, encoding: str, topic: str = "/joint_states") -> dict[str, Any]:
    if encoding == "ros1":
        return {"topic": topic, "message_encoding": MessageEncoding.ROS1,
                "schema": (JOINT_STATE_1, SchemaEncoding.ROS1, msgdef(1).encode()),
                "payloads": ros1_payloads(truth), "log_ns": truth.log_ns}
    if encoding == "json":
        schema = json.dumps({"type": "object", "title": JOINT_STATE_2}).encode()
        return {"topic": topic, "message_encoding": MessageEncoding.JSON,
                "schema": (JOINT_STATE_2, SchemaEncoding.JSONSchema, schema),
                "payloads": json_payloads(truth), "log_ns": truth.log_ns}
    raise ValueError(encoding)


def protobuf_channel(n: int = 20) -> dict[str, Any]:
    return {"topic": "/camera/meta", "message_encoding": MessageEncoding.Protobuf,
            "schema": ("foxglove.CameraCalibration", SchemaEncoding.Protobuf, b"\x0a\x05hello"),
            "payloads": [bytes([8, i]) for i in range(n)],
            "log_ns": 1_700_000_000_000_000_000 + np.arange(n) * 5_000_000}


def assert_same(joint_log: Any, truth: Truth, time: str = "header", extras: bool = True) -> None:
    expected = truth.header_ns if time == "header" else truth.log_ns
    order = np.argsort(expected, kind="stable")
    assert joint_log.joint_names == truth.names
    np.testing.assert_array_equal(joint_log.stamps_ns, expected[order])
    np.testing.assert_array_equal(joint_log.position, truth.position[order])
    if extras:
        np.testing.assert_array_equal(joint_log.velocity, truth.velocity[order])
        np.testing.assert_array_equal(joint_log.effort, truth.effort[order])


# ------------------------------------------------------------------------------------------
# Round trips per encoding


def test_cdr_round_trip_is_exact(tmp_path: Path) -> None:
    truth = make_truth(n=120, seed=1)
    path = tmp_path / "cdr.mcap"
    write_cdr(path, truth, chunk_size=2048)  # several chunks
    assert McapReader.sniff(path, path.read_bytes()[:64])
    assert isinstance(detect_reader(path), McapReader)
    joint_log = read_log(path)
    assert_same(joint_log, truth)
    assert joint_log.time_source == "header"
    assert joint_log.source.format == "mcap"
    assert joint_log.source.topic == "/joint_states"
    assert joint_log.source.encoding == "cdr"
    assert_same(read_log(path, ReadOptions(time_source="log")), truth, time="log")
    info = inspect_log(path)
    assert info.format == "mcap"
    assert [(t.name, t.msgtype, t.count, t.encoding) for t in info.topics] == [
        ("/joint_states", JOINT_STATE_2, 120, "cdr")
    ]
    assert info.warnings == ()


def test_angle_unit_deg_converts_positions(tmp_path: Path) -> None:
    truth = make_truth(n=10, seed=2)
    path = tmp_path / "deg.mcap"
    write_cdr(path, truth)
    joint_log = read_log(path, ReadOptions(angle_unit="deg"))
    np.testing.assert_array_equal(joint_log.position, np.deg2rad(truth.position))


@pytest.mark.parametrize("compression", [CompressionType.NONE, CompressionType.LZ4,
                                         CompressionType.ZSTD])
def test_ros1_encoding_round_trip(tmp_path: Path, compression: CompressionType) -> None:
    truth = make_truth(n=80, seed=3)
    path = tmp_path / "ros1.mcap"
    write_raw(path, [joint_channel(truth, "ros1")], compression=compression, chunk_size=1500)
    joint_log = read_log(path)
    assert_same(joint_log, truth)
    assert joint_log.source.encoding == "ros1"
    (topic,) = inspect_log(path).topics
    assert (topic.msgtype, topic.count, topic.encoding) == (JOINT_STATE_1, 80, "ros1")


@pytest.mark.parametrize("ros1_names", [False, True])
def test_json_round_trip(tmp_path: Path, ros1_names: bool) -> None:
    truth = make_truth(n=40, seed=4)
    path = tmp_path / "json.mcap"
    channel = joint_channel(truth, "json")
    channel["payloads"] = json_payloads(truth, ros1_names=ros1_names)
    write_raw(path, [channel])
    joint_log = read_log(path)
    assert_same(joint_log, truth)  # json floats use repr: exact
    assert joint_log.source.encoding == "json"


def test_schemaless_json_joint_state_is_recognised(tmp_path: Path) -> None:
    truth = make_truth(n=15, seed=5)
    path = tmp_path / "bare.mcap"
    channel = joint_channel(truth, "json")
    channel["schema"] = None
    other = {"topic": "/status", "message_encoding": "json", "schema": None,
             "payloads": [b'{"ok": true}'] * 3, "log_ns": truth.log_ns[:3]}
    write_raw(path, [channel, other])
    topics = {t.name: t for t in inspect_log(path).topics}
    assert topics["/joint_states"].msgtype == JOINT_STATE_2
    assert topics["/status"].msgtype == ""
    assert_same(read_log(path), truth)


def test_json_message_that_is_not_joint_state_is_an_error(tmp_path: Path) -> None:
    truth = make_truth(n=5, seed=6)
    channel = joint_channel(truth, "json")
    channel["payloads"][3] = b'{"name": ["a"], "position": [1.0, 2.0]}'
    path = tmp_path / "badjson.mcap"
    write_raw(path, [channel])
    with pytest.raises(LogReadError, match=r"message 3 is not a JSON JointState"):
        read_log(path)


# ------------------------------------------------------------------------------------------
# Channels lcest cannot decode


def test_protobuf_channel_beside_joint_states_is_skipped_with_warning(tmp_path: Path) -> None:
    truth = make_truth(n=30, seed=7)
    path = tmp_path / "mixed.mcap"
    write_raw(path, [joint_channel(truth, "ros1"), protobuf_channel()], chunk_size=700)
    info = inspect_log(path)
    assert {t.name: t.encoding for t in info.topics} == {
        "/joint_states": "ros1", "/camera/meta": "protobuf"
    }
    assert any("/camera/meta" in w and "protobuf" in w for w in info.warnings)
    joint_log = read_log(path)
    assert_same(joint_log, truth)
    assert any("/camera/meta" in w for w in joint_log.warnings)


def test_joint_state_topic_in_unsupported_encoding_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "cbor.mcap"
    write_raw(path, [{"topic": "/joint_states", "message_encoding": "cbor",
                      "schema": (JOINT_STATE_2, "", b""), "payloads": [b"\xa0"] * 4,
                      "log_ns": np.arange(4) + 10}])
    with pytest.raises(LogReadError, match=r"topic /joint_states cannot be decoded: .*cbor"):
        read_log(path)


def test_garbage_joint_state_schema_is_refused(tmp_path: Path) -> None:
    truth = make_truth(n=4, seed=8)
    channel = joint_channel(truth, "ros1")
    channel["schema"] = (JOINT_STATE_1, SchemaEncoding.ROS1, b"NOT A }{ DEFINITION")
    path = tmp_path / "garbage.mcap"
    write_raw(path, [channel])
    with pytest.raises(LogReadError, match=r"cannot be decoded: its schema does not parse"):
        read_log(path)


def test_joint_state_schema_with_other_fields_is_refused(tmp_path: Path) -> None:
    truth = make_truth(n=4, seed=9)
    channel = joint_channel(truth, "ros1")
    channel["schema"] = (JOINT_STATE_1, SchemaEncoding.ROS1, b"float64[] position\n")
    path = tmp_path / "odd.mcap"
    write_raw(path, [channel])
    with pytest.raises(LogReadError, match=r"not the standard sensor_msgs/JointState"):
        read_log(path)


@pytest.mark.parametrize(
    ("name", "match"),
    [
        ("pjplugins_test_unsupported_encoding.mcap", "/proto/data"),
        ("pjplugins_test_bad_schema.mcap", "/bad/data"),
    ],
)
def test_real_files_without_joint_state(real_logs: Path, name: str, match: str) -> None:
    path = real_logs / "mcap" / name
    info = inspect_log(path)
    assert len(info.topics) == 2
    assert any(match in w for w in info.warnings)
    with pytest.raises(LogReadError, match="no sensor_msgs/JointState topic") as caught:
        read_log(path)
    assert caught.value.path == str(path)


@pytest.mark.parametrize("right_joints", [2, 3])  # 3: equal-length messages share chunks
def test_topic_choice(tmp_path: Path, right_joints: int) -> None:
    left, right = make_truth(n=20, seed=10), make_truth(n=25, k=right_joints, seed=11)
    path = tmp_path / "two.mcap"
    write_raw(path, [joint_channel(left, "ros1", "/left/joint_states"),
                     joint_channel(right, "ros1", "/right/joint_states")], chunk_size=900)
    with pytest.raises(TopicError, match="several JointState topics"):
        read_log(path)
    assert_same(read_log(path, ReadOptions(topic="/right/joint_states")), right)
    with pytest.raises(TopicError, match=r"/nope does not exist; topics: /left/joint_states"):
        read_log(path, ReadOptions(topic="/nope"))


# ------------------------------------------------------------------------------------------
# Files without a summary, truncated and corrupt files


def test_unchunked_file_with_summary(tmp_path: Path) -> None:
    truth = make_truth(n=30, seed=12)
    path = tmp_path / "flat.mcap"
    write_raw(path, [joint_channel(truth, "ros1")], use_chunking=False)
    assert_same(read_log(path), truth)
    assert inspect_log(path).topics[0].count == 30


NO_SUMMARY = {"index_types": IndexType.NONE, "repeat_channels": False, "repeat_schemas": False,
              "use_statistics": False, "use_summary_offsets": False}


def test_streamed_file_with_two_joint_state_topics(tmp_path: Path) -> None:
    left, right = make_truth(n=20, seed=20), make_truth(n=30, k=2, seed=21)
    path = tmp_path / "two.mcap"
    write_raw(path, [joint_channel(left, "ros1", "/left"), joint_channel(right, "json", "/right"),
                     protobuf_channel()], chunk_size=600, **NO_SUMMARY)
    assert {t.name: t.count for t in inspect_log(path).topics} == {
        "/left": 20, "/right": 30, "/camera/meta": 20
    }
    assert_same(read_log(path, ReadOptions(topic="/right")), right)
    assert_same(read_log(path, ReadOptions(topic="/left")), left)


def test_file_without_summary_is_streamed(tmp_path: Path) -> None:
    truth = make_truth(n=30, seed=13)
    path = tmp_path / "nosummary.mcap"
    write_raw(path, [joint_channel(truth, "ros1")], index_types=IndexType.NONE,
              repeat_channels=False, repeat_schemas=False, use_statistics=False,
              use_summary_offsets=False, chunk_size=500)
    joint_log = read_log(path)
    assert_same(joint_log, truth)
    assert joint_log.warnings == ()  # a file without summary is valid, nothing to warn about
    assert inspect_log(path).topics[0].count == 30


def good_file(tmp_path: Path, n: int = 60, chunk_size: int = 1200) -> tuple[Path, Truth, bytes]:
    truth = make_truth(n=n, seed=14)
    path = tmp_path / "good.mcap"
    write_cdr(path, truth, chunk_size=chunk_size)
    return path, truth, path.read_bytes()


def check_partial(joint_log: Any, truth: Truth) -> int:
    """Every sample read must be one that was written; returns how many were read."""
    index = np.searchsorted(truth.header_ns, joint_log.stamps_ns)
    assert (index < len(truth.header_ns)).all()
    np.testing.assert_array_equal(truth.header_ns[index], joint_log.stamps_ns)
    np.testing.assert_array_equal(truth.position[index], joint_log.position)
    return len(joint_log)


def test_truncated_copies_read_their_complete_part_with_a_warning(tmp_path: Path) -> None:
    _path, truth, data = good_file(tmp_path)
    cut_path = tmp_path / "cut.mcap"
    lengths = sorted({*np.linspace(9, len(data) - 1, 40).astype(int).tolist(), len(data) - 1})
    partial_reads = 0
    for length in lengths:
        cut_path.write_bytes(data[:length])
        try:
            joint_log = read_log(cut_path)
        except LogReadError as exc:
            assert exc.path == str(cut_path)
            continue
        read = check_partial(joint_log, truth)
        if read < len(truth.header_ns):
            partial_reads += 1
            note = next(w for w in joint_log.warnings if "truncated" in w)
            assert f"read the {read} messages" in note
    assert partial_reads > 3  # the cuts inside the data section did give partial reads


def test_truncated_inside_summary_reads_everything(tmp_path: Path) -> None:
    _path, truth, data = good_file(tmp_path)
    cut_path = tmp_path / "cut.mcap"
    cut_path.write_bytes(data[:-20])  # footer and end magic gone, data section complete
    assert_same(read_log(cut_path), truth)


def test_bit_flips_give_the_right_data_or_an_error(tmp_path: Path) -> None:
    _path, truth, data = good_file(tmp_path, n=40, chunk_size=900)
    rng = np.random.default_rng(15)
    flipped = tmp_path / "flipped.mcap"
    errors = 0
    for offset in rng.choice(np.arange(8, len(data)), size=120, replace=False).tolist():
        corrupt = bytearray(data)
        corrupt[offset] ^= 1 << int(rng.integers(8))
        flipped.write_bytes(bytes(corrupt))
        try:
            joint_log = read_log(flipped)
        except LogReadError as exc:
            assert exc.path == str(flipped)
            errors += 1
            continue
        assert_same(joint_log, truth)
    assert errors > 10


def test_chunk_crc_mismatch_is_an_error(tmp_path: Path) -> None:
    truth = make_truth(n=20, seed=16)
    path = tmp_path / "plain.mcap"
    write_raw(path, [joint_channel(truth, "ros1")], compression=CompressionType.NONE)
    data = bytearray(path.read_bytes())
    # Change one float64 of a position inside the (uncompressed) chunk.
    needle = truth.position[5].tobytes()[:8]
    at = bytes(data).index(needle)
    data[at] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(LogReadError, match="CRC"):
        read_log(path)


def test_ros2idl_schema_is_skipped_with_a_reason(tmp_path: Path) -> None:
    truth = make_truth(n=6, seed=17)
    channel = joint_channel(truth, "ros1")
    idl = {"topic": "/idl", "message_encoding": "cdr", "schema": ("pkg/msg/Thing", "ros2idl",
           b"module pkg { struct Thing { double x; }; };"), "payloads": [b"\0" * 12] * 2,
           "log_ns": truth.log_ns[:2]}
    path = tmp_path / "idl.mcap"
    write_raw(path, [channel, idl])
    info = inspect_log(path)
    assert any("/idl" in w and "'ros2idl' is not supported" in w for w in info.warnings)
    assert_same(read_log(path), truth)


def test_not_mcap_and_empty_data(tmp_path: Path) -> None:
    path = tmp_path / "fake.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    with pytest.raises(LogReadError, match="corrupt"):
        read_log(path)
    empty = tmp_path / "empty.mcap"
    buffer = io.BytesIO()
    writer = McapWriter(buffer)
    writer.start()
    writer.finish()
    empty.write_bytes(buffer.getvalue())
    with pytest.raises(LogReadError, match="no sensor_msgs/JointState messages"):
        read_log(empty)


def test_random_damage_never_escapes_as_another_exception(tmp_path: Path) -> None:
    """Several changed bytes, sometimes also cut short: a read or a LogReadError, nothing else."""
    truth = make_truth(n=40, seed=18)
    sources = []
    for name, options in (("zstd", {}), ("lz4", {"compression": CompressionType.LZ4}),
                          ("flat", {"use_chunking": False})):
        path = tmp_path / f"{name}.mcap"
        write_raw(path, [joint_channel(truth, "ros1"), protobuf_channel(),
                         joint_channel(truth, "json", "/json_states")], chunk_size=700, **options)
        sources.append(path.read_bytes())
    rng = np.random.default_rng(19)
    damaged = tmp_path / "damaged.mcap"
    for attempt in range(150):
        data = bytearray(sources[attempt % len(sources)])
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(8, len(data)))] = int(rng.integers(256))
        if rng.random() < 0.3:
            data = data[: int(rng.integers(8, len(data)))]
        damaged.write_bytes(bytes(data))
        for topic in ("/joint_states", "/json_states"):
            try:
                joint_log = read_log(damaged, ReadOptions(topic=topic))
            except LogReadError:
                continue
            assert len(joint_log) > 0


# ------------------------------------------------------------------------------------------
# A file still being written, fed piece by piece (lcest estimate --follow): McapStream


def _feed_in_pieces(stream: McapStream, data: bytes, seed: int) -> RawMessages:
    rng = np.random.default_rng(seed)
    cuts = np.unique(np.concatenate([[0, len(data)], rng.integers(1, len(data), 40)])).tolist()
    out = RawMessages()
    for lo, hi in itertools.pairwise(cuts):
        got = stream.feed(data[lo:hi])
        out.channel += got.channel
        out.log_ns += got.log_ns
        out.data += got.data
    return out


@pytest.mark.parametrize("chunk_size", [1200, None])  # None: no chunks, one record a message
def test_stream_fed_in_pieces_gives_every_message_exactly(tmp_path: Path,
                                                          chunk_size: int | None) -> None:
    truth = make_truth(n=60, seed=15)
    path = tmp_path / "growing.mcap"
    options = {"chunk_size": chunk_size} if chunk_size else {"use_chunking": False}
    write_raw(path, [joint_channel(truth, "ros1"), protobuf_channel(20)], **options)
    data = path.read_bytes()
    chosen: list[McapChannel] = []

    def select(channel: McapChannel) -> bool:
        if channel.topic != "/joint_states":
            return False
        chosen.append(channel)
        return True

    stream = McapStream("growing.mcap", select)
    messages = _feed_in_pieces(stream, data, seed=16)
    assert stream.finished
    assert 0 < stream.pending_bytes < len(data)  # the summary after DataEnd is left unread
    assert stream.feed(b"more") == RawMessages()
    np.testing.assert_array_equal(np.array(messages.log_ns), truth.log_ns)
    channels = {c.topic: c for c in stream.channels.values()}
    assert channels["/joint_states"].count == 60 and channels["/joint_states"].problem is None
    assert channels["/camera/meta"].count == 20 and "protobuf" in str(channels["/camera/meta"].problem)
    assert len(chosen) == 60 and chosen[-1].count == 60  # select sees each message's count
    batches, _slow = decode_joint_messages(
        "growing.mcap", "/joint_states", [channels["/joint_states"]], messages
    )
    assert [b.names for b in batches] == [truth.names]
    np.testing.assert_array_equal(batches[0].header_ns, truth.header_ns)
    np.testing.assert_array_equal(batches[0].position, truth.position)
    np.testing.assert_array_equal(batches[0].velocity, truth.velocity)


def test_stream_refusals_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(LogReadError, match=r"x\.mcap: does not start with the mcap magic"):
        McapStream("x.mcap", lambda _c: True).feed(b"time,joint1\n")
    # A message record (opcode 5) on a channel that was never defined.
    body = struct.pack("<HIQQ", 7, 0, 1_700_000_000_000_000_000, 0) + b"payload"
    message = struct.pack("<BQ", 5, len(body)) + body
    with pytest.raises(LogReadError, match=r"x\.mcap: the message at byte 8 refers to undefined "
                                           r"channel 7"):
        McapStream("x.mcap", lambda _c: True).feed(MAGIC + message)
    waiting = McapStream("x.mcap", lambda _c: True)
    assert waiting.feed(MAGIC + message[:-3]) == RawMessages()  # cut off: waits for the rest
    assert waiting.pending_bytes == len(message) - 3 and not waiting.finished
    _path, _truth, data = good_file(tmp_path)
    damaged = bytearray(data)
    damaged[len(MAGIC)] = 0x06  # the header record now claims to be a chunk
    with pytest.raises(LogReadError, match=r"x\.mcap: malformed chunk record"):
        McapStream("x.mcap", lambda _c: True).feed(bytes(damaged))

    def refuse(channel: McapChannel) -> bool:
        raise TopicError("x.mcap", f"not {channel.topic}")

    with pytest.raises(TopicError, match="not /joint_states"):
        McapStream("x.mcap", refuse).feed(data)


def test_real_ros2_bag_mcap_file_read_bare(real_logs: Path) -> None:
    """The .mcap inside a real ROS 2 bag (94 message types), opened as a bare file: every schema
    parses, JointState is found (not MultiDOFJointState) and matches the ROS 2 bag reader."""
    folder = real_logs / "ros2" / "rosbagsrs_test_bag_mcap"
    path = folder / "test_bag_mcap.mcap"
    assert isinstance(detect_reader(path), McapReader)
    info = inspect_log(path)
    assert info.warnings == ()
    assert len(info.topics) > 90
    joint_log = read_log(path)
    assert joint_log.source.topic == "/test/sensor_msgs/joint_state"
    assert joint_log.joint_names == ("joint1", "joint2", "joint3")
    from_bag = read_log(folder)
    np.testing.assert_array_equal(joint_log.stamps_ns, from_bag.stamps_ns)
    np.testing.assert_array_equal(joint_log.position, from_bag.position)
    np.testing.assert_array_equal(joint_log.velocity, from_bag.velocity)
    np.testing.assert_array_equal(joint_log.effort, from_bag.effort)

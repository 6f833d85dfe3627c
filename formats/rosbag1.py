"""ROS 1 bags (format 2.0, plain or with bz2/lz4-compressed chunks) via rosbags.

rosbags hands us the raw serialized messages of the chosen topic; `decode_joint_states` decodes
them in bulk.  Every failure of rosbags or of the decompressors (a truncated, bit-flipped or
unindexed bag) is re-raised as `LogReadError` naming the file and what to do.
"""

from __future__ import annotations

import heapq
import logging
import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np
from lcest.formats.base import (
    LogInfo,
    RawChunk,
    ReadOptions,
    TopicInfo,
    choose_topic,
    describe_damage,
    is_joint_state,
)
from lcest.formats.jointstate import decode_joint_states, normalise_decoded
from numpy.typing import NDArray

from lcest.errors import LcestError, LogReadError
from lcest.jointlog import JointLog, LogSource, NormalisationCounts

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.rosbag1 import Reader

log = logging.getLogger(__name__)

#: The first line of every ROS 1 bag; only version 2.0 is readable.
MAGIC = b"#ROSBAG V"
MAGIC_V2 = b"#ROSBAG V2.0\n"

# What rosbags and the chunk decompressors raise on damaged input.  rosbags also uses bare
# ``assert`` on index records, so AssertionError belongs here; lz4 raises RuntimeError.
_DAMAGE = (
    KeyError, IndexError, struct.error, ValueError, AssertionError, EOFError, OSError,
    UnicodeDecodeError, RuntimeError, OverflowError, TypeError, MemoryError,
)


def ros1_type_name(msgtype: str) -> str:
    """rosbags' ``sensor_msgs/msg/JointState`` as the bag spells it: ``sensor_msgs/JointState``."""
    parts = msgtype.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return f"{parts[0]}/{parts[2]}"
    return msgtype


def _explain(exc: BaseException) -> str:
    """One line saying what is wrong with the bag and what to do."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    lowered = text.lower()
    if "not indexed" in lowered:
        return (
            "the ROS 1 bag is not indexed (the recording was probably interrupted); run "
            "`rosbag reindex` on it and read the reindexed bag"
        )
    if "magic" in lowered or "version" in lowered:
        return f"not a readable ROS 1 bag ({text}); lcest reads bag format 2.0"
    return (
        f"cannot read the ROS 1 bag: {describe_damage(exc)}; the file is truncated or "
        "corrupt: if the recording was interrupted `rosbag reindex` may recover it, otherwise "
        "record or copy it again"
    )


@contextmanager
def _opened(path: Path) -> Iterator[Reader]:
    """An open rosbags ROS 1 reader; every rosbags failure becomes `LogReadError`."""
    from rosbags.rosbag1 import Reader, ReaderError

    try:
        reader = Reader(path)
        reader.open()
    except LcestError:
        raise
    except (ReaderError, *_DAMAGE) as exc:
        raise LogReadError(path, _explain(exc)) from None
    try:
        yield reader
    except LcestError:
        raise
    except (ReaderError, *_DAMAGE) as exc:
        raise LogReadError(path, _explain(exc)) from None
    finally:
        try:
            reader.close()
        except (ReaderError, *_DAMAGE):
            log.debug("%s: closing the bag failed", path, exc_info=True)


def _chunk_compression(reader: Reader) -> str | None:
    """``none``, ``bz2``, ``lz4`` (or ``bz2+lz4``): how the bag's chunks are compressed."""
    from rosbags.rosbag1 import reader as rosbag1_reader

    names = {
        name
        for chunk in reader.chunks.values()
        for name, function in rosbag1_reader.decompressors.items()
        if function is chunk.decompressor
    }
    return "+".join(sorted(names)) if names else None


def _index_disagreement(reader: Reader, connections: list[Connection]) -> str | None:
    """How the chunk infos and the message index disagree on these connections, if they do.

    Each chunk info counts the messages of every connection in its chunk; the index records list
    them one by one.  A damaged index record (for example a flipped connection id) silently drops
    messages from rosbags' view, so the two counts are compared.
    """
    wanted = {c.id for c in connections}
    in_chunks = sum(
        count for info in reader.chunk_infos for conn, count in info.connection_counts.items()
        if conn in wanted
    )
    indexed = sum(len(reader.indexes.get(c.id, ())) for c in connections)
    if in_chunks == indexed:
        return None
    return f"the chunk infos count {in_chunks} messages but the index lists {indexed}"


_U32 = struct.Struct("<I")
# Header fields as they appear in a record header: uint32 field length, "name=", value.
_CONN_FIELD = struct.Struct("<I5sI")
_TIME_FIELD = struct.Struct("<I5sII")
_OP_MESSAGE_FIELD = b"\x04\x00\x00\x00op=\x02"  # header field "op" = message data (length 4)
_OP_CONNECTION_FIELD = b"\x04\x00\x00\x00op=\x07"


def raw_messages(reader: Reader, connections: list[Connection]) -> tuple[
    NDArray[np.int64], list[bytes]
]:
    """Log times and raw bytes of the messages of ``connections``, in rosbags' order.

    The same walk as rosbags' ``Reader.messages`` (its index, merged by time; one decompressed
    chunk cached at a time), but each message record is checked with three substring tests on
    its header (op = message data, the connection id, the indexed time) instead of building a
    dict of header fields: that parse is most of rosbags' per-message cost.
    """
    for times, blobs in raw_message_groups(reader, connections, None):
        return times, blobs
    return np.zeros(0, dtype=np.int64), []


def raw_message_groups(
    reader: Reader, connections: list[Connection], size: int | None
) -> Iterator[tuple[NDArray[np.int64], list[bytes]]]:
    """`raw_messages` in groups of ``size`` messages (None: one group), in the same order."""
    from rosbags.rosbag1 import ReaderError

    indexes = [reader.indexes[c.id] for c in connections]
    entries = indexes[0] if len(indexes) == 1 else heapq.merge(*indexes)
    conn_fields = [_CONN_FIELD.pack(9, b"conn=", c.id) for c in connections]
    single_conn = conn_fields[0] if len(conn_fields) == 1 else None
    time_field = _TIME_FIELD.pack
    bio = reader.bio
    assert bio is not None
    unpack = _U32.unpack_from
    times: list[int] = []
    blobs: list[bytes] = []
    add_time, add_blob = times.append, blobs.append
    chunk_pos = -1
    data = b""
    for time_ns, pos, offset in entries:
        if pos != chunk_pos:
            chunk = reader.chunks[pos]
            bio.seek(chunk.datapos)
            compressed = bio.read(chunk.datasize)
            if len(compressed) != chunk.datasize:
                raise ReaderError("chunk data is truncated")
            data = chunk.decompressor(compressed)
            chunk_pos = pos
        at = offset
        while True:
            (header_len,) = unpack(data, at)
            header = data[at + 4 : at + 4 + header_len]
            at += 4 + header_len
            (data_len,) = unpack(data, at)
            at += 4
            if _OP_CONNECTION_FIELD in header:
                at += data_len
                continue
            break
        secs, nsecs = divmod(time_ns, 1_000_000_000)
        if (
            _OP_MESSAGE_FIELD not in header
            or time_field(13, b"time=", secs, nsecs) not in header
            or (single_conn not in header if single_conn is not None
                else not any(field in header for field in conn_fields))
            or at + data_len > len(data)
        ):
            raise ReaderError(f"the message record at chunk offset {offset} is damaged")
        add_time(time_ns)
        add_blob(data[at : at + data_len])
        if size is not None and len(blobs) >= size:
            yield np.array(times, dtype=np.int64), blobs
            times, blobs = [], []
            add_time, add_blob = times.append, blobs.append
    if blobs or size is None:
        yield np.array(times, dtype=np.int64), blobs


def _topics(connections: Iterable[Connection]) -> tuple[TopicInfo, ...]:
    """One `TopicInfo` per (topic, type), counts summed over publishers, in first-seen order."""
    counts: dict[tuple[str, str], int] = {}
    for connection in connections:
        key = (connection.topic, ros1_type_name(connection.msgtype))
        counts[key] = counts.get(key, 0) + connection.msgcount
    return tuple(TopicInfo(name, msgtype, count, "ros1") for (name, msgtype), count in
                 counts.items())


class Rosbag1Reader:
    """ROS 1 ``.bag`` files (format 2.0; uncompressed, bz2 or lz4 chunks)."""

    format: ClassVar[str] = "rosbag1"
    suffixes: ClassVar[tuple[str, ...]] = (".bag",)

    @staticmethod
    def sniff(path: Path, head: bytes) -> bool:
        """A file starting ``#ROSBAG V`` (other versions are claimed, then refused clearly)."""
        return head.startswith(MAGIC)

    def inspect(self, path: Path) -> LogInfo:
        """Topics (ROS 1 type names), message counts from the bag index, chunk compression."""
        warnings = []
        with _opened(path) as reader:
            topics = _topics(reader.connections)
            storage = _chunk_compression(reader)
            for topic in topics:
                connections = [c for c in reader.connections if c.topic == topic.name]
                problem = _index_disagreement(reader, connections)
                if problem:
                    warnings.append(f"topic {topic.name}: the bag index is damaged ({problem}); "
                                    "run `rosbag reindex` on it")
        return LogInfo(str(path), self.format, storage, topics, tuple(warnings))

    def read(self, path: Path, options: ReadOptions) -> JointLog:
        """The normalised joints of the (single, or ``options.topic``) JointState topic."""
        with _opened(path) as reader:
            chosen, connections, source = _choose(path, reader, options)
            log_ns, blobs = raw_messages(reader, connections)
        _check_count(path, chosen, len(blobs))
        decoded = decode_joint_states(blobs, log_ns, "ros1", str(path), chosen.name)
        del blobs
        return normalise_decoded(decoded, source, options)

    def read_chunks(
        self, path: Path, options: ReadOptions, chunk_messages: int
    ) -> Iterator[RawChunk]:
        """`read` in pieces of ``chunk_messages`` messages, walking the bag index in time order.

        rosbags holds the bag's index (about 100 bytes per message) in memory; the messages
        themselves are held one piece at a time.
        """
        with _opened(path) as reader:
            chosen, connections, source = _choose(path, reader, options)
            got = 0
            for log_ns, blobs in raw_message_groups(reader, connections, chunk_messages):
                decoded = decode_joint_states(blobs, log_ns, "ros1", str(path), chosen.name,
                                              first_index=got)
                got += len(blobs)
                del blobs
                yield RawChunk(decoded.batches, source, counts=NormalisationCounts(
                    skipped_layout_fallbacks=decoded.slow_path))
        _check_count(path, chosen, got)


def _choose(path: Path, reader: Reader, options: ReadOptions) -> tuple[
    TopicInfo, list[Connection], LogSource
]:
    """The chosen topic, its JointState connections and the log's source (`read`'s checks)."""
    topics = _topics(reader.connections)
    chosen = choose_topic(path, topics, options.topic)
    storage = _chunk_compression(reader)
    connections = [
        c for c in reader.connections
        if c.topic == chosen.name and is_joint_state(c.msgtype)
    ]
    problem = _index_disagreement(reader, connections)
    if problem:
        raise LogReadError(
            path, f"topic {chosen.name}: the bag index is damaged ({problem}); run "
            "`rosbag reindex` on it and read the reindexed bag"
        )
    return chosen, connections, LogSource(str(path), "rosbag1", chosen.name, storage, "ros1")


def _check_count(path: Path, chosen: TopicInfo, got: int) -> None:
    if got != chosen.count:
        raise LogReadError(
            path, f"topic {chosen.name}: the bag index lists {chosen.count} messages but "
            f"{got} could be read; the bag is damaged: run `rosbag reindex` on it"
        )

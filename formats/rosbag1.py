"""ROS 1 bags (format 2.0, plain or with bz2/lz4-compressed chunks) via rosbags.

rosbags parses the bag's header, connection, chunk info and chunk records; lcest keeps the bag
index as one row per index data record (`_IndexSummary`) instead of rosbags' one tuple per
message, walks the chunks one at a time for the raw serialized messages of the chosen topic, in
rosbags' order, and `decode_joint_states` decodes them in bulk.  Every failure of rosbags or
of the decompressors (a truncated, bit-flipped or unindexed bag) is re-raised as
`LogReadError` naming the file and what to do.
"""

from __future__ import annotations

import functools
import logging
import struct
from array import array
from collections import defaultdict
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar, NamedTuple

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
from lcest.formats.jointstate import decode_joint_states, decoded_chunks, normalise_decoded
from numpy.typing import NDArray

from lcest.errors import LcestError, LogReadError
from lcest.jointlog import JointLog, LogSource

if TYPE_CHECKING:
    from rosbags.interfaces import Connection
    from rosbags.rosbag1 import Reader
    from rosbags.rosbag1.reader import IndexData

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


#: One entry of an index data record (IDXDATA, version 1): uint32 sec, uint32 nsec, uint32
#: offset of the message record in the decompressed chunk.
_INDEX_ENTRY = np.dtype([("sec", "<u4"), ("nsec", "<u4"), ("offset", "<u4")])
#: An index data record before its entries: header length, the 47-byte header (fields op, ver,
#: conn, count), data length; rosbags reads it as one 55-byte piece.
_INDEX_HEADER_BYTES = 55


def _entry_times(entries: NDArray[np.void]) -> NDArray[np.int64]:
    """Log times in ns of index entries (rosbags' ``sec * 10**9 + nsec``)."""
    return entries["sec"].astype(np.int64) * 1_000_000_000 + entries["nsec"].astype(np.int64)


@dataclass
class _IndexSummary:
    """What lcest keeps of a ROS 1 bag's index: one row per index data record, not per message.

    rosbags' ``Reader.open`` turns every index data record (one connection's messages in one
    chunk) into one `IndexData` tuple per message: about 140 bytes a message with the lists
    around them, 1.5 GB for a 10M-message bag.  Here each record keeps only where its entries
    sit in the file, its connection and chunk, its count and its first and last log times (48
    bytes a record, which typically covers thousands of messages); `raw_message_groups` reads
    the entries again, one chunk at a time.  Rows are in the order rosbags reads the records
    (chunk info order), which is the order rosbags breaks ties of equal log times in.
    """

    file_size: int
    chunk: array[int] = field(default_factory=lambda: array("q"))
    conn: array[int] = field(default_factory=lambda: array("q"))
    pos: array[int] = field(default_factory=lambda: array("q"))
    count: array[int] = field(default_factory=lambda: array("q"))
    first: array[int] = field(default_factory=lambda: array("q"))
    last: array[int] = field(default_factory=lambda: array("q"))
    #: Connection id -> messages the index lists for it (rosbags' ``len(indexes[id])``).
    indexed: dict[int, int] = field(default_factory=dict)


class _Bag(NamedTuple):
    """An open bag: rosbags' reader (header, connections, chunk infos, chunks), the index summary."""

    reader: Reader
    summary: _IndexSummary

    @property
    def connections(self) -> list[Connection]:
        """rosbags' connections, with the indexed message counts as rosbags gives them."""
        return [c._replace(msgcount=self.summary.indexed.get(c.id, 0))
                for c in self.reader.connections]


@functools.cache
def _compact_reader_class() -> type[Reader]:
    """rosbags' ROS 1 `Reader` that summarises the bag index into an `_IndexSummary`.

    ``Reader.open`` still parses the bag header, the connection and chunk info records and every
    chunk's record header with rosbags' own code; only ``read_index_data``, which it calls once
    per index data record, is replaced.  ``indexes`` stays empty, so rosbags' ``messages`` is
    not usable on this reader (`raw_message_groups` is the walk).
    """
    from rosbags.rosbag1 import Reader

    class CompactIndexReader(Reader):
        def __init__(self, path: Path) -> None:
            super().__init__(path)
            self.summary = _IndexSummary(self.path.stat().st_size)

        def read_index_data(self, pos: int, indexes: dict[int, list[IndexData]]) -> None:
            """Add the index data record at the file position to ``summary``.

            The record is read as rosbags reads it, so damaged records are refused, or read,
            exactly as rosbags does: the first one by rosbags itself (which learns where the
            connection and count fields sit in the record header and checks its version), the
            others at the field offsets rosbags learned, with rosbags' size check; only the
            entries are parsed with numpy instead of one `IndexData` per message.
            """
            del indexes  # rosbags' per-message tuples: not kept
            assert self.bio is not None
            if self.index_data_header_offsets is None:
                scratch: dict[int, list[IndexData]] = defaultdict(list)
                super().read_index_data(pos, scratch)
                ((conn, entries),) = scratch.items()
                times = np.array([entry.time for entry in entries], dtype=np.int64)
                self._summarise(pos, conn, self.bio.tell() - len(times) * _INDEX_ENTRY.itemsize,
                                times)
                return
            connpos, countpos = self.index_data_header_offsets
            header = self.bio.read(_INDEX_HEADER_BYTES)
            (conn,) = _U32.unpack_from(header, connpos)
            (count,) = _U32.unpack_from(header, countpos)
            (size,) = _U32.unpack_from(header, _INDEX_HEADER_BYTES - 4)
            assert size == count * _INDEX_ENTRY.itemsize
            where = self.bio.tell()
            if where + size > self.summary.file_size:
                raise struct.error(f"the index data record at byte {where} needs {size} bytes")
            self._summarise(pos, conn, where, _entry_times(
                np.frombuffer(self.bio.read(size), dtype=_INDEX_ENTRY)))

        def _summarise(self, pos: int, conn: int, where: int, times: NDArray[np.int64]) -> None:
            summary = self.summary
            summary.chunk.append(pos)
            summary.conn.append(conn)
            summary.pos.append(where)
            summary.count.append(len(times))
            summary.first.append(int(times.min()) if len(times) else 0)
            summary.last.append(int(times.max()) if len(times) else 0)
            summary.indexed[conn] = summary.indexed.get(conn, 0) + len(times)

    return CompactIndexReader


@contextmanager
def _opened(path: Path) -> Iterator[_Bag]:
    """An open bag with a compact index (`_IndexSummary`); every rosbags failure becomes
    `LogReadError`."""
    from rosbags.rosbag1 import ReaderError

    try:
        reader = _compact_reader_class()(path)
        reader.open()
    except LcestError:
        raise
    except (ReaderError, *_DAMAGE) as exc:
        raise LogReadError(path, _explain(exc)) from None
    try:
        yield _Bag(reader, reader.summary)  # type: ignore[attr-defined]
    except LcestError:
        raise
    except (ReaderError, *_DAMAGE) as exc:
        raise LogReadError(path, _explain(exc)) from None
    finally:
        try:
            reader.close()
        except (ReaderError, *_DAMAGE):
            log.debug("%s: closing the bag failed", path, exc_info=True)


def _chunk_compression(bag: _Bag) -> str | None:
    """``none``, ``bz2``, ``lz4`` (or ``bz2+lz4``): how the bag's chunks are compressed."""
    from rosbags.rosbag1 import reader as rosbag1_reader

    names = {
        name
        for chunk in bag.reader.chunks.values()
        for name, function in rosbag1_reader.decompressors.items()
        if function is chunk.decompressor
    }
    return "+".join(sorted(names)) if names else None


def _index_disagreement(bag: _Bag, connections: list[Connection]) -> str | None:
    """How the chunk infos and the message index disagree on these connections, if they do.

    Each chunk info counts the messages of every connection in its chunk; the index records list
    them one by one.  A damaged index record (for example a flipped connection id) silently drops
    messages from rosbags' view, so the two counts are compared.
    """
    wanted = {c.id for c in connections}
    in_chunks = sum(
        count for info in bag.reader.chunk_infos for conn, count in info.connection_counts.items()
        if conn in wanted
    )
    indexed = sum(c.msgcount for c in connections)
    if in_chunks == indexed:
        return None
    return f"the chunk infos count {in_chunks} messages but the index lists {indexed}"


_U32 = struct.Struct("<I")
# Header fields as they appear in a record header: uint32 field length, "name=", value.
_CONN_FIELD = struct.Struct("<I5sI")
_TIME_FIELD = struct.Struct("<I5sII")
_OP_MESSAGE_FIELD = b"\x04\x00\x00\x00op=\x02"  # header field "op" = message data (length 4)
_OP_CONNECTION_FIELD = b"\x04\x00\x00\x00op=\x07"


def raw_messages(bag: _Bag, connections: list[Connection]) -> tuple[
    NDArray[np.int64], list[bytes]
]:
    """Log times and raw bytes of the messages of ``connections``, in rosbags' order.

    rosbags' ``Reader.messages`` order: by log time, ties by the position of the connection in
    ``connections``, then by the order of the bag's index records (see `raw_message_groups`).
    """
    for times, blobs in raw_message_groups(bag, connections, None):
        return times, blobs
    return np.zeros(0, dtype=np.int64), []


class _Pending:
    """Messages read from chunks but not yet handed out, with their sort keys."""

    def __init__(self) -> None:
        self.times = np.zeros(0, dtype=np.int64)
        self.keys = np.zeros((0, 3), dtype=np.int64)  # connection rank, record, entry
        self.blobs: list[bytes] = []

    def add_and_release(self, times: NDArray[np.int64], keys: NDArray[np.int64],
                        blobs: list[bytes], before: int | None) -> tuple[
                            NDArray[np.int64], list[bytes]]:
        """Add messages; return, sorted, every held message with log time < ``before``
        (None: all of them)."""
        if self.blobs:
            times = np.concatenate([self.times, times])
            keys = np.concatenate([self.keys, keys])
            blobs = self.blobs + blobs
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0], times))
        times, keys = times[order], keys[order]
        cut = len(times) if before is None else int(np.searchsorted(times, before, "left"))
        ordered = [blobs[i] for i in order.tolist()]
        self.times, self.keys, self.blobs = times[cut:], keys[cut:], ordered[cut:]
        return times[:cut], ordered[:cut]


def raw_message_groups(
    bag: _Bag, connections: list[Connection], size: int | None
) -> Iterator[tuple[NDArray[np.int64], list[bytes]]]:
    """`raw_messages` in groups of ``size`` messages (None: one group), in the same order.

    rosbags sorts each connection's index entries by time (stably: ties stay in index record
    order) and merges the connections by time (ties: the earlier connection first).  Here the
    chunks holding these connections are visited in the order of their first such message, each
    decompressed once, its entries read from the index data records kept by the compact reader
    (`_compact_reader_class`); a message is handed out once no chunk still to be visited can
    hold an earlier one (its log time is below the next chunk's first), so for a bag recorded
    in time order only one chunk's messages are held, and for chunks that overlap in time the
    messages in the overlap wait.  Each message record is checked with three substring tests on
    its header (op = message data, the connection id, the indexed time) instead of building a
    dict of header fields: that parse is most of rosbags' per-message cost.
    """
    from rosbags.rosbag1 import ReaderError

    rank = {c.id: i for i, c in enumerate(connections)}
    conn_fields = [_CONN_FIELD.pack(9, b"conn=", c.id) for c in connections]
    single_conn = conn_fields[0] if len(conn_fields) == 1 else None
    index = bag.summary
    record_conn = np.frombuffer(index.conn, dtype=np.int64)
    wanted = np.flatnonzero(np.isin(record_conn, list(rank))
                            & (np.frombuffer(index.count, dtype=np.int64) > 0))
    by_chunk: dict[int, list[int]] = {}
    for record in wanted.tolist():
        by_chunk.setdefault(index.chunk[record], []).append(record)
    visits = sorted(by_chunk.items(),
                    key=lambda item: (min(index.first[r] for r in item[1]), item[1][0]))
    starts = [min(index.first[r] for r in records) for _, records in visits]
    bio = bag.reader.bio
    assert bio is not None
    unpack = _U32.unpack_from
    time_field = _TIME_FIELD.pack
    pending = _Pending()
    out_times: list[NDArray[np.int64]] = []
    out_blobs: list[bytes] = []
    held = 0
    for visit, (chunk_pos, records) in enumerate(visits):
        chunk = bag.reader.chunks[chunk_pos]
        bio.seek(chunk.datapos)
        compressed = bio.read(chunk.datasize)
        if len(compressed) != chunk.datasize:
            raise ReaderError("chunk data is truncated")
        data = chunk.decompressor(compressed)
        times_parts, key_parts = [], []
        blobs: list[bytes] = []
        add_blob = blobs.append
        for record in records:
            bio.seek(index.pos[record])
            entries = np.frombuffer(bio.read(index.count[record] * _INDEX_ENTRY.itemsize),
                                    dtype=_INDEX_ENTRY)
            times = _entry_times(entries)
            times_parts.append(times)
            keys = np.empty((len(times), 3), dtype=np.int64)
            keys[:, 0] = rank[index.conn[record]]
            keys[:, 1] = record
            keys[:, 2] = np.arange(len(times))
            key_parts.append(keys)
            for time_ns, offset in zip(times.tolist(), entries["offset"].tolist(), strict=True):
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
                add_blob(data[at : at + data_len])
        del data
        before = starts[visit + 1] if visit + 1 < len(visits) else None
        ready_times, ready_blobs = pending.add_and_release(
            np.concatenate(times_parts), np.concatenate(key_parts), blobs, before)
        out_times.append(ready_times)
        out_blobs.extend(ready_blobs)
        held += len(ready_blobs)
        while size is not None and held >= size:
            joined = np.concatenate(out_times)
            yield joined[:size], out_blobs[:size]
            out_times, out_blobs = [joined[size:]], out_blobs[size:]
            held -= size
    if held or size is None:
        yield (np.concatenate(out_times) if out_times else np.zeros(0, dtype=np.int64)), out_blobs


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
        with _opened(path) as bag:
            topics = _topics(bag.connections)
            storage = _chunk_compression(bag)
            for topic in topics:
                connections = [c for c in bag.connections if c.topic == topic.name]
                problem = _index_disagreement(bag, connections)
                if problem:
                    warnings.append(f"topic {topic.name}: the bag index is damaged ({problem}); "
                                    "run `rosbag reindex` on it")
        return LogInfo(str(path), self.format, storage, topics, tuple(warnings))

    def read(self, path: Path, options: ReadOptions) -> JointLog:
        """The normalised joints of the (single, or ``options.topic``) JointState topic."""
        with _opened(path) as bag:
            chosen, connections, source = _choose(path, bag, options)
            log_ns, blobs = raw_messages(bag, connections)
        _check_count(path, chosen, len(blobs))
        decoded = decode_joint_states(blobs, log_ns, "ros1", str(path), chosen.name)
        del blobs
        return normalise_decoded(decoded, source, options)

    def read_chunks(
        self, path: Path, options: ReadOptions, chunk_messages: int
    ) -> Iterator[RawChunk]:
        """`read` in pieces of ``chunk_messages`` messages, walking the bag chunk by chunk.

        Memory does not grow with the bag: its index is kept as one row per index data record
        (`_IndexSummary`), and the messages are held about one piece (and one bag chunk) at a
        time, unless chunks overlap in log time (`raw_message_groups`).
        """
        with _opened(path) as bag:
            chosen, connections, source = _choose(path, bag, options)
            got = yield from decoded_chunks(raw_message_groups(bag, connections, chunk_messages), "ros1",
                                            str(path), chosen.name, source)
        _check_count(path, chosen, got)


def _choose(path: Path, bag: _Bag, options: ReadOptions) -> tuple[
    TopicInfo, list[Connection], LogSource
]:
    """The chosen topic, its JointState connections and the log's source (`read`'s checks)."""
    topics = _topics(bag.connections)
    chosen = choose_topic(path, topics, options.topic)
    storage = _chunk_compression(bag)
    connections = [
        c for c in bag.connections
        if c.topic == chosen.name and is_joint_state(c.msgtype)
    ]
    problem = _index_disagreement(bag, connections)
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

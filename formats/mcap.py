"""Bare ``.mcap`` files holding ``sensor_msgs/JointState`` (cdr, ros1 or json encoded).

Records are parsed with the ``mcap`` library's record classes; the file walk around them is ours so
that every failure can be told apart and reported:

* With an intact summary section (its CRC checked) the reader seeks straight to the chunks that
  hold the chosen topic and takes message counts from the statistics record.
* Without one (a file still being written, a truncated copy, a corrupt summary) it streams the data
  section from the start.  A file cut off mid-way is read up to its last complete record, with a
  warning saying it is truncated and how many messages were read; a record that runs past the end
  of a file that does end in the mcap magic is corruption, and an error.
* Chunk CRCs are checked (and the data section CRC when streaming and the writer recorded one);
  a mismatch, a chunk that does not decompress or a malformed record is a `LogReadError`.

Channels whose encoding lcest cannot decode (protobuf, flatbuffer, ...) or whose schema does not
parse are skipped with a warning naming them, in `LogInfo.warnings` and `JointLog.warnings` (which
`normalise` logs; the reader itself logs only at debug level, so a failing read prints nothing but
its one error line).  They only make the read fail when they are the topic asked for.  CDR and
ROS 1 JointState go through the shared bulk decoder in :mod:`lcest.formats.jointstate` (chunks of
equal-length messages are split with numpy); JSON messages are parsed one by one.

Times: header stamps and mcap log times are integer nanoseconds since the UNIX epoch; positions
are whatever the messages carry (rad or m), velocities rad/s or m/s, efforts N m or N.
"""

from __future__ import annotations

import io
import json
import logging
import math
import os
import struct
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, ClassVar, Literal, TypeVar

import numpy as np
from lcest.formats.base import (
    LogInfo,
    RawChunk,
    ReadOptions,
    TopicInfo,
    WholeReadRequired,
    choose_topic,
    describe_damage,
    is_joint_state,
)
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Chunk, ChunkIndex, DataEnd, McapRecord, Schema, Statistics
from numpy.typing import NDArray

from lcest.errors import LogReadError
from lcest.jointlog import JointBatch, JointLog, LogSource, NormalisationCounts, normalise

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"

# Record opcodes (mcap spec; the same values as mcap.opcode.Opcode).
_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_CHUNK_INDEX, _STATISTICS, _DATA_END = 0x08, 0x0B, 0x0F
_RECORD_PREFIX = struct.Struct("<BQ")  # opcode, body length
_MESSAGE_PREFIX = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, crc

#: Message encodings this reader decodes, with the schema encodings each accepts.
_SCHEMA_ENCODINGS: dict[str, tuple[str, ...]] = {
    "cdr": ("ros2msg",),
    "ros1": ("ros1msg",),
    "json": ("jsonschema", ""),
}
_TRUNCATED = "the file is truncated"
_NO_END_MAGIC = "no end magic (truncated, or still being written)"
_JOINT_STATE_FIELDS = ("header", "name", "position", "velocity", "effort")


class _Corrupt(Exception):
    """A record that cannot be parsed (turned into `LogReadError` with the file name)."""


@dataclass
class McapChannel:
    """One mcap channel and what lcest can do with it.

    ``msgtype`` is the schema name (``""`` when there is none), ``problem`` why lcest cannot
    decode its messages (None if it can), ``count`` how many of its messages were seen.
    """

    id: int
    topic: str
    encoding: str
    msgtype: str
    problem: str | None = None  # why it cannot be decoded; None if it can
    count: int = 0


@dataclass
class _Contents:
    """Schemas, channels and per-channel counts of a file, and how they were obtained."""

    channels: dict[int, McapChannel]
    notes: list[str] = field(default_factory=list)


@dataclass
class RawMessages:
    """Undecoded messages of the wanted channels, in file order: channel id, log time (ns since
    the UNIX epoch, as stored: uint64) and the serialised message (the record's payload)."""

    channel: list[int] = field(default_factory=list)
    log_ns: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)


class McapReader:
    """Bare mcap files (ROS 2 bag folders with mcap storage belong to the rosbag2 reader)."""

    format: ClassVar[str] = "mcap"
    suffixes: ClassVar[tuple[str, ...]] = (".mcap",)

    @staticmethod
    def sniff(path: Path, head: bytes) -> bool:
        """A file (not a folder) starting with the mcap magic."""
        return head.startswith(MAGIC) and path.is_file()

    def inspect(self, path: Path) -> LogInfo:
        """Channels grouped by topic, with schema names, encodings and message counts."""
        with _Open(path) as handle:
            contents = _McapFile(path, handle).contents()
        return LogInfo(
            path=str(path),
            format="mcap",
            storage=None,
            topics=_topics(contents),
            warnings=tuple(contents.notes),
        )

    def read(self, path: Path, options: ReadOptions) -> JointLog:
        """The normalised joint log of the chosen JointState topic."""
        with _Open(path) as handle:
            scan = _McapFile(path, handle)
            chosen, usable, notes = _choose(path, scan, options)
            messages, read_notes = scan.messages({c.id for c in usable})
        notes = _read_notes(notes, read_notes)
        _count_note(notes, chosen.name, usable, len(messages.log_ns))
        batches, slow = decode_joint_messages(path, chosen.name, usable, messages)
        return normalise(batches, _source(path, chosen.name, usable), **options.normalising(),
                         counts=NormalisationCounts(skipped_layout_fallbacks=slow),
                         warnings=notes)

    def read_chunks(
        self, path: Path, options: ReadOptions, chunk_messages: int
    ) -> Iterator[RawChunk]:
        """`read` in pieces of about ``chunk_messages`` messages (whole mcap chunks each).

        Only files with an intact summary are read piece by piece: without one the topic's
        messages were already collected while counting the channels, and come as one piece.
        Raises `WholeReadRequired` when the file stores the topic's messages out of log-time
        order across pieces (`read` sorts them over the whole file).
        """
        with _Open(path) as handle:
            scan = _McapFile(path, handle)
            chosen, usable, notes = _choose(path, scan, options)
            source = _source(path, chosen.name, usable)
            wanted = {c.id for c in usable}
            if scan.chunks is None:
                messages, read_notes = scan.messages(wanted)
                notes = _read_notes(notes, read_notes)
                _count_note(notes, chosen.name, usable, len(messages.log_ns))
                batches, slow = decode_joint_messages(path, chosen.name, usable, messages)
                yield RawChunk(batches, source, counts=NormalisationCounts(
                    skipped_layout_fallbacks=slow), warnings=tuple(notes))
                return
            got = 0
            newest: int | None = None
            first = True
            for messages in scan.message_groups(wanted, chunk_messages):
                log_ns = _as_int64(path, messages.log_ns)
                if newest is not None and int(log_ns.min()) < newest:
                    raise WholeReadRequired(
                        f"topic {chosen.name}: messages are stored out of log-time order across "
                        "chunks"
                    )
                newest = int(log_ns.max()) if newest is None else max(newest, int(log_ns.max()))
                batches, slow = decode_joint_messages(path, chosen.name, usable, messages,
                                                      first_index=got)
                got += len(messages.log_ns)
                del messages
                yield RawChunk(batches, source, counts=NormalisationCounts(
                    skipped_layout_fallbacks=slow), warnings=tuple(notes) if first else ())
                first = False
            end_notes: list[str] = []
            _count_note(end_notes, chosen.name, usable, got)
            yield RawChunk([], source, warnings=tuple(notes + end_notes))


def _choose(path: Path, scan: _McapFile, options: ReadOptions) -> tuple[
    TopicInfo, list[McapChannel], list[str]
]:
    """The chosen topic, its decodable channels and the file's notes (`read`'s checks)."""
    contents = scan.contents()
    topics = _topics(contents)
    try:
        chosen = choose_topic(path, topics, options.topic)
    except LogReadError as exc:
        # Say why the topic may be missing: undecodable channels, a truncated file.
        skipped = [c.topic for c in contents.channels.values() if c.problem]
        extra = [f"skipped as undecodable: {', '.join(skipped)}"] if skipped else []
        extra += [n for n in contents.notes if "truncated" in n]
        if not extra:
            raise
        raise type(exc)(path, (*exc.parts, f" ({'; '.join(extra)})")) from None
    channels = [c for c in contents.channels.values() if c.topic == chosen.name]
    usable = [c for c in channels if c.problem is None]
    if not usable:
        problems = "; ".join(sorted({c.problem or "" for c in channels}))
        raise LogReadError(path, f"topic {chosen.name} cannot be decoded: {problems}")
    return chosen, usable, contents.notes


def _read_notes(notes: list[str], read_notes: list[str]) -> list[str]:
    """The file's notes followed by the read's (whose truncation note replaces the file's)."""
    if read_notes:  # the read's own truncation note counts the topic's messages: keep that one
        notes = [n for n in notes if not n.startswith(_TRUNCATED)]
    return notes + read_notes


def _count_note(notes: list[str], topic: str, usable: list[McapChannel], got: int) -> None:
    expected = sum(c.count for c in usable)
    if got != expected:  # statistics record vs data, or two scans of a changing file
        notes.append(f"the summary lists {expected} messages on {topic} but the data holds {got}")


def _source(path: Path, topic: str, usable: list[McapChannel]) -> LogSource:
    encodings = sorted({c.encoding for c in usable})
    return LogSource(
        path=str(path), format="mcap", topic=topic, storage=None, encoding=",".join(encodings),
    )


class _Open:
    """Open a file for reading, turning OS errors into `LogReadError`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.handle: IO[bytes] | None = None

    def __enter__(self) -> IO[bytes]:
        try:
            self.handle = self.path.open("rb")
        except OSError as exc:
            raise LogReadError(self.path, f"cannot open: {exc.strerror or exc}") from None
        return self.handle

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: object) -> None:
        if self.handle is not None:
            self.handle.close()
        if isinstance(error, OSError):
            raise LogReadError(self.path, f"cannot read: {error.strerror or error}") from None


def _topics(contents: _Contents) -> tuple[TopicInfo, ...]:
    """One TopicInfo per topic name (several channels may share a topic)."""
    by_topic: dict[str, list[McapChannel]] = {}
    for channel in contents.channels.values():
        by_topic.setdefault(channel.topic, []).append(channel)
    topics = []
    for name, channels in by_topic.items():
        joint = [c for c in channels if is_joint_state(c.msgtype)]
        first = joint[0] if joint else channels[0]
        topics.append(TopicInfo(name, first.msgtype, sum(c.count for c in channels), first.encoding))
    return tuple(topics)


# --------------------------------------------------------------------------------------------
# Walking the file


class _StrictStream(ReadDataStream):
    """mcap's `ReadDataStream` over one record body, refusing short reads (the library's own
    returns whatever is left, so a corrupt length would go unnoticed)."""

    def __init__(self, body: bytes) -> None:
        super().__init__(io.BytesIO(body))
        self.size = len(body)

    def read(self, length: int) -> bytes:
        if length > self.size - self.count:  # also keeps absurd lengths away from BytesIO
            raise EndOfFile()
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


_Record = TypeVar("_Record", bound=McapRecord)


def _parse(record_class: type[_Record], body: bytes, what: str) -> _Record:
    """A record body parsed by the mcap library's record class; any failure is `_Corrupt`."""
    try:
        record: _Record = record_class.read(_StrictStream(body))  # type: ignore[attr-defined]
        return record
    except (McapError, struct.error, UnicodeDecodeError, ValueError, OverflowError) as exc:
        why = ("it ends early" if isinstance(exc, EndOfFile) else describe_damage(exc))
        raise _Corrupt(f"malformed {what} record ({why})") from None


class _McapFile:
    """One open mcap file: finds its summary, channels and messages."""

    def __init__(self, path: Path, handle: IO[bytes]) -> None:
        self.path = path
        self.handle = handle
        handle.seek(0, io.SEEK_END)
        self.size = handle.tell()
        handle.seek(0)
        if handle.read(len(MAGIC)) != MAGIC:
            raise LogReadError(path, "not an mcap file (wrong magic bytes)")
        handle.seek(self.size - len(MAGIC))
        self.ends_with_magic = self.size >= 2 * len(MAGIC) and handle.read(len(MAGIC)) == MAGIC
        self.schemas: dict[int, Schema] = {}
        self.raw_channels: dict[int, Channel] = {}
        # (offset, channel ids per its message index) of every chunk; None: stream the file.
        self.chunks: list[tuple[int, frozenset[int]]] | None = None
        self.first: dict[int, bytes] = {}  # first message per channel, seen while streaming
        # While streaming: ids of channels that may be JointState and their messages so far.
        self.joint_ids: set[int] = set()
        self.kept = RawMessages()
        self.streamed = False
        self.cut_at: int | None = None  # end of the last complete record of a truncated file

    # -- summary ---------------------------------------------------------------------------

    def contents(self) -> _Contents:
        """Channels with counts: from the summary when it is intact, else by streaming."""
        try:
            counts, why = self._summary()
            notes: list[str] = []
            if counts is not None:
                return _Contents(self._describe(counts, notes), notes)
            if why == _NO_END_MAGIC:
                # Expected for a file still being written; the scan says if data is missing.
                log.info("%s: %s; reading by scanning the data section", self.path, why)
            elif why:
                notes.append(f"{why}; reading by scanning the data section")
                log.debug("%s: %s", self.path, notes[-1])
            self.chunks = None
            tally: dict[int, int] = {}
            # One pass counts every channel and keeps the messages of JointState channels, so
            # reading the chosen topic afterwards needs no second pass over the file.
            self.cut_at = self._stream(self.joint_ids, tally, self.kept)
            self.streamed = True
            if self.cut_at is not None:
                notes.append(self._truncation_note(sum(tally.values())))
                log.debug("%s: %s", self.path, notes[-1])
            return _Contents(self._describe(tally, notes), notes)
        except _Corrupt as exc:
            raise LogReadError(self.path, f"corrupt mcap file: {exc}") from None

    def _summary(self) -> tuple[dict[int, int] | None, str | None]:
        """Per-channel counts from an intact summary (chunks noted in ``self.chunks``), or
        (None, why the summary cannot be used; None when the file simply has none)."""
        if not self.ends_with_magic or self.size < len(MAGIC) * 2 + _FOOTER_SIZE:
            return None, _NO_END_MAGIC
        footer_at = self.size - len(MAGIC) - _FOOTER_SIZE
        self.handle.seek(footer_at)
        footer = self.handle.read(_FOOTER_SIZE)
        opcode, length, start, _offsets, crc = struct.unpack("<BQQQI", footer)
        if opcode != _FOOTER or length != _FOOTER_SIZE - 9:
            return None, "no footer record before the end magic"
        if start == 0:
            return None, None  # a valid file without a summary: streaming is the normal path
        if not len(MAGIC) <= start <= footer_at:
            return None, "the footer points outside the file (corrupt footer)"
        self.handle.seek(start)
        section = self.handle.read(footer_at - start)
        if crc and zlib.crc32(footer[:-4], zlib.crc32(section)) != crc:
            return None, "the summary section is corrupt (CRC mismatch)"
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        chunks: list[tuple[int, frozenset[int]]] = []
        counts: dict[int, int] | None = None
        try:
            for opcode, body, _at in _records(section, start):
                if opcode == _SCHEMA:
                    schema = _parse(Schema, body, "schema")
                    schemas[schema.id] = schema
                elif opcode == _CHANNEL:
                    channel = _parse(Channel, body, "channel")
                    channels[channel.id] = channel
                elif opcode == _CHUNK_INDEX:
                    index = _parse(ChunkIndex, body, "chunk index")
                    chunks.append(
                        (index.chunk_start_offset, frozenset(index.message_index_offsets))
                    )
                elif opcode == _STATISTICS:
                    counts = dict(_parse(Statistics, body, "statistics").channel_message_counts)
        except _Corrupt as exc:
            return None, f"the summary section is unreadable ({exc})"
        if not chunks:
            return None, None  # messages outside chunks: only streaming finds them
        self.schemas.update(schemas)
        self.raw_channels.update(channels)
        self.chunks = sorted(chunks)
        if counts is None:
            counts = {}
            for offset, _ids in self.chunks:
                self._chunk_at(offset, None, counts, RawMessages())
        return counts, None

    def _describe(self, counts: dict[int, int], notes: list[str]) -> dict[int, McapChannel]:
        """Classify every channel; a note for each one that cannot be decoded."""
        described = {}
        for channel_id, raw in self.raw_channels.items():
            channel = _describe_channel(raw, self.schemas, int(counts.get(channel_id, 0)))
            if channel.msgtype == "" and channel.problem is None:
                channel.msgtype = self._peek_json_type(channel_id)
            described[channel_id] = channel
            if channel.problem is not None:
                notes.append(
                    f"skipped channel {raw.topic} ({channel.msgtype or 'no schema'}): "
                    f"{channel.problem}"
                )
                log.debug("%s: %s", self.path, notes[-1])
        return described

    def _peek_json_type(self, channel_id: int) -> str:
        """A schemaless JSON channel is JointState if its first message looks like one."""
        blob = self.first.get(channel_id)
        if blob is None and self.chunks is not None:
            out, _ = self.messages({channel_id}, limit=1)
            blob = out.data[0] if out.data else None
        if blob is None:
            return ""
        try:
            message = json.loads(blob)
        except (ValueError, UnicodeDecodeError):
            return ""
        if (
            isinstance(message, dict)
            and isinstance(message.get("name"), list)
            and isinstance(message.get("position"), list)
        ):
            return "sensor_msgs/msg/JointState"
        return ""

    # -- messages --------------------------------------------------------------------------

    def messages(self, wanted: set[int], limit: int | None = None) -> tuple[RawMessages, list[str]]:
        """Raw messages of the ``wanted`` channels (file order), and a note if truncated."""
        out = RawMessages()
        try:
            if self.chunks is None:
                if self.streamed and wanted >= self.joint_ids:
                    out = self.kept  # every kept message is wanted
                elif self.streamed and wanted <= self.joint_ids:
                    for channel, log_time, data in zip(self.kept.channel, self.kept.log_ns,
                                                       self.kept.data):
                        if channel in wanted:
                            out.channel.append(channel)
                            out.log_ns.append(log_time)
                            out.data.append(data)
                else:
                    self.cut_at = self._stream(wanted, None, out, limit)
                if limit is None and self.cut_at is not None:
                    return out, [self._truncation_note(len(out.data))]
                return out, []
            for offset, ids in self.chunks:
                if ids and not ids & wanted:
                    continue  # the chunk's message index says it holds none of them
                self._chunk_at(offset, wanted, None, out)
                if limit is not None and len(out.data) >= limit:
                    break
            return out, []
        except _Corrupt as exc:
            raise LogReadError(self.path, f"corrupt mcap file: {exc}") from None

    def message_groups(self, wanted: set[int], size: int) -> Iterator[RawMessages]:
        """Raw messages of the ``wanted`` channels (file order) from the summary's chunks, in
        groups of ``size`` messages (the last may hold fewer).  At most one group and one mcap
        chunk of raw bytes are held at a time."""
        assert self.chunks is not None, "message_groups needs the summary's chunk index"
        out = RawMessages()
        try:
            for offset, ids in self.chunks:
                if ids and not ids & wanted:
                    continue
                self._chunk_at(offset, wanted, None, out)
                while len(out.data) >= size:
                    group = RawMessages(out.channel[:size], out.log_ns[:size], out.data[:size])
                    out = RawMessages(out.channel[size:], out.log_ns[size:], out.data[size:])
                    yield group
        except _Corrupt as exc:
            raise LogReadError(self.path, f"corrupt mcap file: {exc}") from None
        if out.data:
            yield out

    def _chunk_at(self, offset: int, wanted: set[int] | None, tally: dict[int, int] | None,
                  out: RawMessages) -> None:
        """Read the chunk record at ``offset`` (from a chunk index)."""
        if not len(MAGIC) <= offset <= self.size - 9:
            raise _Corrupt(f"a chunk index points outside the file (byte {offset})")
        self.handle.seek(offset)
        opcode, length = _RECORD_PREFIX.unpack(self.handle.read(9))
        if opcode != _CHUNK or offset + 9 + length > self.size:
            raise _Corrupt(f"no chunk record at byte {offset} where the chunk index points")
        self._chunk(self.handle.read(length), offset, wanted, tally, out)

    def _chunk(self, body: bytes, offset: int, wanted: set[int] | None,
               tally: dict[int, int] | None, out: RawMessages) -> None:
        chunk = _parse(Chunk, body, "chunk")
        data = _decompress(chunk, offset)
        if self._uniform_chunk(data, wanted, tally, out):
            return
        size = len(data)
        pos = 0
        unpack = _RECORD_PREFIX.unpack_from
        while pos < size:
            if pos + 9 > size:
                raise _Corrupt(f"a record header is cut off inside the chunk at byte {offset}")
            opcode, length = unpack(data, pos)
            end = pos + 9 + length
            if end > size:
                raise _Corrupt(f"a record runs past the end of the chunk at byte {offset}")
            if opcode == _MESSAGE:
                self._message(data[pos + 9 : end], wanted, tally, out)
            else:
                self._definition(opcode, data[pos + 9 : end])
            pos = end

    def _uniform_chunk(self, data: bytes, wanted: set[int] | None,
                       tally: dict[int, int] | None, out: RawMessages) -> bool:
        """Fast path for a chunk of equal-length message records only (one JointState publisher
        with a fixed joint list): fields located with numpy instead of a walk record by record.

        Returns False (nothing done) when the chunk is not like that.
        """
        size = len(data)
        if size < 9 + _MESSAGE_PREFIX.size:
            return False
        opcode, length = _RECORD_PREFIX.unpack_from(data, 0)
        stride = 9 + length
        if opcode != _MESSAGE or length < _MESSAGE_PREFIX.size or size % stride:
            return False
        rows = np.frombuffer(data, dtype=np.uint8).reshape(size // stride, stride)
        # Each record's length fixes where the next starts, so if every strided slot holds a
        # message opcode and the same length, these slots are exactly the chunk's records.
        if not (rows[:, 0] == _MESSAGE).all():
            return False
        if not (np.ascontiguousarray(rows[:, 1:9]).view("<u8").reshape(-1) == length).all():
            return False
        channels = np.ascontiguousarray(rows[:, 9:11]).view("<u2").reshape(-1).astype(np.int64)
        log_times = np.ascontiguousarray(rows[:, 15:23]).view("<u8").reshape(-1)
        payload = 9 + _MESSAGE_PREFIX.size
        if tally is not None:
            ids, first_rows, counts = np.unique(channels, return_index=True, return_counts=True)
            for channel_id, first, count in zip(ids.tolist(), first_rows.tolist(),
                                                counts.tolist()):
                if channel_id not in tally:
                    self.first[channel_id] = data[first * stride + payload : (first + 1) * stride]
                tally[channel_id] = tally.get(channel_id, 0) + count
        if wanted:
            selected = np.flatnonzero(np.isin(channels, sorted(wanted)))
            out.channel.extend(channels[selected].tolist())
            out.log_ns.extend(log_times[selected].tolist())
            # bytes slices, not memoryviews: memoryviews are tracked by the garbage collector,
            # and a million of them make every collection crawl.
            out.data.extend([data[i * stride + payload : (i + 1) * stride]
                             for i in selected.tolist()])
        return True

    def _definition(self, opcode: int, body: bytes) -> None:
        """Remember schema and channel records met in the data section."""
        if opcode == _SCHEMA:
            schema = _parse(Schema, body, "schema")
            self.schemas.setdefault(schema.id, schema)
        elif opcode == _CHANNEL:
            channel = _parse(Channel, body, "channel")
            self.raw_channels.setdefault(channel.id, channel)
            known = self.schemas.get(channel.schema_id) if channel.schema_id else None
            if (known is not None and is_joint_state(known.name)) or (
                known is None and channel.message_encoding == "json"
            ):
                self.joint_ids.add(channel.id)

    def _message(self, body: bytes, wanted: set[int] | None, tally: dict[int, int] | None,
                 out: RawMessages) -> None:
        if len(body) < _MESSAGE_PREFIX.size:
            raise _Corrupt("a message record is shorter than its fixed fields")
        channel_id, _sequence, log_time, _publish = _MESSAGE_PREFIX.unpack_from(body)
        if tally is not None:
            if channel_id not in tally:
                self.first[channel_id] = body[_MESSAGE_PREFIX.size :]
            tally[channel_id] = tally.get(channel_id, 0) + 1
        if wanted is not None and channel_id in wanted:
            out.channel.append(channel_id)
            out.log_ns.append(log_time)
            out.data.append(body[_MESSAGE_PREFIX.size :])

    def _truncation_note(self, messages: int) -> str:
        return (
            f"{_TRUNCATED}: it ends at byte {self.size} without a complete data section; read "
            f"the {messages} messages of its complete records up to byte {self.cut_at}, anything "
            "written after that is lost"
        )

    def _stream(self, wanted: set[int] | None, tally: dict[int, int] | None, out: RawMessages,
                limit: int | None = None) -> int | None:
        """Read the data section from the start, collecting the ``wanted`` channels' messages
        into ``out`` and counting all in ``tally``.  Returns None for a complete data section,
        else the end of its last complete record (a truncated file)."""
        self.handle.seek(len(MAGIC))
        pos = len(MAGIC)
        crc = zlib.crc32(MAGIC)
        complete = False
        while pos < self.size:
            prefix = self.handle.read(9)
            if len(prefix) < 9:
                break
            opcode, length = _RECORD_PREFIX.unpack(prefix)
            if opcode == 0:
                raise _Corrupt(f"invalid record opcode 0 at byte {pos}")
            if pos + 9 + length > self.size:
                if self.ends_with_magic:
                    raise _Corrupt(
                        f"the record at byte {pos} claims {length} bytes, past the end of the file"
                    )
                break
            body = self.handle.read(length)
            if opcode == _DATA_END:
                stored = _parse(DataEnd, body, "data end").data_section_crc
                if stored and stored != crc:
                    raise _Corrupt("the data section CRC does not match")
                complete = True
                break
            if opcode == _FOOTER:
                complete = True
                break
            crc = zlib.crc32(body, zlib.crc32(prefix, crc))
            if opcode == _MESSAGE:
                self._message(body, wanted, tally, out)
            elif opcode == _CHUNK:
                self._chunk(body, pos, wanted, tally, out)
            else:
                self._definition(opcode, body)
            pos += 9 + length
            if limit is not None and len(out.data) >= limit:
                return None
        return None if complete else pos


class McapStream:
    """The records of an mcap file that is still being written, fed in file order.

    `feed` takes the file's next bytes (split anywhere), parses every complete record (a record
    cut off at the end waits for the rest), remembers schemas and channels (also those inside
    chunks) in `channels`, and returns the messages of the channels ``select`` accepts.  Channels
    are classified as `McapReader` does (`McapChannel.problem`), except that a schemaless JSON
    channel is not looked into (its ``msgtype`` stays ``""``).  ``select`` sees every message's
    channel (its `McapChannel.count` already includes the message) and may raise to refuse it.
    The data section ends with the DataEnd record: then `finished` is true and later bytes are
    left unread.  Malformed records, a wrong magic and messages on undefined channels are
    `LogReadError` naming ``name``.
    """

    def __init__(self, name: str, select: Callable[[McapChannel], bool]) -> None:
        self.name = name
        self.channels: dict[int, McapChannel] = {}
        self.finished = False
        self._select = select
        self._schemas: dict[int, Schema] = {}
        self._buffer = bytearray()
        self._offset = 0  # file offset of _buffer[0]
        self._started = False

    @property
    def pending_bytes(self) -> int:
        """Bytes received but not parsed: an incomplete record, or what follows DataEnd."""
        return len(self._buffer)

    def feed(self, data: bytes) -> RawMessages:
        """Messages of the selected channels among the records completed by ``data``."""
        messages = RawMessages()
        if self.finished:
            return messages
        self._buffer += data
        if not self._started:
            if len(self._buffer) < len(MAGIC):
                return messages
            if bytes(self._buffer[: len(MAGIC)]) != MAGIC:
                raise LogReadError(self.name, "does not start with the mcap magic")
            del self._buffer[: len(MAGIC)]
            self._offset = len(MAGIC)
            self._started = True
        pos = 0
        try:
            for opcode, body, offset in _records(bytes(self._buffer), self._offset, partial=True):
                self._record(opcode, body, offset, messages)
                pos = offset - self._offset + 9 + len(body)
                if opcode == _DATA_END:
                    self.finished = True
                    break
        except _Corrupt as exc:
            raise LogReadError(self.name, str(exc)) from None
        del self._buffer[:pos]
        self._offset += pos
        return messages

    def _record(self, opcode: int, body: bytes, offset: int, messages: RawMessages) -> None:
        if opcode == _SCHEMA:
            schema = _parse(Schema, body, "schema")
            self._schemas[schema.id] = schema
        elif opcode == _CHANNEL:
            raw = _parse(Channel, body, "channel")
            self.channels[raw.id] = _describe_channel(raw, self._schemas)
        elif opcode == _MESSAGE:
            if len(body) < _MESSAGE_PREFIX.size:
                raise _Corrupt(f"the message record at byte {offset} is too short")
            channel_id, _seq, log_time, _pub = _MESSAGE_PREFIX.unpack_from(body, 0)
            channel = self.channels.get(channel_id)
            if channel is None:
                raise LogReadError(
                    self.name,
                    f"the message at byte {offset} refers to undefined channel {channel_id}",
                )
            channel.count += 1
            if self._select(channel):
                messages.channel.append(channel_id)
                messages.log_ns.append(log_time)
                messages.data.append(body[_MESSAGE_PREFIX.size :])
        elif opcode == _CHUNK:
            inner = _decompress(_parse(Chunk, body, "chunk"), offset)
            for inner_opcode, inner_body, inner_offset in _records(inner, offset):
                if inner_opcode in (_SCHEMA, _CHANNEL, _MESSAGE):
                    self._record(inner_opcode, inner_body, inner_offset, messages)


def _records(data: bytes, base: int, *, partial: bool = False) -> Iterator[tuple[int, bytes, int]]:
    """(opcode, body, offset) of each record in ``data``, which starts at file offset ``base``.

    A record past the end of ``data`` is `_Corrupt`, or with ``partial`` (the file is still being
    written) ends the iteration: the caller keeps those bytes for later.
    """
    pos, size = 0, len(data)
    unpack = _RECORD_PREFIX.unpack_from
    while pos < size:
        if pos + 9 > size:
            if partial:
                return
            raise _Corrupt(f"a record header is cut off at byte {base + pos}")
        opcode, length = unpack(data, pos)
        end = pos + 9 + length
        if end > size:
            if partial:
                return
            raise _Corrupt(f"the record at byte {base + pos} runs past its enclosing section")
        yield opcode, data[pos + 9 : end], base + pos
        pos = end


def _decompress(chunk: Chunk, offset: int) -> bytes:
    """The chunk's records, decompressed and checked against its CRC."""
    compression = chunk.compression
    try:
        if compression == "":
            data = chunk.data
        elif compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(
                chunk.data, max_output_size=chunk.uncompressed_size
            )
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        else:
            raise _Corrupt(f"the chunk at byte {offset} uses unsupported compression {compression!r}")
    except _Corrupt:
        raise
    except Exception:  # zstandard.ZstdError, RuntimeError from lz4: undecodable bytes
        raise _Corrupt(
            f"the chunk at byte {offset} does not decompress: its {compression} data is damaged"
        ) from None
    if len(data) != chunk.uncompressed_size:
        raise _Corrupt(f"the chunk at byte {offset} decompresses to the wrong size")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Corrupt(f"the chunk at byte {offset} fails its CRC check")
    return bytes(data)


# --------------------------------------------------------------------------------------------
# Channels and schemas


def _describe_channel(raw: Channel, schemas: dict[int, Schema], count: int = 0) -> McapChannel:
    """A channel record classified against the schemas met so far (schema id 0: none)."""
    schema = schemas.get(raw.schema_id) if raw.schema_id else None
    msgtype, problem = _classify(raw, schema, raw.schema_id)
    return McapChannel(
        id=raw.id, topic=raw.topic, encoding=raw.message_encoding, msgtype=msgtype,
        problem=problem, count=count,
    )


def _classify(channel: Channel, schema: Schema | None, schema_id: int) -> tuple[str, str | None]:
    """(message type name, problem or None) for one channel."""
    encoding = channel.message_encoding
    if schema_id and schema is None:
        return "", f"its schema (id {schema_id}) is missing from the file"
    msgtype = schema.name if schema is not None else ""
    if encoding not in _SCHEMA_ENCODINGS:
        return msgtype, (
            f"message encoding {encoding or 'none'!r} is not supported "
            "(lcest reads cdr, ros1 and json)"
        )
    if schema is None:
        if encoding != "json":
            return msgtype, f"{encoding} messages without a schema cannot be decoded"
        return msgtype, None
    if schema.encoding not in _SCHEMA_ENCODINGS[encoding]:
        allowed = " or ".join(repr(e) for e in _SCHEMA_ENCODINGS[encoding] if e)
        return msgtype, (
            f"schema encoding {schema.encoding!r} is not supported for {encoding} messages "
            f"(lcest reads {allowed} schemas)"
        )
    if encoding == "json":
        if schema.encoding == "jsonschema":
            try:
                json.loads(schema.data)
            except (ValueError, UnicodeDecodeError):
                return msgtype, "its JSON schema does not parse"
        return msgtype, None
    return msgtype, _check_msg_schema(schema, encoding)


def _check_msg_schema(schema: Schema, encoding: str) -> str | None:
    """None if a ros1msg/ros2msg schema parses and all its types resolve, else the problem."""
    from rosbags.typesys import get_types_from_msg
    from rosbags.typesys.base import TypesysError
    from rosbags.typesys.msg import normalize_msgtype

    try:
        name = normalize_msgtype(schema.name)
        types = get_types_from_msg(schema.data.decode("utf-8"), name)
    except (TypesysError, UnicodeDecodeError, ValueError, TypeError, IndexError) as exc:
        why = str(exc) if isinstance(exc, TypesysError) else describe_damage(exc)
        return f"its {schema.encoding} schema does not parse ({why})"
    known = set(types) | _builtin_types()
    for _consts, fields in types.values():
        for field_name, desc in fields:
            missing = _unresolved(desc, known)
            if missing:
                return f"its schema does not parse: field {field_name} has unknown type {missing}"
    if is_joint_state(schema.name):
        field_names = [str(entry[0]) for entry in types.get(name, ([], []))[1]]
        if tuple(field_names) != _JOINT_STATE_FIELDS:
            return (
                "its schema is not the standard sensor_msgs/JointState (fields "
                f"{', '.join(field_names) or 'none'})"
            )
    return None


def _unresolved(desc: Any, known: set[str]) -> str | None:
    """The first type name a rosbags field descriptor refers to that is not defined."""
    kind, detail = desc
    if kind.name == "NAME":
        return None if detail in known else str(detail)
    if kind.name in ("ARRAY", "SEQUENCE"):
        return _unresolved(detail[0], known)
    return None


def _builtin_types() -> set[str]:
    """Types a schema may use without defining them (time, duration, std headers)."""
    return {
        "builtin_interfaces/msg/Time",
        "builtin_interfaces/msg/Duration",
        "std_msgs/msg/Header",
    }


# --------------------------------------------------------------------------------------------
# Decoding


def decode_joint_messages(
    path: str | os.PathLike[str], topic: str, channels: list[McapChannel],
    messages: RawMessages, first_index: int = 0,
) -> tuple[list[JointBatch], int]:
    """JointState batches of ``messages`` (all on ``topic``, from ``channels``), and how many
    messages the bulk decoder had to take one by one.

    Decoded per encoding (cdr, ros1, json), each batch in log-time order: times are integer
    nanoseconds since the UNIX epoch, positions rad or m.  ``first_index``: how many of the
    topic's messages came before these (chunked reads), so that error messages count messages
    over the whole file.  A message that does not decode is a `LogReadError` naming ``path``.
    """
    from lcest.formats.jointstate import decode_joint_states

    if not messages.data:
        return [], 0
    channel_ids = np.array(messages.channel, dtype=np.int64)
    log_ns = _as_int64(path, messages.log_ns)
    batches: list[JointBatch] = []
    slow = 0
    by_encoding: dict[str, list[int]] = {}
    for channel in channels:
        by_encoding.setdefault(channel.encoding, []).append(channel.id)
    for encoding, ids in sorted(by_encoding.items()):
        rows = np.flatnonzero(np.isin(channel_ids, ids))
        rows = rows[np.argsort(log_ns[rows], kind="stable")]
        if rows.size == len(messages.data) and (rows[1:] > rows[:-1]).all():
            blobs = messages.data  # one channel, already in log-time order: no copy of the list
        else:
            blobs = [messages.data[i] for i in rows.tolist()]
        if encoding == "json":
            batches.extend(_decode_json(path, topic, blobs, log_ns[rows], first_index))
            continue
        enc: Literal["cdr", "ros1"] = "cdr" if encoding == "cdr" else "ros1"
        decoded = decode_joint_states(blobs, log_ns[rows], enc, str(path), topic,
                                      first_index=first_index)
        batches.extend(decoded.batches)
        slow += decoded.slow_path
    return batches, slow


def _as_int64(path: str | os.PathLike[str], values: list[int]) -> NDArray[np.int64]:
    """mcap log times are uint64; anything past int64 is not a real time."""
    array = np.array(values, dtype=np.uint64)
    if array.size and int(array.max()) > 2**63 - 1:
        raise LogReadError(path, "a message log time is beyond the year 2262 (corrupt file)")
    return array.astype(np.int64)


def _json_stamp(message: dict[str, Any]) -> int:
    header = message.get("header")
    if not isinstance(header, dict):
        return 0
    stamp = header.get("stamp")
    if not isinstance(stamp, dict):
        return 0
    sec = stamp.get("sec", stamp.get("secs", 0))
    nsec = stamp.get("nanosec", stamp.get("nsecs", stamp.get("nsec", 0)))
    if not isinstance(sec, int) or not isinstance(nsec, int) or isinstance(sec, bool):
        raise ValueError("header.stamp sec/nanosec must be integers")
    return sec * 1_000_000_000 + nsec


def _decode_json(path: str | os.PathLike[str], topic: str, blobs: list[bytes],
                 log_ns: NDArray[np.int64], first_index: int = 0) -> list[JointBatch]:
    """JSON JointState objects, grouped by joint-name list."""
    groups: dict[tuple[str, ...], list[int]] = {}
    stamps: NDArray[np.int64] = np.zeros(len(blobs), dtype=np.int64)
    rows: list[tuple[list[float], list[float], list[float]]] = []
    for index, blob in enumerate(blobs):
        where = f"topic {topic}: message {first_index + index}"
        try:
            message = json.loads(blob)
            if not isinstance(message, dict):
                raise ValueError("not a JSON object")
            names = message.get("name")
            position = message.get("position")
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise ValueError("'name' is not a list of strings")
            if not isinstance(position, list) or len(position) != len(names):
                raise ValueError(f"'position' does not have one value per name ({len(names)})")
            extra = []
            for key in ("velocity", "effort"):
                values = message.get(key) or []
                if not isinstance(values, list) or len(values) not in (0, len(names)):
                    raise ValueError(f"'{key}' is neither empty nor one value per name")
                extra.append(values)
            stamps[index] = _json_stamp(message)
        except (ValueError, UnicodeDecodeError, OverflowError, RecursionError) as exc:
            raise LogReadError(path, f"{where} is not a JSON JointState: {exc}") from None
        groups.setdefault(tuple(names), []).append(index)
        rows.append((position, extra[0], extra[1]))
    batches = []
    for names, members in groups.items():
        k = len(names)
        try:
            position = np.array([rows[i][0] for i in members], dtype=np.float64).reshape(-1, k)
            velocity = _optional([rows[i][1] for i in members], k)
            effort = _optional([rows[i][2] for i in members], k)
        except (ValueError, TypeError) as exc:
            raise LogReadError(
                path, f"topic {topic}: a JSON JointState holds a non-numeric value ({exc})"
            ) from None
        member_rows = np.array(members, dtype=np.int64)
        batches.append(JointBatch(
            names=names, header_ns=stamps[member_rows], log_ns=log_ns[member_rows], position=position,
            velocity=velocity, effort=effort,
        ))
    return batches


def _optional(values: list[list[float]], k: int) -> NDArray[np.float64] | None:
    """Rows of per-joint values, NaN where a message carried none; None if none carried any."""
    if not any(values):
        return None
    out = np.full((len(values), k), math.nan)
    full = [i for i, v in enumerate(values) if v]
    out[full] = np.array([values[i] for i in full], dtype=np.float64).reshape(-1, k)
    return out

"""Incremental readers: joint data of a log that is still being written, parsed as bytes arrive.

`lcest.follow` (``lcest estimate --follow``) hands every read of a growing CSV file, CSV on
standard input or a growing mcap file to an `lcest.formats.base.IncrementalReader`: only
complete lines (CSV) and complete records (mcap) are decoded, a partial last one waits for the
rest.  The decoding is the batch readers' own (`lcest.formats.csv.parse_header` and
`decode_block`, `lcest.formats.mcap.McapStream` and `decode_joint_messages`), topic choice is
`lcest.formats.base.choose_topic` over the channels seen so far.

`StreamNormaliser` then does, sample batch by sample batch, what `lcest.jointlog.normalise` does
for a whole log, as far as a stream allows: the same degree conversion and non-finite filter
(`degrees_to_radians`, `finite_rows`), one joint order, and counts in a `NormalisationCounts`.
What a stream cannot do it refuses per sample instead: a sample not newer than the newest one
accepted is dropped (``stale_across_chunks``: a stream cannot sort what it already handed on),
and with ``time_source="auto"`` the first sample's header stamp decides the clock (zero: log
time) since later samples cannot switch the whole log; later zero header stamps under header
time are dropped (``zero_stamps``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from lcest.formats.base import ReadOptions, TopicInfo, choose_topic, is_joint_state

from lcest.errors import LcestError, LogReadError, Setting, spell
from lcest.jointlog import (
    FloatArray,
    IntArray,
    JointBatch,
    NormalisationCounts,
    degrees_to_radians,
    finite_rows,
)

if TYPE_CHECKING:
    from lcest.formats.base import IncrementalReader
    from lcest.formats.csv import CsvHeader
    from lcest.formats.mcap import McapChannel, RawMessages

log = logging.getLogger(__name__)

#: A CSV line longer than this is not a joint sample; refusing it bounds the buffered tail.
MAX_LINE_BYTES = 1 << 20


class CsvIncremental:
    """Incremental CSV: wide (time + joints) and ``rostopic echo -p`` layouts.

    Complete lines are cut from the input here; `lcest.formats.csv` parses the header
    (`parse_header`) and decodes each block of rows (`decode_block`), naming bad lines and cells.
    """

    topics: tuple[TopicInfo, ...] | None = None  # CSV has no topics
    topic: str | None = None

    def __init__(self, name: str) -> None:
        self.name = name
        self.finished = False
        self.file_time = True  # a wide CSV's time column is the file's clock
        self._tail = b""
        self._header: CsvHeader | None = None
        self._line = 0  # file lines consumed so far (the next block starts at line + 1)

    @property
    def pending_bytes(self) -> int:
        return len(self._tail)

    def feed(self, data: bytes) -> list[JointBatch]:
        """Batches from the complete lines in ``data`` (plus what was left over before)."""
        buffer = self._tail + data if self._tail else data
        cut = buffer.rfind(b"\n")
        if cut < 0:
            self._tail = buffer
            if len(buffer) > MAX_LINE_BYTES:
                raise LogReadError(
                    self.name,
                    f"line {self._line + 1} is longer than {MAX_LINE_BYTES} bytes without a "
                    "newline: not a CSV joint log",
                )
            return []
        self._tail = buffer[cut + 1 :]
        return self._parse(buffer[: cut + 1])

    def finish(self) -> list[JointBatch]:
        """At EOF: the last line is complete even without its newline."""
        tail, self._tail = self._tail, b""
        if not tail.strip():
            return []
        return self._parse(tail + b"\n")

    def _parse(self, block: bytes) -> list[JointBatch]:
        from lcest.formats import csv as csv_format

        if b"\x00" in block:
            raise LogReadError(self.name, "contains NUL bytes: this is a binary file, not a CSV")
        if b"\r" in block:
            block = block.replace(b"\r\n", b"\n")
        if self._header is None:
            if self._line == 0 and block.startswith(b"\xef\xbb\xbf"):
                block = block[3:]
            header = csv_format.parse_header(self.name, block)
            if header is None:
                self._line += block.count(b"\n")  # only blank or comment lines so far
                return []
            self._header = header
            # Without header stamps the file's own time column is the only clock (as batch
            # reading).
            self.file_time = not header.header_stamps
            self._line += header.line
            block = block[header.body_offset :]
        first_line = self._line
        self._line += block.count(b"\n")
        return csv_format.decode_block(self.name, self._header, block, first_line)


class McapIncremental:
    """Complete records of an mcap file being written; the file's own reader decodes them.

    `lcest.formats.mcap.McapStream` walks the records and keeps the schemas and channels; this
    picks the JointState topic (`choose_topic` over the channels seen so far) and decodes its
    messages per feed with the reader's decoder (cdr, ros1, json).  The data section ends with
    the DataEnd record: then ``finished`` is true.
    """

    file_time = False

    def __init__(self, name: str, topic: str | None) -> None:
        from lcest.formats import mcap as mcap_format

        self.name = name
        self._requested = topic
        self._stream = mcap_format.McapStream(name, self._wanted)
        self.topic: str | None = None  # the chosen topic, once a message on it arrived

    @property
    def finished(self) -> bool:
        return self._stream.finished

    @property
    def pending_bytes(self) -> int:
        return self._stream.pending_bytes

    @property
    def topics(self) -> tuple[TopicInfo, ...]:
        """The topics seen so far, with their message types and counts."""
        seen: dict[str, TopicInfo] = {}
        for channel in self._stream.channels.values():
            seen.setdefault(channel.topic, TopicInfo(channel.topic, channel.msgtype, channel.count))
        return tuple(seen.values())

    def feed(self, data: bytes) -> list[JointBatch]:
        if self.finished:
            return []
        return self._decode(self._stream.feed(data))

    def finish(self) -> list[JointBatch]:
        return []

    def _wanted(self, channel: McapChannel) -> bool:
        """Whether a message on ``channel`` is joint data to follow (picks the topic)."""
        if self._requested is not None and channel.topic != self._requested:
            return False  # the requested topic may still appear
        if self._requested is None and not is_joint_state(channel.msgtype):
            return False
        # topics with messages so far (a channel announced but silent does not compete)
        seen = tuple(t for t in self.topics if t.count)
        chosen = choose_topic(self.name, seen, self._requested)
        if channel.problem is not None:
            raise LogReadError(
                self.name, f"topic {channel.topic} cannot be decoded: {channel.problem}"
            )
        self.topic = chosen.name
        return True

    def _decode(self, messages: RawMessages) -> list[JointBatch]:
        from lcest.formats import mcap as mcap_format

        if not messages.data or self.topic is None:
            return []
        channels = [self._stream.channels[i] for i in dict.fromkeys(messages.channel)]
        batches, _slow = mcap_format.decode_joint_messages(
            self.name, self.topic, channels, messages
        )
        return batches


class SniffedIncremental:
    """A file that may start out empty: the CSV or mcap reader, picked from its first bytes."""

    def __init__(self, path: Path, topic: str | None) -> None:
        self.name = str(path)
        self._path = path
        self._topic = topic
        self.inner: CsvIncremental | McapIncremental | None = None
        self._head = b""

    @property
    def finished(self) -> bool:
        return self.inner is not None and self.inner.finished

    @property
    def pending_bytes(self) -> int:
        return len(self._head) if self.inner is None else self.inner.pending_bytes

    @property
    def file_time(self) -> bool:
        return self.inner is not None and self.inner.file_time

    @property
    def topic(self) -> str | None:
        return None if self.inner is None else self.inner.topic

    @property
    def topics(self) -> tuple[TopicInfo, ...] | None:
        return None if self.inner is None else self.inner.topics

    def feed(self, data: bytes) -> list[JointBatch]:
        if self.inner is None:
            self._head += data
            if not self._decide():
                return []
            data, self._head = self._head, b""
        assert self.inner is not None
        return self.inner.feed(data)

    def finish(self) -> list[JointBatch]:
        return [] if self.inner is None else self.inner.finish()

    def _decide(self) -> bool:
        from lcest.formats import csv as csv_format
        from lcest.formats import mcap as mcap_format

        head = self._head
        magic = mcap_format.MAGIC
        if head.startswith(magic):
            self.inner = McapIncremental(self.name, self._topic)
            return True
        if len(head) < len(magic) and magic.startswith(head):
            return False  # could still become an mcap file
        if csv_format.CsvReader.sniff(self._path, head[:4096]):
            self.inner = CsvIncremental(self.name)
            return True
        what = "a binary file"
        try:
            from lcest.formats import detect_reader

            what = f"a {detect_reader(self._path).format} log"
        except LcestError:
            pass
        raise LogReadError(
            self.name,
            [f"is {what}; ", Setting("follow"), " reads a growing CSV file, CSV on standard input "
             "(-) or a growing mcap file; estimate a finished log without ", Setting("follow")],
        )


def open_incremental(path: Path, topic: str | None = None) -> IncrementalReader:
    """The incremental reader of a growing file at ``path`` (CSV or mcap, known once its first
    bytes arrive); ``topic``: the JointState topic to read from an mcap file (None: the only
    one)."""
    return SniffedIncremental(path, topic)


class StreamNormaliser:
    """`lcest.jointlog.normalise` for samples arriving in order: time-source choice, angle units,
    the finite filter and the in-order filter, counted in a `NormalisationCounts` (see the module
    docstring for what differs from a whole-log read, and why)."""

    def __init__(self, options: ReadOptions, name: str) -> None:
        self._options = options
        self._name = name
        self._use_header: bool | None = None
        self._newest: int | None = None
        self._names: tuple[str, ...] | None = None
        self.counts = NormalisationCounts()

    def accept(self, batches: list[JointBatch], file_time: bool) -> Iterator[
        tuple[tuple[str, ...], IntArray, FloatArray]
    ]:
        """(names, stamps ns, positions rad/m) of the accepted samples of each batch."""
        for batch in batches:
            if len(batch.log_ns) == 0:
                continue
            names, position = batch.names, batch.position
            if self._names is None:
                self._names = names
            elif names != self._names and sorted(names) == sorted(self._names):
                order = [names.index(n) for n in self._names]
                names, position = self._names, position[:, order]
            stamps = self._stamps(batch, file_time)
            position = np.asarray(position, dtype=np.float64)
            if self._options.angle_unit == "deg":
                position = degrees_to_radians(names, position, self._options.linear_joints)
            keep = np.ones(stamps.size, dtype=bool)
            zero_stamps = non_finite = 0
            if self._use_header and not file_time:
                zero = batch.header_ns == 0
                zero_stamps = int(np.count_nonzero(zero))
                keep &= ~zero
            finite = finite_rows(position)
            non_finite = int(np.count_nonzero(keep & ~finite))
            keep &= finite
            stamps, position = stamps[keep], position[keep]
            stale = 0
            if stamps.size:
                # Newest stamp before each sample (including earlier feeds): in order iff newer.
                before = np.maximum.accumulate(stamps)
                previous = np.empty_like(before)
                previous[0] = np.iinfo(np.int64).min if self._newest is None else self._newest
                previous[1:] = np.maximum(before[:-1], previous[0])
                newer = stamps > previous
                stale = int(stamps.size - np.count_nonzero(newer))
                if stale:
                    if self.counts.stale_across_chunks == 0:
                        log.warning(
                            "%s: dropping samples whose stamp is not newer than the newest one "
                            "so far (out of order or duplicate); %s cannot sort a stream",
                            self._name, spell(Setting("follow")),
                        )
                    stamps, position = stamps[newer], position[newer]
            self.counts = self.counts + NormalisationCounts(
                stale_across_chunks=stale, non_finite=non_finite, zero_stamps=zero_stamps
            )
            if stamps.size == 0:
                continue
            self._newest = int(stamps[-1]) if self._newest is None else max(
                self._newest, int(stamps[-1])
            )
            yield names, stamps, np.ascontiguousarray(position)

    def _stamps(self, batch: JointBatch, file_time: bool) -> IntArray:
        if file_time:
            return np.asarray(batch.log_ns, dtype=np.int64)
        if self._use_header is None:
            source = self._options.time_source
            if source == "auto":
                self._use_header = bool(batch.header_ns[0] != 0)
            else:
                self._use_header = source == "header"
            if not self._use_header and source == "auto":
                log.warning("%s: the first header stamp is zero: using log time", self._name)
        chosen = batch.header_ns if self._use_header else batch.log_ns
        return np.asarray(chosen, dtype=np.int64)

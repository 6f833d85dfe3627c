"""Joint-log readers: one module per format behind one interface, picked by magic bytes.

Use :func:`read_log` to get a `JointLog`, :func:`iter_log_chunks` to get it in consecutive pieces
of bounded size (big logs), and :func:`inspect_log` for the topics of a log.
"""

from __future__ import annotations

import importlib
import logging
import os
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
from lcest.formats.base import (
    LogInfo,
    RawChunk,
    Reader,
    ReadOptions,
    TopicInfo,
    WholeReadRequired,
)

from lcest.errors import LogReadError
from lcest.jointlog import (
    CHUNK_SAMPLES,
    JointBatch,
    JointLog,
    NormalisationCounts,
    drop_notes,
    normalise,
)

__all__ = [
    "CHUNK_SAMPLES",
    "LogInfo",
    "ReadOptions",
    "TopicInfo",
    "WholeReadRequired",
    "detect_reader",
    "inspect_log",
    "iter_log_chunks",
    "read_log",
]

log = logging.getLogger(__name__)

# Module name -> reader class name, in detection order.  Adding a format is adding a file here.
_READERS: tuple[tuple[str, str], ...] = (
    ("lcest.formats.rosbag2", "Rosbag2Reader"),
    ("lcest.formats.mcap", "McapReader"),
    ("lcest.formats.rosbag1", "Rosbag1Reader"),
    ("lcest.formats.csv", "CsvReader"),
)

_HEAD_BYTES = 64


def _reader_classes() -> list[type[Reader]]:
    return [getattr(importlib.import_module(mod), cls) for mod, cls in _READERS]


def detect_reader(path: str | os.PathLike[str]) -> Reader:
    """The reader for ``path``: magic bytes first, then the suffix.

    ``-`` is CSV on stdin.  Raises `LogReadError` for missing, empty, unreadable or unknown files.
    """
    text = os.fspath(path)
    classes = _reader_classes()
    if text == "-":
        return next(c for c in classes if c.format == "csv")()
    p = Path(text)
    if not p.exists():
        raise LogReadError(p, "no such file or directory")
    head = b""
    if p.is_file():
        try:
            with p.open("rb") as handle:
                head = handle.read(_HEAD_BYTES)
        except OSError as exc:
            raise LogReadError(p, f"cannot open: {exc.strerror or exc}") from None
        if not head:
            raise LogReadError(p, "file is empty (0 bytes)")
    elif not p.is_dir():
        raise LogReadError(p, "not a regular file or directory")
    for cls in classes:
        if cls.sniff(p, head):
            return cls()
    suffix = p.suffix.lower()
    for cls in classes:
        if suffix in cls.suffixes:
            if p.is_dir():
                break
            raise LogReadError(
                p, f"has suffix {suffix} but its contents are not a {cls.format} log "
                "(wrong magic bytes: truncated, corrupt or renamed?)"
            )
    if p.is_dir():
        raise LogReadError(p, "directory holds no ROS 2 bag (no metadata.yaml, .db3 or .mcap)")
    raise LogReadError(
        p, "unknown log format; lcest reads ROS 1 .bag, ROS 2 bags (.db3/.mcap), .mcap and CSV"
    )


def read_log(
    path: str | os.PathLike[str], options: ReadOptions | None = None
) -> JointLog:
    """Read one joint log into a normalised `JointLog`.

    The reader is chosen from the file's magic bytes and suffix (`detect_reader`).

    Args:
        path: A CSV file, a ROS 1 ``.bag``, a ROS 2 bag (folder, ``.db3`` or ``.mcap``) or an
            ``.mcap`` file.
        options: Topic, time source, joint names and units to read with; None: the defaults.

    Returns:
        The log's samples sorted by time, in one consistent joint order.

    Raises:
        LogReadError: The file cannot be read, is of no known format or holds no usable joint
            data.
        TopicError: The requested topic does not exist, or several JointState topics leave the
            choice open.
    """
    reader = detect_reader(path)
    return reader.read(Path(os.fspath(path)), options or ReadOptions())


def inspect_log(path: str | os.PathLike[str]) -> LogInfo:
    """The format, storage and topics of a log, without decoding joint data."""
    reader = detect_reader(path)
    return reader.inspect(Path(os.fspath(path)))


class _Fallback(Exception):
    """This chunk shows the log needs whole-log normalisation (the message says why)."""


class _ChunkJoiner:
    """Normalises the raw chunks of one log one at a time, consistently across chunks.

    What `normalise` decides for a whole log must be decided the same way for every chunk, or
    the chunks must not be used: a time-source choice (any zero header stamp switches a whole
    log to log time) and merging partial name lists both need the whole log, so they raise
    `_Fallback`.  Sorting cannot reach back into chunks already handed on: a sample not newer
    than the last sample of the previous chunk is dropped and counted (as ``lcest estimate
    --follow`` does).  Counts and warnings accumulate over the chunks.
    """

    def __init__(self, options: ReadOptions) -> None:
        self.options = options
        self.names: frozenset[str] | None = None
        self.order: tuple[str, ...] | None = None
        self.last_ns: int | None = None
        self.counts = NormalisationCounts()
        self.reader_notes: list[str] = []

    def notes(self) -> tuple[str, ...]:
        """Warnings so far, in the order and wording `normalise` gives for a whole log."""
        return (*self.reader_notes, *drop_notes(self.counts))

    def add(self, raw: RawChunk) -> JointLog | None:
        """The normalised samples of ``raw`` that follow the previous chunks (None if none)."""
        for note in raw.warnings:
            if note not in self.reader_notes:
                self.reader_notes.append(note)
        self.counts = self.counts + raw.counts
        batches = [b for b in raw.batches if len(b.header_ns)]
        if not batches:
            return None
        name_sets = {frozenset(b.names) for b in batches}
        if len(name_sets) > 1 or (self.names is not None and name_sets != {self.names}):
            raise _Fallback("partial joint name lists from several publishers need merging")
        if not raw.file_time and self.options.time_source != "log" and any(
            bool((b.header_ns == 0).any()) for b in batches
        ):
            raise _Fallback("zero header stamps decide the time source for the whole log")
        stale = 0
        if self.last_ns is not None:
            # Before sorting, so a stale sample counts once (dropped), not also as sorted.
            batches, stale = _newer_than(
                batches, self.last_ns, raw.file_time or self.options.time_source == "log"
            )
            if not batches:
                self.counts = self.counts + NormalisationCounts(stale_across_chunks=stale)
                return None
        part = normalise(batches, raw.source, **self.options.normalising(),
                         file_time=raw.file_time, log_notes=False, allow_empty=True)
        if self.order is None:
            self.names, self.order = name_sets.pop(), part.joint_names
        elif part.joint_names != self.order:
            columns = [part.joint_names.index(n) for n in self.order]
            part = replace(
                part, joint_names=self.order, position=part.position[:, columns],
                velocity=None if part.velocity is None else part.velocity[:, columns],
                effort=None if part.effort is None else part.effort[:, columns],
            )
        self.counts = self.counts + replace(part.counts, stale_across_chunks=stale)
        if len(part) == 0:
            return None
        self.last_ns = int(part.stamps_ns[-1])
        return replace(part, counts=self.counts, warnings=self.notes())


def _newer_than(batches: list[JointBatch], last_ns: int, log_time: bool) -> tuple[
    list[JointBatch], int
]:
    """The rows of ``batches`` stamped after ``last_ns`` (log or header time), and how many
    were not."""
    kept: list[JointBatch] = []
    stale = 0
    for batch in batches:
        newer = (batch.log_ns if log_time else batch.header_ns) > last_ns
        count = int(newer.size - np.count_nonzero(newer))
        stale += count
        if count == 0:
            kept.append(batch)
        elif count < newer.size:
            kept.append(JointBatch(
                names=batch.names, header_ns=batch.header_ns[newer], log_ns=batch.log_ns[newer],
                position=batch.position[newer],
                velocity=None if batch.velocity is None else batch.velocity[newer],
                effort=None if batch.effort is None else batch.effort[newer],
            ))
    return kept, stale


def iter_log_chunks(
    path: str | os.PathLike[str],
    options: ReadOptions | None = None,
    *,
    chunk_messages: int = CHUNK_SAMPLES,
) -> Iterator[JointLog]:
    """The normalised joint log of ``path`` as consecutive chunks of about ``chunk_messages``.

    Concatenated, the chunks hold the samples `read_log` returns (time order, one joint order),
    with two differences that only messy logs show: sorting and de-duplication work within a
    chunk, and a sample not newer than the last one of the previous chunk is dropped and counted
    (``counts.stale_across_chunks``, with a warning).  Each chunk's ``counts`` and ``warnings``
    are those of the log so far; the last chunk's are the whole log's (they are logged once,
    when the last chunk is handed out).  Topic choice and errors are those of `read_log`.

    Logs whose reader has no ``read_chunks``, CSV on standard input, and logs that need
    whole-log normalisation (partial name lists to merge, zero header stamps, messages stored
    out of log-time order across chunks) are read whole and yielded as one chunk (with a debug
    message saying why).  When that only shows after chunks were yielded, `WholeReadRequired` is
    raised: the caller should start over with `read_log`.
    """
    if chunk_messages < 1:
        raise ValueError(f"chunk_messages must be at least 1, got {chunk_messages}")
    options = options or ReadOptions()
    reader = detect_reader(path)
    p = Path(os.fspath(path))
    read_chunks = getattr(reader, "read_chunks", None)
    if read_chunks is None or os.fspath(path) == "-":
        yield reader.read(p, options)
        return
    joiner = _ChunkJoiner(options)
    pending: JointLog | None = None
    yielded = False
    raw_chunks: Iterator[RawChunk] = read_chunks(p, options, chunk_messages)
    try:
        for raw in raw_chunks:
            part = joiner.add(raw)
            if part is None:
                continue
            if pending is not None:
                # One chunk of look-ahead, so notes only known at the end reach the last chunk.
                yield pending
                yielded = True
            pending = part
    except (_Fallback, WholeReadRequired) as exc:
        close = getattr(raw_chunks, "close", None)
        if close is not None:
            close()
        if yielded:
            raise WholeReadRequired(f"{p}: {exc}") from None
        log.debug("%s: reading the whole log at once: %s", p, exc)
        yield reader.read(p, options)
        return
    if pending is None:
        # No samples at all: the whole read gives exactly the error (or the result) `read_log` does.
        yield reader.read(p, options)
        return
    last = replace(pending, counts=joiner.counts, warnings=joiner.notes())
    for note in last.warnings:
        log.warning("%s: %s", last.source.path, note)
    yield last

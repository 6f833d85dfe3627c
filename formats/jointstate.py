"""Bulk decoding of serialized ``sensor_msgs/JointState`` messages (CDR and ROS 1).

Shared by the ROS 1, ROS 2 and mcap readers.  Most logs repeat the same joint names (and frame id)
in every message, so every message has the same serialized layout and only the stamp, the
sequence number (ROS 1) and the float64 payload differ.  :func:`decode_joint_states` groups messages
by byte length, parses the first message of a group to find the byte offsets of the stamp and of
the position, velocity and effort arrays, checks with numpy that every other message of the group
has the same invariant bytes (encapsulation, frame id, names, array counts), and then copies the
stamps and arrays of all of them at once from strided numpy views into preallocated outputs.  The
work goes in blocks of a few thousand messages, joined into one (messages x bytes) array that stays
in the CPU cache while it is checked and decoded.  Messages that fit no layout go to rosbags' full
deserializer.  Both paths give bit-identical arrays (see ``tests/formats/test_jointstate.py``).

Wire formats (what the layout parser follows, mirroring rosbags' deserializers exactly):

* CDR (ROS 2): a 4-byte encapsulation header (``00 01`` little endian, ``00 00`` big endian, then
  two option bytes), then the body.  Alignment is relative to the body start (byte 4): ``uint32``
  and string lengths on 4, ``float64`` arrays on 8 (only when they have elements).  Strings are a
  ``uint32`` length that counts the terminating NUL, then the bytes.  Sequences are a ``uint32``
  count then the items.  Up to 3 bytes of trailing padding are allowed.
* ROS 1: little endian, no alignment, header ``uint32 seq, int32 sec, uint32 nsec`` (rosbags'
  typestores decode ``sec`` as int32, so do we), strings without NUL, nothing after the message.

Stamps are returned in integer nanoseconds (``sec * 1e9 + nanosec``), arrays in the units of the
message (rad or m for positions, rad/s or m/s for velocities, N m or N for efforts).
"""

from __future__ import annotations

import functools
import logging
import struct
from collections.abc import Generator, Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from lcest.formats.base import RawChunk
from numpy.typing import NDArray

from lcest.errors import LogReadError
from lcest.jointlog import JointBatch, JointLog, LogSource, NormalisationCounts, normalise

if TYPE_CHECKING:
    from lcest.formats.base import ReadOptions
    from rosbags.typesys.store import Typestore

log = logging.getLogger(__name__)

Encoding = Literal["cdr", "ros1"]
Blob = bytes | memoryview

#: The rosbags type name used with the full deserializer (both typestores spell it this way).
_ROSBAGS_TYPE = "sensor_msgs/msg/JointState"
#: At most this many layouts are tried per message length before the rest of that length goes to
#: the full deserializer: bounds the work when many messages share a length but not a layout.
_MAX_LAYOUTS_PER_LENGTH = 8
#: Messages joined and decoded at a time: a block (a few MB) stays in the CPU cache while its
#: invariant bytes are checked and its fields extracted, and bounds the extra memory.
_BLOCK_ROWS = 1 << 13
#: rosbags' default maximum sequence length (typestore.max_sequence_length).
_MAX_SEQUENCE = 2**32 - 1


@dataclass
class DecodedJointStates:
    """The decoded messages of one topic: one `JointBatch` per distinct joint-name list.

    Rows of each batch keep the order of the input messages.  ``slow_path`` counts the messages
    that needed the full (per-message) deserializer.
    """

    batches: list[JointBatch]
    slow_path: int



def normalise_decoded(decoded: DecodedJointStates, source: LogSource, options: ReadOptions) -> JointLog:
    """The `JointLog` of a whole topic's decoded messages, normalised as ``options`` ask (time
    source, angle unit), counting the messages that needed the full deserializer."""
    return normalise(decoded.batches, source, **options.normalising(),
                     counts=NormalisationCounts(skipped_layout_fallbacks=decoded.slow_path))


@dataclass(frozen=True)
class _Layout:
    """Byte layout of one serialized JointState, all offsets from the start of the message."""

    names: tuple[str, ...]
    big_endian: bool
    sec_offset: int
    nsec_offset: int
    # (offset, count) of the position, velocity and effort arrays; offset -1 when empty.
    arrays: tuple[tuple[int, int], tuple[int, int], tuple[int, int]]
    # Byte ranges [start, stop) whose values must match for another message to share this layout.
    invariant: tuple[tuple[int, int], ...]
    # The message the layout was found in (its invariant bytes are the reference).
    reference: NDArray[np.uint8]


class _LayoutError(Exception):
    """The fast parser cannot handle this message (the full deserializer decides)."""


def _align(pos: int, size: int, base: int) -> int:
    """``pos`` rounded up to a multiple of ``size`` relative to ``base`` (CDR body start)."""
    return base + ((pos - base + size - 1) & -size)


def _parse_layout(message: bytes, encoding: Encoding) -> _Layout:
    """Find the byte layout of one JointState message, following rosbags' rules exactly.

    Raises `_LayoutError` for anything rosbags would not accept, or that we do not handle.
    """
    size = len(message)
    invariant: list[range] = []
    if encoding == "cdr":
        if size < 4 or message[0] != 0 or message[1] not in (0, 1):
            raise _LayoutError("invalid CDR encapsulation")
        big_endian = message[1] == 0
        base = 4
        invariant.append(range(2))
    else:
        big_endian = False
        base = 0
    u32 = struct.Struct(">I" if big_endian else "<I").unpack_from
    nul = 1 if encoding == "cdr" else 0

    def read_u32(pos: int) -> int:
        if pos + 4 > size:
            raise _LayoutError("truncated")
        return int(u32(message, pos)[0])

    def read_string(pos: int) -> tuple[str, int]:
        if encoding == "cdr":
            pos = _align(pos, 4, base)
        length = read_u32(pos)
        end = pos + 4 + length
        if length < nul or end > size or (nul and message[end - 1] != 0):
            raise _LayoutError("bad string")
        try:
            text = message[pos + 4 : end - nul].decode()
        except UnicodeDecodeError as exc:
            raise _LayoutError("bad utf-8") from exc
        invariant.append(range(pos, end))
        return text, end

    pos = base
    if encoding == "ros1":
        pos += 4  # seq: differs per message, not invariant
    sec_offset, nsec_offset = pos, pos + 4
    pos += 8
    if pos > size:
        raise _LayoutError("truncated header")
    _, pos = read_string(pos)  # frame_id
    if encoding == "cdr":
        pos = _align(pos, 4, base)
    count = read_u32(pos)
    invariant.append(range(pos, pos + 4))
    pos += 4
    if pos + count * (4 + nul) > size or count > _MAX_SEQUENCE:
        raise _LayoutError("bad name count")
    names = []
    for _ in range(count):
        name, pos = read_string(pos)
        names.append(name)
    arrays: list[tuple[int, int]] = []
    for _ in range(3):
        if encoding == "cdr":
            pos = _align(pos, 4, base)
        count = read_u32(pos)
        invariant.append(range(pos, pos + 4))
        pos += 4
        if pos + count * 8 > size or count > _MAX_SEQUENCE:
            raise _LayoutError("bad array count")
        if count:
            if encoding == "cdr":
                pos = _align(pos, 8, base)
            if pos + 8 * count > size:
                raise _LayoutError("truncated array")
            arrays.append((pos, count))
            pos += 8 * count
        else:
            arrays.append((-1, 0))
    trailing = size - pos
    if trailing < 0 or trailing > (3 if encoding == "cdr" else 0):
        raise _LayoutError("size mismatch")
    merged: list[tuple[int, int]] = []
    for span in invariant:
        if merged and merged[-1][1] == span.start:
            merged[-1] = (merged[-1][0], span.stop)
        elif span.stop > span.start:
            merged.append((span.start, span.stop))
    return _Layout(
        names=tuple(names),
        big_endian=big_endian,
        sec_offset=sec_offset,
        nsec_offset=nsec_offset,
        arrays=(arrays[0], arrays[1], arrays[2]),
        invariant=tuple(merged),
        reference=np.frombuffer(message, dtype=np.uint8),
    )


@dataclass
class _Piece:
    """Decoded rows of messages that share one joint-name list (before joining by names)."""

    names: tuple[str, ...]
    index: NDArray[np.int64]  # message indices into the input, ascending
    header_ns: NDArray[np.int64]
    position: NDArray[np.float64]
    velocity: NDArray[np.float64] | None
    effort: NDArray[np.float64] | None


def _check_shapes(
    names: tuple[str, ...], counts: tuple[int, int, int], path: str, where: str, index: int
) -> None:
    """Array lengths must agree with the names (velocity and effort may be empty)."""
    k = len(names)
    message = f"{where}message {index} (counting from 0)"
    if k == 0:
        raise LogReadError(path, f"{message} has no joint names; the log is not usable joint data")
    if len(set(names)) != k:
        repeated = sorted({n for n in names if names.count(n) > 1})
        raise LogReadError(path, f"{message} repeats joint names {', '.join(repeated)}")
    if counts[0] != k:
        raise LogReadError(
            path, f"{message} has {counts[0]} positions for {k} joint names; "
            "every JointState message must carry one position per name"
        )
    for label, count in (("velocities", counts[1]), ("efforts", counts[2])):
        if count not in (0, k):
            raise LogReadError(
                path, f"{message} has {count} {label} for {k} joint names (expected 0 or {k})"
            )


def _field(rows: NDArray[np.uint8], offset: int, dtype: str, count: int) -> NDArray[Any]:
    """A strided (rows x count) view of the values at ``offset`` of every row (no copy)."""
    view: NDArray[Any] = np.ndarray(
        (rows.shape[0], count), dtype=np.dtype(dtype), buffer=rows, offset=offset,
        strides=(rows.shape[1], np.dtype(dtype).itemsize),
    )
    return view


class _Sink:
    """Decoded rows of one layout, written straight into preallocated, growing arrays.

    Values are copied once, from the strided view over the serialized bytes into the output
    (a byte-order conversion copies the bits unchanged, NaN payloads included).
    """

    def __init__(self, layout: _Layout, capacity: int) -> None:
        self.layout = layout
        self.size = 0
        k = len(layout.names)
        (_, v_n), (_, e_n) = layout.arrays[1], layout.arrays[2]
        self.index = np.empty(capacity, dtype=np.int64)
        self.header_ns = np.empty(capacity, dtype=np.int64)
        self.position = np.empty((capacity, k))
        self.velocity = np.empty((capacity, k)) if v_n else None
        self.effort = np.empty((capacity, k)) if e_n else None

    def _grow(self, needed: int) -> None:
        capacity = max(needed, 2 * self.index.shape[0])
        for name in ("index", "header_ns", "position", "velocity", "effort"):
            old = getattr(self, name)
            if old is not None:
                new = np.empty((capacity, *old.shape[1:]), dtype=old.dtype)
                new[: self.size] = old[: self.size]
                setattr(self, name, new)

    def add(self, rows: NDArray[np.uint8], index: NDArray[np.int64]) -> None:
        """Decode every row of a C-contiguous (messages x bytes) array with this layout."""
        layout = self.layout
        m = rows.shape[0]
        if self.size + m > self.index.shape[0]:
            self._grow(self.size + m)
        end = self.size + m
        order = ">" if layout.big_endian else "<"
        self.index[self.size : end] = index
        sec = _field(rows, layout.sec_offset, order + "i4", 1)[:, 0].astype(np.int64)
        nsec = _field(rows, layout.nsec_offset, order + "u4", 1)[:, 0]
        np.multiply(sec, 1_000_000_000, out=sec)
        np.add(sec, nsec, out=self.header_ns[self.size : end], casting="unsafe")
        targets = (self.position, self.velocity, self.effort)
        for (offset, count), target in zip(layout.arrays, targets, strict=True):
            if target is not None:
                target[self.size : end] = _field(rows, offset, order + "f8", count)
        self.size = end

    def piece(self) -> _Piece:
        n = self.size

        def trim(values: NDArray[Any] | None) -> NDArray[Any] | None:
            if values is None:
                return None
            # A view when (nearly) full; a copy frees the spare capacity otherwise.
            return values[:n] if 2 * n >= values.shape[0] else values[:n].copy()

        position, header_ns, index = trim(self.position), trim(self.header_ns), trim(self.index)
        assert position is not None and header_ns is not None and index is not None
        return _Piece(self.layout.names, index, header_ns, position, trim(self.velocity),
                      trim(self.effort))


def _matching_rows(rows: NDArray[np.uint8], layout: _Layout) -> NDArray[np.bool_]:
    """Which rows have the same invariant bytes as the layout's reference message."""
    same = np.ones(rows.shape[0], dtype=bool)
    for lo, hi in layout.invariant:
        same &= (rows[:, lo:hi] == layout.reference[lo:hi]).all(axis=1)
    return same


@functools.cache
def _typestore(encoding: Encoding) -> Typestore:
    from rosbags.typesys import Stores, get_typestore

    # ROS 1 headers carry ``seq``: only the Noetic store has that Header definition.
    return get_typestore(Stores.ROS1_NOETIC if encoding == "ros1" else Stores.LATEST)


def _deserialize(blob: Blob, encoding: Encoding, path: str, where: str, index: int,
                 first_index: int = 0) -> _Piece:
    """Decode one message with rosbags' full deserializer (errors count from ``first_index``)."""
    from rosbags.serde import SerdeError

    store = _typestore(encoding)
    try:
        if encoding == "cdr":
            message = store.deserialize_cdr(blob, _ROSBAGS_TYPE)
        else:
            message = store.deserialize_ros1(blob, _ROSBAGS_TYPE)
    except (SerdeError, struct.error, ValueError, UnicodeDecodeError, IndexError,
            TypeError, OverflowError) as exc:
        raise LogReadError(
            path, f"{where}message {first_index + index} (counting from 0) is not a valid "
            f"sensor_msgs/JointState ({exc}); the log is corrupt or the topic type is wrong"
        ) from None
    stamp = message.header.stamp  # type: ignore[attr-defined]
    names = tuple(message.name)  # type: ignore[attr-defined]
    pos, vel, eff = (
        np.asarray(getattr(message, field), dtype=np.float64)
        for field in ("position", "velocity", "effort")
    )
    _check_shapes(names, (pos.size, vel.size, eff.size), path, where, first_index + index)
    return _Piece(
        names=names,
        index=np.array([index], dtype=np.int64),
        header_ns=np.array([int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)], dtype=np.int64),
        position=pos.reshape(1, -1),
        velocity=vel.reshape(1, -1) if vel.size else None,
        effort=eff.reshape(1, -1) if eff.size else None,
    )


def _stack_optional(parts: list[NDArray[np.float64] | None], rows: list[int],
                    k: int) -> NDArray[np.float64] | None:
    if all(p is None for p in parts):
        return None
    if len(parts) == 1:
        return parts[0]
    return np.concatenate(
        [np.full((n, k), np.nan) if p is None else p for p, n in zip(parts, rows, strict=True)]
    )


def _concat(parts: list[NDArray[Any]]) -> NDArray[Any]:
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _join_by_names(pieces: list[_Piece], log_ns: NDArray[np.int64]) -> list[JointBatch]:
    """One `JointBatch` per distinct name list, rows in input order."""
    by_names: dict[tuple[str, ...], list[_Piece]] = {}
    for piece in pieces:
        by_names.setdefault(piece.names, []).append(piece)
    batches: list[tuple[int, JointBatch]] = []
    for names, parts in by_names.items():
        index = np.concatenate([p.index for p in parts])
        rows = [p.index.size for p in parts]
        k = len(names)
        position = _concat([p.position for p in parts])
        header_ns = _concat([p.header_ns for p in parts])
        velocity = _stack_optional([p.velocity for p in parts], rows, k)
        effort = _stack_optional([p.effort for p in parts], rows, k)
        if index.size > 1 and not bool(np.all(index[1:] > index[:-1])):
            order = np.argsort(index, kind="stable")
            index, position, header_ns = index[order], position[order], header_ns[order]
            velocity = None if velocity is None else velocity[order]
            effort = None if effort is None else effort[order]
        batches.append((int(index[0]), JointBatch(
            names=names,
            header_ns=header_ns,
            log_ns=log_ns[index],
            position=position,
            velocity=velocity,
            effort=effort,
        )))
    # Batches in order of their first message: the output does not depend on how rows grouped.
    batches.sort(key=lambda item: item[0])
    return [batch for _, batch in batches]


def decode_joint_states(
    blobs: Sequence[bytes | memoryview],
    log_ns: NDArray[np.int64],
    encoding: Literal["cdr", "ros1"],
    path: str,
    topic: str | None = None,
    *,
    first_index: int = 0,
) -> DecodedJointStates:
    """Decode serialized ``sensor_msgs/JointState`` messages into `JointBatch` objects.

    ``blobs`` are the raw messages in log order, ``log_ns`` the recorder's time of each (integer
    nanoseconds).  Messages that share a byte layout are decoded together with numpy; the others
    one by one with rosbags' deserializer.  An undecodable message, or one whose position array
    does not match its names, or whose velocity/effort arrays are neither empty nor full, raises
    `LogReadError` naming ``path``, ``topic`` and the message index, counted from
    ``first_index`` (the number of the topic's messages before ``blobs``, for chunked reads).
    """
    where = f"topic {topic}: " if topic else ""
    log_ns = np.asarray(log_ns, dtype=np.int64).reshape(-1)
    n = len(blobs)
    if log_ns.size != n:
        raise ValueError(f"{n} messages but {log_ns.size} log times")
    if n == 0:
        return DecodedJointStates(batches=[], slow_path=0)
    lengths = np.fromiter(map(len, blobs), dtype=np.int64, count=n)
    order = np.argsort(lengths, kind="stable")
    bounds = np.flatnonzero(np.diff(lengths[order])) + 1
    pieces: list[_Piece] = []
    slow: list[int] = []
    for unsorted in np.split(order, bounds):
        group = np.sort(unsorted)
        length = int(lengths[group[0]])
        if length == 0:
            slow.extend(group.tolist())
            continue
        sinks: list[_Sink] = []
        attempts = 0
        for start in range(0, group.size, _BLOCK_ROWS):
            index = group[start : start + _BLOCK_ROWS]
            if group.size == n:  # one length for the whole input: blocks are plain slices
                joined = b"".join(blobs[start : start + index.size])
            else:
                joined = b"".join([blobs[i] for i in index.tolist()])
            rows = np.frombuffer(joined, dtype=np.uint8).reshape(index.size, length)
            remaining = np.arange(index.size)
            known = iter(sinks)
            while remaining.size:
                sink = next(known, None)
                if sink is None:
                    if attempts >= _MAX_LAYOUTS_PER_LENGTH:
                        break
                    attempts += 1
                    first = int(remaining[0])
                    try:
                        layout = _parse_layout(rows[first].tobytes(), encoding)
                    except _LayoutError:
                        slow.append(int(index[first]))
                        remaining = remaining[1:]
                        continue
                    counts = (layout.arrays[0][1], layout.arrays[1][1], layout.arrays[2][1])
                    _check_shapes(layout.names, counts, path, where,
                                  first_index + int(index[first]))
                    # The first layout of a length usually covers it all: room for every row.
                    sink = _Sink(layout, group.size - start if not sinks else _BLOCK_ROWS)
                    sinks.append(sink)
                if remaining.size == index.size:
                    same = _matching_rows(rows, sink.layout)
                    if bool(same.all()):  # the common case: no row copy
                        sink.add(rows, index)
                        remaining = remaining[:0]
                        break
                    same_at = remaining[same]
                else:
                    same_at = remaining[_matching_rows(rows[remaining], sink.layout)]
                if same_at.size:
                    sink.add(np.ascontiguousarray(rows[same_at]), index[same_at])
                    remaining = np.setdiff1d(remaining, same_at, assume_unique=True)
            slow.extend(index[remaining].tolist())
            del rows, joined
        pieces.extend(sink.piece() for sink in sinks if sink.size)
    if slow:
        log.debug("%s: %s%d of %d messages need the full deserializer", path, where,
                  len(slow), n)
        pieces.extend(_deserialize(blobs[i], encoding, path, where, i, first_index)
                      for i in sorted(slow))
    batches = _join_by_names(pieces, log_ns)
    return DecodedJointStates(batches=batches, slow_path=len(slow))

def decoded_chunks(
    groups: Iterable[tuple[NDArray[np.int64], Sequence[bytes | memoryview]]],
    encoding: Literal["cdr", "ros1"],
    path: str,
    topic: str,
    source: LogSource,
) -> Generator[RawChunk, None, int]:
    """Decode a bag reader's groups of raw JointState messages into `RawChunk` objects, one per
    group, in order, and return the number of messages decoded (``got = yield from ...``: the
    caller checks it against the bag's index).  The one chunk-decoding loop of the ROS 1 and
    ROS 2 bag readers."""
    got = 0
    for log_ns, blobs in groups:
        decoded = decode_joint_states(blobs, log_ns, encoding, path, topic, first_index=got)
        got += len(blobs)
        del blobs
        yield RawChunk(decoded.batches, source, counts=NormalisationCounts(
            skipped_layout_fallbacks=decoded.slow_path))
    return got



def collect_raw(
    messages: Iterable[tuple[object, int, bytes | memoryview]],
) -> tuple[NDArray[np.int64], list[bytes | memoryview]]:
    """Log times (int64 ns) and raw bytes from rosbags' ``(connection, time, data)`` tuples.

    Nothing but the bytes rosbags already made is kept per message.
    """
    times: list[int] = []
    blobs: list[bytes | memoryview] = []
    add_time, add_blob = times.append, blobs.append
    for _, timestamp, data in messages:
        add_time(timestamp)
        add_blob(data)
    return np.array(times, dtype=np.int64), blobs

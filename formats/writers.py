"""Write joint logs in every format lcest reads: wide CSV, ROS 1 bag, ROS 2 bag, bare mcap.

The containers are written by the dependencies' own writers (``rosbags.rosbag1.Writer``,
``rosbags.rosbag2.Writer`` with sqlite3 or mcap storage, ``mcap.writer.Writer`` with the ``ros2``
profile) so that what lcest reads back is what real recorders produce.

The ``sensor_msgs/JointState`` payloads are serialised in bulk.  Every message of a log carries
the same joint names, so every serialised message has the same length and layout and only the
stamp (and, for ROS 1, the header ``seq``) and the value arrays change.  One template message is
serialised by rosbags' own serialiser (``Typestore.serialize_cdr`` / ``serialize_ros1``); the byte
offsets of the varying fields are found from marker values in that template, and the fields of all
messages are then filled with numpy.  This is ~50x faster than one serialiser call per message (a
million-sample benchmark log would otherwise take minutes) and the tests check it byte for byte
against the per-message serialisers.  Bare mcap is written with ``mcap.writer.Writer`` for the
same reason: ``mcap_ros2.writer.Writer`` only accepts message objects and encodes each one through
its dynamic encoder; the file it would write is the same (``ros2`` profile, ``ros2msg`` schema,
``cdr`` channel).

Every output goes through `lcest.atomic.atomic_path` (temporary name, renamed when complete), so
an error or interrupt never leaves a half-written log, for ROS 2 bag folders too.
"""

from __future__ import annotations

import logging
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import NDArray

from lcest.atomic import atomic_path, check_output_path
from lcest.errors import LcestError, OutputError, Setting
from lcest.jointlog import JointLog, LogSource

log = logging.getLogger(__name__)

LogFormat = Literal["csv", "bag", "ros2", "mcap"]
LOG_FORMATS: tuple[str, ...] = ("csv", "bag", "ros2", "mcap")
Ros2Storage = Literal["sqlite3", "mcap"]

_ROS2_TYPE = "sensor_msgs/msg/JointState"
# Messages serialised per numpy block: bounds memory to ~ block x message length bytes.
_BLOCK = 65_536

# Marker values planted in the template message to find the byte offsets of the varying fields.
# They are chosen so that their byte patterns cannot occur by accident in names or counts.
_MARK_SEC = 0x5EC0DE01
_MARK_NSEC = 0x0ABCDEF1
_MARK_SEQ = 0x7E9A5EC1
_MARK_BASE = {"position": 1.0e-300, "velocity": 2.0e-300, "effort": 3.0e-300}


def format_for_path(path: str | os.PathLike[str], fmt: str | None = None) -> LogFormat:
    """The log format for ``path``: ``fmt`` when given, else from the suffix.

    ``.csv`` -> csv, ``.bag`` -> ROS 1 bag, ``.mcap`` -> bare mcap, no suffix -> ROS 2 bag folder,
    ``-`` -> CSV on stdout.
    """
    if os.fspath(path) == "-":
        if fmt not in (None, "csv"):
            raise OutputError(path, f"only CSV can be written to stdout, not {fmt}")
        return "csv"
    if fmt is not None:
        if fmt not in LOG_FORMATS:
            raise OutputError(path, f"unknown log format {fmt!r}; expected one of "
                              f"{', '.join(LOG_FORMATS)}")
        return cast(LogFormat, fmt)
    suffix = Path(path).suffix.lower()
    by_suffix: dict[str, LogFormat] = {".csv": "csv", ".bag": "bag", ".mcap": "mcap", "": "ros2"}
    if suffix not in by_suffix:
        raise OutputError(
            path,
            [f"cannot tell the log format from suffix {suffix!r}; use .csv, .bag, .mcap, a folder "
             "name without suffix (ROS 2 bag) or ", Setting("fmt")],
        )
    return by_suffix[suffix]


def write_log(
    path: str | os.PathLike[str],
    stamps_ns: NDArray[np.int64],
    joint_names: tuple[str, ...] | list[str],
    position: NDArray[np.float64],
    velocity: NDArray[np.float64] | None = None,
    effort: NDArray[np.float64] | None = None,
    *,
    format: LogFormat,
    topic: str = "/joint_states",
    ros2_storage: Ros2Storage = "mcap",
) -> Path:
    """Write a JointState log atomically and return its path.

    ``stamps_ns`` (n,) are UNIX nanoseconds, used both as header stamp and as log (receive) time.
    ``position`` (n, k) is in rad or m, one column per ``joint_names`` entry; ``velocity`` and
    ``effort`` follow the same layout or are ``None`` (empty arrays in the messages).  CSV carries
    positions only (wide: ``time`` in seconds, then one column per joint).
    ``format``: ``csv``, ``bag`` (ROS 1), ``ros2`` (ROS 2 bag folder, ``ros2_storage`` sqlite3 or
    mcap) or ``mcap`` (bare mcap, cdr).  Raises `OutputError` naming ``path``.
    """
    fmt = format_for_path(path, format)
    payload = _validated(path, stamps_ns, joint_names, position, velocity, effort)
    target = Path(path)
    if fmt == "ros2":
        if ros2_storage not in ("sqlite3", "mcap"):
            raise OutputError(path, f"unknown ROS 2 storage {ros2_storage!r}; use sqlite3 or mcap")
        if target.exists():
            # Like `ros2 bag record`: never replace an existing folder (it may be someone's data).
            raise OutputError(path, "already exists; remove it or choose another bag folder name")
    elif os.fspath(path) != "-":
        check_output_path(target)
    try:
        if fmt == "csv":
            _write_csv(os.fspath(path) if os.fspath(path) == "-" else target, payload)
        else:
            with atomic_path(target) as tmp:
                if fmt == "bag":
                    _write_rosbag1(tmp, payload, topic)
                elif fmt == "ros2":
                    _write_rosbag2(tmp, payload, topic, ros2_storage)
                else:
                    _write_mcap(tmp, payload, topic)
    except LcestError:
        raise
    except OSError as exc:
        raise OutputError(path, f"cannot write: {exc.strerror or exc}") from None
    except Exception as exc:  # rosbags WriterError, mcap errors: one line naming the file
        raise OutputError(path, f"cannot write {fmt} log: {type(exc).__name__}: {exc}") from None
    log.info("wrote %d samples of %d joints to %s (%s)", payload.stamps.size,
             len(payload.names), target, fmt)
    return target


def _validated(
    path: str | os.PathLike[str],
    stamps_ns: NDArray[np.int64],
    joint_names: tuple[str, ...] | list[str],
    position: NDArray[np.float64],
    velocity: NDArray[np.float64] | None,
    effort: NDArray[np.float64] | None,
) -> _Payload:
    stamps = np.ascontiguousarray(stamps_ns, dtype=np.int64)
    names = tuple(str(n) for n in joint_names)
    n, k = stamps.shape[0], len(names)
    if stamps.ndim != 1 or n == 0:
        raise OutputError(path, "no samples to write")
    if len(set(names)) != k or k == 0:
        raise OutputError(path, "joint names must be non-empty and unique")
    if np.any(stamps < 0):
        raise OutputError(path, "stamps must be non-negative UNIX nanoseconds")
    arrays: dict[str, NDArray[np.float64] | None] = {}
    for field_name, values in (("position", position), ("velocity", velocity),
                               ("effort", effort)):
        if values is None:
            arrays[field_name] = None
            continue
        array = np.ascontiguousarray(values, dtype=np.float64)
        if array.shape != (n, k):
            raise OutputError(
                path, f"{field_name} has shape {array.shape}, expected ({n}, {k})"
            )
        arrays[field_name] = array
    return _Payload(stamps, names, arrays)


def _write_csv(path: Path | str, payload: _Payload) -> None:
    from lcest.csvout import write_wide_csv

    position = payload.arrays["position"]
    assert position is not None
    joint_log = JointLog(
        stamps_ns=payload.stamps,
        joint_names=payload.names,
        position=position,
        velocity=None,
        effort=None,
        source=LogSource(path=str(path), format="csv"),
        time_source="file",
    )
    write_wide_csv(joint_log, path)


@dataclass(frozen=True)
class _Payload:
    """The validated samples of one log: stamps (ns), names, field -> (n, k) array or None."""

    stamps: NDArray[np.int64]
    names: tuple[str, ...]
    arrays: dict[str, NDArray[np.float64] | None]


@dataclass(frozen=True)
class _Layout:
    """Byte layout of one serialised JointState with fixed names (offsets into the message)."""

    template: bytes
    sec: int
    nsec: int
    seq: int | None
    arrays: dict[str, int]  # field -> offset of the first float64


def _template_message(
    store: Any, names: tuple[str, ...], fields: dict[str, bool], ros1: bool
) -> Any:
    types = store.types
    k = len(names)
    stamp = types["builtin_interfaces/msg/Time"](sec=_MARK_SEC, nanosec=_MARK_NSEC)
    header_type = types["std_msgs/msg/Header"]
    header = (
        header_type(seq=_MARK_SEQ, stamp=stamp, frame_id="")
        if ros1
        else header_type(stamp=stamp, frame_id="")
    )
    values = {
        f: (_markers(f, k) if fields[f] else np.zeros(0, dtype=np.float64))
        for f in ("position", "velocity", "effort")
    }
    return types[_ROS2_TYPE](header=header, name=list(names), **values)


def _markers(field_name: str, k: int) -> NDArray[np.float64]:
    return _MARK_BASE[field_name] * (1.0 + np.arange(k, dtype=np.float64) / 64.0)


def _find_once(blob: bytes, pattern: bytes, what: str) -> int:
    offset = blob.find(pattern)
    if offset < 0 or blob.find(pattern, offset + 1) >= 0:
        raise OutputError(None, f"cannot locate {what} in the serialised JointState template")
    return offset


def _layout(store: Any, names: tuple[str, ...], fields: dict[str, bool], ros1: bool) -> _Layout:
    message = _template_message(store, names, fields, ros1)
    blob = bytes(
        store.serialize_ros1(message, _ROS2_TYPE) if ros1
        else store.serialize_cdr(message, _ROS2_TYPE)
    )
    arrays = {
        f: _find_once(blob, _markers(f, len(names)).astype("<f8").tobytes(), f)
        for f, present in fields.items()
        if present
    }
    return _Layout(
        template=blob,
        sec=_find_once(blob, struct.pack("<I", _MARK_SEC), "stamp seconds"),
        nsec=_find_once(blob, struct.pack("<I", _MARK_NSEC), "stamp nanoseconds"),
        seq=_find_once(blob, struct.pack("<I", _MARK_SEQ), "header seq") if ros1 else None,
        arrays=arrays,
    )


def _put(rows: NDArray[np.uint8], offset: int, values: NDArray[Any]) -> None:
    """Write ``values`` (m, ...) little-endian into bytes ``offset..`` of every row."""
    raw = np.ascontiguousarray(values).view(np.uint8).reshape(rows.shape[0], -1)
    rows[:, offset:offset + raw.shape[1]] = raw


def serialized_messages(
    stamps: NDArray[np.int64],
    names: tuple[str, ...],
    arrays: dict[str, NDArray[np.float64] | None],
    encoding: Literal["cdr", "ros1"],
) -> Iterator[NDArray[np.uint8]]:
    """Serialised JointState messages in blocks: each block is an (m, message length) byte array.

    Byte-identical to rosbags' ``serialize_cdr`` (ROS 2) / ``serialize_ros1`` (ROS 1, ``seq``
    counting from 0) of the same messages; see the module docstring for why it is done in bulk.
    """
    from rosbags.typesys import Stores, get_typestore

    ros1 = encoding == "ros1"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    fields = {f: arrays.get(f) is not None for f in ("position", "velocity", "effort")}
    layout = _layout(store, names, fields, ros1)
    template = np.frombuffer(layout.template, dtype=np.uint8)
    for start in range(0, stamps.size, _BLOCK):
        block = stamps[start:start + _BLOCK]
        rows = np.tile(template, (block.size, 1))
        _put(rows, layout.sec, (block // 1_000_000_000).astype("<u4"))
        _put(rows, layout.nsec, (block % 1_000_000_000).astype("<u4"))
        if layout.seq is not None:
            _put(rows, layout.seq, np.arange(start, start + block.size, dtype="<u4"))
        for field_name, offset in layout.arrays.items():
            values = arrays[field_name]
            assert values is not None
            _put(rows, offset, values[start:start + block.size].astype("<f8"))
        yield rows


def _write_rosbag1(path: Path, payload: _Payload, topic: str) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as writer:
        connection = writer.add_connection(topic, _ROS2_TYPE, typestore=store)
        _write_all(writer.write, connection, payload, "ros1")


def _write_rosbag2(path: Path, payload: _Payload, topic: str, storage: Ros2Storage) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=Writer.VERSION_LATEST, storage_plugin=plugin) as writer:
        connection = writer.add_connection(topic, _ROS2_TYPE, typestore=store)
        _write_all(writer.write, connection, payload, "cdr")


def _write_mcap(path: Path, payload: _Payload, topic: str) -> None:
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    msgdef, _ = store.generate_msgdef(_ROS2_TYPE, ros_version=2)
    with path.open("wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="lcest")
        schema_id = writer.register_schema(_ROS2_TYPE, SchemaEncoding.ROS2, msgdef.encode())
        channel_id = writer.register_channel(topic, MessageEncoding.CDR, schema_id)

        def add(channel: int, stamp: int, data: bytes) -> None:
            writer.add_message(channel, log_time=stamp, data=data, publish_time=stamp)

        _write_all(add, channel_id, payload, "cdr")
        writer.finish()


def _write_all(
    write: Any, connection: Any, payload: _Payload, encoding: Literal["cdr", "ros1"]
) -> None:
    """Hand every serialised message to the container writer (one call per message is its API)."""
    stamps = payload.stamps
    index = 0
    for rows in serialized_messages(stamps, payload.names, payload.arrays, encoding):
        block = stamps[index:index + rows.shape[0]].tolist()
        for row, stamp in zip(rows, block, strict=True):
            write(connection, stamp, row.tobytes())
        index += rows.shape[0]

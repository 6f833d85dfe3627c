"""Joint-log readers: one module per format behind one interface, picked by magic bytes.

Use :func:`read_log` to get a `JointLog` and :func:`inspect_log` for the topics of a log.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

from lcest.formats.base import LogInfo, Reader, ReadOptions, TopicInfo

from lcest.errors import LogReadError
from lcest.jointlog import JointLog

__all__ = ["LogInfo", "ReadOptions", "TopicInfo", "detect_reader", "inspect_log", "read_log"]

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
    """Read one joint log into a normalised `JointLog`."""
    reader = detect_reader(path)
    return reader.read(Path(os.fspath(path)), options or ReadOptions())


def inspect_log(path: str | os.PathLike[str]) -> LogInfo:
    """The format, storage and topics of a log, without decoding joint data."""
    reader = detect_reader(path)
    return reader.inspect(Path(os.fspath(path)))

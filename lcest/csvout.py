"""The normalised wide CSV: ``time`` in seconds, then one column per joint (rad or m)."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from typing import IO

import numpy as np

from lcest.atomic import atomic_open
from lcest.errors import LcestError
from lcest.jointlog import JointLog, degrees_warning

log = logging.getLogger(__name__)


def write_wide_csv(
    joint_log: JointLog,
    path: str | os.PathLike[str],
    joints: tuple[str, ...] | None = None,
    angle_unit: str | None = None,
) -> None:
    """Write ``joint_log`` as wide CSV atomically (``-`` for stdout).

    Times are absolute seconds with nanosecond digits, so the CSV reader gets the stamps back
    exactly; positions are written as the shortest decimal that reads back to the same float.
    Joint values no radian angle reaches (`lcest.jointlog.degrees_warning`) are warned about
    unless the log was read with ``angle_unit="deg"``.
    """
    names, columns = _selection(joint_log, joints)
    if angle_unit != "deg" and len(joint_log):
        chosen = joint_log.position[:, columns]
        warning = degrees_warning(names, np.max(np.abs(chosen), axis=0))
        if warning:
            log.warning("%s: %s", joint_log.source.path, warning)
    with atomic_open(path, "w", newline="") as handle:
        write_rows(handle, joint_log, names, columns)


def write_wide_csv_chunks(
    path: str | os.PathLike[str],
    chunks: Callable[[], Iterator[JointLog]],
    whole: Callable[[], JointLog],
    joints: tuple[str, ...] | None = None,
) -> None:
    """Write a log read chunk by chunk (bounded memory) as wide CSV, atomically.

    ``chunks()`` yields consecutive normalised chunks; if it raises `WholeReadRequired` part way
    (a log that needs whole-log normalisation) the file is rewritten from ``whole()``.
    """
    from lcest.formats import WholeReadRequired

    with atomic_open(path, "w", newline="") as handle:
        header_written = False
        try:
            for chunk in chunks():
                names, columns = _selection(chunk, joints)
                if not header_written:
                    handle.write(",".join(("time", *names)) + "\n")
                    header_written = True
                write_rows(handle, chunk, names, columns, header=False)
        except WholeReadRequired:
            if not handle.seekable():
                raise
            handle.seek(0)
            handle.truncate()
            joint_log = whole()
            names, columns = _selection(joint_log, joints)
            write_rows(handle, joint_log, names, columns)


def _selection(joint_log: JointLog, joints: tuple[str, ...] | None) -> tuple[tuple[str, ...], list[int]]:
    names = joint_log.joint_names if joints is None else joints
    missing = [n for n in names if n not in joint_log.joint_names]
    if missing:
        raise LcestError(
            joint_log.source.path,
            f"joints not in the log: {', '.join(missing)}; it has {', '.join(joint_log.joint_names)}",
        )
    return names, [joint_log.joint_names.index(n) for n in names]


def write_rows(
    handle: IO[str],
    joint_log: JointLog,
    names: tuple[str, ...],
    columns: list[int],
    *,
    header: bool = True,
) -> None:
    """Rows of ``joint_log`` (and the header line unless ``header=False``) into ``handle``."""
    if header:
        handle.write(",".join(("time", *names)) + "\n")
    # Split |stamp| and put the sign in front: floor division would write -0.5 s as -1.500000000.
    magnitude = np.abs(joint_log.stamps_ns)
    sign = np.where(joint_log.stamps_ns < 0, "-", "")
    seconds = magnitude // 1_000_000_000
    nanos = magnitude % 1_000_000_000
    values = joint_log.position[:, columns]
    chunk = 100_000
    for start in range(0, len(joint_log), chunk):
        stop = start + chunk
        stamp_text = np.char.add(
            np.char.add(np.char.add(sign[start:stop], seconds[start:stop].astype(str)), "."),
            np.char.zfill(nanos[start:stop].astype(str), 9),
        ).tolist()
        # repr is the shortest text that reads back to the same float: 0.3, not 0.29999999999999999
        lines = [
            ",".join((stamp, *map(repr, row)))
            for stamp, row in zip(stamp_text, values[start:stop].tolist())
        ]
        handle.write("\n".join(lines) + "\n")

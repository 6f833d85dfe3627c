"""A summary of a joint log for ``lcest info``: format, topics, joints, time span, warnings."""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lcest.errors import LogReadError
from lcest.formats import ReadOptions, WholeReadRequired, detect_reader, iter_log_chunks
from lcest.formats.base import LISTED_TOPICS, MORE_TOPICS, LogInfo, TopicInfo, describe_topics
from lcest.jointlog import JointLog, degrees_warning


def info_document(summaries: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The ``lcest info --json`` document ``{"lcest": 1, "logs": [summary, ...]}`` (schema:
    ``lcest schema info``)."""
    from lcest.report import SCHEMA_VERSION

    return {"lcest": SCHEMA_VERSION, "logs": list(summaries)}


class NoJointStateError(LogReadError):
    """A log with topics but none of them JointState (or not the ``--topic`` asked for): the
    reader's message, and every topic.

    The reader's one-line message names the first `LISTED_TOPICS` topics and counts the rest;
    `listed` is that message for a caller that prints `topic_lines` above it, `complete` names
    every topic itself (JSON output, which keeps stdout one document).
    """

    def __init__(self, error: LogReadError, info: LogInfo) -> None:
        super().__init__(error.path, error.message)
        self.info = info

    def _with(self, rest: str) -> LogReadError:
        shown = describe_topics(self.info.topics)
        message = self.message.replace(shown, rest) if shown in self.message else self.message
        return LogReadError(self.path, message)

    def listed(self) -> LogReadError:
        rest = len(self.info.topics) - LISTED_TOPICS
        short = describe_topics(self.info.topics).replace(
            MORE_TOPICS.format(rest=rest), f" and {rest} more (all listed above)"
        )
        return self._with(short)

    def complete(self) -> LogReadError:
        return self._with(describe_topics(self.info.topics, limit=None))


def topic_lines(topics: tuple[TopicInfo, ...]) -> list[str]:
    """``name  type  N messages`` lines of every topic, for `format_summary` and error listings."""
    return [f"     {t.name}  {t.msgtype}  {t.count} messages" for t in topics]


def summarise(path: str | os.PathLike[str], options: ReadOptions | None = None) -> dict[str, Any]:
    """Inspect and read ``path``; return a JSON-ready summary (times in seconds).

    The log is read in chunks (`iter_log_chunks`), keeping only the first and last stamps and
    counts, so memory stays bounded on big logs.
    """
    options = options or ReadOptions()
    reader = detect_reader(path)
    p = Path(os.fspath(path))
    info: LogInfo = reader.inspect(p) if os.fspath(path) != "-" else LogInfo("-", "csv", None, ())
    try:
        try:
            span = _Span.of(iter_log_chunks(path, options))
        except WholeReadRequired:
            span = _Span.of([reader.read(p, options)])
    except LogReadError as exc:
        wanted = options.topic
        if info.topics and (
            (wanted is None and not any(t.is_joint_state for t in info.topics))
            or (wanted is not None and all(t.name != wanted for t in info.topics))
        ):
            raise NoJointStateError(exc, info) from None
        raise
    last = span.last
    unit_warning = None
    if options.angle_unit != "deg" and span.largest is not None:
        unit_warning = degrees_warning(last.joint_names, span.largest)
    duration = float(span.end_ns - span.start_ns) * 1e-9 if span.samples > 1 else 0.0
    return {
        "log": os.fspath(path),
        "format": info.format,
        "storage": info.storage,
        "topics": [
            {"name": t.name, "type": t.msgtype, "count": t.count, "encoding": t.encoding}
            for t in info.topics
        ],
        "topic": last.source.topic,
        "joint_names": list(last.joint_names),
        "samples": span.samples,
        "start": float(span.start_ns) * 1e-9,
        "end": float(span.end_ns) * 1e-9,
        "start_ns": span.start_ns,
        "end_ns": span.end_ns,
        "duration": duration,
        "rate_hz": (span.samples - 1) / duration if duration > 0 else None,
        "time_source": last.time_source,
        "has_velocity": span.has_velocity,
        "has_effort": span.has_effort,
        # A reader may report the same note from inspect and from read: list it once.
        "warnings": list(dict.fromkeys(
            [*info.warnings, *last.warnings, *([unit_warning] if unit_warning else [])]
        )),
    }


@dataclass
class _Span:
    """What `summarise` needs of a log's samples: counts, first and last stamps (ns)."""

    last: JointLog
    samples: int
    start_ns: int
    end_ns: int
    has_velocity: bool
    has_effort: bool
    largest: Any = None  # each joint's largest absolute value, for `degrees_warning`

    @classmethod
    def of(cls, chunks: Iterable[JointLog]) -> _Span:
        span: _Span | None = None
        for chunk in chunks:
            if span is None:
                span = cls(chunk, 0, int(chunk.stamps_ns[0]), 0, False, False)
            span.last = chunk
            span.samples += len(chunk)
            span.end_ns = int(chunk.stamps_ns[-1])
            span.has_velocity |= chunk.velocity is not None
            span.has_effort |= chunk.effort is not None
            if chunk.position.size:
                reach = np.max(np.abs(chunk.position), axis=0)
                span.largest = reach if span.largest is None else np.maximum(span.largest, reach)
        assert span is not None  # iter_log_chunks yields at least one chunk or raises
        return span


def _exact_seconds(stamp_ns: int) -> str:
    """Nanosecond stamp as seconds with all nine decimals exact (floats lose the last ones)."""
    sign = "-" if stamp_ns < 0 else ""
    seconds, nanos = divmod(abs(stamp_ns), 1_000_000_000)
    return f"{sign}{seconds}.{nanos:09d}"


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines for one summary."""
    lines = [f"{summary['log']}"]
    storage_names = {"none": "uncompressed", "wide": "wide: time + joint columns",
                     "rostopic-echo": "rostopic echo -p"}
    storage = (
        f" ({storage_names.get(summary['storage'], summary['storage'])})"
        if summary["storage"] else ""
    )
    lines.append(f"  format       {summary['format']}{storage}")
    if summary["topics"]:
        lines.append("  topics")
        for topic in summary["topics"]:
            mark = "*" if topic["name"] == summary["topic"] else " "
            lines.append(f"   {mark} {topic['name']}  {topic['type']}  {topic['count']} messages")
    lines.append(f"  joints       {', '.join(summary['joint_names'])}")
    lines.append(f"  samples      {summary['samples']}")
    lines.append(f"  start        {_exact_seconds(summary['start_ns'])} s")
    lines.append(f"  end          {_exact_seconds(summary['end_ns'])} s")
    rate = summary["rate_hz"]
    rate_text = "n/a (one sample)" if rate is None else f"{rate:.3f} Hz"
    lines.append(f"  duration     {summary['duration']:.3f} s, mean rate {rate_text}")
    lines.append(f"  time source  {summary['time_source']}")
    extras = [name for name, flag in (("velocity", summary["has_velocity"]),
                                      ("effort", summary["has_effort"])) if flag]
    lines.append(f"  fields       position{''.join(', ' + e for e in extras)}")
    for warning in summary["warnings"]:
        lines.append(f"  warning      {warning}")
    return "\n".join(lines)

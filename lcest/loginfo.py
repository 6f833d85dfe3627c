"""A summary of a joint log for ``lcest info``: format, topics, joints, time span, warnings."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

from lcest.formats import ReadOptions, detect_reader
from lcest.formats.base import LogInfo
from lcest.jointlog import JointLog


def summarise(path: str | os.PathLike[str], options: ReadOptions | None = None) -> dict[str, Any]:
    """Inspect and read ``path``; return a JSON-ready summary (times in seconds)."""
    options = options or ReadOptions()
    reader = detect_reader(path)
    p = Path(os.fspath(path))
    info: LogInfo = reader.inspect(p) if os.fspath(path) != "-" else LogInfo("-", "csv", None, ())
    joint_log: JointLog = reader.read(p, options)
    return {
        "log": os.fspath(path),
        "format": info.format,
        "storage": info.storage,
        "topics": [
            {"name": t.name, "type": t.msgtype, "count": t.count, "encoding": t.encoding}
            for t in info.topics
        ],
        "topic": joint_log.source.topic,
        "joint_names": list(joint_log.joint_names),
        "samples": len(joint_log),
        "start": joint_log.start_s,
        "end": joint_log.end_s,
        "start_ns": int(joint_log.stamps_ns[0]),
        "end_ns": int(joint_log.stamps_ns[-1]),
        "duration": joint_log.duration_s,
        "rate_hz": None if math.isnan(joint_log.rate_hz) else joint_log.rate_hz,
        "time_source": joint_log.time_source,
        "has_velocity": joint_log.velocity is not None,
        "has_effort": joint_log.effort is not None,
        # A reader may report the same note from inspect and from read: list it once.
        "warnings": list(dict.fromkeys([*info.warnings, *joint_log.warnings])),
    }


def _exact_seconds(stamp_ns: int) -> str:
    """Nanosecond stamp as seconds with all nine decimals exact (floats lose the last ones)."""
    sign = "-" if stamp_ns < 0 else ""
    seconds, nanos = divmod(abs(stamp_ns), 1_000_000_000)
    return f"{sign}{seconds}.{nanos:09d}"


def format_summary(summary: dict[str, Any]) -> str:
    """Human-readable lines for one summary."""
    lines = [f"{summary['log']}"]
    storage = f" ({summary['storage']})" if summary["storage"] else ""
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
    lines.append(f"  also         {', '.join(extras) if extras else 'positions only'}")
    for warning in summary["warnings"]:
        lines.append(f"  warning      {warning}")
    return "\n".join(lines)

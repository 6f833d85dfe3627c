"""`JointLog`, the one normalised form of every joint log, and the normalisation that builds it.

Readers (``lcest.formats``) decode messages into :class:`JointBatch` objects, one per joint-name
layout, and hand them to :func:`normalise`.  Normalisation maps names, picks the time source, merges
partial name lists, sorts, drops duplicates and non-finite rows, and records a count of each fix so
that nothing is changed silently.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from lcest.errors import LogReadError, Setting, spell

log = logging.getLogger(__name__)

TimeSource = Literal["auto", "header", "log"]
FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Samples per block everywhere a log is processed piece by piece: messages per chunk of
#: `lcest.formats.iter_log_chunks`, link poses per block fed to a `lcest.linear.LinearAccumulator`
#: (`lcest.estimate.feed_accumulator`, `lcest.linear.accumulate`).  One constant, so a streamed
#: estimate sums the same pose blocks in the same order as the whole-log estimate: on a clean log
#: the two agree bit for bit.  Measured (bench/bench_big_log.py, BENCHMARKS.md "Big logs"): a
#: chunk's working set while it is read, decoded, normalised and turned into link poses is about
#: 1.2 kB per 6-joint message, so 65536 messages cost ~100 MB above the interpreter's ~90 MB
#: whatever the log's length (262144 cost ~300-450 MB), with no measurable loss of speed: the
#: per-chunk costs (one normalise, one kinematics call) are milliseconds against the ~0.3 s a
#: chunk takes.  Small enough for ``--jobs N`` processes side by side on a laptop.
CHUNK_SAMPLES = 65_536


@dataclass(frozen=True)
class LogSource:
    """Where a joint log came from."""

    path: str
    format: str  # "csv", "rosbag1", "rosbag2", "mcap"
    topic: str | None = None
    storage: str | None = None  # "sqlite3", "mcap" for ROS 2 bags; chunk compression for others
    encoding: str | None = None  # "cdr", "ros1", "json", "csv"


@dataclass(frozen=True)
class NormalisationCounts:
    """How many samples normalisation dropped or fixed, by reason."""

    out_of_order: int = 0  # samples that arrived earlier than their predecessor (sorted)
    duplicates: int = 0  # exact duplicates (same stamp, same values) dropped
    conflicting_duplicates: int = 0  # same stamp, different values: later ones dropped
    non_finite: int = 0  # rows with NaN/inf positions dropped
    zero_stamps: int = 0  # header stamps of zero replaced by log time
    merged_messages: int = 0  # partial messages merged onto a common time base
    skipped_layout_fallbacks: int = 0  # messages decoded by the slow path (informational)
    # chunked reads (`lcest.formats.iter_log_chunks`): samples not newer than the last sample of
    # the previous chunk, dropped (a chunk already handed on cannot be re-sorted)
    stale_across_chunks: int = 0

    def __add__(self, other: NormalisationCounts) -> NormalisationCounts:
        """Field-wise sum (counts of consecutive chunks of one log)."""
        return NormalisationCounts(
            **{f.name: getattr(self, f.name) + getattr(other, f.name) for f in fields(self)}
        )


@dataclass(frozen=True)
class JointLog:
    """Joint samples of one log, sorted by time, in one consistent joint order.

    ``position`` is in radians for revolute joints and metres for prismatic ones, one column per
    name in ``joint_names``; ``velocity`` and ``effort`` follow the same layout or are ``None`` when
    the log does not carry them.

    Attributes:
        stamps_ns: (n,) int64 sample times, nanoseconds, increasing.
        joint_names: The k joint names, in column order.
        position: (n, k) float64 joint values (rad or m).
        velocity: (n, k) float64 joint velocities, or None when the log has none.
        effort: (n, k) float64 joint efforts, or None when the log has none.
        source: The file, format, storage and topic the samples came from.
        time_source: Which clock ``stamps_ns`` is: message headers, the recorder's log time, or
            the file's own time column.
        counts: What normalisation dropped or repaired (duplicates, out of order, ...).
        warnings: Notes for the user about how the log was read.

    Raises:
        ValueError: The arrays' shapes do not match the stamps and the joint names.
    """

    stamps_ns: IntArray
    joint_names: tuple[str, ...]
    position: FloatArray
    velocity: FloatArray | None
    effort: FloatArray | None
    source: LogSource
    time_source: Literal["header", "log", "file"] = "header"
    counts: NormalisationCounts = field(default_factory=NormalisationCounts)
    warnings: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = self.stamps_ns.shape[0]
        if self.position.shape != (n, len(self.joint_names)):
            raise ValueError(
                f"position shape {self.position.shape} does not match "
                f"{n} stamps x {len(self.joint_names)} joints"
            )

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    @property
    def times_s(self) -> FloatArray:
        """Seconds since the first sample."""
        if len(self) == 0:
            return np.zeros(0)
        seconds: FloatArray = (self.stamps_ns - self.stamps_ns[0]).astype(np.float64) * 1e-9
        return seconds

    @property
    def start_s(self) -> float:
        """The first sample's stamp in seconds (on the log's clock); NaN for an empty log."""
        return float(self.stamps_ns[0]) * 1e-9 if len(self) else math.nan

    @property
    def end_s(self) -> float:
        """The last sample's stamp in seconds (on the log's clock); NaN for an empty log."""
        return float(self.stamps_ns[-1]) * 1e-9 if len(self) else math.nan

    @property
    def duration_s(self) -> float:
        """Seconds from the first sample to the last; 0 for fewer than two samples."""
        return (float(self.stamps_ns[-1] - self.stamps_ns[0]) * 1e-9) if len(self) > 1 else 0.0

    @property
    def rate_hz(self) -> float:
        """Mean sample rate; NaN for fewer than two samples."""
        return (len(self) - 1) / self.duration_s if self.duration_s > 0 else math.nan

    def column(self, name: str) -> FloatArray:
        """Positions of one joint."""
        try:
            return self.position[:, self.joint_names.index(name)]
        except ValueError:
            raise KeyError(name) from None

    def window(
        self, start_s: float | None = None, end_s: float | None = None, *,
        origin_ns: int | None = None,
    ) -> JointLog:
        """The samples between ``start_s`` and ``end_s`` seconds after ``origin_ns``.

        ``origin_ns`` defaults to the first sample; a chunk of a longer log passes the log's
        first stamp so every chunk is cut on the same clock.
        """
        if len(self) == 0 or (start_s is None and end_s is None):
            return self
        origin = self.stamps_ns[0] if origin_ns is None else origin_ns
        t = (self.stamps_ns - origin).astype(np.float64) * 1e-9
        keep = np.ones(len(self), dtype=bool)
        if start_s is not None:
            keep &= t >= start_s
        if end_s is not None:
            keep &= t <= end_s
        return self if bool(keep.all()) else self.take(keep)

    def take(self, index: NDArray[np.bool_] | NDArray[np.intp]) -> JointLog:
        """A log with only the selected samples (boolean mask or integer index)."""
        return replace(
            self,
            stamps_ns=self.stamps_ns[index],
            position=self.position[index],
            velocity=None if self.velocity is None else self.velocity[index],
            effort=None if self.effort is None else self.effort[index],
        )


@dataclass
class JointBatch:
    """Decoded messages that share one joint-name list (what a reader hands to `normalise`).

    ``header_ns`` is the message header stamp (0 where the message has none), ``log_ns`` the time
    the recorder logged it.  Velocity and effort rows are NaN where a message carried none; the whole
    array is ``None`` when no message of the batch carried any.
    """

    names: tuple[str, ...]
    header_ns: IntArray
    log_ns: IntArray
    position: FloatArray
    velocity: FloatArray | None = None
    effort: FloatArray | None = None


def _drop_all_nan(values: FloatArray | None) -> FloatArray | None:
    if values is None or values.size == 0 or bool(np.isnan(values).all()):
        return None
    return values


def _stamps_for(batches: list[JointBatch], time_source: TimeSource) -> tuple[
    list[IntArray], Literal["header", "log"], int
]:
    """Choose header or log time for all batches together (never mix clocks)."""
    if time_source == "log":
        return [b.log_ns.astype(np.int64) for b in batches], "log", 0
    zero = sum(int(np.count_nonzero(b.header_ns == 0)) for b in batches)
    if zero == 0:
        return [b.header_ns.astype(np.int64) for b in batches], "header", 0
    if time_source == "header":
        total = sum(len(b.header_ns) for b in batches)
        if zero == total:
            raise LogReadError(None, ["every header stamp is zero; use ", Setting("time_source", "log")])
    # Some or all header stamps are zero: header time is unusable, take log time for every sample.
    return [b.log_ns.astype(np.int64) for b in batches], "log", zero


@dataclass(frozen=True)
class _Merged:
    """What `_merge_partial` built, and what it left out (for the warnings)."""

    names: tuple[str, ...]
    stamps: IntArray
    position: FloatArray
    velocity: FloatArray | None
    effort: FloatArray | None
    messages: int  # messages merged
    dropped_samples: int  # stamps outside the span where every needed joint has data
    dropped_span_ns: tuple[int, int] | None  # first and last dropped stamp
    missing_there: tuple[str, ...]  # needed joints absent at the dropped stamps
    dropped_joints: tuple[tuple[str, int, int], ...]  # unneeded joints left out: (name, t0, t1)


def _merge_partial(
    batches: list[JointBatch], stamps: list[IntArray], required: frozenset[str] | None = None
) -> _Merged:
    """Merge batches whose name lists differ onto one time base.

    The common time base is the union of all stamps inside the span where every needed joint
    (``required``, log names; None or none of them in the log: every joint) has data; each
    joint is linearly interpolated from its own samples (sorted by time).  A joint that is not
    needed and does not cover that span (a gripper driver started after the arm driver) is left
    out of the log rather than cutting the span, and reported in ``dropped_joints``.
    """
    names: list[str] = []
    for batch in batches:
        names.extend(n for n in batch.names if n not in names)
    per_joint: dict[str, list[tuple[IntArray, FloatArray, FloatArray | None, FloatArray | None]]]
    per_joint = {n: [] for n in names}
    for batch, t in zip(batches, stamps):
        for col, name in enumerate(batch.names):
            vel = None if batch.velocity is None else batch.velocity[:, col]
            eff = None if batch.effort is None else batch.effort[:, col]
            per_joint[name].append((t, batch.position[:, col], vel, eff))
    series = {}
    for name, parts in per_joint.items():
        t = np.concatenate([p[0] for p in parts])
        order = np.argsort(t, kind="stable")
        pos = np.concatenate([p[1] for p in parts])[order]
        vel = _concat_optional([p[2] for p in parts], [len(p[0]) for p in parts])
        eff = _concat_optional([p[3] for p in parts], [len(p[0]) for p in parts])
        # Non-finite samples must not leak into their neighbours through the interpolation.
        finite = np.isfinite(pos)
        if not finite.any():
            raise LogReadError(None, f"joint {name} has no finite position samples")
        keep = order[finite]
        series[name] = (
            t[keep],
            pos[finite],
            None if vel is None else vel[keep],
            None if eff is None else eff[keep],
        )
    needed = [n for n in names if required is None or n in required] or names
    lo = max(int(series[n][0][0]) for n in needed)
    hi = min(int(series[n][0][-1]) for n in needed)
    all_t = np.unique(np.concatenate(stamps))
    inside = (all_t >= lo) & (all_t <= hi)
    base = all_t[inside]
    if base.size == 0:
        raise LogReadError(None, "the publishers' joint name lists never overlap in time")
    dropped_joints = tuple(
        (n, int(series[n][0][0]), int(series[n][0][-1])) for n in names
        if n not in needed and (int(series[n][0][0]) > lo or int(series[n][0][-1]) < hi)
    )
    if dropped_joints:
        left_out = {d[0] for d in dropped_joints}
        names = [n for n in names if n not in left_out]
    outside = all_t[~inside]
    missing_there: tuple[str, ...] = ()
    if outside.size:
        missing_there = tuple(
            n for n in needed
            if int(series[n][0][0]) > all_t[0] or int(series[n][0][-1]) < all_t[-1]
        )
    base_f = (base - base[0]).astype(np.float64)
    out_pos = np.empty((base.size, len(names)))
    out_vel = np.full((base.size, len(names)), np.nan)
    out_eff = np.full((base.size, len(names)), np.nan)
    for col, name in enumerate(names):
        t, pos, vel, eff = series[name]
        tf = (t - base[0]).astype(np.float64)
        out_pos[:, col] = _interp_angle(base_f, tf, pos)
        if vel is not None:
            out_vel[:, col] = np.interp(base_f, tf, vel)
        if eff is not None:
            out_eff[:, col] = np.interp(base_f, tf, eff)
    merged = sum(len(b.header_ns) for b in batches)
    return _Merged(
        names=tuple(names), stamps=base, position=out_pos, velocity=_drop_all_nan(out_vel),
        effort=_drop_all_nan(out_eff), messages=merged, dropped_samples=int(outside.size),
        dropped_span_ns=(int(outside[0]), int(outside[-1])) if outside.size else None,
        missing_there=missing_there, dropped_joints=dropped_joints,
    )


def _interp_angle(at: FloatArray, t: FloatArray, values: FloatArray) -> FloatArray:
    """Linear interpolation that takes the short way across the +-pi seam.

    A continuous joint logged in [-pi, pi) jumps by 2 pi when it crosses the seam; interpolating
    the raw values would sweep through 0.  Unwrap first, and wrap back when the log was wrapped.
    A real joint never moves more than pi between two samples, so for revolute and prismatic
    joints alike unwrap changes nothing unless there is such a seam.
    """
    result = np.interp(at, t, np.unwrap(values))
    if values.min() >= -np.pi and values.max() <= np.pi:
        result = (result + np.pi) % (2 * np.pi) - np.pi
    return result


def _concat_optional(parts: list[FloatArray | None], lengths: list[int]) -> FloatArray | None:
    if all(p is None for p in parts):
        return None
    return np.concatenate(
        [np.full(n, np.nan) if p is None else p for p, n in zip(parts, lengths)]
    )


def _reorder(batch: JointBatch, names: tuple[str, ...]) -> JointBatch:
    index = [batch.names.index(n) for n in names]
    return JointBatch(
        names=names,
        header_ns=batch.header_ns,
        log_ns=batch.log_ns,
        position=batch.position[:, index],
        velocity=None if batch.velocity is None else batch.velocity[:, index],
        effort=None if batch.effort is None else batch.effort[:, index],
    )


def _stack(parts: list[FloatArray | None], rows: list[int], k: int) -> FloatArray | None:
    if all(p is None for p in parts):
        return None
    return np.concatenate([np.full((n, k), np.nan) if p is None else p for p, n in zip(parts, rows)])


def normalise(
    batches: list[JointBatch],
    source: LogSource,
    *,
    time_source: TimeSource = "auto",
    angle_unit: Literal["rad", "deg"] | None = "rad",
    linear_joints: frozenset[str] = frozenset(),
    required_joints: frozenset[str] | None = None,
    file_time: bool = False,
    counts: NormalisationCounts | None = None,
    warnings: list[str] | None = None,
    log_notes: bool = True,
    allow_empty: bool = False,
) -> JointLog:
    """Build a sorted, de-duplicated, finite `JointLog` from decoded batches.

    ``angle_unit`` is the unit of the logged positions and velocities (None: radians);
    ``"deg"`` converts every column but those named in ``linear_joints`` (prismatic joints, in
    metres whatever the angle unit).  ``required_joints`` (log names) are the joints the caller
    needs: when partial name lists are merged, samples are kept wherever these have data, and
    other joints that start late or end early are left out (see `_merge_partial`); None needs
    every joint.  ``file_time`` marks logs whose only clock is the file's own (CSV): the time
    source is then reported as ``"file"``.  ``counts`` and ``warnings`` carry what the reader already noticed.
    Raises `LogReadError` (naming ``source.path``) when nothing usable remains.  Chunked reads
    pass ``log_notes=False`` (their notes are logged once for the whole log) and
    ``allow_empty=True`` (a chunk of only NaN rows is an empty log, not an error).
    """
    notes = list(warnings or [])
    base_counts = counts or NormalisationCounts()
    batches = [b for b in batches if len(b.header_ns)]
    if not batches:
        raise LogReadError(source.path, _where(source) + "holds no joint samples")
    try:
        if file_time:
            stamps = [b.log_ns.astype(np.int64) for b in batches]
            chosen: Literal["header", "log"] = "log"
            zero = 0
        else:
            stamps, chosen, zero = _stamps_for(batches, time_source)
    except LogReadError as exc:
        raise LogReadError(source.path, (_where(source), *exc.parts)) from None
    if zero:
        notes.append(f"{zero} header stamps were zero: using log time for all samples")

    name_sets = {frozenset(b.names) for b in batches}
    merged = 0
    if len(name_sets) == 1:
        names = batches[0].names
        ordered = [b if b.names == names else _reorder(b, names) for b in batches]
        t = np.concatenate(stamps)
        rows = [len(b.header_ns) for b in ordered]
        k = len(names)
        pos = np.concatenate([b.position for b in ordered]).astype(np.float64, copy=False)
        vel = _stack([b.velocity for b in ordered], rows, k)
        eff = _stack([b.effort for b in ordered], rows, k)
        if len(ordered) > 1:
            # Batches group messages by name order, not by arrival: a publisher that changes its
            # name order interleaves batches.  Put the rows back in the order they were logged
            # (log time), so only samples that really arrived out of order are counted as such.
            arrival = np.argsort(np.concatenate([b.log_ns for b in ordered]), kind="stable")
            t, pos = t[arrival], pos[arrival]
            vel = None if vel is None else vel[arrival]
            eff = None if eff is None else eff[arrival]
        order_known = False
    else:
        try:
            combined = _merge_partial(batches, stamps, required_joints)
        except LogReadError as exc:
            raise LogReadError(source.path, (_where(source), *exc.parts)) from None
        names, t, pos = combined.names, combined.stamps, combined.position
        vel, eff, merged = combined.velocity, combined.effort, combined.messages
        notes.append(
            f"merged {merged} messages with partial joint lists from {len(name_sets)} "
            "publishers onto a common time base (linear interpolation)"
        )
        notes.extend(_merge_notes(combined, min(int(x.min()) for x in stamps)))
        order_known = True

    if angle_unit == "deg":
        pos = degrees_to_radians(names, pos, linear_joints)
        if vel is not None:
            vel = degrees_to_radians(names, vel, linear_joints)

    finite = finite_rows(pos)
    non_finite = int(finite.size - np.count_nonzero(finite))
    if non_finite:
        t, pos = t[finite], pos[finite]
        vel = None if vel is None else vel[finite]
        eff = None if eff is None else eff[finite]

    out_of_order = 0 if order_known else int(np.count_nonzero(np.diff(t) < 0))
    if out_of_order:
        order = np.argsort(t, kind="stable")
        t, pos = t[order], pos[order]
        vel = None if vel is None else vel[order]
        eff = None if eff is None else eff[order]

    same_stamp = np.concatenate([[False], np.diff(t) == 0])
    duplicates = conflicting = 0
    if same_stamp.any():
        same_values = np.concatenate([[False], (np.diff(pos, axis=0) == 0).all(axis=1)])
        duplicates = int(np.count_nonzero(same_stamp & same_values))
        conflicting = int(np.count_nonzero(same_stamp & ~same_values))
        keep = ~same_stamp
        t, pos = t[keep], pos[keep]
        vel = None if vel is None else vel[keep]
        eff = None if eff is None else eff[keep]

    notes.extend(drop_notes(NormalisationCounts(
        out_of_order=out_of_order, duplicates=duplicates, conflicting_duplicates=conflicting,
        non_finite=non_finite,
    )))
    if t.size == 0 and not allow_empty:
        raise LogReadError(
            source.path, _where(source) + f"no finite samples (dropped {non_finite} NaN/inf rows)"
        )
    if log_notes:
        for note in notes:
            log.warning("%s: %s", source.path, note)
    final_counts = replace(
        base_counts,
        out_of_order=base_counts.out_of_order + out_of_order,
        duplicates=base_counts.duplicates + duplicates,
        conflicting_duplicates=base_counts.conflicting_duplicates + conflicting,
        non_finite=base_counts.non_finite + non_finite,
        zero_stamps=base_counts.zero_stamps + zero,
        merged_messages=base_counts.merged_messages + merged,
    )
    return JointLog(
        stamps_ns=np.ascontiguousarray(t, dtype=np.int64),
        joint_names=tuple(names),
        position=np.ascontiguousarray(pos, dtype=np.float64),
        velocity=_drop_all_nan(vel),
        effort=_drop_all_nan(eff),
        source=source,
        time_source="file" if file_time else chosen,
        counts=final_counts,
        warnings=tuple(notes),
    )


def degrees_to_radians(
    names: tuple[str, ...], values: FloatArray, linear_joints: frozenset[str]
) -> FloatArray:
    """A copy of ``values`` (n, len(names)) with every column but the prismatic joints'
    (``linear_joints``, metres whatever the angle unit) converted from degrees to radians."""
    angular = np.array([n not in linear_joints for n in names], dtype=bool)
    out = np.array(values, dtype=np.float64)
    out[:, angular] = np.deg2rad(out[:, angular])
    return out


#: Rows reduced at a time by `column_extremes`.
_EXTREMES_ROWS = 64


def column_extremes(values: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``values.min(axis=0), values.max(axis=0)`` of an (n, k) array, exactly, about ten times
    faster for the tall, narrow chunks of a joint log: numpy's reduction along the strided
    axis 0 of a C-ordered array walks it column by column, while here blocks of
    `_EXTREMES_ROWS` rows are reduced elementwise first."""
    head = len(values) - len(values) % _EXTREMES_ROWS
    if head == 0 or values.shape[1] == 0:
        return values.min(axis=0), values.max(axis=0)
    blocks = values[:head].reshape(-1, _EXTREMES_ROWS, values.shape[1])
    low, high = blocks.min(axis=0).min(axis=0), blocks.max(axis=0).max(axis=0)
    if head < len(values):
        low = np.minimum(low, values[head:].min(axis=0))
        high = np.maximum(high, values[head:].max(axis=0))
    return low, high


def finite_rows(position: FloatArray) -> NDArray[np.bool_]:
    """Which samples have every position finite (the others are dropped as NaN/inf rows)."""
    return np.asarray(np.isfinite(position).all(axis=1), dtype=np.bool_)


def _merge_notes(merged: _Merged, origin_ns: int) -> list[str]:
    """Warnings for what merging partial name lists left out: samples, with their time span
    (s after the log's first message, ``origin_ns``), and joints the caller does not need."""
    notes = []
    if merged.dropped_samples and merged.dropped_span_ns is not None:
        first, last = ((v - origin_ns) * 1e-9 for v in merged.dropped_span_ns)
        lacking = f" that lack {', '.join(merged.missing_there)}" if merged.missing_there else ""
        notes.append(
            f"dropped {merged.dropped_samples} samples{lacking}, from {first:.3f} s to "
            f"{last:.3f} s after the first message"
        )
    for name, start_ns, end_ns in merged.dropped_joints:
        notes.append(
            f"left out joint {name}: logged only from {(start_ns - origin_ns) * 1e-9:.3f} s to "
            f"{(end_ns - origin_ns) * 1e-9:.3f} s after the first message, and not needed here"
        )
    return notes


def drop_notes(counts: NormalisationCounts) -> list[str]:
    """The warnings `normalise` gives for samples it sorted or dropped, in its order."""
    notes = []
    if counts.non_finite:
        notes.append(f"dropped {counts.non_finite} samples with NaN/inf positions")
    if counts.out_of_order:
        notes.append(f"sorted {counts.out_of_order} out-of-order samples by time")
    if counts.duplicates:
        notes.append(f"dropped {counts.duplicates} exact duplicate samples")
    if counts.conflicting_duplicates:
        notes.append(
            f"dropped {counts.conflicting_duplicates} samples that repeat an earlier stamp with "
            "different values"
        )
    if counts.stale_across_chunks:
        notes.append(
            f"dropped {counts.stale_across_chunks} samples not newer than the end of the "
            "previous chunk (a chunked read cannot sort across chunks)"
        )
    return notes


def _where(source: LogSource) -> str:
    return f"topic {source.topic}: " if source.topic else ""


#: Beyond this many turns a joint value read as radians is almost surely degrees (see
#: `lcest.robot.PLAUSIBLE_TURNS`, which refuses such logs once a robot model says which joints
#: are revolute; without a model, `lcest info` and `lcest convert` can only warn).
UNIT_WARNING_TURNS = 3.0


def degrees_warning(joint_names: tuple[str, ...], largest: NDArray[np.float64]) -> str | None:
    """A warning when joints reach values no radian angle reaches, None otherwise.

    ``largest`` is each joint's largest absolute value.  Without a robot model a prismatic joint
    in metres cannot be told apart, so this warns instead of refusing.
    """
    limit = UNIT_WARNING_TURNS * 2.0 * np.pi
    far = [(name, float(value)) for name, value in zip(joint_names, largest) if value > limit]
    if not far:
        return None
    listed = ", ".join(f"{name} {value:.4g}" for name, value in far[:4])
    more = f" and {len(far) - 4} more" if len(far) > 4 else ""
    return spell(f"joints reach values beyond {UNIT_WARNING_TURNS:g} turns if they are radians "
                 f"({listed}{more}): the log is probably in degrees; read it with ",
                 Setting("angle_unit", "deg"))

"""The small interface every log reader implements, and helpers they share.

A reader module exposes one class with ``format``, ``sniff`` (magic bytes, then suffix),
``inspect`` (topics with types and counts, for ``lcest info``) and ``read`` (a `JointLog`).  A
reader may also offer ``read_chunks`` (see `ChunkedReader`): the same messages as ``read`` in
consecutive `RawChunk` pieces, which `lcest.formats.iter_log_chunks` normalises one at a time.
Third-party exceptions never leave a reader: they are re-raised as `LogReadError` naming the file.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, Literal, Protocol, TypedDict

from lcest.errors import LogReadError, Setting, TopicError
from lcest.jointlog import JointBatch, JointLog, LogSource, NormalisationCounts, TimeSource

#: The only message types that are joint data (ROS 1 and ROS 2 spellings).
JOINT_STATE_TYPES = frozenset({"sensor_msgs/JointState", "sensor_msgs/msg/JointState"})


def is_joint_state(msgtype: str) -> bool:
    """True only for sensor_msgs/JointState; MultiDOFJointState and look-alikes are not joint data."""
    return msgtype in JOINT_STATE_TYPES


@dataclass(frozen=True)
class TopicInfo:
    """One topic (or channel) of a log."""

    name: str
    msgtype: str
    count: int
    encoding: str | None = None

    @property
    def is_joint_state(self) -> bool:
        return is_joint_state(self.msgtype)


@dataclass(frozen=True)
class LogInfo:
    """What a log holds, before any joint data is decoded."""

    path: str
    format: str
    storage: str | None
    topics: tuple[TopicInfo, ...]
    warnings: tuple[str, ...] = ()


class Normalising(TypedDict):
    """`ReadOptions.normalising`: keyword arguments of `lcest.jointlog.normalise`."""

    time_source: TimeSource
    angle_unit: Literal["rad", "deg"] | None
    linear_joints: frozenset[str]
    required_joints: frozenset[str] | None


@dataclass(frozen=True)
class ReadOptions:
    """Choices the user makes when reading a log, and what the robot model says about its joints.

    ``angle_unit``: the unit of revolute joint positions in the log (None: not stated, radians;
    a geometry file's ``angle_unit:`` fills it in, see `lcest.geometry.Geometry.read_options`).
    ``linear_joints``: log names of prismatic joints, never converted from degrees.
    ``required_joints``: log names of the joints the contacts need (None: every joint); samples
    that carry them are kept when a joint appears or disappears partway through the log.
    """

    topic: str | None = None
    time_source: TimeSource = "auto"
    angle_unit: Literal["rad", "deg"] | None = None
    linear_joints: frozenset[str] = frozenset()
    required_joints: frozenset[str] | None = None

    def normalising(self) -> Normalising:
        """The arguments of `lcest.jointlog.normalise` these options decide, for
        ``normalise(batches, source, **options.normalising(), ...)``: the one place a reader's
        options become normalisation arguments (the other keywords are what the reader knows)."""
        return Normalising(time_source=self.time_source, angle_unit=self.angle_unit,
                           linear_joints=self.linear_joints, required_joints=self.required_joints)


class Reader(Protocol):
    """One log format."""

    format: ClassVar[str]
    suffixes: ClassVar[tuple[str, ...]]

    @staticmethod
    def sniff(path: Path, head: bytes) -> bool:
        """True if the first bytes (or, for folders, the contents) say this format."""
        ...

    def inspect(self, path: Path) -> LogInfo:
        """Topics with message types and counts."""
        ...

    def read(self, path: Path, options: ReadOptions) -> JointLog:
        """The normalised joint log of the chosen JointState topic."""
        ...


@dataclass
class RawChunk:
    """Decoded, not yet normalised messages of one stretch of a log (``read_chunks`` output).

    ``batches`` hold the stretch's messages as `normalise` takes them (empty for a chunk that
    only carries ``warnings``, for example a note only known once every message was read).
    ``counts`` and ``warnings`` are what the reader noticed in this stretch; ``file_time`` is
    the ``normalise`` flag of the same name (CSV without header stamps).
    """

    batches: list[JointBatch]
    source: LogSource
    file_time: bool = False
    counts: NormalisationCounts = field(default_factory=NormalisationCounts)
    warnings: tuple[str, ...] = ()


class WholeReadRequired(Exception):
    """A chunked read cannot reproduce the whole-log normalisation of this log; read it whole.

    Readers raise it from ``read_chunks`` (for example when messages must be merged by log time
    across the whole file); `lcest.formats.iter_log_chunks` then falls back to ``read`` if it has
    not yielded anything yet, and passes it on to its caller otherwise.  The message says why.
    """


class ChunkedReader(Reader, Protocol):
    """A reader that can also hand out a log in pieces of bounded size."""

    def read_chunks(
        self, path: Path, options: ReadOptions, chunk_messages: int
    ) -> Iterator[RawChunk]:
        """The messages ``read`` would normalise, about ``chunk_messages`` at a time, in order.

        Topic choice, validation and errors are those of ``read``.  At most one chunk of raw
        message bytes is held at a time.
        """
        ...


class IncrementalReader(Protocol):
    """A log still being written, parsed as its bytes arrive (`lcest.formats.incremental`).

    ``feed`` takes the next bytes and returns the joint batches of the complete lines or records
    among them (a partial last one waits, ``pending_bytes`` long); ``finish`` completes the input
    at EOF.  ``file_time`` is the `normalise` flag of that name; ``topic`` the chosen JointState
    topic (None until one is chosen, and for formats without topics), ``topics`` the topics seen
    so far (None for formats without topics).
    """

    name: str

    @property
    def finished(self) -> bool:
        """True once the format says the data ended (the mcap DataEnd record)."""
        ...

    @property
    def pending_bytes(self) -> int: ...

    @property
    def file_time(self) -> bool: ...

    @property
    def topic(self) -> str | None: ...

    @property
    def topics(self) -> tuple[TopicInfo, ...] | None: ...

    def feed(self, data: bytes) -> list[JointBatch]: ...

    def finish(self) -> list[JointBatch]: ...


def describe_damage(exc: BaseException) -> str:
    """What a third-party exception raised on a damaged file says about the file, in words.

    Parsers fail on damage in their own terms ("unpack_from requires a buffer of at least
    16726552 bytes", a bare ``UnicodeDecodeError``, ``AssertionError``); a user needs to know
    what is wrong with the file, not which call failed.  Readable messages from the bag
    libraries themselves (rosbags' ``ReaderError``, sqlite's) are kept, without the type name.
    """
    import struct

    text = " ".join(str(exc).split())
    lowered = text.lower()
    if isinstance(exc, MemoryError):
        return "a record claims an impossible size"
    if isinstance(exc, struct.error) or ("unpack" in lowered and "buffer" in lowered):
        return "a record claims more bytes than the file holds (a length field is damaged)"
    if isinstance(exc, UnicodeError):
        return "a name or message definition is not valid UTF-8 text"
    if isinstance(exc, OverflowError):
        return "a length or offset field holds a value too large to be real"
    if "decompress" in lowered or "lz4" in lowered or "zstd" in lowered or "bz2" in lowered:
        return "a compressed chunk does not decompress (its bytes are damaged)"
    if isinstance(exc, (AssertionError, IndexError, KeyError, TypeError, AttributeError,
                        EOFError)) or not text:
        return "its records are inconsistent (a header, length or index entry is damaged)"
    # rosbags wraps some causes as a one-element tuple: "...: ('Header could not be read.',)"
    text = re.sub(r"\('([^']*)',\)", r"\1", re.sub(r'\("([^"]*)",\)', r"\1", text))
    return text.rstrip(".")


#: Topics listed by name in an error message before the rest are only counted.
LISTED_TOPICS = 8


#: How `describe_topics` says it left topics out; ``lcest info`` lists them all.
MORE_TOPICS = " and {rest} more (lcest info lists them all)"


def describe_topics(
    topics: tuple[TopicInfo, ...] | list[TopicInfo], limit: int | None = LISTED_TOPICS
) -> str:
    """``/a (sensor_msgs/msg/JointState, 10 messages), /b (...)`` for error messages.

    JointState topics come first; past ``limit`` (None: no limit) the rest are counted, not
    listed, so the message stays one readable line for bags with a hundred topics.
    """
    if not topics:
        return "none"
    ordered = sorted(topics, key=lambda t: not t.is_joint_state)
    limit = len(ordered) if limit is None else limit
    shown = ", ".join(f"{t.name} ({t.msgtype}, {t.count} messages)" for t in ordered[:limit])
    rest = len(ordered) - limit
    return shown + (MORE_TOPICS.format(rest=rest) if rest > 0 else "")


def choose_topic(path: Path | str, topics: tuple[TopicInfo, ...], requested: str | None) -> TopicInfo:
    """Pick the JointState topic to read, or raise `TopicError` saying what exists.

    With ``requested`` the topic must exist and be JointState.  Without it there must be exactly one
    JointState topic.
    """
    if requested is not None:
        for topic in topics:
            if topic.name == requested:
                if not topic.is_joint_state:
                    raise TopicError(
                        path,
                        f"topic {requested} is {topic.msgtype}, not sensor_msgs/JointState; "
                        f"JointState topics: {_joint_names(topics)}",
                    )
                return topic
        raise TopicError(
            path, f"topic {requested} does not exist; topics: {describe_topics(topics)}"
        )
    joint = [t for t in topics if t.is_joint_state]
    if not joint:
        if not topics or all(t.count == 0 for t in topics):
            detail = "the log holds no messages" if not topics else (
                f"topics: {describe_topics(topics)}"
            )
            raise LogReadError(path, f"no sensor_msgs/JointState messages; {detail}")
        raise LogReadError(
            path, f"no sensor_msgs/JointState topic; topics: {describe_topics(topics)}"
        )
    if len(joint) > 1:
        raise TopicError(
            path,
            [f"several JointState topics ({_joint_names(topics)}); pick one with ", Setting("topic")],
        )
    return joint[0]


def _joint_names(topics: tuple[TopicInfo, ...]) -> str:
    names = [t.name for t in topics if t.is_joint_state]
    return ", ".join(names) if names else "none"

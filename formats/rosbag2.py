"""ROS 2 bags via rosbags: bag directories (sqlite3 or mcap storage) and bare ``.db3`` files.

A bag directory has a ``metadata.yaml`` that lists every topic with its type, QoS profiles and
message count.  rosbags matches the metadata to the storage files by topic, type *and* QoS; when
they disagree (the real ``rosbag2_talker_sqlite3`` bag) it silently yields no messages.  So this
reader always takes topics and counts from the storage files themselves, compares them with the
metadata, reports every disagreement as a warning in ``inspect`` and refuses to read a JointState
topic whose metadata disagrees with its data (the metadata may be stale, or the data incomplete:
rather than guess which, the user is told to read the storage file directly, which ignores the
metadata, or to repair it).  Bare ``.db3`` files (and sqlite files with another suffix) are opened
with rosbags' sqlite3 storage plugin, without any metadata; the JointState type comes from the
typestore, so old bags without stored message definitions read too.  A directory without
``metadata.yaml`` but with ``.db3`` or ``.mcap`` files is read from those files, with a warning.

Bare ``.mcap`` files belong to ``lcest.formats.mcap``; this reader only claims directories and
sqlite files.
"""

from __future__ import annotations

import itertools
import logging
import struct
import sys
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from lcest.formats.base import (
    LogInfo,
    RawChunk,
    ReadOptions,
    TopicInfo,
    WholeReadRequired,
    choose_topic,
    describe_damage,
    is_joint_state,
)
from lcest.formats.jointstate import collect_raw, decode_joint_states, decoded_chunks, normalise_decoded
from numpy.typing import NDArray

from lcest.errors import LcestError, LogReadError
from lcest.jointlog import JointLog, LogSource

if TYPE_CHECKING:
    from rosbags.interfaces import Connection

log = logging.getLogger(__name__)

#: The first 16 bytes of every sqlite3 database.
SQLITE_MAGIC = b"SQLite format 3\x00"
_STORAGE_SUFFIXES = {".db3": "sqlite3", ".mcap": "mcap"}
#: Rows taken at a time from a sqlite3 storage's message query (raw bytes of ~10 MB).
_SQLITE_BLOCK = 65_536

# What rosbags, apsw, the mcap parser and the decompressors raise on damaged input (apsw errors
# and zstd errors are added when the modules are imported, see `_damage_errors`).
_DAMAGE: tuple[type[BaseException], ...] = (
    KeyError, IndexError, struct.error, ValueError, AssertionError, EOFError, OSError,
    UnicodeDecodeError, RuntimeError, OverflowError, TypeError, MemoryError, AttributeError,
)


def _damage_errors() -> tuple[type[BaseException], ...]:
    from rosbags.rosbag2 import ReaderError

    extra: list[type[BaseException]] = [ReaderError]
    try:
        import apsw

        extra.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags depends on apsw
        pass
    try:
        import sqlite3

        extra.append(sqlite3.Error)
    except ImportError:  # pragma: no cover
        pass
    try:
        from backports import zstd  # type: ignore[attr-defined, unused-ignore]  # present or not

        extra.append(zstd.ZstdError)
    except (ImportError, AttributeError):  # pragma: no cover - python >= 3.14
        pass
    return (*extra, *_DAMAGE)


def _explain(exc: BaseException) -> str:
    """One line saying what is wrong with the bag and what to do."""
    return (
        f"cannot read the ROS 2 bag: {describe_damage(exc)}; the bag is truncated, "
        "corrupt or not a ROS 2 bag: copy or record it again"
    )


_MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Newest metadata.yaml version rosbags reads.
_MAX_METADATA_VERSION = 9
_STORAGE_IDS = ("sqlite3", "mcap")
_FIX_METADATA = "fix metadata.yaml, or read the storage file inside the folder directly"


def _metadata_problem(directory: Path) -> str | None:
    """What is wrong in ``directory/metadata.yaml`` (None: nothing rosbags would refuse).

    rosbags refuses these with its own words, which lcest would have to pass on as "the bag is
    truncated or corrupt"; here each says which key of metadata.yaml is wrong, since the data
    itself may be fine (the storage file reads directly).
    """
    import yaml

    meta = directory / "metadata.yaml"
    try:
        text = meta.read_bytes().decode("utf-8")
        document = yaml.safe_load(text)
    except UnicodeDecodeError as exc:
        return f"metadata.yaml is not UTF-8 text (byte {exc.start} is 0x{exc.object[exc.start]:02x})"
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or getattr(exc, "reason", None) or "unreadable"
        return f"metadata.yaml is not valid YAML{where} ({problem})"
    except OSError as exc:
        return f"cannot read metadata.yaml: {exc.strerror or exc}"
    info = document.get("rosbag2_bagfile_information") if isinstance(document, dict) else None
    if not isinstance(info, dict):
        return "metadata.yaml has no rosbag2_bagfile_information mapping"
    version = info.get("version")
    if version is None:
        return "metadata.yaml lacks version"
    if not isinstance(version, int) or isinstance(version, bool) or not (
        1 <= version <= _MAX_METADATA_VERSION
    ):
        return (f"metadata.yaml says version: {version!r}; ROS 2 bags go up to version "
                f"{_MAX_METADATA_VERSION}")
    storage_id = info.get("storage_identifier")
    if storage_id not in _STORAGE_IDS:
        return (f"metadata.yaml says storage_identifier: {storage_id!r}; expected sqlite3 or "
                "mcap")
    files = info.get("relative_file_paths")
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        return "metadata.yaml has no list of relative_file_paths"
    compressed_files = str(info.get("compression_mode") or "").lower() == "file"
    for name in files:
        file = directory / Path(name).name
        if not file.is_file():
            return f"metadata.yaml lists storage file {name}, which is not in the folder"
        if compressed_files:
            continue
        with file.open("rb") as handle:
            head = handle.read(16)
        actual = ("mcap" if head.startswith(_MCAP_MAGIC)
                  else "sqlite3" if head.startswith(SQLITE_MAGIC) else None)
        if actual is not None and actual != storage_id:
            return (f"metadata.yaml says storage_identifier: {storage_id}, but {file.name} is an "
                    f"{actual} file")
    topics = info.get("topics_with_message_count")
    if not isinstance(topics, list):
        return "metadata.yaml has no list of topics_with_message_count"
    for index, entry in enumerate(topics):
        meta_topic = entry.get("topic_metadata") if isinstance(entry, dict) else None
        if not isinstance(meta_topic, dict) or not isinstance(entry.get("message_count"), int):
            return (f"metadata.yaml topics_with_message_count[{index}] lacks topic_metadata or "
                    "message_count")
        missing = [k for k in ("name", "type", "serialization_format") if k not in meta_topic]
        if missing:
            return (f"metadata.yaml topics_with_message_count[{index}].topic_metadata lacks "
                    f"{', '.join(missing)}")
        if meta_topic["serialization_format"] != "cdr":
            return (f"metadata.yaml says topic {meta_topic['name']} has serialization_format: "
                    f"{meta_topic['serialization_format']!r}; lcest reads only cdr")
    mode = str(info.get("compression_mode") or "").lower()
    if mode not in ("", "none") and info.get("compression_format") != "zstd":
        return (f"metadata.yaml says compression_format: {info.get('compression_format')!r} "
                f"with compression_mode: {mode}; only zstd exists")
    for key, inner in (("duration", "nanoseconds"), ("starting_time", "nanoseconds_since_epoch")):
        value = info.get(key)
        if not isinstance(value, dict) or not isinstance(value.get(inner), int):
            return f"metadata.yaml lacks {key}.{inner}"
    if not isinstance(info.get("message_count"), int):
        return "metadata.yaml lacks message_count"
    return None


def _interrupted_mcap(directory: Path) -> Path | None:
    """The storage file of a bag folder whose recording was interrupted: one .mcap file without
    its closing magic (the recorder never wrote the summary).  None otherwise."""
    if not directory.is_dir():
        return None
    files = _storage_files(directory)
    if len(files) != 1 or files[0].suffix.lower() != ".mcap":
        return None
    try:
        with files[0].open("rb") as handle:
            head = handle.read(len(_MCAP_MAGIC))
            size = handle.seek(0, 2)
            if size < 2 * len(_MCAP_MAGIC):
                return files[0] if head == _MCAP_MAGIC else None
            handle.seek(size - len(_MCAP_MAGIC))
            tail = handle.read(len(_MCAP_MAGIC))
    except OSError:
        return None
    return files[0] if head == _MCAP_MAGIC and tail != _MCAP_MAGIC else None


def _recovered_note(file: Path) -> str:
    return (f"{file.name} was not closed (an interrupted recording): read it as a bare mcap "
            "file, without metadata.yaml")


def _storage_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.iterdir()
                  if p.is_file() and p.suffix.lower() in _STORAGE_SUFFIXES)


@dataclass
class _Bag:
    """An open ROS 2 bag: its storage files, data-level topics, and metadata disagreements."""

    path: Path
    storage: str  # "sqlite3" or "mcap"
    #: rosbags storage plugins (Sqlite3Reader / McapReader), one per storage file, in order
    storages: list[Any]
    #: (topic, type) -> (message count in the data, serialization format)
    data_topics: dict[tuple[str, str], tuple[int, str]]
    #: topic -> why metadata.yaml disagrees with the data for it
    disagreements: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    #: every message is zstd-compressed on its own (metadata compression_mode "message")
    message_compression: bool = False

    def topics(self) -> tuple[TopicInfo, ...]:
        return tuple(
            TopicInfo(name, msgtype, count, encoding)
            for (name, msgtype), (count, encoding) in self.data_topics.items()
        )

    def raw_messages(self, topic: str) -> tuple[NDArray[np.int64], list[bytes | memoryview]]:
        """Log times and raw bytes of the JointState messages of ``topic``, in log-time order."""
        times: list[NDArray[np.int64]] = []
        blobs: list[bytes | memoryview] = []
        for part_ns, part in self._raw_parts(topic):
            times.append(part_ns)
            blobs.extend(part)
        log_ns = np.concatenate(times) if times else np.zeros(0, dtype=np.int64)
        return _by_log_time(log_ns, blobs)

    def raw_message_groups(self, topic: str, size: int) -> Iterator[
        tuple[NDArray[np.int64], list[bytes | memoryview]]
    ]:
        """`raw_messages` in groups of ``size`` messages in file order, each sorted by log time.

        Raises `WholeReadRequired` when a group holds a message older than one of an earlier
        group (chunks or storage files that overlap in time: `raw_messages` merges them over
        the whole bag).
        """
        times: list[NDArray[np.int64]] = []
        blobs: list[bytes | memoryview] = []
        newest: int | None = None
        count = 0

        def group(log_ns: NDArray[np.int64], part: list[bytes | memoryview]) -> tuple[
            NDArray[np.int64], list[bytes | memoryview]
        ]:
            nonlocal newest
            if newest is not None and int(log_ns.min()) < newest:
                raise WholeReadRequired(
                    f"topic {topic}: messages are stored out of log-time order across chunks"
                )
            newest = int(log_ns.max())
            return _by_log_time(log_ns, part)

        for part_ns, part in self._raw_parts(topic):
            times.append(part_ns)
            blobs.extend(part)
            count += len(part)
            while count >= size:
                log_ns = np.concatenate(times)
                yield group(log_ns[:size], blobs[:size])
                times, blobs, count = [log_ns[size:]], blobs[size:], count - size
        if count:
            yield group(np.concatenate(times), blobs)

    def _raw_parts(self, topic: str) -> Iterator[tuple[NDArray[np.int64], list[bytes | memoryview]]]:
        """(log times, raw bytes) of ``topic``'s JointState messages, storage file by storage
        file, a chunk (mcap) or a block of rows (sqlite3) at a time, in file order."""
        for storage in self.storages:
            connections = [
                c for c in storage.connections if c.topic == topic and is_joint_state(c.msgtype)
            ]
            if not connections:
                continue
            if not self.message_compression and getattr(storage, "chunks", None):
                yield from _mcap_chunk_parts(storage, connections)
            else:
                messages = storage.messages(connections)
                if self.message_compression:
                    messages = _decompressed(messages)
                while True:
                    part_ns, part = collect_raw(itertools.islice(messages, _SQLITE_BLOCK))
                    if not part:
                        break
                    yield part_ns, part


def _by_log_time(log_ns: NDArray[np.int64], blobs: list[bytes | memoryview]) -> tuple[
    NDArray[np.int64], list[bytes | memoryview]
]:
    """Messages merged by log time, as rosbags does; stable, so equal times keep file order."""
    if log_ns.size > 1 and bool(np.any(log_ns[1:] < log_ns[:-1])):
        # Chunks (or split storage files) overlap in time.
        order = np.argsort(log_ns, kind="stable")
        return log_ns[order], [blobs[i] for i in order.tolist()]
    return log_ns, blobs


def _decompressed(
    messages: Iterator[tuple[Any, int, bytes]],
) -> Iterator[tuple[Any, int, bytes]]:
    if sys.version_info >= (3, 14):  # pragma: no cover
        from compression import zstd
    else:
        from backports import zstd
    for connection, timestamp, data in messages:
        yield connection, timestamp, zstd.decompress(data)


_MESSAGE_HEADER = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RECORD_HEADER = struct.Struct("<BQ")  # opcode, record length
_OP_MESSAGE = 0x05


def _mcap_chunk_parts(
    storage: Any, connections: list[Connection]
) -> Iterator[tuple[NDArray[np.int64], list[bytes | memoryview]]]:
    """Raw messages of ``connections`` from an indexed mcap storage file, one chunk at a time
    (chunks without them are skipped).

    Same messages as rosbags' ``McapReader.messages`` (each chunk's size and CRC are checked by
    rosbags' own ``decompress``), but scanning the records of a decompressed chunk with
    ``struct.unpack_from`` instead of file-like reads: rosbags' per-message generator is most of
    the read time of a large mcap bag.  Messages come in file order; the caller merges by time.
    """
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.rosbag2.storage_mcap import decompress

    wanted = {c.id for c in connections}
    bio = storage.bio
    unpack_record, unpack_message = _RECORD_HEADER.unpack_from, _MESSAGE_HEADER.unpack_from
    for chunk in sorted(storage.chunks, key=lambda c: c.chunk_start_offset):
        if not any(chunk.channel_count.get(cid, 0) for cid in wanted):
            continue
        times: list[int] = []
        blobs: list[bytes | memoryview] = []
        add_time, add_blob = times.append, blobs.append
        # Chunk record: opcode (1), length (8), start/end time (16), uncompressed size (8),
        # CRC (4), compression string (4 + n), compressed size (8), then the records.
        bio.seek(chunk.chunk_start_offset + 9 + 24)
        (crc,) = struct.unpack("<I", bio.read(4))
        bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
        compressed = bio.read(chunk.compressed_size)
        if len(compressed) != chunk.compressed_size:
            raise ReaderError("chunk data is truncated")
        data = decompress(compressed, chunk.compression, chunk.uncompressed_size, crc)
        del compressed
        view = memoryview(data)
        end = len(data)
        pos = 0
        while pos < end:
            if pos + 9 > end:
                raise ReaderError(f"record header truncated at chunk offset {pos}")
            opcode, length = unpack_record(view, pos)
            body = pos + 9
            pos = body + length
            if pos > end:
                raise ReaderError(f"record at chunk offset {body - 9} overruns its chunk")
            if opcode == _OP_MESSAGE:
                if length < 22:
                    raise ReaderError(f"invalid message record length {length}")
                channel, _, log_time, _ = unpack_message(view, body)
                if channel in wanted:
                    add_time(log_time)
                    add_blob(data[body + 22 : pos])
        del view, data
        if blobs:
            yield np.array(times, dtype=np.int64), blobs


def _summarise(connections: list[Connection]) -> tuple[
    dict[tuple[str, str], tuple[int, str]], dict[str, list[Connection]]
]:
    """Counts per (topic, type), in first-seen order, and the connections of each topic."""
    topics: dict[tuple[str, str], tuple[int, str]] = {}
    by_topic: dict[str, list[Connection]] = {}
    for connection in connections:
        key = (connection.topic, connection.msgtype)
        count, _ = topics.get(key, (0, ""))
        topics[key] = (count + connection.msgcount, _serialization(connection))
        by_topic.setdefault(connection.topic, []).append(connection)
    return topics, by_topic


def _serialization(connection: Connection) -> str:
    return str(getattr(connection.ext, "serialization_format", "cdr") or "cdr")


def _matches(meta: Connection, data: Connection) -> bool:
    """rosbags' own rule for pairing a metadata topic with a storage connection."""
    return (
        meta.topic == data.topic
        and meta.msgtype == data.msgtype
        and meta.ext == data.ext
        and (not meta.digest or not data.digest or meta.digest == data.digest)
    )


def _audit(meta: list[Connection], data: list[Connection]) -> dict[str, str]:
    """Topic -> how metadata.yaml disagrees with the storage files (empty when they agree)."""
    problems: dict[str, list[str]] = {}
    meta_counts: dict[str, int] = {}
    data_counts: dict[str, int] = {}
    for connection in meta:
        meta_counts[connection.topic] = meta_counts.get(connection.topic, 0) + connection.msgcount
    for connection in data:
        data_counts[connection.topic] = data_counts.get(connection.topic, 0) + connection.msgcount
        if connection.msgcount and not any(_matches(m, connection) for m in meta):
            same_topic = [m for m in meta if m.topic == connection.topic]
            if not same_topic:
                why = "the topic is missing from metadata.yaml"
            elif all(m.msgtype != connection.msgtype for m in same_topic):
                why = (f"metadata.yaml gives type {same_topic[0].msgtype}, "
                       f"the data {connection.msgtype}")
            elif all(_serialization(m) != _serialization(connection) for m in same_topic):
                why = "the serialization format differs"
            else:
                why = "the QoS profiles in metadata.yaml differ from the database"
            problems.setdefault(connection.topic, []).append(
                f"{why}, so a directory read yields 0 of its {connection.msgcount} messages"
            )
    for topic in sorted(set(meta_counts) | set(data_counts)):
        in_meta, in_data = meta_counts.get(topic, 0), data_counts.get(topic, 0)
        if topic not in data_counts and in_meta:
            problems.setdefault(topic, []).append(
                f"metadata.yaml lists {in_meta} messages but the data holds none"
            )
        elif in_meta != in_data:
            problems.setdefault(topic, []).append(
                f"metadata.yaml says {in_meta} messages, the data holds {in_data}"
            )
    return {topic: "; ".join(reasons) for topic, reasons in problems.items()}


def _open_storage(path: Path, kind: str) -> Any:
    from rosbags.rosbag2.storage_mcap import McapReader
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Reader

    storage = Sqlite3Reader(path) if kind == "sqlite3" else McapReader(path)
    storage.open()
    return storage


@contextmanager
def _opened(path: Path) -> Iterator[_Bag]:
    """Open a bag directory or a bare storage file; rosbags failures become `LogReadError`."""
    errors = _damage_errors()
    with ExitStack() as stack:
        try:
            bag = _open(path, stack)
        except LcestError:
            raise
        except errors as exc:
            raise LogReadError(path, _explain(exc)) from None
        try:
            yield bag
        except LcestError:
            raise
        except errors as exc:
            raise LogReadError(path, _explain(exc)) from None


def _open(path: Path, stack: ExitStack) -> _Bag:
    if path.is_file():
        kind = "mcap" if path.suffix.lower() == ".mcap" else "sqlite3"
        storage = _open_storage(path, kind)
        stack.callback(storage.close)
        topics, _ = _summarise(storage.connections)
        return _Bag(path, kind, [storage], topics)
    if not (path / "metadata.yaml").is_file():
        files = _storage_files(path)
        if not files:
            raise LogReadError(path, "directory holds no ROS 2 bag (no metadata.yaml, .db3 or "
                               ".mcap)")
        kinds = {_STORAGE_SUFFIXES[f.suffix.lower()] for f in files}
        if len(kinds) > 1:
            raise LogReadError(path, "directory has no metadata.yaml and mixes .db3 and .mcap "
                               "files; read one storage file directly")
        kind = kinds.pop()
        storages = []
        for file in files:
            storage = _open_storage(file, kind)
            stack.callback(storage.close)
            storages.append(storage)
        topics, _ = _summarise([c for s in storages for c in s.connections])
        note = (f"no metadata.yaml: read {len(files)} storage file(s) "
                f"({', '.join(f.name for f in files)}) directly")
        return _Bag(path, kind, storages, topics, warnings=[note])

    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.storage_mcap import McapReader

    problem = _metadata_problem(path)
    if problem is not None:
        raise LogReadError(path, f"{problem}; {_FIX_METADATA}")
    reader = Reader(path)
    reader.open()
    stack.callback(reader.close)
    directory: Any = reader.storage  # DirectoryReader: holds the storage plugins
    storages = list(directory.storages)
    data = [c for storage in storages for c in storage.connections]
    topics, _ = _summarise(data)
    disagreements = _audit(list(reader.connections), data)
    mcap = bool(storages) and all(isinstance(s, McapReader) for s in storages)
    warnings = [
        f"metadata.yaml disagrees with the data for {topic}: {why} (counts shown are the data's)"
        for topic, why in disagreements.items()
    ]
    return _Bag(
        path, "mcap" if mcap else "sqlite3", storages, topics, disagreements, warnings,
        message_compression=reader.compression_mode == "message",
    )


class Rosbag2Reader:
    """ROS 2 bag directories (sqlite3 or mcap storage) and bare sqlite3 ``.db3`` files."""

    format: ClassVar[str] = "rosbag2"
    suffixes: ClassVar[tuple[str, ...]] = (".db3",)

    @staticmethod
    def sniff(path: Path, head: bytes) -> bool:
        """A directory with metadata.yaml (or .db3/.mcap files), or a file with sqlite magic."""
        if path.is_dir():
            try:
                return (path / "metadata.yaml").is_file() or bool(_storage_files(path))
            except OSError:
                return False
        return head.startswith(SQLITE_MAGIC)

    def inspect(self, path: Path) -> LogInfo:
        """Topics and counts from the storage files; metadata disagreements as warnings."""
        recovered = _interrupted_mcap(path)
        if recovered is not None:
            from lcest.formats.mcap import McapReader

            with _naming_folder(path, recovered):
                info = McapReader().inspect(recovered)
            return LogInfo(str(path), self.format, "mcap", info.topics,
                           (_recovered_note(recovered), *info.warnings))
        with _opened(path) as bag:
            topics = bag.topics()
        return LogInfo(str(path), self.format, bag.storage, topics, tuple(bag.warnings))

    def read(self, path: Path, options: ReadOptions) -> JointLog:
        """The normalised joints of the (single, or ``options.topic``) JointState topic."""
        recovered = _interrupted_mcap(path)
        if recovered is not None:
            from lcest.formats.mcap import McapReader

            with _naming_folder(path, recovered):
                joint_log = McapReader().read(recovered, options)
            log.warning("%s: %s", path, _recovered_note(recovered))
            return replace(
                joint_log, source=_folder_source(path, joint_log.source),
                warnings=(_recovered_note(recovered), *joint_log.warnings),
            )
        with _opened(path) as bag:
            chosen, source = _choose(path, bag, options)
            log_ns, blobs = bag.raw_messages(chosen.name)
        _check_count(path, chosen, len(blobs))
        decoded = decode_joint_states(blobs, log_ns, "cdr", str(path), chosen.name)
        del blobs
        for warning in bag.warnings:  # about the bag as a whole: `inspect` reports them
            log.info("%s: %s", path, warning)
        return normalise_decoded(decoded, source, options)

    def read_chunks(
        self, path: Path, options: ReadOptions, chunk_messages: int
    ) -> Iterator[RawChunk]:
        """`read` in pieces of ``chunk_messages`` messages, a storage chunk or block at a time."""
        recovered = _interrupted_mcap(path)
        if recovered is not None:
            from lcest.formats.mcap import McapReader

            note = (_recovered_note(recovered),)  # logged with the log's notes at the end
            with _naming_folder(path, recovered):
                for raw in McapReader().read_chunks(recovered, options, chunk_messages):
                    yield replace(raw, source=_folder_source(path, raw.source),
                                  warnings=(*note, *raw.warnings))
            return
        with _opened(path) as bag:
            chosen, source = _choose(path, bag, options)
            for warning in bag.warnings:
                log.info("%s: %s", path, warning)
            got = yield from decoded_chunks(bag.raw_message_groups(chosen.name, chunk_messages), "cdr",
                                            str(path), chosen.name, source)
        _check_count(path, chosen, got)


@contextmanager
def _naming_folder(path: Path, file: Path) -> Iterator[None]:
    """Errors from reading the storage ``file`` of the bag folder ``path`` name the folder (what
    the user gave) and the file."""
    try:
        yield
    except LcestError as exc:
        raise type(exc)(path, (f"{file.name} (not closed: an interrupted recording): ",
                               *exc.parts)) from None


def _folder_source(path: Path, source: LogSource) -> LogSource:
    """The source of a log read from the storage file of the bag folder ``path``."""
    return replace(source, path=str(path), format="rosbag2", storage="mcap")


def _choose(path: Path, bag: _Bag, options: ReadOptions) -> tuple[TopicInfo, LogSource]:
    """The chosen topic and the log's source, with `read`'s checks."""
    topics = bag.topics()
    try:
        chosen = choose_topic(path, topics, options.topic)
    except LogReadError as exc:
        if bag.disagreements:
            raise type(exc)(
                path, (*exc.parts, " (counted in the data itself; metadata.yaml "
                       "disagrees with it)")
            ) from None
        raise
    if chosen.encoding != "cdr":
        raise LogReadError(
            path, f"topic {chosen.name} is serialized as {chosen.encoding!r}; "
            "lcest reads ROS 2 bags with cdr serialization"
        )
    if chosen.name in bag.disagreements:
        raise LogReadError(
            path, f"metadata.yaml disagrees with the data for topic {chosen.name} "
            f"({bag.disagreements[chosen.name]}); reading the directory could silently "
            "drop messages: read the storage file (.db3/.mcap) inside it directly, or "
            "repair metadata.yaml (ros2 bag reindex)"
        )
    return chosen, LogSource(str(path), "rosbag2", chosen.name, bag.storage, "cdr")


def _check_count(path: Path, chosen: TopicInfo, got: int) -> None:
    if got != chosen.count:
        raise LogReadError(
            path, f"topic {chosen.name}: the bag lists {chosen.count} messages but "
            f"{got} could be read; the bag is damaged or its metadata is wrong"
        )

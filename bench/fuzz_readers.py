"""Fuzz every lcest log reader with mutated copies of small valid logs.

The seeds are small ``sensor_msgs/JointState`` logs of every format lcest reads, written with
the dependencies' own writers (``lcest.formats.writers.write_log`` for wide CSV, ROS 1 bag,
ROS 2 sqlite3/mcap and bare mcap; ``mcap.writer`` / ``mcap_ros2.writer`` for json, ros1 and
uncompressed cdr mcap; rosbags' ROS 1 writer for an lz4 bag; a ``rostopic echo -p`` CSV by
hand).  Each mutant is one seed with one damage applied: truncation at a record boundary or at a
random offset, bit flips, inserted or deleted bytes, a zeroed record header, swapped chunk
offsets, or a forged huge length field.  Every mutant must end in a `JointLog` or an
`LcestError`; anything else (another exception, a hang, a huge allocation) is a reader bug.

This module is the engine for both the bounded suite in ``tests/test_fuzz_readers.py`` and the
long campaign run from the command line::

    python bench/fuzz_readers.py --count 10000 --seed 1 --jobs 2

which reads each mutant in a forked child with a wall-clock timeout and an address-space limit
(``RLIMIT_AS``), so forged lengths and hangs show up as outcomes instead of taking the machine
down, and prints the counts of each outcome per seed.  ``--replay SEED:INDEX -o FILE`` writes one
mutant out (its exact bytes) for a bug report.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import resource
import select
import shutil
import signal
import struct
import sys
import tempfile
import time
import traceback
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

#: Outcomes a mutant can have; only the first two are acceptable.  ``memory``: the read hit the
#: address-space limit (a forged length the reader tried to allocate), whatever happened next.
OUTCOMES = ("ok", "lcest_error", "other_exception", "timeout", "memory", "crash")
GOOD_OUTCOMES = frozenset({"ok", "lcest_error"})
#: What an ``ok`` read returned, compared with the seed: all of it, some of its samples
#: unchanged (a truncated log read up to its damage), or values the seed does not hold (damage
#: the format cannot detect, such as a flipped digit in a CSV or a bag without checksums).
OK_KINDS = ("same", "subset", "altered")

#: The seeds `build_seeds` makes, in order (tests parametrise over these names).
SEED_NAMES = ("csv_wide", "bag", "mcap_cdr_zstd", "ros2_sqlite3", "ros2_mcap", "ros2_metadata",
              "csv_echo", "mcap_cdr_plain", "mcap_json", "mcap_ros1", "bag_lz4")

MCAP_MAGIC = b"\x89MCAP0\r\n"
BAG_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"

_JOINTS = ("joint_a", "joint_b", "joint_c")
_T0_NS = 1_700_000_000_000_000_000
_ROS2_TYPE = "sensor_msgs/msg/JointState"
_ROS1_TYPE = "sensor_msgs/JointState"


# ------------------------------------------------------------------------------------------
# Seeds


@dataclass(frozen=True)
class Seed:
    """One valid log, held in memory.

    ``files`` maps relative paths to bytes; a ROS 2 bag is a folder of several files and
    ``target`` names the one that is mutated.  ``entry`` is what is handed to the reader (the
    file, or the bag folder).  ``boundaries`` are byte offsets in the target where records
    start (mcap and bag records, also inside uncompressed chunks; sqlite pages; CSV and YAML
    lines), and ``length_fields`` are offsets of little-endian length fields with their width,
    the targets of forged lengths.
    """

    name: str
    kind: str  # csv | bag | mcap | sqlite | yaml: which structure the mutations know
    files: dict[str, bytes]
    target: str
    entry: str
    boundaries: tuple[int, ...]
    length_fields: tuple[tuple[int, int], ...] = ()
    chunk_offsets: tuple[tuple[int, int], ...] = ()  # (offset of a u64 chunk pointer, width)
    stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), compare=False)
    position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), compare=False)
    joint_names: tuple[str, ...] = ()

    @property
    def data(self) -> bytes:
        return self.files[self.target]


def _truth(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = _T0_NS + np.cumsum(rng.integers(9_000_000, 11_000_000, n)).astype(np.int64)
    position = rng.uniform(-2.0, 2.0, size=(n, len(_JOINTS)))
    return stamps, position


def _echo_csv(stamps: np.ndarray, position: np.ndarray) -> bytes:
    """A ``rostopic echo -p`` CSV as ROS 1 tooling writes it (%time in ns, field.*<i>)."""
    k = position.shape[1]
    header = ["%time", "field.header.seq", "field.header.stamp", "field.header.frame_id"]
    header += [f"field.name{i}" for i in range(k)] + [f"field.position{i}" for i in range(k)]
    lines = [",".join(header)]
    for i, (stamp, row) in enumerate(zip(stamps.tolist(), position.tolist(), strict=True)):
        cells = [str(stamp + 40_000), str(i), str(stamp), "base", *_JOINTS]
        cells += [repr(v) for v in row]
        lines.append(",".join(cells))
    return ("\n".join(lines) + "\n").encode()


def _ros2_msgdef(version: int) -> str:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if version == 2 else Stores.ROS1_NOETIC)
    return str(store.generate_msgdef(_ROS2_TYPE, ros_version=version)[0])


def _write_mcap_cdr_plain(path: Path, stamps: np.ndarray, position: np.ndarray) -> None:
    """cdr mcap with uncompressed chunks (so damage lands in the CDR payloads themselves)."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    with path.open("wb") as handle:
        writer = Writer(handle, compression=CompressionType.NONE, chunk_size=1024)
        schema = writer.register_msgdef(_ROS2_TYPE, _ros2_msgdef(2))
        for stamp, row in zip(stamps.tolist(), position.tolist(), strict=True):
            sec, nsec = divmod(stamp, 1_000_000_000)
            writer.write_message("/joint_states", schema, {
                "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "base"},
                "name": list(_JOINTS), "position": row, "velocity": [], "effort": [],
            }, log_time=stamp, publish_time=stamp)
        writer.finish()


def _write_mcap_raw(path: Path, encoding: str, stamps: np.ndarray, position: np.ndarray) -> None:
    """json (uncompressed chunks) or ros1 (lz4 chunks) JointState mcap, mcap's own writer."""
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer
    from rosbags.typesys import Stores, get_typestore

    payloads: list[bytes] = []
    if encoding == "json":
        schema = (_ROS2_TYPE, SchemaEncoding.JSONSchema,
                  json.dumps({"type": "object", "title": _ROS2_TYPE}).encode())
        message_encoding, compression = MessageEncoding.JSON, CompressionType.NONE
        for stamp, row in zip(stamps.tolist(), position.tolist(), strict=True):
            sec, nsec = divmod(stamp, 1_000_000_000)
            payloads.append(json.dumps({
                "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "base"},
                "name": list(_JOINTS), "position": row, "velocity": [], "effort": [],
            }).encode())
    else:
        store = get_typestore(Stores.ROS1_NOETIC)
        types = store.types
        schema = (_ROS1_TYPE, SchemaEncoding.ROS1, _ros2_msgdef(1).encode())
        message_encoding, compression = MessageEncoding.ROS1, CompressionType.LZ4
        for i, (stamp, row) in enumerate(zip(stamps.tolist(), position.tolist(), strict=True)):
            sec, nsec = divmod(stamp, 1_000_000_000)
            message = types[_ROS2_TYPE](
                header=types["std_msgs/msg/Header"](
                    seq=i, stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    frame_id="base"),
                name=list(_JOINTS), position=np.array(row), velocity=np.zeros(0),
                effort=np.zeros(0))
            payloads.append(bytes(store.serialize_ros1(message, _ROS2_TYPE)))
    with path.open("wb") as handle:
        writer = Writer(handle, compression=compression, chunk_size=1024)
        writer.start(profile="", library="lcest-fuzz")
        schema_id = writer.register_schema(name=schema[0], encoding=schema[1], data=schema[2])
        channel = writer.register_channel(topic="/joint_states",
                                          message_encoding=message_encoding, schema_id=schema_id)
        for stamp, payload in zip(stamps.tolist(), payloads, strict=True):
            writer.add_message(channel_id=channel, log_time=stamp, data=payload,
                               publish_time=stamp)
        writer.finish()


def _write_bag_lz4(path: Path, stamps: np.ndarray, position: np.ndarray) -> None:
    """ROS 1 bag with several lz4-compressed chunks, rosbags' own writer."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    writer = Writer(path)
    writer.set_compression(Writer.CompressionFormat.LZ4)
    writer.chunk_threshold = 1024  # several chunks, so chunk pointers can be swapped
    with writer:
        connection = writer.add_connection("/joint_states", _ROS2_TYPE, typestore=store)
        for i, (stamp, row) in enumerate(zip(stamps.tolist(), position.tolist(), strict=True)):
            sec, nsec = divmod(stamp, 1_000_000_000)
            message = types[_ROS2_TYPE](
                header=types["std_msgs/msg/Header"](
                    seq=i, stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                    frame_id="base"),
                name=list(_JOINTS), position=np.array(row), velocity=np.zeros(0),
                effort=np.zeros(0))
            writer.write(connection, stamp, bytes(store.serialize_ros1(message, _ROS2_TYPE)))


def _files_of(root: Path) -> dict[str, bytes]:
    if root.is_file():
        return {root.name: root.read_bytes()}
    return {p.relative_to(root.parent).as_posix(): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def build_seeds(workdir: Path, samples: int = 30) -> list[Seed]:
    """Write one valid log of every format in ``workdir`` and return them as seeds."""
    from lcest.formats.writers import write_log

    workdir.mkdir(parents=True, exist_ok=True)
    stamps, position = _truth(samples, seed=7)
    seeds: list[Seed] = []

    def add(name: str, kind: str, path: Path, target: str | None = None) -> None:
        files = _files_of(path)
        entry = path.name
        tgt = target if target is not None else next(iter(files)) if path.is_file() else next(
            k for k in files if not k.endswith("metadata.yaml"))
        data = files[tgt]
        seeds.append(Seed(name, kind, files, tgt, entry, *structure(kind, data),
                          stamps_ns=stamps, position=position, joint_names=_JOINTS))

    for fmt, name, kind in (("csv", "csv_wide.csv", "csv"), ("bag", "bag.bag", "bag"),
                            ("mcap", "mcap_cdr_zstd.mcap", "mcap")):
        path = workdir / name
        write_log(path, stamps, _JOINTS, position, format=fmt)  # type: ignore[arg-type]
        add(path.stem, kind, path)
    for storage in ("sqlite3", "mcap"):
        path = workdir / f"ros2_{storage}"
        write_log(path, stamps, _JOINTS, position, format="ros2", ros2_storage=storage)  # type: ignore[arg-type]
        add(path.name, "sqlite" if storage == "sqlite3" else "mcap", path)
    add("ros2_metadata", "yaml", workdir / "ros2_mcap", target="ros2_mcap/metadata.yaml")
    echo = workdir / "csv_echo.csv"
    echo.write_bytes(_echo_csv(stamps, position))
    add("csv_echo", "csv", echo)
    plain = workdir / "mcap_cdr_plain.mcap"
    _write_mcap_cdr_plain(plain, stamps, position)
    add("mcap_cdr_plain", "mcap", plain)
    for encoding in ("json", "ros1"):
        path = workdir / f"mcap_{encoding}.mcap"
        _write_mcap_raw(path, encoding, stamps, position)
        add(path.stem, "mcap", path)
    lz4 = workdir / "bag_lz4.bag"
    _write_bag_lz4(lz4, stamps, position)
    add("bag_lz4", "bag", lz4)
    return seeds


#: Logs of ``shared/real_logs`` (written by real recorders, see its MANIFEST.md) used as extra
#: seeds with ``--real DIR``: name -> (relative path, kind, file to mutate inside a folder).
REAL_SEEDS: dict[str, tuple[str, str, str | None]] = {
    "real_pj_bag": ("ros1/plotjuggler_fake_joint_state.bag", "bag", None),
    "real_pj_csv": ("csv/plotjuggler_fake_joints.csv", "csv", None),
    "real_rs_sqlite3": ("ros2/rosbagsrs_test_bag_sqlite3", "sqlite", "test_bag_sqlite3.db3"),
    "real_rs_mcap": ("ros2/rosbagsrs_test_bag_mcap", "mcap", "test_bag_mcap.mcap"),
}


def build_real_seeds(real_logs: Path) -> list[Seed]:
    """Seeds from the third-party logs in ``real_logs`` (what a first intact read returns is the
    reference for ``ok`` reads).  Logs that are absent are left out."""
    from lcest.formats import read_log

    seeds = []
    for name, (rel, kind, inner) in REAL_SEEDS.items():
        path = real_logs / rel
        if not path.exists():
            continue
        files = _files_of(path)
        target = path.name if inner is None else f"{path.name}/{inner}"
        if target not in files:
            target = next(k for k in files if not k.endswith("metadata.yaml"))
        reference = read_log(path)
        seeds.append(Seed(name, kind, files, target, path.name,
                          *structure(kind, files[target]), stamps_ns=reference.stamps_ns,
                          position=reference.position, joint_names=reference.joint_names))
    return seeds


# ------------------------------------------------------------------------------------------
# Structure: where records start, where length fields and chunk pointers are


def structure(kind: str, data: bytes) -> tuple[tuple[int, ...], tuple[tuple[int, int], ...],
                                               tuple[tuple[int, int], ...]]:
    """(record boundaries, length fields, chunk pointers) of one file of ``kind``."""
    if kind == "mcap":
        return _mcap_structure(data)
    if kind == "bag":
        return _bag_structure(data)
    if kind == "sqlite":
        page = struct.unpack_from(">H", data, 16)[0] or 65536
        return (*range(0, len(data), page), 100), (), ()
    starts = [0] + [i + 1 for i, b in enumerate(data) if b == 0x0A and i + 1 < len(data)]
    return tuple(starts), (), ()


def _mcap_structure(data: bytes) -> tuple[tuple[int, ...], tuple[tuple[int, int], ...],
                                          tuple[tuple[int, int], ...]]:
    bounds: list[int] = []
    lengths: list[tuple[int, int]] = []
    pointers: list[tuple[int, int]] = []

    def walk(start: int, end: int, inside_chunk: bool) -> None:
        pos = start
        while pos + 9 <= end:
            opcode = data[pos]
            (length,) = struct.unpack_from("<Q", data, pos + 1)
            body = pos + 9
            if body + length > end:
                return
            bounds.append(pos)
            lengths.append((pos + 1, 8))
            if opcode == 0x06 and not inside_chunk:  # Chunk: look inside if uncompressed
                (comp_len,) = struct.unpack_from("<I", data, body + 28)
                compression = data[body + 32: body + 32 + comp_len]
                records_at = body + 32 + comp_len
                lengths.append((records_at, 8))
                if compression == b"":
                    walk(records_at + 8, body + length, True)
            elif opcode == 0x08:  # ChunkIndex: message_start, message_end, chunk_start_offset
                pointers.append((body + 16, 8))
            elif opcode == 0x02:  # Footer: summary_start, summary_offset_start
                pointers.extend(((body, 8), (body + 8, 8)))
            elif opcode == 0x0E:  # SummaryOffset: group_opcode u8, group_start u64
                pointers.append((body + 1, 8))
            elif opcode == 0x05 and inside_chunk:  # Message: channel u16, seq u32, 2 x u64
                bounds.append(body + 22)  # the payload itself (CDR/JSON/ROS 1 bytes)
            pos = body + length

    if data.startswith(MCAP_MAGIC):
        walk(len(MCAP_MAGIC), len(data), False)
    bounds.append(len(data) - len(MCAP_MAGIC))
    return tuple(sorted(set(bounds))), tuple(lengths), tuple(pointers)


def _bag_header_fields(data: bytes, start: int, end: int) -> dict[str, tuple[int, int]]:
    """Field name -> (value offset, value length) of one ROS 1 record header."""
    fields: dict[str, tuple[int, int]] = {}
    pos = start
    while pos + 4 <= end:
        (flen,) = struct.unpack_from("<I", data, pos)
        entry = data[pos + 4: pos + 4 + flen]
        name, sep, _ = entry.partition(b"=")
        if not sep:
            break
        fields[name.decode("latin-1")] = (pos + 4 + len(name) + 1, flen - len(name) - 1)
        pos += 4 + flen
    return fields


def _bag_structure(data: bytes) -> tuple[tuple[int, ...], tuple[tuple[int, int], ...],
                                         tuple[tuple[int, int], ...]]:
    bounds: list[int] = []
    lengths: list[tuple[int, int]] = []
    pointers: list[tuple[int, int]] = []

    def walk(start: int, end: int, inside_chunk: bool) -> None:
        pos = start
        while pos + 8 <= end:
            (hlen,) = struct.unpack_from("<I", data, pos)
            if pos + 4 + hlen + 4 > end:
                return
            (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
            data_at = pos + 8 + hlen
            if data_at + dlen > end:
                return
            bounds.append(pos)
            lengths.extend(((pos, 4), (pos + 4 + hlen, 4)))
            fields = _bag_header_fields(data, pos + 4, pos + 4 + hlen)
            lengths.extend((off + 0, 4) for off, _ in [
                (p - 4 - len(k) - 1, n) for k, (p, n) in fields.items()])
            op = data[fields["op"][0]] if "op" in fields else -1
            if op == 0x03:  # bag header: index_pos
                if "index_pos" in fields:
                    pointers.append((fields["index_pos"][0], 8))
            elif op == 0x06 and "chunk_pos" in fields:  # chunk info
                pointers.append((fields["chunk_pos"][0], 8))
            elif op == 0x05 and not inside_chunk:  # chunk
                off, n = fields.get("compression", (0, 0))
                if data[off: off + n] == b"none":
                    walk(data_at, data_at + dlen, True)
            elif op == 0x02 and inside_chunk:  # message data: its serialized payload
                bounds.append(data_at)
            pos = data_at + dlen

    if data.startswith(BAG_MAGIC):
        walk(len(BAG_MAGIC), len(data), False)
    return tuple(sorted(set(bounds))), tuple(sorted(set(lengths))), tuple(pointers)


# ------------------------------------------------------------------------------------------
# Mutations


@dataclass(frozen=True)
class Mutant:
    """One damaged copy of a seed: its bytes and how it was made (a reproducer)."""

    seed: str
    index: int
    description: str
    data: bytes


def _huge_values(width: int) -> tuple[int, ...]:
    top = (1 << (8 * width)) - 1
    return (top, top - 7, 1 << (8 * width - 1), 1 << (8 * width - 2), 0x7FFFFFFF, 0x10000000)


def _mutation_kinds(seed: Seed) -> list[str]:
    kinds = ["truncate_boundary", "truncate_random", "bitflip", "bitflip", "insert", "delete",
             "zero_header", "huge_length", "huge_count"]
    if seed.chunk_offsets:
        kinds += ["swap_chunk_offsets", "swap_chunk_offsets"]
    if seed.kind in ("csv", "yaml"):
        kinds += ["swap_lines", "bad_cell", "bad_cell"]
    if seed.kind == "sqlite":
        kinds += ["swap_pages"]
    return kinds


def mutate(seed: Seed, index: int, base_seed: int = 0) -> Mutant:
    """Mutant number ``index`` of ``seed``: a deterministic function of (seed, index, base_seed).

    The mutation is chosen by a ``random.Random`` seeded with these, so any mutant can be
    re-made from the three values alone.
    """
    rng = random.Random(f"{base_seed}:{seed.name}:{index}")
    for _ in range(16):  # a few mutations are no-ops by chance (a swap of equal spans): redraw
        mutant = _mutate_once(seed, index, rng)
        if mutant.data != seed.data:
            return mutant
    raise RuntimeError(f"{seed.name}:{index}: no mutation changed the seed")


def _mutate_once(seed: Seed, index: int, rng: random.Random) -> Mutant:
    data = bytearray(seed.data)
    kind = rng.choice(_mutation_kinds(seed))
    size = len(data)
    bounds = seed.boundaries or (0,)

    if kind == "truncate_boundary":
        cut = rng.choice(bounds) + rng.choice((0, 0, 0, 1, -1, 4, 9))
        cut = min(max(cut, 0), size - 1)
        return Mutant(seed.name, index, f"truncate at record boundary {cut} of {size}",
                      bytes(data[:cut]))
    if kind == "truncate_random":
        cut = rng.randrange(1, size)
        return Mutant(seed.name, index, f"truncate at {cut} of {size}", bytes(data[:cut]))
    if kind == "bitflip":
        flips = [(rng.randrange(size), rng.randrange(8)) for _ in range(rng.choice((1, 1, 2, 8)))]
        for offset, bit in flips:
            data[offset] ^= 1 << bit
        return Mutant(seed.name, index, f"flip bits (offset, bit) {flips}", bytes(data))
    if kind == "insert":
        at = rng.choice((rng.randrange(size), rng.choice(bounds)))
        blob = bytes(rng.randrange(256) for _ in range(rng.choice((1, 3, 8, 64))))
        data[at:at] = blob
        return Mutant(seed.name, index, f"insert {blob.hex()} at {at}", bytes(data))
    if kind == "delete":
        at = rng.randrange(size)
        count = rng.choice((1, 2, 8, 100))
        del data[at:at + count]
        return Mutant(seed.name, index, f"delete {count} bytes at {at}", bytes(data))
    if kind == "zero_header":
        at = rng.choice(bounds)
        count = {"mcap": 9, "bag": 8, "sqlite": 100 if at == 0 else 12}.get(seed.kind, 0)
        if count == 0:  # text: blank out the line
            end = data.find(b"\n", at)
            count = (end if end >= 0 else size) - at
        data[at:at + count] = bytes(min(count, size - at))
        return Mutant(seed.name, index, f"zero {count} header bytes at {at}", bytes(data))
    if kind == "huge_length" and seed.length_fields:
        offset, width = rng.choice(seed.length_fields)
        value = rng.choice(_huge_values(width))
        data[offset:offset + width] = value.to_bytes(width, "little")
        return Mutant(seed.name, index, f"length field at {offset} (u{8 * width}) := {value:#x}",
                      bytes(data))
    if kind in ("huge_length", "huge_count"):
        return _forge_count(seed, index, rng, data)
    if kind == "swap_chunk_offsets":
        (a, wa), (b, wb) = rng.sample(seed.chunk_offsets, 2) if len(seed.chunk_offsets) > 1 else (
            seed.chunk_offsets[0], (rng.randrange(size - 8), 8))
        va, vb = bytes(data[a:a + wa]), bytes(data[b:b + wb])
        data[a:a + wa], data[b:b + wb] = vb[:wa].ljust(wa, b"\0"), va[:wb].ljust(wb, b"\0")
        return Mutant(seed.name, index, f"swap chunk pointers at {a} and {b}", bytes(data))
    if kind in {"swap_lines", "swap_pages"}:
        if len(bounds) < 3:
            return _forge_count(seed, index, rng, data)
        i, j = sorted(rng.sample(range(len(bounds) - 1), 2))
        a0, a1, b0, b1 = bounds[i], bounds[i + 1], bounds[j], bounds[j + 1]
        swapped = data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:]
        return Mutant(seed.name, index, f"swap spans [{a0},{a1}) and [{b0},{b1})", bytes(swapped))
    # bad_cell: replace one comma-separated cell (or YAML value) with a hostile token
    token = rng.choice((b"nan", b"inf", b"-inf", b"1e999", b"", b"-", b"0x10", b"\xff\xfe",
                        b"9" * 400, b'"', b"1,2", b"NaN", b"{", b"*a", b"&a [*a,*a]"))
    starts = [i + 1 for i, b in enumerate(data) if b in (0x2C, 0x3A)] or [0]
    at = rng.choice(starts)
    end = at
    while end < size and data[end] not in (0x2C, 0x0A):
        end += 1
    data[at:end] = token
    return Mutant(seed.name, index, f"replace cell [{at},{end}) with {token[:20]!r}", bytes(data))


def _forge_count(seed: Seed, index: int, rng: random.Random, data: bytearray) -> Mutant:
    """Overwrite a u32 that holds the joint count or a name length (CDR/ROS 1 array and string
    lengths) with a huge value: the forged lengths inside message payloads."""
    size = len(data)
    patterns = [struct.pack("<I", len(_JOINTS)), struct.pack("<I", len(_JOINTS[0]) + 1),
                struct.pack("<I", len(_JOINTS[0])), struct.pack("<I", 5)]
    hits = [i for p in patterns for i in _find_all(data, p)]
    offset = rng.choice(hits) if hits else rng.randrange(0, max(size - 4, 1))
    value = rng.choice(_huge_values(4))
    data[offset:offset + 4] = value.to_bytes(4, "little")
    return Mutant(seed.name, index, f"u32 at {offset} := {value:#x} (array/string length)",
                  bytes(data[:size]))


def _find_all(data: bytearray, pattern: bytes) -> list[int]:
    found: list[int] = []
    at = data.find(pattern)
    while at >= 0 and len(found) < 4096:
        found.append(at)
        at = data.find(pattern, at + 1)
    return found


def boundary_truncations(seed: Seed, at_most: int | None = None) -> Iterator[Mutant]:
    """The seed cut at record boundaries (the classic interrupted recording): every boundary, or
    ``at_most`` of them spread evenly over the file, always with the first two and last two.

    Mutant ``-1 - n`` is the cut at the n-th boundary.  Made lazily: a real log has thousands
    of boundaries, and all its prefixes at once would take gigabytes.
    """
    cuts = [(n, cut) for n, cut in enumerate(sorted(set(seed.boundaries)))
            if 0 < cut < len(seed.data)]
    if at_most is not None and len(cuts) > at_most:
        step = -(-len(cuts) // max(at_most - 4, 1))
        keep = {*range(0, len(cuts), step), 0, 1, len(cuts) - 2, len(cuts) - 1}
        cuts = [cuts[i] for i in sorted(keep)]
    for n, cut in cuts:
        yield Mutant(seed.name, -1 - n, f"truncate at record boundary {cut} of "
                     f"{len(seed.data)}", seed.data[:cut])


def materialise(seed: Seed, mutant: Mutant, folder: Path) -> Path:
    """Write the seed's files with the target replaced by the mutant; return the entry path."""
    for rel, blob in seed.files.items():
        path = folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(mutant.data if rel == seed.target else blob)
    return folder / seed.entry


# ------------------------------------------------------------------------------------------
# Outcomes


@dataclass
class Outcome:
    """What reading one mutant did."""

    outcome: str
    detail: str = ""
    samples: int | None = None
    seconds: float = 0.0
    peak_rss_mb: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def _memory_in_chain(exc: BaseException) -> bool:
    seen: set[int] = set()
    current: BaseException | None = exc
    while current is not None and id(current) not in seen:
        if isinstance(current, MemoryError):
            return True
        seen.add(id(current))
        current = current.__cause__ or current.__context__
    return False


def classify(path: Path, seed: Seed | None = None) -> Outcome:
    """Read ``path`` with `lcest.formats.read_log` and say which outcome it was.

    ``ok`` also requires a sane `JointLog` (at least one sample, finite positions, strictly
    increasing stamps): a read that returns garbage is not a correct read.  With ``seed`` the
    samples are compared with what the seed holds (``extra["ok_kind"]``, one of `OK_KINDS`).
    An `LcestError` caused by a `MemoryError` (a forged length the reader tried to allocate)
    counts as ``memory``, with ``extra["clean"]`` saying it still ended in one error line.
    """
    from lcest.formats import read_log

    from lcest.errors import LcestError

    start = time.perf_counter()
    try:
        joint_log = read_log(path)
    except LcestError as exc:
        kind = "memory" if _memory_in_chain(exc) else "lcest_error"
        message = str(exc)
        if "\n" in message or not message.strip():
            return Outcome("other_exception", f"LcestError message not one line: {message!r}")
        return Outcome(kind, message, seconds=time.perf_counter() - start,
                       extra={"clean": True} if kind == "memory" else {})
    except MemoryError as exc:
        return Outcome("memory", f"MemoryError: {exc}", seconds=time.perf_counter() - start)
    except Exception as exc:  # the bug class this fuzzer looks for
        tb = traceback.extract_tb(exc.__traceback__)
        where = f"{Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else "?"
        return Outcome("other_exception", f"{type(exc).__name__} at {where}: {exc}"[:400],
                       seconds=time.perf_counter() - start)
    seconds = time.perf_counter() - start
    n = int(joint_log.stamps_ns.shape[0])
    problems = []
    if n == 0:
        problems.append("empty JointLog")
    if joint_log.position.shape[0] != n:
        problems.append("position rows != stamps")
    if not np.all(np.isfinite(joint_log.position)):
        problems.append("non-finite positions")
    if n > 1 and np.any(np.diff(joint_log.stamps_ns) <= 0):
        problems.append("stamps not strictly increasing")
    if problems:
        return Outcome("other_exception", "read returned a bad JointLog: " + ", ".join(problems),
                       samples=n, seconds=seconds)
    extra = {} if seed is None else {"ok_kind": _compare(joint_log, seed)}
    return Outcome("ok", "", samples=n, seconds=seconds, extra=extra)


def _compare(joint_log: Any, seed: Seed) -> str:
    """``same``, ``subset`` or ``altered``: the read samples against the seed's truth."""
    if joint_log.joint_names != seed.joint_names:
        return "altered"
    stamps = seed.stamps_ns
    if np.array_equal(joint_log.stamps_ns, stamps) and np.array_equal(joint_log.position,
                                                                      seed.position):
        return "same"
    rows = np.searchsorted(stamps, joint_log.stamps_ns).clip(0, stamps.size - 1)
    if np.array_equal(stamps[rows], joint_log.stamps_ns) and np.array_equal(
            seed.position[rows], joint_log.position):
        return "subset"
    return "altered"


# ------------------------------------------------------------------------------------------
# The campaign: each mutant in a forked child with a timeout and an address-space limit


def _rss_mb() -> float:
    """Current resident set size of this process (MB), from /proc/self/statm."""
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _child(seed: Seed, mutant: Mutant, folder: Path, limit_bytes: int, rss_growth_mb: float,
           write_fd: int) -> None:
    # Never returns: the child reports one JSON line and exits without running atexit hooks.
    code = 0
    try:
        resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))
        path = materialise(seed, mutant, folder)
        start_mb = _rss_mb()
        outcome = classify(path, seed)
        outcome.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        grown = outcome.peak_rss_mb - start_mb
        outcome.extra["rss_growth_mb"] = grown
        if grown > rss_growth_mb and outcome.outcome in GOOD_OUTCOMES:
            # Within the address-space limit, but a small damaged file made the reader hold
            # this much memory: a forged length that was believed.
            outcome.extra["was"] = outcome.outcome
            outcome.detail = (f"resident memory grew by {grown:.0f} MB ({outcome.outcome}: "
                              f"{outcome.detail})")[:400]
            outcome.outcome = "memory"
        payload = json.dumps(outcome.__dict__).encode()
        os.write(write_fd, payload)
    except BaseException as exc:  # the child must always report and exit
        with contextlib.suppress(BaseException):
            kind = "memory" if isinstance(exc, MemoryError) else "other_exception"
            os.write(write_fd, json.dumps({"outcome": kind, "detail": repr(exc)[:300]}).encode())
        code = 1
    finally:
        os._exit(code)


@dataclass
class _Running:
    pid: int
    read_fd: int
    mutant: Mutant
    folder: Path
    started: float
    chunks: list[bytes] = field(default_factory=list)


def _vm_size_bytes() -> int:
    with contextlib.suppress(OSError), open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def run_campaign(seeds: list[Seed], count: int, base_seed: int, jobs: int, timeout_s: float,
                 limit_mb: int, scratch: Path,
                 progress: Callable[[int, int], None] | None = None,
                 rss_growth_mb: float = 512.0) -> list[tuple[Mutant, Outcome]]:
    """Read ``count`` mutants (boundary truncations first, then random mutants round robin over
    the seeds) in children, ``jobs`` at a time, and return every (mutant, outcome)."""
    # Up to a quarter of the budget goes to boundary truncations, spread evenly over each file
    # (a real bag has thousands of message records; every one of them would crowd out the rest).
    per_seed_cuts = max(20, count // (4 * len(seeds)))

    def mutants() -> Iterator[tuple[Seed, Mutant]]:
        made = 0
        for seed in seeds:
            for mutant in boundary_truncations(seed, per_seed_cuts):
                if made >= count:
                    return
                yield seed, mutant
                made += 1
        index = 0
        while made < count:
            seed = seeds[index % len(seeds)]
            yield seed, mutate(seed, index // len(seeds), base_seed)
            made += 1
            index += 1

    # Import every reader (and the libraries behind it) once here, by reading each intact seed:
    # the children then start warm, and all of them run the same reader code.
    for seed in seeds:
        intact = classify(materialise(seed, Mutant(seed.name, 0, "intact", seed.data),
                                      Path(tempfile.mkdtemp(dir=scratch))), seed)
        if intact.outcome != "ok" or intact.extra.get("ok_kind") != "same":
            raise RuntimeError(f"seed {seed.name} does not read: {intact.detail}")
    # The limit is on top of what the forked interpreter already maps (numpy, rosbags, mcap).
    limit = _vm_size_bytes() + limit_mb * 1024 * 1024
    results: list[tuple[Mutant, Outcome]] = []
    running: dict[int, _Running] = {}
    source = mutants()
    exhausted = False
    n_done = 0
    while running or not exhausted:
        while not exhausted and len(running) < jobs:
            try:
                seed, mutant = next(source)
            except StopIteration:
                exhausted = True
                break
            folder = Path(tempfile.mkdtemp(dir=scratch))
            read_fd, write_fd = os.pipe()
            pid = os.fork()
            if pid == 0:
                os.close(read_fd)
                _child(seed, mutant, folder, limit, rss_growth_mb, write_fd)
            os.close(write_fd)
            running[read_fd] = _Running(pid, read_fd, mutant, folder, time.monotonic())
        if not running:
            break
        ready, _, _ = select.select(list(running), [], [], 0.2)
        now = time.monotonic()
        for fd in list(running):
            job = running[fd]
            finished = False
            if fd in ready:
                chunk = os.read(fd, 65536)
                if chunk:
                    job.chunks.append(chunk)
                else:
                    finished = True
            if not finished and now - job.started > timeout_s:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(job.pid, signal.SIGKILL)
                os.waitpid(job.pid, 0)
                outcome = Outcome("timeout", f"no answer within {timeout_s:g} s",
                                  seconds=now - job.started)
            elif finished:
                _, status = os.waitpid(job.pid, 0)
                outcome = _decode_child(job, status)
            else:
                continue
            os.close(fd)
            shutil.rmtree(job.folder, ignore_errors=True)
            del running[fd]
            # Keep the reproducer, not the bytes: thousands of copies of a real log would bloat
            # this process, and every later fork would inherit (and copy page tables of) it.
            results.append((replace(job.mutant, data=b""), outcome))
            n_done += 1
            if progress is not None:
                progress(n_done, count)
    return results


def _decode_child(job: _Running, status: int) -> Outcome:
    text = b"".join(job.chunks)
    if text:
        try:
            fields = json.loads(text)
            return Outcome(**{k: v for k, v in fields.items() if k in Outcome.__dataclass_fields__})
        except (ValueError, TypeError):
            pass
    if os.WIFSIGNALED(status):
        sig = os.WTERMSIG(status)
        # Under RLIMIT_AS a failed allocation in C code often ends in SIGABRT/SIGSEGV.
        kind = "memory" if sig in (signal.SIGKILL, signal.SIGABRT) else "crash"
        return Outcome(kind, f"child killed by signal {signal.Signals(sig).name}")
    return Outcome("crash", f"child exited {os.WEXITSTATUS(status)} without a report")


def summarise(results: list[tuple[Mutant, Outcome]]) -> dict[str, Counter[str]]:
    """Counts of outcomes per seed."""
    table: dict[str, Counter[str]] = defaultdict(Counter)
    for mutant, outcome in results:
        table[mutant.seed][outcome.outcome] += 1
    return table


def summarise_ok(results: list[tuple[Mutant, Outcome]]) -> dict[str, Counter[str]]:
    """Counts of `OK_KINDS` per seed, for the ``ok`` outcomes."""
    table: dict[str, Counter[str]] = defaultdict(Counter)
    for mutant, outcome in results:
        if outcome.outcome == "ok":
            table[mutant.seed][str(outcome.extra.get("ok_kind", "?"))] += 1
    return table


def format_table(table: dict[str, Counter[str]], columns: tuple[str, ...] = OUTCOMES,
                 what: str = "mutants") -> str:
    """A Markdown table of counts per seed, with a total row."""
    lines = [f"| seed | {what} | " + " | ".join(columns) + " |",
             "|---|---:|" + "---:|" * len(columns)]
    total: Counter[str] = Counter()
    for name in sorted(table):
        counts = table[name]
        total.update(counts)
        lines.append(f"| {name} | {sum(counts.values())} | "
                     + " | ".join(str(counts.get(o, 0)) for o in columns) + " |")
    lines.append(f"| **all** | {sum(total.values())} | "
                 + " | ".join(str(total.get(o, 0)) for o in columns) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--count", type=int, default=10_000, help="mutants to read")
    parser.add_argument("--seed", type=int, default=0, help="base seed of the mutations")
    parser.add_argument("--jobs", type=int, default=2, help="children reading at once")
    parser.add_argument("--timeout", type=float, default=20.0, help="seconds per mutant")
    parser.add_argument("--memory-mb", type=int, default=2048,
                        help="address space a child may add to the interpreter's (MB)")
    parser.add_argument("--rss-growth-mb", type=float, default=512.0,
                        help="resident memory a read may add before it counts as 'memory'")
    parser.add_argument("--samples", type=int, default=30, help="messages per seed log")
    parser.add_argument("--real", type=Path, default=None, metavar="DIR",
                        help="also fuzz the third-party logs of DIR (shared/real_logs)")
    parser.add_argument("--failures", type=Path, default=None,
                        help="write every bad outcome (reproducer + detail) as JSON lines here")
    parser.add_argument("--replay", default=None, metavar="SEED:INDEX",
                        help="write one mutant's bytes to -o and print its outcome")
    parser.add_argument("-o", "--output", type=Path, default=None, help="file for --replay")
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="lcest-fuzz-") as tmp:
        scratch = Path(tmp)
        seeds = build_seeds(scratch / "seeds", samples=args.samples)
        if args.real is not None:
            seeds += build_real_seeds(args.real)
        if args.replay:
            name, _, index = args.replay.partition(":")
            seed = next(s for s in seeds if s.name == name)
            i = int(index)
            mutant = (mutate(seed, i, args.seed) if i >= 0 else
                      next(m for m in boundary_truncations(seed) if m.index == i))
            outcome = classify(materialise(seed, mutant, scratch / "replay"), seed)
            print(f"{seed.name}:{i}: {mutant.description}\n-> {outcome.outcome}: {outcome.detail}")
            if args.output is not None:
                args.output.write_bytes(mutant.data)
            return 0
        started = time.perf_counter()

        def progress(done: int, total: int) -> None:
            if done % 500 == 0 or done == total:
                print(f"  {done}/{total} mutants, {time.perf_counter() - started:.0f} s",
                      file=sys.stderr, flush=True)

        results = run_campaign(seeds, args.count, args.seed, args.jobs, args.timeout,
                               args.memory_mb, scratch, progress, args.rss_growth_mb)
        elapsed = time.perf_counter() - started
    table = summarise(results)
    print(format_table(table))
    print("\nWhat the ok reads returned, against the seed:\n")
    print(format_table(summarise_ok(results), OK_KINDS, "ok reads"))
    memory = [o for _, o in results if o.outcome == "memory"]
    if memory:
        clean = sum(1 for o in memory if o.extra.get("clean"))
        grew = sum(1 for o in memory if "was" in o.extra)
        print(f"\n{len(memory)} memory outcomes: {len(memory) - grew} hit the {args.memory_mb} MB "
              f"address-space limit ({clean} of them still ended in one LcestError line), {grew} "
              f"grew resident memory by more than {args.rss_growth_mb:g} MB")
    heaviest = sorted(results, key=lambda r: -float(r[1].extra.get("rss_growth_mb", 0.0)))[:5]
    print("largest resident-memory growth per read: " + ", ".join(
        f"{m.seed}:{m.index} {float(o.extra.get('rss_growth_mb', 0.0)):.0f} MB"
        for m, o in heaviest))
    slowest = max(results, key=lambda r: r[1].seconds)
    peak = max(r[1].peak_rss_mb for r in results)
    print(f"\n{len(results)} mutants of {len(seeds)} seeds in {elapsed:.0f} s with {args.jobs} "
          f"jobs (base seed {args.seed}); slowest read {slowest[1].seconds:.2f} s "
          f"({slowest[0].seed}:{slowest[0].index}); peak child RSS {peak:.0f} MB")
    bad = [(m, o) for m, o in results if o.outcome not in GOOD_OUTCOMES]
    for mutant, outcome in bad[:50]:
        print(f"BAD {mutant.seed}:{mutant.index} {outcome.outcome}: {outcome.detail} "
              f"[{mutant.description}]")
    if args.failures is not None:
        with args.failures.open("w") as handle:
            for mutant, outcome in bad:
                handle.write(json.dumps({"seed": mutant.seed, "index": mutant.index,
                                         "base_seed": args.seed, "mutation": mutant.description,
                                         "outcome": outcome.outcome,
                                         "detail": outcome.detail}) + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

"""Chunked reads (`lcest.formats.iter_log_chunks`): the chunks of every format concatenate to the
whole read, cross-chunk disorder is dropped and counted, and errors are those of `read_log`."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats import ReadOptions, WholeReadRequired, iter_log_chunks, read_log
from lcest.formats.writers import serialized_messages, write_log
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer as McapWriter
from rosbags.typesys import Stores, get_typestore

from lcest.errors import LogReadError, TopicError
from lcest.jointlog import JointLog

T0 = 1_700_000_000_000_000_000
NAMES = ("j1", "j2", "j3")
JOINT_STATE = "sensor_msgs/msg/JointState"


def _data(n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = T0 + np.cumsum(rng.integers(900_000, 1_100_000, n)).astype(np.int64)
    return stamps, rng.normal(size=(n, len(NAMES))), rng.normal(size=(n, len(NAMES)))


def _concat(chunks: list[JointLog]) -> dict[str, Any]:
    velocity = [c.velocity for c in chunks if c.velocity is not None]
    return {
        "stamps_ns": np.concatenate([c.stamps_ns for c in chunks]),
        "position": np.concatenate([c.position for c in chunks]),
        "velocity": np.concatenate(velocity) if velocity else None,
    }


def assert_chunks_equal_whole(path: Path, chunk: int, options: ReadOptions | None = None) -> list[
    JointLog
]:
    """Concatenated chunks == read_log, array for array; metadata, counts, warnings too."""
    whole = read_log(path, options)
    chunks = list(iter_log_chunks(path, options, chunk_messages=chunk))
    joined = _concat(chunks)
    np.testing.assert_array_equal(joined["stamps_ns"], whole.stamps_ns)
    np.testing.assert_array_equal(joined["position"], whole.position)
    if whole.velocity is None:
        assert joined["velocity"] is None
    else:
        np.testing.assert_array_equal(joined["velocity"], whole.velocity)
    last = chunks[-1]
    for chunk_log in chunks:
        assert chunk_log.joint_names == whole.joint_names
        assert chunk_log.source == whole.source
        assert chunk_log.time_source == whole.time_source
    assert last.counts == whole.counts
    assert last.warnings == whole.warnings
    return chunks


def _mcap(path: Path, payloads: list[bytes], log_ns: np.ndarray, encoding: str) -> Path:
    """JointState payloads on /joint_states with mcap's writer, small mcap chunks (~4 kB)."""
    store = get_typestore(Stores.ROS1_NOETIC if encoding == "ros1" else Stores.ROS2_HUMBLE)
    with path.open("wb") as handle:
        writer = McapWriter(handle, chunk_size=4096)
        writer.start(profile="", library="lcest-tests")
        if encoding == "json":
            schema = writer.register_schema(JOINT_STATE, SchemaEncoding.JSONSchema,
                                            json.dumps({"type": "object"}).encode())
            message_encoding = MessageEncoding.JSON
        else:
            version = 1 if encoding == "ros1" else 2
            definition = store.generate_msgdef(JOINT_STATE, ros_version=version)[0]
            name = "sensor_msgs/JointState" if version == 1 else JOINT_STATE
            encoding_name = SchemaEncoding.ROS1 if version == 1 else SchemaEncoding.ROS2
            schema = writer.register_schema(name, encoding_name, definition.encode())
            message_encoding = MessageEncoding.ROS1 if version == 1 else MessageEncoding.CDR
        channel = writer.register_channel("/joint_states", message_encoding, schema)
        for stamp, payload in zip(log_ns.tolist(), payloads):
            writer.add_message(channel, log_time=stamp, data=payload, publish_time=stamp)
        writer.finish()
    return path


def _payloads(stamps: np.ndarray, position: np.ndarray, velocity: np.ndarray,
              encoding: str) -> list[bytes]:
    if encoding == "json":
        return [json.dumps({
            "header": {"stamp": {"sec": int(s) // 10**9, "nanosec": int(s) % 10**9}},
            "name": list(NAMES), "position": p.tolist(), "velocity": v.tolist(), "effort": [],
        }).encode() for s, p, v in zip(stamps, position, velocity)]
    arrays = {"position": position, "velocity": velocity, "effort": None}
    enc = "ros1" if encoding == "ros1" else "cdr"
    return [row.tobytes() for rows in serialized_messages(stamps, NAMES, arrays, enc)
            for row in rows]


# --- every format: chunks == whole read --------------------------------------------------------


@pytest.mark.parametrize("fmt", ["csv", "bag", "ros2-sqlite3", "ros2-mcap", "mcap"])
@pytest.mark.parametrize("chunk", [1, 7, 64, 10_000])
def test_written_logs_chunk_like_the_whole_read(tmp_path: Path, fmt: str, chunk: int) -> None:
    stamps, position, velocity = _data()
    kind, _, storage = fmt.partition("-")
    name = {"csv": "log.csv", "bag": "log.bag", "ros2": "log_ros2", "mcap": "log.mcap"}[kind]
    path = write_log(tmp_path / name, stamps, NAMES, position,
                     None if kind == "csv" else velocity, format=kind,  # type: ignore[arg-type]
                     ros2_storage=storage or "mcap")  # type: ignore[arg-type]
    chunks = assert_chunks_equal_whole(path, chunk)
    # Every chunk but the last holds exactly chunk_messages samples (clean log: nothing dropped).
    assert [len(c) for c in chunks[:-1]] == [chunk] * (len(chunks) - 1)
    assert sum(len(c) for c in chunks) == stamps.size
    assert len(chunks) == -(-stamps.size // chunk)


@pytest.mark.parametrize("encoding", ["cdr", "ros1", "json"])
def test_mcap_encodings_chunk_like_the_whole_read(tmp_path: Path, encoding: str) -> None:
    stamps, position, velocity = _data(200, seed=3)
    path = _mcap(tmp_path / "log.mcap", _payloads(stamps, position, velocity, encoding),
                 stamps + 5_000, encoding)
    chunks = assert_chunks_equal_whole(path, 13)
    assert len(chunks) == -(-200 // 13)
    chunks = assert_chunks_equal_whole(path, 13, ReadOptions(time_source="log"))
    np.testing.assert_array_equal(np.concatenate([c.stamps_ns for c in chunks]), stamps + 5_000)


def test_csv_chunks_handle_crlf_bom_blank_lines_and_no_final_newline(tmp_path: Path) -> None:
    stamps, position, _ = _data(50)
    lines = ["time,j1,j2,j3"] + [
        f"{s // 10**9}.{s % 10**9:09d},{float(p[0])!r},{float(p[1])!r},{float(p[2])!r}"
        for s, p in zip(stamps, position)
    ]
    lines.insert(10, "")
    lines.insert(20, "   ")
    text = "\ufeff# exported\r\n" + "\r\n".join(lines)  # CRLF and no newline at the end
    path = tmp_path / "log.csv"
    path.write_bytes(text.encode())
    for chunk in (1, 2, 3, 11, 100):
        assert_chunks_equal_whole(path, chunk)


def test_echo_csv_with_header_stamps_and_shuffled_names(tmp_path: Path) -> None:
    stamps, position, _ = _data(40)
    rows = ["%time,field.header.stamp,field.name0,field.name1,field.name2,"
            "field.position0,field.position1,field.position2"]
    for i, (s, p) in enumerate(zip(stamps, position)):
        order = [0, 1, 2] if i < 25 else [2, 0, 1]  # later messages list the joints differently
        names = ",".join(NAMES[j] for j in order)
        values = ",".join(repr(float(p[j])) for j in order)
        rows.append(f"{s + 7000},{s},{names},{values}")
    path = tmp_path / "echo.csv"
    path.write_text("\n".join(rows) + "\n")
    chunks = assert_chunks_equal_whole(path, 10)
    assert chunks[-1].time_source == "header" and chunks[-1].joint_names == NAMES


# --- cross-chunk disorder, NaN-only chunks ------------------------------------------------------


def _wide_csv(path: Path, stamps_ns: np.ndarray, position: np.ndarray) -> Path:
    text = "time,j1,j2,j3\n" + "".join(
        f"{s // 10**9}.{s % 10**9:09d},{float(p[0])!r},{float(p[1])!r},{float(p[2])!r}\n"
        for s, p in zip(stamps_ns.tolist(), position)
    )
    path.write_text(text)
    return path


def test_samples_older_than_the_previous_chunk_are_dropped_and_counted(tmp_path: Path) -> None:
    stamps, position, _ = _data(40)
    stamps = stamps.copy()
    stamps[12] = stamps[3]  # older than everything in chunk 0 (rows 0..9): dropped in chunk 1
    stamps[25] = stamps[19] - 1  # older than the end of chunk 1 (rows 10..19): dropped
    stamps[33], stamps[34] = stamps[34], stamps[33]  # swapped inside chunk 3: sorted there
    path = _wide_csv(tmp_path / "messy.csv", stamps, position)
    chunks = list(iter_log_chunks(path, chunk_messages=10))
    last = chunks[-1]
    assert last.counts.stale_across_chunks == 2
    assert last.counts.out_of_order == 1
    assert sum(len(c) for c in chunks) == 38
    kept = np.concatenate([c.stamps_ns for c in chunks])
    assert (np.diff(kept) > 0).all()
    expected = np.sort(np.delete(stamps, [12, 25]))
    np.testing.assert_array_equal(kept, expected)
    assert "dropped 2 samples not newer than the end of the previous chunk" in " ".join(
        last.warnings)
    assert "sorted 1 out-of-order samples by time" in last.warnings
    # The whole read sorts all of them instead.
    whole = read_log(path)
    assert whole.counts.stale_across_chunks == 0 and whole.counts.out_of_order == 3


def test_duplicate_at_a_chunk_boundary_is_dropped(tmp_path: Path) -> None:
    stamps, position, _ = _data(20)
    stamps, position = stamps.copy(), position.copy()
    stamps[10], position[10] = stamps[9], position[9]  # exact repeat opening chunk 1
    path = _wide_csv(tmp_path / "dup.csv", stamps, position)
    chunks = list(iter_log_chunks(path, chunk_messages=10))
    assert chunks[-1].counts.stale_across_chunks == 1
    np.testing.assert_array_equal(np.concatenate([c.stamps_ns for c in chunks]),
                                  read_log(path).stamps_ns)


def test_a_chunk_of_only_nan_rows_is_skipped_and_counted(tmp_path: Path) -> None:
    stamps, position, _ = _data(30)
    position = position.copy()
    position[10:20, 1] = np.nan  # all of chunk 1
    position[25, 0] = np.inf
    path = _wide_csv(tmp_path / "nan.csv", stamps, position)
    chunks = assert_chunks_equal_whole(path, 10)
    assert [len(c) for c in chunks] == [10, 9]
    assert chunks[-1].counts.non_finite == 11


# --- whole-read fallbacks ----------------------------------------------------------------------


def test_partial_name_lists_fall_back_to_the_whole_read(tmp_path: Path) -> None:
    """Two publishers with different joints need merging on one time base: one whole chunk."""
    stamps, position, _ = _data(60)
    payloads = []
    arrays_a = {"position": position[:, :2], "velocity": None, "effort": None}
    arrays_b = {"position": position[:, 2:], "velocity": None, "effort": None}
    rows_a = [r.tobytes() for b in serialized_messages(stamps, NAMES[:2], arrays_a, "cdr") for r in b]
    rows_b = [r.tobytes() for b in serialized_messages(stamps + 1, NAMES[2:], arrays_b, "cdr")
              for r in b]
    log_ns = []
    for i in range(60):
        payloads += [rows_a[i], rows_b[i]]
        log_ns += [int(stamps[i]), int(stamps[i]) + 1]
    path = _mcap(tmp_path / "two.mcap", payloads, np.array(log_ns), "cdr")
    chunks = list(iter_log_chunks(path, chunk_messages=10))
    whole = read_log(path)
    assert len(chunks) == 1 and whole.counts.merged_messages == 120
    np.testing.assert_array_equal(chunks[0].position, whole.position)
    assert chunks[0].warnings == whole.warnings


def _echo_with_stamps(path: Path, header_ns: np.ndarray, position: np.ndarray) -> Path:
    rows = ["%time,field.header.stamp,field.name0,field.name1,field.name2,"
            "field.position0,field.position1,field.position2"]
    for i, (h, p) in enumerate(zip(header_ns.tolist(), position)):
        rows.append(f"{T0 + i * 1_000_000},{h},j1,j2,j3,{float(p[0])!r},{float(p[1])!r},{float(p[2])!r}")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_zero_header_stamps_in_the_first_chunk_read_the_whole_log(tmp_path: Path) -> None:
    stamps, position, _ = _data(30)
    header = stamps.copy()
    header[2] = 0  # any zero stamp switches the whole log to log time
    path = _echo_with_stamps(tmp_path / "zero.csv", header, position)
    chunks = list(iter_log_chunks(path, chunk_messages=10))
    whole = read_log(path)
    assert len(chunks) == 1 and whole.time_source == "log" == chunks[0].time_source
    np.testing.assert_array_equal(chunks[0].stamps_ns, whole.stamps_ns)
    assert chunks[0].counts == whole.counts and chunks[0].warnings == whole.warnings


def test_zero_header_stamps_found_late_raise_whole_read_required(tmp_path: Path) -> None:
    stamps, position, _ = _data(30)
    header = stamps.copy()
    header[25] = 0
    path = _echo_with_stamps(tmp_path / "late_zero.csv", header, position)
    seen = []
    with pytest.raises(WholeReadRequired, match="zero header stamps"):
        for chunk in iter_log_chunks(path, chunk_messages=10):
            seen.append(chunk)
    assert seen  # it could only tell after handing out chunks
    # With log time asked for, zero header stamps do not matter: chunks work.
    assert_chunks_equal_whole(path, 10, ReadOptions(time_source="log"))


def test_quoted_csv_and_stdin_are_read_whole(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                              ) -> None:
    text = 'time,"j1",j2,j3\n' + "".join(f"{i}.5,{i},{2 * i},{3 * i}\n" for i in range(30))
    path = tmp_path / "quoted.csv"
    path.write_text(text)
    chunks = list(iter_log_chunks(path, chunk_messages=4))  # quotes only in the header: fine
    assert len(chunks) == 8
    path.write_text(text.replace("\n17.5,", '\n"17.5",'))  # a quoted cell in chunk 4
    with pytest.raises(WholeReadRequired, match="quoted"):
        list(iter_log_chunks(path, chunk_messages=4))
    for row in ("1", "5"):  # quoted cell in chunk 0 or 1 (before any chunk was handed out)
        path.write_text(text.replace(f"\n{row}.5,", f'\n"{row}.5",'))
        assert len(assert_chunks_equal_whole(path, 4)) == 1
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(text.encode())))
    (only,) = list(iter_log_chunks("-", chunk_messages=4))
    assert len(only) == 30


# --- errors are those of read_log --------------------------------------------------------------


def _same_error(path: Path | str, options: ReadOptions | None = None, chunk: int = 5) -> str:
    with pytest.raises(LogReadError) as whole:
        read_log(path, options)
    with pytest.raises(LogReadError) as chunked:
        list(iter_log_chunks(path, options, chunk_messages=chunk))
    assert type(chunked.value) is type(whole.value)
    assert str(chunked.value) == str(whole.value)
    return str(whole.value)


@pytest.mark.parametrize("kind", ["log.bag", "log_ros2", "log.mcap"])
def test_topic_errors_are_the_same(tmp_path: Path, kind: str) -> None:
    stamps, position, velocity = _data(30)
    fmt = {"log.bag": "bag", "log_ros2": "ros2", "log.mcap": "mcap"}[kind]
    path = write_log(tmp_path / kind, stamps, NAMES, position, velocity,
                     format=fmt)  # type: ignore[arg-type]
    message = _same_error(path, ReadOptions(topic="/nope"))
    assert "/nope does not exist" in message
    with pytest.raises(TopicError):
        list(iter_log_chunks(path, ReadOptions(topic="/nope"), chunk_messages=5))


def test_csv_errors_are_the_same(tmp_path: Path) -> None:
    stamps, position, _ = _data(40)
    path = _wide_csv(tmp_path / "bad.csv", stamps, position)
    lines = path.read_text().splitlines()
    short = list(lines)
    for i in (4, 23, 37):  # short rows in chunks 0, 2 and 3: the count covers the whole file
        short[i] = short[i].rsplit(",", 1)[0]
    path.write_text("\n".join(short) + "\n")
    assert "(3 rows with the wrong number of cells)" in _same_error(path)
    short = list(lines)
    short[23] = short[23].rsplit(",", 1)[0]
    short[31] = short[31] + ",9"
    path.write_text("\n".join(short) + "\n")
    assert "line 24: 3 cells" in _same_error(path)
    bad_cell = list(lines)
    bad_cell[33] = bad_cell[33].replace(",", ",abc,", 1).rsplit(",", 1)[0]
    path.write_text("\n".join(bad_cell) + "\n")
    assert "line 34" in _same_error(path)
    path.write_text("\n".join(lines[:30]) + "\n\x00\n")
    assert "NUL" in _same_error(path)
    path.write_text("time,j1,j2,j3\n\n\n")
    assert "no data rows" in _same_error(path)
    path.write_text("")
    _same_error(path)
    path.write_text("# only a comment\n")
    _same_error(path)
    path.write_text("t,j1\n1,0\n2,0\n" + "1,2,3\n")
    _same_error(path, chunk=1)


def test_message_errors_count_messages_over_the_whole_file(tmp_path: Path) -> None:
    stamps, position, velocity = _data(50)
    payloads = _payloads(stamps, position, velocity, "json")
    payloads[37] = b'{"name": ["j1"], "position": []}'
    path = _mcap(tmp_path / "bad.mcap", payloads, stamps, "json")
    assert "message 37" in _same_error(path, chunk=10)
    cdr = _payloads(stamps, position, velocity, "cdr")
    cdr[41] = cdr[41][:-20]  # truncated: fails the layout and rosbags' deserializer
    path = _mcap(tmp_path / "bad_cdr.mcap", cdr, stamps, "cdr")
    assert "message 41 (counting from 0)" in _same_error(path, chunk=10)


def test_chunk_size_must_be_positive(tmp_path: Path) -> None:
    stamps, position, _ = _data(5)
    path = _wide_csv(tmp_path / "ok.csv", stamps, position)
    with pytest.raises(ValueError, match="at least 1"):
        list(iter_log_chunks(path, chunk_messages=0))


def test_info_summary_of_a_multi_chunk_log_matches_the_whole_read(tmp_path: Path) -> None:
    """`lcest info` reads in chunks; its summary is the one the whole read gives."""
    from lcest.formats import CHUNK_SAMPLES

    from lcest.loginfo import summarise

    n = 2 * CHUNK_SAMPLES + 123
    stamps, position, velocity = _data(n, seed=5)
    path = write_log(tmp_path / "long.mcap", stamps, NAMES, position, velocity, format="mcap")
    summary = summarise(path)
    whole = read_log(path)
    assert summary["samples"] == len(whole) == n
    assert (summary["start_ns"], summary["end_ns"]) == (int(whole.stamps_ns[0]),
                                                        int(whole.stamps_ns[-1]))
    assert (summary["start"], summary["end"]) == (whole.start_s, whole.end_s)
    assert summary["duration"] == whole.duration_s and summary["rate_hz"] == whole.rate_hz
    assert summary["has_velocity"] and not summary["has_effort"]
    assert summary["joint_names"] == list(NAMES) and summary["time_source"] == "header"

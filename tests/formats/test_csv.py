"""CSV reader: wide and rostopic-echo files, exact stamps, and every refusal with its line."""

from __future__ import annotations

import io
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats import ReadOptions, detect_reader, inspect_log, iter_log_chunks, read_log
from lcest.formats.csv import CsvHeader, CsvReader, decode_block, parse_header

from lcest.errors import LogReadError


def stamp_text(ns: int) -> str:
    sec, nsec = divmod(ns, 1_000_000_000)
    return f"{sec}.{nsec:09d}"


def write_wide(path: Path, stamps_ns: np.ndarray, names: list[str], position: np.ndarray,
               newline: str = "\n") -> None:
    rows = [",".join(["time", *names])]
    rows += [
        ",".join([stamp_text(int(t)), *(repr(float(v)) for v in row)])
        for t, row in zip(stamps_ns, position)
    ]
    path.write_bytes((newline.join(rows) + newline).encode())


def seeded(n: int = 200, k: int = 4, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    stamps = 1_650_000_000_000_000_000 + np.cumsum(rng.integers(1, 3_000_000, n))
    return stamps.astype(np.int64), rng.normal(scale=2.0, size=(n, k))


def test_wide_round_trip_is_bit_exact(tmp_path: Path) -> None:
    stamps, position = seeded()
    path = tmp_path / "wide.csv"
    names = ["shoulder", "elbow", "wrist 1", "wrist_2"]
    write_wide(path, stamps, names, position)
    joint_log = read_log(path)
    assert joint_log.joint_names == tuple(names)
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, position)
    assert joint_log.time_source == "file"
    assert joint_log.velocity is None and joint_log.effort is None
    assert joint_log.source.format == "csv" and joint_log.source.storage == "wide"
    assert joint_log.warnings == ()
    info = inspect_log(path)
    assert (info.format, info.storage, info.topics) == ("csv", "wide", ())


@pytest.mark.parametrize("newline", ["\r\n", "\r"])
def test_windows_and_old_mac_line_endings(tmp_path: Path, newline: str) -> None:
    stamps, position = seeded(n=20, seed=1)
    path = tmp_path / "crlf.csv"
    write_wide(path, stamps, ["a", "b", "c", "d"], position, newline=newline)
    joint_log = read_log(path)
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, position)


@pytest.mark.parametrize(
    ("cell", "ns"),
    [
        ("1.5", 1_500_000_000),
        ("2", 2_000_000_000),
        (".25", 250_000_000),
        ("-0.000000001", -1),
        ("+3.000000007", 3_000_000_007),
        ("0.1234567895", 123_456_790),  # the tenth digit rounds half up
        ("0.12345678949", 123_456_789),
        ("1e-3", 1_000_000),  # not a plain decimal: the Decimal fallback
        (" 4.5 ", 4_500_000_000),
        ("1700000000.123456789", 1_700_000_000_123_456_789),
    ],
)
def test_exact_seconds(tmp_path: Path, cell: str, ns: int) -> None:
    path = tmp_path / "t.csv"
    path.write_text(f"time,j\n{cell},0.5\n")
    assert read_log(path).stamps_ns.tolist() == [ns]


@pytest.mark.parametrize("column", ["t", "timestamp", "stamp", "Time", "TIME"])
def test_time_column_names(tmp_path: Path, column: str) -> None:
    path = tmp_path / "t.csv"
    path.write_text(f"j1,{column},j2\n1,2.5,3\n4,3.5,6\n")
    joint_log = read_log(path)
    assert joint_log.joint_names == ("j1", "j2")
    assert joint_log.stamps_ns.tolist() == [2_500_000_000, 3_500_000_000]
    np.testing.assert_array_equal(joint_log.position, [[1.0, 3.0], [4.0, 6.0]])


def test_percent_time_in_a_wide_file_is_nanoseconds(tmp_path: Path) -> None:
    path = tmp_path / "ns.csv"
    path.write_text("%time,j\n1486559106139796569,1.0\n1486559106140360682,2.0\n")
    assert read_log(path).stamps_ns.tolist() == [1486559106139796569, 1486559106140360682]


def test_angle_unit_deg(tmp_path: Path) -> None:
    path = tmp_path / "deg.csv"
    path.write_text("time,j1,j2\n0,90,-180\n1,45,360\n")
    joint_log = read_log(path, ReadOptions(angle_unit="deg"))
    np.testing.assert_allclose(joint_log.position, [[np.pi / 2, -np.pi], [np.pi / 4, 2 * np.pi]],
                               rtol=0, atol=1e-15)


def test_nan_inf_and_empty_cells_drop_their_rows_with_a_count(tmp_path: Path) -> None:
    path = tmp_path / "nan.csv"
    path.write_text("time,a,b\n0,1,2\n1,nan,2\n2,3,inf\n3,,4\n4,5,6\n5,-Inf,1\n")
    joint_log = read_log(path)
    assert joint_log.stamps_ns.tolist() == [0, 4_000_000_000]
    assert joint_log.counts.non_finite == 4
    assert any("4 samples with NaN/inf" in w for w in joint_log.warnings)


def test_delimiters_bom_quotes_comments_and_blank_lines(tmp_path: Path) -> None:
    semicolon = tmp_path / "semi.csv"
    semicolon.write_bytes(b"\xef\xbb\xbftime;a;b\n0;1;2\n\n1;3;4\n\n")
    assert read_log(semicolon).position.tolist() == [[1, 2], [3, 4]]
    tab = tmp_path / "tab.txt"
    tab.write_text("# exported by a logger\n\ntime\ta\n0\t1.25\n1\t2.5\n")
    assert read_log(tab).position.tolist() == [[1.25], [2.5]]
    quoted = tmp_path / "quoted.csv"
    quoted.write_text('"time","joint, one"\n"0.5","1.5"\n"1.5",2.5\n')
    joint_log = read_log(quoted)
    assert joint_log.joint_names == ("joint, one",)
    assert joint_log.stamps_ns.tolist() == [500_000_000, 1_500_000_000]
    assert joint_log.position.tolist() == [[1.5], [2.5]]


def test_non_monotonic_real_file_is_sorted_with_a_warning(real_logs: Path) -> None:
    joint_log = read_log(real_logs / "csv" / "pjplugins_test_non_monotonic.csv")
    assert joint_log.joint_names == ("value_a", "value_b")
    assert (joint_log.stamps_ns / 1e9).tolist() == [1.0, 1.5, 2.0, 2.8, 3.0, 4.0]
    assert joint_log.position[:, 0].tolist() == [10, 30, 20, 50, 40, 60]
    assert joint_log.counts.out_of_order == 2
    assert any("out-of-order" in w for w in joint_log.warnings)


# ------------------------------------------------------------------------------------------
# Refusals


def test_real_short_rows(real_logs: Path) -> None:
    path = real_logs / "csv" / "pjplugins_test_wrong_column_count.csv"
    with pytest.raises(LogReadError, match=r"line 3: 2 cells but the header has 3") as caught:
        read_log(path)
    assert caught.value.path == str(path)


def test_real_duplicate_columns(real_logs: Path) -> None:
    path = real_logs / "csv" / "pjplugins_test_duplicate_columns.csv"
    with pytest.raises(LogReadError, match=r"line 1: duplicate column name\(s\) value;"):
        read_log(path)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("time,a,b\n0,1,2\n1,2,3,4\n", r"line 3: 4 cells but the header has 3"),
        ("time,a\n\n0,1\n\n1,x2\n", r"line 5, column 'a': 'x2' is not a number"),
        ("time,a\n0,1\n1.5.2,2\n", r"line 3, column 'time': '1.5.2' is not a time in seconds"),
        ("time,a\n0,1\n,2\n", r"line 3, column 'time': '' is not a time in seconds"),
        ("time,a\nnan,1\n", r"line 2, column 'time': 'nan' is not a time"),
        ("%time,a\n1.5e400,1\n", r"line 2, column '%time'"),
        ("a,b\n1,2\n", r"no time column; name it one of time, t, timestamp, stamp"),
        ("time\n0\n1\n", r"no joint columns"),
        ("time,stamp,a\n0,0,1\n", r"several time columns \(time, stamp\)"),
        ("time,a\n", r"has a header but no data rows"),
        ("time,a\n\n\n", r"has a header but no data rows"),
        ("", r"the file is empty"),
        ("\n \n", r"the file is empty"),
        ("time,,a\n0,1,2\n", r"line 1: column 2 of the header has no name"),
    ],
)
def test_refusals_name_the_line(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(LogReadError, match=match) as caught:
        CsvReader().read(path, ReadOptions())
    assert caught.value.path == str(path)
    assert "\n" not in str(caught.value)


def test_non_utf8_and_binary(tmp_path: Path) -> None:
    path = tmp_path / "latin.csv"
    path.write_bytes(b"time,a\n0,1\n1,\xe9\n")
    with pytest.raises(LogReadError, match=r"line 3, column 'a'"):
        read_log(path)
    binary = tmp_path / "nul.csv"
    binary.write_bytes(b"time,a\n0,\x001\n")
    with pytest.raises(LogReadError, match="NUL bytes"):
        CsvReader().read(binary, ReadOptions())


def test_error_in_a_large_file_names_the_right_line(tmp_path: Path) -> None:
    stamps, position = seeded(n=20_000, k=2, seed=3)
    path = tmp_path / "big.csv"
    write_wide(path, stamps, ["a", "b"], position)
    lines = path.read_text().split("\n")
    lines[15_001] = lines[15_001].rsplit(",", 1)[0] + ",0x1F"
    path.write_text("\n".join(lines))
    with pytest.raises(LogReadError, match=r"line 15002, column 'b': '0x1F' is not a number"):
        read_log(path)


# ------------------------------------------------------------------------------------------
# rostopic echo -p


def echo_text(stamps: np.ndarray, recv: np.ndarray, names: list[list[str]], position: np.ndarray,
              velocity: np.ndarray | None, stamp_column: bool = True) -> str:
    k = position.shape[1]
    header = ["%time", "field.header.seq"]
    header += ["field.header.stamp"] if stamp_column else []
    header += ["field.header.frame_id"]
    header += [f"field.name{i}" for i in range(k)] + [f"field.position{i}" for i in range(k)]
    header += [f"field.velocity{i}" for i in range(k)] if velocity is not None else []
    lines = [",".join(header)]
    for row in range(len(stamps)):
        cells = [str(int(recv[row])), str(row)]
        cells += [str(int(stamps[row]))] if stamp_column else []
        cells += [""] + names[row] + [repr(float(v)) for v in position[row]]
        cells += [repr(float(v)) for v in velocity[row]] if velocity is not None else []
        lines.append(",".join(cells))
    return "\n".join(lines) + "\n"


def test_echo_with_header_stamps_and_two_name_orders(tmp_path: Path) -> None:
    stamps, position = seeded(n=60, k=3, seed=4)
    recv = stamps + 50_000
    velocity = np.random.default_rng(5).normal(size=position.shape)
    # Every third message lists the joints in another order (a second publisher).
    names = [["a", "b", "c"] if i % 3 else ["c", "a", "b"] for i in range(60)]
    shown = position.copy()
    shown_v = velocity.copy()
    for i in range(0, 60, 3):
        shown[i] = position[i][[2, 0, 1]]
        shown_v[i] = velocity[i][[2, 0, 1]]
    path = tmp_path / "echo.csv"
    path.write_text(echo_text(stamps, recv, names, shown, shown_v))
    joint_log = read_log(path)
    assert joint_log.source.storage == "rostopic-echo"
    assert inspect_log(path).storage == "rostopic-echo"
    assert set(joint_log.joint_names) == {"a", "b", "c"}
    order = [joint_log.joint_names.index(n) for n in "abc"]
    assert joint_log.time_source == "header"
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position[:, order], position)
    assert joint_log.velocity is not None
    np.testing.assert_array_equal(joint_log.velocity[:, order], velocity)
    by_log_time = read_log(path, ReadOptions(time_source="log"))
    np.testing.assert_array_equal(by_log_time.stamps_ns, recv)
    assert by_log_time.time_source == "log"


def test_echo_without_header_stamp_uses_percent_time(tmp_path: Path) -> None:
    stamps, position = seeded(n=10, k=2, seed=6)
    path = tmp_path / "echo.csv"
    path.write_text(echo_text(stamps, stamps + 7, [["x", "y"]] * 10, position, None,
                              stamp_column=False))
    joint_log = read_log(path)
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps + 7)
    assert joint_log.time_source == "file"


@pytest.mark.parametrize(
    ("header", "row", "match"),
    [
        ("%time,field.data", "1,2", r"without field.position0.. columns"),
        ("%time,field.position0,field.position1", "1,2,3", r"0 field.name<i> columns but 2"),
        ("%time,field.name0,field.position0,field.velocity0,field.velocity1", "1,a,2,3,4",
         r"2 field.velocity<i> columns for 1 joints"),
        ("%time,field.name0,field.position1", "1,a,2", r"field.position<i> columns are not"),
        ("%time,field.name0,field.name1,field.position0,field.position1", "1,a,a,2,3",
         r"line 2: joint name 'a' appears twice"),
        ("%time,field.name0,field.position0", "1, ,2", r"line 2, column 'field.name0'"),
    ],
)
def test_echo_refusals(tmp_path: Path, header: str, row: str, match: str) -> None:
    path = tmp_path / "echo.csv"
    path.write_text(f"{header}\n{row}\n")
    with pytest.raises(LogReadError, match=match):
        read_log(path)


def test_real_echo_csv_matches_the_ros1_bag(real_logs: Path) -> None:
    from_csv = read_log(real_logs / "csv" / "plotjuggler_fake_joints.csv")
    assert len(from_csv) == 2725
    assert from_csv.joint_names == tuple(f"joint_{i}" for i in range(6))
    assert from_csv.position[0, 0] == 5.08752096556  # the injected spikes survive
    assert from_csv.position[1411, 3] == 10.0
    from_bag = read_log(real_logs / "ros1" / "plotjuggler_fake_joint_state.bag")
    assert from_bag.joint_names == from_csv.joint_names
    np.testing.assert_array_equal(from_csv.stamps_ns, from_bag.stamps_ns)
    # The CSV has two injected spikes the bag does not; everywhere else rostopic echo's 12
    # significant digits agree with the bag's doubles to that precision.
    spikes = np.zeros(from_csv.position.shape, dtype=bool)
    spikes[0, 0] = spikes[1411, 3] = True
    differs = ~np.isclose(from_csv.position, from_bag.position, rtol=6e-12, atol=1e-12)
    np.testing.assert_array_equal(differs, spikes)
    assert from_csv.velocity is not None and from_bag.velocity is not None
    np.testing.assert_allclose(from_csv.velocity, from_bag.velocity, rtol=6e-12, atol=1e-12)


# ------------------------------------------------------------------------------------------
# files cut off in the middle of a row


@pytest.mark.parametrize("cut", ["mid-number", "after-delimiter", "no-newline"])
def test_a_last_line_without_its_newline_is_dropped_with_a_warning(
    tmp_path: Path, cut: str
) -> None:
    """A writer stopped mid-row leaves a shortened last number (or too few cells): never read."""
    stamps, position = seeded(n=200)
    path = tmp_path / "cut.csv"
    write_wide(path, stamps, ["a", "b", "c", "d"], position)
    data = path.read_bytes()
    last = data.rstrip(b"\n").rfind(b"\n") + 1  # start of line 201, the last row
    end = {"mid-number": len(data) - 5, "after-delimiter": data.rfind(b",") + 1,
           "no-newline": len(data) - 1}[cut]
    path.write_bytes(data[:end])
    assert len(data) - 1 > end > last or cut == "no-newline"
    joint_log = read_log(path)
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps[:199])
    np.testing.assert_array_equal(joint_log.position, position[:199])
    notes = [w for w in joint_log.warnings if "no newline" in w]
    assert len(notes) == 1 and "dropped line 201, the last line" in notes[0]
    # read in pieces: the same rows, and the same note on the last piece
    chunks = list(iter_log_chunks(path, chunk_messages=37))
    np.testing.assert_array_equal(np.concatenate([c.position for c in chunks]), position[:199])
    assert notes[0] in chunks[-1].warnings


def test_a_file_whose_only_row_is_cut_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "one.csv"
    path.write_bytes(b"# logger\ntime,a,b\n0.0,1.25,2.")
    with pytest.raises(LogReadError, match=r"one.csv: line 3, the only data row, has no newline"):
        read_log(path)
    with pytest.raises(LogReadError, match=r"line 3, the only data row"):
        list(iter_log_chunks(path, chunk_messages=1))
    path.write_bytes(b"time,a,b\n0.0,1.25,2.5\n   ")  # a blank tail is no row: no note
    assert read_log(path).warnings == ()


def test_cli_reads_a_cut_file_and_names_it_in_the_warning(tmp_path: Path, run_cli: Any) -> None:
    stamps, position = seeded(n=50, k=2)
    path = tmp_path / "cut.csv"
    write_wide(path, stamps, ["a", "b"], position)
    path.write_bytes(path.read_bytes()[:-4])
    result = run_cli("info", str(path))
    assert result.exit_code == 0, result.stderr
    assert re.search(r"samples\s+49\b", result.stdout)
    assert f"{path}: dropped line 51, the last line" in result.stderr


def test_stdin_ends_its_last_line_at_eof(monkeypatch: pytest.MonkeyPatch) -> None:
    """As ``estimate --follow`` reading standard input: EOF completes the last line."""
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"time,a\n1.5,2\n2.5,3")))
    joint_log = read_log("-")
    assert joint_log.position.tolist() == [[2.0], [3.0]]
    assert joint_log.warnings == ()


# stdin, sniffing, speed


def test_stdin(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"time,a\n1.5,2\n")))
    joint_log = read_log("-")
    assert joint_log.source.path == "<stdin>"
    assert joint_log.stamps_ns.tolist() == [1_500_000_000]
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(b"")))
    with pytest.raises(LogReadError, match=r"<stdin>: the file is empty"):
        read_log("-")


def test_sniff(tmp_path: Path) -> None:
    assert CsvReader.sniff(tmp_path / "a.txt", b"anything textual,1\n")
    assert CsvReader.sniff(tmp_path / "log.dat", b"time,joint1,joint2\n0,1,2\n")
    assert CsvReader.sniff(tmp_path / "log.dat", b"%time,field.header.seq,field.header.st")
    assert not CsvReader.sniff(tmp_path / "log.dat", b"hello world\n")
    assert not CsvReader.sniff(tmp_path / "a.csv", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
    assert not CsvReader.sniff(tmp_path / "a.csv", bytes(range(1, 60)))
    # A multi-byte character cut by the head size is still text.
    assert CsvReader.sniff(tmp_path / "a.csv", "time,é".encode()[:-1])
    path = tmp_path / "session.log"
    path.write_text("time,j\n0,1\n")
    assert isinstance(detect_reader(path), CsvReader)


# --------------------------------------------------------------------------------------------
# A growing file read piece by piece (lcest estimate --follow): parse_header, decode_block


def test_parse_header_gives_the_column_plan() -> None:
    assert parse_header("x.csv", b"# logger v2\n\n") is None  # no header line yet
    data = b"# logger v2\n\ntime;shoulder;elbow\n1.5;0.1;0.2\n"
    header = parse_header("x.csv", data)
    assert header == CsvHeader(("time", "shoulder", "elbow"), 3, data.index(b"1.5"), ";")
    assert (header.layout, header.time_column, header.header_stamps) == ("wide", 0, False)
    echo = parse_header("x.csv", b"%time,field.header.stamp,field.name0,field.position0\n")
    assert echo is not None
    assert (echo.layout, echo.time_column, echo.header_stamps) == ("rostopic-echo", None, True)
    several = parse_header("x.csv", b"shoulder,time,t\n")
    assert several is not None and several.time_column is None  # decoding the rows says why
    with pytest.raises(LogReadError, match=r"x\.csv: line 2: duplicate column name\(s\) a"):
        parse_header("x.csv", b"\ntime,a,a\n")


def _blocks_of_lines(body: bytes, seed: int) -> list[tuple[bytes, int]]:
    """``body`` cut into blocks of whole lines at random, with the lines before each block."""
    lines = body.splitlines(keepends=True)
    rng = np.random.default_rng(seed)
    cuts = np.unique(np.concatenate([[0, len(lines)], rng.integers(1, len(lines), 12)]))
    return [
        (b"".join(lines[lo:hi]), int(lo)) for lo, hi in zip(cuts[:-1].tolist(), cuts[1:].tolist())
    ]


@pytest.mark.parametrize("variant", ["plain", "nanoseconds", "quoted", "blank lines", "semicolons"])
def test_decode_block_in_pieces_is_exact(variant: str) -> None:
    """Every layout path (the fast one for plain comma blocks, the row parser for the others)
    gives the written stamps and values bit for bit, whatever the blocks."""
    stamps, position = seeded(n=300, k=3, seed=5)
    delimiter = ";" if variant == "semicolons" else ","
    time_name = "%time" if variant == "nanoseconds" else "time"
    rows = [delimiter.join([time_name, "shoulder", "elbow", "wrist"])]
    for t, values in zip(stamps.tolist(), position):
        cells = [str(t) if variant == "nanoseconds" else stamp_text(t)]
        cells += [repr(float(v)) for v in values]
        if variant == "quoted":
            cells[2] = f'"{cells[2]}"'
        rows.append(delimiter.join(cells))
        if variant == "blank lines" and t % 3 == 0:
            rows.append("")
    data = ("\n".join(rows) + "\n").encode()
    header = parse_header("x.csv", data)
    assert header is not None and header.line == 1
    batches = []
    for block, lines_before in _blocks_of_lines(data[header.body_offset :], seed=6):
        batches += decode_block("x.csv", header, block, header.line + lines_before)
    assert all(b.names == ("shoulder", "elbow", "wrist") for b in batches)
    np.testing.assert_array_equal(np.concatenate([b.log_ns for b in batches]), stamps)
    np.testing.assert_array_equal(np.concatenate([b.position for b in batches]), position)
    assert not np.concatenate([b.header_ns for b in batches]).any()


@pytest.mark.parametrize("quoted", [False, True])
def test_decode_block_names_the_file_line_of_a_bad_cell(quoted: bool) -> None:
    header = parse_header("x.csv", b"time,shoulder,elbow\n")
    assert header is not None
    block = b"1.0,0.1,0.2\n2.0,0.1,0.2\n3.0,0.1,abc\n"
    if quoted:
        block = block.replace(b"0.2", b'"0.2"')
    # The block follows line 40: its third row is line 43.
    with pytest.raises(LogReadError, match=r"x\.csv: line 43, column 'elbow': 'abc' is not a"):
        decode_block("x.csv", header, block, 40)
    # A time that is a float but not a time: the fast path parses the values, then the stamps.
    nan_time = block.replace(b"2.0,", b"nan,").replace(b"abc", b"0.3")
    with pytest.raises(LogReadError, match=r"x\.csv: line 42, column 'time': 'nan' is not a time"):
        decode_block("x.csv", header, nan_time, 40)
    with pytest.raises(LogReadError, match=r"x\.csv: line 42: 2 cells but the header has 3"):
        decode_block("x.csv", header, b"1.0,0.1,0.2\n2.0,0.1\n", 40)
    assert decode_block("x.csv", header, b"\n\n", 40) == []


def test_decode_block_of_rostopic_echo_rows_keeps_both_clocks() -> None:
    stamps, position = seeded(n=40, k=2, seed=7)
    recv = stamps + 70_000
    data = echo_text(stamps, recv, [["a", "b"]] * 40, position, None).encode()
    header = parse_header("echo.csv", data)
    assert header is not None and header.header_stamps
    batches = decode_block("echo.csv", header, data[header.body_offset :], header.line)
    assert [b.names for b in batches] == [("a", "b")]
    np.testing.assert_array_equal(batches[0].header_ns, stamps)
    np.testing.assert_array_equal(batches[0].log_ns, recv)
    np.testing.assert_array_equal(batches[0].position, position)


@pytest.mark.slow
def test_a_million_rows_exactly(tmp_path: Path) -> None:
    n, k, block = 1_000_000, 6, 1000
    stamps = 1_650_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 1_000_003
    pattern = np.random.default_rng(7).normal(size=(block, k))  # rows repeat every 1000
    cells = [",".join(repr(float(v)) for v in row) for row in pattern]
    sec, nsec = np.divmod(stamps, 1_000_000_000)
    path = tmp_path / "big.csv"
    path.write_text(
        "time," + ",".join(f"j{i}" for i in range(k)) + "\n"
        + "".join(f"{s}.{ns:09d},{cells[i % block]}\n"
                  for i, (s, ns) in enumerate(zip(sec.tolist(), nsec.tolist())))
    )
    # (its speed is measured in bench/, not asserted here: the machine is shared and noisy)
    joint_log = read_log(path)
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps)
    np.testing.assert_array_equal(joint_log.position, np.tile(pattern, (n // block, 1)))

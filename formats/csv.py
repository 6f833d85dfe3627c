"""CSV joint logs: wide tables and ``rostopic echo -p`` exports.

Two layouts are read:

* **wide**: one time column, then one column per joint (positions, rad or m; ``--angle-unit deg``
  for degrees).  The time column is ``time``, ``t``, ``timestamp`` or ``stamp`` in seconds, or
  ``%time`` in integer nanoseconds.  This is what ``lcest convert`` writes.
* **rostopic-echo**: ``rostopic echo -p /joint_states`` of ``sensor_msgs/JointState``: ``%time``
  (the recorder's time, ns), optional ``field.header.stamp`` (ns), ``field.name0..``,
  ``field.position0..`` and optionally ``field.velocity0..`` / ``field.effort0..``.

Times are parsed exactly from their decimal text into integer nanoseconds (integer and fraction
parts separately), so the ``sec.nnnnnnnnn`` stamps ``lcest convert`` writes come back bit for bit.

Parsing works on the raw bytes with numpy (delimiter positions, fixed-width cell views, one
vectorised float conversion per column) because per-cell Python work makes million-row files take
tens of seconds.  Files with quoted cells fall back to the ``csv`` module.  Every problem is a
`LogReadError` naming the file and, for cell and row problems, the line (1-based, as an editor
shows it) and the column.
"""

from __future__ import annotations

import csv as csv_module
import io
import logging
import re
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from decimal import ROUND_HALF_UP, Decimal, InvalidOperation
from pathlib import Path
from typing import IO, ClassVar, Literal

import numpy as np
from lcest.formats.base import LogInfo, RawChunk, ReadOptions, WholeReadRequired
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from lcest.errors import LogReadError, Setting, spell
from lcest.jointlog import JointBatch, JointLog, LogSource, normalise

log = logging.getLogger(__name__)

#: Names of a wide CSV's time column in seconds (compared case-insensitively).
SECONDS_TIME_COLUMNS = ("time", "t", "timestamp", "stamp")
#: ``rostopic echo -p``'s receive-time column, integer nanoseconds.
NS_TIME_COLUMN = "%time"
ECHO_STAMP_COLUMN = "field.header.stamp"
_ECHO_FIELD = re.compile(r"^field\.(name|position|velocity|effort)(\d+)$")

STDIN_NAME = "<stdin>"
_INT64_MAX = np.uint64(2**63 - 1)
# Rows per block when cells are turned into fixed-width byte matrices: bounds temporary memory.
_BLOCK_CELLS_BYTES = 32 * 2**20
# Longest cell accepted in a numeric column; anything longer is not a number a logger wrote.
_MAX_NUMBER_WIDTH = 400

BytesArray = NDArray[np.bytes_]
IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


@dataclass
class _Table:
    """The data rows of a CSV as byte cells, without per-cell Python objects.

    ``columns`` maps a column index to its cells as a fixed-width ``S`` array (surrounding
    whitespace kept); ``lines`` holds the 1-based file line number of each row.
    """

    name: str
    header: Sequence[str]
    lines: IntArray
    column: Callable[[int], BytesArray]

    @property
    def rows(self) -> int:
        return int(self.lines.size)


class CsvReader:
    """Wide and ``rostopic echo -p`` CSV files; ``-`` reads standard input."""

    format: ClassVar[str] = "csv"
    suffixes: ClassVar[tuple[str, ...]] = (".csv", ".txt")

    @staticmethod
    def sniff(path: Path, head: bytes) -> bool:
        """Text (no NUL or control bytes) with a CSV-like suffix, or UTF-8 text whose first line
        names a time column (so a CSV with an unusual suffix is still recognised)."""
        if not _textual(head):
            return False
        if path.suffix.lower() in CsvReader.suffixes:
            return True  # read() explains what is wrong with it, if anything
        text = _utf8_head(head)
        if text is None:
            return False
        first = text.lstrip("\ufeff").split("\n", 1)
        complete = len(first) > 1
        line = first[0].rstrip("\r")
        cells = line.split(_delimiter(line))
        if not complete:
            cells = cells[:-1]  # the last cell may be cut off by the head size
        names = {c.strip().strip('"').lower() for c in cells}
        return bool(names & {*SECONDS_TIME_COLUMNS, NS_TIME_COLUMN})

    def inspect(self, path: Path) -> LogInfo:
        """Format and layout (``wide`` or ``rostopic-echo``); a CSV has no topics."""
        if str(path) == "-":
            return LogInfo(STDIN_NAME, "csv", None, ())
        name = str(path)
        try:
            with path.open("rb") as handle:
                head = handle.read(1 << 16)
        except OSError as exc:
            raise LogReadError(name, f"cannot open: {exc.strerror or exc}") from None
        data = _normalise_newlines(head)
        if b"\n" not in data:
            data += b"\n"
        return LogInfo(name, "csv", _split_header(name, data).layout, ())

    def read(self, path: Path, options: ReadOptions) -> JointLog:
        """The joint log; ``options.topic`` does not apply to CSV and is ignored with a warning."""
        name, data = _load(path)
        data = _normalise_newlines(data)
        cut: _CutLine | None = None
        if name != STDIN_NAME:  # on standard input EOF ends the last line, as in --follow
            data, cut = _drop_cut_line(data)
        table = _table(name, data)
        if cut is not None and table.rows == 0:
            raise LogReadError(name, cut.refusal())
        batches, has_stamp, source = _batches(table)
        notes = _topic_notes(options)
        if cut is not None:
            notes.append(cut.note())
        return normalise(batches, source, **options.normalising(), file_time=not has_stamp,
                         warnings=notes)

    def read_chunks(
        self, path: Path, options: ReadOptions, chunk_messages: int
    ) -> Iterator[RawChunk]:
        """`read` in pieces of ``chunk_messages`` lines: one piece of the file's bytes at a time.

        Line numbers in errors count from the start of the file, as in `read`; a last line
        without its newline is dropped with a warning, as in `read` (in a chunk of its own,
        with no rows, at the end).  Files whose
        first piece holds no header, or with quoted cells (a quoted cell may hold a line
        break), raise `WholeReadRequired` (`read` handles them); so does standard input.
        """
        name = str(path)
        if name == "-":
            raise WholeReadRequired("standard input is read whole")
        notes = tuple(_topic_notes(options))
        try:
            handle = path.open("rb")
        except OSError as exc:
            raise LogReadError(name, f"cannot read: {exc.strerror or exc}") from None
        with handle:
            pieces = _LinePieces(name, handle)
            first = pieces.take(chunk_messages)
            if b"\x00" in first or first.isspace() or not first:
                raise WholeReadRequired("the first lines hold no usable header")
            try:
                plan = _split_header(name, first)
            except LogReadError:
                raise WholeReadRequired("the first lines hold no usable header") from None
            header, delimiter = plan.columns, plan.delimiter
            bad_rows: _WrongCells | None = None
            line = plan.line
            rows = 0
            # The first piece held the header too: top it up to chunk_messages rows.
            body = first[plan.body_offset :] + pieces.take(plan.line)
            while body:
                if b"\x00" in body:
                    raise LogReadError(name, _NUL_BYTES)
                if b'"' in body:
                    raise WholeReadRequired("quoted cells may hold line breaks")
                lines = _split_lines(body, delimiter, line)
                line += lines.newlines.size
                body = b""
                table = None
                if bad_rows is not None:  # only counting what `read` would count
                    bad_rows.count += lines.wrong_cells(len(header)).size
                else:
                    try:
                        table = _lines_table(name, header, lines)
                    except _WrongCells as exc:
                        bad_rows = exc
                del lines
                if table is not None and table.rows:
                    rows += table.rows
                    batches, has_stamp, source = _batches(table)
                    del table
                    yield RawChunk(batches, source, file_time=not has_stamp, warnings=notes)
                body = pieces.take(chunk_messages)
            if bad_rows is not None:
                raise LogReadError(name, bad_rows.message())
            if pieces.cut.strip():
                cut = _CutLine(line + 1, len(pieces.cut))
                if not rows:
                    raise LogReadError(name, cut.refusal())
                yield RawChunk([], _source(name, header), file_time=not plan.header_stamps,
                               warnings=(*notes, cut.note()))


# --------------------------------------------------------------------------------------------
# Loading and splitting


_CONTROL_BYTES = bytes([*range(9), 11, 12, *range(14, 32), 127])


def _textual(head: bytes) -> bool:
    """No NUL or control bytes other than tab and line breaks: not a binary file."""
    return bool(head) and not any(b in _CONTROL_BYTES for b in head)


def _utf8_head(head: bytes) -> str | None:
    """``head`` decoded as UTF-8, allowing a multi-byte character cut off at its end."""
    try:
        return head.decode("utf-8")
    except UnicodeDecodeError as exc:
        if exc.start < len(head) - 3 or exc.reason != "unexpected end of data":
            return None
        return head[: exc.start].decode("utf-8")


def _load(path: Path) -> tuple[str, bytes]:
    """Display name and raw bytes of a file, or of standard input for ``-``."""
    if str(path) == "-":
        stream = sys.stdin
        try:
            raw = stream.buffer.read() if hasattr(stream, "buffer") else stream.read().encode()
        except (OSError, UnicodeError) as exc:
            raise LogReadError(STDIN_NAME, f"cannot read standard input: {exc}") from None
        return STDIN_NAME, raw
    try:
        return str(path), path.read_bytes()
    except OSError as exc:
        raise LogReadError(path, f"cannot read: {exc.strerror or exc}") from None


def _normalise_newlines(data: bytes) -> bytes:
    if data.startswith(b"\xef\xbb\xbf"):
        data = data[3:]
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    return data


def _delimiter(header: str) -> str:
    """Comma, tab or semicolon: whichever the header line uses most (comma when none)."""
    counts = {d: header.count(d) for d in (",", "\t", ";")}
    best = max(counts, key=lambda d: counts[d])
    return best if counts[best] else ","


@dataclass(frozen=True)
class CsvHeader:
    """A CSV's header row and the column plan it gives the rows after it.

    ``columns`` are the stripped column names, ``line`` the header's 1-based line number,
    ``body_offset`` the byte offset (in the bytes the header was parsed from) where the data rows
    start, ``delimiter`` the cell separator the header uses.
    """

    columns: tuple[str, ...]
    line: int
    body_offset: int
    delimiter: str

    @property
    def layout(self) -> Literal["wide", "rostopic-echo"]:
        """``rostopic-echo`` for a ``%time`` column plus ``field.*`` columns, else ``wide``."""
        return _layout(self.columns)

    @property
    def header_stamps(self) -> bool:
        """Whether the rows carry header stamps (``field.header.stamp`` of a rostopic-echo CSV);
        without them the file's own time column is the only clock."""
        return self.layout == "rostopic-echo" and ECHO_STAMP_COLUMN in _lowered(self.columns)

    @property
    def time_column(self) -> int | None:
        """Index of a wide CSV's one time column; None for rostopic-echo, or when the header has
        no time column or several (decoding the rows then says what is wrong)."""
        if self.layout != "wide":
            return None
        columns = _time_columns(self.columns)
        return columns[0] if len(columns) == 1 else None


def parse_header(name: str, data: bytes) -> CsvHeader | None:
    """The header row of ``data``, the start of a CSV (newlines normalised to ``\\n``).

    Blank lines and ``#`` comment lines before the header are skipped; None when ``data`` holds
    only such lines (so far).  A header that is not UTF-8, has an unnamed or a duplicate column is
    a `LogReadError` naming ``name`` and the line.
    """
    pos, line_no = 0, 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            return None
        line_no += 1
        raw = data[pos:end]
        pos = end + 1
        if raw.strip() and not raw.lstrip().startswith(b"#"):
            break
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise LogReadError(name, f"line {line_no}: the header is not UTF-8 text") from None
    delimiter = _delimiter(text)
    try:
        cells = next(csv_module.reader([text], delimiter=delimiter))
    except csv_module.Error as exc:
        raise LogReadError(name, f"line {line_no}: cannot parse the header: {exc}") from None
    header = tuple(c.strip() for c in cells)
    for index, column in enumerate(header):
        if not column:
            raise LogReadError(
                name, f"line {line_no}: column {index + 1} of the header has no name"
            )
    seen: set[str] = set()
    duplicated: list[str] = []
    for column in header:
        if column in seen:
            duplicated.append(column)
        seen.add(column)
    if duplicated:
        listed = ", ".join(dict.fromkeys(duplicated))
        raise LogReadError(
            name,
            f"line {line_no}: duplicate column name(s) {listed}; every column needs a unique name",
        )
    return CsvHeader(header, line_no, pos, delimiter)


def _split_header(name: str, data: bytes) -> CsvHeader:
    """`parse_header` of a whole file (or its first piece): no header line is an error."""
    header = parse_header(name, data)
    if header is None:
        raise LogReadError(name, "the file is empty (no header line)")
    return header


def _lowered(header: Sequence[str]) -> list[str]:
    return [c.lower() for c in header]


def _layout(header: Sequence[str]) -> Literal["wide", "rostopic-echo"]:
    lowered = _lowered(header)
    if NS_TIME_COLUMN in lowered and any(c.startswith("field.") for c in lowered):
        return "rostopic-echo"
    return "wide"


def _time_columns(header: Sequence[str]) -> list[int]:
    """Indices of the columns a wide CSV may use for time (seconds or ``%time`` nanoseconds)."""
    return [
        i
        for i, c in enumerate(_lowered(header))
        if c in SECONDS_TIME_COLUMNS or c == NS_TIME_COLUMN
    ]


def _topic_notes(options: ReadOptions) -> list[str]:
    if options.topic is None:
        return []
    return [spell("CSV files have no topics: ", Setting("topic", options.topic), " was ignored")]


def _batches(table: _Table) -> tuple[list[JointBatch], bool, LogSource]:
    """The table's batches, whether they carry header stamps, and the log's source."""
    batches, has_stamp = _layout_batches(table)
    return batches, has_stamp, _source(table.name, table.header)


def _source(name: str, header: Sequence[str]) -> LogSource:
    return LogSource(path=name, format="csv", topic=None, storage=_layout(header), encoding="csv")


def _layout_batches(table: _Table) -> tuple[list[JointBatch], bool]:
    """The table's batches, and whether they carry header stamps."""
    if _layout(table.header) == "rostopic-echo":
        return _echo_batches(table)
    return [_wide_batch(table)], False


def decode_block(name: str, header: CsvHeader, block: bytes, first_line: int) -> list[JointBatch]:
    """Joint batches of a block of complete CSV rows that follow file line ``first_line``.

    ``block`` is whole lines after ``header`` (newlines normalised to ``\\n``, ending with one,
    no NUL bytes); blank lines are skipped.  Times are integer nanoseconds (``log_ns``; rostopic
    echo header stamps in ``header_ns``), positions as the cells say (rad or m).  An empty list
    when the block holds no rows.  A bad row or cell is a `LogReadError` naming ``name``, the
    1-based file line and the column, as when the whole file is read.

    This is the reader's own row parsing, for a file read piece by piece as it grows
    (`lcest.follow`).  Wide comma-separated blocks without quotes take a faster path for the
    joint values (one `numpy.fromstring` over the block; the times still get the exact decimal
    parse); a block it cannot take whole goes to the row parser, which names the bad line.
    """
    if len(block) <= 64 and not block.strip():
        return []  # (longer blank runs go through the row parser, which skips them)
    if b'"' not in block:
        fast = _fast_wide_batch(name, header, block, first_line)
        if fast is not None:
            return [fast]
    table = _body_table(name, header.columns, first_line, block, header.delimiter)
    if table.rows == 0:
        return []
    return _layout_batches(table)[0]


def _fast_wide_batch(
    name: str, header: CsvHeader, block: bytes, first_line: int
) -> JointBatch | None:
    """A block of a wide CSV with plain cells, or None when it needs the row parser."""
    time_index = header.time_column
    if time_index is None or header.delimiter != ",":
        return None
    ncols = len(header.columns)
    buf = np.frombuffer(block, dtype=np.uint8)
    newlines = np.flatnonzero(buf == 10)
    starts = np.empty_like(newlines)
    starts[0] = 0
    starts[1:] = newlines[:-1] + 1
    if bool(((newlines - starts) == 0).any()):
        return None  # blank lines: the row parser skips them and keeps line numbers
    commas = np.flatnonzero(buf == 44)
    first_comma = np.searchsorted(commas, starts)
    per_line = np.diff(np.append(first_comma, commas.size))
    if bool((per_line != ncols - 1).any()):
        return None
    try:
        values = np.fromstring(block.replace(b"\n", b","), dtype=np.float64, sep=",")
    except (ValueError, DeprecationWarning):
        return None
    n = newlines.size
    if values.size != n * ncols:
        return None
    cells_by_row = values.reshape(n, ncols)
    t = time_index
    cell_start = starts if t == 0 else commas[first_comma + t - 1] + 1
    cell_end = newlines if t == ncols - 1 else commas[first_comma + t]
    widths = cell_end - cell_start
    padded = np.concatenate([buf, np.zeros(max(int(widths.max()), 1), dtype=np.uint8)])
    cells = _cells(padded, cell_start, widths)
    lines = first_line + 1 + np.arange(n, dtype=np.int64)
    time_table = _Table(name, header.columns, lines, lambda _index: cells)
    if _lowered(header.columns)[t] == NS_TIME_COLUMN:
        stamps = _exact_ns(time_table, t, 0, "nanoseconds")
    else:
        stamps = _exact_ns(time_table, t, 9, "seconds")
    joints = [i for i in range(ncols) if i != t]
    return JointBatch(
        names=tuple(header.columns[i] for i in joints),
        header_ns=np.zeros(n, dtype=np.int64),
        log_ns=stamps,
        position=np.ascontiguousarray(cells_by_row[:, joints]),
    )


class _LinePieces:
    """A file's bytes in pieces of whole lines, newlines normalised as `_normalise_newlines` does
    for the whole file.  A last line without its newline is not handed out: it is kept in
    ``cut`` (it may have been cut short, see `_drop_cut_line`)."""

    def __init__(self, name: str, handle: IO[bytes]) -> None:
        self.name = name
        self.handle = handle
        self.parts: list[bytes] = []
        self.count = 0  # newlines in parts
        self.size = 0  # bytes in parts
        self.read_size = 1 << 20
        self.held = b""  # a trailing CR: it may be the first half of a CRLF
        self.start = True
        self.eof = False
        self.cut = b""  # the last line, when the file ends without its newline

    def take(self, lines: int) -> bytes:
        """The next ``lines`` lines (fewer at the end of the file; b"" after it)."""
        while self.count < lines and not self.eof:
            self._read()
        joined = b"".join(self.parts)
        if self.count < lines:
            self.parts, self.count, self.size = [], 0, 0
            end = joined.rfind(b"\n") + 1
            self.cut += joined[end:]
            return joined[:end]
        at = int(np.flatnonzero(np.frombuffer(joined, dtype=np.uint8) == 10)[lines - 1])
        rest = joined[at + 1 :]
        self.parts, self.count, self.size = [rest] if rest else [], self.count - lines, len(rest)
        # Read about a piece at a time once the line length is known.
        self.read_size = max(1 << 20, min(1 << 26, (at + 1) // lines * lines))
        return joined[: at + 1]

    def _read(self) -> None:
        try:
            raw = self.handle.read(self.read_size)
        except OSError as exc:
            raise LogReadError(self.name, f"cannot read: {exc.strerror or exc}") from None
        data = self.held + raw
        if self.start:
            data = data[3:] if data.startswith(b"\xef\xbb\xbf") else data
            self.start = False
        self.held = b""
        if raw and data.endswith(b"\r"):
            data, self.held = data[:-1], b"\r"
        if b"\r" in data:
            data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        if data:
            self.parts.append(data)
            self.count += data.count(b"\n")
            self.size += len(data)
        self.eof = not raw


_NUL_BYTES = "contains NUL bytes: this is a binary file, not a CSV"


@dataclass(frozen=True)
class _CutLine:
    """A file's last line that lacks its newline: a writer cut off mid-row may have shortened
    its last number, so it is not read (``lcest estimate --follow`` on a file does the same)."""

    line: int  # 1-based file line number
    size: int  # bytes

    def note(self) -> str:
        return (
            f"dropped line {self.line}, the last line: it has no newline at its end, so the file "
            f"may have been cut off in the middle of it ({self.size} bytes)"
        )

    def refusal(self) -> str:
        return (
            f"line {self.line}, the only data row, has no newline at its end: the file looks cut "
            "off (truncated); finish the row with a newline if it is complete"
        )


def _drop_cut_line(data: bytes) -> tuple[bytes, _CutLine | None]:
    """``data`` (newlines normalised) without a last line that lacks its newline.

    Blank tails go without a note.  A file whose header is that line, or that has no newline at
    all, is left alone (the header then has no rows, which is its own error).
    """
    end = data.rfind(b"\n") + 1
    tail = data[end:]
    if not tail:
        return data, None
    if not tail.strip():
        return data[:end], None
    if end == 0 or b"\x00" in data:
        return data, None
    try:
        if parse_header("", data[:end]) is None:
            return data, None
    except LogReadError:  # a bad header: reading the file says what is wrong with it
        return data, None
    return data[:end], _CutLine(data.count(b"\n", 0, end) + 1, len(tail))


def _table(name: str, data: bytes) -> _Table:
    """Split ``data`` into header and cells, checking every row has as many cells as the header."""
    if b"\x00" in data:
        raise LogReadError(name, _NUL_BYTES)
    data = _normalise_newlines(data)  # (a no-op on data `read` already normalised)
    if not data or data.isspace():
        raise LogReadError(name, "the file is empty")
    if not data.endswith(b"\n"):
        data += b"\n"
    header = _split_header(name, data)
    body = data[header.body_offset :]
    return _body_table(name, header.columns, header.line, body, header.delimiter)


def _body_table(name: str, header: Sequence[str], header_line: int, body: bytes,
                delimiter: str) -> _Table:
    """The rows of ``body`` (which follows line ``header_line``): quoted cells through the
    ``csv`` module, others located with numpy."""
    if b'"' in body:
        return _quoted_table(name, header, header_line, body, delimiter)
    return _byte_table(name, header, header_line, body, delimiter)


def _byte_table(name: str, header: Sequence[str], header_line: int, body: bytes,
                delimiter: str) -> _Table:
    """Cells located with numpy on the raw bytes (no quoting in the body)."""
    try:
        return _lines_table(name, header, _split_lines(body, delimiter, header_line))
    except _WrongCells as exc:
        raise LogReadError(name, exc.message()) from None


@dataclass
class _Lines:
    """Line and delimiter positions of a body of unquoted rows (a piece of a file)."""

    buf: NDArray[np.uint8]
    newlines: IntArray  # byte offset of each line's newline
    line_start: IntArray
    delims: IntArray  # byte offsets of every delimiter
    per_line: IntArray  # delimiters per line
    line_numbers: IntArray  # 1-based file line number of each line
    blank: NDArray[np.bool_]

    def wrong_cells(self, ncols: int) -> IntArray:
        """Indices of the non-blank lines whose cell count differs from the header's."""
        return np.flatnonzero(~self.blank & (self.per_line != ncols - 1))


class _WrongCells(Exception):
    """Rows with the wrong number of cells: the first one, and how many (counted on)."""

    def __init__(self, line: int, cells: int, ncols: int, count: int) -> None:
        super().__init__(line)
        self.line, self.cells, self.ncols, self.count = line, cells, ncols, count

    def message(self) -> str:
        return (
            f"line {self.line}: {self.cells} cells but the header has {self.ncols} columns "
            f"({_count_rows(self.count)} with the wrong number of cells)"
        )


def _split_lines(body: bytes, delimiter: str, header_line: int) -> _Lines:
    """Where the lines and delimiters of ``body`` (which follows line ``header_line``) are."""
    buf = np.frombuffer(body, dtype=np.uint8)
    newlines = np.flatnonzero(buf == 10)
    line_start = np.empty_like(newlines)
    if newlines.size:
        line_start[0] = 0
        line_start[1:] = newlines[:-1] + 1
    delims = np.flatnonzero(buf == ord(delimiter))
    per_line = np.diff(np.searchsorted(delims, newlines), prepend=0)
    line_numbers = header_line + 1 + np.arange(newlines.size, dtype=np.int64)
    blank = (newlines - line_start) == 0
    # Whitespace-only lines are blank too; they are rare, so only look when a line is that short.
    short = np.flatnonzero(~blank & (per_line == 0) & ((newlines - line_start) < 16))
    for index in short.tolist():
        if not body[line_start[index] : newlines[index]].strip():
            blank[index] = True
    return _Lines(buf, newlines, line_start, delims, per_line, line_numbers, blank)


def _lines_table(name: str, header: Sequence[str], split: _Lines) -> _Table:
    """`_byte_table` of a body already split into lines; `_WrongCells` for rows with the
    wrong number of cells."""
    ncols = len(header)
    buf, newlines, line_start, delims = split.buf, split.newlines, split.line_start, split.delims
    per_line, line_numbers = split.per_line, split.line_numbers
    keep = ~split.blank
    bad = split.wrong_cells(ncols)
    if bad.size:
        index = int(bad[0])
        raise _WrongCells(int(line_numbers[index]), int(per_line[index]) + 1, ncols, int(bad.size))
    lines = line_numbers[keep]
    # Cell boundaries stay as views of the delimiter positions (one row per kept line: blank
    # lines hold no delimiters), so nothing of size rows x columns is built up front.
    inner = delims.reshape(lines.size, ncols - 1)
    row_start, row_end = line_start[keep], newlines[keep]
    longest = int((row_end - row_start).max()) if lines.size else 0
    padded = np.concatenate([buf, np.zeros(max(longest, 1), dtype=np.uint8)])

    def column(index: int) -> BytesArray:
        start = row_start if index == 0 else inner[:, index - 1] + 1
        end = row_end if index == ncols - 1 else inner[:, index]
        return _cells(padded, start, end - start)

    return _Table(name=name, header=header, lines=lines, column=column)


def _count_rows(n: int) -> str:
    return "1 row" if n == 1 else f"{n} rows"


def _cells(padded: NDArray[np.uint8], starts: IntArray, widths: IntArray) -> BytesArray:
    """Fixed-width ``S`` array of the cells ``padded[start:start + width]``."""
    n = starts.size
    width = max(int(widths.max()) if n else 0, 1)
    out = np.empty(n, dtype=f"S{width}")
    window = sliding_window_view(padded, width)
    block = max(1, _BLOCK_CELLS_BYTES // width)
    col = np.arange(width)
    for lo in range(0, n, block):
        hi = min(n, lo + block)
        matrix = window[starts[lo:hi]]  # fancy indexing copies: (rows, width) bytes
        matrix[col[None, :] >= widths[lo:hi, None]] = 0
        out[lo:hi] = matrix.view(f"S{width}").reshape(-1)
    return out


def _quoted_table(name: str, header: Sequence[str], header_line: int, body: bytes,
                  delimiter: str) -> _Table:
    """Cells through the ``csv`` module, for bodies with quoted cells (slower, but exact)."""
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = header_line + 1 + body.count(b"\n", 0, exc.start)
        raise LogReadError(name, f"line {line}: not UTF-8 text") from None
    ncols = len(header)
    rows: list[list[str]] = []
    line_numbers: list[int] = []
    reader = csv_module.reader(io.StringIO(text, newline=""), delimiter=delimiter, strict=True)
    try:
        for row in reader:
            line = header_line + reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                continue
            if len(row) != ncols:
                raise LogReadError(
                    name, f"line {line}: {len(row)} cells but the header has {ncols} columns"
                )
            rows.append(row)
            line_numbers.append(line)
    except csv_module.Error as exc:
        line = header_line + reader.line_num
        raise LogReadError(name, f"line {line}: cannot parse: {exc}") from None
    columns = list(zip(*rows)) if rows else [() for _ in header]

    def column(index: int) -> BytesArray:
        return np.array([c.encode("utf-8") for c in columns[index]], dtype=np.bytes_)

    return _Table(
        name=name, header=header, lines=np.array(line_numbers, dtype=np.int64), column=column
    )


# --------------------------------------------------------------------------------------------
# Cell conversion


def _floats(table: _Table, index: int) -> FloatArray:
    """A numeric column as float64; empty cells become NaN (normalise drops and counts them)."""
    cells = table.column(index)
    if cells.size == 0:
        return np.zeros(0)
    if cells.dtype.itemsize > _MAX_NUMBER_WIDTH:
        row = int(np.argmax(np.char.str_len(cells) > _MAX_NUMBER_WIDTH))
        _bad_cell(table, index, row, cells[row], "is not a number")
    try:
        return cells.astype(np.float64)
    except ValueError:
        pass
    stripped = np.char.strip(cells)
    empty = stripped == b""
    if empty.any():
        stripped = np.where(empty, np.bytes_(b"nan"), stripped)
        try:
            return stripped.astype(np.float64)
        except ValueError:
            pass
    # Find the first offending cell: bisect by blocks, then cell by cell.
    block = 4096
    for lo in range(0, cells.size, block):
        part = stripped[lo : lo + block]
        try:
            part.astype(np.float64)
        except ValueError:
            for offset, cell in enumerate(part):
                try:
                    np.array([cell]).astype(np.float64)
                except ValueError:
                    _bad_cell(table, index, lo + offset, cells[lo + offset], "is not a number")
    raise AssertionError("unreachable: a conversion failed but no cell fails alone")


def _bad_cell(table: _Table, index: int, row: int, cell: bytes, what: str) -> None:
    text = cell.decode("utf-8", errors="replace").strip()
    if len(text) > 40:
        text = text[:37] + "..."
    raise LogReadError(
        table.name, f"line {table.lines[row]}, column {table.header[index]!r}: {text!r} {what}"
    )


def _exact_ns(table: _Table, index: int, scale: int, unit: str) -> IntArray:
    """A time column as integer nanoseconds, parsed exactly from its decimal text.

    ``scale`` is 9 for seconds and 0 for nanoseconds.  Plain decimals (``[+-]digits[.digits]``)
    are parsed with numpy, in groups of cells that share their length, sign and decimal point
    position (so each group is a fixed digit layout: one integer dot product per part).  Anything
    else (exponents, spaces) goes through `decimal.Decimal`.  Digits past nanoseconds are rounded
    half up.
    """
    cells = table.column(index)
    n = cells.size
    width = cells.dtype.itemsize
    matrix = cells.view(np.uint8).reshape(n, width)
    lengths = np.count_nonzero(matrix, axis=1)  # NUL bytes only pad (files with NUL are refused)
    is_dot = matrix == 46
    dots = np.where(is_dot.any(axis=1), is_dot.argmax(axis=1), lengths)
    signed = (matrix[:, 0] == 45) | (matrix[:, 0] == 43)
    key = (lengths * (width + 1) + dots) * 2 + signed
    order = np.argsort(key, kind="stable")
    result = np.zeros(n, dtype=np.int64)
    ok = np.zeros(n, dtype=bool)
    for rows in np.split(order, np.flatnonzero(np.diff(key[order])) + 1):
        if rows.size == 0:
            continue
        first = int(rows[0])
        length, dot, sign = int(lengths[first]), int(dots[first]), int(signed[first])
        sub = matrix[:, :length] if rows.size == n else matrix[rows, :length]
        digits = sub - np.uint8(48)  # uint8 arithmetic wraps: any non-digit ends up above 9
        int_part = digits[:, sign:dot]
        frac_part = digits[:, dot + 1 :]
        n_int, n_frac = int_part.shape[1], frac_part.shape[1]
        if n_int + n_frac == 0 or n_int > 19 - scale:
            continue  # no digits, or too many for int64 nanoseconds: the Decimal path decides
        valid: NDArray[np.bool_] = np.logical_and(
            (int_part <= 9).all(axis=1), (frac_part <= 9).all(axis=1)
        )
        kept = min(n_frac, scale)
        int_weights = np.array([10 ** (n_int - 1 - j) for j in range(n_int)], dtype=np.uint64)
        frac_weights = np.array([10 ** (scale - 1 - j) for j in range(kept)], dtype=np.uint64)
        # Rows that are not valid may wrap around in uint64; they are masked out below.
        magnitude = (int_part.astype(np.uint64) @ int_weights) * np.uint64(10**scale)
        if kept:
            magnitude += frac_part[:, :kept].astype(np.uint64) @ frac_weights
        if n_frac > scale:
            magnitude += (frac_part[:, scale] >= 5) & (frac_part[:, scale] <= 9)
        valid &= magnitude <= _INT64_MAX
        value = np.where(valid, magnitude, 0).astype(np.int64)
        if sign:
            value = np.where(sub[:, 0] == 45, -value, value)
        result[rows] = value
        ok[rows] = valid
    for row in np.flatnonzero(~ok).tolist():
        result[row] = _decimal_ns(table, index, row, cells[row], scale, unit)
    return result


def _decimal_ns(table: _Table, index: int, row: int, cell: bytes, scale: int, unit: str) -> int:
    what = f"is not a time in {unit}"
    try:
        number = Decimal(cell.decode("ascii").strip())
    except (UnicodeDecodeError, InvalidOperation, ValueError):
        _bad_cell(table, index, row, cell, what)
    if not number.is_finite():
        _bad_cell(table, index, row, cell, what)
    ns = int(number.scaleb(scale).to_integral_value(rounding=ROUND_HALF_UP))
    if not -(2**63) <= ns < 2**63:
        _bad_cell(table, index, row, cell, "is out of range for a time")
    return ns


def _names(table: _Table, index: int) -> tuple[list[str], IntArray]:
    """A text column: its distinct values (stripped) and each row's code into them."""
    cells = table.column(index)
    uniques, codes = np.unique(cells, return_inverse=True)
    texts: list[str] = []
    for value in uniques:
        try:
            text = bytes(value).decode("utf-8").strip()
        except UnicodeDecodeError:
            row = int(np.argmax(cells == value))
            _bad_cell(table, index, row, bytes(value), "is not UTF-8 text")
        if not text:
            row = int(np.argmax(cells == value))
            _bad_cell(table, index, row, bytes(value), "is an empty joint name")
        texts.append(text)
    return texts, codes.reshape(-1).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Layouts


def _no_rows(table: _Table) -> None:
    if table.rows == 0:
        raise LogReadError(table.name, "has a header but no data rows")


def _wide_batch(table: _Table) -> JointBatch:
    """Time column plus one position column per joint."""
    lowered = _lowered(table.header)
    time_columns = _time_columns(table.header)
    if not time_columns:
        raise LogReadError(
            table.name,
            "no time column; name it one of time, t, timestamp, stamp (seconds) or %time "
            f"(nanoseconds); columns: {', '.join(table.header)}",
        )
    if len(time_columns) > 1:
        listed = ", ".join(table.header[i] for i in time_columns)
        raise LogReadError(table.name, f"several time columns ({listed}); keep exactly one")
    time_index = time_columns[0]
    joints = [i for i in range(len(table.header)) if i != time_index]
    if not joints:
        raise LogReadError(table.name, "no joint columns: only a time column")
    _no_rows(table)
    if lowered[time_index] == NS_TIME_COLUMN:
        stamps = _exact_ns(table, time_index, 0, "nanoseconds")
    else:
        stamps = _exact_ns(table, time_index, 9, "seconds")
    position = np.column_stack([_floats(table, i) for i in joints])
    return JointBatch(
        names=tuple(table.header[i] for i in joints),
        header_ns=np.zeros(stamps.size, dtype=np.int64),
        log_ns=stamps,
        position=position,
    )


def _echo_batches(table: _Table) -> tuple[list[JointBatch], bool]:
    """``rostopic echo -p`` of JointState: one batch per distinct list of joint names.

    Returns the batches and whether they carry header stamps.
    """
    lowered = _lowered(table.header)
    fields: dict[str, dict[int, int]] = {"name": {}, "position": {}, "velocity": {}, "effort": {}}
    for column, text in enumerate(lowered):
        match = _ECHO_FIELD.match(text)
        if match:
            fields[match.group(1)][int(match.group(2))] = column
    count = len(fields["position"])
    if count == 0:
        raise LogReadError(
            table.name,
            "rostopic echo CSV without field.position0.. columns: not a sensor_msgs/JointState "
            "export",
        )
    for kind, columns in fields.items():
        if sorted(columns) != list(range(len(columns))):
            raise LogReadError(
                table.name, f"field.{kind}<i> columns are not numbered 0..{len(columns) - 1}"
            )
    if len(fields["name"]) != count:
        raise LogReadError(
            table.name,
            f"{len(fields['name'])} field.name<i> columns but {count} field.position<i> columns: "
            "every position needs its joint name",
        )
    for kind in ("velocity", "effort"):
        if len(fields[kind]) not in (0, count):
            raise LogReadError(
                table.name,
                f"{len(fields[kind])} field.{kind}<i> columns for {count} joints "
                "(must be none or one per joint)",
            )
    _no_rows(table)
    log_ns = _exact_ns(table, lowered.index(NS_TIME_COLUMN), 0, "nanoseconds")
    has_stamp = ECHO_STAMP_COLUMN in lowered
    header_ns = (
        _exact_ns(table, lowered.index(ECHO_STAMP_COLUMN), 0, "nanoseconds")
        if has_stamp
        else np.zeros(log_ns.size, dtype=np.int64)
    )

    def block(kind: str) -> FloatArray | None:
        columns = fields[kind]
        if not columns:
            return None
        return np.column_stack([_floats(table, columns[i]) for i in range(count)])

    position = block("position")
    assert position is not None
    velocity, effort = block("velocity"), block("effort")

    vocabularies: list[list[str]] = []
    codes = np.empty((table.rows, count), dtype=np.int64)
    for i in range(count):
        texts, codes[:, i] = _names(table, fields["name"][i])
        vocabularies.append(texts)
    if (codes == codes[0]).all():
        groups, inverse = codes[:1], np.zeros(table.rows, dtype=np.int64)
    else:
        groups, inverse = np.unique(codes, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
    batches = []
    for g, row_codes in enumerate(groups):
        names = tuple(vocabularies[i][int(c)] for i, c in enumerate(row_codes))
        rows = np.flatnonzero(inverse == g)
        if len(set(names)) != len(names):
            twice = next(n for n in names if names.count(n) > 1)
            raise LogReadError(
                table.name, f"line {table.lines[rows[0]]}: joint name {twice!r} appears twice"
            )
        batches.append(
            JointBatch(
                names=names,
                header_ns=header_ns[rows],
                log_ns=log_ns[rows],
                position=position[rows],
                velocity=None if velocity is None else velocity[rows],
                effort=None if effort is None else effort[rows],
            )
        )
    return batches, has_stamp

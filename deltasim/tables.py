"""Numeric tables with a header row: the CSV and whitespace-column files other tools export.

One reader for every table deltasim takes from outside (a sampled trajectory, another
simulator's results such as an ADAMS ``.tab`` spreadsheet export, a `deltasim torques` CSV):
lines starting with ``#`` (or ``!``, ADAMS' comment mark) and blank lines before the header are
skipped; the first other line is the header, its names separated by commas (a CSV), semicolons
or whitespace (tabs or spaces); every later line is one row of numbers in those columns.

Cheap limits first: the file's size is checked before anything is read, and rows are parsed
streaming (`numpy.loadtxt` with ``max_rows``), so a huge file is refused after reading at most
the row cap.
"""

from __future__ import annotations

import os
import stat
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deltasim.config import file_kind
from deltasim.errors import user_file

MAX_TABLE_BYTES = 512 * 2**20
"""Largest table read (512 MiB: about 10⁷ rows of 4 columns)."""
MAX_TABLE_ROWS = 10_000_000
"""Most rows read (an hour sampled at 0.4 ms is 9·10⁶)."""
COMMENT_MARKS = ("#", "!")
MAX_HEADER_SCAN_LINES = 1000
"""Comment and blank lines skipped before the header, at most."""


@dataclass(frozen=True, eq=False)
class Table:
    """A table read from a file: its column names (as written) and its rows, (N, C) floats."""

    path: Path
    columns: tuple[str, ...]
    values: np.ndarray
    comments: tuple[str, ...] = ()
    """The comment lines before the header, without their mark (for directives such as ``interpolation = akima``)."""
    header_line: int = 1
    """1-based line number of the header (a data row i is on line ``header_line + 1 + i`` if no comment or blank line follows)."""

    def column(self, name: str) -> np.ndarray:
        """The column called `name` (exactly as in the header)."""
        return self.values[:, self.columns.index(name)]


def _split_header(line: str) -> tuple[list[str], str | None]:
    """The names of a header line and the delimiter of its rows (None: whitespace)."""
    for delimiter in (",", ";", "\t"):
        if delimiter in line:
            return [name.strip().strip('"').strip("'").strip() for name in line.split(delimiter)], delimiter
    return [name.strip('"').strip("'") for name in line.split()], None


def read_table(path: str | os.PathLike, what: str, error: type[Exception], max_bytes: int = MAX_TABLE_BYTES,
               max_rows: int = MAX_TABLE_ROWS) -> Table:
    """Read a numeric table with a header row; every way it can be bad is one `error` naming the file.

    Parameters
    ----------
    path
        The file.
    what
        Its kind, in messages (``"trajectory file"``).
    error
        The exception raised (a `deltasim.errors.DeltaSimError` subclass).
    max_bytes, max_rows
        The cheap limits, checked before (size) and while (rows) reading.

    Raises
    ------
    error
        A missing or unreadable file, a folder, a file over `max_bytes` or with more than
        `max_rows` rows, no header, an empty or repeated column name, a row with the wrong number
        of fields or a field that is not a number (the message gives its line), or no rows.
    """
    path = Path(path)
    try:
        info = path.stat()
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(info.st_mode):  # a FIFO without a writer blocks for ever, a device never ends
        raise error(f"{what} {path} is {file_kind(info.st_mode)}, not a regular file; deltasim reads inputs of known size")
    size = info.st_size
    if size > max_bytes:
        raise error(f"{what} {path}: {size} bytes is larger than the {max_bytes} bytes a {what} may be")
    comments: list[str] = []
    with user_file(path, "read"):
        with open(path, encoding="utf-8", errors="strict", newline="") as f:
            try:
                header, line_no = None, 0
                for line_no, line in enumerate(f, start=1):  # noqa: B007 - line_no is read after the loop
                    text = line.strip().lstrip("\ufeff")
                    if not text:
                        continue
                    if text.startswith(COMMENT_MARKS):
                        comments.append(text[1:].strip())
                        if len(comments) > MAX_HEADER_SCAN_LINES:
                            break
                        continue
                    header = text
                    break
                if header is None:
                    raise error(f"{what} {path}: no header row (a line of column names) before the end of the file")
                names, delimiter = _split_header(header)
                _check_names(names, path, what, error, line_no)
                try:
                    with warnings.catch_warnings():  # "input contained no data": said below, in the file's words
                        warnings.simplefilter("ignore", UserWarning)
                        values = np.loadtxt(f, delimiter=delimiter, comments=COMMENT_MARKS, ndmin=2, max_rows=max_rows + 1, dtype=float)
                except (ValueError, MemoryError):  # a bad field, or a row so long numpy cannot allocate its table
                    raise error(f"{what} {path}: {_first_bad_row(path, line_no, len(names), delimiter)}") from None
            except UnicodeDecodeError as exc:
                raise error(f"{what} {path} is not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    if values.size == 0:
        raise error(f"{what} {path}: the header (line {line_no}) has no rows of numbers under it")
    if values.shape[0] > max_rows:
        raise error(f"{what} {path}: more than {max_rows} rows; deltasim reads at most {max_rows}")
    if values.shape[1] != len(names):
        raise error(f"{what} {path}: the header (line {line_no}) names {len(names)} columns but the rows have {values.shape[1]}")
    return Table(path, tuple(names), values, tuple(comments), line_no)


def _check_names(names: list[str], path: Path, what: str, error: type[Exception], line_no: int) -> None:
    if any(not n for n in names):
        raise error(f"{what} {path}: the header (line {line_no}) has an empty column name")
    if all(_is_float(n) for n in names):
        raise error(f"{what} {path}: line {line_no} is numbers, not a header; the first line that is not a comment must name the columns")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise error(f"{what} {path}: the header (line {line_no}) names column {repeated[0]!r} twice")


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _first_bad_row(path: Path, header_line: int, n_columns: int, delimiter: str | None) -> str:
    """What is wrong with the first row numpy could not read (error path only: the rows are read again, in Python)."""
    with open(path, encoding="utf-8", newline="") as f:
        for line_no, line in enumerate(f, start=1):
            text = line.split("#")[0].split("!")[0].strip()
            if line_no <= header_line or not text:
                continue
            fields = [v.strip() for v in (text.split(delimiter) if delimiter else text.split())]
            if len(fields) != n_columns:
                return f"line {line_no} has {len(fields)} fields, the header {n_columns}"
            for column, value in enumerate(fields, start=1):
                if not _is_float(value):
                    return f"line {line_no}, column {column}: {value!r} is not a number"
    return "a row could not be read as numbers"

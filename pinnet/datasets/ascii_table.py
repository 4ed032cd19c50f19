"""Parsing the ASCII body of a PCD or PLY file (one point per line) with numpy.

open3d's ASCII readers do not report bad data: a non-numeric token silently becomes 0 and a
short line leaves uninitialised memory in the cloud. Checking that needs a full parse anyway,
so ASCII bodies are parsed here (numpy's C tokenizer, no Python loop over points).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .errors import DatasetError

# Bytes that can appear in a number numpy parses: digits, sign, point, exponent, nan, inf(inity).
_NUMBER_BYTES = np.zeros(256, dtype=bool)
_NUMBER_BYTES[np.frombuffer(b"0123456789+-.eEnNaAiIfFtTyY", dtype=np.uint8)] = True
_SPACE, _TAB, _CR, _LF = 32, 9, 13, 10


def read_ascii_table(
    path: Path,
    data_offset: int,
    header_lines: int,
    n_rows: int,
    n_columns: int,
    skip_rows: int = 0,
    kind: str = "PCD",
) -> np.ndarray:
    """The (n_rows, n_columns) float64 table after the header; extra trailing rows are ignored.

    `header_lines` (the header's line count) and `skip_rows` (raw lines before the wanted rows)
    only serve to name the file line of a bad row.
    """
    try:
        with path.open("rb") as f:
            f.seek(data_offset)
            data = f.read()
    except OSError as exc:
        raise DatasetError(f"cannot read {kind} file: {exc.strerror or exc}", path) from exc
    try:
        table = np.loadtxt(
            io.StringIO(data.decode("ascii")),
            dtype=np.float64,
            comments=None,
            skiprows=skip_rows,
            max_rows=n_rows,
            ndmin=2,
        )
    except (ValueError, UnicodeDecodeError) as exc:
        where = _first_bad_line(data, skip_rows, n_rows, n_columns)
        if where is not None:
            line, why = where
            raise DatasetError(f"corrupt ASCII {kind} data: line {header_lines + 1 + line}: {why}", path) from None
        detail = str(exc).split("; use `usecols`")[0]
        raise DatasetError(f"corrupt ASCII {kind} data: {detail}", path) from None
    if table.shape[0] < n_rows:
        raise DatasetError(
            f"truncated ASCII {kind} data: the header promises {n_rows} points, found {table.shape[0]} rows",
            path,
        )
    if table.shape[1] != n_columns:
        raise DatasetError(
            f"corrupt ASCII {kind} data: rows have {table.shape[1]} values, the header describes {n_columns}",
            path,
        )
    return table


def _first_bad_line(data: bytes, skip_rows: int, n_rows: int, n_columns: int) -> tuple[int, str] | None:
    """(0-based line in `data`, reason) of the first row numpy would choke on, found with
    vectorised byte tests (only run once parsing has already failed); None if not pinned down."""
    buf = np.frombuffer(data, dtype=np.uint8)
    if buf.size == 0:
        return None
    newline = buf == _LF
    blank = newline | (buf == _SPACE) | (buf == _TAB) | (buf == _CR)
    line_of = np.cumsum(newline) - newline  # each byte's line; a newline belongs to the line it ends
    n_lines = int(line_of[-1]) + 1
    starts = ~blank & np.concatenate(([True], blank[:-1]))  # first byte of each token
    tokens = np.bincount(line_of[starts], minlength=n_lines)
    # The rows numpy reads: after `skip_rows` raw lines, the first `n_rows` non-empty lines.
    rows = np.flatnonzero(tokens > 0)
    rows = rows[rows >= skip_rows][:n_rows]
    bad_count = rows[tokens[rows] != n_columns]
    odd = ~blank & ~_NUMBER_BYTES[buf]
    bad_bytes = np.flatnonzero(odd & np.isin(line_of, rows))
    found: list[tuple[int, str]] = []
    if bad_count.size:
        line = int(bad_count[0])
        found.append((line, f"expected {n_columns} values, found {int(tokens[line])}"))
    if bad_bytes.size:
        at = int(bad_bytes[0])
        found.append((int(line_of[at]), _describe_bad_byte(data, at)))
    return min(found) if found else None


def _describe_bad_byte(data: bytes, at: int) -> str:
    if data[at] >= 128:
        return f"non-ASCII byte 0x{data[at]:02x}"
    # The whitespace-delimited word around the byte, for a message a user can grep for.
    start = max(data.rfind(c, 0, at) for c in (b" ", b"\t", b"\n")) + 1
    ends = [e for e in (data.find(c, at) for c in (b" ", b"\t", b"\n", b"\r")) if e >= 0]
    word = data[start : min(ends, default=len(data))].decode("ascii", "replace")
    return f"{word[:40]!r} is not a number"

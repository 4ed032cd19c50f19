"""Reading the plain-text header that PCD and PLY files start with."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .errors import DatasetError

# Real headers are a few hundred bytes; the cap stops a binary file without newlines
# (or a wrong file type) from being read whole while we look for the end of the header.
MAX_HEADER_BYTES = 1 << 20


def read_header_lines(
    path: Path, kind: str, is_last: Callable[[str], bool], check: Callable[[int, str], None]
) -> tuple[list[str], int]:
    """Return the header's lines (without line endings) and the byte offset where data starts.

    `is_last(line)` says which line ends the header (PCD: `DATA ...`, PLY: `end_header`);
    `check(number, line)` raises for a line that cannot belong to a header, so a file of the
    wrong kind is recognised at its first line rather than read to the size cap.
    """
    lines: list[str] = []
    try:
        with path.open("rb") as f:
            while f.tell() < MAX_HEADER_BYTES:
                raw = f.readline(MAX_HEADER_BYTES)
                if not raw:
                    raise DatasetError(f"corrupt or truncated {kind} file: the header never ends", path)
                try:
                    line = raw.decode("ascii").rstrip("\r\n")
                except UnicodeDecodeError:
                    raise DatasetError(
                        f"corrupt {kind} file or not a {kind} file: header line {len(lines) + 1} " "is not ASCII text",
                        path,
                    ) from None
                lines.append(line)
                check(len(lines), line)
                if is_last(line):
                    return lines, f.tell()
    except OSError as exc:
        raise DatasetError(f"cannot read {kind} file: {exc.strerror or exc}", path) from exc
    raise DatasetError(f"corrupt {kind} file: no end of header in the first {MAX_HEADER_BYTES} bytes", path)


def file_size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError as exc:
        raise DatasetError(f"cannot read file: {exc.strerror or exc}", path) from exc

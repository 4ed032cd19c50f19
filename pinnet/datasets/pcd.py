"""PCD (Point Cloud Library) scans: ascii, binary and binary_compressed.

The header is parsed and checked here because open3d accepts headers it then misreads (for
example `DATA Binary` decodes uninitialised memory) and does not notice truncated data. With
the header known, ascii and plain binary data are read by numpy; open3d only decompresses
binary_compressed (LZF) data.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ascii_table import read_ascii_table
from .errors import DatasetError
from .open3d_decode import decode, find_intensity
from .scans import assemble
from .text_header import file_size, read_header_lines

_VALID_SIZES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}
_KEYWORDS = ("VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_DATA_KINDS = ("ascii", "binary", "binary_compressed")


@dataclass(frozen=True)
class PcdHeader:
    fields: list[str]
    sizes: list[int]
    types: list[str]
    counts: list[int]
    points: int
    data: str
    data_offset: int
    header_lines: int

    @property
    def row_bytes(self) -> int:
        return sum(s * c for s, c in zip(self.sizes, self.counts, strict=True))

    def column(self, name: str) -> int:
        """Index of a field's first value in a row of the ASCII table."""
        i = self.fields.index(name)
        return sum(self.counts[:i])


def read_pcd_header(path: Path) -> PcdHeader:
    def check(number: int, line: str) -> None:
        words = line.split()
        if words and not words[0].startswith("#") and words[0] not in _KEYWORDS:
            raise DatasetError(f"corrupt PCD header or not a PCD file: line {number} is {line[:60]!r}", path)

    lines, offset = read_header_lines(path, "PCD", lambda line: line.split(maxsplit=1)[:1] == ["DATA"], check)
    values: dict[str, list[str]] = {}
    for line in lines:
        words = line.split()
        if words and not words[0].startswith("#"):
            values["FIELDS" if words[0] == "COLUMNS" else words[0]] = words[1:]

    def ints(key: str, default: list[int] | None = None) -> list[int]:
        if key not in values:
            if default is None:
                raise DatasetError(f"corrupt PCD header: no {key} line", path)
            return default
        try:
            return [int(v) for v in values[key]]
        except ValueError:
            raise DatasetError(f"corrupt PCD header: {key} {' '.join(values[key])!r} is not integers", path) from None

    def one_int(key: str, default: int | None = None) -> int:
        found = ints(key, None if default is None else [default])
        if len(found) != 1:
            raise DatasetError(f"corrupt PCD header: {key} needs one integer, got {len(found)}", path)
        return found[0]

    fields = values.get("FIELDS")
    if not fields:
        raise DatasetError("corrupt PCD header: no FIELDS", path)
    sizes = ints("SIZE")
    types = values.get("TYPE") or []
    counts = ints("COUNT", [1] * len(fields))
    if not (len(sizes) == len(types) == len(counts) == len(fields)):
        raise DatasetError(
            f"corrupt PCD header: {len(fields)} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE "
            f"and {len(counts)} COUNT values",
            path,
        )
    for name, size, type_, count in zip(fields, sizes, types, counts, strict=True):
        if size not in _VALID_SIZES.get(type_, ()) or count < 1:
            raise DatasetError(f"corrupt PCD header: field {name!r} has TYPE {type_} SIZE {size} COUNT {count}", path)
    used = ["x", "y", "z", find_intensity(fields)]
    repeated = [name for name in used if name is not None and fields.count(name) > 1]
    if repeated:
        raise DatasetError(f"ambiguous PCD header: field {repeated[0]!r} appears more than once", path)
    for axis in "xyz":
        if axis not in fields:
            raise DatasetError(f"PCD file has no {axis!r} field (FIELDS {' '.join(fields)})", path)
        if counts[fields.index(axis)] != 1:
            raise DatasetError(f"corrupt PCD header: field {axis!r} has COUNT != 1", path)
    width = one_int("WIDTH")
    height = one_int("HEIGHT", 1)
    points = one_int("POINTS", width * height)
    if width * height != points:
        raise DatasetError(f"corrupt PCD header: WIDTH {width} x HEIGHT {height} != POINTS {points}", path)
    if points <= 0:
        raise DatasetError("scan holds no points (POINTS 0)", path)
    data = values.get("DATA", [""])
    if len(data) != 1 or data[0] not in _DATA_KINDS:
        raise DatasetError(f"unsupported PCD DATA {' '.join(data)!r} (expected one of {', '.join(_DATA_KINDS)})", path)
    return PcdHeader(fields, sizes, types, counts, points, data[0], offset, len(lines))


def read_pcd(path: Path) -> np.ndarray:
    header = read_pcd_header(path)
    intensity_name = find_intensity(header.fields)
    if header.data == "ascii":
        table = read_ascii_table(
            path, header.data_offset, header.header_lines, header.points, sum(header.counts), kind="PCD"
        )
        xyz = table[:, [header.column(a) for a in "xyz"]]
        intensity = None if intensity_name is None else table[:, header.column(intensity_name)]
        return assemble(xyz, intensity, path)
    _check_binary_size(path, header)
    if header.data == "binary":
        rows = _read_binary_rows(path, header)
        xyz = np.column_stack([rows[_column_name(header, a)] for a in "xyz"])
        intensity = None if intensity_name is None else rows[_column_name(header, intensity_name)]
        return assemble(xyz, intensity if intensity is None or intensity.ndim == 1 else intensity[:, 0], path)
    # binary_compressed is LZF per field: open3d decodes it. It mis-decodes repeated field names
    # (garbage, and heap corruption in the uncompressed reader), so those are refused up front.
    repeated = sorted({f for f in header.fields if header.fields.count(f) > 1})
    if repeated:
        raise DatasetError(f"unsupported binary_compressed PCD: repeated field names {repeated}", path)
    xyz, intensity = decode(path, "pcd", header.points)
    return assemble(xyz, intensity, path)


def _column_name(header: PcdHeader, field: str) -> str:
    return f"f{header.fields.index(field)}"


def _read_binary_rows(path: Path, header: PcdHeader) -> np.ndarray:
    """Uncompressed binary data is an array of packed little-endian records: numpy reads it
    directly (fields named by position, since PCD allows repeated names such as padding `_`)."""
    dtype = np.dtype(
        [
            (f"f{i}", f"<{type_.lower()}{size}", (count,) if count > 1 else ())
            for i, (type_, size, count) in enumerate(zip(header.types, header.sizes, header.counts, strict=True))
        ]
    )
    try:
        return np.fromfile(path, dtype=dtype, count=header.points, offset=header.data_offset)
    except OSError as exc:
        raise DatasetError(f"cannot read PCD file: {exc.strerror or exc}", path) from exc


def _check_binary_size(path: Path, header: PcdHeader) -> None:
    """Say precisely what is missing from short binary data (open3d just returns nothing)."""
    size = file_size(path)
    expected = header.points * header.row_bytes
    available = size - header.data_offset
    if header.data == "binary":
        if available < expected:
            raise DatasetError(
                f"truncated binary PCD: the header promises {header.points} points x {header.row_bytes} bytes "
                f"= {expected} bytes of data, the file has {available}",
                path,
            )
        return
    # binary_compressed: two uint32 (compressed, uncompressed size), then the LZF block.
    if available < 8:
        raise DatasetError("truncated binary_compressed PCD: no compressed-size record after the header", path)
    with path.open("rb") as f:
        f.seek(header.data_offset)
        compressed, uncompressed = struct.unpack("<II", f.read(8))
    if uncompressed != expected:
        raise DatasetError(
            f"corrupt binary_compressed PCD: uncompressed size {uncompressed} bytes, the header implies {expected}",
            path,
        )
    if available - 8 < compressed:
        raise DatasetError(
            f"truncated binary_compressed PCD: {compressed} compressed bytes promised, the file has {available - 8}",
            path,
        )

"""PLY scans (ascii, binary little/big endian), e.g. CloudCompare exports.

The header is parsed and checked here because open3d (through RPly) prints an error for
truncated data yet returns a full-sized cloud whose missing part is garbage.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .ascii_table import read_ascii_table
from .errors import DatasetError
from .open3d_decode import decode, find_intensity
from .scans import assemble
from .text_header import file_size, read_header_lines

_TYPE_BYTES = {
    "char": 1, "uchar": 1, "int8": 1, "uint8": 1,
    "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
    "int": 4, "uint": 4, "int32": 4, "uint32": 4,
    "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip
_FORMATS = ("ascii", "binary_little_endian", "binary_big_endian")


@dataclass
class PlyElement:
    name: str
    count: int
    properties: list[str] = field(default_factory=list)
    # Bytes per row, counting a list property as its length prefix only (a lower bound).
    min_row_bytes: int = 0
    has_list: bool = False


@dataclass(frozen=True)
class PlyHeader:
    format: str
    elements: list[PlyElement]
    data_offset: int
    header_lines: int

    @property
    def vertex(self) -> PlyElement:
        return next(e for e in self.elements if e.name == "vertex")


def read_ply_header(path: Path) -> PlyHeader:
    def check(number: int, line: str) -> None:
        if number == 1 and line.strip() != "ply":
            raise DatasetError("corrupt PLY file or not a PLY file: it does not start with 'ply'", path)

    lines, offset = read_header_lines(path, "PLY", lambda line: line.strip() == "end_header", check)
    fmt = None
    elements: list[PlyElement] = []
    for number, line in enumerate(lines[1:-1], start=2):
        words = line.split()
        bad = DatasetError(f"corrupt PLY header: line {number} is {line[:60]!r}", path)
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise DatasetError(f"unsupported PLY format line {line!r}", path)
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise bad
            elements.append(PlyElement(words[1], int(words[2])))
        elif words[0] == "property" and elements:
            element = elements[-1]
            if len(words) == 5 and words[1] == "list" and words[2] in _TYPE_BYTES and words[3] in _TYPE_BYTES:
                element.has_list = True
                element.min_row_bytes += _TYPE_BYTES[words[2]]
            elif len(words) == 3 and words[1] in _TYPE_BYTES:
                element.min_row_bytes += _TYPE_BYTES[words[1]]
            else:
                raise bad
            element.properties.append(words[-1])
        else:
            raise bad
    if fmt is None:
        raise DatasetError("corrupt PLY header: no format line", path)
    vertices = [e for e in elements if e.name == "vertex"]
    if len(vertices) != 1:
        raise DatasetError(f"PLY file has {len(vertices)} 'vertex' elements, expected 1", path)
    vertex = vertices[0]
    missing = [a for a in "xyz" if a not in vertex.properties]
    if missing:
        raise DatasetError(f"PLY vertices have no {', '.join(missing)} property", path)
    used = ["x", "y", "z", find_intensity(vertex.properties)]
    repeated = [name for name in used if name is not None and vertex.properties.count(name) > 1]
    if repeated:
        raise DatasetError(f"ambiguous PLY file: vertex property {repeated[0]!r} appears more than once", path)
    if vertex.has_list:
        raise DatasetError("unsupported PLY file: vertices have a list property", path)
    if vertex.count == 0:
        raise DatasetError("scan holds no points (element vertex 0)", path)
    return PlyHeader(fmt, elements, offset, len(lines))


def read_ply(path: Path) -> np.ndarray:
    header = read_ply_header(path)
    vertex = header.vertex
    if header.format == "ascii":
        # One line per element row, so rows of elements before the vertices can be skipped.
        before = sum(e.count for e in header.elements[: header.elements.index(vertex)])
        table = read_ascii_table(
            path,
            header.data_offset,
            header.header_lines,
            vertex.count,
            len(vertex.properties),
            skip_rows=before,
            kind="PLY",
        )
        xyz = table[:, [vertex.properties.index(a) for a in "xyz"]]
        name = find_intensity(vertex.properties)
        intensity = None if name is None else table[:, vertex.properties.index(name)]
        return assemble(xyz, intensity, path)
    needed = sum(e.count * e.min_row_bytes for e in header.elements)
    available = file_size(path) - header.data_offset
    if available < needed:
        raise DatasetError(
            f"truncated binary PLY: the header needs at least {needed} bytes of data "
            f"({vertex.count} vertices x {vertex.min_row_bytes} bytes"
            + (", plus other elements" if len(header.elements) > 1 else "")
            + f"), the file has {available}",
            path,
        )
    xyz, intensity = decode(path, "ply", vertex.count)
    return assemble(xyz, intensity, path)

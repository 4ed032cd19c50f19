"""Decoding foxglove.PointCloud messages (protobuf or json) into (N, 4) float32 points.

foxglove-sdk can only *encode* its messages and google.protobuf is not a dependency, so the
protobuf form is read here with a minimal wire-format parser. Only the fields a scan needs
are used (foxglove/PointCloud.proto): timestamp = 1 {seconds = 1, nanos = 2}, point_stride
= 4 (fixed32), fields = 5 {name = 1, offset = 2 (fixed32), type = 3}, data = 6. The cloud's
`pose` (its origin in frame_id) is not applied: the points are taken in the cloud's own frame,
which is the sensor frame for a LiDAR scan.

Any malformed message raises ValueError saying what is wrong.
"""

from __future__ import annotations

import base64
import json

import numpy as np

__all__ = ["NUMERIC_TYPES", "decode_pointcloud"]

#: foxglove PackedElementField.NumericType -> numpy dtype (little endian).
NUMERIC_TYPES = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}
_JSON_TYPES = {"UINT8": 1, "INT8": 2, "UINT16": 3, "INT16": 4, "UINT32": 5, "INT32": 6, "FLOAT32": 7, "FLOAT64": 8}


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if pos >= len(buf):
            raise ValueError("truncated protobuf varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return value, pos
        shift += 7
        if shift > 63:
            raise ValueError("protobuf varint longer than 10 bytes")


def _fields(buf: bytes) -> list[tuple[int, int | bytes]]:
    """(field number, value) pairs: ints for varint/fixed fields, bytes for length-delimited."""
    out: list[tuple[int, int | bytes]] = []
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            if pos + size > len(buf):
                raise ValueError("truncated protobuf fixed-width field")
            value = int.from_bytes(buf[pos:pos + size], "little")
            pos += size
        elif wire == 2:
            size, pos = _varint(buf, pos)
            if pos + size > len(buf):
                raise ValueError("truncated protobuf length-delimited field")
            value = bytes(buf[pos:pos + size])
            pos += size
        else:
            raise ValueError(f"unsupported protobuf wire type {wire} (field {number})")
        out.append((number, value))
    return out


def _signed64(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


def _from_protobuf(data: bytes) -> tuple[float | None, int, list[tuple[str, int, int]], bytes]:
    stamp = None
    stride, fields, payload = 0, [], b""
    for number, value in _fields(data):
        if number == 1 and isinstance(value, bytes):
            parts = dict(_fields(value))
            sec, nsec = _signed64(int(parts.get(1, 0))), int(parts.get(2, 0))
            stamp = sec + nsec * 1e-9
        elif number == 4 and isinstance(value, int):
            stride = value
        elif number == 5 and isinstance(value, bytes):
            parts = dict(_fields(value))
            name = parts.get(1, b"")
            fields.append((name.decode("utf-8", "replace") if isinstance(name, bytes) else "",
                           int(parts.get(2, 0)), int(parts.get(3, 0))))
        elif number == 6 and isinstance(value, bytes):
            payload = value
    return stamp, stride, fields, payload


def _from_json(data: bytes) -> tuple[float | None, int, list[tuple[str, int, int]], bytes]:
    msg = json.loads(data)
    if not isinstance(msg, dict):
        raise ValueError("json point cloud is not an object")
    ts = msg.get("timestamp")
    stamp = None
    if isinstance(ts, dict):
        stamp = float(ts.get("sec", 0)) + float(ts.get("nsec", 0)) * 1e-9
    fields = []
    for f in msg.get("fields", []):
        t = f.get("type", 0)
        fields.append((str(f.get("name", "")), int(f.get("offset", 0)), _JSON_TYPES.get(t, t) if isinstance(t, str) else int(t)))
    return stamp, int(msg.get("point_stride", 0)), fields, base64.b64decode(msg.get("data", ""))


def decode_pointcloud(data: bytes, encoding: str) -> tuple[float | None, np.ndarray]:
    """(stamp in seconds or None, (N, 4) float32 [x, y, z, intensity]) of one message.

    `encoding` is the MCAP channel's message_encoding ("protobuf" or "json"). Non-finite
    points are dropped; intensity is 0 when the cloud has no intensity field.
    """
    if encoding == "protobuf":
        stamp, stride, fields, payload = _from_protobuf(bytes(data))
    elif encoding == "json":
        stamp, stride, fields, payload = _from_json(bytes(data))
    else:
        raise ValueError(f"message encoding {encoding!r} is not supported (protobuf or json)")
    by_name = {name: (offset, kind) for name, offset, kind in fields}
    missing = [axis for axis in "xyz" if axis not in by_name]
    if missing:
        raise ValueError(f"point cloud has no {'/'.join(missing)} field (fields: {sorted(by_name) or 'none'})")
    if stride <= 0:
        raise ValueError(f"point_stride must be > 0, got {stride}")
    if len(payload) % stride:
        raise ValueError(f"data holds {len(payload)} bytes, not a multiple of point_stride {stride}")
    n = len(payload) // stride
    rows = np.frombuffer(payload, dtype=np.uint8).reshape(n, stride)
    out = np.zeros((n, 4), np.float32)
    for col, name in enumerate(("x", "y", "z", "intensity")):
        if name not in by_name:
            continue
        offset, kind = by_name[name]
        if kind not in NUMERIC_TYPES:
            raise ValueError(f"field {name!r} has unknown numeric type {kind}")
        dtype = np.dtype(NUMERIC_TYPES[kind])
        if offset + dtype.itemsize > stride:
            raise ValueError(f"field {name!r} (offset {offset}, {dtype.itemsize} bytes) overruns point_stride {stride}")
        out[:, col] = rows[:, offset:offset + dtype.itemsize].copy().view(dtype)[:, 0]
    return stamp, out[np.isfinite(out).all(axis=1)]

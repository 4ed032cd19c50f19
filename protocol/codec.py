"""msgpack encoding of messages: ``encode(msg) -> bytes``, ``decode(data) -> Message``.

Wire form: one msgpack map ``{"v": <version>, "kind": "<class name>", <field>: ...}``, where the
version is the oldest that can carry the message (``Message.wire_version``: a keyframe without
schema-2 fields is written as version 1, so older builds still read it).
Arrays travel as protocol.arrays maps, per-robot fields as maps keyed by robot id, a
missing or nil optional field means None. Unknown fields are refused: adding a field is a
schema change and bumps the version; a field newer than the message's version is refused too.

decode() is meant for bytes straight off the network: whatever they hold, it either
returns a fully validated message or raises ProtocolError, never anything else.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from typing import Any

import msgpack

from . import limits
from .arrays import decode_array, encode_array
from .errors import ProtocolError
from .messages import MESSAGE_TYPES, KeyframePoses, Message, Wire
from .version import SUPPORTED_SCHEMA_VERSIONS

__all__ = ["ExpectedKind", "encode", "decode"]

#: What decode(expected_kind=...) accepts: a kind name, a message class, or several.
ExpectedKind = str | type[Message] | Collection[str | type[Message]]


def _short(value: object, limit: int = 48) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---- encode ------------------------------------------------------------------------------


def _encode_value(kind: Wire, value: Any, where: str) -> Any:
    if kind is Wire.ARRAY:
        return encode_array(value, where)
    if kind is Wire.ROBOT_ARRAYS:
        return {robot: encode_array(a, f"{where}[{robot}]") for robot, a in value.items()}
    if kind is Wire.ROBOT_POSES:
        return {
            robot: {
                "seqs": encode_array(p.seqs, f"{where}[{robot}].seqs"),
                "poses": encode_array(p.poses, f"{where}[{robot}].poses"),
            }
            for robot, p in value.items()
        }
    if kind is Wire.ROBOT_BOOLS:
        return dict(value)
    return value  # STR, INT, FLOAT: already normalised by validation


def _array_bytes(msg: Message) -> int:
    """Payload bytes of all arrays, to refuse an oversized message before packing it."""
    total = 0
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        value = getattr(msg, f.name)
        kind = f.metadata["wire"]
        if kind is Wire.ARRAY and value is not None:
            total += value.nbytes
        elif kind is Wire.ROBOT_ARRAYS:
            total += sum(a.nbytes for a in value.values())
        elif kind is Wire.ROBOT_POSES:
            total += sum(p.seqs.nbytes + p.poses.nbytes for p in value.values())
    return total


def encode(msg: Message) -> bytes:
    """Validate `msg` and return its msgpack bytes (ProtocolError if invalid or too big)."""
    if not isinstance(msg, Message) or type(msg).kind not in MESSAGE_TYPES:
        raise ProtocolError(f"message: cannot encode {type(msg).__name__}: not a protocol message")
    msg.validate()
    kind = msg.kind
    array_bytes = _array_bytes(msg)
    if array_bytes > limits.MAX_MESSAGE_BYTES:
        raise ProtocolError(
            f"{kind}: arrays alone hold {array_bytes} bytes, more than "
            f"MAX_MESSAGE_BYTES={limits.MAX_MESSAGE_BYTES}"
        )
    body: dict[str, Any] = {"v": msg.wire_version, "kind": kind}
    for f in dataclasses.fields(msg):  # type: ignore[arg-type]
        value = getattr(msg, f.name)
        if value is not None:  # optional fields: absent means None
            body[f.name] = _encode_value(f.metadata["wire"], value, f"{kind}.{f.name}")
    data: bytes = msgpack.packb(body, use_bin_type=True)
    if len(data) > limits.MAX_MESSAGE_BYTES:
        raise ProtocolError(
            f"{kind}: encoded size {len(data)} bytes exceeds MAX_MESSAGE_BYTES={limits.MAX_MESSAGE_BYTES}"
        )
    return data


# ---- decode ------------------------------------------------------------------------------


def _unique_map(pairs: list[tuple[Any, Any]]) -> dict[Any, Any]:
    # msgpack keeps the last of duplicate keys; a sender that repeats one is broken or
    # trying to make two readers see different values.
    result = dict(pairs)
    if len(result) != len(pairs):
        raise ProtocolError("message: a msgpack map repeats a key")
    return result


def _refuse_ext(code: int, data: bytes) -> None:
    raise ProtocolError(f"message: msgpack extension type {code} is not part of the protocol")


def _unpack(data: bytes | bytearray | memoryview) -> Any:
    try:
        return msgpack.unpackb(
            data,
            raw=False,  # str must be valid UTF-8
            strict_map_key=True,
            use_list=True,
            object_pairs_hook=_unique_map,
            ext_hook=_refuse_ext,
            max_str_len=limits.MAX_WIRE_STR_LEN,
            max_bin_len=limits.MAX_MESSAGE_BYTES,
            max_array_len=limits.MAX_WIRE_LIST_LEN,
            max_map_len=limits.MAX_WIRE_MAP_LEN,
            max_ext_len=0,
        )
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack signals bad input with several exception types
        raise ProtocolError(
            f"message: not valid msgpack for this protocol ({type(exc).__name__}: {exc})"
        ) from exc


# Exact wire types of scalar fields (type(), not isinstance: bool is an int subclass).
# Other languages' packers may write a float 0.0 as the int 0, so FLOAT takes ints too.
_SCALAR_TYPES: dict[Wire, tuple[tuple[type, ...], str]] = {
    Wire.STR: ((str,), "a str"),
    Wire.INT: ((int,), "an int"),
    Wire.FLOAT: ((int, float), "a float"),
}


def _decode_scalar(kind: Wire, value: Any, where: str) -> Any:
    # Only wire *types* here; ranges and the rest are the message's own validation.
    types, name = _SCALAR_TYPES[kind]
    if type(value) not in types:
        raise ProtocolError(f"{where}: expected {name}, got {type(value).__name__}")
    return value


def _robot_map(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ProtocolError(f"{where}: expected a map robot -> value, got {type(value).__name__}")
    for robot in value:
        if not isinstance(robot, str):
            raise ProtocolError(f"{where}: robot keys must be str, got {type(robot).__name__}")
    return value


def _decode_value(kind: Wire, value: Any, where: str) -> Any:
    if kind is Wire.ARRAY:
        return decode_array(value, where)
    if kind is Wire.ROBOT_ARRAYS:
        return {r: decode_array(a, f"{where}[{r}]") for r, a in _robot_map(value, where).items()}
    if kind is Wire.ROBOT_POSES:
        out = {}
        for robot, item in _robot_map(value, where).items():
            at = f"{where}[{robot}]"
            if not isinstance(item, dict) or set(item) != {"seqs", "poses"}:
                raise ProtocolError(f"{at}: expected a map with exactly the keys seqs, poses")
            out[robot] = KeyframePoses._unchecked(
                decode_array(item["seqs"], f"{at}.seqs"), decode_array(item["poses"], f"{at}.poses")
            )
        return out
    if kind is Wire.ROBOT_BOOLS:
        robots = _robot_map(value, where)
        for robot, flag in robots.items():
            if not isinstance(flag, bool):
                raise ProtocolError(f"{where}[{robot}]: expected a bool, got {type(flag).__name__}")
        return robots
    return _decode_scalar(kind, value, where)


def _expected_kinds(expected: ExpectedKind | None) -> frozenset[str] | None:
    """Normalise expected_kind; a bad argument is the caller's bug, not bad input."""
    if expected is None:
        return None
    items = [expected] if isinstance(expected, (str, type)) else list(expected)
    names = set()
    for item in items:
        name = item.kind if isinstance(item, type) and issubclass(item, Message) else item
        if not isinstance(name, str):
            raise TypeError(f"expected_kind must name message kinds, got {item!r}")
        if name not in MESSAGE_TYPES:
            raise ValueError(f"expected_kind {name!r} is not a message kind ({sorted(MESSAGE_TYPES)})")
        names.add(name)
    return frozenset(names)


def _decode(data: object, expected: frozenset[str] | None) -> Message:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"message: expected bytes, got {type(data).__name__}")
    size = data.nbytes if isinstance(data, memoryview) else len(data)
    if size == 0:
        raise ProtocolError("message: empty payload")
    if size > limits.MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message: {size} bytes exceeds MAX_MESSAGE_BYTES={limits.MAX_MESSAGE_BYTES}")
    body = _unpack(data)
    if not isinstance(body, dict):
        raise ProtocolError(f"message: expected a msgpack map at top level, got {type(body).__name__}")

    # The version comes first: a newer schema may have changed what every other key means.
    if "v" not in body:
        raise ProtocolError("message: missing schema version field 'v'")
    version = body["v"]
    if type(version) is not int or version not in SUPPORTED_SCHEMA_VERSIONS:
        raise ProtocolError(
            f"message: unsupported schema version {_short(version)} (this build reads "
            f"{sorted(SUPPORTED_SCHEMA_VERSIONS)}); sender and receiver run incompatible protocol versions"
        )
    kind = body.get("kind")
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        raise ProtocolError(f"message: unknown kind {_short(kind)} (known: {sorted(MESSAGE_TYPES)})")
    if expected is not None and kind not in expected:
        raise ProtocolError(f"message: expected {' or '.join(sorted(expected))}, got {kind}")

    cls = MESSAGE_TYPES[kind]
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(_short(k, 32) for k in body if k not in fields and k not in ("v", "kind"))
    if unknown:
        raise ProtocolError(f"{kind}: unexpected field(s) {', '.join(unknown[:8])}")
    values: dict[str, Any] = {}
    for name, f in fields.items():
        optional = f.default is None
        if name not in body or (optional and body[name] is None):
            if not optional:
                raise ProtocolError(f"{kind}.{name}: missing")
            continue
        if f.metadata.get("since", 1) > version:
            raise ProtocolError(f"{kind}.{name}: needs schema version {f.metadata['since']}, the message says {version}")
        values[name] = _decode_value(f.metadata["wire"], body[name], f"{kind}.{name}")
    return cls(**values)  # the constructor runs the full validation


def decode(data: bytes | bytearray | memoryview, expected_kind: ExpectedKind | None = None) -> Message:
    """The validated message in `data`, else ProtocolError saying what is wrong and where.

    expected_kind (a kind name like "Keyframe", a message class, or a collection of them)
    makes any other kind a ProtocolError, checked before the fields are decoded. Decoded
    arrays are read-only views over `data`'s bytes; copy one to modify it.
    """
    expected = _expected_kinds(expected_kind)
    try:
        return _decode(data, expected)
    except ProtocolError:
        raise
    except Exception as exc:
        # A safety net, not a code path: hostile bytes must never take a server down. The
        # hostile-input tests fail if this text ever shows up.
        raise ProtocolError(f"message: internal error while decoding ({type(exc).__name__}: {exc})") from exc

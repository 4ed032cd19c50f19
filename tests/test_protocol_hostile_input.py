"""Whatever bytes arrive, decode() returns a valid message or raises ProtocolError.

Nothing else may escape (a server must survive any sample), and the codec's last-resort
"internal error" wrapper must never be what catches it: that would be a bug in a check.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import protocol
from conftest import decode_or_protocol_error
from protocol import ProtocolError, examples

# Numeric warnings from hostile values (overflow in a check) would be bugs too.
pytestmark = pytest.mark.filterwarnings("error")

# Bounded and deadline-free: the whole file stays at a few seconds on a loaded 2-core box.
FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])

KEYFRAME = examples.example_keyframe(num_keypoints=8, descriptor_dim=4)
BLOB = protocol.encode(KEYFRAME)
BODY: dict[str, Any] = msgpack.unpackb(BLOB)
ARRAY_FIELDS = sorted(k for k, v in BODY.items() if isinstance(v, dict))


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20)
    | st.binary(max_size=40),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=10), inner, max_size=5),
    max_leaves=20,
)


@FUZZ
@given(st.binary(max_size=512))
def test_arbitrary_bytes_never_raise_anything_but_protocol_error(data: bytes) -> None:
    decode_or_protocol_error(data)


@FUZZ
@given(st.binary(max_size=64))
def test_arbitrary_bytes_after_a_valid_map_header_are_refused_cleanly(tail: bytes) -> None:
    # 0x83 = fixmap of 3 entries: drives the unpacker deeper than pure noise usually does.
    decode_or_protocol_error(b"\x83\xa1v\x01\xa4kind\xa8Keyframe" + tail)


@FUZZ
@given(st.integers(min_value=0, max_value=len(BLOB) - 1))
def test_every_truncation_of_a_keyframe_is_refused(cut: int) -> None:
    assert decode_or_protocol_error(BLOB[:cut]) is None


@FUZZ
@given(st.lists(st.integers(min_value=0, max_value=len(BLOB) * 8 - 1), min_size=1, max_size=8))
def test_bit_flips_in_a_keyframe_give_a_valid_message_or_protocol_error(bits: list[int]) -> None:
    data = bytearray(BLOB)
    for bit in bits:
        data[bit // 8] ^= 1 << (bit % 8)
    decode_or_protocol_error(bytes(data))


@FUZZ
@given(st.integers(min_value=0, max_value=len(BLOB) - 1), st.binary(min_size=1, max_size=16))
def test_overwritten_bytes_give_a_valid_message_or_protocol_error(at: int, junk: bytes) -> None:
    decode_or_protocol_error(BLOB[:at] + junk + BLOB[at + len(junk) :])


@FUZZ
@given(st.sampled_from(sorted(BODY)))
def test_deleting_any_top_level_field_is_refused_unless_optional(name: str) -> None:
    body = dict(BODY)
    del body[name]
    result = decode_or_protocol_error(msgpack.packb(body))
    assert (result is None) == (name not in ("normals", "global_key"))


@FUZZ
@given(st.sampled_from(ARRAY_FIELDS), st.sampled_from(["dtype", "shape", "data"]))
def test_deleting_a_key_of_any_array_map_is_refused(field: str, key: str) -> None:
    body = dict(BODY)
    body[field] = {k: v for k, v in BODY[field].items() if k != key}
    assert decode_or_protocol_error(msgpack.packb(body)) is None


@FUZZ
@given(st.sampled_from(sorted(BODY)), msgpack_values)
def test_swapping_any_field_for_any_value_gives_a_valid_message_or_protocol_error(
    name: str, value: Any
) -> None:
    body = dict(BODY)
    body[name] = value
    decode_or_protocol_error(msgpack.packb(body))


BODIES: dict[str, dict[str, Any]] = {
    m.kind: msgpack.unpackb(protocol.encode(m)) for m in examples.example_messages()
}


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path to a value inside nested maps (array maps and per-robot maps included)."""
    paths = [prefix] if prefix else []
    if isinstance(value, dict):
        for key, item in value.items():
            paths += _paths(item, (*prefix, key))
    return paths


PATHS = [(kind, path) for kind, body in BODIES.items() for path in _paths(body)]


def _replace(body: Any, path: tuple[Any, ...], value: Any) -> Any:
    if not path:
        return value
    return {**body, path[0]: _replace(body[path[0]], path[1:], value)}


@FUZZ
@given(st.sampled_from(PATHS), msgpack_values)
def test_swapping_anything_nested_in_any_kind_gives_a_valid_message_or_protocol_error(
    where: tuple[str, tuple[Any, ...]], value: Any
) -> None:
    kind, path = where
    decode_or_protocol_error(msgpack.packb(_replace(BODIES[kind], path, value)))


@FUZZ
@given(st.sampled_from(PATHS))
def test_deleting_anything_nested_in_any_kind_is_refused_or_optional(
    where: tuple[str, tuple[Any, ...]],
) -> None:
    kind, path = where
    parent = BODIES[kind]
    for key in path[:-1]:
        parent = parent[key]
    trimmed = {k: v for k, v in parent.items() if k != path[-1]}
    decode_or_protocol_error(msgpack.packb(_replace(BODIES[kind], path[:-1], trimmed)))


@FUZZ
@given(st.sampled_from(ARRAY_FIELDS), st.sampled_from(["dtype", "shape", "data"]), msgpack_values)
def test_swapping_any_array_part_for_any_value_gives_a_valid_message_or_protocol_error(
    field: str, key: str, value: Any
) -> None:
    body = dict(BODY)
    body[field] = {**BODY[field], key: value}
    decode_or_protocol_error(msgpack.packb(body))


@FUZZ
@given(
    st.sampled_from(ARRAY_FIELDS),
    st.lists(st.integers(min_value=-3, max_value=2**33), max_size=5),
    st.sampled_from(sorted(protocol.ALLOWED_DTYPES)),
)
def test_forged_shapes_and_dtypes_are_refused_or_consistent(field: str, shape: list[int], dtype: str) -> None:
    body = dict(BODY)
    body[field] = {**BODY[field], "shape": shape, "dtype": dtype}
    decode_or_protocol_error(msgpack.packb(body))


@FUZZ
@given(
    st.sampled_from(sorted(protocol.MESSAGE_TYPES)),
    st.dictionaries(st.text(max_size=12), msgpack_values, max_size=8),
)
def test_random_bodies_of_every_kind_are_refused(kind: str, fields: dict[str, Any]) -> None:
    body = {**fields, "v": protocol.SCHEMA_VERSION, "kind": kind}
    decode_or_protocol_error(msgpack.packb(body))


@FUZZ
@given(msgpack_values)
def test_any_msgpack_value_is_refused_or_valid(value: Any) -> None:
    decode_or_protocol_error(msgpack.packb(value))


# ---- hand-made bombs and oddities --------------------------------------------------------

BOMBS = {
    "empty": b"",
    "deep-arrays": b"\x91" * 200_000 + b"\xc0",
    "deep-maps": b"\x81\xa1k" * 100_000 + b"\xc0",
    "array32-claims-4G-items": b"\xdd\xff\xff\xff\xff",
    "map32-claims-4G-pairs": b"\xdf\xff\xff\xff\xff",
    "bin32-claims-4GiB": b"\xc6\xff\xff\xff\xff" + b"\0" * 16,
    "str32-claims-4GiB": b"\xdb\xff\xff\xff\xff" + b"a" * 16,
    "many-small-items": b"\xdd\x00\x10\x00\x00" + b"\xc0" * 0x100000,
    "ext-type": msgpack.packb(msgpack.ExtType(5, b"boom")),
    "timestamp": msgpack.packb({"v": 1, "kind": "Ack", "robot": "r", "seq": msgpack.Timestamp(1, 0)}),
    "invalid-utf8": b"\x81\xa1v\xa2\xff\xfe",
    "int-map-key": msgpack.packb({1: 2}),
    "duplicate-key": b"\x84\xa1v\x01\xa4kind\xa3Ack\xa5robot\xa2r1\xa5robot\xa2r2",
    "trailing-data": protocol.encode(examples.example_ack()) + b"\xc0",
    "top-level-array": msgpack.packb([1, 2, 3]),
    "nil": b"\xc0",
    "reserved-byte": b"\xc1",
}


@pytest.mark.parametrize("data", list(BOMBS.values()), ids=list(BOMBS))
def test_bombs_and_malformed_msgpack_are_refused(data: bytes) -> None:
    assert decode_or_protocol_error(data) is None


def test_duplicate_keys_are_refused_rather_than_last_one_wins() -> None:
    with pytest.raises(ProtocolError, match=r"repeats a key"):
        protocol.decode(BOMBS["duplicate-key"])


@pytest.mark.parametrize(
    "data", [None, "text", 42, [1], np.zeros(3)], ids=["none", "str", "int", "list", "ndarray"]
)
def test_non_bytes_input_is_refused(data: object) -> None:
    with pytest.raises(ProtocolError, match=r"^message: expected bytes"):
        protocol.decode(data)  # type: ignore[arg-type]


def test_a_huge_declared_array_is_refused_before_allocation() -> None:
    body = dict(BODY)
    body["keypoints"] = {"dtype": "float64", "shape": [2**31, 2**31, 2**31], "data": b""}
    with pytest.raises(ProtocolError, match=r"^Keyframe\.keypoints: 0 data bytes"):
        protocol.decode(msgpack.packb(body))

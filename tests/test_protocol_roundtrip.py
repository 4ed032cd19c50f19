"""Every message type survives encode -> decode with values and dtypes intact."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import msgpack
import numpy as np
import pytest

import protocol
from protocol import examples
from protocol.messages import KeyframePoses, Message


def assert_same(a: object, b: object, where: str = "msg") -> None:
    """Field-by-field equality: arrays equal with the same dtype, scalars of the same type."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), where
        assert a.dtype.name == b.dtype.name, f"{where}: {a.dtype} != {b.dtype}"
        assert a.shape == b.shape, where
        np.testing.assert_array_equal(a, b, err_msg=where)
    elif isinstance(a, (Message, KeyframePoses)):
        assert type(a) is type(b), where
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, Mapping):
        assert isinstance(b, Mapping) and list(a) == list(b), where
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key}]")
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def _cases() -> list[tuple[str, Message]]:
    cases = [(m.kind, m) for m in examples.example_messages()]
    cases += [
        ("Keyframe-float16", examples.example_keyframe(descriptor_dtype="float16")),
        ("Keyframe-int8", examples.example_keyframe(descriptor_dtype="int8")),
        ("Keyframe-compact", examples.example_keyframe(descriptor_dtype="compact")),
        ("Keyframe-compact-zero-keypoints", examples.example_keyframe(num_keypoints=0, descriptor_dtype="compact")),
        ("Keyframe-no-optionals", examples.example_keyframe(with_normals=False, with_global_key=False)),
        ("Keyframe-zero-keypoints", examples.example_keyframe(num_keypoints=0)),
        ("ScanReply-empty", examples.example_scan_reply(num_points=0)),
        ("MapUpdate-no-robots", examples.example_map_update(robots=())),
        ("MapUpdate-empty-trajectory", examples.example_map_update(poses_per_robot=0)),
    ]
    return cases


CASES = _cases()


@pytest.mark.parametrize("msg", [m for _, m in CASES], ids=[name for name, _ in CASES])
def test_every_message_round_trips_with_values_and_dtypes(msg: Message) -> None:
    data = protocol.encode(msg)
    assert isinstance(data, bytes)
    back = protocol.decode(data)
    assert_same(msg, back)
    # Encoding is deterministic, so a re-encoded message is byte-identical (MCAP dedupe).
    assert protocol.encode(back) == data


@pytest.mark.parametrize("msg", [m for _, m in CASES], ids=[name for name, _ in CASES])
def test_wire_form_is_a_versioned_map_with_kind(msg: Message) -> None:
    body = msgpack.unpackb(protocol.encode(msg))
    # The oldest version that can carry it: only compact keyframes need schema 2.
    assert body["v"] == msg.wire_version == (2 if getattr(msg, "keypoint_quant", None) is not None else 1)
    assert msg.wire_version <= protocol.SCHEMA_VERSION == msg.schema_version
    assert body["kind"] == type(msg).__name__ == msg.kind


def test_arrays_travel_as_dtype_shape_little_endian_bytes() -> None:
    kf = examples.example_keyframe(num_keypoints=4)
    body = msgpack.unpackb(protocol.encode(kf))
    wire = body["keypoints"]
    assert set(wire) == {"dtype", "shape", "data"}
    assert wire["dtype"] == "float32" and wire["shape"] == [4, 3]
    assert wire["data"] == kf.keypoints.astype("<f4").tobytes()


def test_absent_optional_fields_decode_as_none() -> None:
    kf = examples.example_keyframe(with_normals=False, with_global_key=False)
    body = msgpack.unpackb(protocol.encode(kf))
    assert "normals" not in body and "global_key" not in body and "descriptor_scale" not in body
    body["normals"] = None  # an explicit nil means None too
    back = protocol.decode(msgpack.packb(body))
    assert back.normals is None and back.global_key is None and back.descriptor_scale is None


def test_big_endian_and_non_contiguous_arrays_encode_by_value() -> None:
    kf = examples.example_keyframe(num_keypoints=6)
    swapped = dataclasses.replace(
        kf,
        keypoints=kf.keypoints.astype(">f4"),
        odom_pose=np.asfortranarray(kf.odom_pose),
        scores=np.repeat(kf.scores, 2)[::2],  # a strided view
    )
    assert protocol.encode(swapped) == protocol.encode(kf)


def test_decoded_arrays_are_read_only() -> None:
    back = protocol.decode(protocol.encode(examples.example_keyframe()))
    with pytest.raises(ValueError):
        back.keypoints[0, 0] = 1.0


def test_decode_accepts_bytearray_and_memoryview() -> None:
    data = protocol.encode(examples.example_ack(seq=5))
    assert protocol.decode(bytearray(data)).seq == 5
    assert protocol.decode(memoryview(data)).seq == 5


def test_numpy_scalars_are_normalised_to_python_types() -> None:
    ack = protocol.Ack(robot="r1", seq=np.int64(3))
    assert type(ack.seq) is int
    status = protocol.RobotStatus(
        robot="r1", stamp=np.float32(2.5), keyframes_sent=np.uint16(4), outbox_len=0, state="idle"
    )
    assert type(status.stamp) is float and type(status.keyframes_sent) is int


def test_int_on_the_wire_is_accepted_for_a_float_field() -> None:
    # Other languages' packers may write 100.0 as 100.
    body = msgpack.unpackb(protocol.encode(examples.example_robot_status()))
    body["stamp"] = 100
    back = protocol.decode(msgpack.packb(body))
    assert back.stamp == 100.0 and type(back.stamp) is float


def test_int8_descriptors_dequantise_with_their_scale() -> None:
    kf = examples.example_keyframe(descriptor_dtype="int8")
    back = protocol.decode(protocol.encode(kf))
    assert back.descriptors.dtype == np.int8
    np.testing.assert_allclose(
        back.float_descriptors(), kf.descriptors.astype(np.float32) * kf.descriptor_scale
    )


def test_compact_keyframe_dequantises_keypoints_and_scores_and_keeps_codes_opaque() -> None:
    plain = examples.example_keyframe()
    kf = examples.example_keyframe(descriptor_dtype="compact")
    back = protocol.decode(protocol.encode(kf))
    assert back.coded and back.descriptor_codec == "example-pq32x8e"
    step = kf.keypoint_quant[3:]
    assert np.all(np.abs(back.float_keypoints() - plain.keypoints) <= step / 2 + 1e-5)
    assert np.all(np.abs(back.float_scores() - plain.scores) <= kf.score_quant[1] / 2 + 1e-6)
    with pytest.raises(ValueError, match="codes of codec 'example-pq32x8e'"):
        back.float_descriptors()


def test_plain_messages_stay_readable_by_version_1_builds_and_compact_fields_need_version_2() -> None:
    # A fleet upgrades one machine at a time: a build that reads only version 1 must still
    # read plain keyframes and acks from a new one.
    assert msgpack.unpackb(protocol.encode(examples.example_keyframe()))["v"] == 1
    assert msgpack.unpackb(protocol.encode(examples.example_ack()))["v"] == 1
    body = msgpack.unpackb(protocol.encode(examples.example_keyframe(descriptor_dtype="compact")))
    assert body["v"] == 2
    body["v"] = 1
    with pytest.raises(protocol.ProtocolError, match=r"Keyframe\.descriptor_codec: needs schema version 2"):
        protocol.decode(msgpack.packb(body))


def test_map_update_mappings_are_read_only_and_sorted_by_robot() -> None:
    upd = examples.example_map_update(robots=("zeta", "alpha"))
    assert list(upd.map_from_odom) == ["alpha", "zeta"]
    with pytest.raises(TypeError):
        upd.merged["alpha"] = False  # type: ignore[index]


def test_messages_are_frozen() -> None:
    ack = examples.example_ack()
    with pytest.raises(dataclasses.FrozenInstanceError):
        ack.seq = 4  # type: ignore[misc]


def test_repr_summarises_arrays() -> None:
    text = repr(examples.example_keyframe(num_keypoints=500))
    assert "<float32 (500, 3)>" in text and len(text) < 600


@pytest.mark.parametrize("kind", sorted(protocol.MESSAGE_TYPES))
def test_expected_kind_accepts_names_and_classes(kind: str) -> None:
    msg = next(m for m in examples.example_messages() if m.kind == kind)
    data = protocol.encode(msg)
    assert protocol.decode(data, expected_kind=kind).kind == kind
    assert protocol.decode(data, expected_kind=type(msg)).kind == kind
    assert protocol.decode(data, expected_kind=[kind, "Ack"]).kind == kind

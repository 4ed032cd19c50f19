"""Size limits: refused on encode and on decode, checked before expensive work."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import protocol
from protocol import ProtocolError, examples, limits


def test_message_over_max_bytes_is_refused_on_encode() -> None:
    # K = MAX_KEYPOINTS and D = MAX_DESCRIPTOR_DIM are each allowed, but together their
    # float32 descriptors alone are 32 MiB: the message-size backstop refuses the whole.
    k, d = limits.MAX_KEYPOINTS, limits.MAX_DESCRIPTOR_DIM
    kf = examples.example_keyframe(num_keypoints=k, descriptor_dim=1, with_normals=False)
    big = dataclasses.replace(kf, descriptors=np.zeros((k, d), np.float32))
    with pytest.raises(ProtocolError, match=r"^Keyframe: .*MAX_MESSAGE_BYTES=33554432"):
        protocol.encode(big)
    # The same shape as float16 fits (16 MiB) and round trips.
    half = dataclasses.replace(kf, descriptors=np.zeros((k, d), np.float16))
    assert protocol.decode(protocol.encode(half)).descriptors.shape == (k, d)


def test_encoded_size_is_checked_after_packing(monkeypatch: pytest.MonkeyPatch) -> None:
    kf = examples.example_keyframe()
    size = len(protocol.encode(kf))
    monkeypatch.setattr(limits, "MAX_MESSAGE_BYTES", size - 1)
    with pytest.raises(
        ProtocolError, match=rf"^Keyframe: encoded size {size} bytes exceeds MAX_MESSAGE_BYTES={size - 1}"
    ):
        protocol.encode(kf)


def test_payload_over_max_bytes_is_refused_before_unpacking(monkeypatch: pytest.MonkeyPatch) -> None:
    data = protocol.encode(examples.example_keyframe())
    monkeypatch.setattr(limits, "MAX_MESSAGE_BYTES", len(data) - 1)
    with pytest.raises(ProtocolError, match=rf"^message: {len(data)} bytes exceeds MAX_MESSAGE_BYTES"):
        protocol.decode(data)


def test_junk_over_max_bytes_is_refused_by_size_alone() -> None:
    with pytest.raises(ProtocolError, match="exceeds MAX_MESSAGE_BYTES"):
        protocol.decode(b"\xff" * (limits.MAX_MESSAGE_BYTES + 1))


def test_scan_reply_point_limit() -> None:
    n = limits.MAX_SCAN_POINTS
    at_limit = examples.example_scan_reply(num_points=n)
    assert protocol.decode(protocol.encode(at_limit)).num_points == n
    with pytest.raises(
        ProtocolError, match=rf"^ScanReply\.points: {n + 1} points, at most MAX_SCAN_POINTS={n}"
    ):
        dataclasses.replace(at_limit, points=np.zeros((n + 1, 3), np.float32))


def test_trajectory_pose_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(limits, "MAX_TRAJECTORY_POSES", 3)
    with pytest.raises(ProtocolError, match=r"^KeyframePoses\.seqs: 5 poses, at most MAX_TRAJECTORY_POSES=3"):
        examples.example_map_update(poses_per_robot=5)


def test_oversized_fields_are_refused_on_decode_too(monkeypatch: pytest.MonkeyPatch) -> None:
    data = protocol.encode(examples.example_keyframe(num_keypoints=20))
    monkeypatch.setattr(limits, "MAX_KEYPOINTS", 19)
    with pytest.raises(ProtocolError, match=r"^Keyframe\.keypoints: 20 keypoints, at most MAX_KEYPOINTS=19"):
        protocol.decode(data)


def test_limits_are_documented_module_constants() -> None:
    for name in (
        "MAX_MESSAGE_BYTES",
        "MAX_KEYPOINTS",
        "MAX_DESCRIPTOR_DIM",
        "MAX_GLOBAL_KEY_DIM",
        "MAX_SCAN_POINTS",
        "MAX_ROBOTS",
        "MAX_TRAJECTORY_POSES",
        "MAX_ID_LEN",
    ):
        assert isinstance(getattr(limits, name), int)
    assert limits.MAX_MESSAGE_BYTES == 32 * 1024 * 1024
    assert (limits.MAX_KEYPOINTS, limits.MAX_DESCRIPTOR_DIM, limits.MAX_SCAN_POINTS) == (8192, 1024, 500_000)

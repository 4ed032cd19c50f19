"""Each validation rule refuses bad messages with one ProtocolError naming the field.

Rules are checked at three places: constructing a message, encoding one whose arrays were
edited in place, and decoding bytes whose wire form breaks the rule.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import protocol
from protocol import ProtocolError, examples, limits
from protocol.messages import KeyframePoses

KF = examples.example_keyframe(num_keypoints=10, descriptor_dim=8)


def _pose(**changes: Any) -> np.ndarray:
    pose = np.eye(4)
    for (i, j), value in changes.get("set", {}).items():
        pose[i, j] = value
    return pose


def _rejects(make: Callable[[], object], pattern: str) -> None:
    with pytest.raises(ProtocolError) as info:
        make()
    assert re.search(pattern, str(info.value)), f"{pattern!r} not in {str(info.value)!r}"


# ---- Keyframe construction ---------------------------------------------------------------

_bad_rotation = np.eye(4)
_bad_rotation[:3, :3] *= 1.01
_reflection = np.diag([1.0, 1.0, -1.0, 1.0])
_bad_last_row = np.eye(4)
_bad_last_row[3, 2] = 0.1
_nan_pose = np.eye(4)
_nan_pose[0, 3] = np.nan
_asym = np.eye(6)
_asym[0, 3] = 0.5
_not_psd = np.diag([1.0, 1, 1, 1, 1, -0.1])
_non_unit_normals = KF.normals.copy()
_non_unit_normals[4] *= 2
_nan_keypoints = KF.keypoints.copy()
_nan_keypoints[3, 1] = np.nan
_inf_scores = KF.scores.copy()
_inf_scores[2] = np.inf
_nan_f16 = KF.descriptors.astype(np.float16)
_nan_f16[1, 1] = np.nan

KEYFRAME_CASES: list[tuple[str, dict[str, Any], str]] = [
    ("robot-slash", {"robot": "robot/1"}, r"^Keyframe\.robot: invalid id"),
    ("robot-wildcard", {"robot": "*"}, r"^Keyframe\.robot: invalid id"),
    ("robot-empty", {"robot": ""}, r"^Keyframe\.robot: invalid id"),
    ("robot-too-long", {"robot": "r" * 65}, r"^Keyframe\.robot: invalid id"),
    ("robot-reserved", {"robot": "map"}, r"^Keyframe\.robot: 'map' is reserved"),
    ("robot-not-str", {"robot": 7}, r"^Keyframe\.robot: expected a str"),
    ("seq-negative", {"seq": -1}, r"^Keyframe\.seq: -1 is out of range"),
    ("seq-bool", {"seq": True}, r"^Keyframe\.seq: expected an int, got bool"),
    ("seq-float", {"seq": 1.0}, r"^Keyframe\.seq: expected an int, got float"),
    ("seq-too-big", {"seq": 2**63}, r"^Keyframe\.seq: .* out of range"),
    ("stamp-nan", {"stamp": float("nan")}, r"^Keyframe\.stamp: must be finite"),
    ("stamp-negative", {"stamp": -1.0}, r"^Keyframe\.stamp: must be >= 0"),
    ("stamp-str", {"stamp": "now"}, r"^Keyframe\.stamp: expected a float, got str"),
    ("frame-index-negative", {"frame_index": -3}, r"^Keyframe\.frame_index: -3 is out of range"),
    (
        "pose-shape",
        {"odom_pose": np.eye(4)[:3]},
        r"^Keyframe\.odom_pose: expected shape \(4, 4\), got \(3, 4\)",
    ),
    (
        "pose-dtype",
        {"odom_pose": np.eye(4, dtype=np.float32)},
        r"^Keyframe\.odom_pose: expected dtype float64, got float32",
    ),
    (
        "pose-list",
        {"odom_pose": np.eye(4).tolist()},
        r"^Keyframe\.odom_pose: expected a numpy array, got list",
    ),
    (
        "pose-not-orthonormal",
        {"odom_pose": _bad_rotation},
        r"^Keyframe\.odom_pose: rotation is not orthonormal",
    ),
    ("pose-reflection", {"odom_pose": _reflection}, r"^Keyframe\.odom_pose: rotation has det -1"),
    ("pose-last-row", {"odom_pose": _bad_last_row}, r"^Keyframe\.odom_pose: last row must be \[0, 0, 0, 1\]"),
    ("pose-nan", {"odom_pose": _nan_pose}, r"^Keyframe\.odom_pose: non-finite value nan at index \(0, 3\)"),
    ("cov-shape", {"odom_cov": np.eye(3)}, r"^Keyframe\.odom_cov: expected shape \(6, 6\), got \(3, 3\)"),
    ("cov-asymmetric", {"odom_cov": _asym}, r"^Keyframe\.odom_cov: not symmetric .* at \(0, 3\)"),
    ("cov-not-psd", {"odom_cov": _not_psd}, r"^Keyframe\.odom_cov: not positive semi-definite"),
    (
        "keypoints-shape",
        {"keypoints": np.zeros((10, 2), np.float32)},
        r"^Keyframe\.keypoints: expected shape \(K, 3\), got \(10, 2\)$",
    ),
    (
        "keypoints-dtype",
        {"keypoints": KF.keypoints.astype(np.float64)},
        r"^Keyframe\.keypoints: expected dtype float32 or int16, got float64",
    ),
    (
        "keypoints-nan",
        {"keypoints": _nan_keypoints},
        r"^Keyframe\.keypoints: non-finite value nan at index \(3, 1\)",
    ),
    (
        "descriptors-rows",
        {"descriptors": KF.descriptors[:9]},
        r"^Keyframe\.descriptors: has 9 rows but keypoints has K=10",
    ),
    (
        "descriptors-zero-dim",
        {"descriptors": np.zeros((10, 0), np.float32)},
        r"^Keyframe\.descriptors: dimension D=0",
    ),
    (
        "descriptors-too-wide",
        {"descriptors": np.zeros((10, 1025), np.float32)},
        r"^Keyframe\.descriptors: dimension D=1025 .*MAX_DESCRIPTOR_DIM=1024",
    ),
    (
        "descriptors-float64",
        {"descriptors": KF.descriptors.astype(np.float64)},
        r"^Keyframe\.descriptors: expected dtype float32 or float16 or int8 or uint8, got float64",
    ),
    (
        "codes-without-codec",
        {"descriptors": KF.descriptors.astype(np.uint8)},
        r"^Keyframe\.descriptor_codec: required for uint8 descriptors",
    ),
    (
        "codec-with-values",
        {"descriptor_codec": "pq32x8"},
        r"^Keyframe\.descriptor_codec: must be None for float32",
    ),
    (
        "codec-bad-token",
        {"descriptors": KF.descriptors.astype(np.uint8), "descriptor_codec": "pq 32/8"},
        r"^Keyframe\.descriptor_codec: .* has characters outside",
    ),
    (
        "int16-keypoints-without-quant",
        {"keypoints": KF.keypoints.astype(np.int16)},
        r"^Keyframe\.keypoint_quant: required for int16 keypoints",
    ),
    (
        "keypoint-quant-zero-step",
        {"keypoints": KF.keypoints.astype(np.int16), "keypoint_quant": np.zeros(6, np.float32)},
        r"^Keyframe\.keypoint_quant: steps must be > 0",
    ),
    (
        "keypoint-quant-with-floats",
        {"keypoint_quant": np.ones(6, np.float32)},
        r"^Keyframe\.keypoint_quant: must be None unless",
    ),
    (
        "keypoint-quant-overflows",
        {"keypoints": KF.keypoints.astype(np.int16),
         "keypoint_quant": np.array([0, 0, 0, 1e36, 1, 1], np.float32)},
        r"^Keyframe\.keypoint_quant: offset \+ code range x step overflows float32",
    ),
    (
        "uint8-scores-without-quant",
        {"scores": KF.scores.astype(np.uint8)},
        r"^Keyframe\.score_quant: required for uint8 scores",
    ),
    (
        "score-quant-shape",
        {"scores": KF.scores.astype(np.uint8), "score_quant": np.ones(3, np.float32)},
        r"^Keyframe\.score_quant: expected shape \(2,\)",
    ),
    (
        "descriptors-f16-nan",
        {"descriptors": _nan_f16},
        r"^Keyframe\.descriptors: non-finite value nan at index \(1, 1\)",
    ),
    (
        "int8-without-scale",
        {"descriptors": KF.descriptors.astype(np.int8)},
        r"^Keyframe\.descriptor_scale: required for int8",
    ),
    (
        "int8-zero-scale",
        {"descriptors": KF.descriptors.astype(np.int8), "descriptor_scale": 0.0},
        r"^Keyframe\.descriptor_scale: must be > 0",
    ),
    ("float-with-scale", {"descriptor_scale": 0.5}, r"^Keyframe\.descriptor_scale: must be None for float32"),
    ("scores-length", {"scores": KF.scores[:3]}, r"^Keyframe\.scores: has 3 rows but keypoints has K=10"),
    ("scores-2d", {"scores": KF.scores[:, None]}, r"^Keyframe\.scores: expected shape \(K,\), got \(10, 1\)"),
    ("scores-inf", {"scores": _inf_scores}, r"^Keyframe\.scores: non-finite value inf at index \(2,\)"),
    ("normals-rows", {"normals": KF.normals[:2]}, r"^Keyframe\.normals: has 2 rows but keypoints has K=10"),
    (
        "normals-not-unit",
        {"normals": _non_unit_normals},
        r"^Keyframe\.normals\[4\]: must have unit length, got norm 2",
    ),
    (
        "global-key-2d",
        {"global_key": np.zeros((2, 4), np.float32)},
        r"^Keyframe\.global_key: expected shape \(G,\), got \(2, 4\)",
    ),
    ("global-key-empty", {"global_key": np.zeros(0, np.float32)}, r"^Keyframe\.global_key: length G=0"),
    (
        "global-key-too-long",
        {"global_key": np.zeros(4097, np.float32)},
        r"^Keyframe\.global_key: length G=4097 .*MAX_GLOBAL_KEY_DIM=4096",
    ),
    ("global-key-nan", {"global_key": np.full(4, np.nan, np.float32)}, r"^Keyframe\.global_key: non-finite"),
]


@pytest.mark.parametrize(
    ("changes", "pattern"), [c[1:] for c in KEYFRAME_CASES], ids=[c[0] for c in KEYFRAME_CASES]
)
def test_keyframe_rule_is_enforced_with_field_name(changes: dict[str, Any], pattern: str) -> None:
    _rejects(lambda: dataclasses.replace(KF, **changes), pattern)


def test_too_many_keypoints_is_refused() -> None:
    k = limits.MAX_KEYPOINTS + 1
    _rejects(
        lambda: examples.example_keyframe(num_keypoints=k, descriptor_dim=1, with_normals=False),
        rf"^Keyframe\.keypoints: {k} keypoints, at most MAX_KEYPOINTS={limits.MAX_KEYPOINTS}",
    )
    examples.example_keyframe(
        num_keypoints=limits.MAX_KEYPOINTS, descriptor_dim=1
    )  # the limit itself is fine


def test_small_numerical_noise_in_poses_and_covariances_is_accepted() -> None:
    pose = KF.odom_pose.copy()
    pose[:3, :3] += 1e-7
    cov = KF.odom_cov.copy()
    cov[0, 1] += 1e-12
    dataclasses.replace(KF, odom_pose=pose, odom_cov=cov)
    dataclasses.replace(KF, odom_cov=np.zeros((6, 6)))  # semi-definite is enough


_huge_rotation = np.eye(4)
_huge_rotation[:3, :3] = [[1e200, -1e200, 0], [1e200, 1e200, 0], [0, 0, 1]]
_huge_cov = np.diag([1e300, 1e300, 1e300, 1e300, 1e300, -1e300])


@pytest.mark.filterwarnings("error")
def test_huge_finite_entries_cannot_slip_through_as_nan() -> None:
    # inf - inf = nan inside the checks must count as a failure, and warn nothing.
    _rejects(
        lambda: dataclasses.replace(KF, odom_pose=_huge_rotation),
        r"^Keyframe\.odom_pose: rotation is not orthonormal",
    )
    _rejects(
        lambda: dataclasses.replace(KF, odom_cov=_huge_cov),
        r"^Keyframe\.odom_cov: not positive semi-definite",
    )
    dataclasses.replace(KF, odom_cov=np.eye(6) * 1e300)  # huge but valid


finite_floats = st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from(
    [0.0, 1.0, -1.0, 1e-300, 1e300]
)


@settings(max_examples=150, deadline=None)
@given(arrays(np.float64, (4, 4), elements=finite_floats))
def test_any_accepted_pose_is_rigid(pose: np.ndarray) -> None:
    pose = pose.copy()
    pose[3] = (0, 0, 0, 1)
    try:
        protocol.validation.check_transform(pose, "pose")
    except ProtocolError:
        return
    r = pose[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0


@settings(max_examples=150, deadline=None)
@given(arrays(np.float64, (6, 6), elements=finite_floats))
def test_any_accepted_covariance_is_symmetric_psd(matrix: np.ndarray) -> None:
    with np.errstate(all="ignore"):
        gram = matrix @ matrix.T  # PSD unless it overflowed
    for candidate in (matrix, gram if np.isfinite(gram).all() else matrix):
        try:
            protocol.validation.check_covariance(candidate, "cov")
        except ProtocolError:
            continue
        scale = np.abs(candidate).max()
        unit = candidate / scale if scale else candidate
        assert np.allclose(unit, unit.T, atol=1e-6)
        assert np.linalg.eigvalsh(unit).min() >= -1e-5


# ---- the other messages ------------------------------------------------------------------

LOOP = examples.example_accepted_loop()
UPDATE = examples.example_map_update()
TRAJ = UPDATE.keyframe_poses["robot1"]
_traj_bad_pose = TRAJ.poses.copy()
_traj_bad_pose[2, :3, :3] *= 2

OTHER_CASES: list[tuple[str, Callable[[], object], str]] = [
    (
        "scan-request-robot",
        lambda: protocol.ScanRequest(robot="a b", seq=1),
        r"^ScanRequest\.robot: invalid id",
    ),
    ("scan-request-seq", lambda: protocol.ScanRequest(robot="r", seq=-2), r"^ScanRequest\.seq"),
    (
        "scan-reply-voxel-zero",
        lambda: dataclasses.replace(examples.example_scan_reply(), voxel_size=0.0),
        r"^ScanReply\.voxel_size: must be > 0",
    ),
    (
        "scan-reply-voxel-nan",
        lambda: dataclasses.replace(examples.example_scan_reply(), voxel_size=float("nan")),
        r"^ScanReply\.voxel_size: must be finite",
    ),
    (
        "scan-reply-points-shape",
        lambda: dataclasses.replace(examples.example_scan_reply(), points=np.zeros((5, 4), np.float32)),
        r"^ScanReply\.points: expected shape \(N, 3\), got \(5, 4\)",
    ),
    (
        "scan-reply-points-nan",
        lambda: dataclasses.replace(
            examples.example_scan_reply(), points=np.full((2, 3), np.nan, np.float32)
        ),
        r"^ScanReply\.points: non-finite",
    ),
    (
        "loop-inlier-ratio",
        lambda: dataclasses.replace(LOOP, inlier_ratio=1.5),
        r"^AcceptedLoop\.inlier_ratio: must be <= 1",
    ),
    (
        "loop-gicp-error",
        lambda: dataclasses.replace(LOOP, gicp_error=-0.1),
        r"^AcceptedLoop\.gicp_error: must be >= 0",
    ),
    (
        "loop-same-keyframe",
        lambda: dataclasses.replace(LOOP, robot_b="robot1", seq_b=40),
        r"^AcceptedLoop: a loop must join two different keyframes",
    ),
    ("loop-T", lambda: dataclasses.replace(LOOP, T=_reflection), r"^AcceptedLoop\.T: rotation has det -1"),
    (
        "loop-information",
        lambda: dataclasses.replace(LOOP, information=_not_psd),
        r"^AcceptedLoop\.information: not positive semi-definite",
    ),
    (
        "loop-robot-b",
        lambda: dataclasses.replace(LOOP, robot_b="map"),
        r"^AcceptedLoop\.robot_b: 'map' is reserved",
    ),
    (
        "status-state-space",
        lambda: dataclasses.replace(examples.example_robot_status(), state="not ok"),
        r"^RobotStatus\.state: .* characters outside",
    ),
    (
        "status-state-empty",
        lambda: dataclasses.replace(examples.example_robot_status(), state=""),
        r"^RobotStatus\.state: length 0",
    ),
    (
        "status-outbox",
        lambda: dataclasses.replace(examples.example_robot_status(), outbox_len=-1),
        r"^RobotStatus\.outbox_len",
    ),
    (
        "status-sent",
        lambda: dataclasses.replace(examples.example_robot_status(), keyframes_sent=1.5),
        r"^RobotStatus\.keyframes_sent: expected an int",
    ),
    ("ack-seq", lambda: protocol.Ack(robot="r1", seq=None), r"^Ack\.seq: expected an int, got NoneType"),
    (
        "update-stamp",
        lambda: dataclasses.replace(UPDATE, stamp=float("inf")),
        r"^MapUpdate\.stamp: must be finite",
    ),
    (
        "update-not-mapping",
        lambda: dataclasses.replace(UPDATE, map_from_odom=[np.eye(4)]),
        r"^MapUpdate\.map_from_odom: expected a mapping",
    ),
    (
        "update-bad-robot-key",
        lambda: dataclasses.replace(UPDATE, merged={"robot1": True, "ro/bot2": False}),
        r"^MapUpdate\.merged key: invalid id",
    ),
    (
        "update-merged-robots",
        lambda: dataclasses.replace(UPDATE, merged={"robot1": True}),
        r"^MapUpdate\.merged: robots must equal map_from_odom's \(missing \['robot2'\]",
    ),
    (
        "update-merged-not-bool",
        lambda: dataclasses.replace(UPDATE, merged={"robot1": 1, "robot2": 0}),
        r"^MapUpdate\.merged\[robot1\]: expected a bool, got int",
    ),
    (
        "update-unknown-poses-robot",
        lambda: dataclasses.replace(UPDATE, keyframe_poses={**UPDATE.keyframe_poses, "robot9": TRAJ}),
        r"^MapUpdate\.keyframe_poses: robots \['robot9'\] are not in map_from_odom",
    ),
    (
        "update-map-from-odom-pose",
        lambda: dataclasses.replace(UPDATE, map_from_odom={"robot1": _bad_last_row, "robot2": np.eye(4)}),
        r"^MapUpdate\.map_from_odom\[robot1\]: last row",
    ),
    (
        "update-poses-value-type",
        lambda: dataclasses.replace(UPDATE, keyframe_poses={"robot1": (TRAJ.seqs, TRAJ.poses)}),
        r"^MapUpdate\.keyframe_poses\[robot1\]: expected KeyframePoses, got tuple",
    ),
    (
        "update-too-many-robots",
        lambda: examples.example_map_update(
            robots=tuple(f"r{i}" for i in range(limits.MAX_ROBOTS + 1)), poses_per_robot=0
        ),
        r"^MapUpdate\.map_from_odom: 257 robots, at most MAX_ROBOTS=256",
    ),
    (
        "poses-seqs-order",
        lambda: KeyframePoses(seqs=np.array([0, 5, 5, 6, 7]), poses=TRAJ.poses),
        r"^KeyframePoses\.seqs\[2\]: seqs must be strictly increasing, got 5 then 5",
    ),
    (
        "poses-seqs-negative",
        lambda: KeyframePoses(seqs=np.array([-1, 0, 1, 2, 3]), poses=TRAJ.poses),
        r"^KeyframePoses\.seqs: seqs must be >= 0",
    ),
    (
        "poses-seqs-dtype",
        lambda: KeyframePoses(seqs=TRAJ.seqs.astype(np.int32), poses=TRAJ.poses),
        r"^KeyframePoses\.seqs: expected dtype int64, got int32",
    ),
    (
        "poses-count",
        lambda: KeyframePoses(seqs=TRAJ.seqs[:4], poses=TRAJ.poses),
        r"^KeyframePoses\.poses: has 5 poses but seqs has M=4",
    ),
    (
        "poses-rotation-index",
        lambda: KeyframePoses(seqs=TRAJ.seqs, poses=_traj_bad_pose),
        r"^KeyframePoses\.poses\[2\]: rotation is not orthonormal",
    ),
]


@pytest.mark.parametrize(("make", "pattern"), [c[1:] for c in OTHER_CASES], ids=[c[0] for c in OTHER_CASES])
def test_message_rule_is_enforced_with_field_name(make: Callable[[], object], pattern: str) -> None:
    _rejects(make, pattern)


def test_nested_pose_errors_name_the_robot_inside_map_update() -> None:
    bad = KeyframePoses._unchecked(TRAJ.seqs, _traj_bad_pose)
    _rejects(
        lambda: dataclasses.replace(UPDATE, keyframe_poses={"robot1": bad}),
        r"^MapUpdate\.keyframe_poses\[robot1\]\.poses\[2\]: rotation is not orthonormal",
    )


def test_map_update_may_carry_poses_for_only_some_robots() -> None:
    upd = dataclasses.replace(UPDATE, keyframe_poses={"robot2": UPDATE.keyframe_poses["robot2"]})
    assert list(protocol.decode(protocol.encode(upd)).keyframe_poses) == ["robot2"]


def test_intra_robot_loops_are_allowed() -> None:
    dataclasses.replace(LOOP, robot_b="robot1", seq_b=3)


# ---- encode re-validates -----------------------------------------------------------------


def test_encode_revalidates_arrays_edited_after_construction() -> None:
    kf = examples.example_keyframe()
    kf.keypoints[5, 2] = np.inf
    _rejects(lambda: protocol.encode(kf), r"^Keyframe\.keypoints: non-finite value inf at index \(5, 2\)")
    upd = examples.example_map_update()
    upd.keyframe_poses["robot2"].poses[1, 3, 0] = 1.0
    _rejects(lambda: protocol.encode(upd), r"^MapUpdate\.keyframe_poses\[robot2\]\.poses\[1\]: last row")


@pytest.mark.parametrize(
    "thing", [None, 3, {"kind": "Ack"}, TRAJ], ids=["none", "int", "dict", "KeyframePoses"]
)
def test_encode_refuses_non_messages(thing: object) -> None:
    _rejects(lambda: protocol.encode(thing), r"^message: cannot encode .*not a protocol message")  # type: ignore[arg-type]


# ---- decode validates the same rules, plus the envelope ----------------------------------


def _wire(msg: protocol.Message) -> dict[str, Any]:
    return msgpack.unpackb(protocol.encode(msg))


def _decode(body: object, **kwargs: Any) -> protocol.Message:
    return protocol.decode(msgpack.packb(body, use_bin_type=True), **kwargs)


def _with(msg: protocol.Message, **changes: Any) -> dict[str, Any]:
    body = _wire(msg)
    for name, value in changes.items():
        if value is _DELETE:
            del body[name]
        else:
            body[name] = value
    return body


_DELETE = object()


def _array(dtype: str, shape: list[int], data: bytes | None = None) -> dict[str, Any]:
    n = int(np.prod(shape)) * (np.dtype(dtype).itemsize if dtype in protocol.ALLOWED_DTYPES else 4)
    return {"dtype": dtype, "shape": shape, "data": b"\0" * n if data is None else data}


DECODE_CASES: list[tuple[str, Callable[[], dict[str, Any]], str]] = [
    (
        "version-newer",
        lambda: _with(KF, v=3),
        r"^message: unsupported schema version 3 \(this build reads \[1, 2\]\)",
    ),
    ("version-str", lambda: _with(KF, v="1"), r"^message: unsupported schema version '1'"),
    ("version-missing", lambda: _with(KF, v=_DELETE), r"^message: missing schema version field 'v'"),
    ("kind-unknown", lambda: _with(KF, kind="Keyframez"), r"^message: unknown kind 'Keyframez'"),
    ("kind-missing", lambda: _with(KF, kind=_DELETE), r"^message: unknown kind None"),
    ("field-unknown", lambda: _with(KF, colour="red"), r"^Keyframe: unexpected field\(s\) 'colour'"),
    ("field-missing", lambda: _with(KF, seq=_DELETE), r"^Keyframe\.seq: missing$"),
    (
        "required-nil",
        lambda: _with(KF, keypoints=None),
        r"^Keyframe\.keypoints: expected an array map, got NoneType",
    ),
    ("int-as-float", lambda: _with(KF, seq=3.0), r"^Keyframe\.seq: expected an int, got float"),
    (
        "int-as-bool",
        lambda: _with(KF, frame_index=True),
        r"^Keyframe\.frame_index: expected an int, got bool",
    ),
    ("float-as-str", lambda: _with(KF, stamp="12"), r"^Keyframe\.stamp: expected a float, got str"),
    ("str-as-bytes", lambda: _with(KF, robot=b"robot1"), r"^Keyframe\.robot: expected a str, got bytes"),
    (
        "array-as-list",
        lambda: _with(KF, scores=[1.0, 2.0]),
        r"^Keyframe\.scores: expected an array map, got list",
    ),
    (
        "array-dtype-bool",
        lambda: _with(KF, scores=_array("bool", [10])),
        r"^Keyframe\.scores: dtype 'bool' is not allowed",
    ),
    (
        "array-dtype-endian",
        lambda: _with(KF, scores=_array(">f4", [10])),
        r"^Keyframe\.scores: dtype '>f4' is not allowed",
    ),
    (
        "array-dtype-object",
        lambda: _with(KF, scores=_array("object", [10])),
        r"^Keyframe\.scores: dtype 'object' is not allowed",
    ),
    (
        "array-dtype-uint64",
        lambda: _with(KF, scores=_array("uint64", [10])),
        r"^Keyframe\.scores: dtype 'uint64' is not allowed",
    ),
    (
        "array-extra-key",
        lambda: _with(KF, scores={**_array("float32", [10]), "order": "F"}),
        r"^Keyframe\.scores: array map must have exactly the keys",
    ),
    (
        "array-short-data",
        lambda: _with(KF, scores=_array("float32", [10], b"\0" * 39)),
        r"^Keyframe\.scores: 39 data bytes, but shape \(10,\) of float32 needs 40",
    ),
    (
        "array-huge-shape",
        lambda: _with(KF, scores=_array("float32", [2**40], b"")),
        r"^Keyframe\.scores: 0 data bytes, but shape",
    ),
    (
        "array-negative-shape",
        lambda: _with(KF, scores=_array("float32", [-1], b"")),
        r"^Keyframe\.scores: shape entries must be non-negative ints",
    ),
    (
        "array-deep-shape",
        lambda: _with(KF, scores=_array("float32", [1] * 5)),
        r"^Keyframe\.scores: shape must be a list of at most 4 ints",
    ),
    (
        "array-data-str",
        lambda: _with(KF, scores={**_array("float32", [0]), "data": ""}),
        r"^Keyframe\.scores: data must be msgpack bin, got str",
    ),
    (
        "array-wrong-shape",
        lambda: _with(KF, keypoints=_array("float32", [10, 2])),
        r"^Keyframe\.keypoints: expected shape \(K, 3\), got \(10, 2\)$",
    ),
    (
        "array-nan-data",
        lambda: _with(KF, scores=_array("float32", [10], np.full(10, np.nan, "<f4").tobytes())),
        r"^Keyframe\.scores: non-finite value nan",
    ),
    ("robot-key-not-str", lambda: _with(UPDATE, merged={1: True}), r"^message: not valid msgpack"),
    (
        "robot-map-not-map",
        lambda: _with(UPDATE, merged=[True]),
        r"^MapUpdate\.merged: expected a map robot -> value, got list",
    ),
    (
        "robot-map-bool",
        lambda: _with(UPDATE, merged={"robot1": 1, "robot2": True}),
        r"^MapUpdate\.merged\[robot1\]: expected a bool, got int",
    ),
    (
        "trajectory-keys",
        lambda: _with(UPDATE, keyframe_poses={"robot1": {"seqs": 1}}),
        r"^MapUpdate\.keyframe_poses\[robot1\]: expected a map with exactly the keys seqs, poses",
    ),
    (
        "trajectory-rule",
        lambda: _with(
            UPDATE,
            keyframe_poses={"robot1": {"seqs": _array("int64", [2]), "poses": _array("float64", [2, 4, 4])}},
        ),
        r"^MapUpdate\.keyframe_poses\[robot1\]\.seqs\[1\]: seqs must be strictly increasing",
    ),
]


@pytest.mark.parametrize(("make", "pattern"), [c[1:] for c in DECODE_CASES], ids=[c[0] for c in DECODE_CASES])
def test_decode_refuses_a_broken_wire_form_naming_the_field(
    make: Callable[[], dict[str, Any]], pattern: str
) -> None:
    _rejects(lambda: _decode(make()), pattern)


def test_decode_refuses_an_unexpected_kind_before_reading_fields() -> None:
    body = _with(KF, keypoints="not even an array")
    _rejects(lambda: _decode(body, expected_kind="Ack"), r"^message: expected Ack, got Keyframe$")
    _rejects(
        lambda: _decode(body, expected_kind=("Ack", protocol.ScanReply)),
        r"^message: expected Ack or ScanReply, got Keyframe$",
    )


def test_a_bad_expected_kind_argument_is_a_programming_error() -> None:
    data = protocol.encode(examples.example_ack())
    with pytest.raises(ValueError, match="not a message kind") as info:
        protocol.decode(data, expected_kind="Akc")
    assert not isinstance(info.value, ProtocolError)
    with pytest.raises(TypeError):
        protocol.decode(data, expected_kind=[3])  # type: ignore[list-item]


def test_protocol_error_is_a_value_error() -> None:
    assert issubclass(ProtocolError, ValueError)

"""Small valid messages with deterministic random content, for tests and docs.

Any suite (ours, the agent's, the server's) can start from ``example_keyframe()`` and
``dataclasses.replace`` the field it cares about, instead of hand-building a valid pose,
covariance and keypoint set each time.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import NDArray

from .messages import (
    AcceptedLoop,
    Ack,
    Keyframe,
    KeyframePoses,
    LocalizeRequest,
    MapUpdate,
    Message,
    RobotStatus,
    ScanReply,
    ScanRequest,
)

__all__ = [
    "random_pose",
    "random_covariance",
    "example_keyframe",
    "example_scan_request",
    "example_scan_reply",
    "example_map_update",
    "example_accepted_loop",
    "example_robot_status",
    "example_ack",
    "example_localize_request",
    "example_messages",
]


def random_pose(rng: np.random.Generator, translation_scale: float = 10.0) -> NDArray[np.float64]:
    """A random rigid 4x4 float64 transform (rotation from a uniform unit quaternion)."""
    w, x, y, z = rng.normal(size=4)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    pose = np.eye(4)
    pose[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    pose[:3, 3] = rng.uniform(-translation_scale, translation_scale, size=3)
    return pose


def random_covariance(rng: np.random.Generator, scale: float = 1e-2) -> NDArray[np.float64]:
    """A random symmetric positive-definite 6x6 float64 matrix."""
    a = rng.normal(size=(6, 6)) * np.sqrt(scale)
    cov: NDArray[np.float64] = a @ a.T + scale * 1e-3 * np.eye(6)
    return cov


def example_keyframe(
    robot: str = "robot1",
    seq: int = 0,
    *,
    num_keypoints: int = 32,
    descriptor_dim: int = 32,
    descriptor_dtype: str = "float32",
    with_normals: bool = True,
    with_global_key: bool = True,
    seed: int = 0,
) -> Keyframe:
    """A valid Keyframe; descriptor_dtype is one of float32, float16, int8, or "compact" (the
    schema-2 form: int16 keypoints, uint8 scores, 33-byte uint8 codes of a made-up codec)."""
    if descriptor_dtype == "compact":
        return _compact(example_keyframe(robot, seq, num_keypoints=num_keypoints, descriptor_dim=descriptor_dim,
                                         with_normals=False, with_global_key=with_global_key, seed=seed), seed)
    rng = np.random.default_rng(seed)
    k = num_keypoints
    descriptors = rng.normal(size=(k, descriptor_dim)).astype(np.float32)
    descriptors /= np.maximum(np.linalg.norm(descriptors, axis=1, keepdims=True), 1e-6)
    scale = None
    if descriptor_dtype == "int8":
        scale = 1.0 / 127.0
        descriptors = np.clip(np.round(descriptors / scale), -127, 127).astype(np.int8)
    else:
        descriptors = descriptors.astype(descriptor_dtype)
    normals = rng.normal(size=(k, 3))
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
    normals[np.linalg.norm(normals, axis=1) < 0.5] = (0.0, 0.0, 1.0)
    return Keyframe(
        robot=robot,
        seq=seq,
        stamp=100.0 + 0.1 * seq,
        frame_index=10 * seq,
        odom_pose=random_pose(rng),
        odom_cov=random_covariance(rng),
        keypoints=rng.uniform(-50, 50, size=(k, 3)).astype(np.float32),
        descriptors=descriptors,
        scores=rng.uniform(0, 1, size=k).astype(np.float32),
        normals=normals.astype(np.float32) if with_normals else None,
        global_key=rng.normal(size=256).astype(np.float32) if with_global_key else None,
        descriptor_scale=scale,
    )


def _compact(kf: Keyframe, seed: int) -> Keyframe:
    """kf with its keypoints and scores integer-coded and random 33-byte descriptor codes."""
    kp, sc = kf.keypoints, kf.scores
    lo, hi = (kp.min(0), kp.max(0)) if len(kp) else (np.zeros(3, np.float32), np.zeros(3, np.float32))
    offset = ((lo + hi) / 2).astype(np.float32)
    step = np.maximum((hi - lo) / 2 / 32767, 1e-9).astype(np.float32)   # the floors of pinnet's codec
    s_lo = float(sc.min()) if len(sc) else 0.0
    s_step = max((float(sc.max()) - s_lo) / 255, 1e-12) if len(sc) else 1e-12
    codes = np.random.default_rng(seed + 1).integers(0, 256, size=(len(kp), 33)).astype(np.uint8)
    return dataclasses.replace(
        kf,
        keypoints=np.rint((kp - offset) / step).astype(np.int16),
        keypoint_quant=np.r_[offset, step].astype(np.float32),
        scores=np.rint((sc - s_lo) / s_step).astype(np.uint8),
        score_quant=np.array([s_lo, s_step], np.float32),
        descriptors=codes,
        descriptor_codec="example-pq32x8e",
    )


def example_scan_request(robot: str = "robot1", seq: int = 0) -> ScanRequest:
    return ScanRequest(robot=robot, seq=seq)


def example_scan_reply(
    robot: str = "robot1", seq: int = 0, *, num_points: int = 1000, seed: int = 0
) -> ScanReply:
    rng = np.random.default_rng(seed)
    points = rng.uniform(-50, 50, size=(num_points, 3)).astype(np.float32)
    return ScanReply(robot=robot, seq=seq, points=points, voxel_size=0.3)


def example_map_update(
    robots: tuple[str, ...] = ("robot1", "robot2"), *, poses_per_robot: int = 5, seed: int = 0
) -> MapUpdate:
    rng = np.random.default_rng(seed)
    return MapUpdate(
        stamp=123.5,
        map_from_odom={r: random_pose(rng) for r in robots},
        keyframe_poses={
            r: KeyframePoses(
                seqs=np.arange(0, 2 * poses_per_robot, 2, dtype=np.int64),
                poses=np.stack([random_pose(rng) for _ in range(poses_per_robot)])
                if poses_per_robot
                else np.zeros((0, 4, 4)),
            )
            for r in robots
        },
        merged={r: i == 0 for i, r in enumerate(robots)},
    )


def example_accepted_loop(seed: int = 0) -> AcceptedLoop:
    rng = np.random.default_rng(seed)
    return AcceptedLoop(
        robot_a="robot1",
        seq_a=40,
        robot_b="robot2",
        seq_b=7,
        T=random_pose(rng),
        inlier_ratio=0.62,
        gicp_error=0.05,
        information=np.linalg.inv(random_covariance(rng, scale=1e-3)).astype(np.float64),
    )


def example_robot_status(robot: str = "robot1") -> RobotStatus:
    return RobotStatus(robot=robot, stamp=55.25, keyframes_sent=12, outbox_len=2, state="running")


def example_ack(robot: str = "robot1", seq: int = 0) -> Ack:
    return Ack(robot=robot, seq=seq)


def example_localize_request(*, num_points: int = 1000, seed: int = 0) -> LocalizeRequest:
    rng = np.random.default_rng(seed)
    return LocalizeRequest(points=rng.uniform(-50, 50, size=(num_points, 3)).astype(np.float32), voxel_size=0.4)


def example_messages() -> list[Message]:
    """One valid message of every kind."""
    return [
        example_keyframe(),
        example_scan_request(),
        example_scan_reply(),
        example_map_update(),
        example_accepted_loop(),
        example_robot_status(),
        example_ack(),
        example_localize_request(),
    ]

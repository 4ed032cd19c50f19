"""Odometry: odom-from-lidar per scan, from KISS-ICP (as a library) or a given pose file,
and the covariance model of the relative motion between keyframes.

KISS-ICP (APIS.md §3): deskew off (scans carry no per-point times), its voxel size set
explicitly (1.0 m by default, about 50 ms per 115k-point HDL-64 scan; 0.5 m is more precise
and ~3x slower). The odometry frame is the first scan's lidar frame, or, when an agent
resumes after a restart, the frame of the run it continues (`anchor`, see agent.py).

A pose file (`--odometry POSES`) is a robot's own SLAM/odometry output in the KITTI format
(camera frame); it is moved into the lidar frame with the source's calib Tr exactly as
pinnet.datasets does for poses.txt: inv(Tr) @ P @ Tr. Line i is frame i of the source.

Covariance model (diagonal, gtsam order [rotation, translation], as standard deviations
summed from a floor and terms proportional to the motion since the last keyframe):

    sigma_rot   = rot_floor   + rot_per_m * distance + rot_per_rad * angle       (rad)
    sigma_trans = trans_floor + trans_per_m * distance + trans_per_rad * angle   (m)

The defaults (2 % of distance, 0.06 deg per metre, 2 % of the rotation, floors of 2 cm and
0.1 deg) are a deliberately loose description of LiDAR odometry: KISS-ICP drifts about
0.5 % on KITTI and up to several per cent in the wobbling simulator, and an overconfident
odometry factor would fight true loop closures.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CovarianceModel", "KissOdometry", "Odometry", "OdometryConfig", "OdometryError", "PoseFileOdometry",
           "make_odometry", "rotation_angle"]


class OdometryError(ValueError):
    """A pose file that does not fit the source, or odometry that cannot continue."""


@dataclass(frozen=True)
class CovarianceModel:
    rot_floor: float = np.deg2rad(0.1)      # rad
    rot_per_m: float = np.deg2rad(0.06)     # rad per metre travelled
    rot_per_rad: float = 0.02               # rad per rad turned
    trans_floor: float = 0.02               # m
    trans_per_m: float = 0.02               # m per metre (2 %)
    trans_per_rad: float = 0.05             # m per rad turned

    def covariance(self, relative: np.ndarray) -> np.ndarray:
        """6x6 diagonal covariance of a relative motion (4x4 prev-from-current)."""
        distance = float(np.linalg.norm(relative[:3, 3]))
        angle = rotation_angle(relative)
        s_rot = self.rot_floor + self.rot_per_m * distance + self.rot_per_rad * angle
        s_trans = self.trans_floor + self.trans_per_m * distance + self.trans_per_rad * angle
        return np.diag(np.r_[np.full(3, s_rot), np.full(3, s_trans)] ** 2).astype(np.float64)


@dataclass(frozen=True)
class OdometryConfig:
    """KISS-ICP settings (used when no pose file is given) and the covariance model."""

    voxel_size: float = 1.0          # m, KISS-ICP map voxel (its registration uses 1.5x, the map 0.5x)
    max_range: float = 100.0         # m
    min_range: float = 0.5           # m, drops returns off the robot itself
    max_points_per_voxel: int = 20
    initial_threshold: float = 2.0   # m, KISS-ICP's adaptive threshold before it has seen motion
    min_motion: float = 0.1          # m, KISS-ICP's min_motion_th
    threads: int = 1                 # the shared 2-core machines: see pinnet.registration.gicp
    covariance: CovarianceModel = CovarianceModel()


def rotation_angle(T: np.ndarray) -> float:
    """Geodesic rotation angle of a 4x4 (or 3x3) transform, radians."""
    c = (np.trace(np.asarray(T)[:3, :3]) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


class Odometry:
    """odom-from-lidar of each frame, fed in frame order."""

    name = "odometry"

    def pose(self, index: int, points: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class KissOdometry(Odometry):
    name = "kiss-icp"

    def __init__(self, config: OdometryConfig = OdometryConfig(), anchor: np.ndarray | None = None) -> None:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP

        cfg = KISSConfig()
        cfg.data.max_range = float(config.max_range)
        cfg.data.min_range = float(config.min_range)
        cfg.data.deskew = False
        cfg.mapping.voxel_size = float(config.voxel_size)  # None would only be filled in by load_config()
        cfg.mapping.max_points_per_voxel = int(config.max_points_per_voxel)
        cfg.registration.max_num_threads = int(config.threads)
        cfg.adaptive_threshold.initial_threshold = float(config.initial_threshold)
        cfg.adaptive_threshold.min_motion_th = float(config.min_motion)
        self._kiss = KissICP(cfg)
        # KISS-ICP starts every run at identity; the anchor maps that run into the odometry
        # frame of the keyframes already made (resume after a restart).
        self.anchor = np.eye(4) if anchor is None else np.asarray(anchor, np.float64)

    def pose(self, index: int, points: np.ndarray) -> np.ndarray:
        xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
        if len(xyz) == 0:
            raise OdometryError(f"frame {index}: empty scan, KISS-ICP cannot register it")
        self._kiss.register_frame(xyz, np.zeros(len(xyz)))
        return self.anchor @ self._kiss.last_pose


class PoseFileOdometry(Odometry):
    name = "pose-file"

    def __init__(self, path: Path, frames: int, calib: np.ndarray) -> None:
        from pinnet.datasets import DatasetError, read_kitti_poses
        from pinnet.datasets.kitti_text import camera_to_lidar_poses

        try:
            camera = read_kitti_poses(path)
        except DatasetError as exc:
            raise OdometryError(f"--odometry: {exc}") from None
        if len(camera) != frames:
            raise OdometryError(f"--odometry {path}: {len(camera)} poses for a source of {frames} frames "
                                "(one pose per frame, KITTI format, is required)")
        self.path = Path(path)
        self.poses = camera_to_lidar_poses(camera, np.asarray(calib, np.float64))

    def pose(self, index: int, points: np.ndarray) -> np.ndarray:
        return self.poses[index].copy()


def make_odometry(pose_file: Path | None, frames: int, calib: np.ndarray, config: OdometryConfig = OdometryConfig(),
                  anchor: np.ndarray | None = None) -> Odometry:
    if pose_file is not None:
        return PoseFileOdometry(pose_file, frames, calib)
    return KissOdometry(config, anchor)

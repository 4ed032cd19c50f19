"""On-robot description: the describer (pinnet | fpfh), and the Keyframe + dense scan built
from one scan.

Both describers see the raw scan; the dense scan that the map server may ask for is the
same scan after the describer's own range crop, voxelised at GicpConfig().voxel (0.4 m,
what the server's GICP uses) with small-gicp's voxel grid, float32 in the lidar frame.
Keypoints are capped by saliency (`max_keypoints`: 1000 for fpfh, 384 for pinnet by
default); descriptors travel as float16 unless `descriptor_dtype` says float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import Keyframe

__all__ = ["DEFAULT_MAX_KEYPOINTS", "DESCRIBERS", "DescriberConfig", "DescriberError", "KeyframeBuilder",
           "dense_scan"]

DESCRIBERS = ("pinnet", "fpfh")
DEFAULT_MAX_KEYPOINTS = {"fpfh": 1000, "pinnet": 384}


class DescriberError(ValueError):
    """The describer cannot be made (unknown name, no PinNet weights, bad weights file)."""


@dataclass(frozen=True)
class DescriberConfig:
    # FPFH like the map server's default: the fleet's loop closing and verification were
    # measured with it; PinNet is one flag on both sides (--describer pinnet).
    name: str = "fpfh"
    max_keypoints: int | None = None     # None: DEFAULT_MAX_KEYPOINTS[name]
    descriptor_dtype: str = "float16"    # or "float32"
    weights: Path | None = None          # pinnet only; None: PINNET_WEIGHTS or the packaged file
    dense_voxel: float | None = None     # None: pinnet.registration.GicpConfig().voxel

    def keypoint_cap(self) -> int:
        return self.max_keypoints if self.max_keypoints is not None else DEFAULT_MAX_KEYPOINTS[self.name]


def _crop(points: np.ndarray, max_range: float | None, min_range: float) -> np.ndarray:
    xyz = np.asarray(points)[:, :3]
    r2 = np.einsum("ij,ij->i", xyz, xyz)
    keep = np.isfinite(r2) & (r2 >= min_range * min_range)
    if max_range is not None:
        keep &= r2 <= max_range * max_range
    return xyz[keep]


def dense_scan(points: np.ndarray, voxel: float) -> np.ndarray:
    """(M, 3) float32 voxel-grid centroids of (N, 3|4) points (small-gicp, one thread)."""
    import small_gicp

    xyz = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    if len(xyz) == 0:
        return np.zeros((0, 3), np.float32)
    cloud = small_gicp.voxelgrid_sampling(xyz, float(voxel), num_threads=1)
    return np.ascontiguousarray(cloud.points()[:, :3], dtype=np.float32)


class KeyframeBuilder:
    """Describe a scan and package it as a protocol Keyframe plus its dense scan."""

    def __init__(self, config: DescriberConfig = DescriberConfig()) -> None:
        if config.name not in DESCRIBERS:
            raise DescriberError(f"unknown describer {config.name!r}; choose {' or '.join(DESCRIBERS)}")
        if config.descriptor_dtype not in ("float16", "float32"):
            raise DescriberError(f"descriptor dtype must be float16 or float32, got {config.descriptor_dtype!r}")
        self.config = config
        if config.name == "fpfh":
            from pinnet.describers.fpfh import FPFHDescriber

            self.describer = FPFHDescriber()
            self.max_range, self.min_range = self.describer.config.max_range, self.describer.config.min_range
        else:
            self.describer = _load_pinnet(config.weights)
            self.max_range, self.min_range = self.describer.cfg.crop_radius, self.describer.cfg.min_range
        if config.dense_voxel is None:
            from pinnet.registration.gicp import GicpConfig

            self.dense_voxel = GicpConfig().voxel
        else:
            self.dense_voxel = float(config.dense_voxel)

    @property
    def name(self) -> str:
        return self.config.name

    def build(self, robot: str, seq: int, frame_index: int, stamp: float, points: np.ndarray,
              odom_pose: np.ndarray, odom_cov: np.ndarray) -> tuple[Keyframe, np.ndarray]:
        desc = self.describer.describe(points).top(self.config.keypoint_cap())
        normals = None
        if desc.normals is not None and len(desc):
            n = np.asarray(desc.normals, np.float64)
            n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            normals = n.astype(np.float32)
        keyframe = Keyframe(
            robot=robot, seq=int(seq), stamp=float(stamp), frame_index=int(frame_index),
            odom_pose=np.ascontiguousarray(odom_pose, np.float64),
            odom_cov=np.ascontiguousarray(odom_cov, np.float64),
            keypoints=np.ascontiguousarray(desc.keypoints, np.float32),
            descriptors=np.ascontiguousarray(desc.descriptors, self.config.descriptor_dtype),
            scores=np.ascontiguousarray(desc.scores, np.float32),
            normals=normals,
        )
        dense = dense_scan(_crop(points, self.max_range, self.min_range), self.dense_voxel)
        return keyframe, dense


def _load_pinnet(weights: Path | None):
    from pinnet.model import PinNet

    try:
        return PinNet.load(weights)
    except FileNotFoundError as exc:
        raise DescriberError(f"--describer pinnet: {exc}\nUntil weights exist, run the agent with "
                             "--describer fpfh.") from None
    except ValueError as exc:
        raise DescriberError(f"--describer pinnet: {exc}") from None

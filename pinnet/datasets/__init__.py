"""Sequence I/O: KITTI odometry folders, folders of PCD/PLY/BIN scans, one scan file.

Every scan comes back as (N, 4) float32 [x, y, z, intensity] with finite points only, and all
bad input raises `DatasetError` (a ValueError) naming the file and the problem. open3d is only
imported when a PCD/PLY file is read, so importing this package is cheap.
"""

from .discover import open_sequence
from .errors import DatasetError, NonFinitePointsWarning
from .folder import PointCloudFolder
from .kitti import KittiSequence, KittiWriter
from .kitti_text import read_kitti_calib, read_kitti_poses, read_kitti_times, write_kitti_poses
from .scans import load_scan
from .sequence import ScanSequence

__all__ = [
    "DatasetError",
    "KittiSequence",
    "KittiWriter",
    "NonFinitePointsWarning",
    "PointCloudFolder",
    "ScanSequence",
    "load_scan",
    "open_sequence",
    "read_kitti_calib",
    "read_kitti_poses",
    "read_kitti_times",
    "write_kitti_poses",
]

"""What every scan sequence offers: a sorted file list, optional poses/times, lazy scans."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from .errors import DatasetError
from .kitti_text import camera_to_lidar_poses, read_kitti_calib, read_kitti_poses, read_kitti_times
from .scans import load_scan


class ScanSequence:
    """Frames of one sensor, indexed 0..N-1. Opening reads only the file list and the small
    text files (times, calib); each scan is read from disk when indexed, so a sequence of
    thousands of scans costs nothing until used and can be handed to worker processes.

    The pose file is read only when `poses` is first used: the tools that must work from
    scans alone (detect-loops, register-pairs, the agent, the replay) never touch it, so a
    missing or broken ground truth cannot affect them. `has_pose_file` says whether one exists.
    """

    def __init__(self, path: Path, scan_paths: list[Path],
                 poses: np.ndarray | None | Callable[[], np.ndarray | None], times: np.ndarray | None):
        self.path = path
        # abspath, not resolve(): "." gets the folder's name, a symlinked sequence keeps its own.
        self.name = Path(os.path.abspath(path)).name
        self.scan_paths = scan_paths
        self._pose_loader = poses if callable(poses) else None
        # Read-only, so a caller cannot silently change what every later reader sees.
        self._poses = None if callable(poses) else _frozen(poses)
        self.has_pose_file = self._pose_loader is not None or poses is not None
        self.times = _frozen(times)

    @property
    def poses(self) -> np.ndarray | None:
        """LiDAR-frame world-from-LiDAR (N, 4, 4), read (and checked) on first use; None without a file."""
        if self._pose_loader is not None:
            self._poses = _frozen(self._pose_loader())
            self._pose_loader = None
        return self._poses

    def __len__(self) -> int:
        return len(self.scan_paths)

    def __getitem__(self, index: int) -> np.ndarray:
        """Scan `index` as (N, 4) float32 [x, y, z, intensity], finite points only."""
        if isinstance(index, slice) or not hasattr(index, "__index__"):
            raise TypeError(f"{type(self).__name__} indices must be integers, not {type(index).__name__}")
        i = index.__index__()
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames in {self.path}")
        return load_scan(self.scan_paths[i])

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]

    def __repr__(self) -> str:
        extras = [w for w, v in (("poses", self.has_pose_file), ("times", self.times is not None)) if v]
        return (
            f"{type(self).__name__}({str(self.path)!r}, {len(self)} frames{', ' if extras else ''}{', '.join(extras)})"
        )


def load_frame_metadata(
    seq_dir: Path, n_frames: int, poses_path: Path | None
) -> tuple[Callable[[], np.ndarray] | None, np.ndarray | None]:
    """A loader of the LiDAR-frame poses (None when there is no pose file) and the times
    (None when absent) of a sequence folder.

    Poses come from `poses_path` (camera frame, KITTI convention) and are moved into the LiDAR
    frame with `seq_dir/calib.txt` (identity when there is none; read now, so a broken calib
    is reported on open). Counts must match the frames.
    """
    poses = None
    if poses_path is not None:
        calib_path = seq_dir / "calib.txt"
        tr = read_kitti_calib(calib_path) if calib_path.is_file() else np.eye(4)

        def poses() -> np.ndarray:
            camera_poses = read_kitti_poses(poses_path)
            if len(camera_poses) != n_frames:
                raise DatasetError(
                    f"pose count does not match the scans: {len(camera_poses)} poses for {n_frames} frames",
                    poses_path,
                )
            return camera_to_lidar_poses(camera_poses, tr)
    times = None
    times_path = seq_dir / "times.txt"
    if times_path.is_file():
        times = read_kitti_times(times_path)
        if len(times) != n_frames:
            raise DatasetError(
                f"times count does not match the scans: {len(times)} times for {n_frames} frames", times_path
            )
    return poses, times


def sort_scan_paths(paths: list[Path]) -> list[Path]:
    """By name; all-digit names by their value, so unpadded `9.pcd` comes before `10.pcd`
    (identical to name order when names are zero-padded, as in KITTI)."""
    if paths and all(p.stem.isascii() and p.stem.isdigit() for p in paths):
        return sorted(paths, key=lambda p: (int(p.stem), p.name))
    return sorted(paths, key=lambda p: p.name)


def require_folder(path: Path, what: str) -> None:
    if not path.exists():
        raise DatasetError(f"{what} does not exist", path)
    if not path.is_dir():
        raise DatasetError(f"{what} is not a folder", path)


def _frozen(array: np.ndarray | None) -> np.ndarray | None:
    if array is not None:
        array.flags.writeable = False
    return array

"""A plain folder of scans (`.pcd`, `.ply`, `.bin`), e.g. exported from a ROS bag."""

from __future__ import annotations

from os import PathLike
from pathlib import Path

from .errors import DatasetError
from .scans import SCAN_SUFFIXES
from .sequence import ScanSequence, load_frame_metadata, require_folder, sort_scan_paths


class PointCloudFolder(ScanSequence):
    """Scans sorted by name; frame index = position in that order. Other files are ignored.

    Poses and times are optional: a `poses.txt` / `times.txt` in the KITTI text format beside
    the scans is used when present (with `calib.txt` if any), else they are None.
    """

    def __init__(self, path: str | PathLike[str]) -> None:
        path = Path(path)
        require_folder(path, "scan folder")
        scans = sort_scan_paths([p for p in path.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and p.is_file()])
        if not scans:
            raise DatasetError(
                f"no scans: neither a KITTI sequence (no velodyne/ folder) nor a folder of "
                f"{'/'.join(SCAN_SUFFIXES)} files",
                path,
            )
        own_poses = path / "poses.txt"
        poses, times = load_frame_metadata(path, len(scans), own_poses if own_poses.is_file() else None)
        super().__init__(path, scans, poses, times)

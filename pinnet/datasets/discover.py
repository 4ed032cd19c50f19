"""Opening whatever kind of sequence a folder holds."""

from __future__ import annotations

from os import PathLike
from pathlib import Path

from .folder import PointCloudFolder
from .kitti import KittiSequence
from .sequence import ScanSequence, require_folder


def open_sequence(path: str | PathLike[str]) -> ScanSequence:
    """A KittiSequence if `path/velodyne` exists, else a PointCloudFolder (DatasetError if the
    folder is missing or holds no scans)."""
    path = Path(path)
    require_folder(path, "sequence folder")
    if (path / "velodyne").is_dir():
        return KittiSequence(path)
    return PointCloudFolder(path)

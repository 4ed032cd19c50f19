"""The batch tools' inputs: a sequence's scans *without* its poses, GT poses for evaluation,
and pair lists.

``detect-loops`` and ``register-pairs`` must never see ground truth, so they do not go through
:func:`pinnet.datasets.open_sequence` (whose constructors read ``poses.txt`` when present): they
list the scan files themselves and build a pose-free :class:`~pinnet.datasets.ScanSequence`.
Only ``evaluate`` reads poses, through :func:`ground_truth_poses`.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import numpy as np

from pinnet.datasets import DatasetError, ScanSequence, read_kitti_calib, read_kitti_poses
from pinnet.datasets.kitti import find_kitti_poses
from pinnet.datasets.kitti_text import camera_to_lidar_poses
from pinnet.datasets.scans import SCAN_SUFFIXES
from pinnet.datasets.sequence import require_folder, sort_scan_paths

__all__ = ["scan_paths", "open_scans", "ground_truth_poses", "read_pairs"]


def scan_paths(path: str | PathLike[str]) -> list[Path]:
    """The scan files of a sequence folder, in frame order: ``<seq>/velodyne/*.bin`` for the
    KITTI layout, else the folder's ``.bin/.pcd/.ply`` files (same rules as open_sequence)."""
    path = Path(path)
    require_folder(path, "sequence folder")
    velodyne = path / "velodyne"
    if velodyne.is_dir():
        files = [p for p in velodyne.iterdir() if p.suffix.lower() == ".bin" and p.is_file()]
        where = velodyne
    else:
        files = [p for p in path.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and p.is_file()]
        where = path
    if not files:
        raise DatasetError(f"no scans: expected velodyne/NNNNNN.bin or {'/'.join(SCAN_SUFFIXES)} files", where)
    return sort_scan_paths(files)


def open_scans(path: str | PathLike[str]) -> ScanSequence:
    """A sequence whose scans load lazily and whose ``poses`` / ``times`` are None: no pose
    file is opened, whatever the folder holds."""
    path = Path(path)
    return ScanSequence(path, scan_paths(path), None, None)


def ground_truth_poses(path: str | PathLike[str]) -> np.ndarray:
    """World-from-LiDAR GT poses (N, 4, 4) of a KITTI-layout sequence: ``<seq>/poses.txt`` (or
    real KITTI's ``<root>/poses/<name>.txt``), moved into the LiDAR frame with ``calib.txt``
    when there is one. When the folder also holds scans their count must match."""
    path = Path(path)
    require_folder(path, "ground-truth sequence folder")
    poses_path = find_kitti_poses(path)
    if poses_path is None:
        raise DatasetError("no ground truth: neither poses.txt nor KITTI's ../../poses/<name>.txt", path)
    calib = path / "calib.txt"
    poses = camera_to_lidar_poses(read_kitti_poses(poses_path), read_kitti_calib(calib) if calib.is_file()
                                  else np.eye(4))
    try:
        n_scans = len(scan_paths(path))
    except DatasetError:
        n_scans = 0  # a folder with poses only (e.g. results shipped without the scans)
    if n_scans and n_scans != len(poses):
        raise DatasetError(f"{len(poses)} poses for {n_scans} scans", poses_path)
    return poses


def read_pairs(path: str | PathLike[str], num_frames: int | None = None) -> list[tuple[int, int]]:
    """Lines ``i j`` (source, target frame). Blank lines and ``#`` comments are skipped; any
    other malformed line, or an index outside [0, num_frames), is an error naming file:line,
    raised before any work is done."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read pair list: {exc}", path) from None
    pairs: list[tuple[int, int]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        if len(words) != 2 or not all(w.isdigit() for w in words):
            raise DatasetError(f"line {lineno}: expected two frame indices 'i j', got {line.strip()[:60]!r}", path)
        i, j = int(words[0]), int(words[1])
        if num_frames is not None and (i >= num_frames or j >= num_frames):
            raise DatasetError(f"line {lineno}: frame {max(i, j)} outside the sequence's {num_frames} frames", path)
        pairs.append((i, j))
    if not pairs:
        raise DatasetError("no pairs in file", path)
    return pairs

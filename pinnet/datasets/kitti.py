"""KITTI odometry sequences: `<seq>/velodyne/NNNNNN.bin`, poses, calib.txt, times.txt."""

from __future__ import annotations

import os
import warnings
from os import PathLike
from pathlib import Path
from types import TracebackType

import numpy as np

from .errors import DatasetError
from .kitti_text import first_non_rigid, write_kitti_calib, write_kitti_poses, write_kitti_times
from .scans import POINT_DTYPE, finite_points
from .sequence import ScanSequence, load_frame_metadata, require_folder, sort_scan_paths


class KittiSequence(ScanSequence):
    """A KITTI-layout sequence folder. `poses` are LiDAR-frame world-from-LiDAR (N, 4, 4),
    or None when there is no pose file; `times` (N,) seconds or None.

    Poses are the stored camera poses moved into the LiDAR frame, inv(Tr) @ P_i @ Tr, and not
    re-based: with KITTI's own files (P_0 = I) the world is the first LiDAR frame, and a file
    whose first pose is not the identity keeps its world frame (several robots in one map).
    """

    def __init__(self, path: str | PathLike[str]) -> None:
        path = Path(path)
        require_folder(path, "sequence folder")
        velodyne = path / "velodyne"
        require_folder(velodyne, "velodyne folder (KITTI layout <seq>/velodyne/NNNNNN.bin)")
        scans = sort_scan_paths([p for p in velodyne.iterdir() if p.suffix.lower() == ".bin" and p.is_file()])
        if not scans:
            raise DatasetError("empty velodyne folder: no .bin scans", velodyne)
        poses, times = load_frame_metadata(path, len(scans), find_kitti_poses(path))
        super().__init__(path, scans, poses, times)


def find_kitti_poses(seq_dir: Path) -> Path | None:
    """`<seq>/poses.txt`, else real KITTI's `<root>/poses/<name>.txt` beside `<root>/sequences/<name>`."""
    own = seq_dir / "poses.txt"
    if own.is_file():
        return own
    # As given (a symlinked sequences/00 counts) and with links resolved.
    for folder in (Path(os.path.abspath(seq_dir)), seq_dir.resolve()):
        beside = folder.parent.parent / "poses" / f"{folder.name}.txt"
        if folder.parent.name == "sequences" and beside.is_file():
            return beside
    return None


class KittiWriter:
    """Writes a KITTI-layout sequence frame by frame (scans go to disk at once, so memory stays
    flat). Poses are LiDAR world-from-LiDAR; calib.txt gets an identity Tr, so the camera frame
    of the files is the LiDAR frame and any KITTI reader sees the same poses.

        with KittiWriter(out) as w:
            w.add(points, pose, time)
    """

    def __init__(self, seq_dir: str | PathLike[str], overwrite: bool = False) -> None:
        self.path = Path(seq_dir)
        self.velodyne = self.path / "velodyne"
        existing = self._existing_files()
        if existing and not overwrite:
            raise DatasetError(
                f"already holds a sequence ({existing[0].name} and {len(existing) - 1} more files); "
                "pass overwrite=True to replace it",
                self.path,
            )
        try:
            self.velodyne.mkdir(parents=True, exist_ok=True)
            for stale in existing:
                stale.unlink()
        except OSError as exc:
            raise DatasetError(f"cannot prepare the sequence folder: {exc.strerror or exc}", self.path) from exc
        self._poses: list[np.ndarray | None] = []
        self._times: list[float | None] = []
        self._closed = False

    def __len__(self) -> int:
        return len(self._poses)

    def add(self, points: np.ndarray, pose: np.ndarray | None = None, time: float | None = None) -> int:
        """Write one scan ((N, 3) or (N, 4) [x, y, z, intensity]); returns its frame index.

        Non-finite points are dropped with a warning, as readers would; a scan with no finite
        point is refused, since no reader could open it.
        """
        if self._closed:
            raise DatasetError("add() after close()", self.path)
        index = len(self)
        target = self.velodyne / f"{index:06d}.bin"
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] not in (3, 4) or not np.issubdtype(points.dtype, np.number):
            raise DatasetError(
                f"points must be a numeric (N, 3) or (N, 4) array, got {points.dtype} {points.shape}", target
            )
        scan = np.zeros((len(points), 4), dtype=POINT_DTYPE)
        with np.errstate(over="ignore", invalid="ignore"):
            scan[:, : points.shape[1]] = points
        scan = finite_points(scan, target)
        if pose is not None:
            pose = np.asarray(pose, dtype=np.float64)
            if pose.shape != (4, 4):
                raise DatasetError(f"pose for frame {index} must be 4x4, got shape {pose.shape}", self.path)
            bad = first_non_rigid(pose[None], check_bottom_row=True)
            if bad is not None:
                raise DatasetError(f"pose for frame {index} is not a rigid transform: {bad[1]}", self.path)
        if time is not None:
            time = float(time)
            if not np.isfinite(time):
                raise DatasetError(f"time for frame {index} is not finite: {time}", self.path)
        try:
            scan.tofile(target)
        except OSError as exc:
            raise DatasetError(f"cannot write scan: {exc.strerror or exc}", target) from exc
        self._poses.append(pose)
        self._times.append(time)
        return index

    def close(self) -> None:
        """Write calib.txt, and poses.txt / times.txt when every frame had one. Idempotent."""
        if self._closed:
            return
        self._closed = True
        write_kitti_calib(self.path / "calib.txt")
        for name, values, write in (
            ("poses", self._poses, write_kitti_poses),
            ("times", self._times, write_kitti_times),
        ):
            given = sum(v is not None for v in values)
            if values and given == len(values):
                write(self.path / f"{name}.txt", np.array(values, dtype=np.float64))
            elif given:
                warnings.warn(
                    f"{self.path}: {name} given for only {given} of {len(values)} frames; {name}.txt not written",
                    stacklevel=2,
                )

    def __enter__(self) -> KittiWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        # Also on error: the frames already written stay a consistent, openable sequence.
        self.close()

    def _existing_files(self) -> list[Path]:
        files = [self.path / n for n in ("poses.txt", "times.txt", "calib.txt") if (self.path / n).is_file()]
        if self.velodyne.is_dir():
            files += sorted(p for p in self.velodyne.iterdir() if p.suffix.lower() == ".bin")
        return files

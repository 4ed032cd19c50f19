"""Reading one scan file into the common (N, 4) float32 [x, y, z, intensity] array."""

from __future__ import annotations

import sys
import warnings
from os import PathLike
from pathlib import Path

import numpy as np

from .errors import DatasetError, NonFinitePointsWarning

# Every reader returns this layout: KITTI's own, so scans from any source look alike.
POINT_DTYPE = np.dtype("<f4")
SCAN_SUFFIXES = (".bin", ".pcd", ".ply")


def load_scan(path: str | PathLike[str]) -> np.ndarray:
    """Read a `.bin` (KITTI), `.pcd` or `.ply` scan, chosen by extension (case-insensitive).

    Returns a C-contiguous (N, 4) float32 array [x, y, z, intensity] holding finite points only;
    intensity is 0 where the file has none.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise DatasetError(
            f"unsupported scan extension {path.suffix!r} (expected one of {', '.join(SCAN_SUFFIXES)})",
            path,
        )
    if not path.is_file():
        raise DatasetError("scan file does not exist" if not path.exists() else "not a file", path)
    if suffix == ".bin":
        return read_bin(path)
    # Imported here: these pull in open3d lazily, and .bin-only users never need them.
    if suffix == ".pcd":
        from .pcd import read_pcd

        return read_pcd(path)
    from .ply import read_ply

    return read_ply(path)


def read_bin(path: Path) -> np.ndarray:
    """KITTI velodyne scan: raw little-endian float32 quadruples, no header."""
    try:
        size = path.stat().st_size
        if size % 16:
            raise DatasetError(
                f"truncated or not a KITTI scan: {size} bytes is not a multiple of 16 "
                f"(4 float32 x, y, z, intensity per point; {size % 16} bytes left over)",
                path,
            )
        raw = np.fromfile(path, dtype=POINT_DTYPE)
    except OSError as exc:
        raise DatasetError(f"cannot read scan: {exc.strerror or exc}", path) from exc
    if raw.size * 4 != size:  # file changed under us, or a short read
        raise DatasetError(f"read {raw.size * 4} of {size} bytes", path)
    return finite_points(raw.reshape(-1, 4), path)


def assemble(xyz: np.ndarray, intensity: np.ndarray | None, path: Path) -> np.ndarray:
    """Stack decoded columns into the common layout, then keep finite points only."""
    n = xyz.shape[0]
    points = np.empty((n, 4), dtype=POINT_DTYPE)
    # Casting float64 coordinates beyond float32 range gives inf, which finite_points drops.
    with np.errstate(over="ignore", invalid="ignore"):
        points[:, :3] = xyz
        points[:, 3] = 0.0 if intensity is None else intensity.reshape(n)
    return finite_points(points, path)


def finite_points(points: np.ndarray, path: Path) -> np.ndarray:
    """Drop rows with any NaN/inf value (with a warning); a scan with none left is an error."""
    n = points.shape[0]
    if n == 0:
        raise DatasetError("scan holds no points", path)
    keep = np.isfinite(points).all(axis=1)
    kept = int(np.count_nonzero(keep))
    if kept == n:
        return np.ascontiguousarray(points)
    if kept == 0:
        raise DatasetError(f"scan has no finite point (all {n} points are NaN/inf)", path)
    warnings.warn(
        f"{path}: dropped {n - kept} of {n} points with non-finite (NaN/inf) values",
        NonFinitePointsWarning,
        stacklevel=_stacklevel_outside_package(),
    )
    return np.ascontiguousarray(points[keep])


def _stacklevel_outside_package() -> int:
    """Stack level of the first caller outside this package, so the warning points at the
    user's code (load_scan, seq[i] or a writer) however deep the reader that found it."""
    package_dir = str(Path(__file__).parent)
    frame, level = sys._getframe(1), 1
    while frame is not None and frame.f_code.co_filename.startswith(package_dir):
        frame, level = frame.f_back, level + 1
    return level

"""The prebuilt point-cloud map a descriptor map is cut from: one PLY/PCD file, or a
KITTI-layout sequence accumulated with its poses (ground truth or SLAM poses: the *map* side
may use poses; the query side never does).

Accumulation is a voxel grid (``voxel``) that keeps, per voxel, the centroid of its points
and the number of *scans* that hit it. Voxels hit by fewer than ``min_scans`` scans are
dropped: a moving car or pedestrian leaves a trail of voxels that each scan sees once, and
those trails wreck what a describer makes of the map. Measured with FPFH on validation
world 100 (30 query scans, virtual scans at the query's own position): a map with the
trails gave a right coarse pose for 77 % of them (median 15 consistent correspondences), the
same drive cast without any traffic 93 % (median 27). Static structure is seen by many
scans (a wall by every scan within range), far ground by one scan per beam ring that sweeps
over it, so the filter costs little else.

Memory stays flat: scans are reduced to (voxel key, coordinate sum, points, scans) one at a
time, gathered in chunks, and chunks are merged pairwise (a binary counter), so each voxel
is sorted O(log chunks) times.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import numpy as np

from pinnet.datasets import DatasetError, load_scan, open_sequence

_BITS = 21                      # per axis: +- 1e6 voxels (300 km at 0.3 m)
_OFFSET = 1 << (_BITS - 1)


@dataclass(frozen=True)
class MapCloudConfig:
    voxel: float = 0.3          # m, the stored map's resolution (finer than any describer's voxel)
    max_range: float = 100.0    # m, scan points beyond this are left out (sparse, noisy, far from any window)
    min_range: float = 2.5      # m, the robot itself
    min_scans: int = 3          # voxels seen by fewer scans are dropped (moving objects), see above
    every: int = 1              # use every n-th scan of a sequence
    chunk_points: int = 4_000_000   # voxel entries gathered before a chunk is reduced

    def __post_init__(self) -> None:
        if (self.voxel <= 0 or self.max_range <= self.min_range or self.every < 1 or self.chunk_points < 1
                or self.min_scans < 1):
            raise ValueError(f"invalid MapCloudConfig {self}")


@dataclass
class _Voxels:
    """Voxel keys (sorted, unique) with their coordinate sums, point counts and scan counts."""

    keys: np.ndarray
    sums: np.ndarray
    points: np.ndarray
    scans: np.ndarray

    @staticmethod
    def reduce(parts: list["_Voxels"]) -> "_Voxels":
        keys = np.concatenate([p.keys for p in parts])
        uniq, inv = np.unique(keys, return_inverse=True)
        sums = np.zeros((len(uniq), 3))
        for k in range(3):
            sums[:, k] = np.bincount(inv, np.concatenate([p.sums[:, k] for p in parts]), len(uniq))
        points = np.bincount(inv, np.concatenate([p.points for p in parts]), len(uniq)).astype(np.int64)
        scans = np.bincount(inv, np.concatenate([p.scans for p in parts]), len(uniq)).astype(np.int64)
        return _Voxels(uniq, sums, points, scans)


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 per point naming its voxel (21 bits per axis)."""
    ijk = np.floor(np.asarray(points)[:, :3] / voxel).astype(np.int64) + _OFFSET
    if ijk.size and (ijk.min() < 0 or ijk.max() >= 1 << _BITS):
        raise ValueError(f"map coordinates beyond +-{_OFFSET * voxel:.0f} m at a {voxel} m voxel")
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def _scan_voxels(points: np.ndarray, voxel: float) -> _Voxels:
    keys = voxel_keys(points, voxel)
    uniq, inv, count = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.stack([np.bincount(inv, points[:, k], len(uniq)) for k in range(3)], 1)
    return _Voxels(uniq, sums, count, np.ones(len(uniq), np.int64))


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """(N, 3) -> (M, 3) float64 voxel centroids, sorted by voxel key (deterministic)."""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    if len(pts) == 0:
        return np.zeros((0, 3))
    v = _scan_voxels(pts, voxel)
    return v.sums / v.points[:, None]


def accumulate_scans(scans: Iterable[tuple[np.ndarray, np.ndarray]], config: MapCloudConfig = MapCloudConfig(),
                     progress=None) -> np.ndarray:
    """Map cloud (M, 3) float32 from (scan (N, 3|4) sensor frame, T_map_scan (4, 4)) pairs."""
    cfg = config
    levels: list[_Voxels | None] = []       # binary counter of merged chunks
    pending: list[_Voxels] = []
    size = 0
    n_scans = 0

    def push(chunk: _Voxels) -> None:
        for i in range(len(levels) + 1):
            if i == len(levels):
                levels.append(chunk)
                return
            if levels[i] is None:
                levels[i] = chunk
                return
            chunk, levels[i] = _Voxels.reduce([levels[i], chunk]), None

    for scan, T in scans:
        xyz = np.asarray(scan, dtype=np.float64)[:, :3]
        r2 = np.einsum("ij,ij->i", xyz, xyz)
        xyz = xyz[(r2 >= cfg.min_range ** 2) & (r2 <= cfg.max_range ** 2)]
        T = np.asarray(T, dtype=np.float64)
        if len(xyz):
            v = _scan_voxels(xyz @ T[:3, :3].T + T[:3, 3], cfg.voxel)
            pending.append(v)
            size += len(v.keys)
        n_scans += 1
        if size >= cfg.chunk_points:
            push(_Voxels.reduce(pending))
            pending, size = [], 0
        if progress is not None:
            progress.update(1)
    if pending:
        push(_Voxels.reduce(pending))
    parts = [p for p in levels if p is not None]
    if not parts:
        raise ValueError("no scan points to accumulate" if n_scans else "no scans to accumulate")
    total = parts[0] if len(parts) == 1 else _Voxels.reduce(parts)
    keep = total.scans >= min(cfg.min_scans, n_scans)
    if not keep.any():
        raise ValueError(f"no voxel was seen by {cfg.min_scans} scans")
    return (total.sums[keep] / total.points[keep, None]).astype(np.float32)


def sequence_map_cloud(path: str | PathLike[str], config: MapCloudConfig = MapCloudConfig(),
                       show_progress: bool = True) -> np.ndarray:
    """Accumulate a KITTI-layout sequence (or a scan folder with poses.txt) with its poses."""
    seq = open_sequence(path)
    if not seq.has_pose_file:
        raise DatasetError("a map is accumulated with the sequence's poses, and there is no poses.txt", Path(path))
    poses = seq.poses
    frames = range(0, len(seq), config.every)
    bar = None
    if show_progress:
        from pinnet.progress import progress_bar

        bar = progress_bar(len(frames), "accumulating map", "scan")
    try:
        return accumulate_scans(((seq[i], poses[i]) for i in frames), config, bar)
    finally:
        if bar is not None:
            bar.close()


def file_map_cloud(path: str | PathLike[str], config: MapCloudConfig = MapCloudConfig()) -> np.ndarray:
    """A PLY/PCD (or .bin) map file, voxel-downsampled to ``config.voxel``, as (M, 3) float32.

    A file is taken as it is: no moving-object filter (there is no scan count to filter on)."""
    return voxel_downsample(load_scan(path)[:, :3], config.voxel).astype(np.float32)

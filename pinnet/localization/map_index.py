"""A point-cloud map sorted into square columns, so that cropping a disc out of a map of
millions of points costs a few array slices instead of a k-d tree over the whole map.

Points are kept sorted by column key; a column's points are one contiguous slice
(``starts``). The same sorted array is what the descriptor map stores, so loading rebuilds
the index with one ``np.unique`` and no sort.
"""

from __future__ import annotations

import numpy as np

COLUMN = 10.0   # m, side of a column: a 40 m crop touches ~60 of them


def _keys(ij: np.ndarray) -> np.ndarray:
    # Two 32-bit column indices packed in one int64: sortable and unique per column.
    return (ij[:, 0].astype(np.int64) << 32) + (ij[:, 1].astype(np.int64) & 0xFFFFFFFF)


class MapIndex:
    """The map's points (float32, sorted by column) and where each column's slice starts."""

    def __init__(self, points: np.ndarray, column: float = COLUMN, presorted: bool = False) -> None:
        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.all(np.isfinite(pts)):
            raise ValueError(f"a map is a non-empty, finite (N, 3) array, got {pts.shape}")
        self.column = float(column)
        keys = _keys(np.floor(pts[:, :2] / self.column).astype(np.int64))
        if not presorted:
            order = np.argsort(keys, kind="stable")
            pts, keys = pts[order], keys[order]
        elif np.any(np.diff(keys) < 0):
            raise ValueError("map points are not sorted by column")
        self.points = np.ascontiguousarray(pts)
        self.column_keys, self.starts = np.unique(keys, return_index=True)
        self.ends = np.r_[self.starts[1:], len(pts)]

    def __len__(self) -> int:
        return len(self.points)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(0), self.points.max(0)

    def occupied_area(self) -> float:
        """m^2 of the columns that hold any point (the map's footprint at column resolution)."""
        return float(len(self.column_keys) * self.column ** 2)

    def crop(self, centre_xy: np.ndarray, radius: float) -> np.ndarray:
        """Points (M, 3) float32 within ``radius`` of ``centre_xy`` in the plane."""
        c = np.asarray(centre_xy, dtype=np.float64)[:2]
        lo = np.floor((c - radius) / self.column).astype(np.int64)
        hi = np.floor((c + radius) / self.column).astype(np.int64)
        gi, gj = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1), indexing="ij")
        want = _keys(np.c_[gi.ravel(), gj.ravel()])
        pos = np.searchsorted(self.column_keys, want)
        pos = pos[pos < len(self.column_keys)]
        pos = pos[np.isin(self.column_keys[pos], want)]
        if len(pos) == 0:
            return np.zeros((0, 3), np.float32)
        pts = np.concatenate([self.points[s:e] for s, e in zip(self.starts[pos], self.ends[pos])])
        d2 = ((pts[:, :2] - c.astype(np.float32)) ** 2).sum(1)
        return pts[d2 <= radius * radius]

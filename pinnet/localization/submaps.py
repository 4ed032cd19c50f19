"""Cutting a point-cloud map into submaps that a query scan can be compared with.

Why not just crop the map around each window centre: a describer sees a map crop very
differently from a scan of the same place. Measured with FPFH on validation world 100 (map
from one HDL-64 drive, 30 query scans from other drives): the query's best descriptor
matches in a plain 40 m crop at its *own* pose were at 0.34 (median), against ~0.1 between
two scans, and the coarse pose was right for 0/6 queries, while map points that the query
scan actually saw (an oracle) gave 6/6. The map holds what no single scan sees: walls up to
10 m seen from far away (an HDL-64 sees 2.4 m up at 20 m: its top beam is at +2 deg), both
sides of every pole and tree, and the space behind parked cars.

So a submap is a *virtual scan* of the map from a *viewpoint* where a sensor could stand:

1. Free ground (``free_ground``): 1 m cells whose lowest point is within ``ground_tolerance``
   of the lowest ground in a 31 m neighbourhood (not a roof) and with nothing between 0.3 m
   and ``clearance`` above it in the cell or its 8 neighbours (not under a car, not against a
   wall). Streets, yards, squares.
2. One viewpoint per window: windows sit on a grid of ``stride``; a window's viewpoint is its
   free-ground cell nearest the window centre, ``sensor_height`` above the ground. A window
   with no free ground is empty (no robot can be there) and is skipped: the paper's
   "sliding window over non-empty regions".
3. The virtual scan (``virtual_scan``): map points within ``radius`` of the viewpoint that
   the sensor could see -- inside its vertical field of view (``fov_deg``, HDL-64's
   -24.9..+2 deg by default) and not hidden behind nearer map points (a 1 deg range buffer:
   a point counts as seen when it is within ``visibility_tolerance`` + 2 % of its range of the
   nearest point in its cell).

The query scan is cropped to the same ``radius``, so both sides describe the same extent.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .map_index import MapIndex


@dataclass(frozen=True)
class SubmapConfig:
    stride: float = 7.0                         # m between window centres
    radius: float = 40.0                        # m, extent of a submap and of the query crop
    sensor_height: float = 1.73                 # m above the ground (KITTI's HDL-64)
    fov_deg: tuple[float, float] = (-24.9, 2.0) # vertical field of view of the query sensor
    min_range: float = 2.5                      # m, the query sensor's blind radius
    ground_cell: float = 1.0                    # m, free-ground grid
    ground_neighbourhood: float = 31.0          # m, the window in which the lowest cell is "ground"
    ground_tolerance: float = 0.6               # m above that lowest cell still counted as ground
    clearance: float = 2.0                      # m of free space a viewpoint needs above the ground
    min_ground_fill: float = 0.5                # fraction of a cell's map voxels on its ground: mapped, not glimpsed
    visibility_cell_deg: float = 1.0
    visibility_tolerance: float = 0.5           # m (+ 2 % of the range)
    min_points: int = 2000                      # fewer in a virtual scan: the window is empty

    def __post_init__(self) -> None:
        lo, hi = self.fov_deg
        if not (self.stride > 0 and self.radius > 0 and -90 <= lo < hi <= 90 and self.ground_cell > 0
                and self.clearance > 0.3 and self.min_points >= 1):
            raise ValueError(f"invalid SubmapConfig {self}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "SubmapConfig":
        d = dict(d)
        d["fov_deg"] = tuple(d["fov_deg"])
        return cls(**d)


@dataclass(frozen=True)
class FreeGround:
    """Free-ground cells: centres (n, 2) and ground heights (n,)."""

    xy: np.ndarray
    z: np.ndarray


def free_ground(points: np.ndarray, voxel: float, config: SubmapConfig = SubmapConfig()) -> FreeGround:
    """Cells of open, sensor-height-clear, densely mapped ground (see the module docstring);
    ``voxel`` is the map's resolution (a fully seen cell holds ``(ground_cell / voxel)^2`` ground voxels)."""
    from scipy.ndimage import maximum_filter, minimum_filter

    cfg = config
    P = np.asarray(points, dtype=np.float64)
    lo = np.floor(P[:, :2].min(0) / cfg.ground_cell) * cfg.ground_cell
    ij = np.floor((P[:, :2] - lo) / cfg.ground_cell).astype(np.int64)
    shape = tuple(ij.max(0) + 1)
    flat = ij[:, 0] * shape[1] + ij[:, 1]
    zmin = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(zmin, flat, P[:, 2])
    height = P[:, 2] - zmin[flat]
    blocked = np.zeros(len(zmin), bool)
    blocked[flat[(height > 0.3) & (height <= cfg.clearance)]] = True
    fill = np.bincount(flat[height <= 0.3], minlength=len(zmin)) * (voxel / cfg.ground_cell) ** 2
    zmin, blocked, fill = zmin.reshape(shape), blocked.reshape(shape), fill.reshape(shape)
    size = max(int(round(cfg.ground_neighbourhood / cfg.ground_cell)) | 1, 3)
    ground_level = minimum_filter(zmin, size=size, mode="constant", cval=np.inf)
    blocked = maximum_filter(blocked, size=3, mode="constant", cval=False)
    free = np.isfinite(zmin) & (zmin <= ground_level + cfg.ground_tolerance) & ~blocked & (fill >= cfg.min_ground_fill)
    i, j = np.nonzero(free)
    return FreeGround(lo + (np.c_[i, j] + 0.5) * cfg.ground_cell, zmin[i, j])


def viewpoints(ground: FreeGround, config: SubmapConfig = SubmapConfig()) -> np.ndarray:
    """(W, 3) one viewpoint per non-empty window: its free cell nearest the window centre."""
    if len(ground.xy) == 0:
        return np.zeros((0, 3))
    s = config.stride
    cell = np.floor(ground.xy / s).astype(np.int64)
    centre = (cell + 0.5) * s
    dist = np.linalg.norm(ground.xy - centre, axis=1)
    key = (cell[:, 0] << 32) + (cell[:, 1] & 0xFFFFFFFF)
    order = np.lexsort((dist, key))               # by window, nearest first
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    return np.c_[ground.xy[first], ground.z[first] + config.sensor_height]


def visible(points: np.ndarray, config: SubmapConfig = SubmapConfig()) -> np.ndarray:
    """Mask of the points (sensor frame) inside the field of view and not occluded."""
    r = np.linalg.norm(points, axis=1)
    el = np.degrees(np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)))
    lo, hi = config.fov_deg
    inside = (el >= lo) & (el <= hi) & (r >= config.min_range)
    c = config.visibility_cell_deg
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0])) + 180.0
    n_az, n_el = int(np.ceil(360.0 / c)), int(np.ceil(180.0 / c))
    cell = np.minimum((az // c).astype(np.int64), n_az - 1) * n_el + np.minimum(((el + 90.0) // c).astype(np.int64),
                                                                                n_el - 1)
    nearest = np.full(n_az * n_el, np.inf)
    np.minimum.at(nearest, cell[inside], r[inside])
    return inside & (r <= nearest[cell] + config.visibility_tolerance + 0.02 * r)


def virtual_scan(index: MapIndex, viewpoint: np.ndarray, config: SubmapConfig = SubmapConfig()) -> np.ndarray:
    """What a level sensor at ``viewpoint`` would see of the map: (M, 3) float32, sensor frame
    (map axes, origin at the viewpoint)."""
    pts = index.crop(viewpoint[:2], config.radius) - np.asarray(viewpoint, np.float32)
    return np.ascontiguousarray(pts[visible(pts, config)])

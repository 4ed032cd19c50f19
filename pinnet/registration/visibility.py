"""Free-space consistency: does a registered source scan put surfaces where the target's
beams passed through?

Overlap (``gicp.inlier_ratio``) asks how much of the source lands *on* the target; it cannot
tell a right pose of two scans that share little (sparse 16-beam scans 20 m apart) from a
wrong one that happens to put a few walls on walls. The target scan also says where there is
*nothing*: every beam crossed free space from the sensor to its return. A right pose puts no
source surface there (apart from things that moved); a wrong one -- a facade one block off,
a street turned onto a building row -- puts many. This is the visibility test of classic
map-merging and change-detection work, on the two scans alone.

How it is measured here: the target's returns are binned by direction from its sensor
(azimuth x elevation, ``FreeSpaceConfig``), each bin keeping its *nearest* return, so a bin
that mixes a pole and the wall behind it counts only the pole's range as seen-through. A source
structure voxel (non-horizontal surface: ground lands on ground after any levelled pose) moved
into the target frame *violates* free space when it lies in a bin with a return and is nearer
than that return by more than ``margin + relative_margin * range``. Bins without a return (sky,
beyond range, between the beams of a sparse sensor) say nothing and are not counted. The score is
the violating fraction of the counted voxels, taken both ways (source into target and target
into source) and the larger kept, since either scan's free space can be broken.

The beams are traced from each cloud's ``PreparedCloud.origin``: the origin of the scan's
frame for KITTI-layout and simulated scans; a scan that was moved must say where its sensor went.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gicp import PreparedCloud


@dataclass(frozen=True)
class FreeSpaceConfig:
    azimuth_deg: float = 1.0         # bin width; ~0.35 m at 20 m
    elevation_deg: float = 1.0       # bins between a sparse sensor's beams stay empty (not counted)
    margin: float = 1.0              # m a source voxel must lie in front of the nearest return
    relative_margin: float = 0.05    # ... plus this fraction of that return's range (bin width, noise)
    min_range: float = 1.0           # m; nearer moved voxels are not counted (the sensor itself)
    # Fewer counted voxels say too little: that way is "not measured" (NaN). Not varied: right
    # loop poses count thousands (64-beam) to hundreds (16-beam 20 m apart).
    min_counted: int = 50


def _bins(points: np.ndarray, config: FreeSpaceConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """Each point's direction bin, its range, and the number of bins."""
    r = np.linalg.norm(points, axis=1)
    az = np.arctan2(points[:, 1], points[:, 0]) + np.pi                    # [0, 2 pi]
    el = np.arcsin(np.clip(points[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0)) + np.pi / 2   # [0, pi]
    cols = int(np.ceil(360.0 / config.azimuth_deg))
    rows = int(np.ceil(180.0 / config.elevation_deg)) + 1
    col = np.floor(np.degrees(az) / config.azimuth_deg).astype(np.int64) % cols
    row = np.floor(np.degrees(el) / config.elevation_deg).astype(np.int64)
    return row * cols + col, r, rows * cols


def nearest_return_image(points: np.ndarray, config: FreeSpaceConfig = FreeSpaceConfig()) -> np.ndarray:
    """(bins,) range of the nearest return per direction bin, inf where there is none."""
    b, r, n = _bins(np.asarray(points, np.float64), config)
    image = np.full(n, np.inf)
    np.minimum.at(image, b, r)
    return image


def violation_fraction(points: np.ndarray, T: np.ndarray, target_points: np.ndarray,
                       target_origin: np.ndarray | None = None,
                       config: FreeSpaceConfig = FreeSpaceConfig()) -> tuple[float, int]:
    """Of ``points`` moved by ``T`` into the target frame, the fraction inside the free space
    the target's returns ``target_points`` saw from ``target_origin``, and how many were
    counted; NaN when fewer than ``config.min_counted`` were (or ``T`` is not finite)."""
    origin = np.zeros(3) if target_origin is None else np.asarray(target_origin, np.float64)
    if not np.all(np.isfinite(T)):
        return float("nan"), 0
    moved = np.asarray(points, np.float64) @ T[:3, :3].T + (T[:3, 3] - origin)
    moved = moved[np.all(np.isfinite(moved), axis=1)]
    image = nearest_return_image(np.asarray(target_points, np.float64) - origin, config)
    b, r, _ = _bins(moved, config)
    seen = image[b]
    counted = np.isfinite(seen) & (r >= config.min_range)
    seen = np.where(counted, seen, 0.0)
    violates = counted & (r < seen - (config.margin + config.relative_margin * seen))
    n = int(counted.sum())
    return (float(violates.sum()) / n if n >= config.min_counted else float("nan")), n


def free_space_violation(source: PreparedCloud, target: PreparedCloud, T: np.ndarray,
                         config: FreeSpaceConfig = FreeSpaceConfig()) -> float:
    """The larger of the two ways' violating fractions (module docstring): 0 for a pose that
    puts no surface where the other scan saw through, towards 1 for one that contradicts it;
    NaN when neither way counted enough voxels (nothing to say: verification ignores it)."""
    if not np.all(np.isfinite(T)):
        return float("nan")
    forward, _ = violation_fraction(source.structure_points(), T, target.points, target.origin, config)
    backward, _ = violation_fraction(target.structure_points(), np.linalg.inv(T), source.points, source.origin, config)
    return float(np.nanmax([forward, backward])) if np.isfinite([forward, backward]).any() else float("nan")

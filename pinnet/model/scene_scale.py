"""Scene-scale normalisation for ``describe`` (ours, not the paper's).

A learned local descriptor is not scale-invariant: KPConv radii, the keypoint groups and the
transformer's distance embeddings are all in metres, and the network only ever saw outdoor
streets. A courtyard, a corridor or a warehouse aisle is several times smaller; at the
trained voxel sizes it leaves a third as many sparse points, each summarising a large part
of the scene, and the descriptors stop matching (bench/scene_scale.py measures it).

``describe`` therefore measures how large the scene is and, when it is smaller than the
scenes the network was trained on, magnifies the cloud by 1 / s before the network sees it
and maps keypoints (x s) and covariances (x s^2) back to metres afterwards. Descriptors,
scores and normals are unchanged by the mapping. Scenes of training size are untouched
(s = 1), so outdoor scans describe exactly as before.

The extent is the median horizontal distance of the occupied voxels (one first-level voxel
each, so point density does not weigh in) from their centroid. Unlike the range from the
sensor, it does not change when a cloud is translated, so a moved copy of a scan gets the
same scale as the scan.
"""

from __future__ import annotations

import numpy as np

__all__ = ["scene_extent", "scene_scale_for"]


def scene_extent(points: np.ndarray, voxel: float) -> float:
    """Median horizontal distance (m) of the occupied ``voxel`` cells of (N, 3) points from
    their centroid; 0.0 for an empty cloud."""
    xy = np.asarray(points)[:, :2]
    if len(xy) == 0:
        return 0.0
    ij = np.floor(xy * np.float32(1.0 / voxel)).astype(np.int64)
    # One int64 key per cell: a 1-D unique is ~10x faster than np.unique(axis=0).
    keys = np.unique((ij[:, 0] << 32) | (ij[:, 1] & 0xFFFFFFFF))
    cells = np.stack([keys >> 32, (keys & 0xFFFFFFFF).astype(np.uint32).astype(np.int32)], axis=1)
    centres = (cells + 0.5) * voxel
    return float(np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))


def scene_scale_for(points: np.ndarray, voxel: float, reference_extent: float, min_scale: float) -> float:
    """The factor s in [min_scale, 1] that brings a scene's extent up to ``reference_extent``:
    s = extent / reference_extent, 1 for scenes at least that large."""
    extent = scene_extent(points, voxel)
    if not np.isfinite(extent) or extent <= 0.0:
        return 1.0
    return float(np.clip(extent / reference_extent, min_scale, 1.0))

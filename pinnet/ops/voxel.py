"""Voxel-grid subsampling: one barycentre per occupied voxel (KPConv / GeoTransformer style).

Backend choice. Measured on a real KITTI HDL-64E scan (123.8k points after a 60 m crop),
``torch.set_num_threads(2)``, medians of a quiet run of bench/ops_speed.py (round-robin, one
process):

                                       voxel 0.3 m (19.6k out)   voxel 0.6 m (8.1k out)
    this module (torch, + inverse)            4.0 ms                   3.9 ms
    small_gicp voxelgrid_sampling, 1 thread   6.7 ms                   6.2 ms
    small_gicp, 2 threads                     4.0 ms                   3.5 ms  -> 19,699 / 8,235
        points: its parallel version merges voxels per thread chunk, so some come out twice
    open3d legacy voxel_down_sample           5.2 ms                   3.3 ms  -> 19,657 / 8,049
        points: its grid is anchored at the cloud's min bound, so voxels move with the extent
    open3d tensor voxel_down_sample          17.3 ms                  15.0 ms
    open3d.ml voxel_pooling                   5.5 ms                   3.6 ms  (no inverse)

The torch version is as fast as the fastest *exact* alternative, is deterministic, is anchored
at the origin (a translation by a multiple of the voxel size keeps every voxel), gives the
inverse index for free and avoids a float64 round trip through numpy. So it is the only
implementation here; the others are compared in the bench.
"""

from __future__ import annotations

from typing import Literal, overload

import torch
from torch import Tensor

__all__ = ["voxel_subsample", "voxel_keys"]


def voxel_keys(points: Tensor, voxel_size: float) -> Tensor:
    """One integer key per point; equal keys <=> same voxel, key order = (ix, iy, iz) order.

    Voxel ``(ix, iy, iz)`` holds the points with ``floor(p / voxel_size) == (ix, iy, iz)``.
    Keys are int32 when the occupied box allows it: sorting int32 keys measured 2.0 ms against
    2.8 ms for int64 on 124k points.
    """
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if len(points) == 0:
        return torch.empty(0, dtype=torch.int64, device=points.device)
    coords = torch.floor(points / voxel_size).to(torch.int64)
    coords -= coords.min(dim=0).values
    dims = (coords.max(dim=0).values + 1).tolist()
    volume = dims[0] * dims[1] * dims[2]  # Python int: no silent overflow
    if volume >= 2**63:
        raise ValueError("point cloud extent / voxel_size too large for 64-bit voxel keys")
    key = (coords[:, 0] * dims[1] + coords[:, 1]) * dims[2] + coords[:, 2]
    return key.to(torch.int32) if volume < 2**31 else key


@overload
def voxel_subsample(
    points: Tensor, voxel_size: float, *, return_inverse: Literal[False] = ...
) -> Tensor: ...
@overload
def voxel_subsample(
    points: Tensor, voxel_size: float, *, return_inverse: Literal[True]
) -> tuple[Tensor, Tensor]: ...
def voxel_subsample(
    points: Tensor, voxel_size: float, *, return_inverse: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    """Barycentre of the points in each occupied voxel.

    Args:
        points: (N, 3) float tensor, any device.
        voxel_size: edge length of the cubic voxels; the grid is anchored at the origin.
        return_inverse: also return, for every input point, the row of its voxel.

    Returns:
        ``centroids`` (M, 3) with the dtype of ``points``, sorted by voxel (ix, then iy, then
        iz), so the output does not depend on the input order; with ``return_inverse`` also
        ``inverse`` (N,) int64 with values in [0, M): ``centroids[inverse[i]]`` is the voxel of
        point i. Pool features with ``torch.zeros(M, C).index_add_(0, inverse, feats)``.
    """
    key = voxel_keys(points, voxel_size)
    if len(points) == 0:
        empty = points.new_empty((0, 3))
        return (empty, key) if return_inverse else empty
    _, inverse, counts = torch.unique(key, sorted=True, return_inverse=True, return_counts=True)
    num_voxels = len(counts)
    # Sum offsets from each point's voxel corner rather than raw coordinates: the summands are
    # in [0, voxel_size), so float32 rounding of the sum is ~1e-8 m instead of ~1e-5 m at 60 m,
    # and the result barely depends on summation (= input) order. Same cost as a plain sum;
    # float64 accumulation cost 2.1 ms against 1.2 ms.
    corner = torch.floor(points / voxel_size) * voxel_size
    offset_sum = points.new_zeros((num_voxels, 3)).index_add_(0, inverse, points - corner)
    # All points of a voxel share the same corner, so any one of them gives the voxel's corner.
    voxel_corner = points.new_empty((num_voxels, 3)).index_copy_(0, inverse, corner)
    centroids = voxel_corner + offset_sum / counts.unsqueeze(1).to(points.dtype)
    return (centroids, inverse) if return_inverse else centroids

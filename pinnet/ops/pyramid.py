"""Multi-level point pyramid with precomputed neighbour indices, as consumed by KPConv-FPN.

Level 0 is the input voxelised at ``first_voxel``; level l+1 is level l voxelised at twice its
voxel size (barycentres of barycentres, as KPConv/GeoTransformer do: cheaper than re-voxelising
the raw cloud, and every level-l point then lies in exactly one level-(l+1) voxel).

Per level l (radius r_l = radius_factor * voxel_l, K_l = max_neighbors[l]):
  neighbors[l]  (N_l, K_l)      level l -> level l within r_l (KPConv convolution), shadow N_l
  pooling[l]    (N_l+1, K_l)    level l+1 -> level l within r_l (strided KPConv / max pool),
                                shadow N_l; l < L-1
  upsampling[l] (N_l,)          level l -> nearest level-(l+1) point (FPN decoder); l < L-1
  voxel_inverse[l] (N_{l-1},)   voxel of each level-(l-1) point in level l (raw input for l=0)

Defaults, measured on a real KITTI scan (60 m crop, first voxel 0.3 m): neighbours within
2.5 voxels (KPConv's conv radius) number p50 16 / 19 / 21 / 23 and p90 29 / 31 / 32 / 33 on
levels 0..3; K = 32 keeps the full neighbourhood for 90-94 % of points. The APIS.md section 10
prototype found K = 16-24 enough at 0.6 m, so the default is K = 24 (~p75) and the bench
prints the truncated fraction (K=24: 19 / 26 / 30 / 40 % of the neighbourhoods lose their
farthest points) so the network can choose. Cost, 2 threads, 4 levels (bench/ops_speed.py):
first voxel 0.3 m 46 ms with pykdtree (66 ms scipy), 0.6 m 20 ms (32 ms); level 0 is ~2/3 of
it, and its radius query (15-23 ms at 0.3 m) is the largest single step.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from .neighbors import Backend, KDTree
from .voxel import voxel_subsample

__all__ = ["Pyramid", "build_pyramid"]


@dataclass
class Pyramid:
    """Points and neighbour indices per level; see the module docstring for shapes."""

    points: list[Tensor]
    neighbors: list[Tensor]
    pooling: list[Tensor]
    upsampling: list[Tensor]
    voxel_inverse: list[Tensor]
    voxel_sizes: list[float]
    radii: list[float]
    # Wall time of each step in ms, keys like "L0/voxel", "L0/tree", "L0/neighbors",
    # "L0/pooling", "L0/upsampling" and "total": makes the per-level cost visible.
    timings_ms: dict[str, float] = field(default_factory=dict)
    # The k-d tree of each level, for later queries (keypoint grouping, covariances).
    trees: list[KDTree] = field(default_factory=list, repr=False)

    @property
    def num_levels(self) -> int:
        return len(self.points)

    @property
    def lengths(self) -> list[int]:
        return [len(p) for p in self.points]

    def to(self, device: torch.device | str) -> Pyramid:
        """Copy of the tensors on ``device`` (trees stay on the CPU)."""

        def move(xs: list[Tensor]) -> list[Tensor]:
            return [x.to(device) for x in xs]

        return replace(
            self,
            points=move(self.points),
            neighbors=move(self.neighbors),
            pooling=move(self.pooling),
            upsampling=move(self.upsampling),
            voxel_inverse=move(self.voxel_inverse),
        )


def build_pyramid(
    points: Tensor,
    first_voxel: float,
    num_levels: int = 4,
    *,
    radius_factor: float = 2.5,
    max_neighbors: int | Sequence[int] = 24,
    backend: Backend = "auto",
) -> Pyramid:
    """Voxelise ``points`` (N, 3) into ``num_levels`` levels and precompute all indices.

    Args:
        points: (N, 3) float tensor (raw scan, already cropped).
        first_voxel: voxel size of level 0 (paper: 0.3 m); doubled per level.
        num_levels: number of levels L >= 1.
        radius_factor: neighbour radius of level l = radius_factor * voxel size of level l.
        max_neighbors: K per level (one int for all levels, or a sequence of L ints).
        backend: k-d tree backend (see neighbors.py).
    """
    if num_levels < 1:
        raise ValueError(f"num_levels must be >= 1, got {num_levels}")
    limits = [max_neighbors] * num_levels if isinstance(max_neighbors, int) else list(max_neighbors)
    if len(limits) != num_levels:
        raise ValueError(f"need {num_levels} neighbour limits, got {len(limits)}")
    timings: dict[str, float] = {}
    clock = time.perf_counter
    start = clock()

    def timed(key: str, fn, *args, **kwargs):
        t = clock()
        out = fn(*args, **kwargs)
        timings[key] = (clock() - t) * 1e3
        return out

    voxel_sizes = [first_voxel * 2.0**level for level in range(num_levels)]
    radii = [radius_factor * v for v in voxel_sizes]
    levels: list[Tensor] = []
    inverses: list[Tensor] = []
    trees: list[KDTree] = []
    previous = points
    for level, voxel in enumerate(voxel_sizes):
        sub, inv = timed(f"L{level}/voxel", voxel_subsample, previous, voxel, return_inverse=True)
        levels.append(sub)
        inverses.append(inv)
        trees.append(timed(f"L{level}/tree", KDTree, sub, backend))
        previous = sub

    neighbors, pooling, upsampling = [], [], []
    for level in range(num_levels):
        tree, radius, k = trees[level], radii[level], limits[level]
        neighbors.append(timed(f"L{level}/neighbors", tree.radius, levels[level], radius, k))
        if level + 1 < num_levels:
            coarse = levels[level + 1]
            pooling.append(timed(f"L{level}/pooling", tree.radius, coarse, radius, k))
            upsampling.append(
                timed(f"L{level}/upsampling", trees[level + 1].nearest, levels[level])
            )
    timings["total"] = (clock() - start) * 1e3
    return Pyramid(
        points=levels,
        neighbors=neighbors,
        pooling=pooling,
        upsampling=upsampling,
        voxel_inverse=inverses,
        voxel_sizes=voxel_sizes,
        radii=radii,
        timings_ms=timings,
        trees=trees,
    )

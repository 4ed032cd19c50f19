"""k-nearest and fixed-radius neighbour indices as torch tensors, from a k-d tree.

Conventions (KPConv): results are (M, K) int64 indices into the support, nearest first; a
missing slot (fewer than K support points, or none left within the radius) holds the shadow
index ``len(support)``, so callers pad the support with one extra row (far-away point, zero
feature) and gather without masking. Distances are Euclidean, float32, ``inf`` in missing slots.

Backend choice. Real KITTI scan, 60 m crop, first voxel 0.3 m, 2 threads, tree build + query,
median of a quiet run of bench/ops_speed.py (alternatives run round-robin in one process;
rows marked * come from an earlier exploratory run with K=32, same machine):

    query (queries -> support)                scipy cKDTree  pykdtree 1.4.3  open3d.ml knn_search
    radius 0.75 m, K=24, L0 -> L0 (19.6k)        22.3 ms        15.7 ms        25.6 ms (+ mask)
    radius 0.75 m, K=24, L1 (8.1k) -> L0         12.8 ms         7.2 ms        13.0 ms
    1-NN, L0 -> L1 (upsampling)                   9.9 ms         2.8 ms         5.0 ms
    k=20, 1k keypoints -> L0 (covariances) *      5.9 ms         2.8 ms         8.1 ms
    k=20, 1k keypoints -> raw 124k points *      19.8 ms         9.8 ms        30.5 ms
    k=128, 1k keypoints -> L0 (2k-NN grouping) * 16.4 ms         9.6 ms        12.6 ms
    whole 4-level pyramid, first voxel 0.3 m     65.8 ms        45.6 ms
    whole 4-level pyramid, first voxel 0.6 m     32.3 ms        20.0 ms

open3d.ml ``radius_search`` finds all neighbours in 18 ms at L0, but returns them unsorted in
a ragged layout; sorting + packing them to (M, K) nearest-first took another 28 ms, so it is not
offered. torch.cdist + topk took 82 ms already for 3k x 3k points. pykdtree is the fastest
everywhere (it builds a 20k tree in 1.0 ms against 2.4 ms and its query loop is leaner), so
``"auto"`` uses it when installed and falls back to scipy (a core dependency), which returns
the same indices (both are exact) and the same shadow convention. scipy's ``workers=2`` beat
``workers=1`` at every level size (19.6 vs 32.5 ms at L0, 1.1 vs 1.6 ms for 1k points).
pykdtree ships its own libgomp next to torch's; alternating it with torch ops showed no
slowdown of either (voxelisation after a pykdtree query 3.8-7.3 ms, after scipy 3.9-12.6 ms).
"""

from __future__ import annotations

import importlib.util
import math
from typing import Literal

import numpy as np
import torch
from torch import Tensor

__all__ = ["Backend", "KDTree", "available_backends", "knn", "radius_neighbors"]

Backend = Literal["auto", "scipy", "pykdtree"]


def available_backends() -> tuple[str, ...]:
    """Installed k-d tree backends, fastest first."""
    found = ["pykdtree"] if importlib.util.find_spec("pykdtree") is not None else []
    return (*found, "scipy")


def _as_numpy_points(points: Tensor) -> np.ndarray:
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    return np.ascontiguousarray(points.detach().to("cpu", torch.float32).numpy())


class KDTree:
    """A k-d tree over one support cloud, built once and queried many times.

    Args:
        support: (N, 3) float tensor (any device; the tree lives on the CPU and results come
            back on the support's device).
        backend: "auto" (pykdtree if installed, else scipy), "scipy" or "pykdtree".
        workers: threads for scipy queries; default ``torch.get_num_threads()``. pykdtree
            uses OpenMP (``OMP_NUM_THREADS``).
    """

    def __init__(self, support: Tensor, backend: Backend = "auto", workers: int | None = None):
        if backend == "auto":
            backend = available_backends()[0]  # type: ignore[assignment]
        if backend not in ("scipy", "pykdtree"):
            raise ValueError(f"unknown backend {backend!r}")
        self.points = support
        self.backend: str = backend
        self.workers = workers
        self._np = _as_numpy_points(support)
        self._tree = None
        if len(self._np) == 0:
            return
        if backend == "pykdtree":
            from pykdtree.kdtree import KDTree as _PyKDTree

            self._tree = _PyKDTree(self._np, leafsize=16)
        else:
            from scipy.spatial import cKDTree

            # Unbalanced, non-compact nodes: builds in 2.4 ms against 4.2 ms (20k points),
            # queries equally fast.
            self._tree = cKDTree(self._np, leafsize=16, balanced_tree=False, compact_nodes=False)

    def __len__(self) -> int:
        return len(self._np)

    def knn(
        self, queries: Tensor, k: int, *, max_radius: float | None = None
    ) -> tuple[Tensor, Tensor]:
        """The k nearest support points of each query, optionally only those within max_radius.

        Returns ``(distances, indices)``: (M, k) float32 and (M, k) int64, nearest first;
        missing slots hold ``inf`` / the shadow index ``len(self)``. Points exactly at
        ``max_radius`` may or may not count (backend-defined tie).
        """
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        q = _as_numpy_points(queries)
        n, m = len(self), len(q)
        device = self.points.device
        k_eff = min(k, n)
        if m == 0 or k_eff == 0:
            dist = np.full((m, k), np.inf, dtype=np.float32)
            idx = np.full((m, k), n, dtype=np.int64)
        else:
            bound = math.inf if max_radius is None else float(max_radius)
            if self.backend == "pykdtree":
                d, i = self._tree.query(  # type: ignore[union-attr]
                    q, k=k_eff, distance_upper_bound=None if max_radius is None else bound
                )
            else:
                workers = self.workers if self.workers is not None else torch.get_num_threads()
                d, i = self._tree.query(  # type: ignore[union-attr]
                    q, k=k_eff, distance_upper_bound=bound, workers=workers
                )
            # Both backends squeeze the k axis when k == 1 and report a missing slot as index n.
            dist = d.reshape(m, k_eff).astype(np.float32, copy=False)
            idx = i.reshape(m, k_eff).astype(np.int64, copy=False)  # pykdtree gives uint32
            if k_eff < k:  # fewer support points than k: pad with shadow slots
                dist = np.pad(dist, ((0, 0), (0, k - k_eff)), constant_values=np.inf)
                idx = np.pad(idx, ((0, 0), (0, k - k_eff)), constant_values=n)
        return torch.from_numpy(dist).to(device), torch.from_numpy(idx).to(device)

    def radius(self, queries: Tensor, radius: float, max_neighbors: int) -> Tensor:
        """The (at most) max_neighbors nearest support points within radius: (M, K) int64."""
        return self.knn(queries, max_neighbors, max_radius=radius)[1]

    def nearest(self, queries: Tensor) -> Tensor:
        """Index of the nearest support point of each query: (M,) int64 (shadow if empty)."""
        return self.knn(queries, 1)[1][:, 0]


def knn(
    queries: Tensor,
    support: Tensor,
    k: int,
    *,
    max_radius: float | None = None,
    backend: Backend = "auto",
) -> tuple[Tensor, Tensor]:
    """One-shot :meth:`KDTree.knn`; build a :class:`KDTree` yourself to reuse it."""
    return KDTree(support, backend).knn(queries, k, max_radius=max_radius)


def radius_neighbors(
    queries: Tensor,
    support: Tensor,
    radius: float,
    max_neighbors: int,
    *,
    backend: Backend = "auto",
) -> Tensor:
    """One-shot :meth:`KDTree.radius`: (M, max_neighbors) int64, shadow index len(support)."""
    return KDTree(support, backend).radius(queries, radius, max_neighbors)

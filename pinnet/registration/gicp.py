"""GICP refinement with small-gicp, on clouds prepared once and reused.

:class:`PreparedCloud` holds a voxel-downsampled scan with its per-point covariances and
k-d tree, built once per scan (``prepare_cloud``): a map server keeps one per keyframe and
reuses it as the target of every query, so a verification costs only the ``align`` call
(APIS.md §2: 23.5 ms with precomputed covariances against 62 ms with them rebuilt).

Defaults, measured on 20 simulated HDL-64 loop pairs from coarse (clique + SVD) poses up to
0.25 m / 2.3 deg off: a 0.4 m voxel (~14k points per scan) converged every pair to ~1 mm /
0.003 deg like 0.3 m (19k points) did, in about half the time; one GICP stage at 1.0 m gave
the same poses as two or three (2.0 -> 1.0 -> 0.5 m) at less cost, so it is the default,
and :func:`gicp_refine` still takes several stages (each from where the last ended) for
coarser initial poses. ``num_threads = 1``: on the shared 2-core machines, 2 threads made
``align`` 4x *slower* (80-92 ms against 18-26 ms) whenever the cores were oversubscribed; a
map server verifying many candidates parallelises over candidates instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import small_gicp

from pinnet.datasets.returns import real_returns


@dataclass(frozen=True)
class GicpConfig:
    voxel: float = 0.4                       # m, downsampling of the dense clouds
    num_neighbors: int = 20                  # covariance estimation (APIS.md §2 used 20)
    max_correspondence_distances: tuple[float, ...] = (1.0,)   # m, one GICP stage each
    max_iterations: int = 30
    num_threads: int = 1   # 2 threads ran 4x slower than 1 on the shared, oversubscribed 2 cores


# A voxel is "structure" unless its local surface is horizontal: |normal_z| >= 0.9 (within
# ~26 deg of vertical, in the sensor frame of a ground robot) is road, terrain or a roof.
# Ground voxels find a neighbour after *any* alignment that levels the ground, which GICP
# always does, so they carry no evidence that two scans show the same place. Measured on
# validation worlds 100-139 (HDL-64, 0.5 m radius, 758 wrongly posed registrations, 529
# correct loop registrations): over all voxels the two overlap (wrong up to 0.589, correct
# down to 0.452; 22 wrong above 0.45); over structure voxels they do not (wrong at most 0.425,
# correct at least 0.495).
HORIZONTAL_NORMAL_Z = 0.9
MIN_STRUCTURE_POINTS = 200   # fewer (an open field): the inlier ratio falls back to all voxels


@dataclass
class PreparedCloud:
    """A scan ready for GICP: downsampled points (scan frame), covariances, k-d tree."""

    points: np.ndarray               # (N, 3) float64, the downsampled points
    cloud: small_gicp.PointCloud     # same points with covariances
    tree: small_gicp.KdTree
    voxel: float
    structure: np.ndarray            # (N,) bool, voxels whose surface is not horizontal
    # Where the sensor was, in the scan's frame: the origin for a scan as the sensor gave it;
    # set it when a scan has been moved (visibility.py traces the beams from here).
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __len__(self) -> int:
        return len(self.points)

    def structure_points(self) -> np.ndarray:
        """The structure voxels, or all of them when there are fewer than MIN_STRUCTURE_POINTS
        (an open field): what overlap and free space are judged on."""
        return self.points[self.structure] if self.structure.sum() >= MIN_STRUCTURE_POINTS else self.points


def prepare_cloud(points: np.ndarray, voxel: float = GicpConfig.voxel,
                  num_neighbors: int = GicpConfig.num_neighbors,
                  num_threads: int = GicpConfig.num_threads) -> PreparedCloud:
    """Downsample a scan (N, 3|4), estimate covariances and build the k-d tree, once."""
    pts = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    if len(pts) == 0 or not np.all(np.isfinite(pts)):
        raise ValueError("prepare_cloud needs a non-empty, finite (N, 3|4) point array")
    pts = pts[real_returns(pts)]
    if len(pts) == 0:
        raise ValueError("prepare_cloud: every point is at the origin (no returns)")
    cloud, tree = small_gicp.preprocess_points(pts, downsampling_resolution=float(voxel),
                                               num_neighbors=int(num_neighbors), num_threads=int(num_threads))
    covs = np.asarray(cloud.covs())[:, :3, :3]
    normal_z = np.linalg.eigh(covs)[1][:, 2, 0]          # z of the smallest-eigenvalue eigenvector
    return PreparedCloud(np.asarray(cloud.points())[:, :3].copy(), cloud, tree, float(voxel),
                         np.abs(normal_z) < HORIZONTAL_NORMAL_Z)


@dataclass(frozen=True)
class GicpResult:
    T: np.ndarray           # (4, 4) target-from-source after the last stage
    H: np.ndarray           # (6, 6) small-gicp Gauss-Newton Hessian at T, [rot, trans], raw
    b: np.ndarray           # (6,) gradient at T
    error: float            # small-gicp's summed GICP cost at T
    num_inliers: int        # source points with a target correspondence in the last stage
    converged: bool
    iterations: int         # over all stages


def gicp_refine(source: PreparedCloud, target: PreparedCloud, T_init: np.ndarray,
                cfg: GicpConfig = GicpConfig()) -> GicpResult:
    """Refine target-from-source ``T_init`` by GICP, stage by stage (see the module docstring)."""
    T = np.asarray(T_init, dtype=np.float64)
    iters = 0
    r = None
    for dist in cfg.max_correspondence_distances:
        r = small_gicp.align(target.cloud, source.cloud, target.tree, init_T_target_source=T,
                             registration_type="GICP", max_correspondence_distance=float(dist),
                             num_threads=cfg.num_threads, max_iterations=cfg.max_iterations)
        T = np.asarray(r.T_target_source, dtype=np.float64)
        iters += int(r.iterations)
    if r is None:
        raise ValueError("GicpConfig.max_correspondence_distances is empty")
    return GicpResult(T, np.asarray(r.H, np.float64).copy(), np.asarray(r.b, np.float64).copy(), float(r.error),
                      int(r.num_inliers), bool(r.converged), iters)


def inlier_ratio(source: PreparedCloud, target: PreparedCloud, T: np.ndarray, radius: float,
                 structure_only: bool = True, num_threads: int = GicpConfig.num_threads) -> float:
    """Fraction of the source's downsampled points with a target point within ``radius`` after T.

    ``structure_only``: count only the source's non-horizontal voxels (see
    ``HORIZONTAL_NORMAL_Z``), unless it has fewer than ``MIN_STRUCTURE_POINTS`` of them.
    """
    pts = source.structure_points() if structure_only else source.points
    if len(pts) == 0:
        return 0.0
    moved = pts @ T[:3, :3].T + T[:3, 3]
    _, sq = target.tree.batch_nearest_neighbor_search(moved, num_threads=num_threads)
    sq = np.asarray(sq, np.float64).reshape(-1)
    return float(np.mean(sq <= radius * radius))

"""FPFH (Rusu et al., ICRA 2009) as a handcrafted :class:`~pinnet.description.Describer`, and the
classic open3d FPFH + RANSAC + ICP registration it is usually paired with (the peer baseline).

Describer
    1. Optional range crop, then a voxel grid (``voxel``, 0.5 m) -- the keypoint candidates.
    2. Per point, the covariance of its ``normal_neighbors`` (20) nearest neighbours
       (open3d ``estimate_covariances``): normal = smallest eigenvector, oriented towards the
       sensor (the origin) so both scans of a pair pick the same sign -- FPFH's Darboux
       frame depends on it; curvature = lambda_min / (lambda_0 + lambda_1 + lambda_2).
    3. FPFH (33 bins) with a hybrid search of ``feature_radius`` (2.5 m, 5 voxels) and at
       most ``feature_max_nn`` (100) neighbours, through open3d's tensor API (measured on a
       64-beam sim scan, 10.9k voxels: 44 ms, against ~150 ms for the legacy call on 2.7k).
    4. Scores: the curvature. Planar points (road, facades) have near-identical FPFH
       histograms and curvature ~0; corners, poles and vegetation are the distinctive ones.
       The ``max_keypoints`` (1000) highest-scoring points are kept: on 40 simulated HDL-64
       loop pairs (mutual matches + clique) 700, 1000, 1500 and 2000 keypoints all gave a
       usable coarse pose for 40/40 pairs and 3000 for 36/40 (more flat, look-alike points),
       while the matcher's m x n work grows as the square; 1000 keeps D at 4 MB.
    5. Descriptors L2-normalised (FPFH bins sum to 300 per point; the norm varies with the
       histogram's peakiness, so normalising makes D_ij comparable to the learned ones).

Baseline
    :func:`fpfh_ransac_icp`: open3d ``registration_ransac_based_on_feature_matching`` with the
    usual edge-length and distance checkers, then point-to-plane ICP -- the pipeline the peer
    numbers (~0.02 m / 0.09 deg, ~230 ms per 64-beam loop pair) refer to. Every voxel is
    described (no keypoint cap), as in open3d's global-registration recipe; RANSAC runs up to
    100k iterations, which dominates its time (``bench/registration_speed.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pinnet.datasets.returns import real_returns
from pinnet.description import Description


@dataclass(frozen=True)
class FPFHConfig:
    voxel: float = 0.5               # m, keypoint candidates and feature support
    normal_neighbors: int = 20       # KNN for normals / covariances / curvature
    feature_radius: float = 2.5      # m, FPFH support (5 voxels)
    feature_max_nn: int = 100
    max_keypoints: int | None = 1000 # by score; None keeps every voxel
    max_range: float | None = None   # m, crop before anything else
    min_range: float = 0.0


def _legacy_cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def local_shape(cloud, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(normals oriented towards the origin, curvature, covariances) of a legacy open3d cloud."""
    import open3d as o3d

    cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(int(k)))
    C = np.asarray(cloud.covariances)
    lam, vec = np.linalg.eigh(C)                      # ascending eigenvalues
    normals = vec[:, :, 0]
    P = np.asarray(cloud.points)
    flip = np.einsum("ij,ij->i", normals, P) > 0      # towards the sensor: n . (0 - p) >= 0
    normals[flip] *= -1.0
    curvature = lam[:, 0] / np.maximum(lam.sum(1), 1e-12)
    return normals, curvature, C


def fpfh_features(cloud, radius: float, max_nn: int) -> np.ndarray:
    """(N, 33) raw FPFH of a legacy cloud that carries normals (tensor API: faster)."""
    import open3d as o3d

    t = o3d.t.geometry.PointCloud.from_legacy(cloud)
    return o3d.t.pipelines.registration.compute_fpfh_feature(t, max_nn=int(max_nn), radius=float(radius)).numpy()


@dataclass
class FPFHDescriber:
    """Handcrafted FPFH describer (see the module docstring); deterministic."""

    config: FPFHConfig = field(default_factory=FPFHConfig)
    name: str = "fpfh"

    def describe(self, points: np.ndarray) -> Description:
        import open3d as o3d

        cfg = self.config
        P = np.asarray(points)[:, :3].astype(np.float64)
        P = P[real_returns(P)]
        if cfg.max_range is not None or cfg.min_range > 0:
            r = np.linalg.norm(P, axis=1)
            P = P[(r >= cfg.min_range) & (r <= (cfg.max_range if cfg.max_range is not None else np.inf))]
        if len(P) < cfg.normal_neighbors:
            return _empty()
        cloud = _legacy_cloud(P).voxel_down_sample(cfg.voxel)
        if len(cloud.points) < cfg.normal_neighbors:
            return _empty()
        normals, curvature, cov = local_shape(cloud, cfg.normal_neighbors)
        cloud.normals = o3d.utility.Vector3dVector(normals)
        feats = fpfh_features(cloud, cfg.feature_radius, cfg.feature_max_nn)
        norm = np.linalg.norm(feats, axis=1, keepdims=True)
        valid = norm[:, 0] > 0                        # isolated points get an all-zero histogram
        desc = Description(np.asarray(cloud.points)[valid].astype(np.float32),
                           (feats[valid] / norm[valid]).astype(np.float32),
                           curvature[valid].astype(np.float32), normals[valid].astype(np.float32),
                           cov[valid].astype(np.float32))
        return desc if cfg.max_keypoints is None else desc.top(cfg.max_keypoints)


def _empty() -> Description:
    z = np.zeros((0, 3), np.float32)
    return Description(z, np.zeros((0, 33), np.float32), np.zeros(0, np.float32), z, np.zeros((0, 3, 3), np.float32))


@dataclass(frozen=True)
class FPFHRansacConfig:
    """The classic open3d pipeline's knobs (open3d's global-registration tutorial values, in m)."""

    describer: FPFHConfig = field(default_factory=lambda: FPFHConfig(max_keypoints=None))
    ransac_distance: float = 0.75            # 1.5 x voxel
    ransac_max_iteration: int = 100_000
    ransac_confidence: float = 0.999
    edge_length_check: float = 0.9
    mutual_filter: bool = True
    icp_voxel: float = 0.25                  # finer cloud for the point-to-plane ICP
    icp_distance: float = 0.5
    icp_max_iteration: int = 30
    seed: int = 0                            # open3d's global RNG (RANSAC), for repeatability


@dataclass(frozen=True)
class BaselineResult:
    T: np.ndarray              # (4, 4) target-from-source after ICP
    T_ransac: np.ndarray       # (4, 4) after RANSAC only
    ransac_fitness: float      # open3d's inlier fraction of the RANSAC model
    icp_fitness: float
    icp_rmse: float


def _fpfh_cloud(points: np.ndarray, cfg: FPFHConfig):
    """Voxel cloud with oriented normals and its open3d Feature (every voxel)."""
    import open3d as o3d

    P = np.asarray(points)[:, :3].astype(np.float64)
    cloud = _legacy_cloud(P[real_returns(P)]).voxel_down_sample(cfg.voxel)
    normals, _, _ = local_shape(cloud, cfg.normal_neighbors)
    cloud.normals = o3d.utility.Vector3dVector(normals)
    feat = o3d.pipelines.registration.Feature()
    feat.data = np.ascontiguousarray(fpfh_features(cloud, cfg.feature_radius, cfg.feature_max_nn).T)
    return cloud, feat


def fpfh_ransac_icp(source: np.ndarray, target: np.ndarray,
                    config: FPFHRansacConfig = FPFHRansacConfig()) -> BaselineResult:
    """Peer baseline: open3d FPFH + RANSAC (feature matching) + point-to-plane ICP."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    cfg = config
    o3d.utility.random.seed(cfg.seed)
    src, fs = _fpfh_cloud(source, cfg.describer)
    tgt, ft = _fpfh_cloud(target, cfg.describer)
    checkers = [reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length_check),
                reg.CorrespondenceCheckerBasedOnDistance(cfg.ransac_distance)]
    ran = reg.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, cfg.mutual_filter, cfg.ransac_distance,
        reg.TransformationEstimationPointToPoint(False), 3, checkers,
        reg.RANSACConvergenceCriteria(cfg.ransac_max_iteration, cfg.ransac_confidence))
    fine_s = _legacy_cloud(np.asarray(source)[:, :3]).voxel_down_sample(cfg.icp_voxel)
    fine_t = _legacy_cloud(np.asarray(target)[:, :3]).voxel_down_sample(cfg.icp_voxel)
    fine_t.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.describer.normal_neighbors))
    icp = reg.registration_icp(fine_s, fine_t, cfg.icp_distance, ran.transformation,
                               reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(max_iteration=cfg.icp_max_iteration))
    return BaselineResult(np.asarray(icp.transformation).copy(), np.asarray(ran.transformation).copy(),
                          float(ran.fitness), float(icp.fitness), float(icp.inlier_rmse))

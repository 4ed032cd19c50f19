"""Local covariances, normals and planarity of the k nearest points around query points.

PinNet (paper Sec. III-C) uses the covariance of the 20 nearest points of the cloud around each
keypoint twice: in the Mahalanobis distance d_ij = dp^T (S_i + S_j)^-1 dp, and through the
normal (eigenvector of the smallest eigenvalue) in the surface-angle embedding.

Cost (2 threads): for 1k keypoints the k=20 search dominates (2.8-5.9 ms against a 20k-point
L0 tree, 10-20 ms against the raw 124k-point scan, tree build included, see neighbors.py); the
gather, the covariance bmm and a float64 ``torch.linalg.eigh`` on (1000, 3, 3) take ~1.5 ms.
float64 eigh costs 1.1 ms against 1.0 ms in float32 (22 vs 21 ms for 20k matrices), so we take
the robust one. A closed-form 3x3 solver would only pay off for normals of whole levels.

Degenerate neighbourhoods: ``eigh`` of a rank-0/1/2 symmetric matrix is finite (LAPACK), so the
eigenvalues/normals never contain NaN; for collinear or coincident points the normal is just
*some* unit vector orthogonal to the line (or any unit vector). The covariance handed to the
Mahalanobis distance is regularised GICP-style, in its eigenbasis:

    lambda_i' = max(lambda_i, eps_rel * lambda_max + eps_abs)

so it is always positive definite with condition number <= 1 / eps_rel (plus an absolute floor
for all-coincident points), and (S_i + S_j) can be inverted safely. The raw eigenvalues are
returned unregularised (clamped at 0) for features such as planarity.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .neighbors import Backend, KDTree

__all__ = ["LocalShape", "local_covariances", "orient_normals", "shape_from_neighborhoods"]


@dataclass(frozen=True)
class LocalShape:
    """Second-order shape of the neighbourhood of M query points (all float32 but neighbors).

    covariances: (M, 3, 3) regularised covariance (positive definite, see module docstring).
    eigenvalues: (M, 3) raw eigenvalues of the covariance, ascending, >= 0.
    eigenvectors: (M, 3, 3) matching unit eigenvectors as *columns*; column 0 is ``normals``.
    normals: (M, 3) unit normal, oriented towards the viewpoint (see ``orient_normals``).
    planarity: (M,) (l1 - l0) / l2 in [0, 1]: ~1 on a plane, ~0 on a line or an isotropic blob.
    neighbors: (M, k) int64 indices of the neighbourhood in the support (no shadow entries).
    """

    covariances: Tensor
    eigenvalues: Tensor
    eigenvectors: Tensor
    normals: Tensor
    planarity: Tensor
    neighbors: Tensor


def orient_normals(normals: Tensor, points: Tensor, viewpoint: Tensor | None) -> Tensor:
    """Flip normals to point towards ``viewpoint`` (the sensor), i.e. n . (v - p) >= 0.

    Why the sensor: a LiDAR only sees the side of a surface facing it, so "towards the sensor"
    is the physically consistent side, and it rotates with the scan (yaw augmentation keeps the
    sensor at the origin). With ``viewpoint=None``, or where n is orthogonal to the view ray,
    we fall back to n_z >= 0 (then n_x >= 0 ... only matters for exact ties), which is
    deterministic but not rotation-equivariant.
    """
    ref = normals.new_zeros(len(normals)) if viewpoint is None else (
        (viewpoint.to(points) - points) * normals
    ).sum(-1)
    for axis in (2, 0, 1):  # exact ties: canonical sign
        ref = torch.where(ref == 0, normals[:, axis], ref)
    return torch.where((ref < 0).unsqueeze(-1), -normals, normals)


def shape_from_neighborhoods(
    neighborhoods: Tensor,
    centers: Tensor,
    *,
    viewpoint: Tensor | Sequence[float] | None = (0.0, 0.0, 0.0),
    eps_rel: float = 1e-3,
    eps_abs: float = 1e-6,
    neighbors: Tensor | None = None,
) -> LocalShape:
    """Covariance/eigen analysis of given neighbourhoods (M, k, 3) around ``centers`` (M, 3).

    ``centers`` only orient the normals; the covariance is about the neighbourhood mean
    (maximum-likelihood estimate, divided by k). ``eps_rel`` and ``eps_abs`` (m^2; 1e-6 is
    (1 mm)^2) set the eigenvalue floor of the regularised covariance.
    """
    if neighborhoods.ndim != 3 or neighborhoods.shape[-1] != 3:
        raise ValueError(f"neighborhoods must be (M, k, 3), got {tuple(neighborhoods.shape)}")
    m, k, _ = neighborhoods.shape
    if k == 0:
        raise ValueError("empty neighbourhoods")
    centred = neighborhoods - neighborhoods.mean(dim=1, keepdim=True)  # float32 is fine here
    cov = centred.transpose(1, 2) @ centred / k
    evals, evecs = torch.linalg.eigh(cov.double())  # ascending; columns are eigenvectors
    evals = evals.clamp(min=0.0)
    floor = eps_rel * evals[:, 2:] + eps_abs
    cov_reg = (evecs * torch.maximum(evals, floor).unsqueeze(1)) @ evecs.transpose(1, 2)
    planarity = (evals[:, 1] - evals[:, 0]) / (evals[:, 2] + 1e-30)  # 0/tiny = 0 when all zero
    vp = None if viewpoint is None else torch.as_tensor(viewpoint, dtype=centers.dtype)
    normals = orient_normals(evecs[:, :, 0].to(centers.dtype), centers, vp)
    evecs = evecs.to(centers.dtype)
    evecs[:, :, 0] = normals
    dtype = neighborhoods.dtype
    if neighbors is None:
        neighbors = torch.empty((m, 0), dtype=torch.int64, device=centers.device)
    return LocalShape(
        covariances=cov_reg.to(dtype),
        eigenvalues=evals.to(dtype),
        eigenvectors=evecs,
        normals=normals,
        planarity=planarity.to(dtype),
        neighbors=neighbors,
    )


def local_covariances(
    queries: Tensor,
    support: Tensor | KDTree,
    k: int = 20,
    *,
    viewpoint: Tensor | Sequence[float] | None = (0.0, 0.0, 0.0),
    eps_rel: float = 1e-3,
    eps_abs: float = 1e-6,
    backend: Backend = "auto",
) -> LocalShape:
    """Shape of the k nearest support points around each query (paper: k = 20).

    Args:
        queries: (M, 3) float tensor, e.g. keypoints.
        support: (N, 3) cloud, or a prebuilt :class:`KDTree` over it (reuse the pyramid's).
        k: neighbourhood size; clamped to N when the support is smaller (needs N >= 1).
        viewpoint: sensor position the normals face, in the cloud's frame (origin for a raw
            scan); ``None`` for the n_z >= 0 convention.
        eps_rel, eps_abs: eigenvalue floor of the regularised covariance (module docstring).
        backend: k-d tree backend when ``support`` is a tensor.
    """
    tree = support if isinstance(support, KDTree) else KDTree(support, backend)
    if len(tree) == 0:
        raise ValueError("support cloud is empty")
    k = min(k, len(tree))
    _, idx = tree.knn(queries, k)
    pts = tree.points.to(queries)
    hood = pts.index_select(0, idx.reshape(-1)).view(len(queries), k, 3)
    return shape_from_neighborhoods(
        hood, queries, viewpoint=viewpoint, eps_rel=eps_rel, eps_abs=eps_abs, neighbors=idx
    )

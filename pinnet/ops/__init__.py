"""Geometry ops for the PinNet network: voxel subsampling, neighbour indices, local covariances
and the KPConv-FPN level pyramid. CPU-first, vectorised torch (k-d trees from scipy/pykdtree).

Submodules, one job each: ``voxel``, ``neighbors``, ``covariance``, ``pyramid``.
The names below are resolved lazily (PEP 562), so ``import pinnet.ops`` imports neither torch
nor scipy; the first attribute access imports the submodule that defines it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pinnet._lazy import lazy_exports

_EXPORTS = {
    "voxel_subsample": "voxel",
    "voxel_keys": "voxel",
    "Backend": "neighbors",
    "KDTree": "neighbors",
    "available_backends": "neighbors",
    "knn": "neighbors",
    "radius_neighbors": "neighbors",
    "LocalShape": "covariance",
    "local_covariances": "covariance",
    "orient_normals": "covariance",
    "shape_from_neighborhoods": "covariance",
    "Pyramid": "pyramid",
    "build_pyramid": "pyramid",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from .covariance import LocalShape, local_covariances, orient_normals, shape_from_neighborhoods
    from .neighbors import Backend, KDTree, available_backends, knn, radius_neighbors
    from .pyramid import Pyramid, build_pyramid
    from .voxel import voxel_keys, voxel_subsample


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

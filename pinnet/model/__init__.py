"""The PinNet network: KPConv-FPN backbone, consistent keypoints, plane-based geometric
transformer (paper Sec. III), and its ``describe`` inference API.

Modules, one job each: ``config`` (PinNetConfig + presets), ``kpconv`` (rigid KPConv layer and
influence weights), ``backbone`` (KPConv-FPN), ``keypoints`` (consistent keypoint detection),
``embeddings`` (geometric pair embeddings and their interpolation tables), ``transformer``
(the attention layers), ``pinnet`` (the model, checkpoints, ``describe``). Names below load
lazily (PEP 562): ``import pinnet.model`` imports neither torch nor scipy.

Deviations from the paper, and why
----------------------------------
1. Presets: ``paper`` has the paper's sizes; the default ``cpu`` preset starts at a 0.6 m voxel
   (not 0.3 m), with KPConv-FPN channels 16 -> 32..256 (not 64 -> 128..1024) and K = 16-24
   neighbours, to describe an HDL-64E scan in <= 150 ms on 2 CPU cores (APIS.md section 10;
   bench/describe_speed.py). It therefore gives ~350 keypoints per 60 m-cropped scan instead
   of ~980; k = 64, d = 256, N_sa = 3 and the betas are the paper's.
2. Pyramid depth: 4 levels (keypoints from the 4th, 8x the first voxel), dense points from
   level 1 (the "first downsampled layer"); GeoTransformer's KITTI model has 5 stages.
3. KPConv kernel: a fixed, axis-aligned disposition (centre + 14 rhombic-dodecahedron vertices
   at 0.66 of the conv radius) instead of KPConv's optimised, randomly rotated one:
   deterministic and file-free. Conv radius 2.5 voxels, influence extent 2.0 voxels
   (GeoTransformer); aggregated features divided by the neighbour count (GeoTransformer).
4. Keypoint saliency: the paper defines none. A learned uncertainty sigma per keypoint
   (RSKDD-Net) is trained by the probabilistic Chamfer loss; score = 1 / sigma.
5. Keypoint pooling layer: max over the shared MLP's channels, then softmax over the k
   neighbours (RSKDD-Net's attentive aggregation); the paper only says "a pooling layer".
6. Triplet-angle embedding: mean over the 3 neighbours instead of GeoTransformer's max, so
   every embedding term is a function of one scalar per pair and can be tabulated.
7. The geometric embedding is never materialised: per-head tables over a grid of each scalar
   (one cell = 0.1 rad of the fastest sinusoid: 272 / 314 / 121 / 61 points for the
   Euclidean, Mahalanobis, triplet and normal terms), linearly interpolated through one
   sparse matrix per scan. Agreement with the literal formula (~2e-4 relative on the score
   terms, 2e-5 on the descriptors, gradients too) is tested in
   tests/test_model_attention_tables.py.
8. Surface angle: arccos |n_i . n_j| in [0, 90] deg (LiDAR normals are sign-ambiguous);
   ``normal_angle="signed"`` restores the paper's arccos(n_i . n_j) on sensor-facing normals.
9. Mahalanobis term: the distance sqrt(dp^T (S_i + S_j)^-1 dp), not the paper's quadratic form
   (``mahalanobis_form="quadratic"`` restores it): on real scans the quadratic form has a
   median of ~1200, so with beta_d = 1/4.8 92 % of the pairs would saturate any clamp a table
   can resolve, while the square root has the Euclidean distance's scale (median 35 vs 39 m).
   Clamped to [0, 150]; Euclidean distance clamped to [0, 130 m]. Covariances: GICP-style
   regularised (pinnet.ops, condition <= 1e3), of the 20 nearest points of the level-0
   (voxelised) cloud, reusing its k-d tree.
10. Multi-head attention scaled by 1/sqrt(d_h) (GeoTransformer), not 1/sqrt(d-bar); post-norm
    residual layers with a 2x ReLU feed-forward (GeoTransformer); a final linear layer to the
    256-d descriptor, then L2 normalisation. The paper writes one projection W^E of eps_ij
    into key space per layer: kept (``r_proj``), without bias (a bias cancels in the softmax).
11. No gradient through the embedding geometry (as in GeoTransformer); keypoint positions are
    trained by the Chamfer and transformation losses.
12. GroupNorm over the points of one scan (GeoTransformer) in the backbone; one scan per call.
13. Ablations (Table III): ``keypoint_detection=False`` feeds P-hat / F-hat to the transformer
    (the saliency head then reads F-hat); ``plane_embeddings=False`` keeps the Euclidean and
    triplet-angle terms only (GeoTransformer's embedding).
Loss-side choices and deviations are listed in pinnet/training/losses.py.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pinnet._lazy import lazy_exports

_EXPORTS = {
    "PinNetConfig": "config",
    "PRESETS": "config",
    "PinNet": "pinnet",
    "PinNetOutput": "pinnet",
    "DEFAULT_WEIGHTS": "pinnet",
    "CHECKPOINT_VERSION": "pinnet",
    "crop_scan": "pinnet",
    "KPConv": "kpconv",
    "kernel_points": "kpconv",
    "KPConvFPN": "backbone",
    "KeypointDetector": "keypoints",
    "PlaneTransformer": "transformer",
    "GeometricEmbedding": "embeddings",
}

__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:
    from .backbone import KPConvFPN
    from .config import PRESETS, PinNetConfig
    from .embeddings import GeometricEmbedding
    from .keypoints import KeypointDetector
    from .kpconv import KPConv, kernel_points
    from .pinnet import CHECKPOINT_VERSION, DEFAULT_WEIGHTS, PinNet, PinNetOutput, crop_scan
    from .transformer import PlaneTransformer


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

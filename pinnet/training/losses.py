"""PinNet training losses (paper Sec. III-D): circle loss on keypoint descriptors, the
transformation loss through a differentiable weighted SVD, and a keypoint Chamfer loss.

    terms = pinnet_loss(out_source, out_target, T_target_source, LossConfig())
    terms["total"].backward()

Ground truth between keypoints (paper: "a local patch ... neighbouring dense points within a
radius ... positive if the patches exhibit at least 10 % overlap"). Precisely, with the source
moved into the target frame by the ground truth T:

    patch(i)      dense points of its own scan within ``patch_radius`` of keypoint i
                  (at most ``max_patch_points``, nearest first). Default radius: half the
                  keypoint spacing (the sparse voxel), so that the patches of neighbouring
                  keypoints of one scan barely touch; with a full voxel, every keypoint had
                  ~7 positives from its neighbours' overlapping balls.
    match(a)      for a source dense point a, the nearest target dense point if it lies within
                  ``match_radius`` (and vice versa for target points)
    cov(i -> j)   fraction of the points of patch(i) whose match lies in patch(j)
    overlap(i, j) = (cov(i -> j) + cov(j -> i)) / 2          in [0, 1], symmetric

computed for all pairs at once as products of patch-membership matrices (no loops). Positive:
overlap >= ``positive_overlap`` (0.1); negative: overlap < ``negative_overlap`` (default 0.1 too,
i.e. every non-positive pair, as the paper says; GeoTransformer uses "== 0", i.e. a tiny value).

Circle loss (Sun et al., CVPR 2020, in GeoTransformer's distance form): with descriptor
distances d_ij = |f_i - g_j|, per row (and per column)

    L_i = softplus( logsumexp_{j in pos} gamma a_p (d_ij - m_p) + logsumexp_{j in neg} gamma a_n (m_n - d_ij) ) / gamma
    a_p = max(0, d_ij - o_p) sqrt(overlap_ij),  a_n = max(0, o_n - d_ij)   (detached)

averaged over the rows and columns that have both a positive and a negative. Unlike
GeoTransformer's implementation, non-members are excluded from each logsumexp (there they enter
as exp(0) = 1). A pair with no positive skips the term (value 0, ``num_positives`` = 0).

Transformation loss L_T = mean_i |(T - T_hat) rho_i|^2 over the source dense points: T_hat is a
weighted Kabsch/SVD fit between the source keypoints and their soft correspondences (softmax over
descriptor similarities, temperature ``similarity_temperature``) for the ``num_correspondences``
(s = 256) most confident source keypoints, weighted by their confidence. The selection is
discrete; positions and weights are differentiable. NaN/inf gradients from a degenerate SVD
(equal singular values) are zeroed at the SVD input; a non-finite T_hat skips the term.

Chamfer loss: source keypoints (moved by T) and target keypoints that lie in the overlap region
(a dense point of the other scan within ``overlap_radius``); for each, the distance to the
nearest keypoint of the other set. ``probabilistic_chamfer`` (default, RSKDD-Net) uses the
learned uncertainties: mean(log s_ij + d_ij / s_ij), s_ij = (sigma_i + sigma_j) / 2 -- this is
what trains the saliency head; otherwise mean(d_ij). Skipped (0) when no keypoint overlaps.

Weights (``weight_*``, all 1 by default; the paper gives none): L_T is in m^2 and starts in the
hundreds with random weights (a 1 deg rotation error alone costs ~0.2 m^2 at 40 m), so clip
gradients while training (tests/test_losses_pinnet.py clips the norm at 10 and the loss falls
from ~90 to ~5 in a dozen Adam steps on one simulated pair).

Deviations from the paper: the overlap measure above (the paper only says "average geometric
distance between their local patches"); the overlap-weighted, member-only circle loss; the soft
correspondences and confidence weights inside the SVD; the probabilistic (RSKDD) Chamfer form.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from pinnet.ops import KDTree

if TYPE_CHECKING:
    from pinnet.model.pinnet import PinNetOutput

__all__ = [
    "LossConfig",
    "circle_loss",
    "keypoint_chamfer_loss",
    "patch_overlap",
    "pinnet_loss",
    "transform_points",
    "transformation_loss",
    "weighted_kabsch",
]


@dataclass(frozen=True)
class LossConfig:
    # ground truth
    patch_radius: float | None = None    # m; None: half the model's sparse voxel size
    match_radius: float | None = None    # m; None: the model's dense voxel size
    max_patch_points: int = 64
    positive_overlap: float = 0.1        # paper
    negative_overlap: float = 0.1        # overlap below this is negative (paper: all non-positives)
    # circle loss (GeoTransformer's KITTI coarse-level values)
    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    log_scale: float = 24.0
    # transformation loss
    num_correspondences: int = 256       # s (paper Sec. IV-A)
    similarity_temperature: float = 0.05
    # Chamfer loss
    overlap_radius: float | None = None  # m; None: 2 x the dense voxel size
    probabilistic_chamfer: bool = True
    # weights of the total
    weight_circle: float = 1.0
    weight_transform: float = 1.0
    weight_chamfer: float = 1.0


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    return points @ T[:3, :3].T + T[:3, 3]


def _membership(patches: Tensor, num_points: int) -> Tensor:
    """(n, K) patch indices (shadow = num_points) -> (n, num_points + 1) 0/1 float matrix."""
    n = patches.shape[0]
    out = torch.zeros((n, num_points + 1), dtype=torch.float32, device=patches.device)
    out.scatter_(1, patches, 1.0)
    out[:, num_points] = 0.0  # the shadow column
    return out


def patch_overlap(
    src_keypoints: Tensor,
    src_dense: Tensor,
    tgt_keypoints: Tensor,
    tgt_dense: Tensor,
    patch_radius: float,
    match_radius: float,
    max_patch_points: int = 64,
) -> Tensor:
    """(n_s, n_t) symmetric patch overlap (module docstring); everything in one (target) frame."""
    with torch.no_grad():
        src_tree, tgt_tree = KDTree(src_dense.detach()), KDTree(tgt_dense.detach())
        ms, mt = len(src_dense), len(tgt_dense)
        a_s = _membership(src_tree.radius(src_keypoints.detach(), patch_radius, max_patch_points), ms)
        a_t = _membership(tgt_tree.radius(tgt_keypoints.detach(), patch_radius, max_patch_points), mt)
        match_st = tgt_tree.knn(src_dense.detach(), 1, max_radius=match_radius)[1][:, 0]  # (ms,), shadow mt
        match_ts = src_tree.knn(tgt_dense.detach(), 1, max_radius=match_radius)[1][:, 0]
        # count_st[i, j] = #{a in patch(i): match(a) in patch(j)} = A_s[:, :ms] @ A_t[:, match]^T
        count_st = a_s[:, :ms] @ a_t.index_select(1, match_st).T
        count_ts = a_t[:, :mt] @ a_s.index_select(1, match_ts).T
        size_s = a_s.sum(1, keepdim=True).clamp_min(1.0)
        size_t = a_t.sum(1, keepdim=True).clamp_min(1.0)
        return 0.5 * (count_st / size_s + (count_ts / size_t).T)


def _descriptor_distances(f: Tensor, g: Tensor) -> Tensor:
    """|f_i - g_j| for L2-normalised rows, with a finite gradient at 0."""
    return torch.sqrt((2.0 - 2.0 * f @ g.T).clamp_min(1e-12))


def _circle_side(dist: Tensor, pos: Tensor, neg: Tensor, pos_scale: Tensor, cfg: LossConfig) -> Tensor | None:
    rows = pos.any(1) & neg.any(1)
    if not bool(rows.any()):
        return None
    d, p, q, s = dist[rows], pos[rows], neg[rows], pos_scale[rows]
    w_pos = ((d - cfg.positive_optimal).clamp_min(0.0) * s).detach()
    w_neg = (cfg.negative_optimal - d).clamp_min(0.0).detach()
    logit_pos = (cfg.log_scale * w_pos * (d - cfg.positive_margin)).masked_fill(~p, float("-inf"))
    logit_neg = (cfg.log_scale * w_neg * (cfg.negative_margin - d)).masked_fill(~q, float("-inf"))
    return (F.softplus(torch.logsumexp(logit_pos, 1) + torch.logsumexp(logit_neg, 1)) / cfg.log_scale).mean()


def circle_loss(src_desc: Tensor, tgt_desc: Tensor, overlap: Tensor, cfg: LossConfig) -> Tensor | None:
    """Circle loss over rows and columns; None when there is no usable row or column."""
    pos = overlap >= cfg.positive_overlap
    neg = overlap < cfg.negative_overlap
    if not bool(pos.any()):
        return None
    dist = _descriptor_distances(src_desc, tgt_desc)
    scale = torch.sqrt(overlap.clamp_min(0.0))
    sides = [_circle_side(dist, pos, neg, scale, cfg), _circle_side(dist.T, pos.T, neg.T, scale.T, cfg)]
    sides = [s for s in sides if s is not None]
    return torch.stack(sides).mean() if sides else None


def _sanitize_grad(grad: Tensor) -> Tensor:
    return torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)


def weighted_kabsch(src: Tensor, tgt: Tensor, weights: Tensor) -> Tensor:
    """Differentiable weighted least-squares rigid fit (Kabsch / Umeyama without scale):
    argmin_{R, t} sum_i w_i |R src_i + t - tgt_i|^2 -> (4, 4) T_tgt_src (float64 inside)."""
    w = weights.double().clamp_min(0.0)
    w = w / w.sum().clamp_min(1e-12)
    p, q = src.double(), tgt.double()
    pc, qc = (w[:, None] * p).sum(0), (w[:, None] * q).sum(0)
    H = ((p - pc) * w[:, None]).T @ (q - qc)
    if H.requires_grad:
        H.register_hook(_sanitize_grad)  # equal singular values: svd backward divides by 0
    U, _, Vh = torch.linalg.svd(H)
    sign = torch.sign(torch.linalg.det(Vh.T @ U.T)).detach()
    D = torch.diag(torch.stack([torch.ones_like(sign), torch.ones_like(sign), torch.where(sign == 0, 1.0, sign)]))
    R = Vh.T @ D @ U.T
    t = qc - R @ pc
    T = torch.eye(4, dtype=R.dtype, device=R.device)
    top = torch.cat([R, t[:, None]], dim=1)
    return torch.cat([top, T[3:]], dim=0).to(src.dtype)


def transformation_loss(
    src: PinNetOutput, tgt: PinNetOutput, T_gt: Tensor, cfg: LossConfig
) -> tuple[Tensor | None, Tensor]:
    """(L_T or None when the fit is not finite, T_hat)."""
    sim = src.descriptors @ tgt.descriptors.T
    prob = torch.softmax(sim / cfg.similarity_temperature, dim=1)
    soft_tgt = prob @ tgt.keypoints
    confidence = prob.amax(dim=1)
    s = min(cfg.num_correspondences, len(confidence))
    top = confidence.detach().topk(s).indices
    T_hat = weighted_kabsch(src.keypoints.index_select(0, top), soft_tgt.index_select(0, top), confidence[top])
    if not bool(torch.isfinite(T_hat).all()):
        return None, T_hat.detach()
    rho = src.dense_points.detach()
    diff = T_gt.to(T_hat) - T_hat
    err = rho @ diff[:3, :3].T + diff[:3, 3]
    return (err * err).sum(-1).mean(), T_hat.detach()


def _overlap_mask(points: Tensor, other_dense: Tensor, radius: float) -> Tensor:
    with torch.no_grad():
        idx = KDTree(other_dense.detach()).knn(points.detach(), 1, max_radius=radius)[1][:, 0]
        return idx < len(other_dense)


def keypoint_chamfer_loss(
    src_kp: Tensor, tgt_kp: Tensor, src_sigma: Tensor, tgt_sigma: Tensor, cfg: LossConfig
) -> Tensor:
    """Chamfer loss between two keypoint sets in one frame (both non-empty)."""
    sq = (src_kp.unsqueeze(1) - tgt_kp.unsqueeze(0)).pow(2).sum(-1)
    d = torch.sqrt(sq.clamp_min(1e-12))
    d_s, j = d.min(dim=1)
    d_t, i = d.min(dim=0)
    if not cfg.probabilistic_chamfer:
        return 0.5 * (d_s.mean() + d_t.mean())
    s_s = 0.5 * (src_sigma + tgt_sigma[j])
    s_t = 0.5 * (tgt_sigma + src_sigma[i])
    return 0.5 * ((torch.log(s_s) + d_s / s_s).mean() + (torch.log(s_t) + d_t / s_t).mean())


def _zero_like_graph(*tensors: Tensor) -> Tensor:
    """A zero that still depends on the inputs (grads 0, not None) for a skipped term."""
    return sum(t.sum() for t in tensors) * 0.0  # type: ignore[return-value]


def _rotation_error_deg(T_hat: Tensor, T_gt: Tensor) -> Tensor:
    R = T_hat[:3, :3].double().T @ T_gt[:3, :3].double()
    cos = ((torch.diagonal(R).sum() - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos)).float()


def pinnet_loss(
    src: PinNetOutput, tgt: PinNetOutput, T_target_source: Tensor, cfg: LossConfig | None = None
) -> dict[str, Tensor]:
    """All terms for one scan pair; ``src``/``tgt`` are :class:`pinnet.model.PinNetOutput`.

    Returns a dict of tensors: "circle", "transform", "chamfer" (the unweighted terms, 0 when
    skipped), "total" (the weighted sum), and detached diagnostics "num_positives",
    "num_overlap_keypoints", "circle_used", "transform_used", "chamfer_used" (0/1),
    "rotation_error_deg", "translation_error_m" (of T_hat).
    """
    cfg = cfg or LossConfig()
    T = torch.as_tensor(T_target_source, dtype=src.keypoints.dtype, device=src.keypoints.device)
    patch_radius = cfg.patch_radius or 0.5 * src.sparse_voxel
    match_radius = cfg.match_radius or src.dense_voxel
    overlap_radius = cfg.overlap_radius or 2.0 * src.dense_voxel

    src_kp_t = transform_points(T, src.keypoints)
    src_dense_t = transform_points(T, src.dense_points.detach())
    overlap = patch_overlap(
        src_kp_t, src_dense_t, tgt.keypoints, tgt.dense_points, patch_radius, match_radius, cfg.max_patch_points
    )
    num_pos = (overlap >= cfg.positive_overlap).sum()

    circle = circle_loss(src.descriptors, tgt.descriptors, overlap, cfg)
    transform, T_hat = transformation_loss(src, tgt, T, cfg)

    mask_s = _overlap_mask(src_kp_t, tgt.dense_points, overlap_radius)
    mask_t = _overlap_mask(tgt.keypoints, src_dense_t, overlap_radius)
    chamfer = None
    if bool(mask_s.any()) and bool(mask_t.any()):
        chamfer = keypoint_chamfer_loss(src_kp_t[mask_s], tgt.keypoints[mask_t], src.sigmas[mask_s],
                                        tgt.sigmas[mask_t], cfg)

    anchors = (src.descriptors, tgt.descriptors, src.keypoints, tgt.keypoints, src.sigmas, tgt.sigmas)
    zero = _zero_like_graph(*anchors)
    terms = {
        "circle": circle if circle is not None else zero,
        "transform": transform if transform is not None else zero,
        "chamfer": chamfer if chamfer is not None else zero,
    }
    total = (cfg.weight_circle * terms["circle"] + cfg.weight_transform * terms["transform"]
             + cfg.weight_chamfer * terms["chamfer"])
    one = torch.ones((), device=T.device)
    return {
        **terms,
        "total": total,
        "num_positives": num_pos.detach().float(),
        "num_overlap_keypoints": (mask_s.sum() + mask_t.sum()).float(),
        "circle_used": one * float(circle is not None),
        "transform_used": one * float(transform is not None),
        "chamfer_used": one * float(chamfer is not None),
        "rotation_error_deg": _rotation_error_deg(T_hat, T),
        "translation_error_m": (T_hat[:3, 3] - T[:3, 3]).norm().detach().float(),
    }

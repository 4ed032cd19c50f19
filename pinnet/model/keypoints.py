"""Consistent keypoint detection (paper Sec. III-B; the attentive aggregation of RSKDD-Net).

For each sparse point p-hat_i: its k nearest dense points p-tilde_j (training: the 2k nearest,
then k of them at random per point -- RSKDD-Net's random dilation; inference: the k nearest),
group features [p-tilde_j - p-hat_i, |p-tilde_j - p-hat_i|, f-tilde_j] in R^(d-tilde + 4), a
shared MLP, max-pooling over the feature channels (RSKDD-Net), softmax over the k neighbours:

    w_ij = softmax_j(max_c MLP(group_ij)_c),   p-bar_i = sum_j w_ij p-tilde_j,
    f-bar_i = MLP([f-hat_i, sum_j w_ij f-tilde_j])

The keypoint is a convex combination of dense points near the sparse point, so it moves with
the surface rather than with the voxel grid: this is what makes it consistent across scans.

Saliency (the paper defines none): a learned uncertainty head sigma_i = softplus(a . f-bar_i +
b) + 1e-3 (RSKDD-Net's keypoint sigma), trained by the probabilistic Chamfer loss
(pinnet.training.losses); the exported score is 1 / sigma_i ("higher = more reliable").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pinnet.ops import KDTree

from .config import PinNetConfig
from .kpconv import gather_rows

__all__ = ["KeypointDetector", "KeypointOutput", "SaliencyHead", "group_neighbors"]

SIGMA_FLOOR = 1e-3


@dataclass
class KeypointOutput:
    keypoints: Tensor   # (n, 3)
    features: Tensor    # (n, keypoint_dim)
    weights: Tensor     # (n, k) softmax weights over the group (0 on shadow slots)
    group: Tensor       # (n, k) dense-point indices (shadow = m)


def _mlp(dims: list[int], slope: float, last_activation: bool) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2 or last_activation:
            layers.append(nn.LeakyReLU(slope))
    return nn.Sequential(*layers)


def group_neighbors(
    sparse: Tensor, dense_tree: KDTree, k: int, *, dilate: bool, generator: torch.Generator | None = None
) -> Tensor:
    """(n, k) indices of the dense neighbours of each sparse point (shadow = len(tree)).

    ``dilate``: the 2k nearest, then k of them drawn without replacement per point (RSKDD-Net),
    kept in nearest-first order so a draw is reproducible from the generator alone.
    """
    if not dilate:
        return dense_tree.knn(sparse, k)[1]
    idx = dense_tree.knn(sparse, 2 * k)[1]
    keys = torch.rand(idx.shape, generator=generator, device=idx.device)
    # Shadow slots (clouds with < 2k points) go last, so real neighbours are preferred.
    keys = keys + (idx >= len(dense_tree)).to(keys.dtype)
    pick = keys.topk(k, dim=1, largest=False).indices.sort(dim=1).values
    return idx.gather(1, pick)


class KeypointDetector(nn.Module):
    def __init__(self, cfg: PinNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        hidden = cfg.keypoint_hidden
        # The first layer of the shared MLP on [rel (3), dist (1), f-tilde (d)] is split into
        # a geometric part and a feature part: the feature part is applied to the m dense
        # points *before* grouping (m << n k rows) and gathered; same function, ~4x fewer FLOPs.
        self.group_geometry = nn.Linear(4, hidden[0])
        self.group_features = nn.Linear(cfg.dense_dim, hidden[0], bias=False)
        self.score_mlp = nn.Sequential(
            nn.LeakyReLU(cfg.leaky_slope), _mlp(list(hidden), cfg.leaky_slope, last_activation=False)
        )
        sparse_dim = cfg.level_dims[-1]
        self.feature_mlp = _mlp(
            [sparse_dim + cfg.dense_dim, cfg.keypoint_dim, cfg.keypoint_dim], cfg.leaky_slope, last_activation=False
        )

    def forward(
        self,
        sparse_points: Tensor,
        sparse_features: Tensor,
        dense_points: Tensor,
        dense_features: Tensor,
        dense_tree: KDTree,
        generator: torch.Generator | None = None,
    ) -> KeypointOutput:
        m = len(dense_points)
        dilate = self.training and self.cfg.random_dilation
        group = group_neighbors(sparse_points, dense_tree, self.cfg.keypoint_k, dilate=dilate, generator=generator)
        valid = group < m
        safe = torch.where(valid, group, 0)  # shadow slots get weight 0 below
        pts = gather_rows(dense_points, safe)  # (n, k, 3)
        rel = pts - sparse_points.unsqueeze(1)
        geo = torch.cat([rel, rel.norm(dim=-1, keepdim=True)], dim=-1)  # (n, k, 4)
        hidden = self.group_geometry(geo) + gather_rows(self.group_features(dense_features), safe)
        logits = self.score_mlp(hidden).amax(dim=-1)  # max-pool over the channels (RSKDD-Net)
        logits = logits.masked_fill(~valid, float("-inf"))
        weights = torch.softmax(logits, dim=1)  # (n, k), 0 on shadow slots
        w = weights.unsqueeze(1)
        keypoints = torch.bmm(w, pts).squeeze(1)
        pooled = torch.bmm(w, gather_rows(dense_features, safe)).squeeze(1)
        features = self.feature_mlp(torch.cat([sparse_features, pooled], dim=1))
        return KeypointOutput(keypoints, features, weights, group)


class SaliencyHead(nn.Module):
    """sigma_i = softplus(linear(f_i)) + 1e-3: a learned keypoint uncertainty (RSKDD-Net)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, 1)

    def forward(self, features: Tensor) -> Tensor:
        return F.softplus(self.linear(features).squeeze(-1)) + SIGMA_FLOOR

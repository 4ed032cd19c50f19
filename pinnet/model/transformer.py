"""Plane-based geometric transformer encoder (paper Sec. III-C; GeoTransformer's RPE attention).

Each of the N_sa layers is GeoTransformer-style self-attention with a relative geometric
embedding on the keys, post-norm residuals and a ReLU feed-forward of width 2 d:

    score^h_ij = q^h_i . (k^h_j + (eps_ij W^R)^h) / sqrt(d_h),   eps_ij from embeddings.py
    x <- LayerNorm(x + W^O softmax_j(score) v),   x <- LayerNorm(x + FFN(x))

The paper divides by sqrt(d-bar) and writes a single head; we use the usual multi-head form
(scale 1/sqrt(d_h), as GeoTransformer). The embedding term is evaluated from per-head tables
(embeddings.py) instead of the n x n x d embedding. After the layers, a linear projection to
``descriptor_dim`` and L2 normalisation give the local descriptors.

At inference the weights-only grid products sinusoid(grid) W^t W^R of every layer are cached
(keyed on the parameters' version counters, so an optimiser step or load_state_dict
invalidates them); in training they are recomputed every call.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import PinNetConfig
from .embeddings import GeometricEmbedding, PairGeometry, TablePlan, table_lookup

__all__ = ["GeometricSelfAttention", "PlaneTransformer"]


class GeometricSelfAttention(nn.Module):
    def __init__(self, cfg: PinNetConfig) -> None:
        super().__init__()
        d = cfg.model_dim
        self.heads, self.head_dim = cfg.num_heads, d // cfg.num_heads
        self.qkv_proj = nn.Linear(d, 3 * d)  # W^Q, W^K, W^V stacked: one matmul
        self.r_proj = nn.Linear(d, d, bias=False)  # the paper's W^E of the keys (no bias: softmax-invariant)
        self.out_proj = nn.Linear(d, d)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, cfg.ffn_factor * d), nn.ReLU(), nn.Linear(cfg.ffn_factor * d, d))
        self.norm2 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(cfg.dropout)

    def grid_keys(self, grid_features: Tensor) -> Tensor:
        """(H, d_h, M_total): the per-head key-space rows sinusoid(grid_t) W^t W^R."""
        m = grid_features.shape[0]
        return self.r_proj(grid_features).view(m, self.heads, self.head_dim).permute(1, 2, 0)

    def queries(self, x: Tensor) -> Tensor:
        """(H, n, d_h) the per-head queries q_i = x_i W^Q."""
        n = x.shape[0]
        return self.qkv_proj(x).view(n, 3, self.heads, self.head_dim)[:, 0].transpose(0, 1)

    def embedding_scores(self, q: Tensor, grid_keys: Tensor, plan: TablePlan) -> Tensor:
        """(H, n, n) q_i . (eps_ij W^R) through the tables T_h[i, m] = q_i . G_h[m] (H, n, M)."""
        return table_lookup(torch.bmm(q, grid_keys), plan)

    def forward(
        self,
        x: Tensor,
        grid_keys: Tensor | None = None,
        plan: TablePlan | None = None,
        embedding: Tensor | None = None,
    ) -> Tensor:
        """x (n, d). Either ``grid_keys`` + ``plan`` (tables) or ``embedding`` (n, n, d), the
        literal eps_ij (reference path)."""
        n, d = x.shape
        h, dh = self.heads, self.head_dim
        q, k, v = self.qkv_proj(x).view(n, 3, h, dh).permute(1, 2, 0, 3)  # 3 x (H, n, d_h)
        scores = torch.bmm(q, k.transpose(1, 2))
        if embedding is not None:
            r = self.r_proj(embedding).view(n, n, h, dh)
            scores = scores + torch.einsum("hic,ijhc->hij", q, r)
        elif grid_keys is not None and plan is not None:
            scores = scores + self.embedding_scores(q, grid_keys, plan)
        attn = torch.softmax(scores * (1.0 / math.sqrt(dh)), dim=-1)
        out = torch.bmm(attn, v).transpose(0, 1).reshape(n, d)
        x = self.norm1(x + self.dropout(self.out_proj(out)))
        return self.norm2(x + self.dropout(self.ffn(x)))


class PlaneTransformer(nn.Module):
    def __init__(self, cfg: PinNetConfig, in_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.in_proj = nn.Linear(in_dim, cfg.model_dim)
        self.embedding = GeometricEmbedding(cfg)
        self.layers = nn.ModuleList(GeometricSelfAttention(cfg) for _ in range(cfg.num_layers))
        self.out_proj = nn.Linear(cfg.model_dim, cfg.descriptor_dim)
        # (key, per-layer grid keys) in one attribute: describe may run in several threads at
        # once (pinnet.batch.ahead), and a key and a list set one after the other could be
        # read half-updated.
        self._grid_cache: tuple[tuple, list[Tensor]] | None = None

    def _grid_keys(self) -> list[Tensor]:
        cacheable = not (self.training or torch.is_grad_enabled())
        if cacheable:
            params = [self.embedding.proj[s.name].weight for s in self.embedding.specs]
            params += [layer.r_proj.weight for layer in self.layers]
            key = tuple((id(p), p._version, p.device, p.dtype) for p in params)
            cached = self._grid_cache
            if cached is not None and cached[0] == key:
                return cached[1]
        grid = self.embedding.grid_features()
        keys = [layer.grid_keys(grid) for layer in self.layers]
        if cacheable:
            keys = [k.contiguous() for k in keys]
            self._grid_cache = (key, keys)
        return keys

    def forward(self, features: Tensor, plan: TablePlan) -> Tensor:
        """(n, in_dim) keypoint features -> (n, descriptor_dim) L2-normalised descriptors."""
        x = self.in_proj(features)
        for layer, keys in zip(self.layers, self._grid_keys()):
            x = layer(x, grid_keys=keys, plan=plan)
        return F.normalize(self.out_proj(x), dim=-1)

    def forward_literal(self, features: Tensor, geom: PairGeometry) -> Tensor:
        """The same network with the literal (n, n, d) embedding: reference for tests."""
        eps = self.embedding.literal(geom)
        x = self.in_proj(features)
        for layer in self.layers:
            x = layer(x, embedding=eps)
        return F.normalize(self.out_proj(x), dim=-1)

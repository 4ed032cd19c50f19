"""Rigid KPConv (Thomas et al., ICCV 2019) in plain PyTorch, with the influence weights computed
once per neighbourhood and shared by every convolution that uses it.

Kernel disposition (fixed, deterministic): 15 points = the centre plus the 14 vertices of a
rhombic dodecahedron (the 6 octahedron vertices +-e_x, +-e_y, +-e_z and the 8 cube vertices
(+-1, +-1, +-1)/sqrt(3)), all on a shell of radius ``kernel_shell * radius`` (KPConv's optimised
dispositions sit at ~0.66 of the conv radius). Every direction is within 36.2 deg of a shell
point. KPConv optimises a repulsive disposition and rotates it at random; a fixed, axis-aligned
one keeps the network deterministic and needs no kernel file.

Influence (KPConv "linear" correlation): h(y, x_k) = max(0, 1 - |y - x_k| / sigma), y the
neighbour's offset from the query point. The aggregated features are divided by the number of
real (non-shadow) neighbours, as GeoTransformer does, so the response does not scale with the
local point density (LiDAR density falls with range).

Cost (APIS.md section 8/10): the elementwise influence computation is memory-bound and was the
largest part of a layer, so :class:`Influence` is computed once per level/neighbour index and
reused by all layers of that level (2.2x faster backbone); gathers use ``index_select``, which
was 3x faster than ``x[idx]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

__all__ = ["Influence", "KPConv", "compute_influence", "gather_rows", "kernel_points"]

NUM_KERNEL_POINTS = 15


def kernel_points(radius: float, shell: float = 0.66) -> Tensor:
    """(15, 3) float32 kernel points: the centre + 14 rhombic-dodecahedron vertices at
    ``shell * radius`` (see module docstring)."""
    octa = torch.cat([torch.eye(3), -torch.eye(3)])
    signs = torch.tensor([[sx, sy, sz] for sx in (1.0, -1.0) for sy in (1.0, -1.0) for sz in (1.0, -1.0)])
    cube = signs / math.sqrt(3.0)
    return torch.cat([torch.zeros(1, 3), octa, cube]) * (shell * radius)


def gather_rows(x: Tensor, index: Tensor) -> Tensor:
    """``x[index]`` for an integer index of any shape, via ``index_select`` (3x faster)."""
    return x.index_select(0, index.reshape(-1)).view(*index.shape, *x.shape[1:])


def pad_shadow(x: Tensor, value: float = 0.0) -> Tensor:
    """Append the shadow row that missing neighbour slots (index = len(x)) point at."""
    return torch.cat([x, x.new_full((1, *x.shape[1:]), value)], dim=0)


@dataclass
class Influence:
    """Kernel-point influence of the neighbours of M query points.

    weights: (M, 15, K) h(neighbour - query, kernel point), 0 in shadow slots.
    index:   (M, K) neighbour rows in the support with every shadow slot replaced by the
             nearest neighbour (column 0): gathers need no padded copy of the features (the
             weight there is 0) and a max over the slots is unchanged by the duplicate.
    inv_count: (M, 1) 1 / max(1, number of real neighbours).
    """

    weights: Tensor
    index: Tensor
    inv_count: Tensor


def compute_influence(
    queries: Tensor, support: Tensor, index: Tensor, kernel: Tensor, sigma: float
) -> Influence:
    """Influence weights for ``index`` (M, K) neighbours of ``queries`` in ``support``.

    Built directly in the (M, 15, K) layout the convolution multiplies with, from
    |y|^2 + |x_k|^2 - 2 x_k.y (one batched (15, 3) x (3, K) product) instead of the
    (M, K, 15, 3) broadcast, the largest tensor of a naive layer (APIS.md section 8), and with
    in-place elementwise steps (these passes are memory-bound). The shadow row sits 1e6 m
    away, so its influence is exactly 0 without a mask.
    """
    support_p = pad_shadow(support, 1e6)
    offsets = gather_rows(support_p, index) - queries.unsqueeze(1)  # (M, K, 3)
    kernel = kernel.to(queries)
    sq = torch.matmul(kernel, offsets.transpose(1, 2))  # (M, 15, K): x_k . y
    sq.mul_(-2.0).add_(offsets.square().sum(-1).unsqueeze(1)).add_(kernel.square().sum(-1).view(1, -1, 1))
    weights = sq.clamp_min_(0.0).sqrt_().mul_(-1.0 / sigma).add_(1.0).clamp_min_(0.0)
    valid = index < len(support)
    count = valid.sum(dim=1, keepdim=True).clamp_min(1).to(queries.dtype)
    # A query without any neighbour (cannot happen for pyramid indices: every point has its
    # own voxel's points within the radius) would gather row 0 with weight 0.
    nearest = torch.where(valid[:, :1], index[:, :1], torch.zeros_like(index[:, :1]))
    safe = torch.where(valid, index, nearest)
    return Influence(weights, safe, 1.0 / count)


class KPConv(nn.Module):
    """Rigid KPConv layer: out_i = (1/|N_i|) sum_k W_k^T sum_j h(p_j - p_i, x_k) f_j."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.in_channels, self.out_channels = in_channels, out_channels
        self.weight = nn.Parameter(torch.empty(NUM_KERNEL_POINTS * in_channels, out_channels))
        # Kaiming-uniform over the fan-in of one kernel point's slice, as nn.Linear does.
        bound = 1.0 / math.sqrt(in_channels)
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, features: Tensor | None, influence: Influence) -> Tensor:
        """features: (N_support, C_in) -> (M, C_out). ``None`` stands for the constant input
        feature 1 of the first layer (KPConv): then the aggregation is a plain sum of weights."""
        m = influence.index.shape[0]
        if features is None:
            if self.in_channels != 1:
                raise ValueError("constant input features need in_channels == 1")
            per_kernel = influence.weights.sum(dim=-1)  # (M, 15)
        else:
            neigh = gather_rows(features, influence.index)  # (M, K, C_in)
            per_kernel = torch.bmm(influence.weights, neigh)  # (M, 15, C_in)
        out = per_kernel.reshape(m, -1) @ self.weight
        return out * influence.inv_count

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_points={NUM_KERNEL_POINTS}"

"""KPConv-FPN feature extractor (paper Sec. III-B; the layout of GeoTransformer's KPConvFPN).

Encoder, on the levels of a :class:`~pinnet.ops.Pyramid` (voxel doubled per level):

    level 0:   KPConv block (1 -> init_dim), residual block (-> level_dims[0])
    level l>0: strided residual block (level l-1 -> l, its KPConv on the ``pooling`` index and
               a max-pool shortcut), then ``blocks_per_level`` residual blocks (-> level_dims[l])

The last level gives the sparse points P-hat with F-hat. The decoder goes back up to
``dense_level`` (the paper: "up to the first downsampled layer", level 1): nearest upsampling
(``pyramid.upsampling``), concatenation with the encoder's skip features and a unary block; the
last step is a plain linear layer to ``dense_dim`` (GeoTransformer's LastUnaryBlock), giving
the dense points P-tilde with F-tilde.

Residual blocks are KPConv's bottleneck blocks (unary C -> C/4, KPConv, unary C/4 -> C_out,
shortcut, LeakyReLU(0.1)). Normalisation is GroupNorm over all points of the scan, as in
GeoTransformer: it behaves identically in training (one scan per call) and inference.
The influence weights of each neighbour index are computed once and shared by every KPConv
that uses it (APIS.md section 10).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from pinnet.ops import Pyramid

from .config import PinNetConfig
from .kpconv import Influence, KPConv, compute_influence, gather_rows, kernel_points

__all__ = ["BackboneOutput", "KPConvFPN", "PointGroupNorm"]


class PointGroupNorm(nn.Module):
    """GroupNorm of a (N, C) feature matrix whose N points form one sample (one scan)."""

    def __init__(self, groups: int, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        if channels % groups:
            raise ValueError(f"{channels} channels cannot form {groups} groups")
        self.groups, self.eps = groups, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))

    def forward(self, x: Tensor) -> Tensor:
        n, c = x.shape
        g = self.groups
        # Per-channel two-pass statistics, then pooled per group: column reductions of the
        # contiguous (N, C) matrix are ~25x faster than var_mean over the (N, G, C/G) view.
        mean_c = x.mean(dim=0)
        var_c = (x - mean_c).square().mean(dim=0)
        mean_g = mean_c.view(g, -1).mean(dim=1, keepdim=True)
        var_g = (var_c.view(g, -1) + (mean_c.view(g, -1) - mean_g).square()).mean(dim=1, keepdim=True)
        # Normalisation and affine folded into one multiply-add per element.
        scale = torch.rsqrt(var_g + self.eps) * self.weight.view(g, -1)
        shift = self.bias.view(g, -1) - mean_g * scale
        return torch.addcmul(shift.reshape(c), x, scale.reshape(c))


class UnaryBlock(nn.Module):
    """Linear -> GroupNorm -> LeakyReLU (``activation=False`` drops the last)."""

    def __init__(self, cin: int, cout: int, groups: int, slope: float, activation: bool = True) -> None:
        super().__init__()
        self.linear = nn.Linear(cin, cout, bias=False)  # the norm's shift is the bias
        self.norm = PointGroupNorm(groups, cout)
        self.act = nn.LeakyReLU(slope, inplace=True) if activation else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.norm(self.linear(x)))


class ConvBlock(nn.Module):
    """KPConv -> GroupNorm -> LeakyReLU."""

    def __init__(self, cin: int, cout: int, groups: int, slope: float) -> None:
        super().__init__()
        self.conv = KPConv(cin, cout)
        self.norm = PointGroupNorm(groups, cout)
        self.act = nn.LeakyReLU(slope, inplace=True)

    def forward(self, x: Tensor | None, influence: Influence) -> Tensor:
        return self.act(self.norm(self.conv(x, influence)))


class ResidualBlock(nn.Module):
    """KPConv bottleneck block; ``strided`` blocks map level l-1 features to level l points."""

    def __init__(self, cin: int, cout: int, groups: int, slope: float, strided: bool = False) -> None:
        super().__init__()
        mid = cout // 4
        self.strided = strided
        self.unary1 = UnaryBlock(cin, mid, groups, slope) if cin != mid else nn.Identity()
        self.conv = ConvBlock(mid, mid, groups, slope)
        self.unary2 = UnaryBlock(mid, cout, groups, slope, activation=False)
        self.shortcut = UnaryBlock(cin, cout, groups, slope, activation=False) if cin != cout else nn.Identity()
        self.act = nn.LeakyReLU(slope, inplace=True)

    def forward(self, x: Tensor, influence: Influence) -> Tensor:
        h = self.unary2(self.conv(self.unary1(x), influence))
        if self.strided:
            # Max-pool shortcut over the same neighbourhood (KPConv); shadow slots repeat the
            # nearest neighbour (Influence.index), which leaves the max unchanged.
            x = gather_rows(x, influence.index).amax(dim=1)
        return self.act(h + self.shortcut(x))


@dataclass
class BackboneOutput:
    dense_points: Tensor    # (m, 3)  P-tilde (pyramid level ``dense_level``)
    dense_features: Tensor  # (m, dense_dim) F-tilde
    sparse_points: Tensor   # (n, 3)  P-hat (last pyramid level)
    sparse_features: Tensor  # (n, level_dims[-1]) F-hat


class KPConvFPN(nn.Module):
    def __init__(self, cfg: PinNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        g, s, dims = cfg.norm_groups, cfg.leaky_slope, cfg.level_dims
        self.stem = ConvBlock(1, cfg.init_dim, g, s)
        self.encoders = nn.ModuleList()
        for level in range(cfg.num_levels):
            blocks = nn.ModuleList()
            if level == 0:
                blocks.append(ResidualBlock(cfg.init_dim, dims[0], g, s))
            else:
                blocks.append(ResidualBlock(dims[level - 1], dims[level - 1], g, s, strided=True))
                blocks.append(ResidualBlock(dims[level - 1], dims[level], g, s))
                blocks.extend(ResidualBlock(dims[level], dims[level], g, s) for _ in range(cfg.blocks_per_level - 1))
            self.encoders.append(blocks)
        self.decoders = nn.ModuleDict()
        for level in range(cfg.num_levels - 2, cfg.dense_level - 1, -1):
            cin = dims[level + 1] + dims[level]
            if level == cfg.dense_level:
                self.decoders[str(level)] = nn.Linear(cin, cfg.dense_dim)
            else:
                self.decoders[str(level)] = UnaryBlock(cin, dims[level], g, s)
        self.register_buffer("kernel_unit", kernel_points(1.0, cfg.kernel_shell), persistent=False)

    def influences(self, pyr: Pyramid) -> tuple[list[Influence], list[Influence]]:
        """Per level: the conv influence (level -> level) and the strided one (level-1 -> level)."""
        conv, strided = [], []
        for level in range(pyr.num_levels):
            voxel = pyr.voxel_sizes[level]
            kernel = self.kernel_unit * (self.cfg.radius_factor * voxel)
            sigma = self.cfg.sigma_factor * voxel
            pts = pyr.points[level]
            conv.append(compute_influence(pts, pts, pyr.neighbors[level], kernel, sigma))
            if level + 1 < pyr.num_levels:
                strided.append(compute_influence(pyr.points[level + 1], pts, pyr.pooling[level], kernel, sigma))
        return conv, strided

    def forward(self, pyr: Pyramid) -> BackboneOutput:
        if pyr.num_levels != self.cfg.num_levels:
            raise ValueError(f"pyramid has {pyr.num_levels} levels, the backbone {self.cfg.num_levels}")
        with torch.no_grad():  # pure geometry: no parameters involved
            conv_inf, strided_inf = self.influences(pyr)
        x = self.stem(None, conv_inf[0])  # the input feature is the constant 1 (KPConv)
        skips: list[Tensor] = []
        for level, blocks in enumerate(self.encoders):
            for i, block in enumerate(blocks):
                inf = strided_inf[level - 1] if (level > 0 and i == 0) else conv_inf[level]
                x = block(x, inf)
            skips.append(x)
        sparse = x
        for level in range(self.cfg.num_levels - 2, self.cfg.dense_level - 1, -1):
            up = gather_rows(x, pyr.upsampling[level])
            x = self.decoders[str(level)](torch.cat([up, skips[level]], dim=1))
        return BackboneOutput(pyr.points[self.cfg.dense_level], x, pyr.points[-1], sparse)

"""Rigid KPConv: the fixed kernel disposition, the influence weights and the convolution equal
KPConv's formula written out directly; the backbone wiring follows the pyramid levels."""

from __future__ import annotations

import itertools

import pytest
import torch

from pinnet.model import PinNetConfig
from pinnet.model.backbone import KPConvFPN, PointGroupNorm
from pinnet.model.kpconv import KPConv, compute_influence, kernel_points
from pinnet.ops import build_pyramid, radius_neighbors


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_kernel_is_the_centre_plus_14_rhombic_dodecahedron_vertices():
    k = kernel_points(2.0, shell=0.5).double()
    assert k.shape == (15, 3)
    assert torch.equal(k[0], torch.zeros(3, dtype=k.dtype))
    torch.testing.assert_close(k[1:].norm(dim=1), torch.full((14,), 1.0, dtype=k.dtype))
    torch.testing.assert_close(k.sum(0), torch.zeros(3, dtype=k.dtype), atol=1e-12, rtol=0)  # symmetric
    # Every direction is within 36.2 deg of a shell point.
    dirs = torch.nn.functional.normalize(torch.randn(20000, 3, dtype=k.dtype), dim=1)
    worst = (dirs @ torch.nn.functional.normalize(k[1:], dim=1).T).amax(1).min()
    assert float(worst) > 0.806  # cos 36.3 deg
    assert torch.equal(kernel_points(2.0), kernel_points(2.0))  # deterministic


def _cloud(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, generator=g) * 4.0


def test_influence_and_convolution_equal_the_kpconv_sum():
    support, queries = _cloud(300, 0), _cloud(40, 1)
    radius, sigma, k_max = 1.0, 0.6, 12
    index = radius_neighbors(queries, support, radius, k_max)
    kernel = kernel_points(radius)
    inf = compute_influence(queries, support, index, kernel, sigma)
    conv = KPConv(5, 7)
    feats = torch.randn(len(support), 5)
    out = conv(feats, inf)
    w = conv.weight.view(15, 5, 7)
    for i in range(len(queries)):
        neigh = [j for j in index[i].tolist() if j < len(support)]
        expect = torch.zeros(7)
        for j, kk in itertools.product(neigh, range(15)):
            h = max(0.0, 1.0 - float((support[j] - queries[i] - kernel[kk]).norm()) / sigma)
            expect += h * feats[j] @ w[kk]
        expect /= max(1, len(neigh))
        torch.testing.assert_close(out[i], expect, atol=1e-4, rtol=1e-4)
    # Shadow slots carry no weight and never point outside the support.
    assert (inf.index < len(support)).all()
    shadow = index >= len(support)
    assert shadow.any() and (inf.weights.transpose(1, 2)[shadow] == 0).all()


def test_group_norm_normalises_each_group_over_the_whole_scan():
    x = torch.randn(500, 16) * torch.arange(1, 17) + 3.0
    norm = PointGroupNorm(4, 16)
    y = norm(x).view(500, 4, 4)
    torch.testing.assert_close(y.mean(dim=(0, 2)), torch.zeros(4), atol=1e-5, rtol=0)
    torch.testing.assert_close(y.var(dim=(0, 2), unbiased=False), torch.ones(4), atol=1e-3, rtol=0)
    ref = torch.nn.functional.group_norm(x.T.unsqueeze(0), 4).squeeze(0).T
    torch.testing.assert_close(norm(x), ref, atol=1e-5, rtol=1e-5)


def test_backbone_outputs_dense_level_and_sparse_level_features():
    cfg = PinNetConfig.preset("tiny")
    pts = _cloud(4000, 2) * torch.tensor([10.0, 10.0, 1.0])
    pyr = build_pyramid(pts, cfg.first_voxel, cfg.num_levels, radius_factor=cfg.radius_factor,
                        max_neighbors=cfg.max_neighbors)
    out = KPConvFPN(cfg)(pyr)
    assert torch.equal(out.dense_points, pyr.points[cfg.dense_level])
    assert torch.equal(out.sparse_points, pyr.points[-1])
    assert out.dense_features.shape == (len(pyr.points[cfg.dense_level]), cfg.dense_dim)
    assert out.sparse_features.shape == (len(pyr.points[-1]), cfg.level_dims[-1])
    assert torch.isfinite(out.dense_features).all() and torch.isfinite(out.sparse_features).all()

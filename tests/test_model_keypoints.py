"""Consistent keypoint detection: a keypoint is a softmax-weighted mean of its k nearest dense
points at inference, and of k random points among the 2k nearest while training (random
dilation, RSKDD-Net); the saliency is a positive learned score."""

from __future__ import annotations

import pytest
import torch

from pinnet.model import PinNet, PinNetConfig
from pinnet.model.keypoints import group_neighbors
from pinnet.ops import KDTree


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def points() -> torch.Tensor:
    g = torch.Generator().manual_seed(4)
    ground = torch.rand(8000, 3, generator=g) * torch.tensor([50.0, 50.0, 0.1]) - torch.tensor([25.0, 25.0, 1.7])
    boxes = torch.cat([torch.rand(800, 3, generator=g) * torch.tensor([3.0, 3.0, 4.0]) + torch.tensor([x, y, -1.7])
                       for x, y in ((-10.0, 5.0), (8.0, -12.0), (15.0, 14.0))])
    return torch.cat([ground, boxes])


def test_inference_groups_are_the_k_nearest_dense_points_and_keypoints_their_weighted_mean(points):
    cfg = PinNetConfig.preset("tiny")
    net = PinNet.from_config(cfg, seed=0).eval()
    with torch.no_grad():
        out = net(points)
    k = cfg.keypoint_k
    expect = KDTree(out.dense_points).knn(out.sparse_points, k)[1]
    assert torch.equal(out.keypoint_groups, expect)
    w = out.keypoint_weights
    assert (w >= 0).all() and torch.allclose(w.sum(1), torch.ones(len(w)))
    group = out.dense_points[out.keypoint_groups]
    torch.testing.assert_close(out.keypoints, (w.unsqueeze(-1) * group).sum(1), atol=1e-4, rtol=0)
    assert (out.keypoints >= group.amin(1) - 1e-4).all() and (out.keypoints <= group.amax(1) + 1e-4).all()
    assert (out.scores > 0).all() and torch.allclose(out.scores, 1.0 / out.sigmas)


def test_training_draws_k_of_the_2k_nearest_reproducibly(points):
    cfg = PinNetConfig.preset("tiny")
    dense = points[::7]
    sparse = points[::211]
    tree = KDTree(dense)
    k = cfg.keypoint_k
    wide = tree.knn(sparse, 2 * k)[1]
    a = group_neighbors(sparse, tree, k, dilate=True, generator=torch.Generator().manual_seed(0))
    b = group_neighbors(sparse, tree, k, dilate=True, generator=torch.Generator().manual_seed(0))
    c = group_neighbors(sparse, tree, k, dilate=True, generator=torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert a.shape == (len(sparse), k)
    for row, allowed in zip(a, wide):
        assert set(row.tolist()) <= set(allowed.tolist()) and len(set(row.tolist())) == k
    assert not torch.equal(a, tree.knn(sparse, k)[1])  # dilated, not just the k nearest
    net = PinNet.from_config(cfg, seed=0).train()
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(6)
    assert not torch.equal(net(points, generator=g1).keypoints, net(points, generator=g2).keypoints)
    plain = PinNet.from_config(cfg.replace(random_dilation=False), seed=0).train()(points)
    assert torch.equal(plain.keypoint_groups, KDTree(plain.dense_points).knn(plain.sparse_points, k)[1])

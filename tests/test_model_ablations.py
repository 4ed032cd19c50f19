"""The ablation switches of the paper's Table III change the architecture as described:
without keypoint detection the voxel points P-hat and features F-hat go straight to the
transformer; without plane embeddings only the Euclidean and triplet-angle terms remain."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pinnet.model import PinNet, PinNetConfig


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def points() -> torch.Tensor:
    # A small synthetic street: ground, two facades and some poles.
    g = torch.Generator().manual_seed(0)
    ground = torch.rand(6000, 3, generator=g) * torch.tensor([40.0, 16.0, 0.05]) - torch.tensor([20.0, 8.0, 1.7])
    wall_a = torch.rand(3000, 3, generator=g) * torch.tensor([40.0, 0.05, 6.0]) + torch.tensor([-20.0, 8.0, -1.7])
    wall_b = torch.rand(3000, 3, generator=g) * torch.tensor([40.0, 0.05, 6.0]) + torch.tensor([-20.0, -8.0, -1.7])
    poles = torch.cat([torch.rand(150, 3, generator=g) * torch.tensor([0.2, 0.2, 4.0])
                       + torch.tensor([x, 5.0, -1.7]) for x in (-15.0, -5.0, 5.0, 15.0)])
    return torch.cat([ground, wall_a, wall_b, poles])


def _params(net: torch.nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def test_without_keypoint_detection_the_voxel_points_are_the_keypoints(points):
    full = PinNet.from_config(PinNetConfig.preset("tiny"), seed=0).eval()
    abl = PinNet.from_config(PinNetConfig.preset("tiny").replace(keypoint_detection=False), seed=0).eval()
    assert full.detector is not None and abl.detector is None
    assert _params(abl) < _params(full)
    assert abl.transformer.in_proj.in_features == abl.cfg.level_dims[-1]
    with torch.no_grad():
        a, b = full(points), abl(points)
    assert torch.equal(b.keypoints, b.sparse_points) and b.keypoint_weights is None
    assert torch.equal(a.sparse_points, b.sparse_points)
    assert not torch.allclose(a.keypoints, a.sparse_points)
    assert b.descriptors.shape == a.descriptors.shape
    d = b.to_description()
    np.testing.assert_allclose(np.linalg.norm(d.descriptors, axis=1), 1.0, atol=1e-5)


def test_without_plane_embeddings_only_euclidean_and_angular_terms_remain(points):
    full = PinNet.from_config(PinNetConfig.preset("tiny"), seed=0).eval()
    abl = PinNet.from_config(PinNetConfig.preset("tiny").replace(plane_embeddings=False), seed=0).eval()
    assert sorted(full.transformer.embedding.proj) == ["angle", "distance", "mahalanobis", "normal"]
    assert sorted(abl.transformer.embedding.proj) == ["angle", "distance"]
    assert _params(abl) < _params(full)
    with torch.no_grad():
        a, b = full(points), abl(points)
    torch.testing.assert_close(a.keypoints, b.keypoints)  # same backbone and detector weights
    assert not torch.allclose(a.descriptors, b.descriptors)
    assert torch.isfinite(b.descriptors).all()

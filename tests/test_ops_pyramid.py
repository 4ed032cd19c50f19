"""KPConv-FPN pyramid: shapes, index ranges, shadow indices and level sizes are consistent."""

from __future__ import annotations

import pytest
import torch

from pinnet.ops import build_pyramid


def _scene(n: int = 6000, seed: int = 0) -> torch.Tensor:
    """A ground plane, two walls and some clutter, ~40 m across (a toy LiDAR scene)."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 3, generator=g)
    ground = torch.stack([u[:, 0] * 40 - 20, u[:, 1] * 40 - 20, 0.05 * u[:, 2]], 1)
    wall = torch.stack([u[:, 0] * 30 - 15, torch.full((n,), 8.0), u[:, 2] * 4], 1)
    side = torch.stack([torch.full((n,), -12.0), u[:, 1] * 20 - 10, u[:, 2] * 3], 1)
    blob = torch.randn(n // 4, 3, generator=g) + torch.tensor([5.0, -5.0, 1.0])
    return torch.cat([ground, wall, side, blob])


@pytest.fixture(scope="module")
def scene() -> torch.Tensor:
    return _scene()


def test_levels_shrink_and_indices_stay_in_range(scene: torch.Tensor) -> None:
    limits = [20, 16, 12, 8]
    pyr = build_pyramid(scene, 0.5, 4, max_neighbors=limits)
    n = pyr.lengths
    assert pyr.num_levels == 4 and all(a > b > 0 for a, b in zip(n, n[1:]))
    assert pyr.voxel_sizes == [0.5, 1.0, 2.0, 4.0]
    assert pyr.radii == pytest.approx([2.5 * v for v in pyr.voxel_sizes])
    assert len(pyr.neighbors) == 4 and len(pyr.pooling) == 3 and len(pyr.upsampling) == 3
    assert pyr.voxel_inverse[0].shape == (len(scene),)
    for level in range(4):
        pts, nb = pyr.points[level], pyr.neighbors[level]
        assert pts.shape == (n[level], 3) and pts.dtype == torch.float32
        assert nb.shape == (n[level], limits[level]) and nb.dtype == torch.int64
        assert int(nb.min()) >= 0 and int(nb.max()) <= n[level]  # n[level] is the shadow
        assert torch.equal(nb[:, 0], torch.arange(n[level]))  # each point is its own nearest
        if level == 0:
            continue
        inv = pyr.voxel_inverse[level]
        assert inv.shape == (n[level - 1],) and int(inv.max()) == n[level] - 1
        pool, up = pyr.pooling[level - 1], pyr.upsampling[level - 1]
        assert pool.shape == (n[level], limits[level - 1])
        assert int(pool.min()) >= 0 and int(pool.max()) <= n[level - 1]
        assert up.shape == (n[level - 1],) and int(up.max()) < n[level]


def test_neighbours_lie_within_the_level_radius(scene: torch.Tensor) -> None:
    pyr = build_pyramid(scene, 0.5, 3, max_neighbors=16)
    for level, nb in enumerate(pyr.neighbors):
        pts = pyr.points[level]
        padded = torch.cat([pts, torch.full((1, 3), 1e6)])  # KPConv-style shadow point
        d = (padded[nb] - pts[:, None]).norm(dim=-1)
        valid = nb < len(pts)
        assert (d[valid] <= pyr.radii[level] + 1e-5).all()
        assert ((nb == len(pts)) | valid).all()
    for level, pool in enumerate(pyr.pooling):
        fine, coarse = pyr.points[level], pyr.points[level + 1]
        valid = pool < len(fine)
        assert valid[:, 0].all()  # every coarse barycentre has fine points within r
        d = (fine[pool.clamp(max=len(fine) - 1)] - coarse[:, None]).norm(dim=-1)
        assert (d[valid] <= pyr.radii[level] + 1e-5).all()


def test_upsampling_points_at_the_nearest_coarse_point(scene: torch.Tensor) -> None:
    pyr = build_pyramid(scene, 0.5, 3)
    for level, up in enumerate(pyr.upsampling):
        ref = torch.cdist(pyr.points[level], pyr.points[level + 1]).argmin(dim=1)
        assert torch.equal(up, ref)


def test_timings_single_level_and_device_copy(scene: torch.Tensor) -> None:
    pyr = build_pyramid(scene, 1.0, 1)
    assert pyr.lengths[0] > 0 and pyr.pooling == [] and pyr.upsampling == []
    assert {"L0/voxel", "L0/tree", "L0/neighbors", "total"} <= set(pyr.timings_ms)
    moved = pyr.to("cpu")
    assert torch.equal(moved.neighbors[0], pyr.neighbors[0]) and len(moved.trees) == 1
    with pytest.raises(ValueError):
        build_pyramid(scene, 1.0, 2, max_neighbors=[8])

"""Voxel-grid subsampling: one barycentre per occupied voxel, deterministic, order-free."""

from __future__ import annotations

import torch

from pinnet.ops import voxel_subsample


def _cloud(n: int = 2000, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g) * torch.tensor([20.0, 20.0, 4.0]) - 10.0).float()


def _reference(points: torch.Tensor, voxel: float) -> dict[tuple[int, int, int], torch.Tensor]:
    """Per-voxel mean computed the slow, obvious way (float64)."""
    groups: dict[tuple[int, int, int], list[torch.Tensor]] = {}
    for p, c in zip(points.double(), torch.floor(points / voxel).long().tolist()):
        groups.setdefault(tuple(c), []).append(p)
    return {c: torch.stack(ps).mean(0) for c, ps in groups.items()}


def test_one_barycentre_per_occupied_voxel() -> None:
    points, voxel = _cloud(600), 2.5
    centroids, inverse = voxel_subsample(points, voxel, return_inverse=True)
    ref = _reference(points, voxel)
    assert centroids.shape == (len(ref), 3) and centroids.dtype == torch.float32
    # Each centroid is the mean of the points mapped to it, and lies inside that voxel.
    for row, c in enumerate(centroids):
        members = points[inverse == row]
        key = tuple(torch.floor(members[0] / voxel).long().tolist())
        assert (torch.floor(members / voxel).long() == torch.tensor(key)).all()
        torch.testing.assert_close(c.double(), ref[key], atol=1e-5, rtol=0)
    assert inverse.dtype == torch.int64 and inverse.shape == (len(points),)
    assert int(inverse.min()) == 0 and int(inverse.max()) == len(centroids) - 1


def test_output_is_sorted_by_voxel_and_deterministic() -> None:
    points, voxel = _cloud(), 0.7
    a = voxel_subsample(points, voxel)
    b = voxel_subsample(points.clone(), voxel)
    assert torch.equal(a, b)
    keys = torch.floor(a / voxel).long().tolist()
    assert keys == sorted(keys)  # lexicographic (ix, iy, iz)


def test_permutation_invariant() -> None:
    points, voxel = _cloud(5000, seed=1), 0.5
    perm = torch.randperm(len(points), generator=torch.Generator().manual_seed(2))
    a, inv_a = voxel_subsample(points, voxel, return_inverse=True)
    b, inv_b = voxel_subsample(points[perm], voxel, return_inverse=True)
    assert a.shape == b.shape
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)
    assert torch.equal(inv_a[perm], inv_b)


def test_translation_by_whole_voxels_keeps_voxels() -> None:
    points, voxel = _cloud(), 0.5
    shift = torch.tensor([3.0, -2.0, 1.5])  # multiples of the voxel size
    a = voxel_subsample(points, voxel)
    b = voxel_subsample(points + shift, voxel)
    torch.testing.assert_close(a + shift, b, atol=1e-5, rtol=0)


def test_far_from_origin_keeps_precision() -> None:
    points = _cloud(500) * 0.01 + torch.tensor([5000.0, -3000.0, 20.0])
    centroids = voxel_subsample(points, 0.05)
    ref = _reference(points, 0.05)
    got = {tuple(torch.floor(c.double() / 0.05).long().tolist()): c for c in centroids}
    assert len(got) == len(ref)
    err = max(float((got[k].double() - v).abs().max()) for k, v in ref.items())
    assert err < 1e-3  # float32 ulp at 5 km is 5e-4


def test_single_point_and_empty() -> None:
    p = torch.tensor([[0.25, -0.5, 1.0]])
    c, inv = voxel_subsample(p, 1.0, return_inverse=True)
    assert torch.equal(c, p) and inv.tolist() == [0]
    c, inv = voxel_subsample(torch.empty(0, 3), 1.0, return_inverse=True)
    assert c.shape == (0, 3) and inv.shape == (0,)

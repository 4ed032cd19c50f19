"""kNN and fixed-K radius neighbours equal a brute-force torch.cdist reference."""

from __future__ import annotations

import pytest
import torch

from pinnet.ops import KDTree, available_backends, knn, radius_neighbors

BACKENDS = available_backends()


def _clouds(m: int = 300, n: int = 500, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(m, 3, generator=g) * 4.0, torch.rand(n, 3, generator=g) * 4.0


def _brute_knn(q: torch.Tensor, s: torch.Tensor, k: int, r: float | None):
    d = torch.cdist(q.double(), s.double())
    kk = min(k, len(s))
    dist, idx = torch.topk(d, kk, dim=1, largest=False)  # sorted nearest first
    dist = torch.cat([dist, torch.full((len(q), k - kk), float("inf"), dtype=dist.dtype)], 1)
    idx = torch.cat([idx, torch.full((len(q), k - kk), len(s), dtype=idx.dtype)], 1)
    if r is not None:
        idx[dist >= r] = len(s)
        dist[dist >= r] = float("inf")
    return dist.float(), idx


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", [1, 8, 32])
def test_knn_equals_bruteforce(backend: str, k: int) -> None:
    q, s = _clouds()
    dist, idx = knn(q, s, k, backend=backend)
    ref_d, ref_i = _brute_knn(q, s, k, None)
    assert idx.shape == (len(q), k) and idx.dtype == torch.int64 and dist.dtype == torch.float32
    assert torch.equal(idx, ref_i)
    torch.testing.assert_close(dist, ref_d, atol=1e-5, rtol=0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_radius_neighbors_equal_bruteforce_with_shadow_index(backend: str) -> None:
    q, s = _clouds()
    radius, k = 0.6, 16
    idx = radius_neighbors(q, s, radius, k, backend=backend)
    _, ref = _brute_knn(q, s, k, radius)
    assert idx.shape == (len(q), k) and idx.dtype == torch.int64
    assert (idx == len(s)).any() and (idx < len(s)).any()  # both cases are exercised
    assert torch.equal(idx, ref)
    # Missing slots come last in every row: valid neighbours are nearest first.
    valid = idx < len(s)
    assert torch.equal(valid, valid.cummin(dim=1).values)


@pytest.mark.parametrize("backend", BACKENDS)
def test_fewer_support_points_than_k_pad_with_shadow(backend: str) -> None:
    q, s = _clouds(m=20, n=5)
    dist, idx = knn(q, s, 8, backend=backend)
    assert torch.equal(idx[:, 5:], torch.full((20, 3), 5))
    assert torch.isinf(dist[:, 5:]).all()
    assert sorted(idx[0, :5].tolist()) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("backend", BACKENDS)
def test_tree_is_reusable_and_nearest_matches_knn(backend: str) -> None:
    q, s = _clouds()
    tree = KDTree(s, backend)
    assert len(tree) == len(s) and tree.backend == backend
    nearest = tree.nearest(q)
    assert nearest.shape == (len(q),)
    assert torch.equal(nearest, torch.cdist(q, s).argmin(dim=1))
    assert torch.equal(tree.radius(q, 0.5, 4), radius_neighbors(q, s, 0.5, 4, backend=backend))


def test_empty_support_and_queries() -> None:
    q, s = _clouds(m=4, n=0)
    dist, idx = knn(q, s, 3)
    assert torch.equal(idx, torch.zeros(4, 3, dtype=torch.int64)) and torch.isinf(dist).all()
    dist, idx = knn(torch.empty(0, 3), _clouds()[1], 3)
    assert idx.shape == (0, 3) and dist.shape == (0, 3)

"""The paper's inter-scan distance d(P, Q) (Sec. III-D) and its batched, exact implementation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.distance import cdist

from pinnet.retrieval.distance import batched_scan_distances, scan_distance, smallest_entries


def _unit(rng: np.random.Generator, n: int, d: int) -> np.ndarray:
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _brute(f: np.ndarray, g: np.ndarray, s: int) -> tuple[float, np.ndarray]:
    d = cdist(f.astype(np.float64), g.astype(np.float64))
    flat = np.sort(d.ravel())[: min(s, d.size)]
    return float(flat.mean()), d


@pytest.mark.parametrize("m,n,s", [(40, 50, 16), (64, 64, 256), (10, 12, 256), (1, 7, 3), (300, 200, 256)])
def test_paper_distance_equals_brute_force_mean_of_s_smallest(m: int, n: int, s: int) -> None:
    rng = np.random.default_rng(m * 1000 + n)
    f, g = _unit(rng, m, 32), _unit(rng, n, 32)
    d, pairs = scan_distance(f, g, s)
    want, full = _brute(f, g, s)
    assert d == pytest.approx(want, abs=1e-5)
    k = min(s, m * n)
    assert pairs.shape == (k, 2)
    # the pairs are k distinct entries whose distances are the k smallest of the matrix
    assert len({tuple(p) for p in pairs.tolist()}) == k
    picked = full[pairs[:, 0], pairs[:, 1]]
    np.testing.assert_allclose(np.sort(picked), np.sort(full.ravel())[:k], atol=1e-5)


def test_pair_distances_are_ascending_and_match_the_pairs() -> None:
    rng = np.random.default_rng(1)
    f, g = _unit(rng, 50, 16), _unit(rng, (3 * 60), 16).reshape(3, 60, 16)
    out = batched_scan_distances(f, g, None, 100)
    for c in range(3):
        assert np.all(np.diff(out.pair_distances[c]) >= 0)
        direct = np.linalg.norm(f[out.pairs[c, :, 0]] - g[c, out.pairs[c, :, 1]], axis=1)
        np.testing.assert_allclose(out.pair_distances[c], direct, atol=1e-5)
        assert out.distance[c] == pytest.approx(out.pair_distances[c].mean(), abs=1e-6)


def test_padded_batch_equals_one_candidate_at_a_time() -> None:
    rng = np.random.default_rng(2)
    f = _unit(rng, 30, 24)
    cands = [_unit(rng, n, 24) for n in (30, 5, 17, 1)]
    g = np.zeros((4, 30, 24), np.float32)
    for i, c in enumerate(cands):
        g[i, : len(c)] = c
        g[i, len(c):] = 0.123  # padding content must not matter
    out = batched_scan_distances(f, g, np.array([len(c) for c in cands]), 64)
    for i, c in enumerate(cands):
        d, pairs = scan_distance(f, c, 64)
        assert out.distance[i] == pytest.approx(d, abs=1e-6)
        assert out.num_pairs[i] == min(64, 30 * len(c))
        assert (out.pairs[i, : out.num_pairs[i], 1] < len(c)).all()


def test_offsets_are_added_to_squared_distances() -> None:
    rng = np.random.default_rng(3)
    f, g = _unit(rng, 20, 8), _unit(rng, 2 * 25, 8).reshape(2, 25, 8)
    row, col = rng.uniform(0, 0.3, 20).astype(np.float32), -rng.uniform(0, 0.3, (2, 25)).astype(np.float32)
    out = batched_scan_distances(f, g, None, 30, row, col)
    for c in range(2):
        d2 = cdist(f, g[c], "sqeuclidean") + row[:, None] + col[c][None, :]
        want = np.sqrt(np.maximum(np.sort(d2.ravel())[:30], 0)).mean()
        assert out.distance[c] == pytest.approx(want, abs=1e-5)


@pytest.mark.parametrize("shape,k", [((5, 384, 384), 256), ((3, 100, 300), 256), ((2, 300, 40), 256),
                                     ((4, 30, 20), 256), ((2, 600, 600), 10)])
def test_prefiltered_selection_equals_full_topk(shape: tuple[int, int, int], k: int) -> None:
    gen = torch.Generator().manual_seed(sum(shape))
    d2 = torch.rand(shape, generator=gen)
    d2[0, :, :3] = 0.0  # ties and a few very small entries
    k = min(k, shape[1] * shape[2])
    v, i = smallest_entries(d2, k)
    ref = torch.topk(d2.reshape(shape[0], -1), k, dim=1, largest=False, sorted=True).values
    torch.testing.assert_close(v, ref)
    torch.testing.assert_close(torch.gather(d2.reshape(shape[0], -1), 1, i), v)


def test_candidate_without_keypoints_is_infinitely_far() -> None:
    rng = np.random.default_rng(4)
    f, g = _unit(rng, 10, 8), _unit(rng, 2 * 10, 8).reshape(2, 10, 8)
    out = batched_scan_distances(f, g, np.array([10, 0]), 16)
    assert np.isfinite(out.distance[0]) and np.isinf(out.distance[1]) and out.num_pairs[1] == 0

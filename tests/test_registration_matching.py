"""The inter-scan distance (eq. 3) and its correspondences."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.registration import descriptor_distances, inter_scan_distance, match_descriptors


def _unit(rng, n, d=32):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_descriptor_distances_equal_brute_force_norms():
    rng = np.random.default_rng(0)
    f, g = _unit(rng, 70), _unit(rng, 50)
    np.testing.assert_allclose(descriptor_distances(f, g), np.linalg.norm(f[:, None] - g[None], axis=2), atol=1e-5)


@pytest.mark.parametrize("m,n,s", [(300, 400, 256), (40, 30, 256), (10, 10, 100), (1000, 800, 256), (20, 20, 1)])
def test_inter_scan_distance_is_the_mean_of_the_s_smallest_entries(m, n, s):
    rng = np.random.default_rng(m + n)
    f, g = _unit(rng, m), _unit(rng, n)
    D = np.linalg.norm(f[:, None] - g[None], axis=2)
    ref = np.sort(D.ravel())[:s]
    assert inter_scan_distance(f, g, s) == pytest.approx(ref.mean(), abs=1e-5)
    mt = match_descriptors(f, g, s, "topk")
    assert len(mt) == min(s, m * n)
    # the correspondences are exactly those s entries, best first
    np.testing.assert_allclose(mt.distances, ref, atol=1e-5)
    np.testing.assert_allclose(D[mt.source_idx, mt.target_idx], ref, atol=1e-5)
    assert mt.distance == pytest.approx(ref.mean(), abs=1e-5)


def test_topk_allows_a_keypoint_in_several_pairs_and_the_variants_do_not():
    rng = np.random.default_rng(1)
    g = _unit(rng, 200)
    f = _unit(rng, 200)
    f[:5] = g[0] + 0.01 * _unit(rng, 5)           # five source points all close to target 0
    g[1:6] = f[100] + 0.01 * _unit(rng, 5)        # and five targets close to source 100
    top = match_descriptors(f, g, 50, "topk")
    assert np.sum(top.target_idx == 0) >= 5 and np.sum(top.source_idx == 100) >= 5
    row = match_descriptors(f, g, 50, "row_unique")
    assert len(np.unique(row.source_idx)) == len(row)
    mut = match_descriptors(f, g, 50, "mutual")
    assert len(np.unique(mut.source_idx)) == len(mut) == len(np.unique(mut.target_idx))
    D = descriptor_distances(f, g)
    assert np.all(D.argmin(1)[mut.source_idx] == mut.target_idx)
    assert np.all(D.argmin(0)[mut.target_idx] == mut.source_idx)
    # the distance is eq. (3) whatever the correspondence mode
    assert row.distance == mut.distance == top.distance


def test_identical_sets_have_zero_distance_and_identity_matches():
    rng = np.random.default_rng(2)
    f = _unit(rng, 300)
    m = match_descriptors(f, f, 256, "mutual")
    assert m.distance == pytest.approx(0.0, abs=1e-3)
    np.testing.assert_array_equal(m.source_idx, m.target_idx)


def test_empty_sets_have_infinite_distance_and_no_matches():
    f = np.zeros((0, 32), np.float32)
    g = np.ones((5, 32), np.float32)
    assert inter_scan_distance(f, g) == float("inf")
    assert len(match_descriptors(g, f)) == 0


def test_bad_inputs_are_rejected():
    with pytest.raises(ValueError):
        descriptor_distances(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError):
        match_descriptors(np.zeros((3, 4)), np.zeros((3, 4)), mode="nearest")


def test_coarse_alignment_from_precomputed_matches_equals_matching_inside():
    from pinnet.description import Description
    from pinnet.registration import RegistrationConfig, coarse_align, coarse_from_matches, se3_exp

    rng = np.random.default_rng(3)
    kp = rng.uniform(-20, 20, (300, 3)).astype(np.float32)
    T = se3_exp([0.0, 0.0, 1.0, 2.0, -1.0, 0.2])
    desc = _unit(rng, 300)
    src = Description(kp, desc, np.ones(300, np.float32))
    tgt = Description((kp @ T[:3, :3].T + T[:3, 3]).astype(np.float32), desc, np.ones(300, np.float32))
    cfg = RegistrationConfig()
    m = match_descriptors(src.descriptors, tgt.descriptors, cfg.s, cfg.match_mode)
    a, b = coarse_align(src, tgt, cfg), coarse_from_matches(src, tgt, m, cfg)
    np.testing.assert_allclose(a.T, b.T)
    np.testing.assert_allclose(a.T, T, atol=1e-4)

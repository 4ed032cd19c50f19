"""Training augmentation: the paper's rigid perturbation keeps the ground truth exact, and the
optional scene-scale factor grows or shrinks both scans of a pair together."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.training.augment import AugmentConfig, augment_pair, augment_scan


@pytest.fixture()
def pair():
    rng = np.random.default_rng(3)
    src = (rng.normal(size=(2000, 3)) * [12.0, 12.0, 2.0]).astype(np.float32)
    T = np.eye(4)
    c, s = np.cos(0.4), np.sin(0.4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = [3.0, -1.0, 0.2]
    return src, (src @ T[:3, :3].T + T[:3, 3]).astype(np.float32), T


def _spread(p: np.ndarray) -> float:
    return float(np.linalg.norm(p - p.mean(axis=0), axis=1).mean())


@pytest.mark.parametrize("scale", [(1.0, 1.0), (0.5, 1.1)])
def test_the_augmented_ground_truth_still_aligns_the_pair(pair, scale):
    src, tgt, T = pair
    exact = AugmentConfig(dropout=0.0, jitter_sigma=0.0, scale=scale)
    out = augment_pair(src, tgt, T, np.random.default_rng(0), exact)
    G = out.T_target_source
    np.testing.assert_allclose(out.source @ G[:3, :3].T + G[:3, 3], out.target, atol=1e-3)
    np.testing.assert_allclose(G[:3, :3] @ G[:3, :3].T, np.eye(3), atol=1e-9)   # still rigid


def test_scale_augmentation_resizes_both_scans_by_one_factor_in_range(pair):
    src, tgt, T = pair
    cfg = AugmentConfig(dropout=0.0, jitter_sigma=0.0, scale=(0.5, 0.8))
    factors = []
    for seed in range(20):
        out = augment_pair(src, tgt, T, np.random.default_rng(seed), cfg)
        f_src, f_tgt = _spread(out.source) / _spread(src), _spread(out.target) / _spread(tgt)
        assert f_src == pytest.approx(f_tgt, rel=1e-4)
        factors.append(f_src)
    assert 0.5 - 1e-4 <= min(factors) and max(factors) <= 0.8 + 1e-4
    assert max(factors) - min(factors) > 0.1          # drawn, not fixed


def test_without_scale_augmentation_the_random_stream_is_the_papers(pair):
    """Off draws nothing for it, so runs started before it existed resume bit for bit."""
    src, tgt, T = pair
    out = augment_pair(src, tgt, T, np.random.default_rng(7), AugmentConfig())
    rng = np.random.default_rng(7)
    s, _ = augment_scan(src, rng, AugmentConfig())
    t, _ = augment_scan(tgt, rng, AugmentConfig())
    assert np.array_equal(out.source, s) and np.array_equal(out.target, t)


def test_a_scale_range_must_be_positive_and_ordered():
    for bad in [(0.0, 1.0), (1.2, 0.8), (-1.0, 1.0)]:
        with pytest.raises(ValueError, match="scale"):
            AugmentConfig(scale=bad)

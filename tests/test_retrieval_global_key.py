"""The per-keyframe global key: unit norm, padding-blind, pooled identically in the coded space."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.retrieval.compression import CompressionConfig, KeyframeCodec
from pinnet.retrieval.global_key import GlobalKeyConfig, GlobalKeyModel, pool, weighted_mean
from pinnet.retrieval.synthetic import SyntheticWorld, small_config


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(small_config(seed=3))


def _stack(scans: list) -> tuple[np.ndarray, np.ndarray]:
    return np.stack([s.descriptors for s in scans]), np.stack([s.scores for s in scans])


def test_keys_are_unit_and_ignore_padding(world: SyntheticWorld) -> None:
    cfg = GlobalKeyConfig(whiten=False)
    model = GlobalKeyModel(cfg, 64)
    a, b = world.scan(0, 0), world.scan(1, 0).top(40)
    desc = np.zeros((2, 64, 64), np.float32)
    scores = np.full((2, 64), 99.0, np.float32)  # padding scores must not change the weights
    desc[0], scores[0] = a.descriptors, a.scores
    desc[1, :40], scores[1, :40] = b.descriptors, b.scores
    desc[1, 40:] = 5.0
    keys = model.keys(desc, scores, np.array([64, 40]))
    np.testing.assert_allclose(np.linalg.norm(keys, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(keys[1], model.key(b), atol=1e-6)


def test_saliency_weighting_is_scale_free(world: SyntheticWorld) -> None:
    d = world.scan(2, 0)
    cfg = GlobalKeyConfig(whiten=False)
    m1 = weighted_mean(d.descriptors[None], d.scores[None], None, cfg)
    m2 = weighted_mean(d.descriptors[None], 10 * d.scores[None] - 3, None, cfg)
    np.testing.assert_allclose(m1, m2, atol=1e-6)


def test_pooling_in_the_coded_space_equals_pooling_the_reconstructions(world: SyntheticWorld) -> None:
    sample = np.concatenate([world.scan(500 + p, 0).descriptors for p in range(40)])
    codec = KeyframeCodec.fit(CompressionConfig(None, "int8_vector", pca_dim=24), sample)  # affine, with mean
    cfg = GlobalKeyConfig(whiten=False)
    d = world.scan(3, 0)
    y, _ = codec.decode_coded(codec.encode_descriptors(d.descriptors))
    coded = codec.unproject(weighted_mean(y[None], d.scores[None], None, cfg))
    direct = pool(codec.unproject(y)[None], d.scores[None], None, cfg)
    np.testing.assert_allclose(coded, direct, atol=1e-5)


def test_whitening_ranks_revisits_above_unrelated_places(world: SyntheticWorld) -> None:
    train = [world.scan(10_000 + p, 0) for p in range(300)]
    stored = [world.scan(p, 0) for p in range(300)]
    queries = [world.scan(p, 1) for p in range(30)]

    def recall_at_1(cfg: GlobalKeyConfig) -> float:
        model = GlobalKeyModel.fit(cfg, *_stack(train))
        ks, kq = model.keys(*_stack(stored)), model.keys(*_stack(queries))
        return float(((kq @ ks.T).argmax(1) == np.arange(30)).mean())

    plain, white = recall_at_1(GlobalKeyConfig(whiten=False)), recall_at_1(GlobalKeyConfig())
    assert white >= 0.9 and white > plain


def test_unfitted_whitening_says_so() -> None:
    model = GlobalKeyModel(GlobalKeyConfig(), 8)
    with pytest.raises(RuntimeError, match="not fitted"):
        model.keys(np.ones((1, 3, 8), np.float32), None)

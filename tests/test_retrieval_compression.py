"""Keyframe compression: round trips within the expected error, sizes as computed."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.description import Description
from pinnet.retrieval.compression import CompressionConfig, KeyframeCodec
from pinnet.retrieval.database import top_indices
from pinnet.retrieval.distortion import compressed_distance_matrix, distance_matrix
from pinnet.retrieval.synthetic import SyntheticWorld, small_config

DIM = 64


@pytest.fixture(scope="module")
def world() -> SyntheticWorld:
    return SyntheticWorld(small_config(seed=5))


@pytest.fixture(scope="module")
def sample(world: SyntheticWorld) -> np.ndarray:
    return np.concatenate([world.scan(10_000 + p, 0).descriptors for p in range(60)])  # 3840 x 64


def _rel_err(x: np.ndarray, y: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(x - y, axis=1) / np.linalg.norm(x, axis=1)))


@pytest.mark.parametrize("cfg,k,want", [
    (CompressionConfig(None, "fp32", keypoints="fp32", scores="fp32"), 512, 532_480),
    (CompressionConfig(512, "int8_vector", scores="fp16"), 512, 136_216),
    (CompressionConfig(256, "int8_vector", scores="fp16"), 512, 68_120),
    (CompressionConfig(64, "int8_vector", scores="fp16"), 512, 17_048),
    (CompressionConfig(256, "int8_vector", pca_dim=48, scores="fp16", error_correction=False), 512, 14_872),
    (CompressionConfig(256, "pq", scores="fp16", error_correction=False), 512, 10_264),
    (CompressionConfig(384, "pq", scores="fp16", error_correction=False), 512, 15_384),
    (CompressionConfig(384, "pq", scores="fp16"), 512, 15_768),
    (CompressionConfig(), 512, 15_392),
    (CompressionConfig(), 100, 100 * 40 + 32),
])
def test_bytes_per_keyframe_follow_the_documented_arithmetic(cfg: CompressionConfig, k: int, want: int) -> None:
    assert cfg.bytes_per_keyframe(256, k) == want


def test_default_fits_the_16_kb_budget() -> None:
    assert CompressionConfig().bytes_per_keyframe(256, 10_000) <= 16_000


@pytest.mark.parametrize("cfg", [
    CompressionConfig(48, "fp32", keypoints="fp32", scores="fp32"),
    CompressionConfig(48, "fp16", keypoints="fp16", scores="fp16"),
    CompressionConfig(48, "int8_vector"),
    CompressionConfig(48, "int8_dim"),
    CompressionConfig(48, "pq", pq_subquantizers=16, pq_bits=4, pq_rotation="none"),
    CompressionConfig(48, "int8_vector", pca_dim=32),
])
def test_encoded_size_equals_the_computed_size(cfg: CompressionConfig, world: SyntheticWorld,
                                               sample: np.ndarray) -> None:
    codec = KeyframeCodec.fit(cfg, sample)
    enc = codec.encode(world.scan(1, 0))
    assert len(enc) == 48
    assert enc.nbytes == cfg.bytes_per_keyframe(DIM, 64)


@pytest.mark.parametrize("scheme,bound", [("fp32", 1e-7), ("fp16", 1e-3), ("int8_vector", 0.02), ("int8_dim", 0.03)])
def test_scalar_schemes_round_trip_within_their_step(scheme: str, bound: float, world: SyntheticWorld,
                                                    sample: np.ndarray) -> None:
    codec = KeyframeCodec.fit(CompressionConfig(None, scheme), sample)  # type: ignore[arg-type]
    x = world.scan(2, 0).descriptors
    y = codec.decode_descriptors(codec.encode_descriptors(x))
    assert _rel_err(x, y) < bound
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), 1.0, atol=1e-5)  # Description contract
    if scheme == "int8_vector":  # per element error at most half a step of that vector's scale
        step = np.abs(x).max(1, keepdims=True) / 127
        assert (np.abs(x - y) <= 0.51 * step + 2e-3).all()


def test_pq_round_trip_carries_its_own_error(world: SyntheticWorld, sample: np.ndarray) -> None:
    cfg = CompressionConfig(None, "pq", pq_subquantizers=16, pq_bits=4, pq_rotation="none")
    codec = KeyframeCodec.fit(cfg, sample)
    x = world.scan(3, 0).descriptors
    codes = codec.encode_descriptors(x)
    assert codes.shape == (64, 16 * 4 // 8 + 1)
    y, err2 = codec.decode_coded(codes)
    true_err = np.linalg.norm(x - codec.unproject(y), axis=1)
    np.testing.assert_allclose(np.sqrt(err2), true_err, atol=0.5 / 127.5 + 1e-6)  # one uint8 step
    assert _rel_err(x, codec.decode_descriptors(codes)) < 0.6
    # far better than a random unit vector (relative error ~1.4)
    assert _rel_err(x, codec.decode_descriptors(codes)) < 0.5 * _rel_err(x, np.roll(x, 1, axis=0))


def test_opq_rotation_is_orthonormal_and_does_not_hurt(sample: np.ndarray, world: SyntheticWorld) -> None:
    base = CompressionConfig(None, "pq", pq_subquantizers=8, pq_bits=4, pq_rotation="none")
    plain = KeyframeCodec.fit(base, sample[:2000])
    opq = KeyframeCodec.fit(CompressionConfig(None, "pq", pq_subquantizers=8, pq_bits=4, opq_iterations=2),
                            sample[:2000])
    r = opq.projection
    np.testing.assert_allclose(r @ r.T, np.eye(DIM), atol=1e-4)
    x = world.scan(4, 0).descriptors
    e_plain = _rel_err(x, plain.decode_descriptors(plain.encode_descriptors(x)))
    e_opq = _rel_err(x, opq.decode_descriptors(opq.encode_descriptors(x)))
    assert e_opq < e_plain * 1.05


def test_pca_projection_keeps_exact_query_geometry(sample: np.ndarray, world: SyntheticWorld) -> None:
    codec = KeyframeCodec.fit(CompressionConfig(None, "fp32", pca_dim=24), sample)
    x = world.scan(5, 0).descriptors
    y, res = codec.project(x)
    assert y.shape == (64, 24) and res is not None
    np.testing.assert_allclose((y**2).sum(1) + res, ((x - codec.mean) ** 2).sum(1), rtol=1e-4, atol=1e-5)


def test_keypoints_int16_are_millimetre_exact_and_scores_uint8_keep_order() -> None:
    rng = np.random.default_rng(0)
    kp = rng.uniform(-80, 80, size=(200, 3)).astype(np.float32)
    scores = rng.normal(size=200).astype(np.float32)
    desc = rng.normal(size=(200, 8)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    codec = KeyframeCodec(CompressionConfig(None, "fp16"), 8)
    out = codec.decode(codec.encode(Description(kp, desc, scores)))
    assert np.abs(out.keypoints - kp).max() <= 160 / 65534 / 2 * 1.01  # half a 2.4 mm step
    step = (scores.max() - scores.min()) / 255
    assert np.abs(out.scores - scores).max() <= step / 2 * 1.01
    fp16 = KeyframeCodec(CompressionConfig(None, "fp16", keypoints="fp16"), 8)
    # fp16 keypoints have a 6.25 cm step beyond 64 m: why int16 is the default
    assert np.abs(fp16.decode(fp16.encode(Description(kp, desc, scores))).keypoints - kp).max() > 0.01


def test_saliency_cap_keeps_the_most_salient_keypoints_in_order(world: SyntheticWorld) -> None:
    d = world.scan(6, 0)
    codec = KeyframeCodec(CompressionConfig(20, "fp32", keypoints="fp32", scores="fp32"), DIM)
    out = codec.decode(codec.encode(d))
    idx = top_indices(d, 20)
    np.testing.assert_array_equal(idx, np.sort(idx))
    np.testing.assert_allclose(out.keypoints, d.top(20).keypoints)
    np.testing.assert_allclose(out.keypoints, d.keypoints[idx])
    assert out.scores.min() >= np.sort(d.scores)[-20]


def test_codec_rebuilt_from_its_state_encodes_identically(sample: np.ndarray, world: SyntheticWorld) -> None:
    cfg = CompressionConfig(48, "pq", pq_subquantizers=16, pq_bits=4, pca_dim=48, pq_rotation="none")
    codec = KeyframeCodec.fit(cfg, sample)
    again = KeyframeCodec(cfg, DIM, **codec.state())
    x = world.scan(7, 0).descriptors
    np.testing.assert_array_equal(codec.encode_descriptors(x), again.encode_descriptors(x))


def test_unfitted_codec_says_it_needs_fitting() -> None:
    codec = KeyframeCodec(CompressionConfig(), 256)
    assert not codec.fitted
    with pytest.raises(RuntimeError, match="fitted codec"):
        codec.encode_descriptors(np.ones((2, 256), np.float32))


def test_compressed_distance_tracks_fp32(world: SyntheticWorld, sample: np.ndarray) -> None:
    stored = [world.scan(p, 0) for p in range(12)]
    queries = [world.scan(p, 1).top(48).descriptors for p in range(6)]
    ref = distance_matrix(queries, [d.top(48).descriptors for d in stored], s=32)
    int8 = KeyframeCodec(CompressionConfig(48, "int8_vector"), DIM)
    close = compressed_distance_matrix(int8, queries, stored, s=32)
    np.testing.assert_allclose(close, ref, atol=5e-3)
    diag = np.arange(len(queries))
    errs = {}
    for correct in (True, False):
        cfg = CompressionConfig(48, "pq", pq_subquantizers=16, pq_bits=4, pq_rotation="none", error_correction=correct)
        dm = compressed_distance_matrix(KeyframeCodec.fit(cfg, sample), queries, stored, s=32)
        errs[correct] = np.abs(dm[diag, diag] - ref[diag, diag]).mean()
        if correct:  # with the stored error the revisit stays the nearest
            np.testing.assert_array_equal(dm.argmin(1), ref.argmin(1))
    # the correction removes the inflation of true matches (~err^2) that plain PQ distances have
    assert errs[True] < 0.5 * errs[False]


def test_distortion_measurement_on_given_keyframes(world: SyntheticWorld) -> None:
    from pinnet.retrieval.distortion import measure_distortion

    database = [world.scan(p, 0) for p in range(10)]
    queries = [world.scan(p, 1) for p in range(5)] + [world.scan(100 + p, 1) for p in range(5)]
    truth = np.array([0, 1, 2, 3, 4, -1, -1, -1, -1, -1])
    cfg = CompressionConfig(48, "int8_vector")
    ref, (row,) = measure_distortion(database, queries, truth, {"int8": cfg}, s=32)
    assert ref.f1max == 1.0 and ref.bytes_per_keyframe == 64 * (4 * DIM + 12 + 4)
    assert row.bytes_per_keyframe == cfg.bytes_per_keyframe(DIM, 64)
    assert row.top1_agree == 1.0 and abs(row.f1max_delta) < 1e-9
    with pytest.raises(ValueError, match="fit_sample"):
        measure_distortion(database, queries, truth, {"pq": CompressionConfig(48, "pq", pq_subquantizers=16)})

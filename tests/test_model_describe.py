"""PinNet inference API: shapes and dtypes, a valid Description, bit-for-bit determinism,
cropping, thread handling, checkpoints and configuration presets."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pinnet.description import Description
from pinnet.model import PinNet, PinNetConfig
from pinnet.model.pinnet import CHECKPOINT_VERSION, crop_scan

CROP = 25.0


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scan(town_scan) -> np.ndarray:
    return town_scan(0, seed=0)


@pytest.fixture(scope="module")
def cfg() -> PinNetConfig:
    return PinNetConfig.preset("tiny").replace(crop_radius=CROP)


@pytest.fixture(scope="module")
def net(cfg) -> PinNet:
    return PinNet.from_config(cfg, seed=0)


def test_forward_returns_every_output_with_consistent_shapes_and_dtypes(net, cfg, scan):
    out = net(torch.from_numpy(crop_scan(scan, CROP)))
    n, m = len(out.keypoints), len(out.dense_points)
    assert n > 20 and m > n
    expect = {
        "keypoints": (n, 3), "descriptors": (n, cfg.descriptor_dim), "scores": (n,), "sigmas": (n,),
        "normals": (n, 3), "covariances": (n, 3, 3), "dense_points": (m, 3), "dense_features": (m, cfg.dense_dim),
        "sparse_points": (n, 3), "sparse_features": (n, cfg.level_dims[-1]),
        "keypoint_features": (n, cfg.keypoint_dim), "keypoint_weights": (n, cfg.keypoint_k),
    }
    for name, shape in expect.items():
        t = getattr(out, name)
        assert tuple(t.shape) == shape, name
        assert t.dtype == torch.float32 and torch.isfinite(t).all(), name
    assert out.keypoint_groups.dtype == torch.int64 and out.keypoint_groups.shape == (n, cfg.keypoint_k)
    torch.testing.assert_close(out.keypoint_weights.sum(1), torch.ones(n))
    assert out.dense_voxel == cfg.dense_voxel and out.sparse_voxel == cfg.sparse_voxel
    for stage in ("pyramid", "backbone", "keypoints", "covariances", "transformer", "total"):
        assert out.timings_ms[stage] >= 0.0


def test_describe_returns_a_valid_description(net, cfg, scan):
    desc = net.describe(scan)
    assert isinstance(desc, Description) and len(desc) > 20
    for a in (desc.keypoints, desc.descriptors, desc.scores, desc.normals, desc.covariances):
        assert a.dtype == np.float32 and a.flags.c_contiguous and np.isfinite(a).all()
    assert desc.descriptors.shape == (len(desc), cfg.descriptor_dim)
    np.testing.assert_allclose(np.linalg.norm(desc.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(desc.normals, axis=1), 1.0, atol=1e-5)
    assert (desc.scores > 0).all()
    np.testing.assert_allclose(desc.covariances, desc.covariances.transpose(0, 2, 1), atol=1e-6)
    assert (np.linalg.eigvalsh(desc.covariances.astype(np.float64)) > 0).all()
    # Keypoints are convex combinations of dense points near the scanned surfaces.
    assert (np.linalg.norm(desc.keypoints, axis=1) < CROP + 1.0).all()
    assert len(desc.top(10)) == 10


def test_describe_is_bit_for_bit_deterministic_and_seeded(net, cfg, scan):
    a, b = net.describe(scan), net.describe(scan)
    c = PinNet.from_config(cfg, seed=0).describe(scan)
    for x in (b, c):
        assert np.array_equal(a.keypoints, x.keypoints) and np.array_equal(a.descriptors, x.descriptors)
        assert np.array_equal(a.scores, x.scores)
    other = PinNet.from_config(cfg, seed=1).describe(scan)
    assert not np.array_equal(a.descriptors, other.descriptors)


def test_a_keypoint_cap_keeps_the_keypoints_a_keyframe_cap_keeps_and_describes_only_them(cfg, scan):
    full = PinNet.from_config(cfg.replace(max_keypoints=None), seed=0).describe(scan)
    k = len(full) // 2
    capped_net = PinNet.from_config(cfg.replace(max_keypoints=k), seed=0)
    capped = capped_net.describe(scan)
    kept = full.top(k)
    assert len(capped) == k
    assert np.array_equal(capped.keypoints, kept.keypoints) and np.array_equal(capped.scores, kept.scores)
    np.testing.assert_allclose(np.linalg.norm(capped.descriptors, axis=1), 1.0, atol=1e-5)
    # The transformer saw only the kept keypoints, so their descriptors change (context).
    assert not np.allclose(capped.descriptors, kept.descriptors, atol=1e-4)
    # A cap above the count changes nothing; training's forward never caps.
    assert np.array_equal(PinNet.from_config(cfg.replace(max_keypoints=len(full)), seed=0).describe(scan).descriptors,
                          full.descriptors)
    assert len(capped_net(torch.from_numpy(crop_scan(scan, CROP)))) == len(full)
    out = capped_net.eval().describe_output(scan)
    for rows in (out.sparse_points, out.sparse_features, out.keypoint_weights, out.keypoint_groups, out.sigmas):
        assert len(rows) == k
    assert cfg.with_env({"PINNET_MAX_KEYPOINTS": "7"}).max_keypoints == 7
    assert cfg.replace(max_keypoints=7).with_env({"PINNET_MAX_KEYPOINTS": "off"}).max_keypoints is None
    with pytest.raises(ValueError, match="max_keypoints"):
        cfg.replace(max_keypoints=0)


def test_describe_reads_n_by_4_scans_and_ignores_points_beyond_the_crop(net, scan):
    base = net.describe(scan[:, :3])
    far = np.array([[CROP + 5.0, 0.0, 0.0, 0.2], [0.0, -CROP - 9.0, 1.0, 0.5], [np.nan, 0.0, 0.0, 0.0]], np.float32)
    with_far = net.describe(np.concatenate([scan, far]))
    assert np.array_equal(base.keypoints, with_far.keypoints)
    assert np.array_equal(base.descriptors, with_far.descriptors)
    with pytest.raises(ValueError):
        net.describe(np.zeros((10, 2), np.float32))
    with pytest.raises(ValueError, match="no points"):
        net.describe(far[:2])


def test_describe_uses_the_configured_threads_and_restores_them(cfg, scan, monkeypatch):
    before = torch.get_num_threads()
    net = PinNet.from_config(cfg.replace(num_threads=1))
    assert net.threads() == 1
    monkeypatch.setenv("PINNET_THREADS", "2")
    assert net.threads() == 2
    seen = []
    monkeypatch.setattr(torch, "set_num_threads", lambda k: seen.append(k))
    net.describe(scan[:2000])  # small: 2-thread regions are slow on a loaded 2-core machine
    assert seen == ([] if before == 2 else [2, before])


def test_a_call_with_threads_uses_them_and_restores_the_configured_ones(cfg, scan, monkeypatch):
    before = torch.get_num_threads()
    net = PinNet.from_config(cfg.replace(num_threads=before + 1))
    seen = []
    monkeypatch.setattr(torch, "set_num_threads", lambda k: seen.append(k))
    net.describe(scan[:2000], threads=before + 2)
    assert seen == [before + 2, before]


def test_scans_described_side_by_side_in_threads_match_one_at_a_time(cfg, town_scan):
    from pinnet.batch.ahead import ahead

    scans = [town_scan(k, seed=k)[:6000] for k in range(6)]
    # A fresh eval-mode network (PinNet.load gives one): its embedding-grid cache is built concurrently.
    net = PinNet.from_config(cfg, seed=0).eval()
    together = [f.result() for _, f in ahead(scans, lambda s: net.describe(s, threads=1), workers=3)]
    for s, t in zip(scans, together):
        alone = net.describe(s, threads=1)
        assert np.array_equal(alone.keypoints, t.keypoints) and np.array_equal(alone.descriptors, t.descriptors)


def test_describe_leaves_a_training_network_in_training_mode(cfg, scan):
    net = PinNet.from_config(cfg).train()
    net.describe(scan)
    assert net.training


def test_load_without_weights_raises_a_helpful_file_not_found(tmp_path, monkeypatch):
    monkeypatch.delenv("PINNET_WEIGHTS", raising=False)
    import pinnet.model.pinnet as module

    monkeypatch.setattr(module, "DEFAULT_WEIGHTS", tmp_path / "missing" / "pinnet-cpu.pt")
    with pytest.raises(FileNotFoundError, match="train one"):
        PinNet.load()
    with pytest.raises(FileNotFoundError, match="from_config"):
        PinNet.load(tmp_path / "nope.pt")


def test_checkpoint_round_trip_reproduces_the_network(net, cfg, scan, tmp_path, monkeypatch):
    for var in ("PINNET_THREADS", "PINNET_CROP", "PINNET_FIRST_VOXEL", "PINNET_SCENE_SCALE", "PINNET_MAX_KEYPOINTS"):
        monkeypatch.delenv(var, raising=False)
    path = net.save(tmp_path / "w" / "pinnet-test.pt", note="test")
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["version"] == CHECKPOINT_VERSION and ckpt["config"]["first_voxel"] == cfg.first_voxel
    assert ckpt["meta"] == {"note": "test"}
    loaded = PinNet.load(path)
    assert loaded.cfg == cfg and not loaded.training
    a, b = net.describe(scan), loaded.describe(scan)
    assert np.array_equal(a.descriptors, b.descriptors) and np.array_equal(a.keypoints, b.keypoints)
    monkeypatch.setenv("PINNET_WEIGHTS", str(path))
    assert PinNet.load().cfg == cfg
    # A stored config may be replaced by a compatible one, not by another architecture.
    assert PinNet.load(path, config=cfg.replace(crop_radius=10.0)).cfg.crop_radius == 10.0
    with pytest.raises(ValueError, match="do not fit"):
        PinNet.load(path, config=cfg.replace(dense_dim=2 * cfg.dense_dim))
    ckpt["version"] = CHECKPOINT_VERSION + 1
    torch.save(ckpt, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="version"):
        PinNet.load(tmp_path / "future.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a PinNet checkpoint"):
        PinNet.load(tmp_path / "junk.pt")


def test_presets_carry_the_paper_and_cpu_sizes_and_env_overrides():
    assert PinNetConfig() == PinNetConfig.preset("cpu")
    paper = PinNetConfig.preset("paper")
    assert (paper.first_voxel, paper.keypoint_k, paper.descriptor_dim, paper.num_layers) == (0.3, 64, 256, 3)
    assert paper.level_dims == (128, 256, 512, 1024) and paper.model_dim == 256
    assert paper.beta_mahalanobis == pytest.approx(1 / 4.8) and paper.beta_normal == pytest.approx(1 / 15)
    cpu = PinNetConfig.preset("cpu")
    assert cpu.first_voxel == 0.6 and cpu.dense_voxel == 1.2 and cpu.sparse_voxel == 4.8
    env = cpu.with_env({"PINNET_THREADS": "3", "PINNET_CROP": "none", "PINNET_FIRST_VOXEL": "0.5"})
    assert (env.num_threads, env.crop_radius, env.first_voxel) == (3, None, 0.5)
    assert cpu.with_env({}) is cpu
    assert PinNetConfig.from_dict(paper.to_dict()) == paper
    with pytest.raises(ValueError, match="unknown"):
        PinNetConfig.from_dict({"no_such_field": 1})
    with pytest.raises(ValueError):
        PinNetConfig(level_dims=(32, 64))
    with pytest.raises(ValueError):
        PinNetConfig.preset("gpu")

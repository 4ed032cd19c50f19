"""Scene-scale normalisation in ``describe``: small scenes are magnified before the network and
mapped back to metres after it; scenes of training size are untouched; the extent does not
depend on where the cloud sits; driver "no return" points never reach the network."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.model import PinNet, PinNetConfig
from pinnet.model.pinnet import crop_scan
from pinnet.model.scene_scale import scene_extent, scene_scale_for

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scan(town_scan) -> np.ndarray:
    return crop_scan(town_scan(0, seed=0), 60.0)


@pytest.fixture(scope="module")
def tiny() -> PinNetConfig:
    return PinNetConfig.preset("tiny")


def _yaw(points: np.ndarray, yaw: float, shift: tuple[float, float, float]) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)
    return points @ R.T + np.asarray(shift, np.float32)


def test_scene_extent_follows_the_scene_not_its_position(scan):
    e = scene_extent(scan, 0.6)
    assert 5.0 < e < 60.0
    # a moved and turned copy: the same scene, so (up to how walls cross the grid) the same extent
    assert scene_extent(_yaw(scan, 1.1, (37.0, -12.0, 3.0)), 0.6) == pytest.approx(e, rel=0.1)
    # a scene half the size has about half the extent (a coarser grid relative to the scene
    # merges more of the sparse far returns, hence a little more than half)
    assert 0.45 * e < scene_extent(scan * 0.5, 0.6) < 0.65 * e
    assert scene_extent(np.zeros((0, 3), np.float32), 0.6) == 0.0


def test_scale_is_one_for_training_sized_scenes_and_bounded_for_tiny_ones(scan):
    e = scene_extent(scan, 0.6)
    assert scene_scale_for(scan, 0.6, reference_extent=e / 2, min_scale=0.25) == 1.0
    assert scene_scale_for(scan, 0.6, reference_extent=2 * e, min_scale=0.25) == pytest.approx(0.5)
    assert scene_scale_for(scan * 0.01, 0.6, reference_extent=e, min_scale=0.25) == 0.25


def test_a_magnified_small_scene_describes_like_the_full_size_one_in_metres(tiny, scan):
    """Halving a scene and telling describe to magnify it by 2 gives the full-size scene's
    descriptors bit for bit, with keypoints and covariances mapped back to the small scene."""
    weights = PinNet.from_config(tiny, seed=0).state_dict()
    full = PinNet(tiny.replace(scene_scale="off")).eval()
    half = PinNet(tiny.replace(scene_scale=0.5)).eval()
    full.load_state_dict(weights)
    half.load_state_dict(weights)
    a, b = full.describe(scan), half.describe(scan * np.float32(0.5))
    assert np.array_equal(a.descriptors, b.descriptors) and np.array_equal(a.scores, b.scores)
    np.testing.assert_allclose(b.keypoints, 0.5 * a.keypoints, atol=1e-5)
    np.testing.assert_allclose(b.covariances, 0.25 * a.covariances, atol=1e-6)
    np.testing.assert_allclose(b.normals, a.normals, atol=1e-6)
    assert half.describe_output(scan * np.float32(0.5)).scene_scale == 0.5


def test_auto_leaves_outdoor_scans_alone_and_magnifies_small_scenes(scan):
    net = PinNet.from_config(PinNetConfig.preset("cpu"))        # the shipped setting: auto
    assert net.cfg.scene_scale == "auto"
    assert net.scene_scale(scan) == 1.0
    small = net.scene_scale(scan * np.float32(0.4))
    expected = scene_extent(scan * 0.4, net.cfg.first_voxel) / net.cfg.scene_extent
    assert small == pytest.approx(expected) and small < 1.0
    assert PinNet(net.cfg.replace(scene_scale="off")).scene_scale(scan * np.float32(0.4)) == 1.0


def test_auto_describes_a_small_scene_at_the_scale_it_measures(tiny, scan):
    """describe with "auto" is describe with the fixed factor it measured, and a scene far
    larger than the reference is described exactly as without normalisation."""
    weights = PinNet.from_config(tiny, seed=0).state_dict()

    def net(**changes):
        n = PinNet(tiny.replace(**changes)).eval()
        n.load_state_dict(weights)
        return n

    measured = scene_extent(crop_scan(scan, tiny.scene_extent_crop), tiny.first_voxel)
    auto = net(scene_scale="auto", scene_extent=1.6 * measured)
    s = auto.describe_output(scan).scene_scale
    assert s == pytest.approx(1 / 1.6)                 # measured, not clamped at min_scene_scale
    a, b = auto.describe(scan), net(scene_scale=s).describe(scan)
    assert np.array_equal(a.descriptors, b.descriptors) and np.array_equal(a.keypoints, b.keypoints)
    big = net(scene_scale="auto", scene_extent=0.5 * scene_extent(scan, tiny.first_voxel)).describe(scan)
    off = net(scene_scale="off").describe(scan)
    assert np.array_equal(big.descriptors, off.descriptors) and np.array_equal(big.keypoints, off.keypoints)


def test_describe_drops_points_at_the_origin_that_drivers_write_for_no_return(tiny, scan):
    net = PinNet.from_config(tiny.replace(scene_scale="off"), seed=0)
    zeros = np.zeros((5000, 3), np.float32)
    a, b = net.describe(scan), net.describe(np.concatenate([zeros, scan]))
    assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors, b.descriptors)
    assert len(crop_scan(zeros, None)) == 0


def test_scene_scale_settings_are_checked_and_read_from_the_environment(tiny, tmp_path, monkeypatch):
    for bad in ("sometimes", 0.0, -1.0):
        with pytest.raises(ValueError, match="scene_scale"):
            tiny.replace(scene_scale=bad)
    with pytest.raises(ValueError, match="min_scene_scale"):
        tiny.replace(min_scene_scale=0.0)
    assert tiny.with_env({"PINNET_SCENE_SCALE": "off"}).scene_scale == "off"
    assert tiny.with_env({"PINNET_SCENE_SCALE": "0.5"}).scene_scale == 0.5
    for bad in ("big", "0"):
        with pytest.raises(ValueError, match="PINNET_SCENE_SCALE"):
            tiny.with_env({"PINNET_SCENE_SCALE": bad})
    path = PinNet.from_config(tiny).save(tmp_path / "tiny.pt")
    monkeypatch.setenv("PINNET_SCENE_SCALE", "off")
    assert PinNet.load(path).cfg.scene_scale == "off"             # load applies the overrides
    assert PinNet.load(path, config=tiny).cfg.scene_scale == "auto"  # an explicit config wins

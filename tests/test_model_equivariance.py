"""Keypoints are geometry-dependent: they move with the scan. A translation by a multiple of
the coarsest voxel keeps every voxel grid aligned, so the whole network must be exactly
equivariant (descriptors invariant); a general rigid motion re-voxelises the scan, and the
keypoints must still land within about one dense voxel of the moved ones. Random weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from pinnet.model import PinNet, PinNetConfig
from pinnet.model.pinnet import crop_scan

CROP = 25.0


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def points(town_scan) -> torch.Tensor:
    scan = town_scan(10, seed=3)
    return torch.from_numpy(crop_scan(scan, CROP))


@pytest.fixture(scope="module")
def net() -> PinNet:
    return PinNet.from_config(PinNetConfig.preset("tiny"), seed=0).eval()


def _rigid(yaw_deg: float, t: tuple[float, float, float]) -> torch.Tensor:
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = torch.tensor(t)
    return T


def _move(T: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    return p @ T[:3, :3].T + T[:3, 3]


def _matched_fraction(a: np.ndarray, b: np.ndarray, radius: float) -> float:
    d, _ = cKDTree(b).query(a)
    return float((d < radius).mean())


def test_a_grid_aligned_translation_moves_keypoints_exactly_and_keeps_descriptors(net, points):
    v = net.cfg.sparse_voxel  # a multiple of every level's voxel
    t = (2 * v, -v, v)
    with torch.no_grad():
        a = net(points)
        b = net(points + torch.tensor(t), viewpoint=t)  # the sensor moved with the scan
    assert len(a) == len(b)
    torch.testing.assert_close(b.keypoints, a.keypoints + torch.tensor(t), atol=2e-4, rtol=0)
    torch.testing.assert_close(b.descriptors, a.descriptors, atol=2e-4, rtol=0)
    torch.testing.assert_close(b.normals, a.normals, atol=1e-4, rtol=0)


@pytest.mark.parametrize("yaw, t", [(30.0, (3.1, -2.4, 0.3)), (-115.0, (0.37, 0.81, 0.0))])
def test_a_rigidly_moved_scan_gives_keypoints_within_about_one_dense_voxel(net, points, yaw, t):
    T = _rigid(yaw, t)
    with torch.no_grad():
        a = net(points)
        b = net(_move(T, points))
    moved = _move(T, a.keypoints).numpy()
    voxel = net.cfg.dense_voxel  # the resolution of the dense points keypoints are made of
    frac_kp = _matched_fraction(moved, b.keypoints.numpy(), voxel)
    frac_voxel = _matched_fraction(_move(T, a.sparse_points).numpy(), b.sparse_points.numpy(), voxel)
    # Measured (tiny preset, random weights): 0.55-0.70 for keypoints against 0.49-0.56 for
    # the raw voxel points P-hat, whose grid does not rotate with the scan.
    assert frac_kp >= 0.45, (frac_kp, frac_voxel)
    assert frac_kp >= frac_voxel - 0.05, (frac_kp, frac_voxel)
    d, _ = cKDTree(b.keypoints.numpy()).query(moved)
    assert np.median(d) < voxel
    assert abs(len(a) - len(b)) <= 0.25 * len(a)

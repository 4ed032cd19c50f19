"""The FPFH describer's Description, and the open3d FPFH + RANSAC + ICP peer baseline."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.datasets import load_scan
from pinnet.describers import FPFHConfig, FPFHDescriber, fpfh_ransac_icp
from pinnet.description import Description
from pinnet.evaluation import registration_errors
from pinnet.registration import match_descriptors, se3_exp


@pytest.fixture(scope="module")
def real_pair(small_gicp_pair_dir):
    d = small_gicp_pair_dir
    return load_scan(d / "source.ply"), load_scan(d / "target.ply"), np.loadtxt(d / "T_target_source.txt")


@pytest.fixture(scope="module")
def description(real_pair):
    return FPFHDescriber().describe(real_pair[0])


def test_describe_returns_a_consistent_normalised_description(description):
    d = description
    assert isinstance(d, Description)
    assert len(d) == FPFHConfig().max_keypoints
    assert d.keypoints.dtype == d.descriptors.dtype == d.scores.dtype == np.float32
    assert d.descriptors.shape == (len(d), 33)
    np.testing.assert_allclose(np.linalg.norm(d.descriptors, axis=1), 1.0, atol=1e-5)
    assert np.all(np.isfinite(d.scores)) and np.all((d.scores >= 0) & (d.scores <= 1 / 3 + 1e-6))
    np.testing.assert_allclose(np.linalg.norm(d.normals, axis=1), 1.0, atol=1e-4)
    assert d.covariances.shape == (len(d), 3, 3)
    # normals face the sensor at the origin
    assert np.all(np.einsum("ij,ij->i", d.normals, d.keypoints) <= 1e-4)


def test_keypoints_are_the_most_curved_voxels(real_pair):
    full = FPFHDescriber(FPFHConfig(max_keypoints=None)).describe(real_pair[0])
    top = FPFHDescriber(FPFHConfig(max_keypoints=300)).describe(real_pair[0])
    assert len(full) > 1000 and len(top) == 300
    assert top.scores.min() >= np.sort(full.scores)[-300] - 1e-7


def test_describe_is_deterministic(real_pair, description):
    again = FPFHDescriber().describe(real_pair[0])
    np.testing.assert_array_equal(again.keypoints, description.keypoints)
    np.testing.assert_array_equal(again.descriptors, description.descriptors)


def test_descriptors_are_rotation_invariant(real_pair, description):
    """A rotated, shifted copy of the scan: mutual matches land on the same physical points."""
    A = se3_exp([0.0, 0.0, np.radians(137.0), 3.0, -2.0, 0.1])
    moved = real_pair[0].copy()
    moved[:, :3] = real_pair[0][:, :3] @ A[:3, :3].T + A[:3, 3]
    d2 = FPFHDescriber(FPFHConfig(max_keypoints=None)).describe(moved)
    m = match_descriptors(description.descriptors, d2.descriptors, 256, "mutual")
    p = description.keypoints[m.source_idx] @ A[:3, :3].T + A[:3, 3]
    err = np.linalg.norm(p - d2.keypoints[m.target_idx], axis=1)
    assert np.mean(err < 1.0) > 0.5


def test_tiny_or_empty_scans_give_an_empty_description():
    for pts in (np.zeros((0, 4), np.float32), np.random.default_rng(0).normal(size=(5, 3))):
        d = FPFHDescriber().describe(pts)
        assert len(d) == 0 and d.descriptors.shape == (0, 33)


def test_points_at_the_origin_are_no_returns_and_change_nothing(real_pair, description):
    scan = real_pair[0]
    assert (np.linalg.norm(scan[:, :3], axis=1) == 0).sum() > 1000    # the real driver writes them
    cleaned = FPFHDescriber().describe(scan[np.any(scan[:, :3] != 0, axis=1)])
    assert np.array_equal(cleaned.keypoints, description.keypoints)
    assert np.array_equal(cleaned.descriptors, description.descriptors)


def test_range_crop_drops_far_points(real_pair):
    d = FPFHDescriber(FPFHConfig(max_range=15.0, max_keypoints=None)).describe(real_pair[0])
    assert np.linalg.norm(d.keypoints, axis=1).max() <= 15.0 + 1e-3


def test_fpfh_ransac_icp_baseline_registers_the_real_pair_from_a_large_yaw(real_pair):
    src, tgt, T_ref = real_pair
    A = se3_exp([0.0, 0.0, np.radians(-100.0), 2.0, 1.0, 0.0])
    moved = src.copy()
    moved[:, :3] = src[:, :3] @ A[:3, :3].T + A[:3, 3]
    r = fpfh_ransac_icp(moved, tgt)
    re, te = registration_errors(r.T, T_ref @ np.linalg.inv(A))
    assert te[0] < 0.10 and re[0] < 1.0, (re, te)
    assert 0 < r.icp_fitness <= 1

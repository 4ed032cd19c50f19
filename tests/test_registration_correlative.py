"""The correlative bird's-eye-view search registers a pair from its clouds alone, whatever
the yaw between them; its own overlap never verifies it (it is what the search maximises)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import random_yaw_offset
from pinnet.evaluation import registration_errors
from pinnet.registration import VerificationConfig, prepare_cloud, verify
from pinnet.registration.correlative import CorrelativeConfig, _separated_peaks, correlative_register


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_real_pair_turned_by_any_yaw_is_registered_without_correspondences(fpfh_real_pair, seed):
    src, _, tgt_cloud, T_ref, _ = fpfh_real_pair
    A = random_yaw_offset(np.random.default_rng(seed))
    moved = src.copy()
    moved[:, :3] = src[:, :3] @ A[:3, :3].T + A[:3, 3]
    cloud = prepare_cloud(moved)
    cloud.origin = A[:3, 3]   # the sensor moved with the scan
    r = correlative_register(cloud, tgt_cloud)
    re, te = registration_errors(r.T, T_ref @ np.linalg.inv(A))
    assert te[0] < 0.10 and re[0] < 1.0, (re, te)
    assert r.num_correspondences == 0 and r.num_correspondence_inliers == 0 and np.isnan(r.descriptor_distance)
    assert r.inlier_ratio > 0.7 and verify(r, VerificationConfig.for_describer("correlative")).gicp_error_ok


def test_peaks_closer_in_yaw_than_the_separation_count_once_across_the_full_turn():
    deg = np.radians
    peaks = [(10.0, deg(0.0), 0, 0), (9.0, deg(355.0), 0, 0), (8.0, deg(30.0), 0, 0), (7.0, deg(40.0), 0, 0),
             (6.0, deg(180.0), 0, 0)]
    got = _separated_peaks(peaks, 3, deg(CorrelativeConfig().separation))
    assert [p[0] for p in got] == [10.0, 8.0, 6.0]

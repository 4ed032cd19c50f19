"""The whole pipeline on the real 32-beam small_gicp pair, source rotated by a random yaw
(0-360 deg) and shifted up to 5 m: FPFH -> SVD (+ consistency clique) -> GICP lands within
0.10 m / 1 deg of the reference. A few trials here; the 100-trial check is in
bench/registration_speed.py."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import random_yaw_offset as random_offset
from pinnet.evaluation import registration_errors
from pinnet.registration import VerificationConfig, prepare_cloud, register, verify


@pytest.fixture(scope="module")
def pair(fpfh_real_pair):
    return fpfh_real_pair


@pytest.mark.parametrize("trial", range(4))
def test_real_pair_with_random_yaw_and_shift_registers_within_10cm_1deg(pair, trial):
    src, tgt_desc, tgt_cloud, T_ref, describer = pair
    A = random_offset(np.random.default_rng(100 + trial))
    moved = src.copy()
    moved[:, :3] = src[:, :3] @ A[:3, :3].T + A[:3, 3]
    cloud = prepare_cloud(moved)
    cloud.origin = A[:3, 3]   # the sensor moved with the scan (free space is traced from it)
    r = register(describer.describe(moved), tgt_desc, cloud, tgt_cloud)
    re, te = registration_errors(r.T, T_ref @ np.linalg.inv(A))
    assert te[0] < 0.10 and re[0] < 1.0, (np.degrees(np.arctan2(A[1, 0], A[0, 0])), re, te)
    v = verify(r, VerificationConfig.for_describer("fpfh"))   # the tuned thresholds, free-space rule included
    assert v.accepted and v.free_space_ok, (r.free_space, v)


def test_a_second_robust_step_keeps_whichever_refined_pose_overlaps_more(pair):
    from dataclasses import replace

    from pinnet.registration import RegistrationConfig
    from pinnet.registration.robust import RobustConfig

    src, tgt_desc, tgt_cloud, T_ref, describer = pair
    A = random_offset(np.random.default_rng(7))
    moved = src.copy()
    moved[:, :3] = src[:, :3] @ A[:3, :3].T + A[:3, 3]
    desc, cloud = describer.describe(moved), prepare_cloud(moved)
    cloud.origin = A[:3, 3]
    T_true = T_ref @ np.linalg.inv(A)
    # a first robust step that cannot work (a 0.1 mm consistency bound), the default as second
    plain = RegistrationConfig(robust=RobustConfig(inlier_threshold=1e-4), upright=None)
    first = register(desc, tgt_desc, cloud, tgt_cloud, plain)
    assert registration_errors(first.T, T_true)[1][0] > 1.0
    both = register(desc, tgt_desc, cloud, tgt_cloud, replace(plain, second_robust=RobustConfig()))
    re, te = registration_errors(both.T, T_true)
    assert te[0] < 0.10 and re[0] < 1.0 and both.inlier_ratio > first.inlier_ratio
    # and the kept result is the second one's, not a mixture
    second = register(desc, tgt_desc, cloud, tgt_cloud, RegistrationConfig())
    np.testing.assert_allclose(both.T, second.T, atol=1e-9)
    # the mirror case: a broken second step leaves the working first one's result
    kept = register(desc, tgt_desc, cloud, tgt_cloud, RegistrationConfig(second_robust=plain.robust))
    np.testing.assert_allclose(kept.T, second.T, atol=1e-9)
    assert kept.num_correspondence_inliers == second.num_correspondence_inliers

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


def test_a_challenge_leaves_the_challenged_pose_out_of_the_search_and_nothing_else(fpfh_real_pair, monkeypatch):
    import pinnet.registration.correlative as correlative

    src, _, tgt_cloud, T_ref, _ = fpfh_real_pair
    cloud = prepare_cloud(src)
    starts = []   # the coarse poses GICP refines
    refine = correlative.refine
    monkeypatch.setattr(correlative, "refine", lambda coarse, *a: starts.append(coarse.T) or refine(coarse, *a))
    right = correlative_register(cloud, tgt_cloud)
    assert registration_errors(right.T, T_ref)[1][0] < 0.10 and len(starts) == CorrelativeConfig().hypotheses
    full = list(starts)
    # one start lies within 1 m and 5 deg of the search's answer (level starts: the plane and the yaw)
    near = [registration_errors(T, right.T) for T in full]
    others = [T for T, (re, te) in zip(full, near) if not (te[0] < 1.0 and re[0] < 5.0)]
    assert len(others) == len(full) - 1
    # the peak at the challenged pose is not refined; the others are, the same ones in the same order
    starts.clear()
    correlative_register(cloud, tgt_cloud, other_than=right.T)
    assert len(starts) == len(others) and all(np.array_equal(a, b) for a, b in zip(starts, others))
    # a pose no peak is near leaves out nothing: the search's own result, bit for bit
    far = right.T.copy()
    far[:2, 3] += 40.0
    assert np.array_equal(correlative_register(cloud, tgt_cloud, other_than=far).T, right.T)
    # one peak only, and it is at the challenged pose: it is refined all the same
    one = correlative_register(cloud, tgt_cloud, search=CorrelativeConfig(hypotheses=1), other_than=right.T)
    assert np.array_equal(one.T, right.T)


def test_the_search_gives_the_same_pose_on_one_thread_as_on_two(fpfh_real_pair):
    src, _, tgt_cloud, _, _ = fpfh_real_pair
    A = random_yaw_offset(np.random.default_rng(5))
    moved = src.copy()
    moved[:, :3] = src[:, :3] @ A[:3, :3].T + A[:3, 3]
    cloud = prepare_cloud(moved)
    cloud.origin = A[:3, 3]
    one, two = (correlative_register(cloud, tgt_cloud, search=CorrelativeConfig(workers=w)) for w in (1, 2))
    assert np.array_equal(one.T, two.T)

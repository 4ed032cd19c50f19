"""The upright (yaw + translation) hypothesis: it recovers a ground robot's relative pose from
correspondences with very few right ones, and ``register`` uses it exactly when the
consistency clique could not pin the pair down."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import random_yaw_offset
from pinnet.description import Description
from pinnet.evaluation import registration_errors
from pinnet.registration import (
    DEFAULT_CALIBRATION,
    RegistrationConfig,
    UprightConfig,
    match_descriptors,
    prepare_cloud,
    register,
    se3_exp,
)
from pinnet.registration import pipeline
from pinnet.registration.upright import nearest_descriptor_pairs, upright_coarse, upright_ransac


def _yaw_shift(yaw_deg: float, t) -> np.ndarray:
    return se3_exp(np.r_[0.0, 0.0, np.radians(yaw_deg), t])


def test_upright_ransac_recovers_yaw_and_shift_from_five_percent_right_matches():
    rng = np.random.default_rng(0)
    P = rng.uniform([-30, -30, -2], [30, 30, 4], (600, 3))
    T = _yaw_shift(155.0, [12.0, -7.0, 0.3])
    Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.05, P.shape)
    bad = rng.random(len(P)) > 0.05
    Q[bad] = rng.uniform([-40, -40, -2], [40, 40, 4], (int(bad.sum()), 3))
    est, count = upright_ransac(P, Q, UprightConfig())
    re, te = registration_errors(est, T)
    assert re[0] < 1.0 and te[0] < 0.3, (re, te)
    assert count >= 0.9 * (~bad).sum()


def test_upright_ransac_without_two_usable_correspondences_returns_the_identity():
    est, count = upright_ransac(np.zeros((1, 3)), np.ones((1, 3)))
    assert count == 0 and np.array_equal(est, np.eye(4))
    # coincident points never give a segment long enough for a yaw, and the draws are bounded
    est, count = upright_ransac(np.zeros((50, 3)), np.zeros((50, 3)), UprightConfig(hypotheses=10, batch=5))
    assert count == 0 and np.array_equal(est, np.eye(4))


def test_nearest_descriptor_pairs_are_each_rows_k_nearest():
    rng = np.random.default_rng(1)
    F, G = rng.normal(size=(40, 8)), rng.normal(size=(30, 8))
    i, j = nearest_descriptor_pairs(F, G, 3)
    D = np.linalg.norm(F[:, None] - G[None], axis=2)
    expected = np.sort(np.argsort(D, axis=1)[:, :3], axis=1)
    assert np.array_equal(i, np.repeat(np.arange(40), 3))
    assert np.array_equal(np.sort(j.reshape(40, 3), axis=1), expected)
    i, j = nearest_descriptor_pairs(F, G[:2], 3)            # fewer rows than k: all of them
    assert len(i) == 80 and set(j) == {0, 1}
    i, j = nearest_descriptor_pairs(F[:0], G, 3)
    assert len(i) == len(j) == 0


def test_no_hypothesis_is_offered_without_three_supporting_correspondences():
    empty = Description(np.zeros((0, 3), np.float32), np.zeros((0, 8), np.float32), np.zeros(0, np.float32))
    one = Description(np.ones((1, 3), np.float32), np.ones((1, 8), np.float32), np.ones(1, np.float32))
    for a, b in ((empty, one), (one, one)):
        m = match_descriptors(a.descriptors, b.descriptors, 256, "mutual")
        assert upright_coarse(a, b, m, UprightConfig(), DEFAULT_CALIBRATION) is None


@pytest.fixture(scope="module")
def decoyed_pair(fpfh_real_pair):
    """The real pair, source turned and shifted, with the target's description given one decoy
    per source keypoint: the source's own descriptor at a random place in the target's scene.
    Every mutual match then lands on a decoy, so the clique has nothing consistent to grow
    from; each keypoint's second-nearest target descriptor is its nearest real one."""
    src, tgt_desc, tgt_cloud, T_ref, describer = fpfh_real_pair
    A = random_yaw_offset(np.random.default_rng(11))
    moved = src.copy()
    moved[:, :3] = src[:, :3] @ A[:3, :3].T + A[:3, 3]
    desc = describer.describe(moved)
    rng = np.random.default_rng(12)
    lo, hi = tgt_desc.keypoints.min(0), tgt_desc.keypoints.max(0)
    decoys = rng.uniform(lo, hi, (len(desc), 3)).astype(np.float32)
    target = Description(np.concatenate([tgt_desc.keypoints, decoys]),
                         np.concatenate([tgt_desc.descriptors, desc.descriptors]),
                         np.concatenate([tgt_desc.scores, desc.scores]))
    cloud = prepare_cloud(moved)
    cloud.origin = A[:3, 3]   # the sensor moved with the scan
    return desc, cloud, target, tgt_cloud, T_ref @ np.linalg.inv(A)


def test_a_pair_whose_mutual_matches_are_all_decoys_is_registered_through_the_upright_hypothesis(decoyed_pair):
    desc, cloud, target, tgt_cloud, T_true = decoyed_pair
    without = register(desc, target, cloud, tgt_cloud, RegistrationConfig(upright=None))
    assert without.num_correspondence_inliers < UprightConfig().below
    assert registration_errors(without.T, T_true)[1][0] > 1.0          # the clique alone fails
    with_it = register(desc, target, cloud, tgt_cloud, RegistrationConfig())
    re, te = registration_errors(with_it.T, T_true)
    assert te[0] < 0.10 and re[0] < 1.0, (re, te)
    assert with_it.inlier_ratio > without.inlier_ratio
    # its consistent correspondences are the mutual matches (the clique's input) its coarse
    # pose puts within the inlier threshold, so verification's count means the same either way
    m = match_descriptors(desc.descriptors, target.descriptors, RegistrationConfig().s, "mutual")
    P, Q = desc.keypoints[m.source_idx], target.keypoints[m.target_idx]
    T = with_it.T_coarse
    near = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1) < UprightConfig().inlier_threshold
    assert with_it.num_correspondence_inliers == int(near.sum())
    assert with_it.coarse_ok == (near.sum() >= 3)


@pytest.mark.parametrize("below, runs", [(UprightConfig().below, 0), (10**6, 1)])
def test_the_upright_step_runs_only_when_the_clique_kept_fewer_than_below_matches(fpfh_real_pair, monkeypatch,
                                                                                   below, runs):
    src, tgt_desc, tgt_cloud, T_ref, describer = fpfh_real_pair
    desc, cloud = describer.describe(src), prepare_cloud(src)
    plain = register(desc, tgt_desc, cloud, tgt_cloud, RegistrationConfig(upright=None))
    assert plain.num_correspondence_inliers >= UprightConfig().below       # a pair the clique pins down
    calls = []

    def counted(*args, **kwargs):
        calls.append(1)
        return upright_coarse(*args, **kwargs)

    monkeypatch.setattr(pipeline, "upright_coarse", counted)
    got = register(desc, tgt_desc, cloud, tgt_cloud, RegistrationConfig(upright=UprightConfig(below=below)))
    assert len(calls) == runs
    re, te = registration_errors(got.T, T_ref)
    assert te[0] < 0.10 and re[0] < 1.0       # run or not, the pair stays registered


def test_the_upright_step_is_on_by_default_but_not_in_the_papers_pipeline_nor_the_loop_engine():
    from pinnet.batch.engine import EngineConfig

    assert RegistrationConfig().upright == UprightConfig()
    assert RegistrationConfig.paper().upright is None
    assert EngineConfig().registration.upright is None

"""Registration from a pose prior (pinnet.registration.prior): what loop tracking follows a
revisit with when descriptors no longer match. Real small-gicp on simulated VLP-16 scans."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.datasets import load_scan
from pinnet.evaluation import registration_errors
from pinnet.registration import VerificationConfig, prepare_cloud
from pinnet.registration.prior import PriorCheck, refine_from_prior, step_between, verify_from_prior


@pytest.fixture(scope="module")
def clouds(followed_revisit):
    return {k: prepare_cloud(load_scan(followed_revisit.seq / "velodyne" / f"{k:06d}.bin")) for k in (1, 3, 10, 11, 8, 2)}


def _gt(followed_revisit, target, source):
    P = followed_revisit.poses
    return np.linalg.inv(P[target]) @ P[source]


def test_step_between_nearby_scans_recovers_their_motion_and_refuses_far_ones(followed_revisit, clouds):
    T = step_between(clouds[11], clouds[10])                # ~1.2 m
    assert T is not None
    re, te = registration_errors(T, _gt(followed_revisit, 10, 11))
    assert re[0] < 0.5 and te[0] < 0.1, (re, te)
    # ~17 m apart: GICP from the identity converges to a wrong step that leaves little overlap
    assert np.linalg.norm(_gt(followed_revisit, 1, 3)[:3, 3]) > 10
    assert step_between(clouds[3], clouds[1]) is None


def test_a_prior_near_the_truth_is_refined_and_accepted(followed_revisit, clouds):
    truth = _gt(followed_revisit, 2, 10)
    prior = truth.copy()
    prior[:3, 3] += [0.4, -0.3, 0.0]                    # one step's odometry error
    result = refine_from_prior(clouds[10], clouds[2], prior)
    re, te = registration_errors(result.T, truth)
    assert re[0] < 0.5 and te[0] < 0.1, (re, te)
    fpfh = VerificationConfig()
    assert verify_from_prior(result, fpfh).accepted
    # the same result, when GICP may move only 5 cm from the prior: rejected as sliding away
    tight = verify_from_prior(result, fpfh, PriorCheck(max_shift=0.05))
    assert not tight.accepted and tight.inlier_ratio_ok and not tight.gicp_error_ok


def test_a_prior_onto_another_place_is_rejected(followed_revisit, clouds):
    """Frame 8 is tens of metres along the drive from query 10: GICP from a prior claiming
    they overlap leaves too little of the query's structure on it."""
    assert np.linalg.norm(_gt(followed_revisit, 8, 10)[:3, 3]) > 20
    verdict = verify_from_prior(refine_from_prior(clouds[10], clouds[8], np.eye(4)), VerificationConfig())
    assert not verdict.accepted and not verdict.inlier_ratio_ok

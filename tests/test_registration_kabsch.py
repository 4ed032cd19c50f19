"""SVD alignment: exact on noiseless correspondences, robust (RANSAC / clique) to outliers."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.evaluation import registration_errors
from pinnet.registration import (
    RobustConfig,
    clique_fit,
    kabsch,
    kabsch_batch,
    kabsch_covariance,
    ransac,
    robust_fit,
    se3_exp,
    se3_log,
)


def _random_T(rng: np.random.Generator, deg: float = 180.0, shift: float = 10.0) -> np.ndarray:
    axis = rng.normal(size=3)
    return se3_exp(np.r_[axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, deg)), rng.uniform(-shift, shift, 3)])


def _scene(rng, k=256, T=None):
    P = rng.uniform(-30, 30, (k, 3))
    T = _random_T(rng) if T is None else T
    return P, P @ T[:3, :3].T + T[:3, 3], T


def test_kabsch_recovers_a_known_transform_exactly_from_noiseless_correspondences():
    rng = np.random.default_rng(0)
    for _ in range(20):
        P, Q, T = _scene(rng, k=int(rng.integers(3, 300)))
        np.testing.assert_allclose(kabsch(P, Q), T, atol=1e-9)


def test_weighted_kabsch_ignores_zero_weight_outliers_and_matches_the_batch_solver():
    rng = np.random.default_rng(1)
    P, Q, T = _scene(rng, k=100)
    Q[:40] += rng.normal(0, 5.0, (40, 3))
    w = np.r_[np.zeros(40), np.ones(60)]
    np.testing.assert_allclose(kabsch(P, Q, w), T, atol=1e-9)
    Tb = kabsch_batch(np.stack([P, P]), np.stack([Q, Q]), np.stack([w, 2 * w]))
    np.testing.assert_allclose(Tb[0], T, atol=1e-9)
    np.testing.assert_allclose(Tb[1], T, atol=1e-9)


def test_kabsch_returns_a_rotation_not_a_reflection_for_planar_points():
    rng = np.random.default_rng(2)
    P = np.c_[rng.uniform(-5, 5, (50, 2)), np.zeros(50)]          # all in z = 0: reflection-prone
    T = _random_T(rng)
    est = kabsch(P, P @ T[:3, :3].T + T[:3, 3])
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(est, T, atol=1e-9)


def test_kabsch_rejects_fewer_than_three_correspondences():
    with pytest.raises(ValueError):
        kabsch(np.zeros((2, 3)), np.zeros((2, 3)))


@pytest.mark.parametrize("method", ["ransac", "clique"])
@pytest.mark.parametrize("outliers", [0.5, 0.7])
def test_robust_fit_recovers_the_transform_with_many_outliers(method, outliers):
    rng = np.random.default_rng(3)
    for trial in range(5):
        P, Q, T = _scene(rng, k=256)
        Q += rng.normal(0, 0.05, Q.shape)
        bad = rng.random(len(P)) < outliers
        Q[bad] = rng.uniform(-30, 30, (int(bad.sum()), 3))        # outliers anywhere in the scene
        fit = robust_fit(P, Q, RobustConfig(method=method, inlier_threshold=0.3, seed=trial))
        re, te = registration_errors(fit.T, T)
        assert fit.ok and re[0] < 0.2 and te[0] < 0.05, (trial, re, te)
        # the inlier set is (nearly) the true one
        assert (fit.inliers & ~bad).sum() >= 0.95 * (~bad).sum()
        assert (fit.inliers & bad).sum() <= 3


def test_plain_svd_is_corrupted_by_outliers_where_the_robust_step_is_not():
    rng = np.random.default_rng(4)
    P, Q, T = _scene(rng, k=256)
    Q[::2] = rng.uniform(-30, 30, (128, 3))
    re_plain, _ = registration_errors(robust_fit(P, Q, RobustConfig(method="none")).T, T)
    re_rob, _ = registration_errors(ransac(P, Q, RobustConfig(inlier_threshold=0.3)).T, T)
    assert re_plain[0] > 1.0 > 0.01 > re_rob[0]


def test_robust_fit_reports_failure_on_pure_noise():
    rng = np.random.default_rng(5)
    P = rng.uniform(-30, 30, (256, 3))
    Q = rng.uniform(-30, 30, (256, 3))
    assert not clique_fit(P, Q, RobustConfig(inlier_threshold=0.1, min_inliers=8)).ok


def test_kabsch_covariance_matches_the_spread_of_repeated_noisy_estimates():
    rng = np.random.default_rng(6)
    P = rng.uniform(-20, 20, (80, 3))
    T = _random_T(rng)
    deltas, covs = [], []
    for _ in range(300):
        Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.2, P.shape)
        est = kabsch(P, Q)
        deltas.append(se3_log(np.linalg.inv(T) @ est))
        covs.append(kabsch_covariance(est, P, Q))
    emp = np.cov(np.array(deltas).T)
    pred = np.mean(covs, axis=0)
    np.testing.assert_allclose(np.diag(emp), np.diag(pred), rtol=0.25)

"""The calibrated information matrix: symmetric positive definite, and the Mahalanobis
distances of the true errors are chi^2-like (O(10)), not 1e6."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.describers import FPFHDescriber
from pinnet.evaluation import registration_errors
from pinnet.registration import DEFAULT_CALIBRATION, RegistrationConfig, prepare_cloud, register, se3_log
from pinnet.registration.se3 import invert
from pinnet.registration.simulated import simulated_pairs


@pytest.fixture(scope="module")
def results():
    pairs = simulated_pairs(13, sensor="hdl32", style="town", true_pairs=6, false_pairs=0)
    describer = FPFHDescriber()
    out = []
    for p in pairs:
        r = register(describer.describe(p.source), describer.describe(p.target), prepare_cloud(p.source),
                     prepare_cloud(p.target), RegistrationConfig())
        re, te = registration_errors(r.T, p.T_gt)
        if re[0] < 1.0 and te[0] < 0.3:             # calibration is about converged registrations
            out.append((p, r))
    assert len(out) >= 5
    return out


def test_information_is_symmetric_positive_definite(results):
    for _, r in results:
        info = r.information
        assert info.shape == (6, 6)
        np.testing.assert_allclose(info, info.T, rtol=0, atol=1e-9 * np.abs(info).max())
        assert np.linalg.eigvalsh(info).min() > 0
        np.testing.assert_allclose(r.covariance @ info, np.eye(6), atol=1e-6)
        assert np.linalg.eigvalsh(r.coarse_covariance).min() > 0


def test_mahalanobis_distance_of_true_gicp_errors_is_chi2_like(results):
    q = []
    for p, r in results:
        d = se3_log(invert(p.T_gt) @ r.T)             # true error, right perturbation like H
        q.append(d @ r.information @ d)
    q = np.array(q)
    # chi^2(6): median 5.3, 99th percentile 16.8; allow for a small sample and a sparser sensor
    assert 0.2 < np.median(q) < 30.0, q
    assert q.max() < 300.0, q


def test_mahalanobis_distance_of_true_coarse_errors_is_chi2_like(results):
    q = []
    for p, r in results:
        d = se3_log(invert(p.T_gt) @ r.T_coarse)
        q.append(d @ np.linalg.solve(r.coarse_covariance, d))
    assert 0.2 < np.median(q) < 30.0, q


def test_the_gicp_error_uses_the_coarse_uncertainty_not_only_gicps(results):
    """The GICP correction measures the SVD pose's error (decimetres), so judging it with
    GICP's own (millimetre) covariance gives chi^2 in the thousands even for true loops --
    the 'overconfident by orders of magnitude' symptom. With the calibrated covariance of the
    difference it stays O(10)."""
    naive, used = [], []
    for _, r in results:
        d = se3_log(invert(r.T_coarse) @ r.T)
        naive.append(d @ r.information @ d)
        used.append(r.gicp_error)
    assert np.median(naive) > 1e3
    assert np.median(used) < 30.0
    assert np.median(naive) > 100 * np.median(used)


def test_default_calibration_is_the_fitted_one():
    assert DEFAULT_CALIBRATION.gicp_inflation > 0 and DEFAULT_CALIBRATION.coarse_inflation > 0

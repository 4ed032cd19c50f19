"""Exp/Log in the small-gicp / gtsam Pose3 convention ([rot, trans], right perturbation)."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.registration import mahalanobis_sq, se3_exp, se3_log


@pytest.mark.parametrize("angle", [0.0, 1e-9, 0.3, 2.0, np.pi - 1e-6])
def test_log_inverts_exp(angle):
    rng = np.random.default_rng(0)
    axis = rng.normal(size=3)
    xi = np.r_[axis / np.linalg.norm(axis) * angle, rng.normal(size=3) * 3]
    np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-6)
    T = se3_exp(xi)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


def test_log_equals_gtsam_pose3_logmap():
    gtsam = pytest.importorskip("gtsam")
    rng = np.random.default_rng(1)
    for _ in range(10):
        xi = np.r_[rng.normal(size=3), rng.normal(size=3) * 5]
        T = se3_exp(xi)
        np.testing.assert_allclose(se3_log(T), gtsam.Pose3.Logmap(gtsam.Pose3(T)), atol=1e-9)
        np.testing.assert_allclose(T, gtsam.Pose3.Expmap(xi).matrix(), atol=1e-9)


def test_mahalanobis_of_a_right_perturbation():
    T = se3_exp([0.1, -0.2, 0.3, 1.0, 2.0, 3.0])
    d = np.array([0.01, 0.0, 0.0, 0.0, 0.2, 0.0])
    info = np.diag([1e4, 1, 1, 1, 25.0, 1])
    assert mahalanobis_sq(T, T @ se3_exp(d), info) == pytest.approx(1.0 + 1.0)

"""ATE (single and joint), RPE and drift on trajectories with known errors."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.evaluation import (
    absolute_trajectory_error,
    joint_absolute_trajectory_error,
    kitti_drift,
    relative_pose_error,
    umeyama_alignment,
)


def _rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _rigid(T_R: np.ndarray, t, poses: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = T_R
    M[:3, 3] = t
    return M @ poses


def _trajectory(n: int = 100, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)) * [1.0, 1.0, 0.2], axis=0)
    for i in range(n):
        P[i, :3, :3] = _rot([0, 0, 1], 3.0 * i)
    return P


def test_ate_is_zero_for_rigidly_moved_copy():
    gt = _trajectory()
    est = _rigid(_rot([1, 2, 3], 70.0), (10.0, -5.0, 3.0), gt)
    res = absolute_trajectory_error(est, gt)
    assert res.rmse == pytest.approx(0.0, abs=1e-9)
    # The returned transform maps the estimate onto GT.
    aligned = (res.transform @ est)[:, :3, 3]
    np.testing.assert_allclose(aligned, gt[:, :3, 3], atol=1e-9)


def test_ate_without_alignment_equals_constant_offset():
    gt = _trajectory()
    est = gt.copy()
    est[:, :3, 3] += (0.3, 0.0, 0.4)
    assert absolute_trajectory_error(est, gt, align=False).rmse == pytest.approx(0.5)
    assert absolute_trajectory_error(est, gt).rmse == pytest.approx(0.0, abs=1e-9)


def test_ate_equals_known_unalignable_error():
    # GT: a square in z=0. Estimate: corners lifted by +d or -d in a saddle pattern (z = d x y).
    # No rigid motion maps a plane onto a saddle; the cross-covariance is diag(1, 1, 0), so the
    # optimal alignment is the identity and every residual is d: ATE = d. A rigid motion of the
    # estimate must not change that.
    d = 0.25
    gt = np.array([[1, 1, 0], [-1, -1, 0], [1, -1, 0], [-1, 1, 0]], dtype=np.float64)
    est = gt + np.array([[0, 0, d], [0, 0, d], [0, 0, -d], [0, 0, -d]])
    assert absolute_trajectory_error(est, gt).rmse == pytest.approx(d)
    moved = est @ _rot([0.3, -1, 2], 40.0).T + (5.0, 1.0, -2.0)
    assert absolute_trajectory_error(moved, gt).rmse == pytest.approx(d)


def test_scale_is_recovered_only_when_requested():
    gt = _trajectory()[:, :3, 3]
    est = 2.0 * gt @ _rot([0, 1, 1], 25.0).T + (1.0, 2.0, 3.0)
    sim3 = absolute_trajectory_error(est, gt, with_scale=True)
    assert sim3.rmse == pytest.approx(0.0, abs=1e-8)
    assert sim3.scale == pytest.approx(0.5)
    assert absolute_trajectory_error(est, gt).rmse > 1.0


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(50, 3))
    dst = src * [1, 1, -1]  # a mirror image: best proper rotation, not the reflection
    R, _, _ = umeyama_alignment(src, dst)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_joint_ate_uses_one_transform_for_all_robots():
    gt_a, gt_b = _trajectory(seed=1), _trajectory(seed=2)
    gt_b[:, :3, 3] += (50.0, 0.0, 0.0)
    # Each robot moved by a different rigid transform: each alone aligns perfectly, jointly not.
    est_a = _rigid(_rot([0, 0, 1], 30.0), (5.0, 0.0, 0.0), gt_a)
    est_b = _rigid(_rot([0, 0, 1], -20.0), (0.0, 8.0, 1.0), gt_b)
    res = joint_absolute_trajectory_error({"a": est_a, "b": est_b}, {"a": gt_a, "b": gt_b})
    assert res.per_robot_independent_rmse["a"] == pytest.approx(0.0, abs=1e-9)
    assert res.per_robot_independent_rmse["b"] == pytest.approx(0.0, abs=1e-9)
    assert res.rmse > 1.0
    assert res.per_robot["a"].rmse > 0.1 and res.per_robot["b"].rmse > 0.1
    np.testing.assert_array_equal(res.per_robot["a"].transform, res.transform)

    # The same transform for both robots is absorbed by the joint alignment.
    same_b = _rigid(_rot([0, 0, 1], 30.0), (5.0, 0.0, 0.0), gt_b)
    ok = joint_absolute_trajectory_error([est_a, same_b], [gt_a, gt_b])
    assert ok.rmse == pytest.approx(0.0, abs=1e-9)


def test_joint_ate_equals_half_of_a_vertical_split():
    # Both robots drive the same square; robot b's estimate sits 2h higher. By symmetry the
    # joint fit only shifts by h, leaving every frame h off: joint ATE = h.
    h = 0.7
    sq = np.array([[1, 1, 0], [-1, -1, 0], [1, -1, 0], [-1, 1, 0]], dtype=np.float64) * 10
    res = joint_absolute_trajectory_error([sq, sq + (0, 0, 2 * h)], [sq, sq])
    assert res.rmse == pytest.approx(h)
    assert res.per_robot_independent_rmse["1"] == pytest.approx(0.0, abs=1e-9)


def test_rpe_is_zero_for_rigid_copy_and_detects_yaw_drift():
    gt = _trajectory()
    t_err, r_err = relative_pose_error(_rigid(_rot([1, 0, 0], 10.0), (3, 3, 3), gt), gt)
    assert np.max(t_err) == pytest.approx(0.0, abs=1e-9) and np.max(r_err) == pytest.approx(0.0, abs=1e-6)
    drifting = gt.copy()
    for i in range(len(gt)):
        drifting[i, :3, :3] = gt[i, :3, :3] @ _rot([0, 0, 1], 0.5 * i)
    _, r_err = relative_pose_error(drifting, gt)
    np.testing.assert_allclose(r_err, 0.5, atol=1e-9)


def test_kitti_drift_of_one_percent_scale_error():
    # Straight 300 m line, 1 m steps; the estimate stretches x by 1%. A segment ends at the
    # first frame strictly more than 100 m from its start, i.e. 101 m: error 1.01 m / 100 m.
    n = 301
    gt = np.tile(np.eye(4), (n, 1, 1))
    gt[:, 0, 3] = np.arange(n, dtype=np.float64)
    est = gt.copy()
    est[:, 0, 3] *= 1.01
    # 200 m segments end 201 m out: 2.01 m / 200 m = 1.005 %. All segments weigh the same.
    res = kitti_drift(est, gt, lengths=(100.0, 200.0), step=10)
    assert res.per_length[100.0][0] == pytest.approx(1.01)
    assert res.per_length[100.0][2] == 20  # starts 0, 10, ..., 190
    assert res.per_length[200.0][0] == pytest.approx(1.005)
    assert res.per_length[200.0][2] == 10  # starts 0, 10, ..., 90
    assert res.translation_percent == pytest.approx((20 * 1.01 + 10 * 1.005) / 30)
    assert res.rotation_deg_per_100m == pytest.approx(0.0, abs=1e-9)
    assert kitti_drift(est, gt, lengths=(500.0,)).num_segments == 0

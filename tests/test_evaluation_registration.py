"""RE/TE/recall on transforms perturbed by known amounts."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.evaluation import (
    evaluate_registration,
    registration_errors,
    relative_transforms,
    rotation_error_deg,
    yaw_errors_deg,
)


def _axis_angle(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = np.radians(deg)
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _T(R=np.eye(3), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _random_gt(rng: np.random.Generator) -> np.ndarray:
    return _T(_axis_angle(rng.normal(size=3), rng.uniform(0, 180)), rng.normal(size=3) * 10)


@pytest.mark.parametrize("deg", [0.0, 1e-4, 3.0, 90.0, 179.0, 179.999])
def test_rotation_error_equals_perturbation_angle(deg):
    rng = np.random.default_rng(0)
    gt = _random_gt(rng)
    est = gt.copy()
    est[:3, :3] = gt[:3, :3] @ _axis_angle(rng.normal(size=3), deg)
    re, te = registration_errors(est, gt)
    assert re[0] == pytest.approx(deg, abs=1e-7)
    assert te[0] == pytest.approx(0.0, abs=1e-12)


def test_translation_error_is_offset_norm():
    gt = _random_gt(np.random.default_rng(1))
    est = gt.copy()
    est[:3, 3] += (1.0, 2.0, 2.0)
    re, te = registration_errors(est, gt)
    assert te[0] == pytest.approx(3.0)
    assert re[0] == pytest.approx(0.0, abs=1e-9)


def test_rotation_error_is_symmetric_and_batched():
    rng = np.random.default_rng(2)
    A = np.stack([_random_gt(rng)[:3, :3] for _ in range(5)])
    B = np.stack([_random_gt(rng)[:3, :3] for _ in range(5)])
    np.testing.assert_allclose(rotation_error_deg(A, B), rotation_error_deg(B, A))


def test_recall_and_means_over_successful_pairs():
    gt = np.stack([_T() for _ in range(4)])
    est = np.stack([
        _T(_axis_angle([0, 0, 1], 3.0), (1.0, 0, 0)),  # success: RE 3, TE 1
        _T(_axis_angle([1, 0, 0], 6.0), (0.1, 0, 0)),  # RE too large
        _T(_axis_angle([0, 1, 0], 1.0), (2.5, 0, 0)),  # TE too large
        np.full((4, 4), np.nan),  # no estimate
    ])
    m = evaluate_registration(est, gt)
    np.testing.assert_array_equal(m.success, [True, False, False, False])
    assert m.recall == pytest.approx(0.25)
    assert m.mean_re_deg == pytest.approx(3.0)
    assert m.mean_te_m == pytest.approx(1.0)
    assert m.mean_re_all_deg == pytest.approx((3 + 6 + 1) / 3)
    assert m.mean_te_all_m == pytest.approx((1 + 0.1 + 2.5) / 3)
    assert np.isinf(m.rotation_errors_deg[3])
    assert m.summary()["num_success"] == 1


def test_thresholds_are_strict():
    gt = _T()[None]
    m = evaluate_registration(_T(t=(2.0, 0, 0))[None], gt)
    assert m.recall == 0.0


def test_relative_transforms_map_source_points_into_target_frame():
    rng = np.random.default_rng(4)
    poses = np.stack([_random_gt(rng) for _ in range(3)])
    T = relative_transforms(poses, [0, 2], [1, 0])
    p_src = np.array([1.0, -2.0, 0.5, 1.0])
    world = poses[0] @ p_src
    np.testing.assert_allclose(T[0] @ p_src, np.linalg.inv(poses[1]) @ world)
    np.testing.assert_allclose(T[1], np.linalg.inv(poses[0]) @ poses[2], atol=1e-12)


def test_yaw_error_wraps_around():
    gt = _T(_axis_angle([0, 0, 1], 359.0))[None]
    assert yaw_errors_deg(np.radians([1.0]), gt)[0] == pytest.approx(2.0)

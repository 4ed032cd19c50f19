"""GICP refinement on prepared (reusable) clouds, and the inlier ratio."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.evaluation import registration_errors
from pinnet.registration import GicpConfig, gicp_refine, inlier_ratio, prepare_cloud, se3_exp
from pinnet.registration.simulated import simulated_pairs


@pytest.fixture(scope="module")
def loop_pairs():
    return simulated_pairs(7, sensor="hdl32", style="town", true_pairs=3, false_pairs=1)


def test_gicp_refines_a_perturbed_pose_to_centimetres(loop_pairs):
    rng = np.random.default_rng(0)
    for p in [q for q in loop_pairs if q.is_loop]:
        src, tgt = prepare_cloud(p.source), prepare_cloud(p.target)
        for _ in range(2):
            axis = rng.normal(size=3)
            xi = np.r_[axis / np.linalg.norm(axis) * np.radians(3.0), rng.normal(size=3) / np.sqrt(3) * 0.5]
            T0 = p.T_gt @ se3_exp(xi)                              # 3 deg, ~0.5 m off
            g = gicp_refine(src, tgt, T0)
            re, te = registration_errors(g.T, p.T_gt)
            assert te[0] < 0.05 and re[0] < 0.2, (p.key, re, te)
            assert g.converged and g.num_inliers > 0.5 * len(src)


def test_prepared_target_is_reused_across_queries(loop_pairs):
    loops = [q for q in loop_pairs if q.is_loop]
    tgt = prepare_cloud(loops[0].target)
    tree_before = tgt.tree
    for p in loops[:1] * 3:
        g = gicp_refine(prepare_cloud(p.source), tgt, p.T_gt)
        assert registration_errors(g.T, p.T_gt)[1][0] < 0.05
    assert tgt.tree is tree_before and len(tgt.points) == tgt.cloud.size()


def test_inlier_ratio_is_high_at_the_true_pose_and_low_far_from_it(loop_pairs):
    p = next(q for q in loop_pairs if q.is_loop)
    src, tgt = prepare_cloud(p.source), prepare_cloud(p.target)
    good = inlier_ratio(src, tgt, p.T_gt, 0.5)
    off = inlier_ratio(src, tgt, p.T_gt @ se3_exp([0, 0, np.radians(40), 6.0, 0, 1.0]), 0.5)
    assert 0.0 <= off < good <= 1.0
    assert good > 0.5 and off < 0.5 * good


def test_multi_stage_gicp_runs_each_stage(loop_pairs):
    p = next(q for q in loop_pairs if q.is_loop)
    src, tgt = prepare_cloud(p.source), prepare_cloud(p.target)
    g = gicp_refine(src, tgt, p.T_gt @ se3_exp([0, 0, 0.05, 1.0, 0.5, 0]),
                    GicpConfig(max_correspondence_distances=(2.0, 1.0, 0.5)))
    assert registration_errors(g.T, p.T_gt)[1][0] < 0.05
    with pytest.raises(ValueError):
        gicp_refine(src, tgt, np.eye(4), GicpConfig(max_correspondence_distances=()))


def test_prepare_cloud_rejects_empty_or_non_finite_input():
    with pytest.raises(ValueError):
        prepare_cloud(np.zeros((0, 3)))
    with pytest.raises(ValueError):
        prepare_cloud(np.full((10, 3), np.nan))

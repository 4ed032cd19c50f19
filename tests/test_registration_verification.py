"""Verification: accept true simulated loop pairs, reject pairs of scans from different places."""

from __future__ import annotations

from dataclasses import replace

import pytest

from pinnet.describers import FPFHDescriber
from pinnet.registration import (
    RegistrationConfig,
    VerificationConfig,
    prepare_cloud,
    register,
    verify,
)
from pinnet.registration.simulated import simulated_pairs


@pytest.fixture(scope="module")
def registered():
    """Loop pairs (< 5 m) and different-place pairs (> 30 m) of one simulated world, registered."""
    pairs = simulated_pairs(41, sensor="hdl64", style="town", true_pairs=4, false_pairs=4)
    describer = FPFHDescriber()
    out = []
    for p in pairs:
        r = register(describer.describe(p.source), describer.describe(p.target), prepare_cloud(p.source),
                     prepare_cloud(p.target), RegistrationConfig())
        out.append((p, r))
    return out


def test_true_loop_pairs_are_accepted(registered):
    loops = [(p, r) for p, r in registered if p.is_loop]
    assert len(loops) == 4
    for p, r in loops:
        v = verify(r)
        assert v.accepted, (p.key, r.inlier_ratio, r.gicp_error, v.reasons)
        assert v.reasons == ()


def test_pairs_from_different_places_are_rejected(registered):
    far = [(p, r) for p, r in registered if not p.is_loop]
    assert len(far) == 4
    for p, r in far:
        v = verify(r)
        assert not v.accepted, (p.key, p.distance, r.inlier_ratio, r.gicp_error)
        assert v.reasons


def _result_like(r, **kw):
    return replace(r, **kw)


def test_either_check_alone_rejects(registered):
    _, r = next((p, r) for p, r in registered if p.is_loop)
    cfg = VerificationConfig()
    assert verify(r, cfg).accepted
    low = verify(_result_like(r, inlier_ratio=cfg.min_inlier_ratio - 1e-3), cfg)
    assert not low.accepted and not low.inlier_ratio_ok and low.gicp_error_ok
    high = verify(_result_like(r, gicp_error=cfg.max_gicp_error * 1.01), cfg)
    assert not high.accepted and high.inlier_ratio_ok and not high.gicp_error_ok
    assert not verify(_result_like(r, gicp_error=float("nan")), cfg).accepted
    weak = verify(_result_like(r, num_correspondence_inliers=cfg.min_correspondence_inliers - 1), cfg)
    assert not weak.accepted and "too few consistent correspondences" in weak.reasons
    assert not verify(_result_like(r, coarse_ok=False), cfg).accepted
    relaxed = replace(cfg, min_correspondence_inliers=0)
    assert verify(_result_like(r, num_correspondence_inliers=1), relaxed).accepted


def test_enough_overlap_accepts_a_registration_with_few_consistent_matches(registered):
    _, r = next((p, r) for p, r in registered if p.is_loop)
    cfg = replace(VerificationConfig(), overlap_inlier_ratio=0.6)
    few = _result_like(r, num_correspondence_inliers=cfg.min_correspondence_inliers - 1)
    assert verify(_result_like(few, inlier_ratio=0.6), cfg).accepted
    below = verify(_result_like(few, inlier_ratio=0.59), cfg)
    assert not below.accepted and below.reasons == ("too few consistent correspondences",)
    assert not verify(_result_like(few, inlier_ratio=0.6), replace(cfg, overlap_inlier_ratio=None)).accepted
    # the overlap stands in for the count only: no fit, or a large GICP correction, still rejects
    assert not verify(_result_like(few, inlier_ratio=0.9, coarse_ok=False), cfg).accepted
    assert not verify(_result_like(few, inlier_ratio=0.9, gicp_error=cfg.max_gicp_error * 2), cfg).accepted


def test_the_overlap_threshold_keeps_wrong_poses_out_and_the_wrong_candidates_rejected():
    import numpy as np

    from pinnet.registration import DEFAULT_CALIBRATION
    from pinnet.registration.tuning import rates, with_overlap_threshold

    T_off = np.eye(4)
    T_off[0, 3] = 10.0                                      # 10 m off: a wrongly posed registration
    # (kind, inlier ratio, consistent matches, pose): true loops the count rejects (2 and 4
    # matches), wrong poses with low overlap, and far "wrong" candidates that registered
    # correctly with real overlap (0.6 and 0.8)
    rows = ([("loop", 0.9, 20, np.eye(4))] * 95 + [("loop", 0.65, 4, np.eye(4)), ("loop", 0.85, 4, np.eye(4)),
                                                    ("loop", 0.95, 2, np.eye(4))]     # 2 matches: no fit
            + [("far", 0.2, 4, T_off)] * 97 + [("far", 0.25, 12, T_off), ("hard", 0.6, 3, np.eye(4)),
                                              ("hard", 0.8, 5, np.eye(4))])
    n = len(rows)
    R = dict(kind=np.array([r[0] for r in rows]), inlier_ratios=np.array([[r[1]] * 3 for r in rows]),
             n_corr_inliers=np.array([r[2] for r in rows]), coarse_ok=np.array([r[2] >= 3 for r in rows]),
             T=np.stack([r[3] for r in rows]),
             T_gt=np.tile(np.eye(4), (n, 1, 1)), H=np.tile(np.eye(6) * 1e6, (n, 1, 1)),
             S_kabsch=np.tile(np.eye(6), (n, 1, 1)), T_coarse=np.stack([r[3] for r in rows]))
    v = VerificationConfig(min_inlier_ratio=0.3, max_gicp_error=1e9, min_correspondence_inliers=10)
    # 0.1 above the highest wrong pose (0.25) is 0.35; up to 0.6 both overlapping "wrong"
    # pairs pass (98 % rejected), up to 0.8 one of them (99 %)
    assert with_overlap_threshold(R, DEFAULT_CALIBRATION, v, min_reject=0.975).overlap_inlier_ratio == 0.35
    chosen = with_overlap_threshold(R, DEFAULT_CALIBRATION, v, min_reject=0.985)
    assert chosen.overlap_inlier_ratio == 0.61
    assert with_overlap_threshold(R, DEFAULT_CALIBRATION, v, min_reject=0.995).overlap_inlier_ratio == 0.81
    r = rates(R, DEFAULT_CALIBRATION, chosen)
    # the 0.65 and 0.85 loops with 4 matches are accepted, not the 0.95 one without a fit
    assert r["accepted_wrong_pose"] == 0 and r["loop_accept"] == pytest.approx(97 / 98)
    # wrong poses above 0.85 leave nothing between them (+ 0.1) and 0.95
    R["inlier_ratios"][R["kind"] == "far"] = 0.86
    assert with_overlap_threshold(R, DEFAULT_CALIBRATION, v).overlap_inlier_ratio is None


def test_the_papers_plain_pipeline_is_not_failed_by_the_clique_count(registered):
    """Without a robust step every correspondence counts as an inlier."""
    p, _ = next((p, r) for p, r in registered if p.is_loop)
    describer = FPFHDescriber()
    r = register(describer.describe(p.source), describer.describe(p.target), prepare_cloud(p.source),
                 prepare_cloud(p.target), RegistrationConfig.paper())
    assert r.num_correspondence_inliers == r.num_correspondences and verify(r).coarse_ok


def test_thresholds_are_typed_and_documented():
    cfg = VerificationConfig()
    assert 0.0 < cfg.min_inlier_ratio < 1.0 and cfg.max_gicp_error > 0 and cfg.min_correspondence_inliers >= 3
    assert "validation" in (VerificationConfig.__doc__ or "")


def test_each_describer_gets_its_own_tuned_thresholds():
    from mapserver.loops import LoopConfig
    from pinnet.batch.engine import EngineConfig, LoopEngine
    from pinnet.registration.verification import CORRELATIVE, FREE_SPACE, TUNED

    assert VerificationConfig.for_describer("fpfh") == VerificationConfig(free_space=FREE_SPACE)
    assert VerificationConfig.for_describer("pinnet") != VerificationConfig.for_describer("fpfh")   # its weights
    assert VerificationConfig.for_describer("a-describer-nobody-tuned") == TUNED["fpfh"]
    for name, tuned in TUNED.items():
        assert VerificationConfig.for_describer(name) == tuned
        # the describers' registrations may be accepted by free space; the correlative search's not
        assert tuned.free_space == (None if name == CORRELATIVE else FREE_SPACE)
        # detect-loops' engine and the map server leave the free-space rule off (not measured there)
        loops = LoopConfig.for_describer(name) if name in ("fpfh", "pinnet") else None
        if loops is not None:
            assert loops.verification == replace(tuned, free_space=None)
            assert loops.verification == VerificationConfig.for_describer(name, free_space=False)
            assert loops.min_candidate_inliers == tuned.min_correspondence_inliers
        assert LoopEngine(8, 16, EngineConfig(), name).verification == replace(tuned, free_space=None)
    # an explicit configuration wins over the tuned one
    mine = VerificationConfig(min_inlier_ratio=0.9)
    assert LoopConfig.for_describer("pinnet", verification=mine).verification == mine
    assert LoopEngine(8, 16, EngineConfig(verification=mine), "pinnet").verification == mine

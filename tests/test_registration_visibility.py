"""Free-space consistency: a pose that puts the source's surfaces where the target's beams
passed through is told apart from the right one (a ray-traced room, the real pair), and
verification rejects it, or accepts a consistent pose below the stage's own thresholds."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pinnet.registration import Stage, VerificationConfig, prepare_cloud, register_cascade, se3_exp, verify
from pinnet.registration.cascade import AgreementConfig, RivalConfig
from pinnet.registration.correlative import correlative_register
from pinnet.registration.pipeline import better_of
from pinnet.registration.prior import refine_from_prior
from pinnet.registration.verification import CORRELATIVE, FreeSpaceRule, accepted_by, slide_ratio, threshold_checks
from pinnet.registration.visibility import FreeSpaceConfig, free_space_violation, violation_fraction

ROOM = np.array([[-10.0, 10.0], [-5.0, 5.0], [-1.5, 2.5]])   # x, y, z limits of a box room [m]
PILLAR = (np.array([4.0, 2.0]), 0.6)                          # centre, radius of a round pillar


def scan_room(sensor: np.ndarray, azimuths: tuple[float, float] = (0.0, 360.0), box: np.ndarray = ROOM,
              pillar: tuple[np.ndarray, float] | None = PILLAR) -> np.ndarray:
    """A spinning 32-beam scan of a box (the room) from ``sensor``, in the sensor's frame."""
    az = np.radians(np.arange(*azimuths, 0.5))
    el = np.radians(np.linspace(-25.0, 15.0, 32))
    A, E = np.meshgrid(az, el)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.max((box[None, :, :] - sensor[None, :, None]) / d[:, :, None], axis=2).min(axis=1)  # exit the box
        if pillar is None:
            return d * t[:, None]
        c, r = pillar   # ray-cylinder intersection in xy, the nearer root
        o = sensor[:2] - c
        a, b, cc = (d[:, :2] ** 2).sum(1), 2 * (d[:, :2] @ o), o @ o - r * r
        root = (-b - np.sqrt(b * b - 4 * a * cc)) / (2 * a)
    hit = np.isfinite(root) & (root > 0)
    t = np.where(hit, np.minimum(t, root), t)
    return d * t[:, None]


@pytest.fixture(scope="module")
def room_pair():
    """The room seen from two places 3 m apart, and the true target-from-source pose."""
    at_source, at_target = np.array([3.0, 1.0, 0.0]), np.array([-2.0, -1.0, 0.0])
    T = np.eye(4)
    T[:3, 3] = at_source - at_target
    return prepare_cloud(scan_room(at_source)), prepare_cloud(scan_room(at_target)), T


def test_the_right_pose_breaks_no_free_space_and_a_shifted_or_turned_one_does(room_pair):
    source, target, T = room_pair
    assert free_space_violation(source, target, T) < 0.02
    # Across the room (along it only the end walls would move in: a corridor fools this test too).
    for wrong in (se3_exp(np.r_[0, 0, 0, 0, 2.0, 0]) @ T, se3_exp(np.r_[0, 0, np.radians(30.0), 0, 0, 0]) @ T):
        assert free_space_violation(source, target, wrong) > 0.2


def test_directions_the_target_never_saw_are_not_counted():
    seen = scan_room(np.zeros(3), azimuths=(0.0, 90.0))           # the target saw one quadrant only
    behind = scan_room(np.zeros(3), azimuths=(180.0, 270.0)) * 0.5   # surfaces in its free space -- unseen
    fraction, counted = violation_fraction(behind, np.eye(4), seen)
    assert counted == 0 and np.isnan(fraction)                    # nothing to say: not measured
    fraction, counted = violation_fraction(scan_room(np.zeros(3), azimuths=(0.0, 90.0)) * 0.5, np.eye(4), seen)
    assert counted > 1000 and fraction > 0.9                      # the same, where it looked


def test_a_moved_scan_is_traced_from_where_its_sensor_went(room_pair):
    source, target, T = room_pair
    A = se3_exp(np.r_[0.0, 0.0, 1.0, 4.0, -3.0, 0.0])    # the source scan moved as a whole
    moved = prepare_cloud(source.points @ A[:3, :3].T + A[:3, 3])
    T_moved = T @ np.linalg.inv(A)
    untold = free_space_violation(moved, target, T_moved)
    moved.origin = A[:3, 3]
    assert free_space_violation(moved, target, T_moved) < 0.02 < untold


def test_the_real_pair_violates_less_at_its_reference_pose_than_off_it(fpfh_real_pair):
    src, _, tgt_cloud, T_ref, _ = fpfh_real_pair
    src_cloud = prepare_cloud(src)
    right = free_space_violation(src_cloud, tgt_cloud, T_ref)
    wrong = [free_space_violation(src_cloud, tgt_cloud, se3_exp(x) @ T_ref)
             for x in (np.r_[0, 0, 0, 2.0, 0, 0], np.r_[0, 0, 0, 0, -2.0, 0], np.r_[0, 0, np.radians(20.0), 0, 0, 0],
                       np.r_[0, 0, np.pi / 2, 0, 0, 0], np.r_[0, 0, np.pi, 0, 0, 0])]
    assert right < 0.5 * min(wrong), (right, wrong)


@pytest.fixture(scope="module")
def room_registration(room_pair):
    """A real registration of the room pair (GICP from its true pose), free space measured."""
    source, target, T = room_pair
    return refine_from_prior(source, target, T)


def test_a_registration_is_measured_for_free_space(room_registration):
    assert 0.0 <= room_registration.free_space < 0.02


def test_a_pose_that_contradicts_free_space_is_rejected_whatever_its_overlap(room_registration):
    rule = FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.3)
    passing = VerificationConfig(min_inlier_ratio=0.0, max_gicp_error=float("inf"), min_correspondence_inliers=0,
                                 free_space=rule)
    r = replace(room_registration, inlier_ratio=0.9, gicp_error=1.0, coarse_ok=True)
    assert verify(r, passing).accepted
    v = verify(replace(r, free_space=0.2), passing)
    assert not v.accepted and not v.free_space_ok and "free space" in " ".join(v.reasons)
    assert verify(replace(r, free_space=0.2), replace(passing, free_space=None)).accepted   # rule off


def test_a_consistent_pose_is_accepted_below_the_stages_own_thresholds(room_registration):
    never = VerificationConfig(min_inlier_ratio=float("inf"), max_gicp_error=float("inf"),
                               min_correspondence_inliers=10**9,
                               free_space=FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.3))
    r = replace(room_registration, gicp_error=1.0, coarse_ok=False, num_correspondence_inliers=0)
    v = verify(replace(r, inlier_ratio=0.31, free_space=0.1), never)
    assert v.accepted and v.by_free_space and v.reasons == ()
    assert not verify(replace(r, inlier_ratio=0.29, free_space=0.1), never).accepted   # too little overlap
    assert not verify(replace(r, inlier_ratio=0.31, free_space=0.16), never).accepted  # contradicts
    assert not verify(replace(r, inlier_ratio=0.31, free_space=float("nan")), never).accepted   # not measured
    assert not verify(replace(r, inlier_ratio=0.31, free_space=0.1, gicp_error=float("inf")),
                      replace(never, max_gicp_error=290.0)).accepted   # no fit: the chi^2 gate still applies


def test_a_consistent_pose_gicp_moved_far_from_a_fitted_coarse_pose_is_accepted(room_registration):
    # chi^2 judges how far GICP moved the coarse pose; from a fit, free space judges where it landed
    rule = FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.3)
    strict = VerificationConfig(min_inlier_ratio=0.5, max_gicp_error=290.0, min_correspondence_inliers=10,
                                free_space=rule)
    far = replace(room_registration, inlier_ratio=0.9, gicp_error=1e4, coarse_ok=True, num_correspondence_inliers=50)
    v = verify(replace(far, free_space=0.05), strict)
    assert v.accepted and v.by_free_space and not v.gicp_error_ok
    assert not verify(replace(far, free_space=0.05), replace(strict, free_space=None)).accepted   # rule off
    assert not verify(replace(far, free_space=0.05, coarse_ok=False), strict).accepted           # no fit
    assert not verify(replace(far, free_space=0.05, inlier_ratio=0.29), strict).accepted         # too little
    few = replace(far, free_space=0.05, inlier_ratio=0.35, num_correspondence_inliers=3)   # a fit, whatever the count
    assert verify(few, strict).accepted and verify(few, strict).by_free_space
    v = verify(replace(far, free_space=0.2), strict)
    assert not v.accepted
    assert v.reasons == ("GICP error above threshold", "pose contradicts the free space the scans saw")


def test_a_registration_measures_free_space_at_the_pose_it_returns(room_pair):
    source, target, _ = room_pair
    r = correlative_register(source, target)   # GICP'd through pipeline.refine
    assert np.isfinite(r.free_space) and r.free_space == free_space_violation(source, target, r.T)


def test_a_non_finite_pose_or_too_little_seen_is_not_measured(room_pair):
    source, target, T = room_pair
    assert np.isnan(free_space_violation(source, target, np.full((4, 4), np.nan)))
    few = prepare_cloud(scan_room(np.zeros(3), azimuths=(0.0, 2.0)))   # a sliver of the room
    fraction, counted = violation_fraction(few.points, np.eye(4), target.points)
    assert counted < FreeSpaceConfig().min_counted and np.isnan(fraction)


CORRIDOR = np.array([[-1000.0, 1000.0], [-1.5, 1.5], [-1.5, 2.5]])   # no end wall within any beam's reach


@pytest.fixture(scope="module")
def corridor_registration():
    """A real registration of two scans 5 m apart along an endless corridor (GICP from the true pose)."""
    at_source, at_target = np.array([3.0, 0.5, 0.0]), np.array([-2.0, -0.5, 0.0])
    T = np.eye(4)
    T[:3, 3] = at_source - at_target
    scan = [prepare_cloud(scan_room(p, box=CORRIDOR, pillar=None)) for p in (at_source, at_target)]
    return refine_from_prior(*scan, T)


def test_a_corridor_leaves_a_pose_free_to_slide_along_it_and_a_room_does_not(room_registration,
                                                                           corridor_registration):
    room, corridor = slide_ratio(room_registration.information), slide_ratio(corridor_registration.information)
    assert room < 1.5 and corridor > 3.0 * room
    # a scalar calibration cancels out; a stack gives one ratio each
    both = np.stack([room_registration.information, 7.0 * corridor_registration.information])
    assert np.allclose(slide_ratio(both), [room, corridor])
    assert np.isnan(slide_ratio(np.zeros((6, 6))))   # no information: not measured
    # translation is the second block (rotation first, as small-gicp and gtsam order it)
    turned_freely = np.diag([1e-4, 1e-4, 1e-4, 1.0, 4.0, 100.0])   # std 1, 0.5, 0.1 m
    assert np.isclose(slide_ratio(turned_freely), 2.0)
    assert np.allclose(slide_ratio(np.stack([turned_freely, np.zeros((6, 6))])), [2.0, np.nan], equal_nan=True)


def test_free_space_alone_does_not_accept_a_pose_free_to_slide_along_a_corridor(room_registration, corridor_registration):
    # a slide along a street breaks no free space: free space alone must not accept it
    rule = FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.3, max_slide=2.0)
    never = VerificationConfig(min_inlier_ratio=float("inf"), max_gicp_error=290.0, min_correspondence_inliers=0,
                               free_space=rule)
    for r, pinned in ((room_registration, True), (corridor_registration, False)):
        r = replace(r, inlier_ratio=0.5, free_space=0.05, gicp_error=1.0, coarse_ok=True)
        assert verify(r, never).accepted is pinned
        assert verify(r, replace(never, free_space=replace(rule, max_slide=None))).accepted   # gate off
        assert verify(r, replace(never, min_inlier_ratio=0.4)).accepted   # the stage's own checks: no gate


def test_the_checks_work_elementwise_on_stored_records():
    rule = FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.3)
    cfg = VerificationConfig(min_inlier_ratio=0.5, max_gicp_error=10.0, min_correspondence_inliers=5, free_space=rule)
    ratio = np.array([0.6, 0.35, 0.35, 0.6, 0.35])
    fs = np.array([0.05, 0.05, 0.2, 0.2, np.nan])
    inl, chi, coarse, free, path = threshold_checks(ratio, np.ones(5), np.ones(5, bool), np.full(5, 9), cfg, fs)
    assert accepted_by(inl, chi, coarse, free, path).tolist() == [True, True, False, False, False]
    # chi^2 failing: the stage's own path closes; the free-space one stays open from a fit only
    far = np.full(5, 1e3)
    fitted = np.array([True, True, False, True, True])
    checks = threshold_checks(ratio, far, fitted, np.full(5, 9), cfg, fs)
    assert accepted_by(*checks).tolist() == [True, True, False, False, False]
    checks = threshold_checks(ratio, far, ~fitted, np.full(5, 9), cfg, fs)
    assert accepted_by(*checks).tolist() == [False, False, False, False, False]
    assert inl.tolist() == [True, False, False, True, False]   # each check as it stands
    assert free.tolist() == [True, True, False, False, True]    # NaN: not measured, not rejected
    # a pose free to slide: not by free space alone (the second), but by the stage's own checks (the first)
    gated = replace(cfg, free_space=replace(rule, max_slide=3.0))
    slide = np.array([9.0, 9.0, 1.0, 1.0, 1.0])
    checks = threshold_checks(ratio, np.ones(5), np.ones(5, bool), np.full(5, 9), gated, fs, slide)
    assert accepted_by(*checks).tolist() == [True, False, False, False, False]
    checks = threshold_checks(ratio, np.ones(5), np.ones(5, bool), np.full(5, 9), gated, fs, None)   # not stored
    assert accepted_by(*checks).tolist() == [True, True, False, False, False]


def test_the_correlative_search_is_not_accepted_by_free_space(room_registration):
    r = replace(room_registration, inlier_ratio=0.9, free_space=0.01, gicp_error=1.0)
    assert not verify(r, VerificationConfig.for_describer(CORRELATIVE)).accepted
    assert verify(r, VerificationConfig.for_describer("pinnet")).accepted


@pytest.mark.parametrize("rule", [FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.95), None],
                         ids=["stage-has-rule", "stage-without-rule"])
def test_two_stages_agreeing_on_a_pose_that_contradicts_free_space_are_not_accepted(room_registration, rule):
    # (without a rule of its own -- the correlative search's thresholds -- the pose is still measured)
    strict = VerificationConfig(min_inlier_ratio=0.99, max_gicp_error=float("inf"), min_correspondence_inliers=0,
                                free_space=rule)
    for fs, agreed in ((0.3, False), (0.05, True)):
        r = replace(room_registration, inlier_ratio=0.5, free_space=fs, gicp_error=1.0, coarse_ok=True)
        stages = [Stage(name, lambda r=r: r, strict) for name in ("a", "b")]
        got = register_cascade(stages, agreement=AgreementConfig(min_inlier_ratio=0.36))
        assert got.verdict.accepted is agreed and (got.verdict.agreed_with == "a") is agreed


def test_of_two_poses_the_one_consistent_with_free_space_is_kept_over_more_overlap(room_registration):
    consistent = replace(room_registration, inlier_ratio=0.4, free_space=0.05)
    contradicting = replace(room_registration, T=se3_exp(np.array([0, 0, 0.5, 3.0, 0, 0])) @ room_registration.T,
                            inlier_ratio=0.8, free_space=0.4)
    for first, second in ((consistent, contradicting), (contradicting, consistent)):
        assert better_of(first, second, 0.5) is consistent
    unmeasured = replace(contradicting, free_space=float("nan"))   # not measured: overlap decides
    assert better_of(consistent, unmeasured, 0.5) is unmeasured
    also_contradicting = replace(consistent, free_space=0.3)       # both contradict: overlap decides
    assert better_of(also_contradicting, contradicting, 0.5) is contradicting
    # a pose GICP slid off the scene sees nothing, so contradicts nothing: it does not win
    slid_off = replace(consistent, T=se3_exp(np.array([0, 0, 0, 30.0, 0, 0])) @ room_registration.T,
                       inlier_ratio=0.0, free_space=0.0)
    assert better_of(slid_off, contradicting, 0.5) is contradicting


# A stage whose own checks want 10 consistent correspondences, with the free-space rule: a fit of 4
# is accepted on free space alone -- the weakest acceptance, which later stages may challenge.
FEW_CORRESPONDENCES = VerificationConfig(min_inlier_ratio=0.36, max_gicp_error=290.0, min_correspondence_inliers=10,
                                         free_space=FreeSpaceRule(max_violation=0.15, min_inlier_ratio=0.31))


@pytest.fixture(scope="module")
def weak_and_true(room_registration):
    """A pose 4 m off accepted on free space alone (4 correspondences), and the true pose with
    more structure on the target and less free space broken."""
    weak = replace(room_registration, T=se3_exp(np.r_[0, 0, 0, 4.0, 0, 0]) @ room_registration.T, inlier_ratio=0.43,
                   free_space=0.12, gicp_error=1.0, coarse_ok=True, num_correspondence_inliers=4)
    true = replace(room_registration, inlier_ratio=0.56, free_space=0.05, gicp_error=1.0, coarse_ok=True,
                   num_correspondence_inliers=4)
    v = verify(weak, FEW_CORRESPONDENCES)
    assert v.accepted and v.by_free_space
    return weak, true


def test_a_free_space_acceptance_a_later_stages_better_different_pose_contradicts_is_rejected(weak_and_true):
    weak, true = weak_and_true
    got = register_cascade([Stage("pinnet", lambda: weak, FEW_CORRESPONDENCES),
                            Stage(CORRELATIVE, lambda: true, VerificationConfig.for_describer(CORRELATIVE))],
                           rival=RivalConfig())
    assert not got.verdict.accepted and got.verdict.ambiguous_with == "pinnet"
    assert got.result is true and got.describer == CORRELATIVE and got.tried == ("pinnet", CORRELATIVE)
    assert any("ambiguous" in reason for reason in got.verdict.reasons)


@pytest.mark.parametrize("rival_ratio", [0.43, 0.46])
def test_a_different_pose_with_as_much_structure_leaves_a_free_space_acceptance_ambiguous(weak_and_true, rival_ratio):
    # held-out worlds 300-304: poses 2.4-3.5 m off along rows of containers beside a rival at the
    # true pose with only +0.02-0.04 of the structure (RivalConfig.margin)
    weak, true = weak_and_true
    level = replace(true, inlier_ratio=rival_ratio)
    got = register_cascade([Stage("pinnet", lambda: weak, FEW_CORRESPONDENCES),
                            Stage(CORRELATIVE, lambda: level, VerificationConfig.for_describer(CORRELATIVE))],
                           rival=RivalConfig())
    assert not got.verdict.accepted and got.verdict.ambiguous_with == "pinnet" and got.result is level


def recording(calls: list, name: str, result):
    """A stage's registration that notes in ``calls`` that the cascade ran it."""
    def register():
        calls.append(name)
        return result
    return register


def test_by_default_only_the_correlative_search_challenges_and_a_describer_in_between_is_not_run(weak_and_true):
    weak, true = weak_and_true
    calls = []
    fpfh = recording(calls, "fpfh", true)
    got = register_cascade([Stage("pinnet", lambda: weak, FEW_CORRESPONDENCES), Stage("fpfh", fpfh, FEW_CORRESPONDENCES),
                            Stage(CORRELATIVE, lambda: true, VerificationConfig.for_describer(CORRELATIVE))],
                           rival=RivalConfig())
    assert calls == [] and got.tried == ("pinnet", CORRELATIVE)
    assert not got.verdict.accepted and got.verdict.ambiguous_with == "pinnet" and got.result is true


# Every later stage challenges, a describer's stage too (whose own checks may accept the rival).
EVERY_LATER_STAGE = RivalConfig(challengers=None)


def test_a_better_rival_its_own_checks_accept_outright_is_kept(weak_and_true):
    weak, true = weak_and_true
    outright = replace(true, num_correspondence_inliers=40)
    got = register_cascade([Stage("pinnet", lambda: weak, FEW_CORRESPONDENCES),
                            Stage("fpfh", lambda: outright, FEW_CORRESPONDENCES)], rival=EVERY_LATER_STAGE)
    assert got.verdict.accepted and not got.verdict.by_free_space and got.result is outright and got.describer == "fpfh"


def test_a_rival_accepted_on_free_space_alone_too_leaves_the_pair_ambiguous(weak_and_true):
    weak, true = weak_and_true
    got = register_cascade([Stage("pinnet", lambda: weak, FEW_CORRESPONDENCES),
                            Stage("fpfh", lambda: true, FEW_CORRESPONDENCES)], rival=EVERY_LATER_STAGE)
    assert verify(true, FEW_CORRESPONDENCES).by_free_space
    assert not got.verdict.accepted and got.verdict.ambiguous_with == "pinnet" and got.result is true


@pytest.mark.parametrize("later", ["same pose", "less overlap", "more free space broken", "not measured"])
def test_a_free_space_acceptance_stands_when_no_later_pose_explains_the_scans_better(weak_and_true, later):
    weak, true = weak_and_true
    other = {"same pose": replace(true, T=weak.T), "less overlap": replace(true, inlier_ratio=0.42),
             "more free space broken": replace(true, free_space=0.13),
             "not measured": replace(true, free_space=float("nan"))}[later]
    got = register_cascade([Stage("pinnet", lambda: weak, FEW_CORRESPONDENCES),
                            Stage(CORRELATIVE, lambda: other, VerificationConfig.for_describer(CORRELATIVE))],
                           rival=RivalConfig())
    assert got.verdict.accepted and got.result is weak and got.tried == ("pinnet", CORRELATIVE)


def test_only_a_free_space_acceptance_is_challenged_and_only_when_asked(weak_and_true):
    weak, true = weak_and_true
    calls = []
    later = recording(calls, "later", true)
    outright = replace(weak, num_correspondence_inliers=40)   # the stage's own three checks accept it
    for first, rival in ((outright, {"rival": RivalConfig()}), (weak, {})):   # {}: the default, off
        got = register_cascade([Stage("pinnet", lambda first=first: first, FEW_CORRESPONDENCES),
                                Stage(CORRELATIVE, later, VerificationConfig.for_describer(CORRELATIVE))], **rival)
        assert got.verdict.accepted and got.result is first and got.tried == ("pinnet",)
    assert calls == []

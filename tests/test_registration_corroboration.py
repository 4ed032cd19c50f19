"""A pose the correlative search found without correspondences is accepted only when PinNet's
keypoints corroborate it and no second pose explains the scans nearly as well: a room that
repeats under a half turn stays unverified, a pose whose keypoints do not meet is rejected."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import scan_room
from pinnet.registration import VerificationConfig, prepare_cloud, se3_exp, verify
from pinnet.registration.cascade import correlative_stage
from pinnet.registration.correlative import _alias_shift, _Grid, correlative_register
from pinnet.registration.corroboration import keypoint_overlap
from pinnet.registration.verification import CORRELATIVE, CORRELATIVE_RULE

CHECKS = VerificationConfig.for_describer(CORRELATIVE)


def test_keypoint_overlap_counts_the_source_keypoints_that_land_on_a_target_keypoint():
    rng = np.random.default_rng(0)
    target = rng.uniform(-20, 20, (200, 3))
    T = se3_exp(np.r_[0, 0, 0.7, 3.0, -1.0, 0.0])
    source = (target[:50] - T[:3, 3]) @ T[:3, :3]            # 50 keypoints the target also holds ...
    source = np.vstack([source, rng.uniform(60, 80, (50, 3))])   # ... and 50 it cannot see
    assert keypoint_overlap(source, target, T) == pytest.approx(0.5)
    assert keypoint_overlap(source, target, np.eye(4)) < 0.1
    assert keypoint_overlap(source, target[:0], T) == 0.0 and np.isnan(keypoint_overlap(source[:0], target, T))


def test_the_best_shifts_second_place_is_the_other_copy_of_a_repeated_structure_not_its_shoulder():
    grid = _Grid(0.5, 24.0)
    block = np.array([[x, y] for x in np.arange(0, 3, 0.25) for y in (0.0, 2.0)])   # two parallel walls
    target = np.vstack([block, block + [9.0, 0.0]])                                 # the block, twice
    target_f = np.fft.rfft2(grid.dilated(grid.raster(target)), grid.padded)
    alias = _alias_shift(block, target_f, grid, 0.0, (0.0, 0.0), 2.0)
    assert alias is not None and abs(alias[0] - 9.0) <= 0.5 and abs(alias[1]) <= 0.5


@pytest.fixture(scope="module")
def symmetric_room():
    """A pillarless box room seen from two places: a half turn maps it onto itself."""
    at_source, at_target = np.array([3.0, 1.0, 0.0]), np.array([-2.0, -1.0, 0.0])
    return (prepare_cloud(scan_room(at_source, pillar=None)), prepare_cloud(scan_room(at_target, pillar=None)))


def test_a_room_that_repeats_under_a_half_turn_has_a_runner_up_as_good_and_is_not_accepted(symmetric_room):
    r = correlative_register(*symmetric_room)
    assert r.free_space < 0.05 and r.inlier_ratio > 0.9            # the layout is explained either way ...
    assert r.inlier_ratio - r.runner_up_ratio < CORRELATIVE_RULE.min_margin   # ... by two poses
    corroborated = replace(r, keypoint_overlap=1.0)
    v = verify(corroborated, CHECKS)
    assert not v.accepted and v.free_space_ok


def test_a_unique_corroborated_correlative_pose_is_accepted_and_each_missing_part_rejects_it(fpfh_real_pair):
    src, _, tgt_cloud, T_ref, _ = fpfh_real_pair
    r = correlative_register(prepare_cloud(src), tgt_cloud)
    assert r.runner_up_ratio == 0.0 and r.free_space < 0.15   # the real pair: no second pose
    good = replace(r, keypoint_overlap=0.2)
    v = verify(good, CHECKS)
    assert v.accepted and v.by_free_space
    for missing in (replace(r, keypoint_overlap=0.01),            # the keypoints do not meet
                    replace(r, keypoint_overlap=float("nan")),    # not measured (no PinNet stage)
                    replace(good, runner_up_ratio=r.inlier_ratio - 0.05),   # a second pose nearly as good
                    replace(good, free_space=0.2)):               # free space broken
        assert not verify(missing, CHECKS).accepted


def test_the_correlative_stage_measures_the_keypoints_it_is_given_when_the_pair_reaches_it(fpfh_real_pair):
    src, target_description, tgt_cloud, T_ref, describer = fpfh_real_pair
    source_description = describer.describe(src)
    calls = []

    def keypoints():
        calls.append(1)
        return source_description.keypoints, target_description.keypoints

    stage = correlative_stage(prepare_cloud(src), tgt_cloud, keypoints=keypoints)
    assert calls == []
    r = stage.register()
    assert calls == [1]
    assert r.keypoint_overlap == pytest.approx(keypoint_overlap(source_description.keypoints,
                                                                target_description.keypoints, r.T))
    assert r.keypoint_overlap > 0.1   # the right pose: keypoints of the two scans meet
    assert np.isnan(correlative_stage(prepare_cloud(src), tgt_cloud).register().keypoint_overlap)

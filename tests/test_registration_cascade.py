"""The registration cascade: a pair whose first registration verification rejects is
registered by the next stage; a verified pair never reaches (nor describes with) the later
stages; with nothing verified the better rejected registration comes back."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from conftest import random_yaw_offset
from pinnet.description import Description
from pinnet.evaluation import registration_errors
from pinnet.registration import (
    RegistrationConfig,
    VerificationConfig,
    prepare_cloud,
    register,
    register_cascade,
    verify,
)
from pinnet.registration.cascade import AgreementConfig, correlative_stage, descriptor_stage
from pinnet.registration.pipeline import better_of

FPFH_CHECKS = VerificationConfig.for_describer("fpfh")


@pytest.fixture(scope="module")
def turned_pair(fpfh_real_pair):
    """The real pair, source turned by a random yaw and shifted: the source's FPFH description,
    a decoy of it (every keypoint carries a random other keypoint's descriptor, so its matches
    land anywhere), both clouds and the true target-from-source."""
    src, tgt_desc, tgt_cloud, T_ref, describer = fpfh_real_pair
    A = random_yaw_offset(np.random.default_rng(5))
    moved = src.copy()
    moved[:, :3] = src[:, :3] @ A[:3, :3].T + A[:3, 3]
    desc = describer.describe(moved)
    decoy = _shuffled(desc, 6)
    cloud = prepare_cloud(moved)
    cloud.origin = A[:3, 3]   # the sensor moved with the scan (free space is traced from it)
    return desc, decoy, tgt_desc, cloud, tgt_cloud, T_ref @ np.linalg.inv(A)


def _shuffled(desc: Description, seed: int) -> Description:
    order = np.random.default_rng(seed).permutation(len(desc))
    return Description(desc.keypoints, desc.descriptors[order], desc.scores)


def _displaced(desc: Description, shift) -> Description:
    return Description(desc.keypoints + np.float32(shift), desc.descriptors, desc.scores)


def _stage(name, source, target, clouds, calls=None):
    def describe():
        if calls is not None:
            calls.append(name)
        return source, target
    return descriptor_stage(name, describe, *clouds, RegistrationConfig(), FPFH_CHECKS)


def test_a_pair_the_first_describer_cannot_verify_is_registered_by_the_next(turned_pair):
    desc, decoy, tgt_desc, cloud, tgt_cloud, T_true = turned_pair
    assert not verify(register(decoy, tgt_desc, cloud, tgt_cloud), FPFH_CHECKS).accepted   # the decoy alone fails
    clouds = (cloud, tgt_cloud)
    got = register_cascade([_stage("decoy", decoy, tgt_desc, clouds), _stage("fpfh", desc, tgt_desc, clouds)])
    assert got.verdict.accepted and got.describer == "fpfh" and got.tried == ("decoy", "fpfh")
    re, te = registration_errors(got.result.T, T_true)
    assert te[0] < 0.10 and re[0] < 1.0, (re, te)


def test_a_verified_pair_never_reaches_the_later_describers(turned_pair):
    desc, decoy, tgt_desc, cloud, tgt_cloud, T_true = turned_pair
    calls = []
    clouds = (cloud, tgt_cloud)
    got = register_cascade([_stage("fpfh", desc, tgt_desc, clouds, calls),
                            _stage("decoy", decoy, tgt_desc, clouds, calls)])
    assert calls == ["fpfh"] and got.tried == ("fpfh",) and got.describer == "fpfh" and got.verdict.accepted
    re, te = registration_errors(got.result.T, T_true)
    assert te[0] < 0.10 and re[0] < 1.0


def test_with_no_describer_verified_the_better_rejected_registration_is_returned(turned_pair):
    desc, decoy, tgt_desc, cloud, tgt_cloud, _ = turned_pair
    other = _shuffled(desc, 8)   # (seed 7's decoy lands on the right pose: next test)
    clouds = (cloud, tgt_cloud)
    got = register_cascade([_stage("decoy", decoy, tgt_desc, clouds), _stage("other decoy", other, tgt_desc, clouds)])
    assert not got.verdict.accepted and got.tried == ("decoy", "other decoy")
    first, second = register(decoy, tgt_desc, cloud, tgt_cloud), register(other, tgt_desc, cloud, tgt_cloud)
    expected = better_of(first, second, RegistrationConfig().inlier_radius)
    assert got.describer == ("decoy" if expected is first else "other decoy")
    np.testing.assert_allclose(got.result.T, expected.T, atol=1e-9)


def test_a_right_pose_from_too_few_consistent_matches_is_accepted_by_free_space(turned_pair):
    desc, _, tgt_desc, cloud, tgt_cloud, T_true = turned_pair
    lucky = register(_shuffled(desc, 7), tgt_desc, cloud, tgt_cloud)   # a decoy GICP took to the right pose
    re, te = registration_errors(lucky.T, T_true)
    assert te[0] < 0.10 and re[0] < 1.0 and not lucky.coarse_ok   # ... from a coarse step that could not fit
    v = verify(lucky, FPFH_CHECKS)
    assert v.accepted and v.by_free_space
    assert not verify(lucky, replace(FPFH_CHECKS, free_space=None)).accepted


def test_a_pair_no_describer_can_register_gets_the_correlative_pose_unverified(turned_pair):
    desc, _, tgt_desc, cloud, tgt_cloud, T_true = turned_pair
    clouds = (cloud, tgt_cloud)
    # two describers whose (consistent) correspondences put the source 20 m off, two ways
    east, north = _displaced(desc, [20.0, 0.0, 0.0]), _displaced(desc, [0.0, 20.0, 0.0])
    got = register_cascade([_stage("east", east, tgt_desc, clouds), _stage("north", north, tgt_desc, clouds),
                            correlative_stage(cloud, tgt_cloud)])
    # nothing agrees with the correlative pose, and its own overlap does not verify it
    assert not got.verdict.accepted and got.describer == "correlative" and len(got.tried) == 3
    re, te = registration_errors(got.result.T, T_true)
    assert te[0] < 0.10 and re[0] < 1.0, (re, te)


@pytest.mark.parametrize("agreement", [AgreementConfig(), None], ids=["agreement", "no-agreement"])
def test_a_rejected_pose_that_a_later_stage_finds_again_is_accepted(turned_pair, agreement):
    desc, _, tgt_desc, cloud, tgt_cloud, T_true = turned_pair
    strict = VerificationConfig(min_inlier_ratio=1.01)        # rejects FPFH's (right) registration
    first = descriptor_stage("strict fpfh", lambda: (desc, tgt_desc), cloud, tgt_cloud, RegistrationConfig(), strict)
    got = register_cascade([first, correlative_stage(cloud, tgt_cloud)], agreement=agreement)
    assert got.verdict.accepted == (agreement is not None)
    assert got.verdict.agreed_with == ("strict fpfh" if agreement is not None else None)
    assert got.verdict.reasons == (() if agreement is not None else ("inlier ratio below threshold",))
    # agreeing: the later stage's pose; not: the same pose, so better_of keeps the one that
    # counted more consistent correspondences (FPFH's; the search counts none)
    assert got.describer == ("correlative" if agreement is not None else "strict fpfh")
    re, te = registration_errors(got.result.T, T_true)
    assert te[0] < 0.10 and re[0] < 1.0, (re, te)


def test_an_empty_cascade_is_an_error():
    with pytest.raises(ValueError, match="at least one stage"):
        register_cascade([])

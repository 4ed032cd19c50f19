"""A scan from another drive over the mapped streets is localised in the map with no prior
pose; a scan from streets the map never saw is declared non-localisable."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.evaluation import registration_errors
from pinnet.localization.localize import LocalizationConfig, Localizer


@pytest.fixture(scope="module")
def localizer(localization_area):
    return Localizer(localization_area.dmap)


@pytest.mark.timeout(120)
def test_opposite_direction_scans_are_localised_within_the_tolerances(localization_area, localizer):
    for scan, T_world_scan in localization_area.queries:
        r = localizer.localize(scan)
        assert r.localized, f"not localised: inlier ratio {r.inlier_ratio:.3f}"
        re, te = registration_errors(r.T[None], T_world_scan[None])
        assert te[0] <= 0.3 and re[0] <= 1.0, (te[0], re[0])
        assert r.inlier_ratio >= localizer.config.min_inlier_ratio
        assert 1 <= len(r.candidates) <= localizer.config.candidates
        assert r.candidates[0].inlier_ratio == r.inlier_ratio     # the best candidate wins


@pytest.mark.timeout(120)
def test_scan_from_outside_the_map_is_not_localisable(localization_area, localizer):
    scan, _ = localization_area.outside
    r = localizer.localize(scan)
    assert r.T is None and not r.localized
    assert r.inlier_ratio < localizer.config.min_inlier_ratio


def test_the_papers_distance_ranking_runs_the_same_pipeline(localization_area):
    # ranking="distance" is the paper's argmin of eq. 3 over the windows; with FPFH it is a
    # weak ranking, so only its contract is checked: at most 3 candidates, each registered.
    loc = Localizer(localization_area.dmap, LocalizationConfig(ranking="distance"))
    r = loc.localize(localization_area.queries[0][0])
    assert len(r.candidates) <= 3
    d = [c.distance for c in r.candidates]
    assert all(np.isfinite(d))
    assert all(0.0 <= c.inlier_ratio <= 1.0 and c.T.shape == (4, 4) for c in r.candidates)


def test_bad_scans_raise_clear_errors(localizer):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        localizer.localize(np.zeros((10,)))
    r = localizer.localize(np.zeros((5, 4), np.float32))     # nothing to describe: not localisable
    assert r.T is None and r.candidates == []

"""The quick GICP step of the localisation cascade pulls a coarse pose that is metres off into
place, and coarse poses that converge to one place become one candidate."""

from __future__ import annotations

import numpy as np
import pytest

from pinnet.evaluation import registration_errors
from pinnet.localization.localize import Candidate, Localizer
from pinnet.registration import prepare_cloud


def _yaw(deg: float) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


@pytest.mark.timeout(120)
def test_coarse_poses_metres_off_converge_to_one_candidate_near_the_truth(localization_area):
    loc = Localizer(localization_area.dmap)
    scan, T_true = localization_area.queries[0]
    xyz = scan[:, :3].astype(np.float64)
    xyz = xyz[np.linalg.norm(xyz, axis=1) <= localization_area.dmap.submaps.radius]
    g = loc.config.gicp
    source = prepare_cloud(xyz, g.voxel, g.num_neighbors, g.num_threads)
    off_a, off_b = T_true.copy(), T_true @ _yaw(-2.0)
    off_a[:3, 3] += [2.0, 1.0, 0.0]          # ~2.2 m and 3 deg off
    off_a = off_a @ _yaw(3.0)
    off_b[:3, 3] += [-1.5, 0.5, 0.0]
    cands = [(Candidate(w, localization_area.dmap.viewpoints[w], 0.0, 10, 10, 0.1), T)
             for w, T in ((0, off_a), (1, off_b))]
    out = loc._quick_refine(cands, xyz, source)
    assert len(out) == 1, "two poses that converge to one place must be one candidate"
    cand, T = out[0]
    re, te = registration_errors(T[None], T_true[None])
    assert te[0] < 0.5 and re[0] < 1.5, (te[0], re[0])
    assert cand.overlap > 0.5                # the dense check re-done at the refined pose

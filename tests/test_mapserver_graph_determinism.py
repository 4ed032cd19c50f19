"""FleetGraph determinism: the same calls in the same order give the same poses (what the
server's --resume relies on when it replays its log)."""

from __future__ import annotations

import numpy as np
import pytest

from mapserver.graph import FleetGraph

pytestmark = pytest.mark.timeout(120)


def snapshot(g):
    return {"poses": g.keyframe_poses(), "map_from_odom": g.map_from_odom(), "merged": g.merged(),
            "inliers": [w >= 0.5 for *_, w in g.loop_weights()]}


def assert_same_state(s1, s2, atol):
    assert s1["poses"].keys() == s2["poses"].keys()
    for name, (seqs, poses) in s1["poses"].items():
        np.testing.assert_array_equal(seqs, s2["poses"][name][0])
        np.testing.assert_allclose(poses, s2["poses"][name][1], rtol=0, atol=atol)
        np.testing.assert_allclose(s1["map_from_odom"][name], s2["map_from_odom"][name], rtol=0, atol=atol)
    assert s1["merged"] == s2["merged"] and s1["inliers"] == s2["inliers"]


@pytest.fixture(scope="module")
def runs(synthetic_fleet):
    """Two graphs fed the same calls (optimising after every keyframe step) and one that
    optimises only every 10 steps; with false loops, so merges, GNC and rejections all run."""
    fleet = synthetic_fleet(robots=3, keyframes=80, seed=8, drift=0.01)
    loops = fleet.sample_loops(16, false_fraction=0.2, seed=4)
    first, second = (fleet.feed(FleetGraph(), loops) for _ in range(2))
    return {"first": first, "first_state": snapshot(first), "second": second, "second_state": snapshot(second),
            "sparse": fleet.feed(FleetGraph(), loops, optimize_every=10)}


def test_same_calls_in_the_same_order_give_identical_poses(runs):
    g = runs["first"]
    assert g.gnc_full_runs > 0 and any(w == 0 for *_, w in g.loop_weights())  # the hard path ran
    assert all(g.merged().values())
    assert_same_state(runs["first_state"], runs["second_state"], atol=1e-9)


def test_a_final_full_optimize_makes_poses_independent_of_when_optimize_ran(runs):
    """A replay that optimises at other points (here once per 10 keyframes) ends in the same
    map as the live run once both call optimize(full=True)."""
    live, replay = runs["second"], runs["sparse"]
    for g in (live, replay):
        g.optimize(full=True)
    assert_same_state(snapshot(live), snapshot(replay), atol=1e-6)

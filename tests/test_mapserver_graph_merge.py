"""FleetGraph with robots in unknown start frames: unmerged (own odometry frame) until the
first verified inter-robot loop, merged (transitively) after it, poses near ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from mapserver.graph import FleetGraph
from pinnet.evaluation import joint_absolute_trajectory_error

pytestmark = pytest.mark.timeout(120)


def add_robot_keyframes(g, fleet, name, upto):
    for i in range(g.num_keyframes(name), upto):
        g.add_keyframe(name, i, fleet.odom[name][i], fleet.odom_cov[name][i])


def add_loops(g, loops):
    for lp in loops:
        g.add_loop(*lp[:6])


def joint_ate(g, fleet, names):
    kp = g.keyframe_poses()
    return joint_absolute_trajectory_error({n: kp[n][1] for n in names},
                                           {n: fleet.gt[n][: len(kp[n][1])] for n in names}).rmse


@pytest.fixture(scope="module")
def fleet(synthetic_fleet):
    return synthetic_fleet(robots=3, keyframes=120, seed=3)


def loops_between(fleet, a, b, n, seed=0, upto=None):
    cand = [lp for lp in fleet.true_loops if {lp[0], lp[2]} == {a, b} and lp[0] != lp[2]
            and (upto is None or max(lp[1], lp[3]) < upto)]
    rng = np.random.default_rng(seed)
    return [cand[i] for i in sorted(rng.choice(len(cand), n, replace=False))]


def test_robots_stay_unmerged_in_their_own_odometry_frame_until_an_inter_robot_loop(fleet):
    g = FleetGraph()
    for name in fleet.names:
        add_robot_keyframes(g, fleet, name, 110)
    intra = [lp for lp in fleet.true_loops if lp[0] == lp[2] == "r1" and max(lp[1], lp[3]) < 110][::5]
    assert intra, "the synthetic circuit should give r1 a revisit within 110 keyframes"
    add_loops(g, intra)
    g.optimize()
    assert g.merged() == {"r0": True, "r1": False, "r2": False}
    mfo, kp = g.map_from_odom(), g.keyframe_poses()
    for name in fleet.names:
        seqs, poses = kp[name]
        assert list(seqs) == list(range(110))
        # the first keyframe sits exactly at its odometry pose (each component's anchor)
        assert np.allclose(poses[0], fleet.odom[name][0], atol=1e-6)
    np.testing.assert_allclose(mfo["r1"], np.eye(4))
    np.testing.assert_allclose(mfo["r2"], np.eye(4))
    # no loops on r0 and r2: their poses are their dead reckoning
    for name in ("r0", "r2"):
        assert np.abs(kp[name][1] - fleet.odom[name][:110]).max() < 1e-6
    # r1's own loop was used inside its own frame: it moved away from plain dead reckoning
    assert np.abs(kp["r1"][1] - fleet.odom["r1"][:110]).max() > 1e-3


def test_first_inter_robot_loop_merges_and_transitive_loops_merge_the_third_robot(fleet):
    g = FleetGraph()
    for name in fleet.names:
        add_robot_keyframes(g, fleet, name, 120)
    g.optimize()
    assert g.merged() == {"r0": True, "r1": False, "r2": False}

    add_loops(g, loops_between(fleet, "r0", "r1", 1))
    g.optimize()
    assert g.merged() == {"r0": True, "r1": True, "r2": False}
    # one loop is enough to place r1 in the map frame (to within its odometry drift)
    assert joint_ate(g, fleet, ["r0", "r1"]) < 1.5

    # r2 only ever closes loops with r1: merged through r1
    add_loops(g, loops_between(fleet, "r1", "r2", 4, seed=1))
    g.optimize()
    assert g.merged() == {"r0": True, "r1": True, "r2": True}

    add_loops(g, loops_between(fleet, "r0", "r1", 6, seed=2) + loops_between(fleet, "r0", "r2", 6, seed=3))
    g.optimize()
    ate = joint_ate(g, fleet, fleet.names)
    odo = joint_absolute_trajectory_error(fleet.odometry_at_true_starts(), fleet.gt).rmse
    assert ate < 0.25, f"joint ATE {ate:.3f} m"
    assert ate < odo / 3, f"joint ATE {ate:.3f} m against dead reckoning {odo:.3f} m"
    assert all(w == 1.0 for *_, w in g.loop_weights()), "a true loop was rejected"


def test_map_from_odom_maps_each_robots_latest_odometry_pose_to_its_keyframe_pose(fleet):
    g = FleetGraph()
    for name in fleet.names:
        add_robot_keyframes(g, fleet, name, 110)
    add_loops(g, loops_between(fleet, "r0", "r1", 5, upto=110)
              + loops_between(fleet, "r0", "r2", 5, seed=4, upto=110))
    g.optimize()
    # keyframes added after the last optimize are chained on by odometry
    for name in fleet.names:
        add_robot_keyframes(g, fleet, name, 115)
    mfo, kp = g.map_from_odom(), g.keyframe_poses()
    assert all(g.merged().values())
    for name in fleet.names:
        seqs, poses = kp[name]
        assert len(seqs) == 115
        np.testing.assert_allclose(mfo[name] @ fleet.odom[name][114], poses[114], atol=1e-9)
        R = mfo[name][:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    # the map frame is r0's odometry frame: its first keyframe stays at its odometry pose
    np.testing.assert_allclose(kp["r0"][1][0], fleet.odom["r0"][0], atol=1e-6)


def test_bad_input_raises_and_leaves_the_graph_unchanged(fleet):
    g = FleetGraph()
    add_robot_keyframes(g, fleet, "r0", 3)
    with pytest.raises(ValueError, match="not the next"):
        g.add_keyframe("r0", 5, fleet.odom["r0"][3], fleet.odom_cov["r0"][3])
    with pytest.raises(ValueError, match="not the next"):
        g.add_keyframe("r0", 2, fleet.odom["r0"][2], fleet.odom_cov["r0"][2])
    with pytest.raises(ValueError, match="rigid"):
        g.add_keyframe("r0", 3, 2 * np.eye(4), fleet.odom_cov["r0"][3])
    with pytest.raises(ValueError, match="finite"):
        g.add_keyframe("r0", 3, np.full((4, 4), np.nan), fleet.odom_cov["r0"][3])
    with pytest.raises(ValueError, match="semi-definite"):
        g.add_keyframe("r0", 3, fleet.odom["r0"][3], -np.eye(6))
    with pytest.raises(ValueError, match="not a keyframe"):
        g.add_loop("r0", 1, "r9", 0, np.eye(4), np.eye(6))
    with pytest.raises(ValueError, match="not a keyframe"):
        g.add_loop("r0", 1, "r0", 7, np.eye(4), np.eye(6))
    with pytest.raises(ValueError, match="positive"):
        g.add_loop("r0", 0, "r0", 2, np.eye(4), np.zeros((6, 6)))
    assert g.num_keyframes("r0") == 3 and g.loop_weights() == []
    g.add_keyframe("r1", 0, fleet.odom["r1"][0], np.zeros((6, 6)))   # the wire allows a zero covariance
    assert g.num_keyframes("r1") == 1
    g.optimize()
    assert np.abs(g.keyframe_poses()["r0"][1] - fleet.odom["r0"][:3]).max() < 1e-6

"""LoopCloser on simulated HDL-64 scans with the FPFH describer: the true revisit (same
robot) and the true crossing (two robots) come out as candidates and verify within a few cm
/ 0.5 deg of ground truth; wrong pairs are rejected."""

from __future__ import annotations

import numpy as np
import pytest

from mapserver.loops import LoopCandidate, LoopCloser, LoopConfig
from pinnet.registration import GicpConfig

pytestmark = pytest.mark.timeout(300)

WORLD = 107      # validation world: robot0 passes frame 19's spot again at frame 492, robot1
                 # drives through robot0's frame 125 at its frame 249 (both within 2 m)
ROBOT0_FRAMES = [19, 60, 125, 200, 300, 400, 492]
ROBOT1_FRAMES = [249]


def rotation_deg(R):
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


@pytest.fixture(scope="module")
def scans():
    """{(robot, frame): (description, dense 0.4 m voxel scan)} and the world-frame poses."""
    import open3d as o3d

    from pinnet.describers import FPFHDescriber
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    world = World(WORLD, "town")
    poses = plan_fleet(world, SimulationConfig(world_seed=WORLD, style="town", robots=2, frames=500,
                                               sensor="hdl64"))
    lidar = LidarSimulator(world, sensor_profile("hdl64"))
    describer = FPFHDescriber()
    out = {}
    for robot, frames in (("robot0", ROBOT0_FRAMES), ("robot1", ROBOT1_FRAMES)):
        for f in frames:
            scan = lidar.scan(poses[robot][f], f / 10, f, np.random.default_rng([WORLD, f]))
            cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scan[:, :3].astype(np.float64)))
            dense = np.asarray(cloud.voxel_down_sample(GicpConfig().voxel).points, np.float32)  # as ScanReply
            out[(robot, f)] = (describer.describe(scan), dense)
    return out, poses


@pytest.fixture(scope="module")
def fed(scans):
    """A loop closer fed robot0's keyframes then robot1's, and every candidate's verdict."""
    data, poses = scans
    closer = LoopCloser(LoopConfig.for_describer("fpfh", exclude=2))
    frame_of, results = {}, []
    for robot, frames in (("robot0", ROBOT0_FRAMES), ("robot1", ROBOT1_FRAMES)):
        for seq, f in enumerate(frames):
            frame_of[(robot, seq)] = f
            for cand in closer.add_keyframe(robot, seq, data[(robot, f)][0]):
                fb = frame_of[(cand.robot_b, cand.seq_b)]
                results.append((cand, closer.verify(cand, data[(robot, f)][1], data[(cand.robot_b, fb)][1])))
    return closer, frame_of, results


def gt_T(poses, frame_of, cand):
    Pa = poses[cand.robot_a][frame_of[(cand.robot_a, cand.seq_a)]]
    Pb = poses[cand.robot_b][frame_of[(cand.robot_b, cand.seq_b)]]
    return np.linalg.inv(Pa) @ Pb, float(np.linalg.norm(Pa[:3, 3] - Pb[:3, 3]))


def assert_accurate(result, T_gt):
    E = np.linalg.inv(T_gt) @ result.T_a_b
    assert np.linalg.norm(E[:3, 3]) < 0.05 and rotation_deg(E[:3, :3]) < 0.5, (E, result)


def test_own_revisit_is_found_and_verified(scans, fed):
    _, poses = scans
    closer, frame_of, results = fed
    last = len(ROBOT0_FRAMES) - 1
    mine = [(c, r) for c, r in results if (c.robot_a, c.seq_a) == ("robot0", last) and c.robot_b == "robot0"]
    assert len(mine) == 1, "one intra candidate per keyframe"
    cand, res = mine[0]
    assert frame_of[(cand.robot_b, cand.seq_b)] == 19
    assert res.accepted, res.reason
    assert_accurate(res, gt_T(poses, frame_of, cand)[0])
    assert res.information.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.information) > 0)


def test_two_robots_crossing_is_found_and_verified(scans, fed):
    _, poses = scans
    closer, frame_of, results = fed
    theirs = [(c, r) for c, r in results if c.robot_a == "robot1"]
    assert [c.robot_b for c, _ in theirs] == ["robot0"]
    cand, res = theirs[0]
    assert frame_of[(cand.robot_b, cand.seq_b)] == 125
    assert res.accepted, res.reason
    assert_accurate(res, gt_T(poses, frame_of, cand)[0])


def test_only_true_loops_are_accepted_and_the_exclude_window_holds(scans, fed):
    _, poses = scans
    closer, frame_of, results = fed
    assert len(results) >= 3, "the wrong candidates must reach verification too"
    for cand, res in results:
        _, dist = gt_T(poses, frame_of, cand)
        if cand.robot_a == cand.robot_b:
            assert cand.seq_b < cand.seq_a - 2
        if dist > 10:
            assert not res.accepted and res.T_a_b is None and res.information is None, (cand, res)
        assert cand.correspondences.shape[1] == 2 and len(cand.correspondences) >= 8


def test_a_wrong_pair_is_rejected(scans, fed):
    data, poses = scans
    closer, frame_of, _ = fed
    cand = closer.candidate("robot0", ROBOT0_FRAMES.index(300), "robot0", ROBOT0_FRAMES.index(19))
    res = closer.verify(cand, data[("robot0", 300)][1], data[("robot0", 19)][1])
    assert not res.accepted and res.reason != "accepted"
    assert res.T_a_b is None


def test_bad_input_is_refused_clearly(scans, fed):
    data, _ = scans
    closer, _, results = fed
    desc = data[("robot0", 19)][0]
    with pytest.raises(ValueError, match="already added"):
        closer.add_keyframe("robot0", 0, desc)
    with pytest.raises(ValueError, match="dimension"):
        LoopCloser(LoopConfig(dim=256)).add_keyframe("x", 0, desc)
    cand, _ = results[0]
    dense = data[("robot0", 19)][1]
    with pytest.raises(ValueError, match="non-finite"):
        closer.verify(cand, np.full((500, 3), np.nan, np.float32), dense)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        closer.verify(cand, dense[:, :2], dense)
    with pytest.raises(ValueError, match="never added"):
        closer.verify(LoopCandidate("ghost", 0, "robot0", 0, 0.1, np.zeros((3, 2), np.int64)), dense, dense)
    bad = LoopCandidate(cand.robot_a, cand.seq_a, cand.robot_b, cand.seq_b, 0.1, np.array([[0, 99999]] * 3))
    with pytest.raises(ValueError, match="out of range"):
        closer.verify(bad, dense, dense)
    sparse = closer.verify(cand, dense[:10], dense)
    assert not sparse.accepted and "sparse" in sparse.reason

"""Multi-session alignment with `pinnet-replay`: two sessions of one world, recorded separately
from different start places, aligned into one frame through the shared pose graph -- by
merging the two recorded MCAPs, or by a new session's robots joining a recorded one. Real
processes (map server, agents), real Zenoh through the replay's router, FPFH, real gtsam."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pinnet.datasets import KittiWriter, read_kitti_poses, write_kitti_poses
from pinnet.evaluation.trajectory import joint_absolute_trajectory_error

WORLD_SEED = 205          # an evaluation-split world: never trained or tuned on
SENSOR = "os1-64"
FRAMES = 70
DAY1, DAY2 = range(0, 45), range(25, 70)   # the second session starts 25 frames into the first


def _write_session(root, name, drive, scans, frames, seed):
    """One session's folder: a single robot 'robot0' (the same name in both sessions, as two
    separate `pinnet simulate` runs would give), poses.txt relative to its first scan, a
    drifting odometry.txt (1 %, so no KISS-ICP is needed), and world.json with its start."""
    from pinnet.simulator.trajectory import drifting_odometry

    start = drive[frames[0]]
    rel = np.linalg.inv(start) @ drive[list(frames)]
    seq = root / name / "robot0"
    with KittiWriter(seq) as w:
        for k, i in enumerate(frames):
            w.add(scans[i], rel[k], k / 10.0)
    write_kitti_poses(seq / "odometry.txt", drifting_odometry(rel, 0.01, np.random.default_rng(seed)))
    (root / name / "world.json").write_text(json.dumps({"robots": [
        {"name": "robot0", "start_pose_world": start.tolist()}]}))
    return seq


@pytest.fixture(scope="module")
def two_sessions(tmp_path_factory):
    """Day 1 drives frames 0-44 of one drive, day 2 frames 25-69: different start places, the
    same streets in between. Returns (day1 sequence, day2 sequence, world-frame GT per frame)."""
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    world = World(WORLD_SEED, "town")
    cfg = SimulationConfig(world_seed=WORLD_SEED, style="town", robots=1, frames=FRAMES, sensor=SENSOR)
    drive = next(iter(plan_fleet(world, cfg).values()))
    lidar = LidarSimulator(world, sensor_profile(SENSOR))
    scans = [lidar.scan(drive[i], i / 10.0, i, np.random.default_rng(i)) for i in range(FRAMES)]
    root = tmp_path_factory.mktemp("sessions")
    day1 = _write_session(root, "day1", drive, scans, DAY1, 1)
    day2 = _write_session(root, "day2", drive, scans, DAY2, 2)
    return day1, day2, {"day1": drive[list(DAY1)], "day2": drive[list(DAY2)]}


def _replay(out, **kw):
    from replay.config import ReplayConfig
    from replay.run import run_replay

    base = dict(out=out, rate="max", describer="fpfh", odometry="odometry.txt", timeout_s=240.0, settle_s=1.0,
                keyframe_distance=2.0, evaluate=True)
    base.update(kw)
    return run_replay(ReplayConfig(**base))


@pytest.fixture(scope="module")
def recorded(two_sessions, tmp_path_factory):
    """Each session replayed on its own (its own server, its own log)."""
    day1, day2, _ = two_sessions
    root = tmp_path_factory.mktemp("recorded")
    r1 = _replay(root / "day1", sequences=(day1,))
    r2 = _replay(root / "day2", sequences=(day2,), session="day2")
    return root, r1, r2


def _assert_aligned(out, report, gt):
    assert report["settled"]
    assert set(report["robots"]) == {"robot0", "day2_robot0"}
    assert all(r["merged"] for r in report["robots"].values()), report["robots"]
    assert report["loops"]["inter"] >= 1
    est = {"day1": read_kitti_poses(out / "poses" / "robot0.txt"),
           "day2": read_kitti_poses(out / "poses" / "day2_robot0.txt")}
    assert {k: len(v) for k, v in est.items()} == {"day1": len(DAY1), "day2": len(DAY2)}  # one pose per input frame
    ate = joint_absolute_trajectory_error(est, gt).rmse
    assert ate <= 0.5, f"joint ATE {ate:.3f} m"
    ev = report["evaluation"]
    assert ev["robots"] == ["day2_robot0", "robot0"] and ev["not_evaluated"] == []
    assert ev["joint_ate_rmse_m"] == pytest.approx(ate, abs=1e-6)
    return ate


@pytest.mark.timeout(400)
def test_two_recorded_sessions_are_aligned_into_one_frame_by_one_command(two_sessions, recorded, tmp_path) -> None:
    _, _, gt = two_sessions
    root, r1, r2 = recorded
    # each session alone: one robot in its own frame, nothing to merge with
    assert r1["robots"]["robot0"]["keyframes"] > 0 and r2["robots"]["day2_robot0"]["keyframes"] > 0
    out = tmp_path / "both"
    report = _replay(out, mcap=root / "day1" / "run.mcap", merge_mcaps=(root / "day2" / "run.mcap",))
    ate = _assert_aligned(out, report, gt)
    print(f"two recorded sessions merged: joint ATE {ate:.3f} m, {report['loops']}")
    # the day-1 keyframes keep day 1's frame: the first session defines the map frame
    day1_kf = read_kitti_poses(root / "day1" / "server" / "poses" / "robot0_keyframes.txt")
    both_kf = read_kitti_poses(out / "server" / "poses" / "robot0_keyframes.txt")
    assert np.abs(both_kf[0] - day1_kf[0]).max() < 1e-6
    # the combined log holds the merged session's keyframes, scans and the new decisions:
    # resuming it rebuilds the aligned map exactly, with no robot around
    from conftest import free_tcp_endpoint
    from mapserver.server import MapServer, ServerConfig, ZenohConfig

    again = MapServer(ServerConfig(fleet="replay", record=tmp_path / "again.mcap", resume=out / "run.mcap",
                                   zenoh=ZenohConfig(listen=(free_tcp_endpoint(),))))
    again.start()
    try:
        assert again.wait_idle(30) and all(again.graph.merged().values())
        assert again.status()["robots"]["day2_robot0"]["scan_failures"] == 0
    finally:
        again.stop()
    for robot in ("robot0", "day2_robot0"):
        np.testing.assert_allclose(again.graph.keyframe_poses()[robot][1],
                                   read_kitti_poses(out / "server" / "poses" / f"{robot}_keyframes.txt"), atol=1e-6)


@pytest.mark.timeout(400)
def test_a_new_session_joins_a_recorded_one_under_its_session_name(two_sessions, recorded, tmp_path) -> None:
    _, day2, gt = two_sessions
    root, _, _ = recorded
    out = tmp_path / "joined"
    report = _replay(out, mcap=root / "day1" / "run.mcap", sequences=(day2,), session="day2")
    ate = _assert_aligned(out, report, gt)
    print(f"new session joined a recorded one: joint ATE {ate:.3f} m, {report['loops']}")


@pytest.mark.timeout(120)
def test_a_new_session_whose_robot_names_collide_is_refused_with_a_hint(two_sessions, recorded, tmp_path) -> None:
    from replay.processes import ReplayError

    _, day2, _ = two_sessions
    root, _, _ = recorded
    with pytest.raises(ReplayError, match="--session"):
        _replay(tmp_path / "clash", mcap=root / "day1" / "run.mcap", sequences=(day2,))


@pytest.mark.timeout(120)
def test_merging_two_logs_with_the_same_robot_is_refused(recorded, tmp_path) -> None:
    from replay.processes import ReplayError

    root, _, _ = recorded
    with pytest.raises(ReplayError, match="must not collide"):
        _replay(tmp_path / "clash", mcap=root / "day1" / "run.mcap", merge_mcaps=(root / "day1" / "run.mcap",))

"""`pinnet-replay` end to end: a map server and two agents as separate processes, real Zenoh
sessions through the replay's router on loopback, FPFH keyframes, KISS-ICP odometry, real
gtsam, a real MCAP log -- from scans alone, robots starting in unknown frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pinnet.datasets import KittiWriter, read_kitti_poses
from pinnet.evaluation.trajectory import joint_absolute_trajectory_error

WORLD_SEED = 205          # an evaluation-split world: never trained or tuned on
SENSOR = "os1-64"


@pytest.fixture(scope="module")
def two_robot_sequences(tmp_path_factory):
    """One simulated drive cut into two robots that share its middle third: robot 'a' drives
    frames 0-59, robot 'b' frames 30-89. Each sequence's poses.txt is relative to its own
    first scan (as KITTI's are), so neither robot knows where the other started."""
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    world = World(WORLD_SEED, "town")
    cfg = SimulationConfig(world_seed=WORLD_SEED, style="town", robots=1, frames=90, sensor=SENSOR)
    drive = next(iter(plan_fleet(world, cfg).values()))
    lidar = LidarSimulator(world, sensor_profile(SENSOR))
    scans = [lidar.scan(drive[i], i / 10.0, i, np.random.default_rng(i)) for i in range(90)]
    root = tmp_path_factory.mktemp("replay_fleet")
    parts = {"a": range(0, 60), "b": range(30, 90)}
    for name, frames in parts.items():
        start = drive[frames[0]]
        with KittiWriter(root / name) as w:
            for k, i in enumerate(frames):
                w.add(scans[i], np.linalg.inv(start) @ drive[i], k / 10.0)
    # where each robot's first scan lies in the world, as `pinnet simulate` records it
    (root / "world.json").write_text(json.dumps({"robots": [
        {"name": name, "start_pose_world": drive[frames[0]].tolist()} for name, frames in parts.items()]}))
    gt = {name: drive[list(frames)] for name, frames in parts.items()}
    return root, gt


@pytest.fixture(scope="module")
def replayed(two_robot_sequences, tmp_path_factory):
    from replay.config import ReplayConfig
    from replay.run import run_replay

    root, gt = two_robot_sequences
    out = tmp_path_factory.mktemp("replay_out")
    cfg = ReplayConfig(out=out, sequences=(root / "a", root / "b"), rate="max", describer="fpfh",
                       evaluate=True, timeout_s=480.0, settle_s=3.0, keyframe_distance=2.0)
    report = run_replay(cfg)
    return out, report, gt


@pytest.mark.timeout(720)
def test_two_robots_from_scans_alone_are_merged_into_one_frame(replayed) -> None:
    out, report, gt = replayed
    assert report["settled"]
    assert all(r["merged"] for r in report["robots"].values()), report["robots"]
    assert report["loops"]["inter"] >= 1
    est = {r: read_kitti_poses(out / "poses" / f"{r}.txt") for r in ("a", "b")}
    assert {r: len(p) for r, p in est.items()} == {"a": 60, "b": 60}  # one pose per input frame
    ate = joint_absolute_trajectory_error(est, gt).rmse
    assert ate <= 0.2, f"joint ATE {ate:.3f} m"
    # the replay's own --evaluate figure places each relative poses.txt with world.json: the same number
    assert report["evaluation"]["joint_ate_rmse_m"] == pytest.approx(ate, abs=1e-6)


@pytest.mark.timeout(720)
def test_replay_writes_the_design_outputs(replayed) -> None:
    out, report, _ = replayed
    for name in ("run.mcap", "report.json", "map.png", "loops.jsonl"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    loops = [json.loads(line) for line in (out / "loops.jsonl").read_text().splitlines()]
    assert loops and all(len(lp["T"]) == 16 for lp in loops)
    assert (out / "map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert report["bytes"]["per_keyframe"] > 0
    assert all(code == 0 for code in report["exit_codes"].values()), report["exit_codes"]


@pytest.mark.timeout(300)
def test_replaying_the_recorded_mcap_rebuilds_the_same_keyframe_poses(replayed, tmp_path) -> None:
    from replay.config import ReplayConfig
    from replay.run import run_replay

    out, report, _ = replayed
    rebuilt = run_replay(ReplayConfig(out=tmp_path / "rebuilt", mcap=out / "run.mcap", timeout_s=120.0, settle_s=2.0))
    assert all(r["merged"] for r in rebuilt["robots"].values())
    assert rebuilt["loops"] == report["loops"]
    for robot in ("a", "b"):
        live = read_kitti_poses(out / "server" / "poses" / f"{robot}_keyframes.txt")
        again = read_kitti_poses(tmp_path / "rebuilt" / "poses" / f"{robot}.txt")
        np.testing.assert_allclose(again, live, atol=1e-6)

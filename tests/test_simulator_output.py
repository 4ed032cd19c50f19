"""What `pinnet simulate` writes: KITTI sequences any reader opens, world.json, a picture,
a summary; identical bytes for the same seed."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pinnet.datasets import open_sequence
from pinnet.simulator import SENSORS, SimulationConfig, simulate, sensor_profile


def test_sequences_open_with_the_kitti_reader_in_the_lidar_frame(small_fleet):
    out, cfg, _ = small_fleet
    world = json.loads((out / "world.json").read_text())
    for robot in world["robots"]:
        seq = open_sequence(out / robot["name"])
        assert len(seq) == cfg.frames
        assert np.allclose(seq.poses[0], np.eye(4), atol=1e-9)
        assert np.allclose(seq.times, np.arange(cfg.frames) / 10.0)
        calib = (out / robot["name"] / "calib.txt").read_text()
        assert "Tr: 1.0 0.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 0.0 1.0 0.0" in calib.replace("e+00", "")
        scan = seq[3]
        assert scan.dtype == np.float32 and scan.shape[1] == 4 and len(scan) > 10_000
        r = np.linalg.norm(scan[:, :3], axis=1)
        sensor = sensor_profile(cfg.sensor)
        assert r.min() >= sensor.min_range - 0.1 and r.max() <= sensor.max_range + 0.2
        assert 0.0 <= scan[:, 3].min() and scan[:, 3].max() <= 1.0
        # Points are in the sensor frame: the ground lies about the mount height below it.
        assert -2.5 < np.percentile(scan[:, 2], 5) < -1.0


def test_world_json_places_each_robot_start_in_the_world_frame(small_fleet):
    out, cfg, summary = small_fleet
    world = json.loads((out / "world.json").read_text())
    assert world["seed"] == cfg.world_seed and world["sensor"]["name"] == cfg.sensor
    starts = [np.asarray(r["start_pose_world"]) for r in world["robots"]]
    for T in starts:
        assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)
    assert np.linalg.norm(starts[0][:3, 3] - starts[1][:3, 3]) > 20.0
    png = (out / "world.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert set(summary["robots"]) == {"robot0", "robot1"}
    odo = open_sequence(out / "robot0")
    assert (out / "robot0" / "odometry.txt").is_file() and odo.poses is not None


def test_same_seed_writes_identical_files(tmp_path):
    cfg = SimulationConfig(world_seed=12, robots=1, frames=3, sensor="vlp16")
    for run in ("a", "b"):
        simulate(cfg, tmp_path / run, progress=False)
    for rel in ("robot0/velodyne/000002.bin", "robot0/poses.txt", "robot0/times.txt"):
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    other = SimulationConfig(world_seed=13, robots=1, frames=3, sensor="vlp16")
    simulate(other, tmp_path / "c", progress=False)
    assert (tmp_path / "a/robot0/velodyne/000002.bin").read_bytes() != (tmp_path / "c/robot0/velodyne/000002.bin").read_bytes()


@pytest.mark.parametrize("name", list(SENSORS))
def test_sensor_beams_cover_the_profile_field_of_view(name):
    s = SENSORS[name]
    d = s.directions(0, np.random.default_rng(0))
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    el = np.degrees(np.arcsin(d[:, 2]))
    if s.pattern == "spinning":
        assert len(d) == s.beams * s.azimuth_steps
        assert el.min() == pytest.approx(min(s.elevations_deg), abs=1e-3)
        assert el.max() == pytest.approx(max(s.elevations_deg), abs=1e-3)
    else:
        assert s.fov_deg[0] - 0.5 <= el.min() and el.max() <= s.fov_deg[1] + 0.5
        # non-repetitive: the next frame's rays fall elsewhere
        d1 = s.directions(1, np.random.default_rng(0))
        assert np.abs(d1 - d).max() > 0.1


def test_hdl64_beams_are_denser_above_than_below():
    el = np.asarray(SENSORS["hdl64"].elevations_deg)
    gaps = -np.diff(el)
    assert gaps[:31].mean() < 0.4 < gaps[33:].mean()
    ouster = -np.diff(np.asarray(SENSORS["os1-64"].elevations_deg))
    assert np.allclose(ouster, ouster.mean(), atol=2e-3)


def test_simulate_cli_reports_bad_options_clearly(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pinnet.cli", "simulate", "--out", str(tmp_path), "--sensor", "hdl65"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "unknown sensor 'hdl65'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "pinnet.cli", "simulate", "--out", str(tmp_path), "--style", "moon"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "unknown style 'moon'" in r.stderr


def test_simulate_cli_writes_a_fleet(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pinnet.cli", "simulate", "--out", str(tmp_path), "--robots", "2",
                        "--frames", "3", "--sensor", "vlp16", "--style", "industrial", "--world-seed", "5", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "robot1: 3 frames" in r.stdout
    assert sorted(p.name for p in (tmp_path / "robot1" / "velodyne").iterdir()) == ["000000.bin", "000001.bin", "000002.bin"]

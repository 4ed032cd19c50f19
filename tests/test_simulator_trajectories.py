"""Robot drives: revisits in both directions with lateral offsets, robots that start apart
and meet, smooth motion, and a drifting odometry that drifts as asked."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pinnet.simulator import SimulationConfig, World, plan_fleet
from pinnet.simulator.groundtruth import drift_percent, overlap_frames, path_length, revisits
from pinnet.simulator.trajectory import drifting_odometry


@pytest.fixture(scope="module")
def long_drive(town_world):
    return next(iter(plan_fleet(town_world, SimulationConfig(world_seed=3, robots=1, frames=3000)).values()))


def test_long_drive_revisits_places_in_the_same_and_the_opposite_direction(long_drive):
    r = revisits(long_drive, radius=5.0, exclude=50)
    assert r["same_direction"] > 50
    assert r["opposite_direction"] > 50


def test_revisits_come_with_lateral_offsets(long_drive):
    xyz = long_drive[:, :3, 3]
    pairs = cKDTree(xyz).query_pairs(5.0, output_type="ndarray")
    pairs = pairs[np.abs(pairs[:, 0] - pairs[:, 1]) > 50]
    # lateral offset of the revisit, measured in the first visit's frame
    rel = np.einsum("nij,nj->ni", np.linalg.inv(long_drive[pairs[:, 0]])[:, :3, :3],
                    xyz[pairs[:, 1]] - xyz[pairs[:, 0]])
    lateral = np.abs(rel[:, 1])
    assert np.median(lateral) > 0.3
    assert np.percentile(lateral, 90) > 2.0  # opposite lanes are ~3.5 m apart


def test_robots_start_at_different_places_and_their_routes_overlap():
    world = World(4, "town")
    poses = plan_fleet(world, SimulationConfig(world_seed=4, robots=3, frames=300))
    names = list(poses)
    starts = np.stack([poses[n][0, :3, 3] for n in names])
    assert np.min(np.linalg.norm(starts[:, None] - starts[None], axis=2)[np.triu_indices(3, 1)]) > 20.0
    for a in names:
        assert sum(overlap_frames(poses[a], poses[b]) for b in names if b != a) > 20, f"{a} meets nobody"


def test_motion_is_smooth_and_at_road_speeds(long_drive):
    step = np.linalg.norm(np.diff(long_drive[:, :3, 3], axis=0), axis=1)
    assert step[0] < 0.05, "robots start from rest (KISS-ICP's constant-velocity model starts at zero)"
    assert step.max() < 1.0  # < 10 m/s at 10 Hz
    assert np.abs(np.diff(step)).max() < 0.05  # bounded acceleration: < 5 m/s^2
    yaw = np.unwrap(np.arctan2(long_drive[:, 1, 0], long_drive[:, 0, 0]))
    assert np.abs(np.diff(yaw)).max() < np.deg2rad(15)
    R = long_drive[:, :3, :3]
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1, 1))
    assert 0.1 < np.degrees(np.abs(roll)).max() < 6 and np.degrees(np.abs(pitch)).max() < 6


def test_drifting_odometry_drifts_by_about_the_requested_fraction(long_drive):
    rel = np.linalg.inv(long_drive[0]) @ long_drive
    for drift in (0.005, 0.02):
        odo = drifting_odometry(rel, drift, np.random.default_rng(1))
        measured = drift_percent(odo, rel, 100.0) / 100.0
        assert drift / 3 < measured < drift * 3, (drift, measured)
    assert path_length(rel) > 1500

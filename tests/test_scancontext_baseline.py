"""Scan Context baseline on synthetic box worlds (numpy only; no simulator dependency)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pinnet.baselines import (
    ScanContext,
    ScanContextConfig,
    detect_loops,
    scan_context_descriptor,
    scan_context_distance,
    to_loop_results,
)
from pinnet.baselines.scancontext import _descriptor_sorted
from pinnet.evaluation import evaluate_loop_results

World = tuple[np.ndarray, np.ndarray, np.ndarray]
SENSOR_HEIGHT = 1.73


def make_world(rng: np.random.Generator, n_boxes: int = 40, extent: float = 120.0) -> World:
    """Random axis-aligned boxes ("buildings") on flat ground."""
    centers = rng.uniform(-extent, extent, size=(n_boxes, 2))
    half = rng.uniform(2.0, 8.0, size=(n_boxes, 2))
    heights = rng.uniform(3.0, 20.0, size=n_boxes)
    return centers, half, heights


def sample_scan(world: World, rng: np.random.Generator, xy, yaw: float, n_points: int = 12000) -> np.ndarray:
    """Points on box walls and the ground around a sensor at (xy, yaw), in the sensor frame.

    Each call samples fresh points, so two scans of one place differ like two real sweeps
    (no occlusion: Scan Context only keeps the highest point per cell anyway).
    """
    centers, half, heights = world
    n_wall = int(n_points * 0.7)
    area = 4 * (half[:, 0] + half[:, 1]) * heights
    b = rng.choice(len(centers), size=n_wall, p=area / area.sum())
    u = rng.uniform(-1, 1, n_wall)
    side = rng.integers(0, 4, n_wall)
    sign = np.where(side % 2 == 0, 1.0, -1.0)
    ox = np.where(side < 2, u * half[b, 0], sign * half[b, 0])
    oy = np.where(side < 2, sign * half[b, 1], u * half[b, 1])
    walls = np.column_stack([centers[b, 0] + ox, centers[b, 1] + oy, rng.uniform(0, 1, n_wall) * heights[b]])
    n_ground = n_points - n_wall
    rad = 80 * np.sqrt(rng.uniform(0, 1, n_ground))
    ang = rng.uniform(0, 2 * np.pi, n_ground)
    ground = np.column_stack([xy[0] + rad * np.cos(ang), xy[1] + rad * np.sin(ang), np.zeros(n_ground)])
    pts = np.concatenate([walls, ground])
    c, s = math.cos(yaw), math.sin(yaw)
    local = (pts[:, :2] - np.asarray(xy, dtype=np.float64)) @ np.array([[c, -s], [s, c]])  # R^T (p - xy)
    return np.column_stack([local, pts[:, 2] - SENSOR_HEIGHT, rng.uniform(0, 1, len(pts))])  # x y z i


def _rotate(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    out = points.copy()
    out[:, :2] = points[:, :2] @ np.array([[c, s], [-s, c]])  # R(yaw) p
    return out


def _yaw_gap_deg(a: float, b: float) -> float:
    return abs(math.degrees(math.atan2(math.sin(a - b), math.cos(a - b))))


def test_descriptor_cells_hold_max_height_with_lidar_offset():
    cfg = ScanContextConfig()
    th = 0.5  # rad -> sector floor(0.5 / (2 pi / 60)) = 4 ; r = 10 m -> ring floor(10 / 4) = 2
    pts = np.array([
        [10 * math.cos(th), 10 * math.sin(th), 1.0],
        [10 * math.cos(th), 10 * math.sin(th), -0.5],  # lower point in the same cell
        [0.0, -79.0, -5.0],  # below -lidar_height: clipped to 0 (stays "empty")
        [85.0, 0.0, 3.0],  # beyond max_radius: dropped
        [np.nan, 0.0, 0.0],
    ])
    desc = scan_context_descriptor(pts, cfg)
    assert desc.shape == (20, 60)
    assert desc[2, 4] == pytest.approx(1.0 + cfg.lidar_height)
    assert np.count_nonzero(desc) == 1 and desc.min() == 0.0


def test_maximum_at_and_sort_binning_agree():
    rng = np.random.default_rng(0)
    pts = sample_scan(make_world(rng), rng, (0, 0), 0.3, n_points=20000)
    np.testing.assert_array_equal(scan_context_descriptor(pts), _descriptor_sorted(pts))


@pytest.mark.parametrize("k_sectors", [0, 7, 15, 31, 59])
def test_same_scan_rotated_by_whole_sectors_has_zero_distance_and_exact_yaw(k_sectors):
    rng = np.random.default_rng(1)
    pts = sample_scan(make_world(rng), rng, (0, 0), 0.0)
    yaw = k_sectors * 2 * math.pi / 60
    d, shift = scan_context_distance(scan_context_descriptor(_rotate(pts, yaw)), scan_context_descriptor(pts))
    assert d[0] == pytest.approx(0.0, abs=1e-9)
    sc = ScanContext(ScanContextConfig(exclude=0))
    sc.add(sc.describe(pts))
    idx, dist, yaw_est = sc.query(sc.describe(_rotate(pts, yaw)))
    assert idx == 0 and dist == pytest.approx(0.0, abs=1e-9)
    # Query points are the match's rotated by +yaw, so match-from-query is a rotation by -yaw.
    assert _yaw_gap_deg(yaw_est, -yaw) < 1e-6


@pytest.mark.parametrize("yaw_deg", [37.0, -100.0, 174.0, 3.0])
def test_rotated_scan_yaw_is_found_within_one_sector(yaw_deg):
    rng = np.random.default_rng(2)
    world = make_world(rng)
    ref = sample_scan(world, rng, (0, 0), 0.0)
    other = sample_scan(make_world(np.random.default_rng(99)), rng, (0, 0), 0.0)
    sc = ScanContext(ScanContextConfig(exclude=0))
    sc.add(sc.describe(other))
    sc.add(sc.describe(ref))
    # A fresh sweep from 0.4 m away, sensor turned by yaw: match-from-query yaw is +yaw.
    query = sample_scan(world, rng, (0.3, 0.25), math.radians(yaw_deg))
    idx, dist, yaw_est = sc.query(sc.describe(query))
    assert idx == 1
    assert _yaw_gap_deg(yaw_est, math.radians(yaw_deg)) <= 6.0
    assert dist < scan_context_distance(sc.describe(query), sc.describe(other))[0][0]


@pytest.mark.parametrize("ring_key", ["mean", "occupancy"])
def test_revisit_is_found_among_random_other_scans(ring_key):
    rng = np.random.default_rng(3)
    world = make_world(rng)
    yaws = rng.uniform(-math.pi, math.pi, 20)
    scans = [sample_scan(world, rng, (8.0 * k - 80, 0.0), yaws[k]) for k in range(20)]
    scans += [sample_scan(make_world(rng), rng, (0.0, 0.0), rng.uniform(-3, 3)) for _ in range(60)]
    query_yaw = yaws[5] + math.radians(50.0)
    scans.append(sample_scan(world, rng, (8.0 * 5 - 80 + 0.7, 0.4), query_yaw))
    results = detect_loops(scans, ScanContextConfig(ring_key=ring_key))
    last = results[-1]
    assert last.query == 80 and last.match == 5
    assert _yaw_gap_deg(last.yaw_rad, query_yaw - yaws[5]) <= 6.0
    # Frames 0..50 have nothing searchable.
    assert all(r.match is None and math.isinf(r.distance) for r in results[:51])
    assert all(r.match is not None and r.match < r.query - 50 for r in results[51:])


def test_exclusion_window_hides_recent_frames():
    rng = np.random.default_rng(4)
    world = make_world(rng)
    place = (10.0, -5.0)
    sc = ScanContext()
    for i in range(60):
        pts = sample_scan(world, rng, place, 0.0) if i == 30 else sample_scan(make_world(rng), rng, (0, 0), 0.0)
        sc.add(sc.describe(pts))
    query = sc.describe(sample_scan(world, rng, place, 0.2))
    idx, _, _ = sc.query(query)  # default exclude 50: only frames 0..9 searchable
    assert idx is not None and idx < 10
    assert sc.query(query, exclude_last=20)[0] == 30
    assert sc.query(query, exclude_last=60) == (None, math.inf, 0.0)


def test_faiss_and_numpy_key_indexes_agree():
    rng = np.random.default_rng(5)
    worlds = [make_world(rng) for _ in range(4)]
    descs = [scan_context_descriptor(sample_scan(worlds[i % 4], rng, (rng.uniform(-20, 20), 0), rng.uniform(-3, 3)))
             for i in range(40)]
    a = ScanContext(ScanContextConfig(exclude=5, key_index="faiss"))
    b = ScanContext(ScanContextConfig(exclude=5, key_index="numpy"))
    for d in descs:
        ra, rb = a.query(d), b.query(d)
        assert ra[0] == rb[0]
        assert ra[1] == pytest.approx(rb[1])
        a.add(d)
        b.add(d)


def test_detected_loops_evaluate_well_on_an_out_and_back_drive():
    # Drive 60 frames east (3 m apart), then drive back 1 m to the side facing west; the
    # return leg revisits the outbound frames (beyond the 50-frame exclusion).
    rng = np.random.default_rng(6)
    world = make_world(rng, n_boxes=60)
    xy = [(3.0 * k - 90, 0.0) for k in range(60)] + [(3.0 * (59 - k) - 90, 1.0) for k in range(60)]
    yaw = [0.0] * 60 + [math.pi] * 60
    scans = [sample_scan(world, rng, p, y) for p, y in zip(xy, yaw)]
    poses = np.tile(np.eye(4), (120, 1, 1))
    poses[:, :2, 3] = xy
    curve = evaluate_loop_results(to_loop_results(detect_loops(scans)), poses)
    assert curve.num_positives > 30
    assert curve.f1max > 0.9 and curve.ap > 0.9


def test_config_is_validated():
    with pytest.raises(ValueError, match="candidates"):
        ScanContextConfig(candidates=0)
    with pytest.raises(ValueError, match="descriptor must be"):
        ScanContext().add(np.zeros((10, 10)))

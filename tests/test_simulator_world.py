"""The procedural worlds: deterministic, varied by style, obstacle-free where robots drive,
and not frozen in time."""

import numpy as np
import pytest

from pinnet.simulator import STYLES, SimulationConfig, World, plan_fleet, sensor_profile
from pinnet.simulator.lidar import LidarSimulator


def test_same_seed_builds_the_same_world_and_another_seed_does_not():
    a, b, c = World(5, "town"), World(5, "town"), World(6, "town")
    va, fa, ra = a.batches["building"].arrays()
    vb, fb, rb = b.batches["building"].arrays()
    assert np.array_equal(va, vb) and np.array_equal(fa, fb) and np.array_equal(ra, rb)
    vc, _, _ = c.batches["building"].arrays()
    assert va.shape != vc.shape or not np.allclose(va, vc)


@pytest.mark.parametrize("style", STYLES)
def test_every_style_has_streets_dead_ends_and_its_own_kind_of_objects(style):
    w = World(21, style)
    info = w.describe()
    assert info["streets"] >= 10 and info["dead_ends"] >= 1
    tris = info["triangles"]
    assert tris["ground"] > 0 and tris["vegetation"] > 0 and tris["pole"] > 0
    if style == "industrial":
        assert tris["container"] > 0 and tris["tank"] > 0
    if style == "campus":
        assert tris["vegetation"] > 3 * tris.get("building", 0)
    if style == "town":
        assert tris["building"] > 12 * 100  # well over a hundred buildings


def test_curved_streets_exist_in_a_town(town_world):
    # a straight polyline has zero deviation from its chord
    dev = []
    for p in town_world.roads.polylines:
        chord = p[-1] - p[0]
        n = np.array([-chord[1], chord[0]]) / np.linalg.norm(chord)
        dev.append(np.abs((p - p[0]) @ n).max())
    assert (np.asarray(dev) > 2.0).sum() >= 3


@pytest.mark.parametrize("style,seed", [("town", 31), ("campus", 32), ("industrial", 33)])
def test_no_static_obstacle_near_any_sensor_position(style, seed):
    """A sensor inside a box yields garbage: every pose of every robot keeps clear of all
    static geometry (the ground is 1.73 m below, so 1.2 m clearance means nothing else is near)."""
    w = World(seed, style)
    poses = plan_fleet(w, SimulationConfig(world_seed=seed, style=style, robots=3, frames=600))
    lidar = LidarSimulator(w, sensor_profile("vlp16"))
    for name, p in poses.items():
        d = lidar.static_distance(p[:, :3, 3])
        assert d.min() > 1.2, f"{name} passes {d.min():.2f} m from an obstacle at frame {int(d.argmin())}"


def _boxes_covering(dyn, xy: np.ndarray) -> np.ndarray:  # noqa: ANN001
    """Which of a scene's boxes have a footprint (plus 0.5 m) around the point ``xy``."""
    rel = xy - dyn.centers[:, :2]
    c, s = np.cos(-dyn.yaws), np.sin(-dyn.yaws)
    local = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], 1)
    return np.all(np.abs(local) < dyn.sizes[:, :2] / 2 + 0.5, axis=1)


def test_no_movable_object_overlaps_the_sensor(town_world):
    poses = next(iter(plan_fleet(town_world, SimulationConfig(world_seed=3, robots=1, frames=400)).values()))
    for i in range(0, len(poses), 10):
        xy = poses[i, :2, 3]
        dyn = town_world.dynamic_at(i / 10.0, xy, 120.0)
        assert not _boxes_covering(dyn, xy).any(), f"frame {i}: a movable object covers the sensor"


def test_a_parked_car_where_the_robot_drives_is_left_out_and_the_scan_is_not_empty():
    """World 295 (campus): robot 2 drives through a parking slot around frame 282; with the car
    there the sensor sat inside it and its HDL-64 scan came back empty."""
    w = World(295, "campus")
    poses = list(plan_fleet(w, SimulationConfig(world_seed=295, style="campus", robots=3, frames=300,
                                                sensor="hdl64")).values())[2]
    T, t = poses[282], 282 / 10.0
    slots, keys = w.parking.occupied(t)
    from pinnet.simulator.traffic import cars_covering

    parked_here = cars_covering(T[:2, 3], w.parking.xy[slots], w.parking.yaw[slots], keys, w.seed, margin=0.5)
    assert parked_here.any()          # the slot is occupied at that moment ...
    assert not _boxes_covering(w.dynamic_at(t, T[:2, 3], 120.0), T[:2, 3]).any()   # ... but not around the robot
    scan = LidarSimulator(w, sensor_profile("hdl64")).scan(T, t, 282, np.random.default_rng(0))
    assert len(scan) > 50_000


def test_parked_cars_differ_between_visits_and_traffic_moves(town_world):
    slots_t0, keys_t0 = town_world.parking.occupied(0.0)
    slots_t1, keys_t1 = town_world.parking.occupied(120.0)
    assert len(slots_t0) > 20
    same = len(np.intersect1d(keys_t0, keys_t1))
    assert same < 0.8 * len(keys_t0), "most parked cars should change over two minutes"
    assert same > 0, "some cars stay parked for a while"
    v0, _ = town_world.vehicles.state(0.0)
    v1, _ = town_world.vehicles.state(1.0)
    moved = np.linalg.norm(v1 - v0, axis=1)
    assert np.all((moved > 2.0) & (moved < 15.0))
    p0, _ = town_world.pedestrians.state(0.0)
    p1, _ = town_world.pedestrians.state(2.0)
    assert np.all(np.linalg.norm(p1 - p0, axis=1) > 0.5)


def test_vegetation_is_partly_see_through(town_world):
    """Rays aimed at tree canopies from the street: some hit leaves, some pass through gaps."""
    circles = np.concatenate(town_world.footprints.circles["tree"])
    lidar = LidarSimulator(town_world, sensor_profile("vlp16"))
    hits, total = 0, 0
    for cx, cy, r in circles[:40]:
        z = town_world.ground_height(np.array([[cx, cy]]))[0]
        # horizontal rays through the canopy centre height, from 30 m away, on a vertical fan
        origin = np.array([cx - 30.0, cy, z + 5.5])
        dy = np.linspace(-0.6 * r, 0.6 * r, 9)
        dz = np.linspace(-0.5, 1.5, 9)
        gy, gz = np.meshgrid(dy, dz)
        target = np.stack([np.full(gy.size, cx), cy + gy.ravel(), z + 5.5 + gz.ravel()], 1)
        d = target - origin
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rays = np.c_[np.repeat(origin[None], len(d), 0), d].astype(np.float32)
        t, _, _ = lidar.static.cast(rays)
        near_tree = np.abs(t - 30.0) < r + 1.0
        hits += int(near_tree.sum())
        total += len(t)
    assert 0.1 * total < hits < 0.95 * total

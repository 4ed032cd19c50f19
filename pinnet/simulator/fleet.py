"""Simulate a fleet: plan every robot's drive through one world, cast its scans, and write
one KITTI-layout sequence per robot plus world.json, a top-down picture and a summary."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .groundtruth import drift_percent, overlap_frames, path_length, revisits
from .sensors import sensor_profile
from .styles import STYLES
from .trajectory import drifting_odometry, lane_path, plan_route, poses_along, sample_times, speed_profile
from .world import World

SCHEMA = "pinnet-sim/1"


@dataclass
class SimulationConfig:
    world_seed: int = 0
    style: str = "town"
    robots: int = 3
    frames: int = 300
    sensor: str = "os1-64"
    mount_height: float = 1.73          # metres above the road (KITTI's HDL-64E sits at 1.73 m)
    lane_jitter: float = 0.6            # +- metres of lateral offset per street traversal
    odometry_drift: float = 0.0         # > 0 also writes odometry.txt drifting by about this fraction
    route_length: float = 4000.0        # planned route; long enough that --frames only cuts it
    robot_names: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if self.style not in STYLES:
            raise ValueError(f"unknown style {self.style!r}; choose one of {', '.join(STYLES)}")
        sensor_profile(self.sensor)
        if self.robots < 1 or self.frames < 2:
            raise ValueError("need at least one robot and two frames")
        if self.robot_names and len(self.robot_names) != self.robots:
            raise ValueError(f"{len(self.robot_names)} robot names for {self.robots} robots")
        if not 0.0 <= self.odometry_drift < 0.5:
            raise ValueError("odometry_drift is a fraction of distance, e.g. 0.01 for 1 %")

    def names(self) -> list[str]:
        return self.robot_names or [f"robot{k}" for k in range(self.robots)]


def _rng(*keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(list(keys)))


def _start_nodes(world: World, count: int, rng: np.random.Generator, drive: float) -> list[int]:
    """Different junctions for each robot, a quarter to two thirds of a run's expected
    distance `drive` (by road, at least 30 m) from the first robot's start: apart, yet near
    enough that even short runs overlap."""
    pool = np.flatnonzero(world.roads.degree >= 2)
    first = int(rng.choice(pool))
    dist = world.roads.distances_from(first)
    lo, hi = max(30.0, 0.25 * drive), max(90.0, 0.67 * drive)
    near = [int(n) for n in rng.permutation(pool) if lo <= dist[n] <= hi]
    rest = [int(n) for n in rng.permutation(np.arange(len(world.roads.nodes))) if n != first and n not in near]
    chosen = [first] + (near + rest)[: count - 1]
    if len(chosen) < count:
        raise ValueError(f"this world has only {len(chosen)} junctions for {count} robots")
    return chosen


def plan_fleet(world: World, cfg: SimulationConfig) -> dict[str, np.ndarray]:
    """World-frame ground-truth poses (frames, 4, 4) per robot. Later robots are steered,
    some of the time, back to junctions earlier robots drove through, so routes overlap."""
    sensor = sensor_profile(cfg.sensor)
    drive = np.mean(world.style.robot_speed) * 0.85 * cfg.frames / sensor.rate_hz
    starts = _start_nodes(world, cfg.robots, _rng(cfg.world_seed, 1), drive)
    shared: list[list[int]] = []
    out: dict[str, np.ndarray] = {}
    for k, name in enumerate(cfg.names()):
        rng = _rng(cfg.world_seed, 2, k)
        v_max = rng.uniform(*world.style.robot_speed)
        length = cfg.route_length
        while True:
            route = plan_route(world.roads, rng, starts[k], length, shared)
            path = lane_path(world.roads, route, rng, lane=world.roads.half_width * 0.35, jitter=cfg.lane_jitter)
            s = sample_times(speed_profile(path, v_max), cfg.frames, sensor.rate_hz)
            if s is not None:
                break
            length *= 2  # a very long run: plan further (same seed, so the start is unchanged)
            rng = _rng(cfg.world_seed, 2, k)
            v_max = rng.uniform(*world.style.robot_speed)
        poses = poses_along(path, s, world.ground_height, world.terrain.gradient, cfg.mount_height, rng,
                            sensor.rate_hz)
        out[name] = poses
        driven = s[-1]
        arc = np.r_[0.0, np.cumsum([world.roads.lengths[world.roads.edge_between(a, b)]
                                    for a, b in zip(route[:-1], route[1:])])]
        shared.append([n for n, a in zip(route, arc) if a <= driven])
    return out


def simulate(cfg: SimulationConfig, out: Path, progress: bool = True) -> dict:
    """Write the fleet's sequences under `out`; returns the summary (also out/summary.json)."""
    from pinnet.datasets import KittiWriter, write_kitti_poses

    from .lidar import LidarSimulator
    from .render import render_world

    cfg.validate()
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    world = World(cfg.world_seed, cfg.style)
    sensor = sensor_profile(cfg.sensor)
    lidar = LidarSimulator(world, sensor)
    trajectories = plan_fleet(world, cfg)
    t_world = time.perf_counter() - t_start

    bar = None
    if progress:
        from pinnet.progress import progress_bar

        bar = progress_bar(cfg.robots * cfg.frames, "simulating", "scan")
    scan_times, points, robots_meta = [], [], []
    for k, (name, poses) in enumerate(trajectories.items()):
        start = poses[0]
        rel = np.linalg.inv(start) @ poses
        with KittiWriter(out / name, overwrite=True) as writer:
            for i in range(len(poses)):
                t0 = time.perf_counter()
                scan = lidar.scan(poses[i], i / sensor.rate_hz, i, _rng(cfg.world_seed, 3, k, i))
                scan_times.append(time.perf_counter() - t0)
                points.append(len(scan))
                writer.add(scan, rel[i], i / sensor.rate_hz)
                if bar is not None:
                    bar.update(1)
        meta = {"name": name, "frames": len(poses), "start_pose_world": start.round(9).tolist(),
                "length_m": round(path_length(poses), 2),
                "mean_speed_mps": round(path_length(poses) / (len(poses) / sensor.rate_hz), 2),
                "revisits": revisits(poses)}
        if cfg.odometry_drift > 0:
            odo = drifting_odometry(rel, cfg.odometry_drift, _rng(cfg.world_seed, 4, k))
            write_kitti_poses(out / name / "odometry.txt", odo)
            meta["odometry_drift_percent_per_100m"] = round(drift_percent(odo, rel, 100.0), 3)
            meta["odometry_end_error_m"] = round(float(np.linalg.norm(odo[-1, :3, 3] - rel[-1, :3, 3])), 3)
        robots_meta.append(meta)
    if bar is not None:
        bar.close()

    names = list(trajectories)
    overlaps = {f"{a}->{b}": overlap_frames(trajectories[a], trajectories[b])
                for a in names for b in names if a != b}
    world_info = {"schema": SCHEMA, "seed": cfg.world_seed, "style": cfg.style, "sensor": sensor.to_dict(),
                  "rate_hz": sensor.rate_hz, "mount_height": cfg.mount_height, "config": asdict(cfg),
                  "robots": robots_meta, "world": world.describe(),
                  "frames_note": "poses.txt is lidar-frame, relative to each robot's first scan (KITTI); "
                                 "start_pose_world places that first scan in the world frame."}
    (out / "world.json").write_text(json.dumps(world_info, indent=1))
    render_world(world, trajectories, out / "world.png",
                 title=f"{cfg.style} world, seed {cfg.world_seed}, {cfg.robots} robots x {cfg.frames} frames "
                       f"({cfg.sensor})")
    st = np.asarray(scan_times)
    summary = {
        "out": str(out), "style": cfg.style, "world_seed": cfg.world_seed, "sensor": cfg.sensor,
        "robots": {m["name"]: {key: m[key] for key in m if key != "start_pose_world"} for m in robots_meta},
        "inter_robot_overlap_frames": overlaps,
        "points_per_scan_mean": int(np.mean(points)),
        "scan_time_ms": {"median": round(float(np.median(st)) * 1e3, 1), "p90": round(float(np.percentile(st, 90)) * 1e3, 1)},
        "world_build_s": round(t_world, 2),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary

"""Scans cast along one simulated robot's drive per world, with the drive's poses.

Styles and sensors are cycled over the worlds like ``make-pairs`` does (town / campus /
industrial, hdl64 / os1-64 / vlp16), so "world k of a list" means the same thing for the wire
codec (``pinnet fit-codec``) and for the benches that draw scans of training or validation
worlds. Evaluation worlds (200-399) are refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pinnet.progress import progress_bar
from pinnet.training.splits import EVALUATION_SEEDS

__all__ = ["CYCLED_SENSORS", "CYCLED_STYLES", "Drive", "drive_scans"]

CYCLED_STYLES = ("town", "campus", "industrial")
CYCLED_SENSORS = ("hdl64", "os1-64", "vlp16")


@dataclass
class Drive:
    seed: int
    style: str
    sensor: str
    frames: list[int] = field(default_factory=list)          # frame index of each scan
    poses: list[np.ndarray] = field(default_factory=list)    # (4, 4) world-from-sensor
    scans: list[np.ndarray] = field(default_factory=list)    # (N, 4) sensor frame


def drive_scans(seeds: list[int], frames: int = 600, every: int = 3, desc: str = "casting scans") -> list[Drive]:
    """One robot per world, every ``every``-th of ``frames`` frames (a progress bar on stderr)."""
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    if set(seeds) & set(EVALUATION_SEEDS):
        raise ValueError(f"world seeds {sorted(set(seeds) & set(EVALUATION_SEEDS))} are evaluation worlds")
    drives = []
    bar = progress_bar(len(seeds) * len(range(0, frames, every)), desc, "scan")
    for k, seed in enumerate(seeds):
        drive = Drive(seed, CYCLED_STYLES[k % 3], CYCLED_SENSORS[k % 3])
        world = World(seed, drive.style)
        poses = next(iter(plan_fleet(world, SimulationConfig(world_seed=seed, style=drive.style, robots=1,
                                                             frames=frames, sensor=drive.sensor)).values()))
        prof = sensor_profile(drive.sensor)
        lidar = LidarSimulator(world, prof)
        for f in range(0, len(poses), every):
            drive.frames.append(f)
            drive.poses.append(np.asarray(poses[f], np.float64))
            drive.scans.append(lidar.scan(poses[f], f / prof.rate_hz, f, np.random.default_rng([seed, 3, 0, f])))
            bar.update(1)
        drives.append(drive)
    bar.close()
    return drives

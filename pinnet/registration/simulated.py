"""Scan pairs with exact ground truth from the procedural LiDAR simulator, for tuning,
tests and benchmarks of registration and verification.

World seeds 100-199 are for validation/tuning and 200-399 for held-out evaluation (the
project's rule); nothing here enforces it, the callers pick the seeds.

Loop pairs ("true candidates") are two scans whose sensors lie within ``loop_radius`` (5 m,
the paper's positive radius) and that are not temporally adjacent: different robots, or one
robot more than ``min_frame_gap`` frames apart. "Different places" are pairs more than
``false_min_distance`` apart. The simulated scans have no motion distortion, so the relative
pose ``inv(P_target) @ P_source`` is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ScanPair:
    source: np.ndarray      # (N, 4) float32 scan in its own sensor frame
    target: np.ndarray      # (M, 4) float32
    T_gt: np.ndarray        # (4, 4) target-from-source
    distance: float         # m between the two sensor positions
    is_loop: bool           # distance <= loop_radius
    key: tuple[int, int, int, int, int]  # (world_seed, source robot, frame, target robot, frame)
    T_world_source: np.ndarray  # (4, 4) sensor poses in the world
    T_world_target: np.ndarray


def simulated_pairs(world_seed: int, *, sensor: str = "hdl64", style: str = "town", true_pairs: int = 10,
                    false_pairs: int = 10, loop_radius: float = 5.0, false_min_distance: float = 30.0,
                    robots: int = 3, frames: int = 300, min_frame_gap: int = 50,
                    sample_seed: int = 0) -> list[ScanPair]:
    """``true_pairs`` loop pairs then ``false_pairs`` different-place pairs from one world.

    Fewer come back when the world has fewer such pairs. Scans are cast on demand and shared
    between pairs; a 64-beam scan costs ~40-60 ms, building the world ~1 s.
    """
    from pinnet.simulator import SimulationConfig, World, plan_fleet, sensor_profile
    from pinnet.simulator.lidar import LidarSimulator

    world = World(world_seed, style)
    prof = sensor_profile(sensor)
    cfg = SimulationConfig(world_seed=world_seed, style=style, robots=robots, frames=frames, sensor=sensor)
    poses = plan_fleet(world, cfg)
    lidar = LidarSimulator(world, prof)
    P = np.concatenate(list(poses.values()))
    robot = np.concatenate([np.full(len(p), k) for k, p in enumerate(poses.values())])
    frame = np.concatenate([np.arange(len(p)) for p in poses.values()])
    xyz = P[:, :3, 3]
    rng = np.random.default_rng([world_seed, 0x5EED, sample_seed])

    i, j = np.triu_indices(len(P), 1)
    d = np.linalg.norm(xyz[i] - xyz[j], axis=1)
    apart = (robot[i] != robot[j]) | (np.abs(frame[i] - frame[j]) > min_frame_gap)
    loops = np.flatnonzero(apart & (d <= loop_radius))
    far = np.flatnonzero(d > false_min_distance)
    pick = np.r_[rng.permutation(loops)[:true_pairs], rng.choice(far, min(false_pairs, len(far)), replace=False)]

    cache: dict[int, np.ndarray] = {}

    def scan(k: int) -> np.ndarray:
        if k not in cache:
            t = frame[k] / prof.rate_hz
            cache[k] = lidar.scan(P[k], t, int(frame[k]), np.random.default_rng([world_seed, 3, int(robot[k]),
                                                                                 int(frame[k])]))
        return cache[k]

    out = []
    for p in pick:
        # Random source/target order so the pose is not always "later from earlier".
        a, b = (i[p], j[p]) if rng.random() < 0.5 else (j[p], i[p])
        out.append(ScanPair(scan(a), scan(b), np.linalg.inv(P[b]) @ P[a], float(d[p]), bool(d[p] <= loop_radius),
                            (int(world_seed), int(robot[a]), int(frame[a]), int(robot[b]), int(frame[b])), P[a], P[b]))
    return out

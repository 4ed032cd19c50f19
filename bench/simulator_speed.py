"""Benchmark: time to simulate one scan per sensor profile (median and p90 over a drive).

Run: .venv/bin/python bench/simulator_speed.py [--frames 60] [--style town] [--world-seed 1]
Prints a table; the README quotes its output. Timings include ray generation, both casts
(static world and the per-scan scene of movable objects) and the noise/dropout model.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--style", default="town")
    ap.add_argument("--world-seed", type=int, default=1)
    args = ap.parse_args()

    from pinnet.simulator import SENSORS, SimulationConfig, World, plan_fleet
    from pinnet.simulator.lidar import LidarSimulator

    t0 = time.perf_counter()
    world = World(args.world_seed, args.style)
    t_world = time.perf_counter() - t0
    poses = next(iter(plan_fleet(world, SimulationConfig(world_seed=args.world_seed, style=args.style, robots=1,
                                                         frames=args.frames)).values()))
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"world {args.style} seed {args.world_seed} built in {t_world:.2f} s, "
          f"{sum(world.describe()['triangles'].values())} static triangles")
    print(f"{'sensor':14s} {'rays':>7s} {'points':>7s} {'median ms':>10s} {'p90 ms':>8s}")
    for name, sensor in SENSORS.items():
        lidar = LidarSimulator(world, sensor)
        lidar.scan(poses[0], 0.0, 0, np.random.default_rng(0))  # first cast builds the BVH
        times, pts = [], []
        for i, T in enumerate(poses):
            rng = np.random.default_rng(i)
            t = time.perf_counter()
            scan = lidar.scan(T, i / sensor.rate_hz, i, rng)
            times.append(time.perf_counter() - t)
            pts.append(len(scan))
        rays = len(sensor.directions(0, np.random.default_rng(0)))
        ms = np.asarray(times) * 1e3
        print(f"{name:14s} {rays:7d} {int(np.mean(pts)):7d} {np.median(ms):10.1f} {np.percentile(ms, 90):8.1f}")


if __name__ == "__main__":
    main()

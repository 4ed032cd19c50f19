"""Frames made side by side against one after the other: what ``pinnet.batch.ahead`` buys the
batch tools (``register-pairs``, ``detect-loops``) with PinNet on a 2-core machine.

    .venv/bin/python bench/frames_at_once.py [--sensor vlp16] [--scans 24] [--threads 2]
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/frames_at_once.py ...

Per pair of scans, alternately (a burst of load from other tenants hits both alike): (a) one
after the other, each described on ``--threads`` torch threads -- the batch tools before
2026-12-25 --, and (b) side by side, ``--threads`` scans at once on one thread each; with and
without the dense-cloud preparation GICP needs (``prepare_cloud``), as a frame of
``register-pairs`` is both. Prints ms per pair (medians) and checks that both ways give
bit-identical descriptions. Scans: the real KITTI HDL-64E ones (``--sensor kitti``) or
simulated ones of validation worlds 160-162 (``--sensor vlp16|hdl64``); shipped weights.
The OpenMP wait policy is fixed when torch loads, so run once per policy. About a minute.

``--peer`` also times the open3d FPFH + RANSAC + ICP peer on the same scans taken as pairs,
before PinNet has run in the process and after (does PinNet's idle thread pool slow the peer in
a same-process comparison?). 2026-12-25, 12 VLP-16 pairs: this script once per policy, default
335 -> 297 ms and ``OMP_WAIT_POLICY=PASSIVE`` 307 -> 367 ms; an earlier throwaway script on 12
other pairs of the same worlds, 330 -> 413 and 305 -> 308 ms. No effect beyond this machine's
noise either way, and the peer no slower with PASSIVE.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.batch.ahead import ahead  # noqa: E402
from pinnet.batch.describers import make_describer  # noqa: E402
from pinnet.datasets import load_scan  # noqa: E402
from pinnet.registration import RegistrationConfig, prepare_cloud  # noqa: E402

KITTI = Path(__file__).resolve().parents[2] / "shared/data/real/kitti_hdl64_consecutive"


def scans_of(sensor: str, count: int) -> list[np.ndarray]:
    if sensor == "kitti":
        files = sorted(KITTI.glob("*.bin"))
        if not files:
            sys.exit(f"no .bin scans in {KITTI}")
        return [load_scan(f) for f in files]
    from pinnet.registration.simulated import simulated_pairs
    from pinnet.registration.tuning import STYLES

    out: list[np.ndarray] = []
    for seed in (160, 161, 162):   # validation worlds
        for p in simulated_pairs(seed, sensor=sensor, style=STYLES[seed % 3], true_pairs=count // 6 + 1,
                                 false_pairs=0, loop_radius=20.0):
            out += [p.source, p.target]
    return out[:count]


def peer_ms(scans: list[np.ndarray]) -> float:
    from pinnet.describers import fpfh_ransac_icp

    times = []
    for a, b in zip(scans[::2], scans[1::2]):
        t = time.perf_counter()
        fpfh_ransac_icp(a, b)
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sensor", default="vlp16", help="kitti (real HDL-64E scans) or a simulated sensor")
    ap.add_argument("--scans", type=int, default=24, help="simulated scans (kitti: all of them)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=2)
    ap.add_argument("--peer", action="store_true", help="also time the open3d peer before and after PinNet runs")
    args = ap.parse_args()
    scans = scans_of(args.sensor, args.scans)
    peer_before = peer_ms(scans) if args.peer else None
    local = make_describer("pinnet", None, args.threads)
    voxel = RegistrationConfig().gicp.voxel
    k = local.frames_at_once

    def one_after_the_other(group, prepare):  # noqa: ANN001, ANN202
        return [(local.describe(s), prepare_cloud(s, voxel) if prepare else None) for s in group]

    def side_by_side(group, prepare):  # noqa: ANN001, ANN202
        def frame(s):  # noqa: ANN001, ANN202
            return local.describe(s, side_by_side=True), prepare_cloud(s, voxel) if prepare else None
        return [f.result() for _, f in ahead(group, frame, k)]

    groups = [scans[i:i + k] for i in range(0, len(scans) - k + 1, k)]
    ways = {"one after the other": one_after_the_other, "side by side": side_by_side}
    times = {(w, p): [] for w in ways for p in (False, True)}
    same = True
    for w in ways.values():   # warm-up: first-call allocations, cached embedding grids
        w(groups[0], True)
    for _ in range(args.reps):
        for g in groups:
            for prepare in (False, True):
                outs = {}
                for name, way in ways.items():
                    t = time.perf_counter()
                    outs[name] = way(g, prepare)
                    times[(name, prepare)].append((time.perf_counter() - t) * 1e3)
                a, b = outs.values()
                same &= all(np.array_equal(x[0].descriptors, y[0].descriptors)
                            and np.array_equal(x[0].keypoints, y[0].keypoints) for x, y in zip(a, b))
    print(f"# {len(groups)} groups of {k} {args.sensor} scans x {args.reps}, --threads {args.threads}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(default)')}\n")
    print(f"| ms per {k} scans (median) | describe | describe + prepare_cloud |")
    print("|---|---|---|")
    for name in ways:
        print(f"| {name} | {statistics.median(times[(name, False)]):.1f} | "
              f"{statistics.median(times[(name, True)]):.1f} |")
    ratio = [statistics.median(times[("side by side", p)]) / statistics.median(times[("one after the other", p)])
             for p in (False, True)]
    print(f"\nside by side / one after the other: {ratio[0]:.2f} (describe), {ratio[1]:.2f} (with prepare); "
          f"descriptions identical: {same}")
    if peer_before is not None:
        print(f"\nopen3d peer, ms per pair (median): {peer_before:.1f} before PinNet ran in this process, "
              f"{peer_ms(scans):.1f} after")


if __name__ == "__main__":
    main()

"""Speed of ``PinNet.describe`` on the real KITTI HDL-64E scans, per stage, for the ``cpu`` and
``paper`` presets (random weights: the cost does not depend on the weights).

    .venv/bin/python bench/describe_speed.py [--scans DIR] [--reps 4] [--threads 2]

Prints a markdown table: median (min) ms per stage over scans x repetitions. The presets run
alternately on the same scan, so a burst of load from the other tenants of this shared
machine hits both alike; a 512 x 512 matmul "contention probe" (~2.5 ms on a quiet 2-core
machine) is printed before and after, so that a noisy run can be recognised and rerun.
Target: ``cpu`` <= 150 ms per scan on 2 threads. Finishes in about a minute.

OpenMP wait policy (set it in the environment; it cannot change once torch has loaded):
torch and pykdtree each bring a libgomp whose idle threads spin for a while before sleeping
(the default). Measured side by side on this 2-core VM, cpu preset, 2 threads (median (min) ms):

                                    default           OMP_WAIT_POLICY=PASSIVE   1 thread
    quiet machine (probe ~1.5 ms)   86-112 (72-101)   169-176 (139-142)         154-170 (136-144)
    both cores busy with others     745-4767          221-518

so the 150 ms target holds with the default policy on cores the robot does not share; where
the cores are shared, OMP_WAIT_POLICY=PASSIVE avoids the collapse at the price of ~70 ms.

Stages: preprocess (crop, numpy -> torch), pyramid (voxel levels, k-d trees, neighbour
indices: pinnet.ops), backbone (KPConv-FPN), keypoints (detection + saliency), covariances
(20-NN covariances/normals of the keypoints), transformer (pair geometry + look-up plan, then
the attention layers; the two parts are also shown), describe (wall time of the whole call,
including the conversion to the numpy Description).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.datasets import load_scan  # noqa: E402
from pinnet.model import PinNet, PinNetConfig  # noqa: E402

DEFAULT_SCANS = Path(__file__).resolve().parents[2] / "shared/data/real/kitti_hdl64_consecutive"
STAGES = ["preprocess", "pyramid", "backbone", "keypoints", "covariances", "transformer",
          "  geometry + plan", "  attention layers", "describe"]
TARGET_MS = 150.0


def contention_probe() -> float:
    a = torch.randn(512, 512)
    for _ in range(3):
        a @ a
    samples = []
    for _ in range(21):
        t = time.perf_counter()
        a @ a
        samples.append((time.perf_counter() - t) * 1e3)
    return statistics.median(samples)


def describe_once(net: PinNet, scan: np.ndarray) -> dict[str, float]:
    t = time.perf_counter()
    out = net.describe_output(scan)
    out.to_description()
    wall = (time.perf_counter() - t) * 1e3
    tm = out.timings_ms
    return {
        "preprocess": tm["preprocess"], "pyramid": tm["pyramid"], "backbone": tm["backbone"],
        "keypoints": tm["keypoints"], "covariances": tm["covariances"], "transformer": tm["transformer"],
        "  geometry + plan": tm["embedding_plan"], "  attention layers": tm["attention"], "describe": wall,
        "n": float(len(out)), "m": float(len(out.dense_points)),
    }


def fmt(values: list[float]) -> str:
    return f"{statistics.median(values):.1f} ({min(values):.1f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=Path, default=DEFAULT_SCANS)
    ap.add_argument("--reps", type=int, default=4, help="passes over the scans")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--presets", default="cpu,paper")
    args = ap.parse_args()

    files = sorted(args.scans.glob("*.bin"))
    if not files:
        sys.exit(f"no .bin scans in {args.scans}")
    scans = [load_scan(f) for f in files]
    torch.set_num_threads(args.threads)
    names = [p.strip() for p in args.presets.split(",") if p.strip()]
    nets = {name: PinNet.from_config(PinNetConfig.preset(name).with_env().replace(num_threads=args.threads), seed=0)
            for name in names}
    probe_before = contention_probe()
    for net in nets.values():  # warm-up: first-call allocations, cached embedding grids
        for scan in scans[:2]:
            describe_once(net, scan)
    samples: dict[str, dict[str, list[float]]] = {name: {} for name in names}
    start = time.perf_counter()
    for _ in range(args.reps):
        for scan in scans:
            for name, net in nets.items():
                for key, value in describe_once(net, scan).items():
                    samples[name].setdefault(key, []).append(value)
    elapsed = time.perf_counter() - start
    probe_after = contention_probe()

    print(f"# PinNet describe speed: {len(scans)} real HDL-64E scans ({args.scans.name}), "
          f"{args.reps} passes, {args.threads} torch threads, random weights\n")
    print(f"torch {torch.__version__}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(default)')}; contention probe "
          f"(512x512 matmul, ~2.5 ms when quiet): {probe_before:.1f} ms before, {probe_after:.1f} ms after; "
          f"{elapsed:.0f} s of timing\n")
    header = "| stage, ms: median (min) | " + " | ".join(f"`{n}`" for n in names) + " |"
    print(header)
    print("|---" * (len(names) + 1) + "|")
    for stage in STAGES:
        print(f"| {stage} | " + " | ".join(fmt(samples[n][stage]) for n in names) + " |")
    print("| keypoints n / dense points m | " + " | ".join(
        f"{statistics.median(samples[n]['n']):.0f} / {statistics.median(samples[n]['m']):.0f}" for n in names) + " |")
    print()
    for name in names:
        cfg = nets[name].cfg
        med = statistics.median(samples[name]["describe"])
        verdict = ""
        if name == "cpu":  # the target is the cpu preset's; the paper preset shows the full-size cost
            verdict = f" ({'meets' if med <= TARGET_MS else 'misses'} the {TARGET_MS:.0f} ms target)"
        print(f"- `{name}`: first voxel {cfg.first_voxel} m, levels {cfg.num_levels}, channels {cfg.init_dim}->"
              f"{'/'.join(map(str, cfg.level_dims))}, k = {cfg.keypoint_k}, d = {cfg.model_dim}, "
              f"N_sa = {cfg.num_layers}: median {med:.1f} ms per scan{verdict}")


if __name__ == "__main__":
    main()

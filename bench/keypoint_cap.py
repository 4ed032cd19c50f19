"""What the keypoint cap before the transformer (``PinNetConfig.max_keypoints``) saves, and what
it changes, on simulated scans of validation worlds (never held-out ones).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/keypoint_cap.py [--seeds 160-165] [--scans 3] [--cap 384]

For each world (its style is ``STYLES[seed % 3]``) and sensor, ``--scans`` loop-pair source scans
are described by the shipped weights with and without the cap, alternately on one torch thread
(as the batch tools describe frames side by side), three times each; the table gives the median
of the fastest of the three per scan, the keypoints before the cap, and the mean cosine between
a kept keypoint's capped and uncapped descriptor (1 where the cap did not bind). The kept
keypoints are always the same ones a keyframe's saliency cap keeps (checked here too).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.model import PinNet  # noqa: E402
from pinnet.progress import progress_bar  # noqa: E402
from pinnet.registration.simulated import simulated_pairs  # noqa: E402
from pinnet.registration.tuning import STYLES  # noqa: E402
from pinnet.training.splits import VALIDATION_SEEDS, parse_seeds  # noqa: E402


def fastest(net: PinNet, scan: np.ndarray, reps: int = 3):
    best, out = float("inf"), None
    for _ in range(reps):
        t = time.perf_counter()
        out = net.describe(scan, threads=1)
        best = min(best, time.perf_counter() - t)
    return best * 1e3, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="160-165", help="validation worlds (100-199)")
    ap.add_argument("--sensors", default="vlp16,hdl64")
    ap.add_argument("--scans", type=int, default=3, help="scans per world and sensor")
    ap.add_argument("--cap", type=int, default=384)
    a = ap.parse_args()
    seeds = parse_seeds(a.seeds)
    if not set(seeds) <= set(VALIDATION_SEEDS):
        raise SystemExit("measure on validation worlds (100-199) only")
    stored = PinNet.load(env=False)
    uncapped = PinNet.load(config=stored.cfg.replace(max_keypoints=None))
    capped = PinNet.load(config=stored.cfg.replace(max_keypoints=a.cap))
    rows: dict[tuple[str, str], list[tuple[float, float, int, float]]] = {}
    sensors = a.sensors.split(",")
    bar = progress_bar(len(seeds) * len(sensors) * a.scans, "describing", "scan")
    for sensor in sensors:
        radius = 20.0 if sensor == "vlp16" else 5.0
        for seed in seeds:
            style = STYLES[seed % len(STYLES)]
            pairs = simulated_pairs(seed, sensor=sensor, style=style, true_pairs=a.scans, false_pairs=0,
                                    loop_radius=radius)
            for pair in pairs[:a.scans]:
                t_all, full = fastest(uncapped, pair.source)
                t_cap, cut = fastest(capped, pair.source)
                kept = full.top(a.cap)
                if not np.array_equal(kept.keypoints, cut.keypoints):
                    raise SystemExit(f"world {seed}: the cap kept other keypoints than Description.top")
                cosine = float(np.mean(np.sum(kept.descriptors * cut.descriptors, axis=1)))
                rows.setdefault((sensor, style), []).append((t_all, t_cap, len(full), cosine))
                bar.update(1)
    bar.close()
    print(f"# Keypoint cap {a.cap} before the transformer: worlds {a.seeds}, one torch thread\n")
    print("| sensor | style | scans | keypoints (median, max) | ms uncapped | ms capped | ratio | mean cosine of kept descriptors (min) |")
    print("|---|---|---|---|---|---|---|---|")
    for (sensor, style), r in sorted(rows.items()):
        t_all = statistics.median(x[0] for x in r)
        t_cap = statistics.median(x[1] for x in r)
        kp = [x[2] for x in r]
        cos = [x[3] for x in r]
        print(f"| {sensor} | {style} | {len(r)} | {int(statistics.median(kp))}, {max(kp)} | {t_all:.0f} | {t_cap:.0f} "
              f"| {t_cap / t_all:.2f} | {statistics.mean(cos):.3f} ({min(cos):.3f}) |")


if __name__ == "__main__":
    main()

"""How yaw-invariant are a network's descriptors? A scan against its own turned copy.

    .venv/bin/python bench/yaw_invariance.py                                   # shipped weights, real KITTI scans
    .venv/bin/python bench/yaw_invariance.py --weights runs/X/pinnet.pt --scans a.bin b.pcd ...

Each scan is described as it is and again after turning it about the sensor by each yaw (and
moving it by a few centimetres, so the voxel grid cuts it differently even at 0 deg). The
figure per yaw is the fraction of the top-256 descriptor correspondences (the paper's eq. 3
pairs, what registration starts from) whose keypoints land within one first-level voxel of
each other once the turn is undone -- 1.0 for a perfectly invariant describer. No ground
truth is needed, so any real scan serves; the default is the real KITTI HDL-64E scans beside
the repository (../shared/data/real, or PINNET_REAL_DATA).

A trained network that is only partly invariant loses matches at yaws between multiples of
90 deg, where the axis-aligned voxel grid cuts walls into other patterns; the real-pair
acceptance (random yaw, top-256 + SVD) needs most of these matches right.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

REAL = Path(os.environ.get("PINNET_REAL_DATA", REPO.parent / "shared" / "data" / "real"))
YAWS_DEG = (0, 10, 20, 30, 45, 60, 90, 135, 180)
NUDGE = np.array([0.11, -0.07, 0.0], np.float32)   # m: a different voxel-grid cut


def yaw_matrix(deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    return np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]], np.float32)


def self_match_fraction(net, points: np.ndarray, yaw_deg: float, reference) -> float:
    """Fraction of the top-256 correspondences between ``points`` (described as ``reference``,
    a PinNetOutput) and its turned copy that land within one first-level voxel (in metres,
    after scene-scale normalisation)."""
    from pinnet.retrieval.distance import batched_scan_distances

    R = yaw_matrix(yaw_deg)
    turned = net.describe(points @ R.T + NUDGE)
    d = batched_scan_distances(reference.descriptors, [turned.descriptors])
    pairs = d.pairs[0][: d.num_pairs[0]]
    back = (turned.keypoints[pairs[:, 1]] - NUDGE) @ R
    gap = np.linalg.norm(back - reference.keypoints.numpy()[pairs[:, 0]], axis=1)
    return float(np.mean(gap < net.cfg.first_voxel * reference.scene_scale))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", help="PinNet weights (default: PinNet.load()'s)")
    p.add_argument("--scans", nargs="*", type=Path, help="scan files (.bin/.pcd/.ply); default: the real KITTI scans")
    p.add_argument("--yaws", default=",".join(map(str, YAWS_DEG)), help="comma-separated yaws in degrees")
    a = p.parse_args()
    import torch

    from pinnet.datasets import load_scan
    from pinnet.model import PinNet

    scans = a.scans or sorted((REAL / "kitti_hdl64_consecutive").glob("*.bin"))
    if not scans:
        sys.exit(f"no scans given and none found under {REAL} (set PINNET_REAL_DATA or pass --scans)")
    yaws = [float(y) for y in a.yaws.split(",")]
    net = PinNet.load(a.weights)
    rows = np.zeros((len(scans), len(yaws)))
    with torch.no_grad():
        for i, path in enumerate(scans):
            pts = load_scan(path)[:, :3].astype(np.float32)
            ref = net.describe_output(pts)
            rows[i] = [self_match_fraction(net, pts, y, ref) for y in yaws]
            print(f"{path.name}: " + " ".join(f"{y:g}:{f:.2f}" for y, f in zip(yaws, rows[i])), flush=True)
    print(f"\nweights {a.weights or 'shipped'}, {len(scans)} scans: top-256 self-matches within one voxel")
    print("| yaw (deg) | " + " | ".join(f"{y:g}" for y in yaws) + " | mean |")
    print("|---|" + "---|" * (len(yaws) + 1))
    print("| mean | " + " | ".join(f"{v:.3f}" for v in rows.mean(0)) + f" | **{rows.mean():.3f}** |")
    print("| worst scan at each yaw | " + " | ".join(f"{v:.3f}" for v in rows.min(0)) + f" | {rows.mean(1).min():.3f} "
          "(the worst scan's mean) |")


if __name__ == "__main__":
    main()

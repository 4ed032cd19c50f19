"""Choosing PinNet's scene-scale normalisation on training and validation worlds only.

    .venv/bin/python bench/scene_scale.py [--out scene_scale.json]

``describe`` magnifies scenes smaller than the training worlds (pinnet/model/scene_scale.py).
This bench fixes its two numbers without looking at any evaluation data:

1. **How large are the training scenes?** ``scene_extent`` of scans along one drive in each of
   the training worlds ``--train-seeds`` (styles and sensors cycled as in ``make-pairs``):
   its percentiles. The candidates for ``PinNetConfig.scene_extent`` are taken from them.
2. **Which candidate registers small scenes best?** Scan pairs ``--gap`` frames apart (about
   1 m) from drives in *validation* worlds ``--val-seeds``, both scans shrunk by a factor k
   (a scene k times the size, seen by the same sensor), the source turned by a random yaw
   and shifted by up to 5 k m. Each candidate (and ``off``) describes both scans; the
   top-256 correspondences + plain SVD and the engine's coarse step (mutual + clique + SVD)
   count as correct within 0.5 k m and 3 deg. k = 1 checks that outdoor scans are not hurt.

The real 32-beam pair is *not* used here; ``bench/real_pair_probe.py`` measures it afterwards
(``PINNET_SCENE_SCALE=off`` for the old behaviour).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

import numpy as np  # noqa: E402

from pinnet.evaluation import registration_errors  # noqa: E402
from pinnet.model import PinNet  # noqa: E402
from pinnet.model.pinnet import DEFAULT_WEIGHTS, crop_scan  # noqa: E402
from pinnet.model.scene_scale import scene_extent  # noqa: E402
from pinnet.registration import RegistrationConfig, coarse_align  # noqa: E402
from pinnet.registration.kabsch import kabsch  # noqa: E402
from pinnet.registration.matching import match_descriptors  # noqa: E402
from pinnet.training.drives import drive_scans  # noqa: E402
from pinnet.training.splits import TRAIN_SEEDS, VALIDATION_SEEDS, parse_seeds  # noqa: E402

PERCENTILES = (1, 5, 25, 50)


def training_extents(net: PinNet, seeds: list[int], frames: int, every: int) -> np.ndarray:
    cfg = net.cfg
    return np.array([scene_extent(crop_scan(s, cfg.scene_extent_crop, cfg.min_range), cfg.first_voxel)
                     for d in drive_scans(seeds, frames, every, "training scans") for s in d.scans])


def yaw_shift(yaw: float, shift: np.ndarray) -> np.ndarray:
    G = np.eye(4)
    G[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    G[:2, 3] = shift
    return G


def validation_pairs(seeds: list[int], frames: int, gap: int, per_world: int) -> list[tuple]:
    """(source scan, target scan, target-from-source) pairs ``gap`` frames apart."""
    pairs = []
    for d in drive_scans(seeds, frames, gap, "validation scans"):   # consecutive scans: gap frames apart
        for i in np.linspace(0, len(d.scans) - 2, per_world).astype(int):
            T = np.linalg.inv(d.poses[i + 1]) @ d.poses[i]
            pairs.append((d.scans[i][:, :3], d.scans[i + 1][:, :3], T))
    return pairs


def register_small(net: PinNet, pairs: list[tuple], k: float, seed: int) -> dict:
    """Both scans shrunk by k, the source moved; success of plain SVD and the coarse step."""
    rng = np.random.default_rng(seed)
    ok_svd = ok_coarse = 0
    keypoints = []
    for src, tgt, T in pairs:
        G = yaw_shift(rng.uniform(0, 2 * np.pi), rng.uniform(-5, 5, 2) * k)
        S = np.diag([k, k, k, 1.0])
        gt = S @ T @ np.linalg.inv(S) @ np.linalg.inv(G)          # target-from-moved-source, shrunk
        a = net.describe((src * k) @ G[:3, :3].T + G[:3, 3])
        b = net.describe(tgt * k)
        m = match_descriptors(a.descriptors, b.descriptors, 256, "topk")
        T_svd = kabsch(a.keypoints[m.source_idx].astype(np.float64), b.keypoints[m.target_idx].astype(np.float64))
        T_coarse = coarse_align(a, b, RegistrationConfig()).T
        re, te = registration_errors(np.stack([T_svd, T_coarse]), np.stack([gt, gt]))
        good = (te <= 0.5 * k) & (re <= 3.0)
        ok_svd += bool(good[0])
        ok_coarse += bool(good[1])
        keypoints.append(len(a))
    n = len(pairs)
    return {"svd": ok_svd / n, "coarse": ok_coarse / n, "keypoints": float(np.median(keypoints))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--weights", default=None, help="PinNet weights (default: the shipped ones)")
    p.add_argument("--train-seeds", default="0-8", help="training worlds for the extent percentiles")
    p.add_argument("--val-seeds", default="150-155", help="validation worlds for the shrunk pairs")
    p.add_argument("--frames", type=int, default=300, help="frames per drive")
    p.add_argument("--every", type=int, default=5, help="every n-th frame of the training drives")
    p.add_argument("--gap", type=int, default=3, help="frames between the scans of a validation pair")
    p.add_argument("--pairs-per-world", type=int, default=8)
    p.add_argument("--shrink", default="1.0,0.7,0.5,0.35", help="scene size factors k")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--write", default=None, metavar="CHECKPOINT",
                   help="write --weights with the chosen scene-scale setting in its config to this file "
                        "(the shipped checkpoint's content is made this way)")
    a = p.parse_args()
    train, val = parse_seeds(a.train_seeds), parse_seeds(a.val_seeds)
    if not set(train) <= set(TRAIN_SEEDS) or not set(val) <= set(VALIDATION_SEEDS):
        sys.exit("--train-seeds must be training worlds (0-99) and --val-seeds validation worlds (100-199)")
    t0 = time.perf_counter()
    base = PinNet.load(a.weights, env=False)   # measure what --write would store, not env overrides
    ext = training_extents(base, train, a.frames, a.every)
    pct = {q: float(np.percentile(ext, q)) for q in PERCENTILES}
    print(f"training scene extent over {len(ext)} scans (m): " +
          ", ".join(f"p{q} {v:.1f}" for q, v in pct.items()), flush=True)

    pairs = validation_pairs(val, a.frames, a.gap, a.pairs_per_world)
    shrink = [float(x) for x in a.shrink.split(",")]
    candidates = {"off": base.cfg.replace(scene_scale="off", num_threads=1)}
    for q, v in pct.items():
        candidates[f"auto, extent p{q} = {v:.1f} m"] = base.cfg.replace(scene_scale="auto", scene_extent=round(v, 1),
                                                                        num_threads=1)
    rows = []
    for name, cfg in candidates.items():
        net = PinNet(cfg).eval()
        net.load_state_dict(base.state_dict())
        res = {f"{k:g}": register_small(net, pairs, k, seed=17) for k in shrink}
        mean = float(np.mean([r["coarse"] for r in res.values()]))
        rows.append({"candidate": name, "by_shrink": res, "mean_coarse": mean})
        print(f"{name:28s} " + "  ".join(f"k={k}: svd {r['svd']:.2f} coarse {r['coarse']:.2f} ({r['keypoints']:.0f} kp)"
                                         for k, r in res.items()) + f"  | mean coarse {mean:.3f}", flush=True)
    # The rule: outdoor scans must not pay for it (k = 1 within one pair of "off"); among the
    # candidates that pass, the best mean coarse success over the shrink factors.
    full = f"{max(shrink):g}"
    floor = rows[0]["by_shrink"][full]["coarse"] - 1.0 / len(pairs) - 1e-9
    passing = [r for r in rows[1:] if r["by_shrink"][full]["coarse"] >= floor]
    chosen = max(passing, key=lambda r: r["mean_coarse"])["candidate"] if passing else "off"
    print(f"{len(pairs)} validation pairs per k; chosen: {chosen}; {time.perf_counter() - t0:.0f} s")
    if a.out:
        Path(a.out).write_text(json.dumps({"training_extent_percentiles": pct, "scans": len(ext),
                                           "pairs": len(pairs), "rows": rows, "chosen": chosen}, indent=2))
    if a.write:
        write_choice(base, a.weights, candidates[chosen], chosen, Path(a.write))


def write_choice(stored: PinNet, weights: str | None, choice, name: str, out: Path) -> None:
    """The checkpoint ``weights`` (loaded as ``stored``, without environment overrides) again,
    its config carrying the chosen ``scene_scale`` / ``scene_extent``, its meta kept with the
    choice added."""
    import torch

    net = PinNet(stored.cfg.replace(scene_scale=choice.scene_scale, scene_extent=choice.scene_extent)).eval()
    net.load_state_dict(stored.state_dict())
    src = weights or os.environ.get("PINNET_WEIGHTS") or DEFAULT_WEIGHTS
    meta = torch.load(src, map_location="cpu", weights_only=True).get("meta", {})
    net.save(out, **{**meta, "scene_scale_choice": f"bench/scene_scale.py: {name}"})
    print(f"wrote {out} with scene_scale={choice.scene_scale!r}, scene_extent={choice.scene_extent}")


if __name__ == "__main__":
    main()

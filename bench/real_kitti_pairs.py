"""Registration on real HDL-64E scans: do the simulated-trained weights hold up on real data?

    .venv/bin/python bench/real_kitti_pairs.py [--trials 4] [--data ../shared/data/real/kitti_hdl64_consecutive]

The six consecutive SemanticKITTI scans in ``../shared/data/real/kitti_hdl64_consecutive``
(``PINNET_REAL_DATA`` points elsewhere; the data is CC BY-NC-SA and is never copied into the
repository) have no ground truth. A pseudo ground truth comes from GICP between consecutive
scans (about 0.7 m apart, from the identity, 0.1 m voxels, stages 2 / 1 / 0.5 m), chained along
the drive. Every pair (i, j), i < j (15 pairs, up to ~3.5 m apart), is then registered with the
source turned by a random yaw (0-360 deg) and shifted by up to 5 m, ``--trials`` times per
pair, by each describer behind the engine:

* the paper's top-256 descriptor correspondences + plain SVD (issue "PinNet descriptors":
  within 0.5 m / 3 deg before any GICP),
* the engine's coarse step (mutual matches + consistency clique + SVD), the same bound,
* the whole default registration (``pinnet.registration.register``: + upright hypothesis
  when the clique is small, GICP): within 0.10 m / 1 deg of the pseudo ground truth (the
  engine issue's real-pair bound), and whether verification accepts it.

The pseudo ground truth is itself a GICP result (a few cm / ~0.1 deg); the 0.10 m / 1 deg bound
is well above that. Nothing here is tuned: real scans are for measuring only.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # see registration_speed.py
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.batch.describers import make_describer  # noqa: E402
from pinnet.datasets import load_scan  # noqa: E402
from pinnet.evaluation import registration_errors  # noqa: E402
from pinnet.progress import progress_bar  # noqa: E402
from pinnet.registration import (  # noqa: E402
    GicpConfig,
    RegistrationConfig,
    VerificationConfig,
    coarse_align,
    gicp_refine,
    kabsch,
    match_descriptors,
    prepare_cloud,
    register,
    verify,
)
from registration_speed import moved, random_offset  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("PINNET_REAL_DATA", REPO.parent / "shared" / "data" / "real")) \
    / "kitti_hdl64_consecutive"
REFERENCE_GICP = GicpConfig(voxel=0.1, max_correspondence_distances=(2.0, 1.0, 0.5), max_iterations=50)


def pseudo_ground_truth(scans: list[np.ndarray]) -> tuple[list[np.ndarray], list[str]]:
    """World-from-scan poses (scan 0 = identity) chained from consecutive GICP, and a line per
    link (convergence, inliers) to show how far the reference can be trusted."""
    clouds = [prepare_cloud(s, REFERENCE_GICP.voxel) for s in scans]
    poses, notes = [np.eye(4)], []
    for k in range(len(scans) - 1):
        g = gicp_refine(clouds[k + 1], clouds[k], np.eye(4), REFERENCE_GICP)   # k-from-(k+1)
        poses.append(poses[-1] @ g.T)
        notes.append(f"{k + 1} -> {k}: {np.linalg.norm(g.T[:3, 3]):.2f} m, converged {g.converged}, "
                     f"{g.num_inliers} of {len(clouds[k + 1])} voxels matched")
    return poses, notes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--trials", type=int, default=4, help="random yaw + shift offsets per pair")
    ap.add_argument("--describers", default="pinnet,fpfh")
    ap.add_argument("--weights", default=None, help="PinNet weights (default: the shipped ones)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    files = sorted(args.data.glob("*.bin"))
    if len(files) < 2:
        raise SystemExit(f"no KITTI .bin scans under {args.data} (set PINNET_REAL_DATA or pass --data)")
    t0 = time.perf_counter()
    scans = [load_scan(f) for f in files]
    poses, notes = pseudo_ground_truth(scans)
    print(f"# Real HDL-64E pairs ({len(files)} scans of {args.data.name}); pseudo ground truth:")
    for line in notes:
        print(f"  {line}")
    cfg = RegistrationConfig()
    pairs = [(i, j) for i in range(len(scans)) for j in range(i + 1, len(scans))]
    print("\n| describer | top-256 + SVD within 0.5 m / 3 deg | clique + SVD within 0.5 m / 3 deg "
          "| registered within 0.10 m / 1 deg | accepted by verification | median TE / RE after GICP "
          "| median pair distance |")
    print("|---|---|---|---|---|---|---|")
    for name in [n for n in args.describers.split(",") if n]:
        local = make_describer(name, args.weights if name == "pinnet" else None, 2)
        verification = VerificationConfig.for_describer(name)
        rng = np.random.default_rng(args.seed)
        targets = {j: (local.describe(scans[j]), prepare_cloud(scans[j], cfg.gicp.voxel)) for j in range(len(scans))}
        within = {"plain": 0, "coarse": 0, "fine": 0}     # trials within each pose's bound
        accepted = 0
        errs, dists = [], []
        bar = progress_bar(len(pairs) * args.trials, name, "trial")
        for i, j in pairs:
            T_ji = np.linalg.inv(poses[j]) @ poses[i]
            tgt, tgt_cloud = targets[j]
            for _ in range(args.trials):
                A = random_offset(rng)
                src = moved(scans[i], A)
                desc, cloud = local.describe(src), prepare_cloud(src, cfg.gicp.voxel)
                cloud.origin = A[:3, 3]   # the sensor moved with the scan (free-space check)
                T_true = T_ji @ np.linalg.inv(A)
                m = match_descriptors(desc.descriptors, tgt.descriptors, 256, "topk")
                T_plain = kabsch(desc.keypoints[m.source_idx].astype(np.float64),
                                 tgt.keypoints[m.target_idx].astype(np.float64))
                # the clique's own pose: register's T_coarse may be the upright hypothesis's
                T_clique = coarse_align(desc, tgt, cfg).T
                r = register(desc, tgt, cloud, tgt_cloud, cfg)
                for key, T, (max_te, max_re) in (("plain", T_plain, (0.5, 3.0)), ("coarse", T_clique, (0.5, 3.0)),
                                                 ("fine", r.T, (0.10, 1.0))):
                    re, te = registration_errors(T, T_true)
                    within[key] += bool(te[0] <= max_te and re[0] <= max_re)
                errs.append(registration_errors(r.T, T_true))
                accepted += verify(r, verification).accepted
                dists.append(np.linalg.norm(T_ji[:3, 3]))
                bar.update()
        bar.close()
        n = len(pairs) * args.trials
        re_med, te_med = np.median(np.array(errs)[:, :, 0], axis=0)
        counts = " | ".join(f"{within[k]} / {n}" for k in ("plain", "coarse", "fine"))
        print(f"| {name} | {counts} | {accepted} / {n} | "
              f"{te_med:.3f} m / {re_med:.3f} deg | {np.median(dists):.1f} m |", flush=True)
    print(f"\n(total {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()

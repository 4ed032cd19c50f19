"""Registration and verification: speed, the 100-trial real-pair check, and the comparison
with the open3d FPFH + RANSAC + ICP peer baseline on simulated 64-beam loop pairs.

    .venv/bin/python bench/registration_speed.py [--trials 100] [--seeds 150-155] [--pairs 5]

1. Time per verification on precomputed inputs (descriptions and ``PreparedCloud`` s built
   once per scan, as a map server holds them): matching (eq. 3 + correspondences), the
   robust SVD, GICP with precomputed covariances, and the inlier ratio + chi^2. Medians over
   repetitions, on the real 32-beam pair and on simulated HDL-64 loop pairs. Target <= 30 ms
   for SVD + GICP.
2. The real small_gicp pair, source rotated by a random yaw (0-360 deg) and shifted up to
   5 m, ``--trials`` times: success = TE <= 0.10 m and RE <= 1 deg against the reference;
   target >= 95 %.
3. Simulated loop pairs (``--sensor``, default HDL-64; sensors within ``--radius``, default
   5 m; ``--random-yaw`` turns each source scan by a random yaw) from ``--compare-seeds``
   (default ``--seeds``), ``--pairs`` per world: recall (RE < 5 deg and TE < 2 m), mean
   TE / RE over the successful pairs (the paper's Table II convention), the same before
   GICP / ICP, and time per pair including the description of both scans, for this
   pipeline, its variants and the peer baseline. The acceptance figures (issue: loop-closure
   engine) are on held-out worlds::

       bench/registration_speed.py --only-compare --compare-seeds 240-244 --pairs 40
       bench/registration_speed.py --only-compare --compare-seeds 240-244 --pairs 40 \
           --sensor vlp16 --radius 20 --random-yaw
4. Verification rates on the same worlds' loop pairs and on wrong candidates (random pairs
   > 30 m apart, and the most similar scan > 30 m away by d(P, Q)).

Everything runs side by side in one process: on a shared 2-core machine compare ratios, not
absolute times. A few minutes in all.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

# numpy's BLAS threads are fixed when it loads. On the shared 2-core machines a multi-threaded
# OpenBLAS made the 1000 x 1000 descriptor matmul ~20x slower (20-30 ms against ~1.5 ms)
# whenever the cores were oversubscribed, so the benchmark runs single-threaded BLAS like
# a verification worker would; --blas-threads 0 keeps the library default.
if __name__ == "__main__":
    _n = next((a.split("=", 1)[1] for a in sys.argv if a.startswith("--blas-threads=")), "1")
    if _n != "0":
        for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):   # numpy's BLAS only, not open3d's OpenMP
            os.environ.setdefault(_var, _n)

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.batch.ahead import ahead  # noqa: E402
from pinnet.batch.describers import side_by_side  # noqa: E402
from pinnet.datasets import load_scan  # noqa: E402
from pinnet.describers import FPFHDescriber, fpfh_ransac_icp  # noqa: E402
from pinnet.evaluation import registration_errors  # noqa: E402
from pinnet.progress import progress_bar  # noqa: E402
from pinnet.training.splits import parse_seeds  # noqa: E402
from pinnet.registration import (  # noqa: E402
    RegistrationConfig,
    RobustConfig,
    VerificationConfig,
    coarse_align,
    free_space_violation,
    gicp_refine,
    inlier_ratio,
    match_descriptors,
    prepare_cloud,
    refine,
    register,
    register_cascade,
    robust_fit,
    se3_exp,
    verify,
)
from pinnet.registration.cascade import RivalConfig, correlative_stage, descriptor_stage  # noqa: E402
from pinnet.registration.simulated import ScanPair, simulated_pairs  # noqa: E402
from pinnet.registration.tuning import STYLES, collect_world, rates, stack_records  # noqa: E402

PAIR_DIR = Path(__file__).resolve().parents[1] / "tests" / "data" / "small_gicp_pair"


def progress(items: list, desc: str, unit: str):
    bar = progress_bar(len(items), desc, unit)
    for x in items:
        yield x
        bar.update()
    bar.close()


def spun(pair: ScanPair, rng: np.random.Generator) -> ScanPair:
    """The pair with its source scan turned by a random yaw (0-360 deg) about the sensor, so
    the relative rotations span up to 180 deg whatever the drive's headings were."""
    R = se3_exp(np.r_[0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi), 0.0, 0.0, 0.0])
    return replace(pair, source=moved(pair.source, R), T_gt=pair.T_gt @ np.linalg.inv(R))


def median_ms(fn, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * statistics.median(ts)


def moved(scan: np.ndarray, A: np.ndarray) -> np.ndarray:
    out = scan.copy()
    out[:, :3] = scan[:, :3] @ A[:3, :3].T + A[:3, 3]
    return out


def random_offset(rng: np.random.Generator, max_shift: float = 5.0) -> np.ndarray:
    direction = rng.normal(size=3) * [1.0, 1.0, 0.1]
    t = direction / np.linalg.norm(direction) * rng.uniform(0.0, max_shift)
    return se3_exp(np.r_[0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi), t])


def time_steps(src_desc, tgt_desc, src_cloud, tgt_cloud, cfg: RegistrationConfig, reps: int) -> dict[str, float]:
    m = match_descriptors(src_desc.descriptors, tgt_desc.descriptors, cfg.s, cfg.match_mode)
    P = src_desc.keypoints[m.source_idx].astype(np.float64)
    Q = tgt_desc.keypoints[m.target_idx].astype(np.float64)
    c = coarse_align(src_desc, tgt_desc, cfg)
    g = gicp_refine(src_cloud, tgt_cloud, c.T, cfg.gicp)
    return {
        "matching": median_ms(lambda: match_descriptors(src_desc.descriptors, tgt_desc.descriptors, cfg.s,
                                                        cfg.match_mode), reps),
        "robust SVD": median_ms(lambda: robust_fit(P, Q, cfg.robust), reps),
        "GICP": median_ms(lambda: gicp_refine(src_cloud, tgt_cloud, c.T, cfg.gicp), reps),
        "inlier ratio": median_ms(lambda: inlier_ratio(src_cloud, tgt_cloud, g.T, cfg.inlier_radius), reps),
        "free space": median_ms(lambda: free_space_violation(src_cloud, tgt_cloud, g.T), reps),
        "register (all)": median_ms(lambda: refine(coarse_align(src_desc, tgt_desc, cfg), src_cloud, tgt_cloud, cfg),
                                    reps),
        "source points": len(src_cloud),
    }


def section_speed(real, sim_pairs, describer, cfg, reps: int, sensor: str) -> None:
    print("\n## 1. Time per verification (precomputed descriptions and clouds), ms, median\n")
    rows = []
    src, tgt, _ = real
    rows.append(("real 32-beam pair", time_steps(describer.describe(src), describer.describe(tgt),
                                                 prepare_cloud(src, cfg.gicp.voxel), prepare_cloud(tgt, cfg.gicp.voxel),
                                                 cfg, reps)))
    sims = []
    for p in sim_pairs[:4]:
        sims.append(time_steps(describer.describe(p.source), describer.describe(p.target),
                               prepare_cloud(p.source, cfg.gicp.voxel), prepare_cloud(p.target, cfg.gicp.voxel),
                               cfg, reps))
    rows.append((f"sim {sensor} loop pairs ({len(sims)})", {k: statistics.median(s[k] for s in sims) for k in sims[0]}))
    p = sim_pairs[0]
    per_scan = {
        "FPFH describe": median_ms(lambda: describer.describe(p.source), max(2, reps // 3)),
        "prepare_cloud": median_ms(lambda: prepare_cloud(p.source, cfg.gicp.voxel), max(2, reps // 3)),
    }
    keys = ["matching", "robust SVD", "GICP", "inlier ratio", "free space", "register (all)"]
    print("| data | voxels (source) | " + " | ".join(keys) + " | SVD + GICP |")
    print("|---|---|" + "---|" * (len(keys) + 1))
    for name, r in rows:
        print(f"| {name} | {r['source points']:.0f} | " + " | ".join(f"{r[k]:.1f}" for k in keys)
              + f" | **{r['robust SVD'] + r['GICP']:.1f}** |")
    print(f"\nOnce per scan ({sensor} sim): FPFH describe {per_scan['FPFH describe']:.0f} ms, "
          f"prepare_cloud {per_scan['prepare_cloud']:.0f} ms. GICP threads: {cfg.gicp.num_threads}.")


def section_real_trials(real, describer, cfg, trials: int) -> None:
    src, tgt, T_ref = real
    tgt_desc, tgt_cloud = describer.describe(tgt), prepare_cloud(tgt, cfg.gicp.voxel)
    rng = np.random.default_rng(2024)
    res, acc, ts = [], [], []
    for _ in range(trials):
        A = random_offset(rng)
        s = moved(src, A)
        t = time.perf_counter()
        cloud = prepare_cloud(s, cfg.gicp.voxel)
        cloud.origin = A[:3, 3]   # the sensor moved with the scan (free-space check)
        r = register(describer.describe(s), tgt_desc, cloud, tgt_cloud, cfg)
        ts.append(time.perf_counter() - t)
        re, te = registration_errors(r.T, T_ref @ np.linalg.inv(A))
        res.append((re[0], te[0]))
        acc.append(verify(r, VerificationConfig.for_describer("fpfh")).accepted)
    re, te = np.array(res).T
    ok = (te <= 0.10) & (re <= 1.0)
    print(f"\n## 2. Real pair, random yaw 0-360 deg + shift <= 5 m, {trials} trials\n")
    print("| success (TE <= 0.10 m, RE <= 1 deg) | median TE [m] | max TE [m] | median RE [deg] | max RE [deg] "
          "| accepted by verification | time per trial (describe + prepare source + register) |")
    print("|---|---|---|---|---|---|---|")
    print(f"| **{ok.mean():.0%}** ({ok.sum()}/{trials}) | {np.median(te):.3f} | {te.max():.3f} | {np.median(re):.3f} "
          f"| {re.max():.3f} | {np.mean(acc):.0%} | {1e3 * np.median(ts):.0f} ms |")


def section_compare(sim_pairs, describer, cfg, title: str, pinnet=None, only_pinnet=False) -> None:  # noqa: ANN001
    methods = {} if only_pinnet else {
        "FPFH + mutual + clique (+ upright) + GICP (default)": (describer, cfg),
        "FPFH + mutual + clique + GICP (no upright step)": (describer, replace(cfg, upright=None)),
        "FPFH + mutual + RANSAC + GICP": (describer, replace(cfg, robust=RobustConfig(method="ransac"),
                                                               upright=None)),
        "FPFH + top-s + SVD + GICP (paper's plain pipeline)": (describer, RegistrationConfig.paper()),
    }
    if pinnet is not None:
        methods["PinNet + mutual + clique (+ upright) + GICP (default)"] = (pinnet, cfg)
        methods["PinNet + mutual + clique + GICP (no upright step)"] = (pinnet, replace(cfg, upright=None))
        methods["PinNet + mutual + clique or RANSAC, better GICP kept"] = (
            pinnet, replace(cfg, second_robust=RobustConfig(method="ransac"), upright=None))
        methods["PinNet + top-s + SVD + GICP (paper's plain pipeline)"] = (pinnet, RegistrationConfig.paper())
    gts = np.array([p.T_gt for p in sim_pairs])
    print(f"\n## 3. Simulated loop pairs: {title}\n")
    print("| method | recall (RE < 5 deg, TE < 2 m) | mean TE [m] | mean RE [deg] | without GICP / ICP: recall "
          "| mean TE [m] | mean RE [deg] | time per pair [ms] | of which registration [ms] |")
    print("|---|---|---|---|---|---|---|---|---|")

    def scores(Ts) -> str:
        re, te = registration_errors(np.array(Ts), gts)
        ok = (re < 5.0) & (te < 2.0)
        mte = te[ok].mean() if ok.any() else float("nan")
        mre = re[ok].mean() if ok.any() else float("nan")
        return f"{ok.mean():.1%} ({ok.sum()}/{len(ok)}) | {mte:.3f} | {mre:.3f}"

    def row(name, Ts, coarse, total, reg):
        reg_ms = f"{1e3 * np.median(reg):.0f}" if reg else "-"
        print(f"| {name} | {scores(Ts)} | {scores(coarse)} | {1e3 * np.median(total):.0f} | {reg_ms} |", flush=True)

    for name, (d, c) in methods.items():
        Ts, coarse, total, reg = [], [], [], []
        for p in progress(sim_pairs, desc=name[:30], unit="pair"):
            t0 = time.perf_counter()
            a, b = d.describe(p.source), d.describe(p.target)
            ca, cb = prepare_cloud(p.source, c.gicp.voxel), prepare_cloud(p.target, c.gicp.voxel)
            t1 = time.perf_counter()
            r = register(a, b, ca, cb, c)
            t2 = time.perf_counter()
            Ts.append(r.T)
            coarse.append(r.T_coarse)
            total.append(t2 - t0)
            reg.append(t2 - t1)
        row(name, Ts, coarse, total, reg)
    if pinnet is not None:
        cascade_row(sim_pairs, pinnet, describer, cfg, row)
    if only_pinnet:
        return
    Ts, total, coarse = [], [], []
    for p in progress(sim_pairs, desc="open3d peer", unit="pair"):
        t0 = time.perf_counter()
        r = fpfh_ransac_icp(p.source, p.target)
        total.append(time.perf_counter() - t0)
        Ts.append(r.T)
        coarse.append(r.T_ransac)
    row("open3d FPFH + RANSAC + ICP (peer baseline)", Ts, coarse, total, [])


def cascade_row(sim_pairs, pinnet, fpfh, cfg, row) -> None:  # noqa: ANN001
    """register-pairs' default (``register_cascade``): PinNet, then FPFH, then the correlative
    search, each only for the pairs the stages before could not verify, and a pose accepted on
    free space alone challenged by the correlative search (``RivalConfig``). A pair is described by
    FPFH only when it reaches that stage, and the row's time counts that description too. The
    pair's two frames (PinNet description + dense cloud) are made as register-pairs makes them:
    side by side, one torch thread each, when PinNet's ``frames_at_once`` > 1 (pinnet.batch.ahead)."""
    at_once, describe = side_by_side(pinnet)

    def frame(scan):  # noqa: ANN001, ANN202
        return describe(scan), prepare_cloud(scan, cfg.gicp.voxel)

    Ts, coarse, total = [], [], []
    for p in progress(sim_pairs, desc="cascade", unit="pair"):
        t0 = time.perf_counter()
        (da, ca), (db, cb) = (f.result() for _, f in ahead([p.source, p.target], frame, at_once))
        stages = [descriptor_stage("pinnet", lambda: (da, db), ca, cb, cfg),
                  descriptor_stage("fpfh", lambda: (fpfh.describe(p.source), fpfh.describe(p.target)), ca, cb, cfg)]
        c = register_cascade([*stages, correlative_stage(ca, cb, cfg)], cfg.inlier_radius, rival=RivalConfig())
        total.append(time.perf_counter() - t0)
        Ts.append(c.result.T)
        coarse.append(c.result.T_coarse)
    row("PinNet, then FPFH, then correlative search, for the pairs verification rejects (register-pairs' default)",
        Ts, coarse, total, [])


def section_verification(seeds: list[int], describer, cfg, pairs_per_world: int) -> None:
    recs = []
    for s in seeds:
        recs += collect_world(s, describer, cfg, true_pairs=pairs_per_world, far_pairs=pairs_per_world,
                              hard_pairs=pairs_per_world)
    r = rates(stack_records(recs), cfg.calibration, VerificationConfig())
    print(f"\n## 4. Verification with the default thresholds (worlds {_span(seeds)})\n")
    print("| loop pairs | accepted | wrong candidates | rejected | of which hard (nearest by d(P,Q)) rejected "
          "| accepted with a wrong pose |")
    print("|---|---|---|---|---|---|")
    print(f"| {r['loops']} | {r['loop_accept']:.1%} | {r['wrong']} | {r['wrong_reject']:.1%} | "
          f"{r['hard_reject']:.1%} | {r['accepted_wrong_pose']} |")


def _span(seeds: list[int]) -> str:
    if seeds == list(range(min(seeds), max(seeds) + 1)):
        return f"{min(seeds)}-{max(seeds)}"
    return ",".join(map(str, seeds))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seeds", default="150-155", help="simulated validation worlds (100-199)")
    ap.add_argument("--pairs", type=int, default=5, help="loop pairs per world")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--skip-verification", action="store_true")
    ap.add_argument("--blas-threads", default="1",
                    help="numpy BLAS threads (0: library default); pass as --blas-threads=N")
    ap.add_argument("--eval-seeds", default="", help="also report verification on held-out worlds (200-399); "
                    "evaluation only, never tuned on")
    ap.add_argument("--sensor", default="hdl64", help="sensor of the section-3 loop pairs (hdl64, vlp16, ...)")
    ap.add_argument("--radius", type=float, default=5.0, help="section-3 loop pairs: sensors at most this far "
                    "apart [m]")
    ap.add_argument("--random-yaw", action="store_true", help="turn each simulated source scan (sections 1 "
                    "and 3) by a random yaw (0-360 deg), so pairs span up to 180 deg")
    ap.add_argument("--compare-seeds", default="", help="worlds of the section-3 pairs (default: --seeds); "
                    "held-out ones (200-399) for the acceptance figures")
    ap.add_argument("--only-compare", action="store_true", help="run section 3 alone")
    ap.add_argument("--pinnet", default=None, metavar="WEIGHTS", help="section 3: also PinNet with these "
                    "weights ('default': PinNet.load()'s) behind the same engine")
    ap.add_argument("--only-pinnet", action="store_true", help="section 3: the PinNet rows alone (comparing "
                    "weights on the same pairs; needs --pinnet)")
    args = ap.parse_args()
    if args.only_pinnet and not (args.pinnet and args.only_compare):
        raise SystemExit("--only-pinnet needs --pinnet WEIGHTS and --only-compare")
    seeds = parse_seeds(args.seeds)
    compare_seeds = parse_seeds(args.compare_seeds) if args.compare_seeds else seeds
    describer = FPFHDescriber()
    cfg = RegistrationConfig()
    t_start = time.perf_counter()
    real = (load_scan(PAIR_DIR / "source.ply"), load_scan(PAIR_DIR / "target.ply"),
            np.loadtxt(PAIR_DIR / "T_target_source.txt"))
    sim = []
    for s in compare_seeds:
        sim += [p for p in simulated_pairs(s, sensor=args.sensor, style=STYLES[s % 3], true_pairs=args.pairs,
                                           false_pairs=0, loop_radius=args.radius) if p.is_loop]
    if not sim:
        raise SystemExit(f"worlds {_span(compare_seeds)} gave no {args.sensor} pairs within {args.radius:g} m")
    if args.random_yaw:
        rng = np.random.default_rng(7)
        sim = [spun(p, rng) for p in sim]
    title = (f"{args.sensor}, sensors <= {args.radius:g} m apart"
             + (", source turned by a random yaw" if args.random_yaw else "")
             + f" ({len(sim)} pairs, worlds {_span(compare_seeds)}, "
             + f"distance median {np.median([p.distance for p in sim]):.1f} m, max {max(p.distance for p in sim):.1f} m)")
    print(f"# Registration benchmark ({len(sim)} simulated loop pairs from worlds {_span(compare_seeds)}; "
          f"real pair {PAIR_DIR.name}; OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(default)')})")
    if not args.only_compare:
        section_speed(real, sim, describer, cfg, args.reps, args.sensor)
        section_real_trials(real, describer, cfg, args.trials)
    pinnet = None
    if args.pinnet:
        from pinnet.batch.describers import make_describer

        pinnet = make_describer("pinnet", None if args.pinnet == "default" else args.pinnet, 2)
    section_compare(sim, describer, cfg, title, pinnet, args.only_pinnet)
    if not (args.skip_verification or args.only_compare):
        section_verification(seeds, describer, cfg, args.pairs)
        if args.eval_seeds:
            section_verification(parse_seeds(args.eval_seeds), describer, cfg, args.pairs)
    print(f"\n(total {time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()

"""Fit the covariance calibration and the verification thresholds on simulated validation worlds.

Run ``python -m pinnet.registration.tuning collect --seeds 100-139 --out val.npz`` to
register loop pairs and wrong candidates of the validation worlds (seeds 100-199 only; the
held-out worlds 200-399 are never tuned on), then ``... fit val.npz`` to print the fitted
calibration constants, the chosen thresholds and the rates they give.

Candidates per world (see :func:`collect_world`):

* ``loop``: two scans within 5 m, not temporally adjacent (the positives);
* ``far``: two random scans more than 30 m apart;
* ``hard``: for each loop pair's source, the scan more than 30 m away with the smallest
  inter-scan distance d(P, Q) among the scans drawn for that world -- the kind of wrong
  candidate a retrieval stage proposes.

Everything stored is calibration-independent (raw small-gicp ``H``, raw Kabsch covariance),
so the calibration and thresholds can be refitted without registering again.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from pinnet.training.splits import parse_seeds

from .gicp import MIN_STRUCTURE_POINTS, prepare_cloud
from .information import InformationCalibration
from .pipeline import RegistrationConfig, coarse_align, refine, register
from .se3 import invert, se3_log
from .simulated import simulated_pairs
from .verification import VerificationConfig, accepted_by, threshold_checks

STYLES = ("town", "campus", "industrial")
RADII = (0.25, 0.5, 1.0)
CHI2_6_MEDIAN = 5.348   # median of a chi-square with 6 degrees of freedom


def _raw_config(config: RegistrationConfig) -> RegistrationConfig:
    return replace(config, calibration=InformationCalibration(gicp_inflation=1.0, coarse_inflation=1.0))


def collect_world(seed: int, describer, config: RegistrationConfig, *, sensor: str = "hdl64",
                  true_pairs: int = 15, far_pairs: int = 10, hard_pairs: int = 10,
                  min_points: int = 1000, loop_radius: float = 5.0, whole: bool = False) -> list[dict]:
    """Register the candidates of one world; one record (a dict of raw numbers) per candidate.
    Loop pairs are scans within ``loop_radius`` m (what the thresholds were chosen on: 5 m).
    ``whole``: through :func:`~pinnet.registration.register` (``config``'s upright hypothesis and
    second robust step honoured, as in register-pairs; ``t_coarse`` is then the whole time)
    instead of one coarse pose refined (the engine's and the map server's path)."""
    from .matching import inter_scan_distance

    style = STYLES[seed % len(STYLES)]
    pairs = simulated_pairs(seed, sensor=sensor, style=style, true_pairs=true_pairs, false_pairs=far_pairs,
                            loop_radius=loop_radius)
    # A pose inside an obstacle can give a (nearly) empty scan: not a candidate anyone would make.
    pairs = [p for p in pairs if min(len(p.source), len(p.target)) >= min_points]
    raw = _raw_config(config)
    # Every distinct scan once: its description and prepared cloud.
    scans: dict[tuple, tuple] = {}
    for p in pairs:
        k = p.key
        scans.setdefault(k[1:3], (p.source, p.T_world_source))
        scans.setdefault(k[3:5], (p.target, p.T_world_target))
    keys = list(scans)
    desc = {k: describer.describe(scans[k][0]) for k in keys}
    prep = {k: prepare_cloud(scans[k][0], config.gicp.voxel, config.gicp.num_neighbors, config.gicp.num_threads)
            for k in keys}
    pos = np.array([scans[k][1][:3, 3] for k in keys])

    jobs = [(p.key[1:3], p.key[3:5], "loop" if p.is_loop else "far", p.distance) for p in pairs]
    for p in [q for q in pairs if q.is_loop][:hard_pairs]:
        a = p.key[1:3]
        far = [k for k, x in zip(keys, pos) if np.linalg.norm(x - scans[a][1][:3, 3]) > 30.0]
        if far:
            d = [inter_scan_distance(desc[a].descriptors, desc[k].descriptors, config.s) for k in far]
            b = far[int(np.argmin(d))]
            jobs.append((a, b, "hard", float(np.linalg.norm(scans[b][1][:3, 3] - scans[a][1][:3, 3]))))

    out = []
    for a, b, kind, dist in jobs:
        t0 = time.perf_counter()
        if whole:
            r = register(desc[a], desc[b], prep[a], prep[b], raw)
            t1 = time.perf_counter()
        else:
            c = coarse_align(desc[a], desc[b], raw)
            t1 = time.perf_counter()
            r = refine(c, prep[a], prep[b], raw)
        t2 = time.perf_counter()
        T_gt = invert(scans[b][1]) @ scans[a][1]
        moved = prep[a].points @ r.T[:3, :3].T + r.T[:3, 3]
        _, sq = prep[b].tree.batch_nearest_neighbor_search(moved, num_threads=config.gicp.num_threads)
        sq = np.asarray(sq)
        st = prep[a].structure if prep[a].structure.sum() >= MIN_STRUCTURE_POINTS else np.ones(len(sq), bool)
        out.append(dict(
            seed=seed, style=style, kind=kind, distance=dist, T_gt=T_gt, T_coarse=r.T_coarse, T=r.T,
            coarse_ok=r.coarse_ok, n_corr=r.num_correspondences, n_corr_inliers=r.num_correspondence_inliers,
            S_kabsch=r.coarse_covariance, H=r.gicp_hessian,
            gicp_inliers=r.num_gicp_inliers, gicp_cost=r.gicp_cost, n_source=r.num_source_points,
            inlier_ratios=np.array([np.mean(sq[st] <= x * x) for x in RADII]),
            inlier_ratios_all=np.array([np.mean(sq <= x * x) for x in RADII]),
            descriptor_distance=r.descriptor_distance,
            converged=r.converged, t_coarse=t1 - t0, t_gicp=t2 - t1))
    return out


def stack_records(records: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.array([r[k] for r in records]) for k in records[0]}


def true_errors(R: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(RE deg, TE m) of the GICP poses."""
    from pinnet.evaluation import registration_errors

    return registration_errors(R["T"], R["T_gt"])


def chi2_gate(R: dict[str, np.ndarray], cal: InformationCalibration) -> np.ndarray:
    """The verification chi^2 of every record under a calibration."""
    out = np.empty(len(R["T"]))
    for i in range(len(out)):
        S = cal.coarse_inflation * R["S_kabsch"][i] + cal.gicp_inflation * np.linalg.pinv(R["H"][i])
        d = se3_log(invert(R["T_coarse"][i]) @ R["T"][i])
        out[i] = d @ np.linalg.solve(S, d)
    return out


def fit_calibration(R: dict[str, np.ndarray]) -> tuple[InformationCalibration, dict]:
    """Inflations that make the true errors' Mahalanobis distances chi^2(6)-like (median match).

    Uses the loop pairs whose GICP pose is right (TE < 0.3 m, RE < 1 deg):
    ``gicp_inflation = median(d^T H d) / 5.348`` with ``d = Log(T_gt^-1 T)``, and
    ``coarse_inflation = median(c^T S_kabsch^-1 c) / 5.348`` with ``c = Log(T_gt^-1 T_coarse)``.
    The diagnostics also hold the per-axis variances of the whitened errors (1 = calibrated).
    """
    re, te = true_errors(R)
    good = (R["kind"] == "loop") & (te < 0.3) & (re < 1.0) & R["coarse_ok"]
    q_g, q_n, q_c, w_g, w_c = [], [], [], [], []
    for i in np.flatnonzero(good):
        d = se3_log(invert(R["T_gt"][i]) @ R["T"][i])
        H = 0.5 * (R["H"][i] + R["H"][i].T)
        q_g.append(d @ H @ d)
        q_n.append(d @ H @ d / R["gicp_inliers"][i])
        lam, V = np.linalg.eigh(H)
        w_g.append(np.sqrt(np.maximum(lam, 0)) * (V.T @ d))        # whitened in H's eigenbasis
        dc = se3_log(invert(R["T_gt"][i]) @ R["T_coarse"][i])
        q_c.append(dc @ np.linalg.solve(R["S_kabsch"][i], dc))
        lam, V = np.linalg.eigh(R["S_kabsch"][i])
        w_c.append((V.T @ dc) / np.sqrt(lam))
    q_g, q_n, q_c = map(np.asarray, (q_g, q_n, q_c))
    k = float(np.median(q_g) / CHI2_6_MEDIAN)
    c = float(np.median(q_c) / CHI2_6_MEDIAN)
    cal = InformationCalibration(gicp_inflation=k, coarse_inflation=c)
    diag = dict(n=int(good.sum()), raw_median=float(np.median(q_g)), raw_mean=float(np.mean(q_g)),
                gicp_calibrated=q_g / k, coarse_calibrated=q_c / c,
                log_spread_raw=float(np.std(np.log(q_g))), log_spread_per_inlier=float(np.std(np.log(q_n))),
                log_spread_chi2_6=0.63,   # std of log(chi^2(6)): the floor for any calibration
                whitened_var_gicp=np.var(np.array(w_g), axis=0) / k,
                whitened_var_coarse=np.var(np.array(w_c), axis=0) / c)
    return cal, diag


def accepted(R: dict[str, np.ndarray], chi: np.ndarray, v: VerificationConfig, radius_index: int = 1) -> np.ndarray:
    """The verification decision of every record (``verify`` on the stored numbers)."""
    # no free space stored: the rule is not applied
    return accepted_by(*threshold_checks(R["inlier_ratios"][:, radius_index], chi, R["coarse_ok"],
                                         R["n_corr_inliers"], v))


def wrongly_posed(R: dict[str, np.ndarray]) -> np.ndarray:
    """Records whose GICP pose is off by >= 5 deg or >= 2 m, whatever the candidate."""
    re, te = true_errors(R)
    return (re >= 5.0) | (te >= 2.0)


def rates(R: dict[str, np.ndarray], cal: InformationCalibration, v: VerificationConfig,
          radius_index: int = 1, chi: np.ndarray | None = None) -> dict[str, float]:
    """Acceptance of loops, rejection of wrong candidates, and wrong poses among the accepted.
    ``chi``: the records' ``chi2_gate`` under ``cal`` when the caller has it already."""
    acc = accepted(R, chi2_gate(R, cal) if chi is None else chi, v, radius_index)
    loop = R["kind"] == "loop"
    wrong_pose = wrongly_posed(R)
    hard = R["kind"] == "hard"
    return dict(loops=int(loop.sum()), loop_accept=float(acc[loop].mean()),
                loops_registered=int((loop & ~wrong_pose).sum()),
                registered_loop_accept=float(acc[loop & ~wrong_pose].mean()),
                wrong=int((~loop).sum()), wrong_reject=float(1 - acc[~loop].mean()),
                hard=int(hard.sum()), hard_reject=float(1 - acc[hard].mean()) if hard.any() else float("nan"),
                accepted_wrong_pose=int((acc & wrong_pose).sum()), loops_wrong_pose=int((loop & wrong_pose).sum()))


def choose_thresholds(R: dict[str, np.ndarray], cal: InformationCalibration, min_accept: float = 0.95,
                      radius_index: int = 1, *, overlap: bool = False, overlap_margin: float = 0.1,
                      min_reject: float = 0.99) -> tuple[VerificationConfig, dict]:
    """The three thresholds, one rule each (``rates`` reports what they give):

    1. ``min_inlier_ratio``: the middle of the gap between the highest structure inlier
       ratio of any *wrongly posed* registration (RE >= 5 deg or TE >= 2 m, whatever the
       candidate) and the lowest of the correctly registered loop pairs (if they overlap:
       the value with the fewest of both errors).
    2. ``max_gicp_error``: the largest chi^2 of a correctly registered loop pair, rounded up
       to 2 significant digits -- the gate only fires beyond any correction a correct
       registration produced (it separated nothing on the validation worlds; see below).
    3. ``min_correspondence_inliers``: the count that, with 1 and 2, rejects the most wrong
       candidates while accepting at least ``min_accept`` of the loop pairs (ties: smaller).
    4. ``overlap_inlier_ratio`` (``overlap=True``; ours): the lowest inlier ratio on a 0.01
       grid, at least ``overlap_margin`` above that of every wrongly posed registration, at
       which the four rules together still reject at least ``min_reject`` of the wrong
       candidates; None when no value up to 0.95 does. The second condition binds: a "wrong
       candidate" may be a correct registration of two scans > 30 m apart that really
       overlap (the label counts it wrong all the same), and the overlap rule would pass it.
    """
    chi = chi2_gate(R, cal)
    inl = R["inlier_ratios"][:, radius_index]
    loop = R["kind"] == "loop"
    wrong_pose = wrongly_posed(R)
    good = loop & ~wrong_pose
    lo, hi = inl[wrong_pose].max(), inl[good].min()
    if lo < hi:
        ti = round(float(lo + hi) / 2, 2)
    else:
        grid = np.arange(0.05, 0.95, 0.01)
        ti = float(grid[np.argmin([((inl >= t) & wrong_pose).sum() + ((inl < t) & good).sum() for t in grid])])
    c_max = float(chi[good].max())
    tc = float(np.ceil(c_max / 10 ** (np.floor(np.log10(c_max)) - 1)) * 10 ** (np.floor(np.log10(c_max)) - 1))
    best = None
    for nc in range(3, 31):
        acc = (inl >= ti) & (chi <= tc) & (R["n_corr_inliers"] >= nc)
        if acc[loop].mean() < min_accept:
            break
        key = (1 - acc[~loop].mean(), -nc)
        if best is None or key > best[0]:
            best = (key, nc)
    v = VerificationConfig(min_inlier_ratio=ti, max_gicp_error=tc,
                           min_correspondence_inliers=3 if best is None else best[1])
    if overlap:
        v = with_overlap_threshold(R, cal, v, radius_index, overlap_margin, min_reject)
    return v, rates(R, cal, v, radius_index)


def with_overlap_threshold(R: dict[str, np.ndarray], cal: InformationCalibration, v: VerificationConfig,
                           radius_index: int = 1, margin: float = 0.1, min_reject: float = 0.99) -> VerificationConfig:
    """``v`` with ``overlap_inlier_ratio`` chosen by rule 4 of :func:`choose_thresholds` (None
    when no value qualifies), its other thresholds as they are."""
    chi = chi2_gate(R, cal)
    wrong_pose = wrongly_posed(R)
    wrong = R["kind"] != "loop"
    inl = R["inlier_ratios"][:, radius_index]
    lowest = max(v.min_inlier_ratio, float(inl[wrong_pose].max(initial=0.0)) + margin)
    for t in np.round(np.arange(np.ceil(lowest * 100 - 1e-6) / 100, 0.955, 0.01), 2):
        with_t = replace(v, overlap_inlier_ratio=float(t))
        if 1 - accepted(R, chi, with_t, radius_index)[wrong].mean() >= min_reject:
            return with_t
    return replace(v, overlap_inlier_ratio=None)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pinnet.registration.tuning", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--seeds", default="100-139")
    c.add_argument("--sensor", default="hdl64")
    c.add_argument("--out", required=True)
    c.add_argument("--true-pairs", type=int, default=15)
    c.add_argument("--from-seed", type=int, default=None, help="skip seeds below this one (resume)")
    c.add_argument("--describer", default="fpfh", choices=("fpfh", "pinnet"))
    c.add_argument("--weights", default=None, help="PinNet checkpoint (default: PinNet.load()'s)")
    c.add_argument("--threads", type=int, default=None, help="describer threads (default: the library's)")
    f = sub.add_parser("fit")
    f.add_argument("files", nargs="+")
    f.add_argument("--check", nargs="*", default=[], help="other record files to report the fitted rates on")
    f.add_argument("--default-calibration", action="store_true",
                   help="choose the thresholds under the shipped covariance calibration, not the refitted one "
                        "(for another describer behind the same registration)")
    f.add_argument("--overlap", action="store_true",
                   help="also choose overlap_inlier_ratio (rule 4 of choose_thresholds)")
    o = sub.add_parser("overlap", help="rule 4 alone, on top of a describer's shipped thresholds")
    o.add_argument("files", nargs="+")
    o.add_argument("--describer", default="pinnet")
    o.add_argument("--check", nargs="*", default=[], help="other record files to report the rates on")
    args = ap.parse_args(argv)
    if args.cmd == "overlap":
        from .information import DEFAULT_CALIBRATION

        R = _records(args.files)
        shipped = replace(VerificationConfig.for_describer(args.describer), overlap_inlier_ratio=None)
        v = with_overlap_threshold(R, DEFAULT_CALIBRATION, shipped)
        for name, cfg in (("shipped without it", shipped), ("with rule 4", v)):
            print(f"{name}: {cfg}\n  rates: {rates(R, DEFAULT_CALIBRATION, cfg)}")
            for other in args.check:
                print(f"  on {other}: {rates(_records([other]), DEFAULT_CALIBRATION, cfg)}")
        return
    if args.cmd == "collect":
        from pinnet.batch.describers import make_describer

        describer = make_describer(args.describer, args.weights, args.threads)
        seeds = [s for s in parse_seeds(args.seeds) if args.from_seed is None or s >= args.from_seed]
        if any(not 100 <= s <= 199 for s in seeds):
            raise SystemExit("tuning uses validation worlds only (seeds 100-199)")
        recs = []
        for s in seeds:
            t = time.perf_counter()
            recs += collect_world(s, describer, RegistrationConfig(), sensor=args.sensor,
                                  true_pairs=args.true_pairs)
            print(f"world {s}: {len(recs)} records, {time.perf_counter() - t:.1f} s", flush=True)
            np.savez_compressed(args.out, **stack_records(recs))   # after every world: resumable
        return
    R = _records(args.files)
    cal, diag = fit_calibration(R)
    print(f"calibration from {diag['n']} good loop pairs: gicp_inflation={cal.gicp_inflation:.4g} "
          f"coarse_inflation={cal.coarse_inflation:.4g}")
    print(f"  raw H: median d'Hd = {diag['raw_median']:.4g} (chi2(6) median 5.35), mean {diag['raw_mean']:.4g}")
    print(f"  log-spread raw H {diag['log_spread_raw']:.2f}, H/num_inliers {diag['log_spread_per_inlier']:.2f}, "
          f"chi2(6) itself {diag['log_spread_chi2_6']:.2f}")
    print(f"  whitened per-axis variance (1 = calibrated) gicp {np.round(diag['whitened_var_gicp'], 2)} "
          f"coarse {np.round(diag['whitened_var_coarse'], 2)}")
    for name in ("gicp_calibrated", "coarse_calibrated"):
        q = diag[name]
        print(f"  {name}: mean {q.mean():.2f} median {np.median(q):.2f} p90 {np.percentile(q, 90):.2f} "
              f"p99 {np.percentile(q, 99):.2f}")
    if args.default_calibration:
        from .information import DEFAULT_CALIBRATION

        cal = DEFAULT_CALIBRATION
        print(f"thresholds under the shipped calibration {cal}")
    v, r = choose_thresholds(R, cal, overlap=args.overlap)
    print(f"thresholds: {v}")
    print(f"  rates: {r}")
    for other in args.check:
        print(f"  on {other}: {rates(_records([other]), cal, v)}")


def join_records(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stacked record sets (``stack_records``' form) as one."""
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _records(files: list[str]) -> dict[str, np.ndarray]:
    """Record files (``collect`` or bench/verification_rates.py), without scalar metadata."""
    parts = []
    for p in files:
        with np.load(p, allow_pickle=False) as f:
            parts.append({k: f[k] for k in f.files if f[k].ndim})
    return join_records(parts)


if __name__ == "__main__":
    main()

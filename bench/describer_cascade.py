"""Later stages for the pairs verification rejects (``pinnet.registration.cascade``): loop
recall, loops kept, wrong candidates rejected and time per candidate for PinNet, FPFH and the
correspondence-free correlative search alone and in cascades, on the same candidates in one run.

    .venv/bin/python bench/describer_cascade.py --seeds 150-159                       # validation
    .venv/bin/python bench/describer_cascade.py --seeds 240-244 --pairs 40            # held-out
    .venv/bin/python bench/describer_cascade.py --seeds 240-244 --pairs 8 --sensor vlp16 --radius 20 --random-yaw

Candidates per world: ``--pairs`` loop pairs (sensors within ``--radius``), ``--far`` random
pairs more than 30 m apart, and for each loop pair's source the scan more than 30 m away
nearest by PinNet's d(P, Q) among the world's drawn scans (what a retrieval stage proposes:
"hard"). ``--random-yaw`` turns every scan about its sensor by its own random yaw (0-360 deg),
so relative rotations span up to 180 deg. Recall: RE < 5 deg and TE < 2 m after GICP; a
registration is accepted by its describer's thresholds (``VerificationConfig.for_describer``);
the last row also accepts a pair when two stages' rejected registrations agree on its pose
(``AgreementConfig``, opt-in); "accepted with a wrong pose" counts accepted candidates of any kind
whose pose is not within the recall bounds of the truth, "wrong accepted at their true pose" the
wrong candidates (> 30 m apart) accepted with a right pose -- scans that share the place (their true
structure overlap is printed); "sharing no place": the wrong candidates whose true structure
overlap is below any ratio verification accepts (``SHARED_PLACE``), which cannot pass at their
true pose. The tuned thresholds include the free-space rule (``verification.FREE_SPACE``); two
rows show the cascade without it. The default challenges a free-space acceptance by the
correlative search (``cascade.RivalConfig``), which leaves the challenged pose out of its search;
one row without the challenge, one with every later stage challenging, one with the search
refining every peak (the challenge before 2026-12-25 (e)). Time per candidate: the
description of both scans by every describer the candidate reached (each scan is described once and
its time charged to every candidate that uses it, as if described for it) plus the registration(s),
median over loops.
Each stage registers a candidate once; the cascades reuse those registrations.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

if __name__ == "__main__":
    for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):   # one BLAS thread, as registration_speed.py
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.batch.describers import make_describer  # noqa: E402
from pinnet.evaluation import registration_errors  # noqa: E402
from pinnet.progress import progress_bar  # noqa: E402
from pinnet.registration import (  # noqa: E402
    RegistrationConfig,
    Stage,
    VerificationConfig,
    inlier_ratio,
    inter_scan_distance,
    prepare_cloud,
    register,
    register_cascade,
    se3_exp,
    verify,
)
from pinnet.registration.cascade import AgreementConfig, RivalConfig  # noqa: E402
from pinnet.registration.correlative import correlative_register  # noqa: E402
from pinnet.registration.simulated import simulated_pairs  # noqa: E402
from pinnet.registration.tuning import STYLES  # noqa: E402
from pinnet.registration.verification import CORRELATIVE, FREE_SPACE, TUNED  # noqa: E402
from pinnet.training.splits import parse_seeds  # noqa: E402

CASCADE = ("pinnet", "fpfh", CORRELATIVE)   # register-pairs' default
# A wrong candidate "shares no place" when, at its true pose, less of the source's structure lies
# on the target than any verification path accepts (the free-space rule's ratio, the lowest):
# it cannot be accepted at its true pose, so each one accepted is a wrong constraint. The > 30 m
# label alone also counts scans that really overlap, which a map should accept.
SHARED_PLACE = min([FREE_SPACE.min_inlier_ratio] + [c.min_inlier_ratio for c in TUNED.values()])
# label: (stages in order, agreement, the free-space rule of the tuned thresholds on)
FULL_SEARCH = "the challenge refining every peak of the search"   # the default's before 2026-12-25 (e)
ORDERS = {"PinNet": (("pinnet",), None, True), "FPFH": (("fpfh",), None, True),
          "correlative search": ((CORRELATIVE,), None, True),
          "PinNet, then FPFH": (("pinnet", "fpfh"), None, True), "FPFH, then PinNet": (("fpfh", "pinnet"), None, True),
          "PinNet, then correlative": (("pinnet", CORRELATIVE), None, True),
          "PinNet, then FPFH, then correlative, unchallenged": (CASCADE, None, True),
          "PinNet, then FPFH, then correlative, with the rival challenge (default)": (CASCADE, None, True,
                                                                                     RivalConfig()),
          "the challenge by every later stage": (CASCADE, None, True, RivalConfig(challengers=None)),
          FULL_SEARCH: (CASCADE, None, True, RivalConfig()),
          "the cascade without the free-space rule": (CASCADE, None, False),
          "the cascade without the free-space rule, with agreement (opt-in)": (CASCADE, AgreementConfig(), False)}
DEFAULT = "PinNet, then FPFH, then correlative, with the rival challenge (default)"


def world_candidates(seed: int, args, rng: np.random.Generator) -> tuple[dict, list]:  # noqa: ANN001
    """The world's distinct scans {key: (scan, T_world)} and its candidates [(a, b, kind)]."""
    pairs = [p for p in simulated_pairs(seed, sensor=args.sensor, style=STYLES[seed % len(STYLES)],
                                        true_pairs=args.pairs, false_pairs=args.far, loop_radius=args.radius)
             if min(len(p.source), len(p.target)) >= 1000]
    scans: dict[tuple, tuple] = {}
    for p in pairs:
        for key, scan, T in ((p.key[1:3], p.source, p.T_world_source), (p.key[3:5], p.target, p.T_world_target)):
            if key not in scans:
                if args.random_yaw:   # turn the scan by R about its sensor: its pose becomes T R^-1
                    R = se3_exp(np.r_[0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi), 0.0, 0.0, 0.0])
                    scan = scan.copy()
                    scan[:, :3] = scan[:, :3] @ R[:3, :3].T
                    T = T @ np.linalg.inv(R)
                scans[key] = (scan, T)
    jobs = [(p.key[1:3], p.key[3:5], "loop" if p.is_loop else "far") for p in pairs]
    return scans, jobs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--seeds", default="150-159", help="worlds (validation 100-199, held-out 200-399)")
    ap.add_argument("--sensor", default="hdl64")
    ap.add_argument("--radius", type=float, default=5.0, help="loop pairs: sensors at most this far apart [m]")
    ap.add_argument("--pairs", type=int, default=16, help="loop pairs per world")
    ap.add_argument("--far", type=int, default=10, help="random pairs > 30 m apart per world")
    ap.add_argument("--random-yaw", action="store_true", help="turn every scan by its own random yaw")
    ap.add_argument("--threads", type=int, default=1, help="describer threads")
    ap.add_argument("--records", default=None, metavar="PKL", help="also pickle every candidate's registrations "
                    "by each stage (poses, inlier ratios, verdicts) for offline study")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    t_start = time.perf_counter()
    describers = {name: make_describer(name, None, args.threads) for name in ("pinnet", "fpfh")}
    verification = {(name, rule): VerificationConfig.for_describer(name, rule)
                    for name in (*describers, CORRELATIVE) for rule in (True, False)}
    cfg = RegistrationConfig()
    rng = np.random.default_rng(7)
    rows = {name: [] for name in ORDERS}   # per candidate: (ok, accepted, stages reached, seconds, TE, RE)
    ratios: dict[str, list] = {}           # stage -> [(kind, pose right, inlier ratio)]
    records: list[dict] = []               # per candidate, every stage's registration (--records)
    kinds: list[str] = []
    overlaps: list[float] = []             # per candidate, structure inlier ratio at the true pose
    for seed in seeds:
        scans, jobs = world_candidates(seed, args, rng)
        keys = list(scans)
        desc, desc_s = {}, {}
        bar = progress_bar(len(keys) * len(describers), f"world {seed}: describe", "scan")
        for name, d in describers.items():
            for k in keys:
                t = time.perf_counter()
                desc[name, k] = d.describe(scans[k][0])
                desc_s[name, k] = time.perf_counter() - t
                bar.update()
        bar.close()
        clouds = {k: prepare_cloud(scans[k][0], cfg.gicp.voxel) for k in keys}
        pos = {k: scans[k][1][:3, 3] for k in keys}
        for a, _, kind in [j for j in jobs if j[2] == "loop"]:
            far = [k for k in keys if np.linalg.norm(pos[k] - pos[a]) > 30.0]
            if far:
                d = [inter_scan_distance(desc["pinnet", a].descriptors, desc["pinnet", k].descriptors, cfg.s)
                     for k in far]
                jobs.append((a, far[int(np.argmin(d))], "hard"))
        bar = progress_bar(len(jobs), f"world {seed}: register", "candidate")
        for a, b, kind in jobs:
            T_gt = np.linalg.inv(scans[b][1]) @ scans[a][1]
            kinds.append(kind)
            done: dict = {}   # stage (or ("challenge", stage, pose, ...)) -> (result, seconds), each made once
            used: list = []                # what the current row's cascade called

            def timed(key, call):  # noqa: ANN001, ANN202
                used.append(key)
                if key not in done:
                    t = time.perf_counter()
                    done[key] = (call(), time.perf_counter() - t)
                return done[key][0]

            def made(name: str):  # noqa: ANN202
                if name == CORRELATIVE:
                    return timed(name, lambda: correlative_register(clouds[a], clouds[b], cfg))
                return timed(name, lambda: register(desc[name, a], desc[name, b], clouds[a], clouds[b], cfg))

            def challenged(name: str, T, metres: float, degrees: float):  # noqa: ANN001, ANN202
                if name != CORRELATIVE:
                    return made(name)
                return timed(("challenge", name, T.tobytes(), metres, degrees), lambda: correlative_register(
                    clouds[a], clouds[b], cfg, other_than=T, within=(metres, degrees)))

            for label, (order, agreement, free_space, *rival) in ORDERS.items():
                stages = [Stage(n, lambda n=n: made(n), verification[n, free_space],
                                None if label == FULL_SEARCH else lambda T, m, d, n=n: challenged(n, T, m, d))
                          for n in order]
                used.clear()
                c = register_cascade(stages, cfg.inlier_radius, agreement, *rival)   # rival: off unless given
                seconds = sum(done[k][1] for k in set(used)) + sum(desc_s[n, a] + desc_s[n, b] for n in set(c.tried)
                                                                    if n != CORRELATIVE)
                re, te = registration_errors(c.result.T[None], T_gt[None])
                rows[label].append((bool(re[0] < 5.0 and te[0] < 2.0), c.verdict.accepted, len(c.tried), seconds,
                                    float(te[0]), float(re[0])))
            # how much of the source's structure the target shows at the true pose: a "wrong"
            # candidate (> 30 m apart) with real overlap can be registered, and accepted, correctly
            overlap = inlier_ratio(clouds[a], clouds[b], T_gt, cfg.inlier_radius)
            overlaps.append(overlap)
            record = dict(seed=seed, kind=kind, T_gt=T_gt, true_overlap=overlap, stages={})
            for n, (r, _) in done.items():   # what each stage's inlier ratio says, for its threshold
                if not isinstance(n, str):   # a challenge's search, not the stage's own registration
                    continue
                re, te = registration_errors(r.T[None], T_gt[None])
                ratios.setdefault(n, []).append((kind, bool(re[0] < 5.0 and te[0] < 2.0), r.inlier_ratio))
                v = verify(r, verification[n, True])
                record["stages"][n] = dict(T=r.T, inlier_ratio=r.inlier_ratio, accepted=v.accepted,
                                           gicp_error_ok=v.gicp_error_ok, count=r.num_correspondence_inliers,
                                           coarse_ok=r.coarse_ok, gicp_error=r.gicp_error, free_space=r.free_space,
                                           information=r.information)
            records.append(record)
            bar.update()
        bar.close()
    kinds_a = np.array(kinds)
    loop, wrong, hard = kinds_a == "loop", kinds_a != "loop", kinds_a == "hard"
    print(f"# Describer cascade: {args.sensor}, loop pairs <= {args.radius:g} m"
          + (", every scan turned by a random yaw" if args.random_yaw else "")
          + f", worlds {args.seeds} ({loop.sum()} loop pairs, {wrong.sum()} wrong candidates of which {hard.sum()} hard)\n")
    true_overlap = np.array(overlaps)
    apart = wrong & (true_overlap < SHARED_PLACE)
    print(f"| method | loop recall | mean TE [m] / RE [deg] | loops accepted | wrong rejected | hard rejected "
          f"| wrong rejected, sharing no place ({apart.sum()}) "
          "| wrong accepted at their true pose | accepted with a wrong pose | loops that reached a 2nd describer "
          "| time per loop candidate [ms] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    harmless = {}
    for label, r in rows.items():
        ok, acc, reached, sec, te, re = (np.array(x) for x in zip(*r))
        good = ok & loop
        harmless[label] = acc & ok & wrong
        print(f"| {label} | {good.sum() / loop.sum():.1%} ({good.sum()}/{loop.sum()}) "
              f"| {te[good].mean():.3f} / {re[good].mean():.3f} "
              f"| {acc[loop].mean():.1%} ({acc[loop].sum()}/{loop.sum()}) "
              f"| {1 - acc[wrong].mean():.1%} ({(~acc[wrong]).sum()}/{wrong.sum()}) "
              f"| {1 - acc[hard].mean():.1%} | {(1 - acc[apart].mean()) if apart.any() else float('nan'):.1%} "
              f"| {harmless[label].sum()} | {(acc & ~ok).sum()} "
              f"| {(reached[loop] > 1).sum()} | {1e3 * np.median(sec[loop]):.0f} |", flush=True)
    default = harmless[DEFAULT]
    if default.any():
        print(f"\nWrong candidates (> 30 m apart) the default accepted at their true pose share structure: at the "
              f"true pose {np.median(true_overlap[default]):.2f} of the source's structure lies on the target "
              f"(median; min {true_overlap[default].min():.2f}), against "
              f"{np.median(true_overlap[wrong & ~default]):.2f} for the other wrong candidates.")
    print("\nStructure inlier ratio of each stage's own registrations (what its threshold is chosen on):\n")
    print("| stage | highest of a wrong pose | lowest of a right loop pose | right loop poses above the highest wrong one |")
    print("|---|---|---|---|")
    for n, xs in ratios.items():
        wrong_ir = [ir for kind, ok, ir in xs if not ok]
        right_ir = [ir for kind, ok, ir in xs if ok and kind == "loop"]
        top = max(wrong_ir, default=float("nan"))
        print(f"| {n} | {top:.3f} | {min(right_ir, default=float('nan')):.3f} "
              f"| {sum(ir > top for ir in right_ir)}/{len(right_ir)} |")
    if args.records:
        import pickle

        Path(args.records).write_bytes(pickle.dumps(records))
    print(f"\n(total {time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()

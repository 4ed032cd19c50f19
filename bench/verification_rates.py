"""Does verification keep true loops and reject wrong candidates on worlds it was never tuned on?

    .venv/bin/python bench/verification_rates.py                          # shipped PinNet, HDL-64, worlds 200-229
    .venv/bin/python bench/verification_rates.py --describer fpfh
    .venv/bin/python bench/verification_rates.py --sensor vlp16 --radius 20 --seeds 240-249

Per world (``pinnet.registration.tuning.collect_world``, the kind of records the thresholds
were chosen from on validation worlds: 100-109 for three of them, 100-139 for the overlap
rule): ``--pairs`` loop pairs (two scans within
``--radius`` m, not temporally adjacent), as many random pairs more than 30 m apart, and as
many hard wrong candidates (for a loop pair's source, the scan more than 30 m away that is
most similar by d(P, Q) -- what retrieval proposes). Each candidate goes through the engine's
default registration and is judged by ``pinnet.registration.verify`` with the describer's
shipped thresholds (``VerificationConfig.for_describer``) under the shipped covariance
calibration: nothing is fitted here. The issue's bound is >= 95 % of true loops kept and
>= 99 % of wrong candidates rejected.

Loops are also split by how far apart the two sensors are, and "accepted with a wrong pose"
counts accepted candidates whose pose is off by >= 5 deg or >= 2 m (a wrong loop in the
graph), whatever their label; the highest inlier ratio of any such pose, and the wrong
candidates that nevertheless registered correctly (scans > 30 m apart that really overlap),
are printed too. The records go to ``--records`` (with the settings that made them) after
every world, so an interrupted run resumes where it stopped; a file made with other
settings is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # see registration_speed.py: BLAS threads on 2 cores

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.progress import progress_bar  # noqa: E402
from pinnet.registration import RegistrationConfig, VerificationConfig  # noqa: E402
from pinnet.registration.information import DEFAULT_CALIBRATION  # noqa: E402
from pinnet.registration.tuning import (  # noqa: E402
    accepted,
    chi2_gate,
    collect_world,
    join_records,
    rates,
    stack_records,
    wrongly_posed,
)
from pinnet.training.splits import parse_seeds  # noqa: E402

DISTANCE_BINS = (0.0, 5.0, 10.0, 20.0, np.inf)   # m, loop pairs by sensor distance


def collect(seeds: list[int], describer, sensor: str, radius: float, pairs: int, records: Path | None,
            settings: str, whole: bool = False) -> dict[str, np.ndarray]:
    """The records of every world, resumed from ``records`` when it holds some of them (made
    with the same ``settings``; another file is refused, not mixed in)."""
    parts: list[dict[str, np.ndarray]] = []
    if records is not None and records.exists():
        with np.load(records, allow_pickle=False) as f:
            done = {k: f[k] for k in f.files}
        if str(done.pop("settings", "")) != settings:
            raise SystemExit(f"{records} holds records made with other settings; pass another --records")
        parts.append(done)
    have = set() if not parts else set(int(s) for s in parts[0]["seed"])
    bar = progress_bar(len(seeds), "worlds", "world")
    for s in dict.fromkeys(seeds):
        if s not in have:
            new = collect_world(s, describer, RegistrationConfig(), sensor=sensor, true_pairs=pairs,
                                far_pairs=pairs, hard_pairs=pairs, loop_radius=radius, whole=whole)
            if new:
                parts.append(stack_records(new))
                if records is not None:   # after every world, atomically: an interrupted run resumes
                    tmp = records.with_name(records.name + ".part.npz")
                    np.savez_compressed(tmp, settings=np.array(settings), **join_records(parts))
                    os.replace(tmp, records)
        bar.update()
    bar.close()
    if not parts:
        raise SystemExit(f"worlds {seeds} gave no candidates")
    R = join_records(parts)
    keep = np.isin(R["seed"], seeds)
    return {k: v[keep] for k, v in R.items()}


def report(R: dict[str, np.ndarray], verification: VerificationConfig, chi: np.ndarray) -> dict:
    """``tuning.rates`` plus loop acceptance per distance bin, and what separates wrong poses
    from right ones (the numbers the overlap rule stands on). ``chi``: the records'
    ``chi2_gate`` under the shipped calibration."""
    out = rates(R, DEFAULT_CALIBRATION, verification, chi=chi)
    acc = accepted(R, chi, verification)
    wrong_pose = wrongly_posed(R)
    loop = R["kind"] == "loop"
    ratio = R["inlier_ratios"][:, 1]
    out["bins"] = []
    for lo, hi in zip(DISTANCE_BINS[:-1], DISTANCE_BINS[1:]):
        m = loop & (R["distance"] >= lo) & (R["distance"] < hi)
        if m.any():
            good = m & ~wrong_pose
            out["bins"].append(dict(lo=lo, hi=hi, loops=int(m.sum()), accepted=float(acc[m].mean()),
                                    registered=float(good.sum() / m.sum()),
                                    registered_kept=float(acc[good].mean()) if good.any() else float("nan")))
    overlapping = ~loop & ~wrong_pose   # "wrong" by the > 30 m label, yet registered correctly
    out["max_wrong_pose_inlier_ratio"] = float(ratio[wrong_pose].max(initial=0.0))
    out["wrong_registered_correctly"] = int(overlapping.sum())
    if overlapping.any():
        out["wrong_registered_correctly_ratios"] = [float(ratio[overlapping].min()), float(ratio[overlapping].max())]
        out["wrong_registered_correctly_metres"] = [float(R["distance"][overlapping].min()),
                                                    float(R["distance"][overlapping].max())]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:2]))
    ap.add_argument("--describer", default="pinnet", choices=("pinnet", "fpfh"))
    ap.add_argument("--weights", default=None, help="PinNet weights (default: PinNet.load()'s)")
    ap.add_argument("--seeds", default="200-229", help="held-out worlds (200-399; validation 100-199 also allowed)")
    ap.add_argument("--sensor", default="hdl64", help="simulated sensor (hdl64, vlp16, os1-64, ...)")
    ap.add_argument("--radius", type=float, default=5.0, help="loop pairs: sensors at most this far apart [m]")
    ap.add_argument("--pairs", type=int, default=10, help="loop, far and hard candidates per world (each)")
    ap.add_argument("--threads", type=int, default=2, help="describer threads")
    ap.add_argument("--records", type=Path, default=None, help="npz of raw records (written after every world; resumes)")
    ap.add_argument("--whole-register", action="store_true", help="register through pinnet.registration.register "
                    "(with the upright hypothesis, as register-pairs does) instead of the engine's one coarse pose "
                    "+ GICP")
    ap.add_argument("--out", type=Path, default=None, help="JSON with the rates")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    if any(s < 100 for s in seeds):
        raise SystemExit("worlds 0-99 are training worlds; verify on validation (100-199) or held-out (200-399) ones")
    from pinnet.batch.describers import make_describer

    describer = make_describer(args.describer, args.weights, args.threads)
    # the records hold no scans, so the free-space rule cannot be applied: the tuned thresholds without it
    verification = VerificationConfig.for_describer(args.describer, free_space=False)
    records = args.records
    if records is not None and records.suffix != ".npz":
        records = Path(f"{records}.npz")   # the name numpy writes anyway
    settings = dict(describer=args.describer, weights=args.weights, sensor=args.sensor, radius=args.radius,
                    pairs=args.pairs)
    if args.whole_register:     # only then, so that record files made before the switch still resume
        settings["whole"] = True
    settings = json.dumps(settings, sort_keys=True)
    t0 = time.perf_counter()
    R = collect(seeds, describer, args.sensor, args.radius, args.pairs, records, settings, args.whole_register)
    chi = chi2_gate(R, DEFAULT_CALIBRATION)   # a per-record loop: once for both rows
    r = report(R, verification, chi)
    seconds = time.perf_counter() - t0
    path = ", through register (upright hypothesis)" if args.whole_register else ""
    print(f"\n## Verification, {args.describer}{path}, {args.sensor}, loops <= {args.radius:g} m, worlds {args.seeds} "
          f"({seconds:.0f} s)\n\nthresholds {verification}\n")
    rows = [("shipped, without the free-space rule", r)]
    if verification.overlap_inlier_ratio is not None:   # what the overlap rule adds, from the same records
        rows.append(("without the overlap rule", report(R, replace(verification, overlap_inlier_ratio=None), chi)))
    print("| thresholds | loop pairs | kept | wrong candidates | rejected | hard ones rejected "
          "| accepted with a wrong pose |")
    print("|---|---|---|---|---|---|---|")
    for name, x in rows:
        print(f"| {name} | {x['loops']} | {x['loop_accept']:.1%} | {x['wrong']} | {x['wrong_reject']:.1%} | "
              f"{x['hard_reject']:.1%} ({x['hard']}) | {x['accepted_wrong_pose']} |")
    print(f"\nloops registered correctly (RE < 5 deg, TE < 2 m): {r['loops_registered']} of {r['loops']}, "
          f"of which kept {r['registered_loop_accept']:.1%}\n")
    print("| sensors apart | loops | registered correctly | kept | kept of those registered correctly |")
    print("|---|---|---|---|---|")
    for b in r["bins"]:
        hi = "" if np.isinf(b["hi"]) else f"{b['hi']:g}"
        print(f"| {b['lo']:g}-{hi} m | {b['loops']} | {b['registered']:.1%} | {b['accepted']:.1%} "
              f"| {b['registered_kept']:.1%} |")
    print(f"\nhighest structure inlier ratio of a wrongly posed registration: {r['max_wrong_pose_inlier_ratio']:.2f}")
    if r["wrong_registered_correctly"]:
        (a, b), (m0, m1) = r["wrong_registered_correctly_ratios"], r["wrong_registered_correctly_metres"]
        print(f"wrong candidates (by the > 30 m label) that registered correctly: {r['wrong_registered_correctly']} "
              f"of {r['wrong']}, inlier ratios {a:.2f}-{b:.2f}, {m0:.0f}-{m1:.0f} m apart")
    if args.out:
        args.out.write_text(json.dumps(dict(vars(args) | dict(records=str(records), out=str(args.out)),
                                            verification=vars(verification), seconds=seconds,
                                            rates=dict(rows)), indent=1, default=float))


if __name__ == "__main__":
    main()

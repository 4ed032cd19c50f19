"""Does verification keep true loops and reject wrong candidates on worlds it was never tuned on?

    .venv/bin/python bench/verification_rates.py                          # shipped PinNet, HDL-64, worlds 200-229
    .venv/bin/python bench/verification_rates.py --describer fpfh
    .venv/bin/python bench/verification_rates.py --sensor vlp16 --radius 20 --seeds 240-249

Per world (``pinnet.registration.tuning.collect_world``, the records the thresholds were
chosen from on validation worlds 100-109): ``--pairs`` loop pairs (two scans within
``--radius`` m, not temporally adjacent), as many random pairs more than 30 m apart, and as
many hard wrong candidates (for a loop pair's source, the scan more than 30 m away that is
most similar by d(P, Q) -- what retrieval proposes). Each candidate goes through the engine's
default registration and is judged by ``pinnet.registration.verify`` with the describer's
shipped thresholds (``VerificationConfig.for_describer``) under the shipped covariance
calibration: nothing is fitted here. The issue's bound is >= 95 % of true loops kept and
>= 99 % of wrong candidates rejected.

Loops are also split by how far apart the two sensors are, and "accepted with a wrong pose"
counts accepted candidates whose pose is off by >= 5 deg or >= 2 m (a wrong loop in the
graph), whatever their label. The records go to ``--records`` after every world, so an
interrupted run resumes where it stopped.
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
from pinnet.registration.tuning import accepted, chi2_gate, collect_world, rates, stack_records, true_errors  # noqa: E402
from pinnet.training.splits import parse_seeds  # noqa: E402

DISTANCE_BINS = (0.0, 5.0, 10.0, 20.0, np.inf)   # m, loop pairs by sensor distance


def collect(seeds: list[int], describer, sensor: str, radius: float, pairs: int, records: Path | None) -> dict:
    """The records of every world, resumed from ``records`` when it holds some of them."""
    done: dict[str, np.ndarray] | None = None
    if records is not None and records.exists():
        done = dict(np.load(records, allow_pickle=False))
    have = set() if done is None else set(int(s) for s in done["seed"])
    recs: list[dict] = []
    bar = progress_bar(len(seeds), "worlds", "world")
    for s in seeds:
        if s not in have:
            recs += collect_world(s, describer, RegistrationConfig(), sensor=sensor, true_pairs=pairs,
                                  far_pairs=pairs, hard_pairs=pairs, loop_radius=radius)
            if records is not None:
                np.savez_compressed(records, **_joined(done, recs))
        bar.update()
    bar.close()
    R = _joined(done, recs)
    keep = np.isin(R["seed"], seeds)
    return {k: v[keep] for k, v in R.items()}


def _joined(done: dict | None, recs: list[dict]) -> dict[str, np.ndarray]:
    new = stack_records(recs) if recs else None
    if done is None or new is None:
        return done if new is None else new
    return {k: np.concatenate([done[k], new[k]]) for k in done}


def report(R: dict[str, np.ndarray], verification: VerificationConfig) -> dict:
    """``tuning.rates`` plus loop acceptance per distance bin."""
    out = rates(R, DEFAULT_CALIBRATION, verification)
    acc = accepted(R, chi2_gate(R, DEFAULT_CALIBRATION), verification)
    re, te = true_errors(R)
    loop = R["kind"] == "loop"
    out["bins"] = []
    for lo, hi in zip(DISTANCE_BINS[:-1], DISTANCE_BINS[1:]):
        m = loop & (R["distance"] >= lo) & (R["distance"] < hi)
        if m.any():
            out["bins"].append(dict(lo=lo, hi=hi, loops=int(m.sum()), accepted=float(acc[m].mean()),
                                    registered=float(((re[m] < 5.0) & (te[m] < 2.0)).mean())))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:2]))
    ap.add_argument("--describer", default="pinnet", choices=("pinnet", "fpfh"))
    ap.add_argument("--weights", default=None, help="PinNet weights (default: PinNet.load()'s)")
    ap.add_argument("--seeds", default="200-229", help="held-out worlds (200-299; validation 100-199 also allowed)")
    ap.add_argument("--sensor", default="hdl64", help="simulated sensor (hdl64, vlp16, os1-64, ...)")
    ap.add_argument("--radius", type=float, default=5.0, help="loop pairs: sensors at most this far apart [m]")
    ap.add_argument("--pairs", type=int, default=10, help="loop, far and hard candidates per world (each)")
    ap.add_argument("--threads", type=int, default=2, help="describer threads")
    ap.add_argument("--records", type=Path, default=None, help="npz of raw records (written after every world; resumes)")
    ap.add_argument("--out", type=Path, default=None, help="JSON with the rates")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    if any(s < 100 for s in seeds):
        raise SystemExit("worlds 0-99 are training worlds; verify on validation (100-199) or held-out (200-299) ones")
    from pinnet.batch.describers import make_describer

    describer = make_describer(args.describer, args.weights, args.threads)
    verification = VerificationConfig.for_describer(args.describer)
    t0 = time.perf_counter()
    R = collect(seeds, describer, args.sensor, args.radius, args.pairs, args.records)
    r = report(R, verification)
    seconds = time.perf_counter() - t0
    span = args.seeds
    print(f"\n## Verification, {args.describer}, {args.sensor}, loops <= {args.radius:g} m, worlds {span} "
          f"({seconds:.0f} s)\n\nthresholds {verification}\n")
    rows = [("shipped", r)]
    if verification.overlap_inlier_ratio is not None:   # what the overlap rule adds, from the same records
        rows.append(("without the overlap rule", report(R, replace(verification, overlap_inlier_ratio=None))))
    print("| thresholds | loop pairs | kept | wrong candidates | rejected | hard ones rejected "
          "| accepted with a wrong pose |")
    print("|---|---|---|---|---|---|---|")
    for name, x in rows:
        print(f"| {name} | {x['loops']} | {x['loop_accept']:.1%} | {x['wrong']} | {x['wrong_reject']:.1%} | "
              f"{x['hard_reject']:.1%} ({x['hard']}) | {x['accepted_wrong_pose']} |")
    print(f"\nloops registered correctly (RE < 5 deg, TE < 2 m): {r['loops_registered']} of {r['loops']}, "
          f"of which kept {r['registered_loop_accept']:.1%}\n")
    print("| sensors apart | loops | registered correctly | kept |")
    print("|---|---|---|---|")
    for b in r["bins"]:
        hi = "" if np.isinf(b["hi"]) else f"{b['hi']:g}"
        print(f"| {b['lo']:g}-{hi} m | {b['loops']} | {b['registered']:.1%} | {b['accepted']:.1%} |")
    if args.out:
        args.out.write_text(json.dumps(dict(vars(args) | dict(records=str(args.records), out=str(args.out)),
                                            verification=vars(verification), seconds=seconds,
                                            rates=dict(rows)), indent=1, default=float))


if __name__ == "__main__":
    main()

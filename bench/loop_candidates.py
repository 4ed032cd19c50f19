"""Which registered candidate should a loop query report? Rules compared on one sequence.

    .venv/bin/python bench/loop_candidates.py SEQ [--weights W] [--top 8] [--cache C.json]

The engine (``pinnet.batch.engine``) registers the ``--top`` best candidates of every query
by d(P, Q) (mutual matches, clique, SVD, GICP, verification) once, and keeps every
candidate's d(P, Q), registered translation and verdict (``--cache``: a JSON file reused by
later runs). Then each rule picks one candidate per query -- or none -- and the paper's
place-recognition protocol (pinnet.evaluation: top-1 per query among j < i - 50, TP when the
match lies within 5 m, F1max and AP) scores the picks, ranked by the picked candidate's
d(P, Q). Rules, over the first n candidates:

* ``first``: the best by d(P, Q) (n = 1: the paper's protocol);
* ``nearest-verified``: the verified candidate with the shortest registered translation,
  else the first (``EngineConfig.register_top`` = n, the engine's default rule);
* ``verified-within``: the first verified candidate whose registered translation is below
  the radius; none when there is none (a loop the engine itself places farther than the
  radius is not "the same place");
* ``within``: the first candidate whose registered translation is below the radius,
  verified or not; none when there is none.

The radius of the last two is the protocol's revisit radius (5 m): it is the definition of a
place, not a tuned threshold. Only GT poses of SEQ are read to score the rules, never to pick.
Choose on validation worlds (100-199), report on held-out ones (bench/place_recognition.py).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

if __name__ == "__main__":
    for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.batch.describers import make_describer  # noqa: E402
from pinnet.batch.detect_loops import choose_registration  # noqa: E402
from pinnet.batch.engine import EngineConfig, LoopEngine  # noqa: E402
from pinnet.batch.scans import ground_truth_poses, open_scans  # noqa: E402
from pinnet.evaluation.place_recognition import precision_recall_curve, previous_frames  # noqa: E402

EXCLUDE = 50
RADIUS = 5.0   # the protocol's revisit radius (DESIGN.md "Metrics")


def collect(seq: Path, weights: str | None, top: int, threads: int) -> list[dict]:
    """Every query's ``top`` candidates: frame, d(P, Q), registered translation, verdict."""
    from pinnet.progress import progress_bar

    scans = open_scans(seq)
    describer = make_describer("pinnet", weights, threads)
    engine = LoopEngine(describer.dim, describer.max_keypoints, EngineConfig(exclude=EXCLUDE, register_top=top),
                        describer.name)
    queries = []
    with progress_bar(len(scans), f"registering {top} candidates per query", "scan") as bar:
        for i in range(len(scans)):
            scan = scans[i]
            desc = describer.describe(scan)
            cands = []
            for c in engine.best_matches(i, desc, top):
                reg = engine.register(i, desc, c.frame_index, lambda k: scan if k == i else scans[k])
                cands.append({"frame": c.frame_index, "distance": float(c.distance),
                              "translation": float(np.linalg.norm(reg.T[:3, 3])),
                              "accepted": bool(reg.verdict.accepted)})
            queries.append({"query": i, "candidates": cands})
            engine.add(i, desc)
            bar.update(1)
    return queries


def pick(cands: list[dict], rule: str, n: int) -> dict | None:
    """The candidate ``rule`` reports among the first ``n`` (module docstring), or None; the
    two engine rules are the engine's own function."""
    cands = cands[:n]
    if not cands:
        return None
    if rule == "first":
        return cands[0]
    if rule == "within":
        return next((c for c in cands if c["translation"] < RADIUS), None)
    radius = {"nearest-verified": None, "verified-within": RADIUS}[rule]
    k = choose_registration([c["translation"] for c in cands], [c["accepted"] for c in cands], radius)
    return None if k is None else cands[k]


def score(queries: list[dict], poses: np.ndarray, rule: str, n: int) -> tuple[float, float]:
    picks = [pick(q["candidates"], rule, n) for q in queries]
    q = np.array([x["query"] for x in queries])
    m = np.array([-1 if p is None else p["frame"] for p in picks])
    d = np.array([np.inf if p is None else p["distance"] for p in picks])
    curve = precision_recall_curve(q, m, d, poses, searchable=previous_frames(EXCLUDE), radius=RADIUS)
    return curve.f1max, curve.ap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("sequence", type=Path, help="KITTI-layout sequence with poses.txt (to score only)")
    ap.add_argument("--weights", default=None, help="PinNet checkpoint (default: the shipped one)")
    ap.add_argument("--top", type=int, default=8, help="candidates registered per query")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None, help="JSON of the registered candidates (reused)")
    args = ap.parse_args()
    made_with = {"sequence": str(args.sequence.resolve()), "weights": args.weights, "top": args.top}
    cached = json.loads(args.cache.read_text()) if args.cache is not None and args.cache.is_file() else None
    if cached is not None and cached.get("made_with") != made_with:
        raise SystemExit(f"{args.cache} was collected with {cached.get('made_with')}, not {made_with}")
    if cached is not None:
        queries = cached["queries"]
    else:
        queries = collect(args.sequence, args.weights, args.top, args.threads)
        if args.cache is not None:
            args.cache.write_text(json.dumps({"made_with": made_with, "queries": queries}))
    poses = ground_truth_poses(args.sequence)
    top = max((len(q["candidates"]) for q in queries), default=0)
    ns = [n for n in (1, 2, 4, 8, 16) if n <= top]
    print(f"{args.sequence}: {len(queries)} queries, up to {top} registered candidates each")
    print(f"{'rule':18s}" + "".join(f"  n={n:<2d} F1max / AP" for n in ns))
    for rule in ("first", "nearest-verified", "verified-within", "within"):
        cells = "".join("  {:.3f} / {:.3f}   ".format(*score(queries, poses, rule, n)) for n in ns)
        print(f"{rule:18s}{cells}")


if __name__ == "__main__":
    main()

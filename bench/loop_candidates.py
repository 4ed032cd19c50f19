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

``--shortlists 16,64,1000`` also asks whether lost revisits are the global-key shortlist's
fault or d(P, Q)'s: for each shortlist length, the share of revisit queries whose best-ranked
frame, or any of the ``--top`` best, truly lies within the radius (descriptions only, no
registration).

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
from pinnet.evaluation.place_recognition import (  # noqa: E402
    positions_from_poses,
    precision_recall_curve,
    previous_frames,
    revisit_positives,
)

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


def shortlist_depth(seq: Path, weights: str | None, top: int, threads: int, shortlists: list[int],
                    poses: np.ndarray) -> dict[int, tuple[float, float]]:
    """Per shortlist length: (share of revisit queries whose best frame by d(P, Q) is truly
    within the radius, share with one among the ``top`` best)."""
    from pinnet.progress import progress_bar

    scans = open_scans(seq)
    describer = make_describer("pinnet", weights, threads)
    with progress_bar(len(scans), "describing", "scan") as bar:
        descriptions = []
        for i in range(len(scans)):
            descriptions.append(describer.describe(scans[i]))
            bar.update(1)
    revisit = revisit_positives(poses, searchable=previous_frames(EXCLUDE), radius=RADIUS)
    pos = positions_from_poses(poses)
    out = {}
    for k in shortlists:
        engine = LoopEngine(describer.dim, describer.max_keypoints,
                            EngineConfig(exclude=EXCLUDE, k_shortlist=k, register=False), describer.name)
        first, any_ = [], []
        for i, desc in enumerate(descriptions):
            if revisit[i]:
                near = [np.linalg.norm(pos[c.frame_index] - pos[i]) < RADIUS for c in engine.best_matches(i, desc, top)]
                first.append(bool(near) and near[0])
                any_.append(any(near))
            engine.add(i, desc)
        out[k] = (float(np.mean(first)), float(np.mean(any_))) if first else (float("nan"), float("nan"))
    return out


def misses(queries: list[dict], poses: np.ndarray, n: int) -> dict[str, int]:
    """Where the revisit queries go under ``verified-within`` of ``n``: found (a reported
    loop within the radius); a *wrong pick* (a loop reported, but truly farther); or no loop,
    lost at *retrieval* (no candidate truly within the radius among the n best by d(P, Q)),
    at *verification* (one there, none of those accepted) or at *registration* (one accepted,
    but registered at or beyond the radius)."""
    q = np.array([x["query"] for x in queries])
    revisit = revisit_positives(poses, q, searchable=previous_frames(EXCLUDE), radius=RADIUS)
    pos = positions_from_poses(poses)
    out = {"revisits": int(revisit.sum()), "found": 0, "wrong pick": 0, "retrieval": 0, "verification": 0,
           "registration": 0}
    for x, is_revisit in zip(queries, revisit):
        if not is_revisit:
            continue
        near = [c for c in x["candidates"][:n] if np.linalg.norm(pos[c["frame"]] - pos[x["query"]]) < RADIUS]
        picked = pick(x["candidates"], "verified-within", n)
        if picked is not None:
            out["found" if np.linalg.norm(pos[picked["frame"]] - pos[x["query"]]) < RADIUS else "wrong pick"] += 1
        elif not near:
            out["retrieval"] += 1
        elif not any(c["accepted"] for c in near):
            out["verification"] += 1
        else:
            out["registration"] += 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("sequence", type=Path, help="KITTI-layout sequence with poses.txt (to score only)")
    ap.add_argument("--weights", default=None, help="PinNet checkpoint (default: the shipped one)")
    ap.add_argument("--top", type=int, default=8, help="candidates registered per query")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None, help="JSON of the registered candidates (reused)")
    ap.add_argument("--shortlists", default=None,
                    help="comma-separated global-key shortlist lengths to compare (e.g. 16,64,1000)")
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
    print("revisit queries under verified-within (found, wrong pick / no loop: lost at retrieval, verification, "
          "registration):")
    for n in ns:
        m = misses(queries, poses, n)
        print(f"  n={n:<2d} {m['revisits']} revisits: {m['found']} found, {m['wrong pick']} wrong / {m['retrieval']} / "
              f"{m['verification']} / {m['registration']}")
    if args.shortlists:
        depth = shortlist_depth(args.sequence, args.weights, args.top, args.threads,
                                [int(k) for k in args.shortlists.split(",")], poses)
        print(f"revisit queries with a frame within {RADIUS:g} m: best-ranked / among the {args.top} best by d(P, Q)")
        for k, (first, any_) in depth.items():
            print(f"  shortlist {k:<5d} {first:.3f} / {any_:.3f}")


if __name__ == "__main__":
    main()

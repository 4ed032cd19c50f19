"""Place recognition side by side on held-out simulated worlds: Scan Context, FPFH + the
loop-closure engine, PinNet + the engine, MapClosures.

    .venv/bin/python bench/place_recognition.py [--work DIR] [--out results.json] [--sequences 2]
        [--frames 600] [--weights W] [--no-register] [--methods scancontext,fpfh,pinnet,mapclosures]

Data. Single-robot 64-beam sequences simulated from world seeds of the *evaluation* split
(200-399; never trained or tuned on), town style, sensors alternating hdl64 / os1-64. The
first seeds from 200 up whose planned drive has at least ``--min-revisits`` (100) revisit
queries (a frame j < i - 50 within 5 m) are taken -- chosen from the ground-truth drive alone,
before any method runs, the way KITTI's loop sequences (00, 02, 05, 08) are. Sequences are
cached under ``--work`` (default: a folder in the system temp dir) and reused by later runs.

Protocol (identical for every method, pinnet.evaluation): each frame i is a query against
frames j < i - 50; top-1 match and its distance (lower = more similar); a detection is a TP
when the match lies within 5 m; F1max and AP from the exact PR curve. The detectors never
read the pose files (``pinnet.batch``).

Methods
* ``scancontext``: the project's Scan Context (20 x 60, ring-key shortlist of 10).
* ``fpfh``: ``pinnet detect-loops --describer fpfh``: FPFH (1000 keypoints) -> descriptor
  database (fp16, key shortlist 16) -> d(P, Q) -> registration of the best candidate (mutual
  matches, clique, SVD, GICP) and verification. Scored by d(P, Q); the extra row
  ``fpfh + verified`` keeps only the candidates verification accepted (the engine's actual
  loop closures; rejected ones count as "no detection").
* ``pinnet``: the same engine with the PinNet describer; "no weights" until a trained
  checkpoint exists (``--weights``, ``PINNET_WEIGHTS`` or pinnet/weights/pinnet-cpu.pt).
* ``mapclosures``: MapClosures (PyPI ``map-closures``, extra ``bench``; skipped when it is not
  importable). Reduced to the per-frame protocol: each scan's own BEV density map is one
  "local map" (upstream accumulates ~100 m of KISS-ICP-registered scans per map and so
  answers per map, not per frame); the top-``exclude + 10`` candidates by HBST are aligned and
  the best-supported one older than the exclusion window is the match, with distance
  1 / (1 + inliers).

Per-scan runtime: mean wall time per frame of describe + query (+ register for the engine),
disk I/O excluded, measured in this one process on a shared 2-core machine: compare rows of
one run, not runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

if __name__ == "__main__":
    # single-threaded BLAS for the many small descriptor matmuls (see bench/registration_speed.py)
    for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.batch.describers import DescriberUnavailable, make_describer  # noqa: E402
from pinnet.batch.detect_loops import DetectLoopsConfig, detect_loops  # noqa: E402
from pinnet.batch.engine import EngineConfig  # noqa: E402
from pinnet.batch.evaluate import evaluate_loops, write_json  # noqa: E402
from pinnet.batch.jsonl import JsonLinesWriter  # noqa: E402
from pinnet.batch.scans import open_scans  # noqa: E402
from pinnet.training.splits import EVALUATION_SEEDS  # noqa: E402

METHODS = ("scancontext", "fpfh", "pinnet", "mapclosures")
SENSORS = ("hdl64", "os1-64")
STYLE = "town"
EXCLUDE = 50


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---- sequences ---------------------------------------------------------------------------------

def pick_sequences(count: int, frames: int, min_revisits: int) -> list[dict]:
    """The first evaluation seeds whose planned GT drive revisits enough (module docstring)."""
    from pinnet.simulator import SimulationConfig, World, plan_fleet
    from pinnet.simulator.groundtruth import revisits

    out = []
    for seed in EVALUATION_SEEDS:
        sensor = SENSORS[len(out) % len(SENSORS)]
        cfg = SimulationConfig(world_seed=seed, style=STYLE, robots=1, frames=frames, sensor=sensor)
        poses = next(iter(plan_fleet(World(seed, STYLE), cfg).values()))
        rv = revisits(poses, exclude=EXCLUDE)["queries_with_revisit"]
        log(f"seed {seed}: {rv} revisit queries in {frames} frames")
        if rv >= min_revisits:
            out.append({"seed": seed, "style": STYLE, "sensor": sensor, "frames": frames, "revisit_queries": rv})
            if len(out) == count:
                return out
    raise SystemExit(f"only {len(out)} evaluation seeds have >= {min_revisits} revisit queries in {frames} frames")


def simulated(work: Path, spec: dict) -> Path:
    """The sequence folder, simulated once and cached (reused when complete)."""
    from pinnet.simulator import SimulationConfig, simulate

    root = work / f"seed{spec['seed']}-{spec['style']}-{spec['sensor']}-{spec['frames']}"
    seq = root / "robot0"
    velodyne = seq / "velodyne"
    if (root / "summary.json").is_file() and velodyne.is_dir() and len(list(velodyne.glob("*.bin"))) == spec["frames"]:
        log(f"reusing {seq}")
        return seq
    log(f"simulating {root} ...")
    cfg = SimulationConfig(world_seed=spec["seed"], style=spec["style"], robots=1, frames=spec["frames"],
                           sensor=spec["sensor"])
    simulate(cfg, root, progress=True)
    return seq


# ---- methods -----------------------------------------------------------------------------------

def run_engine(method: str, seq: Path, out: Path, describer, register: bool,  # noqa: ANN001
               register_top: int = 1, loop_radius: float | None = None, track_loops: int = 0,
               track_prior: bool = True) -> dict:
    cfg = DetectLoopsConfig(describer=method, engine=EngineConfig(exclude=EXCLUDE, register=register,
                                                                  register_top=register_top,
                                                                  loop_radius=loop_radius, track_loops=track_loops,
                                                                  track_prior=track_prior))
    s = detect_loops(seq, out, cfg, describer=describer)
    return {"ms_per_scan": s.per_scan_ms, "stages_ms": {k: v["median"] for k, v in s.timings_ms.items()},
            "accepted": s.accepted, "registered": s.registered}


def verified_only(src: Path, dst: Path) -> None:
    """A copy of an engine result keeping only verified matches (others: no detection)."""
    with JsonLinesWriter(dst) as w:
        for line in src.read_text().splitlines():
            d = json.loads(line)
            if d.get("accepted") is not True:
                d.update(match=None, distance=None, T=None)
            w.write(d)


def run_mapclosures(seq: Path, out: Path, mc_module) -> dict:  # noqa: ANN001
    """MapClosures per frame (module docstring); writes the detect-loops JSONL schema."""
    from pinnet.batch.timing import StageTimer
    from pinnet.progress import progress_bar

    config_mod, mc_cls = mc_module
    mc = mc_cls(config_mod.MapClosuresConfig())
    scans = open_scans(seq)
    timer = StageTimer()
    bar = progress_bar(len(scans), "mapclosures", "scan")
    with JsonLinesWriter(out) as w:
        for i in range(len(scans)):
            pts = np.ascontiguousarray(scans[i][:, :3], np.float64)
            with timer("query"):
                cands = mc.get_top_k_closures(i, pts, EXCLUDE + 10)
            best, inliers = None, -1
            for c in cands:
                other = c.source_id if c.target_id == i else c.target_id
                if other < i - EXCLUDE and c.number_of_inliers > inliers:
                    best, inliers = int(other), int(c.number_of_inliers)
            w.write({"query": i, "match": best, "distance": None if best is None else 1.0 / (1.0 + inliers),
                     "T": None, "accepted": None})
            bar.update(1)
    bar.close()
    t = timer.summary()["query"]
    return {"ms_per_scan": round(t["total"] / len(scans), 2), "stages_ms": {"query": t["median"]}}


def import_mapclosures():  # noqa: ANN201
    try:
        from map_closures import config as config_mod
        from map_closures.map_closures import MapClosures
    except ImportError as exc:
        return None, f"skipped: map-closures not importable ({exc}); it pins numpy<2.3"
    return (config_mod, MapClosures), None


# ---- report --------------------------------------------------------------------------------------

def _f(x: float | None) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.3f}"


def markdown(report: dict) -> str:
    seqs = report["sequences"]
    head = ["method"] + [f"seed {s['seed']} {s['sensor']} F1max / AP" for s in seqs] + \
           ["mean F1max", "mean AP", "ms / scan"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, agg in report["methods"].items():
        if agg["status"] != "ok":
            lines.append(f"| {name} | " + " | ".join([agg["status"]] + [""] * (len(head) - 2)) + " |")
            continue
        cells = [name]
        for s in seqs:
            m = s["methods"][name]
            cells.append(f"{_f(m['f1max'])} / {_f(m['ap'])}")
        cells += [_f(agg["mean_f1max"]), _f(agg["mean_ap"]), f"{agg['ms_per_scan']:.0f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Revisit queries per sequence: " + ", ".join(
        f"seed {s['seed']} {s['sensor']}: {s['revisit_queries_eval']} of {s['frames']}" for s in seqs))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "pinnet-bench-place-recognition",
                    help="cache of simulated sequences and per-method results")
    ap.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    ap.add_argument("--sequences", type=int, default=2)
    ap.add_argument("--frames", type=int, default=600)
    ap.add_argument("--min-revisits", type=int, default=100)
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--weights", default=None, help="PinNet checkpoint (default: PinNet.load()'s)")
    ap.add_argument("--threads", type=int, default=2, help="describer threads")
    ap.add_argument("--no-register", action="store_true", help="engine retrieval only (no 'verified' row)")
    ap.add_argument("--register-top", type=int, default=1, help="engine: candidates registered per query "
                    "(the verified one with the shortest translation is the match)")
    ap.add_argument("--loop-radius", type=float, default=None, help="engine: report a loop only when a verified "
                    "registration puts the match within this many metres (EngineConfig.loop_radius)")
    ap.add_argument("--track-loops", type=int, default=0, help="engine: after a verified loop to frame m, a "
                    "query none of whose candidates verifies also tries frames m-W..m+W (EngineConfig.track_loops)")
    ap.add_argument("--no-track-prior", dest="track_prior", action="store_false", help="engine: track loops "
                    "through the descriptors only, not first by GICP from the previous loop's pose "
                    "(EngineConfig.track_prior)")
    args = ap.parse_args()
    if args.frames < 600:
        log(f"note: --frames {args.frames} < 600, shorter than the benchmark's protocol")
    methods = [m for m in args.methods.split(",") if m]
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise SystemExit(f"unknown methods {sorted(unknown)}; choose from {METHODS}")
    t_start = time.perf_counter()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)

    status: dict[str, str] = {}
    describers = {}
    for name in ("fpfh", "pinnet"):
        if name in methods:
            try:
                describers[name] = make_describer(name, args.weights if name == "pinnet" else None, args.threads)
            except DescriberUnavailable as exc:
                status[name] = "no weights" if name == "pinnet" else f"unavailable: {exc}"
                log(f"{name}: {exc}")
    mc = None
    if "mapclosures" in methods:
        mc, why = import_mapclosures()
        if why:
            status["mapclosures"] = why
            log(f"mapclosures: {why}")

    specs = pick_sequences(args.sequences, args.frames, args.min_revisits)
    seq_reports = []
    for spec in specs:
        seq = simulated(work, spec)
        res_dir = work / f"results-seed{spec['seed']}-{spec['sensor']}"
        res_dir.mkdir(exist_ok=True)
        files, names, per = [], [], {}
        for name in methods:
            if name in status:
                continue
            out = res_dir / f"{name}.jsonl"
            log(f"seed {spec['seed']} {spec['sensor']}: {name}")
            if name == "scancontext":
                cfg = DetectLoopsConfig(describer="scancontext", engine=EngineConfig(exclude=EXCLUDE))
                s = detect_loops(seq, out, cfg)
                per[name] = {"ms_per_scan": s.per_scan_ms, "stages_ms": {k: v["median"] for k, v in
                                                                           s.timings_ms.items()}}
            elif name == "mapclosures":
                per[name] = run_mapclosures(seq, out, mc)
            else:
                per[name] = run_engine(name, seq, out, describers[name], not args.no_register, args.register_top,
                                       args.loop_radius, args.track_loops, args.track_prior)
            files.append(out)
            names.append(name)
            if name in ("fpfh", "pinnet") and not args.no_register:
                vout = res_dir / f"{name}-verified.jsonl"
                verified_only(out, vout)
                per[f"{name} + verified"] = dict(per[name])
                files.append(vout)
                names.append(f"{name} + verified")
        ev = evaluate_loops(files, seq, exclude=EXCLUDE, names=names, plot=res_dir / "pr.png",
                            title=f"seed {spec['seed']} {spec['sensor']} ({spec['frames']} frames)")
        for name in names:
            per[name].update({k: ev["methods"][name][k] for k in ("f1max", "ap", "precision_at_f1max",
                                                                  "recall_at_f1max", "num_positives")})
        seq_reports.append({**spec, "path": str(seq), "pr_plot": ev["plot"],
                            "revisit_queries_eval": ev["methods"][names[0]]["num_positives"] if names else None,
                            "methods": per})

    order: list[str] = []
    for name in methods:
        order.append(name)
        if name in ("fpfh", "pinnet") and name not in status and not args.no_register:
            order.append(f"{name} + verified")
    agg = {}
    for name in order:
        if name in status:
            agg[name] = {"status": status[name]}
            continue
        rows = [s["methods"][name] for s in seq_reports]
        agg[name] = {"status": "ok", "mean_f1max": float(np.mean([r["f1max"] for r in rows])),
                     "mean_ap": float(np.mean([r["ap"] for r in rows])),
                     "ms_per_scan": float(np.mean([r["ms_per_scan"] for r in rows]))}
    report = {"protocol": {"exclude": EXCLUDE, "radius_m": 5.0, "split": "evaluation (world seeds 200-399)",
                           "frames": args.frames, "register": not args.no_register, "threads": args.threads,
                           "register_top": args.register_top, "loop_radius": args.loop_radius,
                           "track_loops": args.track_loops, "track_prior": args.track_prior},
              "sequences": seq_reports, "methods": agg, "wall_s": round(time.perf_counter() - t_start, 1)}
    table = markdown(report)
    print(table)
    print(f"\n(wall {report['wall_s']:.0f} s; per-method JSONL and PR plots under {work})")
    if args.out is not None:
        write_json(args.out, {**report, "markdown": table})
        log(f"wrote {args.out}")


if __name__ == "__main__":
    main()

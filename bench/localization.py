"""Single-shot localisation in a prebuilt map: accuracy, rejection and speed on simulated worlds.

    .venv/bin/python bench/localization.py areas --seeds 100-103 --records val.json   # tuning (validation)
    .venv/bin/python bench/localization.py areas --seeds 200-205 --json eval.json        # held-out evaluation
    .venv/bin/python bench/localization.py large --seed 200 --json large.json           # >= 1 km2, evaluation
    #   or build once (--save-map m.npz --build-only), then query it (--load-map m.npz)
    .venv/bin/python bench/localization.py docs --areas eval.json --large large.json     # docs/LOCALIZATION.md

``areas``: per world, one mapping drive (HDL-64, a scan every ``--spacing`` m, accumulated into a
map with its exact poses) and query scans cast at another time of day from two other drives
over the same streets: the opposite direction in the other lane (2-3 m beside the mapping
drive) and the same direction 1-2 m aside. Out-of-map queries come from streets of the same
world more than 150 m (in the plane) from every mapped position, so nothing within their 40 m
crop was mapped. Queries in the first and last 30 m of the route are left out (they look
past the end of the map). A query is *localised* when its pose is accepted with TE <= 0.3 m
and RE <= 1 deg; an out-of-map query is *rejected* when no pose is accepted.
``--records`` keeps every query's numbers for choosing the threshold (``--seeds`` must then be
validation worlds, 100-199: ``tune``).

``large``: a town grid of 15 x 19 junctions (``simulated.scaled_town``), mapped by one drive
along 4 of its rows (~7 km); out-of-map queries from its 5 northern rows (> 250 m away).
Reports the map's size, the map-cloud and descriptor-map build times, and the time per
query for the exhaustive search and the coarse-to-fine search, with their accuracy.

Timings are on whatever machine runs this (2 shared cores here): compare ratios, not absolutes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

if __name__ == "__main__":   # single-threaded BLAS, as the other benches (shared 2-core machines)
    for _var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without installing

from pinnet.evaluation import registration_errors  # noqa: E402
from pinnet.localization.describers import make_describer  # noqa: E402
from pinnet.localization.descriptor_map import DescriptorMap  # noqa: E402
from pinnet.localization.localize import LocalizationConfig, Localizer  # noqa: E402
from pinnet.localization.map_cloud import MapCloudConfig, accumulate_scans  # noqa: E402
from pinnet.localization.simulated import (  # noqa: E402
    Scanner,
    distance_to_drive,
    drive,
    route,
    scaled_town,
    serpentine_route,
)
from pinnet.localization.submaps import SubmapConfig  # noqa: E402
from pinnet.training.splits import EVALUATION_SEEDS, VALIDATION_SEEDS, parse_seeds  # noqa: E402

TE_OK, RE_OK = 0.3, 1.0        # m, deg: the "localised"
TE_WRONG, RE_WRONG = 2.0, 5.0  # beyond: a wrong pose (the registration recall's limits)
OUTSIDE_GAP = 150.0            # m from every mapped position
END_MARGIN = 30.0              # m of route at either end without queries
# A query pose 1-2 m beside the lane can fall inside a parked car: every beam then ends within
# the sensor's blind radius and the scan is empty (validation world 100: 1 of 20 queries, 0
# points). No method localises that, so such queries are counted apart ("empty_scans"), not
# scored.
MIN_QUERY_POINTS = 1000


def progress(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def query_poses(world, streets, n: int, rng: np.random.Generator, spacing: float) -> list[tuple[str, np.ndarray]]:
    """``n`` query poses, half from the reverse drive (other lane), half same direction 1-2 m aside."""
    lane = world.roads.half_width * 0.35
    back = drive(world, streets, float(rng.uniform(0.25, 1.25)), 1.0, seed=1, reverse=True)
    side = drive(world, streets, lane + float(rng.choice([-1.0, 1.0]) * rng.uniform(1.0, 2.0)), 1.0, seed=2)
    out = []
    for kind, d, k in (("reverse", back, n - n // 2), ("offset", side, n // 2)):
        inner = np.arange(int(END_MARGIN), len(d.poses) - int(END_MARGIN))
        for i in np.sort(rng.choice(inner, min(k, len(inner)), replace=False)):
            out.append((kind, d.poses[i]))
    return out


def outside_poses(world, mapped: np.ndarray, n: int, rng: np.random.Generator, streets=None) -> list[np.ndarray]:
    """Poses on streets more than OUTSIDE_GAP from every mapped position."""
    far = drive(world, streets if streets is not None else route(world, 3000.0, seed=7), 1.75, 5.0, seed=7)
    gap = distance_to_drive(far.poses[:, :2, 3], mapped)
    idx = np.flatnonzero(gap > OUTSIDE_GAP)
    return [far.poses[i] for i in np.sort(rng.choice(idx, min(n, len(idx)), replace=False))]


def build_map(world, streets, spacing: float, submaps: SubmapConfig, show_progress: bool):
    lane = world.roads.half_width * 0.35
    mapped = drive(world, streets, lane, spacing, seed=0)
    scanner = Scanner(world, "hdl64", seed=0)
    bar = None
    if show_progress:
        from pinnet.progress import progress_bar

        bar = progress_bar(len(mapped.poses), "casting + accumulating map", "scan")
    t = time.perf_counter()
    cloud = accumulate_scans(scanner.scans(mapped.poses), MapCloudConfig(), bar)
    t_cloud = time.perf_counter() - t
    if bar is not None:
        bar.close()
    describer, spec = make_describer("fpfh", submaps.radius)
    dmap = DescriptorMap.build(cloud, describer, spec, submaps, 0.3, show_progress=show_progress)
    dmap.build["map_cloud_s"] = round(t_cloud, 1)
    return mapped, dmap, describer


def run_queries(loc: Localizer, scanner: Scanner, queries: list[tuple[str, np.ndarray]], base: int) -> list[dict]:
    recs = []
    for q, (kind, T) in enumerate(queries):
        scan = scanner.scan(T, base + q, 900.0 + 3.7 * q)
        if len(scan) < MIN_QUERY_POINTS:
            recs.append({"kind": "empty", "query_kind": kind, "points": int(len(scan))})
            continue
        r = loc.localize(scan)
        cands = []
        for c in r.candidates:
            re, te = registration_errors(c.T[None], T[None])
            cands.append({"inlier_ratio": float(c.inlier_ratio), "te": float(te[0]), "re": float(re[0]),
                          "correspondences": c.correspondences, "support": c.support})
        rec = {"kind": kind, "inlier_ratio": float(r.inlier_ratio), "accepted": r.T is not None,
               "candidates": cands, "time_ms": {k: float(v) for k, v in r.timings_ms.items()},
               "te": cands[0]["te"] if cands else float("inf"), "re": cands[0]["re"] if cands else float("inf")}
        recs.append(rec)
    return recs


def summarise(recs: list[dict], min_inlier_ratio: float) -> dict:
    empty = sum(r["kind"] == "empty" for r in recs)
    recs = [r for r in recs if r["kind"] != "empty"]
    inside = [r for r in recs if r["kind"] != "outside"]
    outside = [r for r in recs if r["kind"] == "outside"]

    def good(r):
        return r["te"] <= TE_OK and r["re"] <= RE_OK

    acc_in = [r["inlier_ratio"] >= min_inlier_ratio for r in inside]
    loc_ok = [a and good(r) for a, r in zip(acc_in, inside)]
    wrong_acc = sum(a and not good(r) for a, r in zip(acc_in, inside))
    rej_out = [r["inlier_ratio"] < min_inlier_ratio for r in outside]
    t = [r["time_ms"]["total"] for r in recs]
    return {"inside": len(inside), "localised": float(np.mean(loc_ok)) if inside else float("nan"),
            "inside_wrong_accepted": int(wrong_acc),
            "inside_best_candidate_right": float(np.mean([good(r) for r in inside])) if inside else float("nan"),
            "outside": len(outside), "outside_rejected": float(np.mean(rej_out)) if outside else float("nan"),
            "empty_scans": int(empty),
            "time_ms_median": float(np.median(t)) if t else float("nan"),
            "time_ms_p90": float(np.percentile(t, 90)) if t else float("nan")}


def choose_threshold(recs: list[dict]) -> tuple[float, dict]:
    """The middle of the gap between the best inlier ratio of any wrong answer (out-of-map
    queries, in-map queries whose best candidate is wrongly posed) and the lowest of the
    correctly localised; if they overlap, the value with the fewest of both errors."""
    recs = [r for r in recs if r["kind"] != "empty"]
    right = np.array([r["inlier_ratio"] for r in recs if r["kind"] != "outside" and r["te"] <= TE_OK
                      and r["re"] <= RE_OK])
    wrong = np.array([r["inlier_ratio"] for r in recs if r["kind"] == "outside"
                      or r["te"] > TE_WRONG or r["re"] > RE_WRONG])
    lo, hi = (wrong.max() if len(wrong) else 0.0), (right.min() if len(right) else 1.0)
    if lo < hi:
        t = round(float(lo + hi) / 2, 2)
    else:
        grid = np.arange(0.05, 0.96, 0.01)
        t = float(grid[np.argmin([(wrong >= g).sum() + (right < g).sum() for g in grid])])
    q = lambda a, p: float(np.percentile(a, p)) if len(a) else float("nan")  # noqa: E731
    return t, {"right": len(right), "right_min": float(hi), "right_p5": q(right, 5), "right_median": q(right, 50),
               "wrong": len(wrong), "wrong_max": float(lo), "wrong_p95": q(wrong, 95), "wrong_median": q(wrong, 50)}


# ----------------------------------------------------------------------------------------- areas
def areas(args) -> None:
    from pinnet.simulator import World

    seeds = parse_seeds(args.seeds)
    styles = args.styles.split(",")
    if args.records and not all(s in VALIDATION_SEEDS for s in seeds):
        raise SystemExit("--records (threshold tuning) takes validation worlds only (seeds 100-199)")
    cfg = LocalizationConfig()
    submaps = SubmapConfig(stride=args.stride, radius=args.radius)
    all_recs, per_world = [], []
    for k, seed in enumerate(seeds):
        style = styles[k % len(styles)]
        t0 = time.perf_counter()
        world = World(seed, style)
        streets = route(world, args.route, seed=0)
        mapped, dmap, describer = build_map(world, streets, args.spacing, submaps, not args.quiet)
        rng = np.random.default_rng([seed, 0x10C])
        queries = query_poses(world, streets, args.queries, rng, args.spacing)
        queries += [("outside", T) for T in outside_poses(world, mapped.poses, args.outside, rng)]
        loc = Localizer(dmap, cfg, describer=describer)
        recs = run_queries(loc, Scanner(world, "hdl64", seed=1), queries, 10_000)
        for r in recs:
            r.update(seed=seed, style=style)
        s = summarise(recs, cfg.min_inlier_ratio)
        per_world.append({"seed": seed, "style": style, "windows": len(dmap), **dmap.summary(), **s,
                          "wall_s": round(time.perf_counter() - t0, 1)})
        progress(json.dumps(per_world[-1]))
        all_recs += recs
        if args.records:
            Path(args.records).write_text(json.dumps({"worlds": per_world, "records": all_recs}, indent=0))
    t, stats = choose_threshold(all_recs)
    out = {"seeds": seeds, "styles": styles, "stride": args.stride, "radius": args.radius,
           "min_inlier_ratio": cfg.min_inlier_ratio, "worlds": per_world,
           "all": summarise(all_recs, cfg.min_inlier_ratio), "threshold_rule": t, "threshold_stats": stats,
           "at_rule_threshold": summarise(all_recs, t)}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


# ----------------------------------------------------------------------------------------- large
def large(args) -> None:
    if args.seed not in EVALUATION_SEEDS and not args.allow_any_seed:
        raise SystemExit("the >= 1 km2 benchmark reports on an evaluation world (seeds 200-399)")
    t0 = time.perf_counter()
    cols, rows = (int(x) for x in args.grid.split("x"))
    world = scaled_town(args.seed, cols, rows)
    t_world = time.perf_counter() - t0
    streets = serpentine_route(world, [int(r) for r in args.map_rows.split(",")])
    submaps = SubmapConfig(stride=args.stride, radius=args.radius)
    if args.load_map:   # a map saved by an earlier --save-map run (same seed, grid, rows, spacing)
        from pinnet.localization.describers import describer_from_spec

        dmap = DescriptorMap.load(args.load_map)
        if dmap.submaps != submaps:
            raise SystemExit(f"{args.load_map} was built with {dmap.submaps}, not {submaps}")
        mapped = drive(world, streets, world.roads.half_width * 0.35, args.spacing, seed=0)
        describer = describer_from_spec(dmap.describer)
    else:
        mapped, dmap, describer = build_map(world, streets, args.spacing, submaps, not args.quiet)
    if args.save_map:
        dmap.save(args.save_map)
    if args.build_only:
        print(json.dumps({"map": dmap.summary()}, indent=1))
        return
    rng = np.random.default_rng([args.seed, 0xB16])
    queries = query_poses(world, streets, args.queries, rng, args.spacing)
    north = serpentine_route(world, [int(r) for r in args.outside_rows.split(",")])
    queries += [("outside", T) for T in outside_poses(world, mapped.poses, args.outside, rng, north)]
    scanner = Scanner(world, "hdl64", seed=1)
    results = {}
    runs = [(f"coarse_to_fine (keep {k})" if len(args.coarse_keep.split(",")) > 1 else "coarse_to_fine",
             replace(LocalizationConfig(), search="coarse_to_fine", coarse_keep=int(k)))
            for k in args.coarse_keep.split(",")]
    if not args.fast_only:
        runs.append(("exhaustive", replace(LocalizationConfig(), search="exhaustive")))
    for name, cfg in runs:
        loc = Localizer(dmap, cfg, describer=describer)
        # The exhaustive search is timed on every k-th query only (it scores every window).
        subset = queries if cfg.search == "coarse_to_fine" else queries[::max(1, len(queries) // args.exhaustive_queries)]
        progress(f"{name}: {len(subset)} queries")
        recs = run_queries(loc, scanner, subset, 30_000)
        timed = [r for r in recs if r["kind"] != "empty"]
        results[name] = {"summary": summarise(recs, cfg.min_inlier_ratio),
                         "stages_ms": {k: statistics.median([r["time_ms"][k] for r in timed])
                                       for k in timed[0]["time_ms"]}}
        progress(json.dumps(results[name]))
    out = {"seed": args.seed, "grid": args.grid, "world_build_s": round(t_world, 1), "route_km": round(
        float(np.linalg.norm(np.diff(mapped.poses[:, :2, 3], axis=0), axis=1).sum()) / 1e3, 2),
        "map_scans": len(mapped.poses), "map": dmap.summary(), "results": results}
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


# ----------------------------------------------------------------------------------------- docs
def _pct(x: float) -> str:
    return "n/a" if x != x else f"{100 * x:.1f} %"


def render(areas_json: dict | None, large_json: dict | None) -> str:
    lines = ["### Results (`bench/localization.py`)", ""]
    if areas_json:
        a = areas_json
        lines += [f"Evaluation worlds {a['seeds'][0]}-{a['seeds'][-1]} ({', '.join(sorted(set(a['styles'])))}; "
                  f"HDL-64; windows every {a['stride']:g} m, radius {a['radius']:g} m; threshold "
                  f"{a['min_inlier_ratio']}), FPFH describer:", "",
                  "| world | windows | in-map queries | localised (TE <= 0.3 m, RE <= 1 deg) | wrong poses accepted "
                  "| out-of-map queries | rejected | time / query (median) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for w in a["worlds"]:
            lines.append(f"| {w['seed']} {w['style']} | {w['windows']} | {w['inside']} | {_pct(w['localised'])} | "
                         f"{w['inside_wrong_accepted']} | {w['outside']} | {_pct(w['outside_rejected'])} | "
                         f"{w['time_ms_median'] / 1e3:.2f} s |")
        s = a["all"]
        lines += [f"| **all** | | {s['inside']} | **{_pct(s['localised'])}** | {s['inside_wrong_accepted']} | "
                  f"{s['outside']} | **{_pct(s['outside_rejected'])}** | {s['time_ms_median'] / 1e3:.2f} s |", ""]
        if s.get("empty_scans"):
            lines += [f"{s['empty_scans']} drawn query pose(s) gave an empty scan (the sensor inside a parked car) "
                      "and are not counted.", ""]
    if large_json:
        g, m = large_json, large_json["map"]
        lines += [f"Map of >= 1 km2: evaluation world {g['seed']} (town grid {g['grid']} junctions), one "
                  f"{g['route_km']} km mapping drive ({g['map_scans']} HDL-64 scans). Map extent "
                  f"{m['extent_m'][0]:.0f} x {m['extent_m'][1]:.0f} m = {m['bounding_area_km2']} km2 "
                  f"(10 m columns holding map points: {m['occupied_area_km2']} km2), {m['map_points']} map points, "
                  f"{m['windows']} windows, {m['keypoints']} keypoints.", "",
                  f"* map cloud (cast + accumulate): {m.get('map_cloud_s', float('nan')):.0f} s; "
                  f"descriptor-map build (free ground, virtual scans, FPFH per window): {m['build_s']:.0f} s "
                  f"({1e3 * m['build_s'] / m['windows']:.0f} ms per window)", ""]
        lines += ["| search | queries | localised | wrong accepted | out-of-map rejected | time / query median "
                  "(p90) | describe / score / coarse / register (median ms) |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for name, r in g["results"].items():
            s, st = r["summary"], r["stages_ms"]
            lines.append(f"| {name} | {s['inside']} + {s['outside']} | {_pct(s['localised'])} | "
                         f"{s['inside_wrong_accepted']} | {_pct(s['outside_rejected'])} | "
                         f"{s['time_ms_median'] / 1e3:.2f} s ({s['time_ms_p90'] / 1e3:.2f} s) | "
                         f"{st['describe']:.0f} / {st['score']:.0f} / {st['coarse']:.0f} / {st['register']:.0f} |")
        lines.append("")
    lines.append("Timings: 2 shared CPU cores (a training run beside), single-threaded BLAS; compare ratios.")
    return "\n".join(lines)


def docs(args) -> None:
    block = render(json.loads(Path(args.areas).read_text()) if args.areas else None,
                   json.loads(Path(args.large).read_text()) if args.large else None)
    path = Path(args.out)
    text = path.read_text()
    a, b = "<!-- bench:localization:begin -->", "<!-- bench:localization:end -->"
    if a not in text or b not in text:
        raise SystemExit(f"{path} has no {a} ... {b} block")
    head, rest = text.split(a, 1)
    path.write_text(head + a + "\n" + block + "\n" + b + rest.split(b, 1)[1])
    print(block)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("areas", "large"):
        p = sub.add_parser(name)
        p.add_argument("--stride", type=float, default=SubmapConfig.stride)
        p.add_argument("--radius", type=float, default=SubmapConfig.radius)
        p.add_argument("--spacing", type=float, default=2.0, help="m between the mapping drive's scans")
        p.add_argument("--queries", type=int, default=40, help="in-map queries per world")
        p.add_argument("--outside", type=int, default=20, help="out-of-map queries per world")
        p.add_argument("--quiet", action="store_true")
    a = sub.choices["areas"]
    a.add_argument("--seeds", default="100-103")
    a.add_argument("--styles", default="town")
    a.add_argument("--route", type=float, default=400.0, help="m of mapped streets per world")
    a.add_argument("--records", default=None, help="JSON file for every query's numbers (validation only)")
    a.add_argument("--json", default=None, help="JSON file for the summary")
    g = sub.choices["large"]
    g.add_argument("--seed", type=int, default=200)
    g.add_argument("--allow-any-seed", action="store_true", help="try it on a validation world")
    g.add_argument("--fast-only", action="store_true", help="coarse-to-fine search only")
    g.add_argument("--coarse-keep", default=str(LocalizationConfig.coarse_keep),
                   help="coarse windows searched in full (comma list: one run each)")
    g.add_argument("--exhaustive-queries", type=int, default=12, help="queries timed with the exhaustive search")
    g.add_argument("--grid", default="15x19", help="junctions, columns x rows")
    g.add_argument("--map-rows", default="0,3,6,9", help="grid rows the mapping drive follows")
    g.add_argument("--outside-rows", default="14,16,18", help="grid rows the out-of-map queries come from")
    g.add_argument("--save-map", default=None, help="save the descriptor map (npz) for a later --load-map")
    g.add_argument("--load-map", default=None, help="descriptor map saved by --save-map with the same world settings")
    g.add_argument("--build-only", action="store_true", help="build (and --save-map) the map, run no queries")
    g.add_argument("--json", default=None)
    d = sub.add_parser("docs", help="write the results block of docs/LOCALIZATION.md")
    d.add_argument("--areas", default=None)
    d.add_argument("--large", default=None)
    d.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "LOCALIZATION.md"))
    args = ap.parse_args()
    {"areas": areas, "large": large, "docs": docs}[args.cmd](args)


if __name__ == "__main__":
    main()

"""Speed of the PinNet geometry ops (pinnet.ops) on real KITTI HDL-64E scans, 2 threads.

    PYTHONPATH=. .venv/bin/python bench/ops_speed.py [--scans DIR] [--reps 5]

Prints, for first voxel 0.3 m (paper) and 0.6 m (the CPU config of APIS.md section 10):
voxelisation against small_gicp / open3d, neighbour search per pyramid level against the other
backends, covariances of the keypoints and the per-step cost of the whole pyramid. Every
number is a median over repetitions (and scans for the pyramid), measured side by side in this
one process: compare ratios, absolute times on a shared 2-core machine drift by +-30 %.
Finishes in well under a minute.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runnable without PYTHONPATH

from pinnet.ops import KDTree, available_backends, build_pyramid, local_covariances  # noqa: E402
from pinnet.ops.covariance import shape_from_neighborhoods  # noqa: E402
from pinnet.ops.voxel import voxel_subsample  # noqa: E402

DEFAULT_SCANS = Path(__file__).resolve().parents[2] / "shared/data/real/kitti_hdl64_consecutive"
CROP_M = 60.0
LEVELS = 4
RADIUS_FACTOR = 2.5
K = 24  # default max_neighbors of build_pyramid


def load_scan(path: Path, crop: float = CROP_M) -> torch.Tensor:
    """KITTI .bin (float32 x, y, z, intensity) -> (N, 3) points within ``crop`` m of the sensor."""
    xyz = np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3]
    xyz = xyz[np.linalg.norm(xyz, axis=1) < crop]
    return torch.from_numpy(np.ascontiguousarray(xyz))


class Ms:
    """Median and minimum of repeated timings in ms, printed as "median (min)". The minimum is
    the cost without interference from other tenants, the median what one typically gets."""

    def __init__(self, samples: list[float]):
        self.median, self.min = statistics.median(samples), min(samples)

    def __str__(self) -> str:
        return f"{self.median:.1f} ({self.min:.1f})"


def compare(fns: dict[str, Callable[[], object]], reps: int) -> dict[str, Ms]:
    """Timings of each function, run round-robin so that a burst of load from the other
    tenants of this machine hits all alternatives alike (sequential blocks gave 5x outliers)."""
    for fn in fns.values():
        fn()  # warm-up (first-call allocations, lazy imports)
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t) * 1e3)
    return {name: Ms(v) for name, v in times.items()}


def contention_probe() -> float:
    """Median ms of a 512x512 float32 matmul (~2 ms on a quiet 2-core machine). On this shared
    VM a core taken by another tenant makes 2-thread torch ops wait at every barrier: we saw
    the same matmul at 14 ms and voxelisation at 280 ms instead of 5. Printed so a noisy run
    can be recognised and rerun."""
    a = torch.randn(512, 512)
    return compare({"mm": lambda: a @ a}, 21)["mm"].median


def table(title: str, header: list[str], rows: list[list[object]]) -> None:
    cells = [header] + [[f"{c:.1f}" if isinstance(c, float) else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    print(f"\n## {title}")
    for j, r in enumerate(cells):
        print("| " + " | ".join(c.rjust(w) for c, w in zip(r, widths)) + " |")
        if j == 0:
            print("|" + "|".join("-" * (w + 2) for w in widths) + "|")


# ---------------------------------------------------------------- optional comparison backends
def _try_import(name: str):
    try:
        return __import__(name, fromlist=["_"])
    except Exception:  # noqa: BLE001 - any import failure just drops that column
        return None


def voxel_alternatives(points: torch.Tensor, voxel: float) -> dict[str, Callable[[], int]]:
    """Other voxel downsamplers, each returning its output point count."""
    out: dict[str, Callable[[], int]] = {}
    xyz64 = points.numpy().astype(np.float64)
    small_gicp = _try_import("small_gicp")
    if small_gicp is not None:
        for threads in (1, 2):
            out[f"small_gicp voxelgrid_sampling, {threads} thr"] = lambda t=threads: len(
                small_gicp.voxelgrid_sampling(xyz64, voxel, num_threads=t).points()
            )
    o3d = _try_import("open3d")
    if o3d is not None:

        def legacy() -> int:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz64))
            return len(pc.voxel_down_sample(voxel).points)

        def tensor() -> int:
            pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(points.numpy()))
            return len(pc.voxel_down_sample(voxel).point.positions)

        out["open3d legacy voxel_down_sample"] = legacy
        out["open3d tensor voxel_down_sample"] = tensor
    ml3d = _try_import("open3d.ml.torch")
    if ml3d is not None:
        out["open3d.ml voxel_pooling"] = lambda: len(
            ml3d.ops.voxel_pooling(points, points, voxel).pooled_positions
        )
    return out


def open3d_neighbors():
    """open3d.ml.torch equivalents: fixed-K radius (knn + mask) and 1-NN, or None."""
    ml3d = _try_import("open3d.ml.torch")
    if ml3d is None:
        return None

    def splits(n: int) -> torch.Tensor:
        return torch.tensor([0, n], dtype=torch.int64)

    def radius(q: torch.Tensor, s: torch.Tensor, r: float, k: int) -> torch.Tensor:
        res = ml3d.ops.knn_search(
            s, q, k=k, points_row_splits=splits(len(s)), queries_row_splits=splits(len(q)),
            return_distances=True,
        )
        idx = res.neighbors_index.long().view(len(q), k)
        return torch.where(res.neighbors_distance.view(len(q), k) < r * r, idx, len(s))

    def nearest(q: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return ml3d.ops.knn_search(
            s, q, k=1, points_row_splits=splits(len(s)), queries_row_splits=splits(len(q))
        ).neighbors_index

    return radius, nearest


# --------------------------------------------------------------------------------- sections
def bench_voxel(points: torch.Tensor, reps: int) -> None:
    rows = []
    for voxel in (0.3, 0.6):
        fns: dict[str, Callable[[], object]] = {
            "pinnet.ops.voxel_subsample (torch) + inverse":
                lambda: len(voxel_subsample(points, voxel, return_inverse=True)[0]),
            **voxel_alternatives(points, voxel),
        }
        for name, ms in compare(fns, reps).items():
            rows.append([f"{voxel}", name, ms, fns[name]()])
    table(f"Voxelisation of one scan ({len(points)} points)",
          ["voxel m", "implementation", "ms median (min)", "points out"], rows)


def bench_neighbors(points: torch.Tensor, first_voxel: float, reps: int) -> None:
    pyr = build_pyramid(points, first_voxel, LEVELS, radius_factor=RADIUS_FACTOR, max_neighbors=K)
    backends = list(available_backends())
    o3d_ops = open3d_neighbors()
    header = ["level", "N", "query"] + [f"{b} ms" for b in backends]
    header += ["open3d.ml knn_search ms"] if o3d_ops else []
    rows, stats = [], []
    for level in range(LEVELS):
        pts, r = pyr.points[level], pyr.radii[level]
        jobs = [(f"radius {r:.2f} m, K={K}, self", pts, "radius")]
        if level + 1 < LEVELS:
            jobs.append((f"pooling L{level + 1} -> L{level}", pyr.points[level + 1], "radius"))
            jobs.append((f"upsampling L{level} -> L{level + 1}", pts, "nearest"))
        for label, queries, kind in jobs:
            support = pts if kind == "radius" else pyr.points[level + 1]
            fns: dict[str, Callable[[], object]] = {}
            for b in backends:  # tree build included: it is rebuilt for every scan
                if kind == "radius":
                    fns[b] = lambda b=b: KDTree(support, b).radius(queries, r, K)
                else:
                    fns[b] = lambda b=b: KDTree(support, b).nearest(queries)
            if o3d_ops:
                radius_o3d, nearest_o3d = o3d_ops
                if kind == "radius":
                    fns["o3d"] = lambda: radius_o3d(queries, support, r, K)
                else:
                    fns["o3d"] = lambda: nearest_o3d(queries, support)
            ms = compare(fns, reps)
            rows.append([f"L{level}", len(queries), label, *ms.values()])
        # How many neighbours does the radius hold? (choice of K)
        full = KDTree(pts).radius(pts, r, 64)
        count = (full < len(pts)).sum(1).float()
        q50, q90, q99 = (float(count.quantile(q)) for q in (0.5, 0.9, 0.99))
        stats.append([f"L{level}", len(pts), f"{pyr.voxel_sizes[level]:.2f}", f"{r:.2f}",
                      f"{count.mean():.1f}", f"{q50:.0f} / {q90:.0f} / {q99:.0f}",
                      *(f"{float((count > k).float().mean()) * 100:.0f} %" for k in (16, 24, 32))])
    table(f"Neighbour search per level, first voxel {first_voxel} m (tree build + query; "
          f"ms: median (min))",
          header, rows)
    table(f"Neighbours within the radius, first voxel {first_voxel} m",
          ["level", "N", "voxel m", "radius m", "mean", "p50 / p90 / p99",
           "truncated K=16", "K=24", "K=32"], stats)


def bench_covariances(points: torch.Tensor, first_voxel: float, reps: int) -> None:
    pyr = build_pyramid(points, first_voxel, LEVELS, max_neighbors=K)
    keypoints = pyr.points[-1]  # the coarsest level stands in for the n keypoints
    l0 = pyr.points[0]
    tree0 = pyr.trees[0]
    _, idx = tree0.knn(keypoints, 20)
    hood = l0.index_select(0, idx.reshape(-1)).view(len(keypoints), 20, 3)
    fns: dict[str, Callable[[], object]] = {
        "k=20 of keypoints in L0, reused pyramid tree (search + shape)":
            lambda: local_covariances(keypoints, tree0),
        "  of which: covariance + float64 eigh + regularise + orient":
            lambda: shape_from_neighborhoods(hood, keypoints),
        "k=20 of keypoints in the raw scan (tree build included)":
            lambda: local_covariances(keypoints, points),
        "k=20 of every L0 point in L0 (normals for a whole level)":
            lambda: local_covariances(l0, tree0),
    }
    sizes = [len(keypoints)] * 3 + [len(l0)]
    rows = [[name, n, ms] for (name, ms), n in zip(compare(fns, reps).items(), sizes)]
    table(f"Covariances / normals, first voxel {first_voxel} m (keypoints = L{LEVELS - 1})",
          ["what", "queries", "ms median (min)"], rows)


def bench_pyramid(scans: list[torch.Tensor], reps: int) -> None:
    backends = available_backends()
    steps = ["voxel", "tree", "neighbors", "pooling", "upsampling"]
    for first_voxel in (0.3, 0.6):
        acc: dict[str, dict[str, list[float]]] = {b: {} for b in backends}
        lengths = []
        for pts in scans:
            for b in backends:
                build_pyramid(pts, first_voxel, LEVELS, max_neighbors=K, backend=b)  # warm-up
            for _ in range(reps):
                for b in backends:  # interleaved, as in compare()
                    pyr = build_pyramid(pts, first_voxel, LEVELS, max_neighbors=K, backend=b)
                    for key, ms in pyr.timings_ms.items():
                        acc[b].setdefault(key, []).append(ms)
            lengths.append(pyr.lengths)
        mean_len = np.mean(lengths, axis=0)
        rows = []
        for b in backends:
            med = {key: statistics.median(v) for key, v in acc[b].items()}
            for level in range(LEVELS):
                vals = [med.get(f"L{level}/{s}", 0.0) for s in steps]
                rows.append([b, f"L{level}", f"{mean_len[level]:.0f}", *vals, sum(vals)])
            rows.append([b, "total", "", "", "", "", "", "", str(Ms(acc[b]["total"]))])
        table(f"build_pyramid(first voxel {first_voxel} m, {LEVELS} levels, K={K}, radius "
              f"{RADIUS_FACTOR} voxels), median over {len(scans)} scans x {reps}",
              ["backend", "level", "points", "voxel ms", "tree ms", "neighbors ms",
               "pooling ms", "upsampling ms", "level ms (total: median (min))"], rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scans", type=Path, default=DEFAULT_SCANS)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--num-scans", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    files = sorted(args.scans.glob("*.bin"))[: args.num_scans]
    if not files:
        sys.exit(f"no .bin scans in {args.scans}")
    scans = [load_scan(f) for f in files]
    t0 = time.perf_counter()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    probe = contention_probe()
    print(f"# pinnet.ops speed: {len(scans)} scans from {args.scans}, {CROP_M:.0f} m crop, "
          f"{[len(s) for s in scans]} points, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, k-d tree backends {available_backends()} "
          f"(first = default), load average {load:.2f}, contention probe {probe:.1f} ms "
          f"(512^2 matmul; ~2 ms when quiet)")
    if "pykdtree" not in available_backends():
        print("# pykdtree not installed: only scipy is timed (pip install pykdtree==1.4.3)")
    bench_voxel(scans[0], args.reps)
    for first_voxel in (0.3, 0.6):
        bench_neighbors(scans[0], first_voxel, args.reps)
        bench_covariances(scans[0], first_voxel, args.reps)
    bench_pyramid(scans, args.reps)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n(bench took {time.perf_counter() - t0:.1f} s; at the end: load average {load:.2f}, "
          f"contention probe {contention_probe():.1f} ms)")


if __name__ == "__main__":
    main()
